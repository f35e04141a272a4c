//! `terrainmesh bench --merge`: the paper merge over synthetic flights that fly the same
//! area again and again, to show cost and size bounded by area, not time.
//!
//! The scene is the built-in procedural one (480 m x 480 m); keyframes are nadir 512 x 512
//! cameras 120 m up on lawnmower passes over its central 300 m x 300 m, whose lanes are
//! shifted and whose headings turned on every pass.
//! Each local mesh is the 32 x 32 grid of what the camera sees (ray-marched in the height
//! field), with a smooth 1 % depth error and 0.5 % noise, like an initialized mesh.

use anyhow::Result;
use nalgebra::{Matrix3, Vector3};
use rand::{Rng, SeedableRng};
use serde_json::{Value, json};
use std::time::Instant;
use terrainmesh_dataset::procedural::{SceneParams, procedural_scene};
use terrainmesh_dataset::surface::Heightfield;
use terrainmesh_geometry::merge::{
    MergeOutcome, MergeStrategy, Observation, PaperMerge, PaperMergeConfig,
};
use terrainmesh_geometry::{GridMesh, Intrinsics, Pose, TriMesh};

/// Keyframe poses: pass after pass over the scene, each with shifted lanes and heading.
fn poses(hf: &Heightfield, count: usize) -> Vec<Pose> {
    let (x0, y0, x1, y1) = hf.extent();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut out = Vec::with_capacity(count);
    let mut pass = 0;
    while out.len() < count {
        let along_x = pass % 2 == 0;
        let offset = rng.random::<f64>() * 40.0;
        let yaw = rng.random::<f64>() * std::f64::consts::TAU;
        let (c, s) = (yaw.cos(), yaw.sin());
        let rotation = Matrix3::from_columns(&[
            Vector3::new(c, s, 0.0),
            Vector3::new(s, -c, 0.0),
            Vector3::new(0.0, 0.0, -1.0),
        ]);
        // Camera centres stay 90 m inside the scene, so every view (120 m footprint, any
        // heading) sees only scene.
        let mut lane = y0 + 90.0 + offset;
        while lane < y1 - 90.0 && out.len() < count {
            let mut t = x0 + 90.0;
            while t < x1 - 90.0 && out.len() < count {
                let (x, y) = if along_x { (t, lane) } else { (lane, t) };
                out.push(Pose::from_axes(Vector3::new(x, y, 100.0 + 20.0), rotation));
                t += 15.0;
            }
            lane += 45.0;
        }
        pass += 1;
    }
    out
}

/// Distance along a ray to the height field (ray march, then bisection).
fn ray_hit(hf: &Heightfield, origin: Vector3<f64>, dir: Vector3<f64>) -> Option<f64> {
    let above = |t: f64| {
        let p = origin + dir * t;
        hf.height_at(p.x, p.y).map(|h| p.z - h)
    };
    let (mut lo, mut t) = (1.0, 1.0);
    while t < 400.0 {
        if above(t)? <= 0.0 {
            let mut hi = t;
            for _ in 0..30 {
                let mid = 0.5 * (lo + hi);
                if above(mid)? > 0.0 {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            return Some(0.5 * (lo + hi));
        }
        lo = t;
        t += 1.0;
    }
    None
}

/// The keyframe's local grid mesh (camera frame), or `None` where a ray leaves the scene.
fn local_mesh(
    hf: &Heightfield,
    k: &Intrinsics,
    grid: &GridMesh,
    pose: &Pose,
    rng: &mut impl Rng,
) -> Option<TriMesh> {
    let phase = rng.random::<f64>() * 10.0;
    let mut vertices = Vec::with_capacity(grid.vertex_count());
    for uv in &grid.pixels {
        let ray_c = k.ray(uv[0], uv[1]);
        let dir = pose.world_from_camera(&ray_c) - pose.translation_m;
        let t = ray_hit(hf, pose.translation_m, dir.normalize())? / dir.norm();
        let smooth = 0.01 * ((uv[0] / 97.0 + phase).sin() * (uv[1] / 113.0).cos());
        let noise = 0.005 * (rng.random::<f64>() - 0.5) * 2.0;
        vertices.push(ray_c * t * (1.0 + smooth + noise));
    }
    let mut m = TriMesh::new(vertices, grid.faces.clone());
    m.colors = Some(vec![[128, 128, 128]; grid.vertex_count()]);
    Some(m)
}

/// The process's peak resident set (`VmHWM`), KiB (Linux; `None` elsewhere).
fn peak_rss_kib() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    s.lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s.get(s.len() / 2).copied().unwrap_or(f64::NAN)
}

/// One flight of `count` keyframes.
fn flight(hf: &Heightfield, count: usize, config: PaperMergeConfig) -> Result<Value> {
    let k = Intrinsics::sensat_urban();
    let grid = GridMesh::new(32, k.width, k.height)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(count as u64);
    let mut merge = PaperMerge::new(config);
    let mut ms = Vec::with_capacity(count);
    let (mut duplicates, mut peak_heap, mut checkpoints) = (0usize, 0usize, Vec::new());
    let pb = crate::progress::bar(count, "merging");
    let all = poses(hf, count);
    for (i, pose) in all.iter().enumerate() {
        pb.set_position(i as u64);
        // Keyframes whose view leaves the scene are not flown.
        if let Some(local) = local_mesh(hf, &k, &grid, pose, &mut rng) {
            let t = Instant::now();
            let out = merge.add(&Observation {
                mesh_camera_m: &local,
                world_from_camera: pose,
                intrinsics: &k,
            });
            ms.push(t.elapsed().as_secs_f64() * 1e3);
            duplicates += matches!(out, MergeOutcome::Duplicate { .. }) as usize;
            peak_heap = peak_heap.max(merge.heap_bytes());
        }
        if (i + 1) % (count / 10).max(1) == 0 {
            checkpoints.push(json!({
                "keyframes": i + 1,
                "vertices": merge.vertex_count(),
                "faces": merge.face_count(),
                "heap_bytes": merge.heap_bytes(),
            }));
        }
    }
    pb.finish_and_clear();
    let glb = terrainmesh_geometry::gltf::parts_to_glb(&merge.parts(), "bench")?;
    let n = ms.len().min(100);
    Ok(json!({
        "keyframes": ms.len(),
        "planned": count,
        "merge_ms_first100": median(&ms[..n]),
        "merge_ms_last100": median(&ms[ms.len() - n..]),
        "merge_ms_median": median(&ms),
        "merge_ms_max": ms.iter().copied().fold(0.0, f64::max),
        "duplicates": duplicates,
        "vertices": merge.vertex_count(),
        "faces": merge.face_count(),
        "glb_bytes": glb.len(),
        "peak_heap_bytes": peak_heap,
        "process_peak_rss_kib": peak_rss_kib(),
        "growth": checkpoints,
    }))
}

/// `bench --merge`: flights of the given sizes.
pub fn run(json_out: bool, sizes: &[usize]) -> Result<()> {
    let hf = procedural_scene(&SceneParams {
        size_m: 480.0,
        cell_m: 0.25,
        seed: 0,
    });
    let mut flights = serde_json::Map::new();
    for &n in sizes {
        let r = flight(&hf, n, PaperMergeConfig::default())?;
        if !json_out {
            println!(
                "{n:>6} keyframes: merge {:.2} ms first 100, {:.2} ms last 100 (median, max {:.1}), {} duplicates, {} vertices, {} faces, GLB {:.2} MB, peak heap {:.2} MB",
                r["merge_ms_first100"].as_f64().unwrap_or(f64::NAN),
                r["merge_ms_last100"].as_f64().unwrap_or(f64::NAN),
                r["merge_ms_max"].as_f64().unwrap_or(f64::NAN),
                r["duplicates"],
                r["vertices"],
                r["faces"],
                r["glb_bytes"].as_f64().unwrap_or(0.0) / 1e6,
                r["peak_heap_bytes"].as_f64().unwrap_or(0.0) / 1e6,
            );
        }
        flights.insert(n.to_string(), r);
    }
    let result = json!({"scene": "procedural seed 0, 480 m, flown over its central 300 m", "camera": "512x512 f 512, nadir, 120 m", "threads": 1, "flights": flights});
    if json_out {
        println!("{}", serde_json::to_string_pretty(&result)?);
    }
    Ok(())
}
