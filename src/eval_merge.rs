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

/// The part of a world mesh a camera sees, in its frame: the faces that win a pixel of
/// its z-buffer (the depth metrics render it; the Chamfer distance samples its surface,
/// which must not include the rest of the map).
fn visible_in_camera(
    world: &TriMesh,
    k: &terrainmesh_geometry::Intrinsics,
    world_from_camera: &Pose,
) -> TriMesh {
    let cam: Vec<_> = world
        .vertices
        .iter()
        .map(|v| world_from_camera.camera_from_world(v))
        .collect();
    let mut r = terrainmesh_geometry::raster::Raster::new(k.width, k.height);
    terrainmesh_geometry::raster::rasterize_into(k, &cam, &world.faces, &mut r);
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
    let mut strategies = vec![
        Strategy {
            key: "stacking",
            merge: Box::new(SimpleStacking::default()),
            merge_ms: Vec::new(),
            duplicates: 0,
        },
        Strategy {
            key: "merge",
            merge: Box::new(PaperMerge::new(PaperMergeConfig::default())),
            merge_ms: Vec::new(),
            duplicates: 0,
        },
        Strategy {
            key: "merge_no_fuse",
            merge: Box::new(PaperMerge::new(PaperMergeConfig {
                fuse: false,
                ..Default::default()
            })),
            merge_ms: Vec::new(),
            duplicates: 0,
        },
    ];
    // Local meshes of the used keyframes, each evaluated in its own frame too.
    let mut per_frame_local = Vec::new();
    let pb = crate::progress::bar(used.len(), "reconstructing and merging");
    for (j, &i) in used.iter().enumerate() {
        pb.set_position(j as u64);
        let (points, sigma) =
            seq.keypoints(i, a.points, a.sigma == crate::evaluate::SigmaUse::Given)?;
        let kf = terrainmesh::drone::local_keyframe(k, seq.rgb(i)?, points, sigma);
        let out = pipeline.run(&kf)?;
        let gt = seq.depth(i)?;
        if let Ok(gts) = GroundTruthSamples::new(&k, &gt, &s) {
            per_frame_local.push(eval_mesh(&k, &out.mesh, &gt, &gts, &s)?.0);
        }
        let pose = seq.frames[i].world_from_camera;
        for st in &mut strategies {
            let t = Instant::now();
            let outcome = st.merge.add(&Observation {
                mesh_camera_m: &out.mesh,
                world_from_camera: &pose,
                intrinsics: &k,
            });
            st.merge_ms.push(t.elapsed().as_secs_f64() * 1e3);
            st.duplicates += matches!(outcome, MergeOutcome::Duplicate { .. }) as usize;
        }
    }
    pb.finish_and_clear();
    let meshes: Vec<TriMesh> = strategies
        .iter()
        .map(|st| concat_parts(&st.merge.parts()))
        .collect();
    // Render every global mesh into every keyframe of the flight.
    let mut metrics: Vec<Vec<FrameMetrics>> = vec![Vec::new(); strategies.len()];
    let mut layers: Vec<Vec<f64>> = vec![Vec::new(); strategies.len()];
    let mut skipped = Vec::new();
    let pb = crate::progress::bar(n, "rendering the maps into every keyframe");
    for i in 0..n {
        pb.set_position(i as u64);
        let gt = seq.depth(i)?;
        let gts = match GroundTruthSamples::new(&k, &gt, &s) {
            Ok(g) => g,
            Err(e) => {
                skipped.push(format!("{}: {e}", seq.frames[i].name));
                continue;
            }
        };
        let pose = seq.frames[i].world_from_camera;
        for (m, mesh) in meshes.iter().enumerate() {
            let (fm, _) = eval_mesh(&k, &visible_in_camera(mesh, &k, &pose), &gt, &gts, &s)?;
            metrics[m].push(fm);
            let r = image_overlap(mesh, &k, &pose, 0.05, Some(DOUBLE_LAYER_DEPTH_GAP));
            layers[m].push(r.overlap_area_px / (k.width * k.height) as f64);
        }
    }
    pb.finish_and_clear();
    let mut out = Map::new();
    println!(
        "{}: global maps from {} of {} keyframes (every {every}), rendered into all {}; method {}",
        a.dataset.display(),
        used.len(),
        n,
        metrics[0].len(),
        pipeline_name(&spec, refiner.as_deref(), a.grid)
    );
    println!(
        "{:<14} {:>8} {:>10} {:>9} {:>9} {:>8} {:>9} {:>9} {:>10} {:>10}",
        "strategy",
        "l2 m",
        "Chamfer",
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
        let worst_ch = metrics[m].iter().map(|f| f.chamfer_m2).fold(0.0, f64::max);
        let layer_mean = layers[m].iter().sum::<f64>() / layers[m].len().max(1) as f64;
        let layer_max = layers[m].iter().copied().fold(0.0, f64::max);
        let mut ms = st.merge_ms.clone();
        ms.sort_by(f64::total_cmp);
        let topo = check_topology(&meshes[m]);
        println!(
            "{:<14} {:>8.3} {:>10.3} {:>9.3} {:>9.3} {:>8} {:>9} {:>9} {:>9.2}% {:>9.2}%",
            st.key,
            mean.l1_m,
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
        v["boundary_edges"] = json!(topo.boundary_edges);
        out.insert(st.key.into(), v);
    }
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
    out.insert("keyframes_used".into(), json!(used.len()));
    out.insert("frames_rendered".into(), json!(metrics[0].len()));
    out.insert(
        "method".into(),
        json!(pipeline_name(&spec, refiner.as_deref(), a.grid)),
    );
    out.insert("points".into(), json!(a.points));
    out.insert("dataset".into(), json!(a.dataset.display().to_string()));
    out.insert("skipped".into(), json!(skipped));
    let result = Value::Object(out);
    if let Some(p) = &a.json {
        std::fs::write(p, serde_json::to_string_pretty(&result)?)?;
    }
    if let Some(dir) = &a.figures {
        std::fs::create_dir_all(dir)?;
        for (m, st) in strategies.iter().enumerate() {
            let png = terrainmesh_merger::http::preview_png(&meshes[m], 1024);
            if let Ok(png) = png {
                std::fs::write(dir.join(format!("map_{}.png", st.key)), png)?;
            }
        }
    }
    Ok(result)
}

fn pipeline_name(
    spec: &crate::evaluate::MethodSpec,
    refiner: Option<&terrainmesh_refine::Refiner>,
    grid: usize,
) -> String {
    spec.name(refiner.map_or(grid, |r| r.contract().grid_n))
}
