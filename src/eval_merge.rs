//! `terrainmesh eval --merge`: the global map of a flight, built by each merge strategy
//! from every K-th keyframe and rendered into *every* keyframe of the flight (used for it
//! or not), as in the paper's Table 6.

use crate::evaluate::{
    EvalArgs, check_points, eval_mesh, load_refiner, metrics_json, parse_method_spec,
};
use anyhow::{Context, Result, bail};
use serde_json::{Map, Value, json};
use std::time::Instant;
use terrainmesh_dataset::layout::Sequence;
use terrainmesh_geometry::map_quality::{
    FinParams, FinReport, HoleReport, TopDownGrid, TrueSurface, fins, holes, top_down_coverage,
};
use terrainmesh_geometry::merge::{
    MergeOutcome, MergeStrategy, Observation, PaperMerge, PaperMergeConfig, SimpleStacking,
    concat_parts,
};
use terrainmesh_geometry::mesh_check::{check_topology, image_overlap};
use terrainmesh_geometry::metrics::{EvalSettings, FrameMetrics, GroundTruthSamples};
use terrainmesh_geometry::{Pose, TriMesh};

/// Overlaps count as a double layer when the two faces' depths differ by less than this
/// fraction (a surface occluding another is not one).
const DOUBLE_LAYER_DEPTH_GAP: f64 = 0.05;

/// The true surface for fins is built from every this many pixels of each keyframe's
/// ground-truth depth (rows and columns).
const TRUTH_STRIDE_PX: usize = 2;

/// Appends the world points of a keyframe's ground truth (every [`TRUTH_STRIDE_PX`]-th
/// pixel with a depth) to `out`.
fn push_truth_points(
    out: &mut Vec<nalgebra::Vector3<f64>>,
    k: &terrainmesh_geometry::Intrinsics,
    gt: &terrainmesh_geometry::DepthImage,
    world_from_camera: &Pose,
) {
    for r in (0..gt.height as usize).step_by(TRUTH_STRIDE_PX) {
        for c in (0..gt.width as usize).step_by(TRUTH_STRIDE_PX) {
            let d = gt.data[r * gt.width as usize + c] as f64;
            if d.is_finite() && d > 0.0 {
                let p = k.unproject(c as f64 + 0.5, r as f64 + 0.5, d);
                out.push(world_from_camera.world_from_camera(&p));
            }
        }
    }
}

/// A top-down picture of a map's holes ([`holes`]' labels) and fins: light grey map,
/// blue fin faces, red interior holes, orange footprint the map leaves at its edges,
/// white outside. North up.
fn holes_image(
    grid: &TopDownGrid,
    labels: &[u8],
    map: &TriMesh,
    is_fin: &[bool],
) -> terrainmesh_geometry::Image<u8> {
    let fin_mesh = TriMesh::new(
        map.vertices.clone(),
        map.faces
            .iter()
            .zip(is_fin)
            .filter(|(_, f)| **f)
            .map(|(f, _)| *f)
            .collect(),
    );
    let fin_cells = top_down_coverage(&fin_mesh, grid);
    let (w, h) = (grid.nx, grid.ny);
    let mut data = Vec::with_capacity(w * h * 3);
    for row in 0..h {
        let iy = h - 1 - row;
        for ix in 0..w {
            let i = iy * w + ix;
            let px = if fin_cells[i] {
                [40, 80, 230]
            } else {
                match labels[i] {
                    0 => [200, 200, 200],
                    1 => [230, 20, 20],
                    2 => [250, 160, 30],
                    _ => [255, 255, 255],
                }
            };
            data.extend_from_slice(&px);
        }
    }
    terrainmesh_geometry::Image {
        width: w as u32,
        height: h as u32,
        channels: 3,
        data,
    }
}

/// A world mesh in a camera's frame and its z-buffer there.
fn render_in_camera(
    world: &TriMesh,
    k: &terrainmesh_geometry::Intrinsics,
    world_from_camera: &Pose,
) -> (
    Vec<nalgebra::Vector3<f64>>,
    terrainmesh_geometry::raster::Raster,
) {
    let cam: Vec<_> = world
        .vertices
        .iter()
        .map(|v| world_from_camera.camera_from_world(v))
        .collect();
    let mut r = terrainmesh_geometry::raster::Raster::new(k.width, k.height);
    terrainmesh_geometry::raster::rasterize_into(k, &cam, &world.faces, &mut r);
    (cam, r)
}

/// The part of a world mesh a camera sees, in its frame: the faces that win a pixel of
/// its z-buffer (the depth metrics render it; the Chamfer distance samples its surface,
/// which must not include the rest of the map).
fn visible_in_camera(
    world: &TriMesh,
    k: &terrainmesh_geometry::Intrinsics,
    world_from_camera: &Pose,
) -> TriMesh {
    let (cam, r) = render_in_camera(world, k, world_from_camera);
    let mut seen = vec![false; world.faces.len()];
    for &f in &r.face {
        if f != terrainmesh_geometry::raster::NO_FACE {
            seen[f as usize] = true;
        }
    }
    let faces = world
        .faces
        .iter()
        .zip(&seen)
        .filter(|(_, s)| **s)
        .map(|(f, _)| *f)
        .collect();
    TriMesh::new(cam, faces)
}

struct Strategy {
    key: &'static str,
    merge: Box<dyn MergeStrategy>,
    merge_ms: Vec<f64>,
    duplicates: usize,
    /// Per merged keyframe: the fraction of its image its own local mesh covers that the
    /// map does not, right after the merge (holes the stitch left).
    holes: Vec<f64>,
    /// The paper merge's step counts summed over the flight (`MergeOutcome::Merged`).
    steps: MergeSteps,
}

/// What the paper merge's steps did over a flight, summed over its merged keyframes.
#[derive(Debug, Default, Clone, Copy, serde::Serialize)]
struct MergeSteps {
    removed_local_faces: u64,
    stitched_faces: u64,
    restored_local_faces: u64,
    dropped_island_faces: u64,
    lifted_pits: u64,
}

/// Fraction of pixels covered by `local` (camera frame) but not by `world` seen from
/// the same camera.
fn hole_fraction(
    world: &TriMesh,
    local: &TriMesh,
    k: &terrainmesh_geometry::Intrinsics,
    pose: &Pose,
) -> f64 {
    let (_, a) = render_in_camera(world, k, pose);
    let b = terrainmesh_geometry::raster::rasterize(k, local);
    let covered = b
        .face
        .iter()
        .filter(|f| **f != terrainmesh_geometry::raster::NO_FACE)
        .count();
    let holes = a
        .face
        .iter()
        .zip(&b.face)
        .filter(|(m, l)| {
            **m == terrainmesh_geometry::raster::NO_FACE
                && **l != terrainmesh_geometry::raster::NO_FACE
        })
        .count();
    holes as f64 / covered.max(1) as f64
}

/// Chamfer (m^2) between points of the rendered depth (what the camera sees of the map:
/// `samples` pixels drawn uniformly, unprojected) and the ground-truth samples.
fn rendered_surface_chamfer(
    k: &terrainmesh_geometry::Intrinsics,
    raster: &terrainmesh_geometry::raster::Raster,
    gts: &GroundTruthSamples,
    s: &EvalSettings,
) -> Result<f64> {
    use rand::{Rng, SeedableRng};
    let drawn: Vec<usize> = (0..raster.depth_m.len())
        .filter(|&i| raster.depth_m[i] > 0.0)
        .collect();
    if drawn.is_empty() {
        bail!("the map covers no pixel of this keyframe");
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(s.seed);
    let w = raster.width as usize;
    let points: Vec<[f64; 3]> = (0..s.samples)
        .map(|_| {
            let i = drawn[rng.random_range(0..drawn.len())];
            let (u, v) = ((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
            let p = k.unproject(u, v, raster.depth_m[i] as f64);
            [p.x, p.y, p.z]
        })
        .collect();
    Ok(
        terrainmesh_geometry::metrics::point_metrics(&points, &gts.points, s.threshold_m)?
            .chamfer_m2,
    )
}

/// Per pixel, how many front-facing surfaces of the map lie within
/// [`DOUBLE_LAYER_DEPTH_GAP`] of the nearest one (black none, green one, yellow two, red
/// three or more): a picture of double layers from one keyframe.
fn layer_image(
    world: &TriMesh,
    k: &terrainmesh_geometry::Intrinsics,
    pose: &Pose,
) -> terrainmesh_geometry::Image<u8> {
    use terrainmesh_geometry::mesh_check::{cross2, depth_in_triangle, triangle_bounds};
    let (cam, nearest) = render_in_camera(world, k, pose);
    let (w, h) = (k.width as usize, k.height as usize);
    let mut count = vec![0u8; w * h];
    let proj: Vec<Option<[f64; 3]>> = cam
        .iter()
        .map(|c| (c.z > 1e-3).then(|| [k.cx + k.fx * c.x / c.z, k.cy + k.fy * c.y / c.z, c.z]))
        .collect();
    for f in &world.faces {
        let [Some(a), Some(b), Some(c)] = f.map(|i| proj[i as usize]) else {
            continue;
        };
        let t = [[a[0], a[1]], [b[0], b[1]], [c[0], c[1]]];
        if !(cross2(t[0], t[1], t[2]) < 0.0) {
            continue;
        }
        let (lo, hi) = triangle_bounds(&t);
        let col_max = (w as f64 - 1.0).max(0.0);
        let row_max = (h as f64 - 1.0).max(0.0);
        let (c0, c1) = (
            lo[0].max(0.0) as usize,
            hi[0].min(col_max).max(0.0) as usize,
        );
        let (r0, r1) = (
            lo[1].max(0.0) as usize,
            hi[1].min(row_max).max(0.0) as usize,
        );
        for r in r0..=r1 {
            for col in c0..=c1 {
                let p = [col as f64 + 0.5, r as f64 + 0.5];
                if let Some(z) = depth_in_triangle(t, [a[2], b[2], c[2]], p) {
                    let zn = nearest.depth_m[r * w + col] as f64;
                    if zn > 0.0 && (z - zn).abs() < DOUBLE_LAYER_DEPTH_GAP * zn {
                        count[r * w + col] = count[r * w + col].saturating_add(1);
                    }
                }
            }
        }
    }
    let palette = [[0, 0, 0], [40, 170, 60], [240, 210, 40], [220, 40, 40]];
    terrainmesh_geometry::Image {
        width: k.width,
        height: k.height,
        channels: 3,
        data: count
            .iter()
            .flat_map(|c| palette[(*c as usize).min(3)])
            .collect(),
    }
}

/// `eval --merge`: see the module docs.
pub fn eval_merge(a: &EvalArgs, every: usize) -> Result<Value> {
    let seq = Sequence::open(&a.dataset, None)
        .with_context(|| format!("opening {}", a.dataset.display()))?;
    check_points(&seq, a.points)?;
    let method = a.methods.first().context("--methods names no method")?;
    let spec = parse_method_spec(method, a.grid)?;
    let refiner = match spec {
        crate::evaluate::MethodSpec::Plain(_) => None,
        _ => Some(std::sync::Arc::new(load_refiner(a.model.as_deref())?)),
    };
    let pipeline = spec.pipeline(refiner.as_ref())?;
    let k = seq.intrinsics;
    let s = EvalSettings {
        seed: a.seed,
        ..Default::default()
    };
    let n = a.max_frames.unwrap_or(usize::MAX).min(seq.frames.len());
    let every = every.max(1);
    let used: Vec<usize> = (0..n).step_by(every).collect();
    if used.len() < 2 {
        bail!(
            "--every {every} leaves {} keyframe(s) of {n}: nothing to merge",
            used.len()
        );
    }
    let merge_config = PaperMergeConfig {
        duplicate_coverage: a.duplicate_coverage,
        fill_holes: !a.no_fill,
        ..Default::default()
    };
    let mut strategies = vec![
        Strategy {
            key: "stacking",
            merge: Box::new(SimpleStacking::default()),
            merge_ms: Vec::new(),
            duplicates: 0,
            holes: Vec::new(),
            steps: MergeSteps::default(),
        },
        Strategy {
            key: "merge",
            merge: Box::new(PaperMerge::new(merge_config)),
            merge_ms: Vec::new(),
            duplicates: 0,
            holes: Vec::new(),
            steps: MergeSteps::default(),
        },
        Strategy {
            key: "merge_no_fuse",
            merge: Box::new(PaperMerge::new(PaperMergeConfig {
                fuse: false,
                ..merge_config
            })),
            merge_ms: Vec::new(),
            duplicates: 0,
            holes: Vec::new(),
            steps: MergeSteps::default(),
        },
    ];
    // Local meshes of the used keyframes, each evaluated in its own frame too.
    let mut per_frame_local = Vec::new();
    // The same in the world: their union is the footprint holes are measured in.
    let mut local_world: Vec<TriMesh> = Vec::new();
    let method_name = if a.ceiling {
        crate::evaluate::ceiling_name(a.grid)
    } else {
        pipeline_name(&spec, refiner.as_deref(), a.grid)
    };
    let ceiling_solver = a
        .ceiling
        .then(|| crate::evaluate::grid_ceiling_solver(&k, a.grid))
        .transpose()?;
    let pb = crate::progress::bar(used.len(), "reconstructing and merging");
    for (j, &i) in used.iter().enumerate() {
        pb.set_position(j as u64);
        let (points, sigma) =
            seq.keypoints(i, a.points, a.sigma == crate::evaluate::SigmaUse::Given)?;
        let kf = terrainmesh::drone::local_keyframe(k, seq.rgb(i)?, points, sigma);
        let mut out = pipeline.run(&kf)?;
        let gt = seq.depth(i)?;
        if let Some(solver) = &ceiling_solver {
            // The map of what a perfect grid reconstruction would give (it reads the
            // truth): the fins and holes no method that ships this grid avoids.
            out.mesh = crate::evaluate::grid_ceiling_mesh(solver, &gt)?;
        }
        if let Ok(gts) = GroundTruthSamples::new(&k, &gt, &s) {
            per_frame_local.push(eval_mesh(&k, &out.mesh, &gt, &gts, &s)?.0);
        }
        let pose = seq.frames[i].world_from_camera;
        local_world.push(out.mesh.transformed(&pose));
        for st in &mut strategies {
            let t = Instant::now();
            let outcome = st.merge.add(&Observation {
                mesh_camera_m: &out.mesh,
                world_from_camera: &pose,
                intrinsics: &k,
            });
            st.merge_ms.push(t.elapsed().as_secs_f64() * 1e3);
            st.duplicates += matches!(outcome, MergeOutcome::Duplicate { .. }) as usize;
            if let MergeOutcome::Merged {
                removed_local_faces,
                stitched_faces,
                restored_local_faces,
                dropped_island_faces,
                lifted_pits,
                ..
            } = outcome
            {
                let s = &mut st.steps;
                s.removed_local_faces += removed_local_faces as u64;
                s.stitched_faces += stitched_faces as u64;
                s.restored_local_faces += restored_local_faces as u64;
                s.dropped_island_faces += dropped_island_faces as u64;
                s.lifted_pits += lifted_pits as u64;
            }
            if !matches!(outcome, MergeOutcome::Duplicate { .. }) {
                let world = concat_parts(&st.merge.parts());
                st.holes.push(hole_fraction(&world, &out.mesh, &k, &pose));
            }
        }
    }
    pb.finish_and_clear();
    let meshes: Vec<TriMesh> = strategies
        .iter()
        .map(|st| concat_parts(&st.merge.parts()))
        .collect();
    // Render every global mesh into every keyframe of the flight.
    let mut metrics: Vec<Vec<FrameMetrics>> = vec![Vec::new(); strategies.len()];
    // Chamfer of the surface the view sees (rendered pixels), beside the one of whole
    // visible faces (`FrameMetrics::chamfer_m2`), which counts hidden layers too.
    let mut rendered_chamfer: Vec<Vec<f64>> = vec![Vec::new(); strategies.len()];
    let mut layers: Vec<Vec<f64>> = vec![Vec::new(); strategies.len()];
    let mut skipped = Vec::new();
    // The ground truth in the world, for fins (`TrueSurface`).
    let mut truth_world = Vec::new();
    let pb = crate::progress::bar(n, "rendering the maps into every keyframe");
    for i in 0..n {
        pb.set_position(i as u64);
        let gt = seq.depth(i)?;
        push_truth_points(&mut truth_world, &k, &gt, &seq.frames[i].world_from_camera);
        let gts = match GroundTruthSamples::new(&k, &gt, &s) {
            Ok(g) => g,
            Err(e) => {
                skipped.push(format!("{}: {e}", seq.frames[i].name));
                continue;
            }
        };
        let pose = seq.frames[i].world_from_camera;
        // A keyframe one of the maps does not reach (sparse --every, low altitude) is
        // skipped for all of them, so every strategy is measured on the same keyframes.
        let results: Result<Vec<_>> = meshes
            .iter()
            .map(|mesh| {
                let (fm, raster) =
                    eval_mesh(&k, &visible_in_camera(mesh, &k, &pose), &gt, &gts, &s)?;
                let chamfer = rendered_surface_chamfer(&k, &raster, &gts, &s)?;
                let r = image_overlap(mesh, &k, &pose, 0.05, Some(DOUBLE_LAYER_DEPTH_GAP));
                Ok((fm, chamfer, r.overlap_area_px / (k.width * k.height) as f64))
            })
            .collect();
        match results {
            Ok(results) => {
                for (m, (fm, chamfer, layer)) in results.into_iter().enumerate() {
                    metrics[m].push(fm);
                    rendered_chamfer[m].push(chamfer);
                    layers[m].push(layer);
                }
            }
            Err(e) => skipped.push(format!("{}: {e}", seq.frames[i].name)),
        }
    }
    pb.finish_and_clear();
    // Holes and fins from above.
    let footprint_mesh = concat_meshes(&local_world);
    let grid = TopDownGrid::over_meshes(&[&footprint_mesh], a.topdown_cell_m)?;
    let footprint = top_down_coverage(&footprint_mesh, &grid);
    let truth = TrueSurface::from_points(grid, &truth_world)?;
    let fin_params = FinParams::default();
    let quality: Vec<(HoleReport, Vec<u8>, FinReport, Vec<bool>)> = meshes
        .iter()
        .map(|m| {
            let (h, labels) = holes(&grid, &top_down_coverage(m, &grid), &footprint);
            let (f, is_fin) = fins(m, &truth, &fin_params);
            (h, labels, f, is_fin)
        })
        .collect();
    let mut out = Map::new();
    println!(
        "{}: global maps from {} of {} keyframes (every {every}), rendered into all {}; method {}",
        a.dataset.display(),
        used.len(),
        n,
        metrics[0].len(),
        method_name
    );
    println!(
        "{:<14} {:>8} {:>10} {:>10} {:>9} {:>9} {:>8} {:>9} {:>9} {:>10} {:>10}",
        "strategy",
        "l2 m",
        "Chamfer",
        "Ch faces",
        "worst l2",
        "worst Ch",
        "verts",
        "faces",
        "dups",
        "layer mean",
        "layer max"
    );
    for (m, st) in strategies.iter().enumerate() {
        let mean = FrameMetrics::mean(&metrics[m]);
        let worst_l2 = metrics[m].iter().map(|f| f.l1_m).fold(0.0, f64::max);
        let chamfer =
            rendered_chamfer[m].iter().sum::<f64>() / rendered_chamfer[m].len().max(1) as f64;
        let worst_ch = rendered_chamfer[m].iter().copied().fold(0.0, f64::max);
        let layer_mean = layers[m].iter().sum::<f64>() / layers[m].len().max(1) as f64;
        let layer_max = layers[m].iter().copied().fold(0.0, f64::max);
        let mut ms = st.merge_ms.clone();
        ms.sort_by(f64::total_cmp);
        let topo = check_topology(&meshes[m]);
        println!(
            "{:<14} {:>8.3} {:>10.3} {:>10.3} {:>9.3} {:>9.3} {:>8} {:>9} {:>9} {:>9.2}% {:>9.2}%",
            st.key,
            mean.l1_m,
            chamfer,
            mean.chamfer_m2,
            worst_l2,
            worst_ch,
            meshes[m].vertices.len(),
            meshes[m].faces.len(),
            st.duplicates,
            layer_mean * 100.0,
            layer_max * 100.0
        );
        let mut v = metrics_json(&mean);
        v["chamfer_faces_m2"] = v["chamfer_m2"].clone();
        v["chamfer_m2"] = json!(chamfer);
        v["worst_l1_m"] = json!(worst_l2);
        v["worst_chamfer_m2"] = json!(worst_ch);
        v["vertices"] = json!(meshes[m].vertices.len());
        v["faces"] = json!(meshes[m].faces.len());
        v["duplicates"] = json!(st.duplicates);
        v["double_layer_mean_frac"] = json!(layer_mean);
        v["double_layer_max_frac"] = json!(layer_max);
        v["merge_ms_median"] = json!(ms[ms.len() / 2]);
        v["merge_ms_max"] = json!(ms[ms.len() - 1]);
        v["topology_valid"] = json!(topo.is_valid());
        v["topology"] = json!({
            "degenerate_faces": topo.degenerate_faces.len(),
            "duplicate_faces": topo.duplicate_faces.len(),
            "repeated_directed_edges": topo.repeated_directed_edges.len(),
            "non_manifold_edges": topo.non_manifold_edges.len(),
            "non_manifold_vertices": topo.non_manifold_vertices.len(),
        });
        if !topo.is_valid() {
            println!("  {}: topology {}", st.key, v["topology"]);
        }
        v["own_view_holes_mean_frac"] =
            json!(st.holes.iter().sum::<f64>() / st.holes.len().max(1) as f64);
        v["own_view_holes_max_frac"] = json!(st.holes.iter().copied().fold(0.0, f64::max));
        v["boundary_edges"] = json!(topo.boundary_edges);
        v["holes"] = serde_json::to_value(quality[m].0)?;
        v["fins"] = serde_json::to_value(quality[m].2)?;
        v["merge_steps"] = serde_json::to_value(st.steps)?;
        out.insert(st.key.into(), v);
    }
    println!(
        "from above ({} m cells; fins: faces >= {} deg and {} deg steeper than the truth under them; heights: vertices > {} m outside the true {:.1}..{:.1} m)",
        grid.cell_m,
        fin_params.steep_deg,
        fin_params.excess_deg,
        fin_params.height_tolerance_m,
        truth.z_min_m,
        truth.z_max_m
    );
    println!(
        "{:<14} {:>6} {:>9} {:>9} {:>9} {:>9} {:>10} {:>11} {:>9} {:>9} {:>9} {:>9} {:>16}",
        "strategy",
        "holes",
        "hole m2",
        "largest",
        "edge m2",
        "fin faces",
        "fin area %",
        "near wall %",
        "hidden %",
        "outside",
        "hidden",
        "max out m",
        "map z m"
    );
    for (st, (h, _, f, _)) in strategies.iter().zip(&quality) {
        println!(
            "{:<14} {:>6} {:>9.1} {:>9.1} {:>9.1} {:>9} {:>9.3}% {:>10.3}% {:>8.3}% {:>9} {:>9} {:>9.2} {:>7.1}..{:<7.1}",
            st.key,
            h.interior_holes,
            h.interior_hole_area_m2,
            h.largest_interior_hole_m2,
            h.uncovered_edge_area_m2,
            f.fin_faces,
            f.fin_area_frac * 100.0,
            f.fin_area_near_walls_frac * 100.0,
            f.fin_area_hidden_frac * 100.0,
            f.vertices_outside_height_range,
            f.vertices_outside_hidden,
            f.max_outside_height_m,
            f.map_z_min_m,
            f.map_z_max_m
        );
    }
    for st in strategies
        .iter()
        .filter(|st| st.steps.removed_local_faces > 0)
    {
        let s = st.steps;
        println!(
            "{}: cut {} local faces, stitched {}, restored {}, left out {} in islands, lifted {} pits",
            st.key,
            s.removed_local_faces,
            s.stitched_faces,
            s.restored_local_faces,
            s.dropped_island_faces,
            s.lifted_pits
        );
    }
    out.insert("topdown_cell_m".into(), json!(grid.cell_m));
    out.insert("fin_params".into(), serde_json::to_value(fin_params)?);
    out.insert(
        "footprint_area_m2".into(),
        json!(quality.first().map_or(0.0, |q| q.0.footprint_area_m2)),
    );
    let local = FrameMetrics::mean(&per_frame_local);
    println!(
        "per-frame local meshes of the used keyframes: l2 {:.3} m, Chamfer {:.3}",
        local.l1_m, local.chamfer_m2
    );
    let change = |key: &str| -> f64 {
        let c = |k: &str| out[k]["chamfer_m2"].as_f64().unwrap_or(f64::NAN);
        c(key) / c("stacking") - 1.0
    };
    let merge_change = change("merge");
    let no_fuse_change = change("merge_no_fuse");
    println!(
        "Chamfer vs stacking: merge {:+.1} %, merge without fusion (the paper) {:+.1} %",
        merge_change * 100.0,
        no_fuse_change * 100.0
    );
    out.insert("per_frame_local".into(), metrics_json(&local));
    out.insert("chamfer_change_merge".into(), json!(merge_change));
    out.insert("chamfer_change_merge_no_fuse".into(), json!(no_fuse_change));
    out.insert("every".into(), json!(every));
    out.insert("duplicate_coverage".into(), json!(a.duplicate_coverage));
    out.insert("fill_holes".into(), json!(!a.no_fill));
    out.insert("keyframes_used".into(), json!(used.len()));
    out.insert("frames_rendered".into(), json!(metrics[0].len()));
    out.insert("method".into(), json!(&method_name));
    out.insert("points".into(), json!(a.points));
    out.insert("dataset".into(), json!(a.dataset.display().to_string()));
    if !skipped.is_empty() {
        println!(
            "{} keyframes skipped (a map covers none of them, or no ground truth)",
            skipped.len()
        );
    }
    out.insert("skipped".into(), json!(skipped));
    let result = Value::Object(out);
    if let Some(p) = &a.json {
        std::fs::write(p, serde_json::to_string_pretty(&result)?)?;
    }
    if let Some(dir) = &a.figures {
        std::fs::create_dir_all(dir)?;
        for (m, st) in strategies.iter().enumerate() {
            let png = terrainmesh_merger::http::preview_png(
                &meshes[m],
                1024,
                terrainmesh_geometry::gltf::GlbColor::Rgb,
            );
            if let Ok(png) = png {
                std::fs::write(dir.join(format!("map_{}.png", st.key)), png)?;
            }
            std::fs::write(dir.join(format!("map_{}.obj", st.key)), meshes[m].to_obj())?;
        }
        // Layers seen from a few keyframes of the flight.
        let mut rows = Vec::new();
        for i in (0..n)
            .step_by((n / a.figure_frames.max(1)).max(1))
            .take(a.figure_frames)
        {
            let pose = seq.frames[i].world_from_camera;
            let rgb = seq.rgb(i)?;
            let layers: Vec<_> = meshes.iter().map(|m| layer_image(m, &k, &pose)).collect();
            let mut panels: Vec<(&str, &terrainmesh_geometry::Image<u8>)> = vec![("RGB", &rgb)];
            for (st, img) in strategies.iter().zip(&layers) {
                panels.push((st.key, img));
            }
            rows.push(terrainmesh_dataset::viz::panel_row(&panels));
        }
        let panels: Vec<_> = strategies
            .iter()
            .zip(&quality)
            .zip(&meshes)
            .map(|((st, (_, labels, _, is_fin)), m)| {
                (st.key, holes_image(&grid, labels, m, is_fin))
            })
            .collect();
        let refs: Vec<(&str, &terrainmesh_geometry::Image<u8>)> =
            panels.iter().map(|(k, i)| (*k, i)).collect();
        let path = dir.join("holes.png");
        terrainmesh_dataset::io::write_rgb(&path, &terrainmesh_dataset::viz::panel_row(&refs))?;
        eprintln!(
            "figures: {} (from above, north up: grey map, red interior holes, orange footprint left at the edges, blue fins)",
            path.display()
        );
        let path = dir.join("layers.png");
        terrainmesh_dataset::io::write_rgb(&path, &terrainmesh_dataset::viz::stack_rows(&rows))?;
        eprintln!(
            "figures: {} (surfaces within 5 % of the nearest: black 0, green 1, yellow 2, red 3+), map_*.png",
            path.display()
        );
    }
    Ok(result)
}

/// One mesh of several (vertices renumbered).
fn concat_meshes(meshes: &[TriMesh]) -> TriMesh {
    let mut out = TriMesh::default();
    for m in meshes {
        let base = out.vertices.len() as u32;
        out.vertices.extend_from_slice(&m.vertices);
        out.faces
            .extend(m.faces.iter().map(|f| f.map(|i| i + base)));
    }
    out
}

fn pipeline_name(
    spec: &crate::evaluate::MethodSpec,
    refiner: Option<&terrainmesh_refine::Refiner>,
    grid: usize,
) -> String {
    spec.name(refiner.map_or(grid, |r| r.contract().grid_n))
}
