//! `terrainmesh eval-frame` and `terrainmesh eval`.

use anyhow::{Context, Result, bail};
use serde_json::{Map, Value, json};
use std::path::Path;
use terrainmesh_dataset::layout::{Sequence, SingleFrame};
use terrainmesh_dataset::io::sparse_points;
use terrainmesh_geometry::metrics::{EvalSettings, FrameMetrics, GroundTruthSamples, evaluate_mesh};
use terrainmesh_geometry::raster::Raster;
use terrainmesh_geometry::reconstruct::{Method, Reconstructor};
use terrainmesh_geometry::{DepthImage, Intrinsics, TriMesh};

/// Metrics as the JSON object of one method.
pub fn metrics_json(m: &FrameMetrics) -> Value {
    json!({
        "l1_m": m.l1_m,
        "rmse_m": m.rmse_m,
        "abs_rel": m.abs_rel,
        "sq_rel": m.sq_rel,
        "chamfer_m2": m.chamfer_m2,
        "accuracy_m": m.accuracy_m,
        "completeness_m": m.completeness_m,
        "precision": m.precision,
        "recall": m.recall,
        "fscore": m.fscore,
        "coverage": m.coverage,
    })
}

/// One row of the paper-style table.
pub fn table_row(name: &str, m: &FrameMetrics) -> String {
    format!(
        "{name:<12} {:>8.3} {:>8.3} {:>8.4} {:>8.3} {:>10.3} {:>8.3} {:>8.3} {:>7.3} {:>7.3} {:>7.3} {:>7.3}",
        m.l1_m,
        m.rmse_m,
        m.abs_rel,
        m.sq_rel,
        m.chamfer_m2,
        m.accuracy_m,
        m.completeness_m,
        m.precision,
        m.recall,
        m.fscore,
        m.coverage
    )
}

pub fn table_header() -> String {
    format!(
        "{:<12} {:>8} {:>8} {:>8} {:>8} {:>10} {:>8} {:>8} {:>7} {:>7} {:>7} {:>7}",
        "method", "l2/AbsD", "RMSE", "AbsRel", "SqRel", "l3/Cham", "Acc", "Comp", "Prec", "Recall", "F", "cover"
    )
}

/// Evaluates one camera-frame mesh.
pub fn eval_mesh(
    k: &Intrinsics,
    mesh: &TriMesh,
    gt: &DepthImage,
    gts: &GroundTruthSamples,
    s: &EvalSettings,
) -> Result<(FrameMetrics, Raster)> {
    Ok(evaluate_mesh(k, mesh, gt, gts, s)?)
}

pub struct EvalFrameArgs<'a> {
    pub dir: &'a Path,
    pub intrinsics: Intrinsics,
    pub json: bool,
    pub seed: u64,
}

/// `eval-frame DIR`: SD-tri and Init at 576 / 1024 / 2025 vertices on one frame, plus the
/// authors' refined mesh when the folder has `refined_mesh/refine_depth.obj`.
pub fn eval_frame(a: &EvalFrameArgs) -> Result<Value> {
    let frame = SingleFrame::open(a.dir).with_context(|| format!("reading the frame in {}", a.dir.display()))?;
    let k = a.intrinsics;
    if frame.rgb.width != k.width || frame.rgb.height != k.height {
        bail!(
            "image is {}x{} but the camera is {}x{}: pass --width/--height",
            frame.rgb.width,
            frame.rgb.height,
            k.width,
            k.height
        );
    }
    let points = sparse_points(&frame.sparse_m);
    let s = EvalSettings {
        seed: a.seed,
        ..Default::default()
    };
    let gts = GroundTruthSamples::new(&k, &frame.depth_m, &s)?;
    let mut rec = Reconstructor::new();
    let mut out = Map::new();
    let mut rows = Vec::new();
    for method in [Method::SdTri, Method::Init { grid_n: 24 }, Method::Init { grid_n: 32 }, Method::Init { grid_n: 45 }] {
        let mesh = rec.run(method, &k, &points)?;
        let (m, _) = eval_mesh(&k, &mesh, &frame.depth_m, &gts, &s)?;
        rows.push(table_row(&method.name(), &m));
        out.insert(method.name(), metrics_json(&m));
    }
    let refined = a.dir.join("refined_mesh").join("refine_depth.obj");
    if refined.is_file() {
        let text = std::fs::read_to_string(&refined)?;
        let mesh = TriMesh::from_obj(&text)?;
        let (m, _) = eval_mesh(&k, &mesh, &frame.depth_m, &gts, &s)?;
        rows.push(table_row("authors", &m));
        let mut v = metrics_json(&m);
        v["source"] = json!(refined.display().to_string());
        out.insert("authors_refined".into(), v);
    }
    let result = Value::Object(out);
    if a.json {
        println!("{}", serde_json::to_string_pretty(&result)?);
    } else {
        println!("{} sparse points, frame {}", points.len(), a.dir.display());
        println!("{}", table_header());
        for r in rows {
            println!("{r}");
        }
    }
    Ok(result)
}

/// Which sparse point folder to use for `points` in a sequence.
pub fn check_points(seq: &Sequence, points: usize) -> Result<()> {
    if !seq.sparse_counts.contains(&points) {
        bail!(
            "{} has no Pcds_{points}/ (has {:?})",
            seq.root.display(),
            seq.sparse_counts
        );
    }
    Ok(())
}
