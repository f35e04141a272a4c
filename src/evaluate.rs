//! `terrainmesh eval-frame` and `terrainmesh eval`.

use anyhow::{Context, Result, bail};
use serde_json::{Map, Value, json};
use std::path::Path;
use terrainmesh_dataset::io::sparse_points;
use terrainmesh_dataset::layout::{Sequence, SingleFrame};
use terrainmesh_geometry::guard::RefineGuard;
use terrainmesh_geometry::keypoint_correction::{KeypointCorrection, MAX_CANDIDATES};
use terrainmesh_geometry::metrics::{
    EvalSettings, FrameMetrics, GroundTruthSamples, evaluate_mesh,
};
use terrainmesh_geometry::raster::Raster;
use terrainmesh_geometry::reconstruct::Method;
use terrainmesh_geometry::semantics::{IouCounts, nearest_class, one_hot};
use terrainmesh_geometry::{DepthImage, Image, Intrinsics, TriMesh, classes};
use terrainmesh_reconstruct::pipeline::{Pipeline, Semantics};
use terrainmesh_refine::{OnnxModel, Segmenter};

/// Per-class IoU as JSON: `ground`, `vegetation`, `building`, `road` for the classes the
/// ground truth has, and `miou` over them.
pub fn iou_json(c: &IouCounts) -> Value {
    let mut m = Map::new();
    for (i, v) in c.iou().into_iter().enumerate() {
        if let Some(v) = v {
            m.insert(classes::NAMES[i].into(), json!(v));
        }
    }
    if let Some(v) = c.miou() {
        m.insert("miou".into(), json!(v));
    }
    Value::Object(m)
}

/// The pixel counts behind an IoU (per class id 0-4), so that flights can be pooled.
pub fn iou_pixels_json(c: &IouCounts) -> Value {
    json!({"intersection": c.intersection, "union": c.union, "truth": c.truth})
}

/// The mesh's label image (per-pixel argmax of its interpolated class scores) when it has
/// class scores.
pub fn mesh_labels(raster: &Raster, mesh: &TriMesh) -> Option<Image<u8>> {
    mesh.class_scores
        .as_ref()
        .map(|s| raster.label_image(&mesh.faces, s))
}

/// `--segmenter`: the committed segmenter (`default`), none (`none`) or a file.
pub fn load_segmenter(arg: &str) -> Result<Option<std::sync::Arc<Segmenter>>> {
    let cfg = terrainmesh_refine::BackendConfig::default();
    Ok(match arg {
        "none" => None,
        "default" => Some(std::sync::Arc::new(Segmenter::default_model(cfg)?)),
        path => Some(std::sync::Arc::new(Segmenter::from_file(
            Path::new(path),
            cfg,
        )?)),
    })
}

/// The authors' refined mesh with its labels: geometry from `refine_depth.obj`, per-vertex
/// classes read from `refine_semantic.obj`'s texture (each vertex's texture coordinate,
/// the nearest class colour), as one-hot class scores.
pub fn authors_semantic_mesh(dir: &Path) -> Result<TriMesh> {
    let geometry = std::fs::read_to_string(dir.join("refine_depth.obj"))?;
    let mut mesh = TriMesh::from_obj(&geometry)?;
    let semantic_path = dir.join("refine_semantic.obj");
    let semantic = std::fs::read_to_string(&semantic_path)
        .with_context(|| format!("reading {}", semantic_path.display()))?;
    let labelled = TriMesh::from_obj(&semantic)?;
    if labelled.vertices.len() != mesh.vertices.len()
        || labelled
            .vertices
            .iter()
            .zip(&mesh.vertices)
            .any(|(a, b)| (a - b).norm() > 1e-3)
    {
        bail!("refine_semantic.obj and refine_depth.obj have different vertices");
    }
    let texture = terrainmesh_dataset::io::read_rgb(&dir.join("refine_semantic_0.png"))?;
    let uv = TriMesh::obj_vertex_texcoords(&semantic)?;
    let scores = uv
        .iter()
        .map(|t| match t {
            Some([u, v]) => {
                // OBJ's v runs upwards; the image's rows downwards.
                let c = ((u * texture.width as f64).floor() as i64)
                    .clamp(0, texture.width as i64 - 1) as usize;
                let r = (((1.0 - v) * texture.height as f64).floor() as i64)
                    .clamp(0, texture.height as i64 - 1) as usize;
                let i = (r * texture.width as usize + c) * 3;
                one_hot(nearest_class([
                    texture.data[i],
                    texture.data[i + 1],
                    texture.data[i + 2],
                ]))
            }
            None => one_hot(classes::UNKNOWN),
        })
        .collect();
    mesh.class_scores = Some(scores);
    Ok(mesh)
}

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
        "{name:<14} {:>8.3} {:>8.3} {:>8.4} {:>8.3} {:>10.3} {:>8.3} {:>8.3} {:>7.3} {:>7.3} {:>7.3} {:>7.3}",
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
        "{:<14} {:>8} {:>8} {:>8} {:>8} {:>10} {:>8} {:>8} {:>7} {:>7} {:>7} {:>7}",
        "method",
        "l2/AbsD",
        "RMSE",
        "AbsRel",
        "SqRel",
        "l3/Cham",
        "Acc",
        "Comp",
        "Prec",
        "Recall",
        "F",
        "cover"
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
    /// Refinement model (default: the committed one).
    pub model: Option<&'a Path>,
    /// 2D segmenter: `default`, `none` or a file.
    pub segmenter: &'a str,
    /// The image ablation (`--image`).
    pub image: ImageUse,
    /// Guard settings other than the shipped ones (`--guard-*`).
    pub guard: &'a GuardOverrides,
}

/// `eval-frame DIR`: SD-tri, Init at 576 / 1024 / 2025 vertices and the learned
/// refinement (`refine` with the guard, as the workers ship it, and `refine_raw`
/// without it; with the model id and the method the pipeline reported) on one frame,
/// all through the workers' pipeline, plus the authors' refined mesh when the folder has `refined_mesh/refine_depth.obj`.
pub fn eval_frame(a: &EvalFrameArgs) -> Result<Value> {
    let frame = SingleFrame::open(a.dir)
        .with_context(|| format!("reading the frame in {}", a.dir.display()))?;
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
    let mut out = Map::new();
    let mut rows = Vec::new();
    let refiner = std::sync::Arc::new(load_refiner(a.model)?);
    let segmenter = load_segmenter(a.segmenter)?;
    let kf = terrainmesh::drone::local_keyframe(k, a.image.apply(&frame.rgb), points.clone(), None);
    let mut seg_2d = None;
    let init = |grid_n| MethodSpec::Plain(Method::Init { grid_n });
    let sem_refine = segmenter.as_ref().is_some_and(|s| s.has_sem_refine());
    for spec in [
        MethodSpec::Plain(Method::SdTri),
        init(24),
        init(32),
        init(45),
        MethodSpec::Plain(Method::InitTri { grid_n: 32 }),
        MethodSpec::Refine,
        MethodSpec::RefineRaw,
        MethodSpec::SemRefine,
    ] {
        if spec == MethodSpec::SemRefine && !sem_refine {
            continue;
        }
        let guard = spec.guard().map(|g| a.guard.apply(g));
        let pipeline = spec.pipeline_with_segmenter(Some(&refiner), guard, segmenter.as_ref())?;
        let outp = pipeline.run(&kf)?;
        let (m, raster) = eval_mesh(&k, &outp.mesh, &frame.depth_m, &gts, &s)?;
        let key = spec.json_key();
        rows.push(table_row(&key, &m));
        let mut v = metrics_json(&m);
        if let Some(gt) = &frame.labels {
            if let Some(labels) = mesh_labels(&raster, &outp.mesh) {
                let mut c = IouCounts::default();
                c.add(&labels, gt)?;
                v["iou"] = iou_json(&c);
            }
            if let (None, Some(l)) = (&seg_2d, &outp.class_logits) {
                let mut c = IouCounts::default();
                c.add(&l.label_image(k.width, k.height), gt)?;
                seg_2d = Some(json!({"iou": iou_json(&c), "model": outp.segmenter_id}));
            }
        }
        if matches!(
            spec,
            MethodSpec::Refine | MethodSpec::RefineRaw | MethodSpec::SemRefine
        ) {
            v["model"] = json!(refiner.model_id());
            v["method"] = json!(outp.method);
        }
        out.insert(key, v);
    }
    if let Some(v) = seg_2d {
        out.insert("seg_2d".into(), v);
    }
    let refined = a.dir.join("refined_mesh").join("refine_depth.obj");
    if refined.is_file() {
        let text = std::fs::read_to_string(&refined)?;
        let mesh = TriMesh::from_obj(&text)?;
        let (m, raster) = eval_mesh(&k, &mesh, &frame.depth_m, &gts, &s)?;
        rows.push(table_row("authors", &m));
        let mut v = metrics_json(&m);
        v["source"] = json!(refined.display().to_string());
        let dir = a.dir.join("refined_mesh");
        if let (Some(gt), true) = (&frame.labels, dir.join("refine_semantic.obj").is_file()) {
            let labelled = authors_semantic_mesh(&dir)?;
            if let Some(labels) = mesh_labels(&raster, &labelled) {
                let mut c = IouCounts::default();
                c.add(&labels, gt)?;
                v["iou"] = iou_json(&c);
            }
        }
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
        if let Value::Object(o) = &result {
            for (name, v) in o {
                if let Some(iou) = v.get("iou") {
                    println!("IoU {name:<16} {iou}");
                }
            }
        }
    }
    Ok(result)
}

/// Calibration only (`training/calibrate_guard.py`): `refine` runs with these instead of
/// the shipped guard's settings; none given is the shipped guard.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct GuardOverrides {
    /// Calibration only (`training/calibrate_guard.py`): the frame rule ratio (`inf` turns
    /// the rule off).
    #[arg(long)]
    pub guard_max_ratio: Option<f64>,
    /// Calibration only: with sigmas, keep init when the refined keypoint residual exceeds
    /// init's by more than this many median relative sigmas (`inf` off).
    #[arg(long)]
    pub guard_sigma_excess_max: Option<f64>,
    /// Calibration only: the anchoring threshold (relative depth; 0 turns anchoring off).
    #[arg(long)]
    pub guard_anchor_rel: Option<f64>,
    /// Calibration only: the anchoring neighbourhood in grid spacings.
    #[arg(long)]
    pub guard_anchor_radius: Option<f64>,
    /// Calibration only: also anchor vertices whose keypoints init fits within this and
    /// the refinement fits worse (0 off).
    #[arg(long)]
    pub guard_anchor_worse_rel: Option<f64>,
    /// Calibration only: the worse rule applies only to keyframes whose init median
    /// keypoint residual is at most this (`inf`: every keyframe).
    #[arg(long)]
    pub guard_anchor_worse_gate_rel: Option<f64>,
    /// Calibration only: the worse rule's gate also asks the held-out keypoints (`true` or
    /// `false`).
    #[arg(long)]
    pub guard_anchor_worse_held_out: Option<bool>,
    /// Calibration only: anchor a keypoint-less vertex when its grid neighbours with
    /// keypoints were all anchored with init fitting within this (0 off).
    #[arg(long)]
    pub guard_anchor_fill_rel: Option<f64>,
    /// Calibration only: despiking moves a vertex of every face stretched beyond this many
    /// times its initialized projected area to its neighbours' mean (`inf` off).
    #[arg(long)]
    pub guard_despike_max_stretch: Option<f64>,
    /// Calibration only: the keypoint correction's candidate prior weights, up to four
    /// comma-separated (`off` turns the correction off).
    #[arg(long, value_parser = parse_correction_weights)]
    pub guard_correct_weights: Option<[f64; MAX_CANDIDATES]>,
    /// Calibration only: how many of the five cross-validation folds score each
    /// candidate (1 to 5).
    #[arg(long, value_parser = parse_correction_folds)]
    pub guard_correct_folds: Option<usize>,
}

fn parse_correction_folds(s: &str) -> Result<usize, String> {
    use terrainmesh_geometry::keypoint_correction::FOLDS;
    match s.parse::<usize>() {
        Ok(n) if (1..=FOLDS).contains(&n) => Ok(n),
        _ => Err(format!("1 to {FOLDS} folds, got {s:?}")),
    }
}

fn parse_correction_weights(s: &str) -> Result<[f64; MAX_CANDIDATES], String> {
    let mut weights = KeypointCorrection::OFF.prior_weights;
    if s == "off" {
        return Ok(weights);
    }
    let given: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>().map_err(|e| format!("{x:?}: {e}")))
        .collect::<Result<_, _>>()?;
    if given.len() > MAX_CANDIDATES || given.iter().any(|w| !(w.is_finite() && *w > 0.0)) {
        return Err(format!(
            "1 to {MAX_CANDIDATES} finite positive weights, or off; got {s:?}"
        ));
    }
    weights[..given.len()].copy_from_slice(&given);
    Ok(weights)
}

impl GuardOverrides {
    /// `g` with every given setting replaced.
    pub fn apply(&self, mut g: RefineGuard) -> RefineGuard {
        g.max_ratio = self.guard_max_ratio.unwrap_or(g.max_ratio);
        g.sigma_excess_max = self.guard_sigma_excess_max.unwrap_or(g.sigma_excess_max);
        let r = &mut g.anchoring;
        r.rel = self.guard_anchor_rel.unwrap_or(r.rel);
        r.radius_spacings = self.guard_anchor_radius.unwrap_or(r.radius_spacings);
        r.worse_rel = self.guard_anchor_worse_rel.unwrap_or(r.worse_rel);
        r.worse_gate_rel = self.guard_anchor_worse_gate_rel.unwrap_or(r.worse_gate_rel);
        r.worse_gate_held_out = self
            .guard_anchor_worse_held_out
            .unwrap_or(r.worse_gate_held_out);
        r.fill_rel = self.guard_anchor_fill_rel.unwrap_or(r.fill_rel);
        g.despiking.max_stretch = self
            .guard_despike_max_stretch
            .unwrap_or(g.despiking.max_stretch);
        let c = &mut g.correction;
        c.prior_weights = self.guard_correct_weights.unwrap_or(c.prior_weights);
        c.scored_folds = self.guard_correct_folds.unwrap_or(c.scored_folds);
        g
    }
}

/// Arguments of `terrainmesh eval`.
#[derive(clap::Args, Debug, Clone)]
pub struct EvalArgs {
    /// Sequence folder in the TerrainMesh layout.
    #[arg(long)]
    pub dataset: std::path::PathBuf,
    /// Methods: `sdtri`, `init` (grid from `--grid`), `init_N` (N vertices), `init_tri` /
    /// `init_tri_N` (the same with the SD-tri prior), `refine` (the init the model was
    /// trained on, on its grid, then the learned refinement and the guard), `refine_raw`
    /// (without the guard) or `sem_refine`.
    #[arg(long, value_delimiter = ',', default_value = "sdtri,init")]
    pub methods: Vec<String>,
    /// Refinement model for `refine` (default: the committed model).
    #[arg(long)]
    pub model: Option<std::path::PathBuf>,
    /// Sparse point count (the `Pcds_N` folder).
    #[arg(long, default_value_t = 1000)]
    pub points: usize,
    /// Grid vertices per side for `init`.
    #[arg(long, default_value_t = 32)]
    pub grid: usize,
    /// Write the results as JSON here.
    #[arg(long)]
    pub json: Option<std::path::PathBuf>,
    /// Write Fig. 8-style PNG figures into this folder.
    #[arg(long)]
    pub figures: Option<std::path::PathBuf>,
    /// How many frames get a figure row.
    #[arg(long, default_value_t = 6)]
    pub figure_frames: usize,
    /// Evaluate at most this many frames (default: all).
    #[arg(long)]
    pub max_frames: Option<usize>,
    /// Seed of the Chamfer surface samples.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Keypoint sigmas: `none` (a drone that sends none) or `given` (the sequence's
    /// `Sigmas_N/`, as a drone that reports them).
    #[arg(long, default_value = "none")]
    pub sigma: SigmaUse,
    /// 2D segmenter of the class scores (`default`, `none` or an ONNX file): with one, every
    /// method's mesh gets class scores and the JSON per-class IoU against `Semantics_5/`
    /// (dataset IoU: pixel counts summed over the frames), plus `seg_2d`, the segmentation
    /// itself: that of the first method's network input, whose depth channels come from
    /// that method's mesh (list a grid method such as `init` first, as a worker's; after
    /// `sdtri`, whose mesh leaves the image outside the points' hull without depth, the
    /// segmentation is worse there).
    #[arg(long, default_value = "default")]
    pub segmenter: String,
    #[command(flatten)]
    pub guard: GuardOverrides,
    /// Evaluate global maps instead: build one per merge strategy (stacking, the paper
    /// merge with and without fusion) from every `--every`-th keyframe with the first of
    /// `--methods`, and render each into every keyframe of the flight.
    #[arg(long)]
    pub merge: bool,
    /// With `--merge`: use every this many keyframes (the paper used about 10 %).
    #[arg(long, default_value_t = 10)]
    pub every: usize,
    /// With `--merge`: the paper merge's duplicate threshold (image fraction the map
    /// already covers).
    #[arg(long, default_value_t = 0.85)]
    pub duplicate_coverage: f64,
    /// With `--merge`: cell of the top-down grid on which holes and fins are measured
    /// (`terrainmesh_geometry::map_quality`), metres.
    #[arg(long, default_value_t = 0.5)]
    pub topdown_cell_m: f64,
    /// With `--merge`: the paper merges without restoring the local faces the stitch
    /// leaves open, closing small holes or zipping cracks (`PaperMergeConfig::fill_holes`
    /// off; an ablation).
    #[arg(long)]
    pub no_fill: bool,
    /// Image ablation: `as-is` (the keyframe's photo) or `grey` (every pixel mid grey, so
    /// the learned stages see only the keypoints and the init mesh: what the image adds is
    /// the difference).
    #[arg(long, default_value = "as-is")]
    pub image: ImageUse,
    /// Also evaluate `grid_ceiling_N`: the `--grid` mesh fitted to the ground-truth depth
    /// itself ([`grid_ceiling_mesh`]), what no method that ships that grid can beat by
    /// much (a diagnostic: it reads the truth). With `--merge`: the maps are merged from
    /// these meshes instead of the method's.
    #[arg(long)]
    pub ceiling: bool,
}

/// Ground-truth pixels sampled for [`grid_ceiling_mesh`]: every this many in each
/// direction.
pub const CEILING_STRIDE_PX: u32 = 4;

/// Laplacian weight of [`grid_ceiling_mesh`]'s solve: a twentieth of the init's, since
/// the dense truth needs no smoothing, only a tie-break for vertices it does not reach.
pub const CEILING_LAPLACIAN_WEIGHT: f64 = 0.025;

/// The `grid_n` grid mesh fitted to the ground-truth depth: the init's least squares in
/// inverse depth over every [`CEILING_STRIDE_PX`]-th valid pixel, with a weak Laplacian.
/// The ceiling of a grid mesh's accuracy at this resolution, for telling what a method
/// loses to the grid from what it loses to its inputs.
/// `solver` is [`grid_ceiling_solver`]'s (built once per camera).
pub fn grid_ceiling_mesh(
    solver: &terrainmesh_geometry::InitSolver,
    gt: &DepthImage,
) -> Result<TriMesh> {
    let mut points = Vec::new();
    for row in (0..gt.height).step_by(CEILING_STRIDE_PX as usize) {
        for col in (0..gt.width).step_by(CEILING_STRIDE_PX as usize) {
            let d = f64::from(gt.pixel(row, col)[0]);
            if d.is_finite() && d > 0.0 {
                points.push(terrainmesh_geometry::SparsePoint {
                    u: f64::from(col) + 0.5,
                    v: f64::from(row) + 0.5,
                    depth_m: d,
                });
            }
        }
    }
    let r = solver.solve(&points)?;
    Ok(TriMesh::new(
        r.vertices_camera_m,
        solver.grid().faces.clone(),
    ))
}

/// The solver of [`grid_ceiling_mesh`]: the `grid_n` grid seen by `k`, with
/// [`CEILING_LAPLACIAN_WEIGHT`].
pub fn grid_ceiling_solver(
    k: &Intrinsics,
    grid_n: usize,
) -> Result<terrainmesh_geometry::InitSolver> {
    let grid = terrainmesh_geometry::GridMesh::new(grid_n, k.width, k.height)?;
    Ok(terrainmesh_geometry::InitSolver::with_weight(
        grid,
        *k,
        CEILING_LAPLACIAN_WEIGHT,
    )?)
}

/// What the evaluated keyframes carry as their image (`--image`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum ImageUse {
    #[default]
    AsIs,
    Grey,
}

impl ImageUse {
    /// The image a keyframe sends under this setting: the photo itself, or one of the
    /// same size with every channel at 128.
    pub fn apply(self, rgb: &Image<u8>) -> Image<u8> {
        match self {
            ImageUse::AsIs => rgb.clone(),
            ImageUse::Grey => Image {
                data: vec![128; rgb.data.len()],
                ..*rgb
            },
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            ImageUse::AsIs => "as-is",
            ImageUse::Grey => "grey",
        }
    }
}

/// Whether the evaluated keyframes carry their keypoints' sigmas.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SigmaUse {
    None,
    Given,
}

/// Parses a method name: `sdtri`, `init`, `init_N`, `init_tri` or `init_tri_N` (N vertices,
/// a square; `--grid` per side without N).
pub fn parse_method(name: &str, grid: usize) -> Result<Method> {
    let side = |count: &str| -> Result<usize> {
        let v: usize = count
            .parse()
            .with_context(|| format!("`{name}`: `{count}` is not a vertex count"))?;
        let n = (v as f64).sqrt().round() as usize;
        if n * n != v {
            bail!("{name}: the vertex count must be a square (576, 1024, 2025)");
        }
        Ok(n)
    };
    Ok(match name {
        "sdtri" => Method::SdTri,
        "init" => Method::Init { grid_n: grid },
        "init_tri" => Method::InitTri { grid_n: grid },
        other => {
            if let Some(count) = other.strip_prefix("init_tri_") {
                Method::InitTri {
                    grid_n: side(count)?,
                }
            } else if let Some(count) = other.strip_prefix("init_") {
                Method::Init {
                    grid_n: side(count)?,
                }
            } else {
                bail!(
                    "unknown method `{other}` (expected sdtri, init, init_N, init_tri or init_tri_N)"
                )
            }
        }
    })
}

/// A method of the command line: a closed-form one or the learned refinement, each run
/// as the workers' pipeline (`terrainmesh_reconstruct::pipeline`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MethodSpec {
    Plain(Method),
    /// Init on the model's grid, then the refinement network with the keypoint guard:
    /// what the workers ship by default.
    Refine,
    /// The same without the guard: the network's own result on every frame.
    RefineRaw,
    /// `Refine`, then Sem Refine (the segmenter's semantic graph-convolution stage labels
    /// the refined mesh and moves its vertices once more): what the workers ship with a
    /// `terrainmesh-segment/2` model. Needs such a segmenter.
    SemRefine,
}

impl MethodSpec {
    pub fn name(&self, grid_n: usize) -> String {
        match self {
            MethodSpec::Plain(m) => m.name(),
            MethodSpec::Refine => format!("refine_{}", grid_n * grid_n),
            MethodSpec::RefineRaw => format!("refine_raw_{}", grid_n * grid_n),
            MethodSpec::SemRefine => format!("sem_refine_{}", grid_n * grid_n),
        }
    }

    /// Key in `eval-frame`'s JSON: the method name, or `refine` / `refine_raw`.
    pub fn json_key(&self) -> String {
        match self {
            MethodSpec::Plain(m) => m.name(),
            MethodSpec::Refine => "refine".into(),
            MethodSpec::RefineRaw => "refine_raw".into(),
            MethodSpec::SemRefine => "sem_refine".into(),
        }
    }

    /// The keypoint guard this method runs with: the calibrated default for `refine`
    /// and `sem_refine`, none for `refine_raw` (and for methods without a refine stage).
    pub fn guard(&self) -> Option<RefineGuard> {
        matches!(self, MethodSpec::Refine | MethodSpec::SemRefine).then(RefineGuard::default)
    }

    /// How this method's meshes get their class scores from a segmenter: Sem Refine for
    /// `sem_refine`, else the 2D segmentation sampled at the vertices (Geo Init, Geo Refine).
    pub fn semantics(&self) -> Semantics {
        match self {
            MethodSpec::SemRefine => Semantics::SemRefine,
            _ => Semantics::Sampled,
        }
    }

    /// [`MethodSpec::pipeline_with_guard`] plus the segmenter's stage (none: no class
    /// scores; `sem_refine` needs one with the Sem Refine stage).
    pub fn pipeline_with_segmenter(
        &self,
        refiner: Option<&std::sync::Arc<terrainmesh_refine::Refiner>>,
        guard: Option<RefineGuard>,
        segmenter: Option<&std::sync::Arc<Segmenter>>,
    ) -> Result<Pipeline> {
        let p = self.pipeline_with_guard(refiner, guard)?;
        Ok(match segmenter {
            Some(s) => p.with_segmentation(s.clone(), self.semantics())?,
            None if *self == MethodSpec::SemRefine => {
                bail!("sem_refine needs a segmenter with the Sem Refine stage (--segmenter)")
            }
            None => p,
        })
    }

    /// The workers' pipeline for this method.
    pub fn pipeline(
        &self,
        refiner: Option<&std::sync::Arc<terrainmesh_refine::Refiner>>,
    ) -> Result<Pipeline> {
        self.pipeline_with_guard(refiner, self.guard())
    }

    /// The same with another guard for the refine stage (calibration).
    pub fn pipeline_with_guard(
        &self,
        refiner: Option<&std::sync::Arc<terrainmesh_refine::Refiner>>,
        guard: Option<RefineGuard>,
    ) -> Result<Pipeline> {
        Ok(match self {
            MethodSpec::Plain(m) => Pipeline::standard(*m),
            MethodSpec::Refine | MethodSpec::RefineRaw | MethodSpec::SemRefine => {
                let Some(r) = refiner else {
                    bail!("refine needs a loaded model");
                };
                Pipeline::refining(r.clone(), guard)
            }
        })
    }
}

/// Parses `sdtri`, `init`, `init_N`, `init_tri`, `init_tri_N`, `refine`, `refine_raw` or
/// `sem_refine`.
pub fn parse_method_spec(name: &str, grid: usize) -> Result<MethodSpec> {
    Ok(match name {
        "refine" => MethodSpec::Refine,
        "refine_raw" => MethodSpec::RefineRaw,
        "sem_refine" => MethodSpec::SemRefine,
        other => MethodSpec::Plain(parse_method(other, grid)?),
    })
}

/// The worker settings of a method name: its init stage, refinement (`model` picks
/// another model file for `refine`) and guard.
pub fn worker_method(
    name: &str,
    model: Option<&Path>,
) -> Result<(
    Method,
    terrainmesh_reconstruct::RefineMode,
    Option<RefineGuard>,
)> {
    use terrainmesh_reconstruct::RefineMode;
    let spec = parse_method_spec(name, 32)?;
    Ok(match spec {
        MethodSpec::Plain(m) => (m, RefineMode::Off, None),
        MethodSpec::Refine | MethodSpec::RefineRaw | MethodSpec::SemRefine => {
            let (bytes, mode) = match model {
                Some(p) => (
                    std::fs::read(p).with_context(|| format!("reading {}", p.display()))?,
                    RefineMode::File(p.to_path_buf()),
                ),
                None => (
                    terrainmesh_refine::DEFAULT_MODEL_ONNX.to_vec(),
                    RefineMode::DefaultModel,
                ),
            };
            let init = terrainmesh_refine::read_contract(&bytes)?.init_method();
            (init, mode, spec.guard())
        }
    })
}

/// `terrainmesh eval`: mean metrics over a sequence's frames, the table, JSON and figures.
pub fn eval_dataset(a: &EvalArgs) -> Result<Value> {
    use terrainmesh_dataset::viz;
    let seq = Sequence::open(&a.dataset, None)
        .with_context(|| format!("opening {}", a.dataset.display()))?;
    check_points(&seq, a.points)?;
    let methods: Vec<MethodSpec> = a
        .methods
        .iter()
        .map(|m| parse_method_spec(m, a.grid))
        .collect::<Result<_>>()?;
    let refiner = if methods.iter().any(|m| {
        matches!(
            m,
            MethodSpec::Refine | MethodSpec::RefineRaw | MethodSpec::SemRefine
        )
    }) {
        Some(std::sync::Arc::new(load_refiner(a.model.as_deref())?))
    } else {
        None
    };
    let segmenter = load_segmenter(&a.segmenter)?;
    let pipelines: Vec<Pipeline> = methods
        .iter()
        .map(|m| {
            m.pipeline_with_segmenter(
                refiner.as_ref(),
                m.guard().map(|g| a.guard.apply(g)),
                segmenter.as_ref(),
            )
        })
        .collect::<Result<_>>()?;
    let mut method_iou = vec![IouCounts::default(); methods.len()];
    let mut seg_2d_iou = IouCounts::default();
    let model_grid = refiner
        .as_ref()
        .map(|r| r.contract().grid_n)
        .unwrap_or(a.grid);
    let names: Vec<String> = methods.iter().map(|m| m.name(model_grid)).collect();
    let k = seq.intrinsics;
    let s = EvalSettings {
        seed: a.seed,
        ..Default::default()
    };
    let n_frames = a.max_frames.unwrap_or(usize::MAX).min(seq.frames.len());
    let mut fallbacks = vec![0usize; methods.len()];
    let mut per_method: Vec<Vec<FrameMetrics>> = vec![Vec::new(); methods.len()];
    let mut skipped = Vec::new();
    let mut figure_rows = Vec::new();
    let mut per_frame = Vec::new();
    let mut ceiling = Vec::new();
    let ceiling_solver = a
        .ceiling
        .then(|| grid_ceiling_solver(&k, a.grid))
        .transpose()?;
    if let Some(dir) = &a.figures {
        std::fs::create_dir_all(dir)?;
    }
    let pb = crate::progress::bar(n_frames, "evaluating");
    for i in 0..n_frames {
        pb.set_position(i as u64);
        let gt = seq.depth(i)?;
        let (points, sigma) = seq
            .keypoints(i, a.points, a.sigma == SigmaUse::Given)
            .context("--sigma given")?;
        let gts = match GroundTruthSamples::new(&k, &gt, &s) {
            Ok(g) => g,
            Err(e) => {
                skipped.push(format!("{}: {e}", seq.frames[i].name));
                continue;
            }
        };
        let mut rasters = Vec::new();
        let mut results = Vec::new();
        let mut frame_labels = Vec::new();
        let mut frame_seg_2d = None;
        let gt_labels = match segmenter {
            Some(_) => seq.semantics(i)?,
            None => None,
        };
        let rgb = seq.rgb(i)?;
        let kf = terrainmesh::drone::local_keyframe(k, a.image.apply(&rgb), points.clone(), sigma);
        let mut frame_methods = Vec::new();
        for (m, (pipeline, name)) in pipelines.iter().zip(&names).enumerate() {
            let r = pipeline
                .run(&kf)
                .map_err(anyhow::Error::from)
                .and_then(|o| {
                    fallbacks[m] += o.method.ends_with("_fallback") as usize;
                    frame_methods.push((o.method.clone(), o.guard));
                    let (metrics, raster) = eval_mesh(&k, &o.mesh, &gt, &gts, &s)?;
                    if gt_labels.is_some() {
                        frame_labels.push(mesh_labels(&raster, &o.mesh));
                        if frame_seg_2d.is_none() {
                            frame_seg_2d = o
                                .class_logits
                                .as_ref()
                                .map(|l| l.label_image(k.width, k.height));
                        }
                    }
                    Ok((metrics, raster))
                });
            match r {
                Ok(v) => results.push(v),
                Err(e) => {
                    skipped.push(format!("{} {name}: {e}", seq.frames[i].name));
                    break;
                }
            }
        }
        if results.len() != methods.len() {
            continue;
        }
        if let Some(gt) = &gt_labels {
            for (m, labels) in frame_labels.iter().enumerate() {
                if let Some(l) = labels {
                    method_iou[m].add(l, gt)?;
                }
            }
            if let Some(l) = &frame_seg_2d {
                seg_2d_iou.add(l, gt)?;
            }
        }
        let mut frame_json = Map::new();
        frame_json.insert("frame".into(), json!(seq.frames[i].name));
        for (m, (metrics, raster)) in results.into_iter().enumerate() {
            let mut v = metrics_json(&metrics);
            let (method, guard) = &frame_methods[m];
            v["method"] = json!(method);
            if let Some(g) = guard {
                v["guard"] = json!({
                    "init_median_rel": g.init.median_rel,
                    "refined_median_rel": g.refined.median_rel,
                    "sigma_median_rel": g.sigma_median_rel,
                    "accepted": g.accepted,
                    "anchored_vertices": g.anchored_vertices,
                    "despiked_vertices": g.despiked_vertices,
                    "correction": g.correction_reason(),
                    "correction_prior_weight": g.correction.prior_weight,
                    "correction_before_rel": g.correction.before_rel,
                    "correction_held_out_after_rel": g.correction.held_out_after_rel,
                });
            }
            frame_json.insert(names[m].clone(), v);
            per_method[m].push(metrics);
            rasters.push(raster);
        }
        if let Some(solver) = &ceiling_solver {
            let mesh = grid_ceiling_mesh(solver, &gt)?;
            let (metrics, _) = eval_mesh(&k, &mesh, &gt, &gts, &s)?;
            frame_json.insert(ceiling_name(a.grid), metrics_json(&metrics));
            ceiling.push(metrics);
        }
        per_frame.push(Value::Object(frame_json));
        if a.figures.is_some() && figure_rows.len() < a.figure_frames {
            let range = viz::depth_range(&gt);
            let sparse_panel = viz::draw_points(&rgb, &points, range);
            let mut panels: Vec<(String, terrainmesh_geometry::Image<u8>)> = vec![
                ("RGB".into(), rgb),
                (format!("{} POINTS", points.len()), sparse_panel),
            ];
            for (m, r) in names.iter().zip(&rasters) {
                panels.push((
                    m.to_uppercase(),
                    viz::colorize_depth(&r.depth_image(), range),
                ));
            }
            panels.push(("GROUND TRUTH".into(), viz::colorize_depth(&gt, range)));
            let refs: Vec<(&str, &terrainmesh_geometry::Image<u8>)> =
                panels.iter().map(|(t, im)| (t.as_str(), im)).collect();
            figure_rows.push(viz::panel_row(&refs));
        }
    }
    pb.finish_and_clear();
    let evaluated = per_method.first().map(|v| v.len()).unwrap_or(0);
    if evaluated == 0 {
        bail!("no frame could be evaluated: {}", skipped.join("; "));
    }
    let mut out = Map::new();
    println!(
        "{}: {} frames, {} points, camera f = {}",
        a.dataset.display(),
        evaluated,
        a.points,
        k.fx
    );
    println!("{}", table_header());
    for (m, (name, all)) in names.iter().zip(&per_method).enumerate() {
        let mean = FrameMetrics::mean(all);
        println!("{}", table_row(name, &mean));
        let mut v = metrics_json(&mean);
        if method_iou[m] != IouCounts::default() {
            v["iou"] = iou_json(&method_iou[m]);
            v["iou_pixels"] = iou_pixels_json(&method_iou[m]);
            println!("  IoU {}", v["iou"]);
        }
        if matches!(methods[m], MethodSpec::Refine | MethodSpec::SemRefine) {
            v["guard_fallbacks"] = json!(fallbacks[m]);
            println!(
                "  guard kept the initialized mesh on {} of {} frames",
                fallbacks[m],
                all.len()
            );
        }
        out.insert(name.clone(), v);
    }
    if a.ceiling {
        let mean = FrameMetrics::mean(&ceiling);
        println!("{}", table_row(&ceiling_name(a.grid), &mean));
        out.insert(ceiling_name(a.grid), metrics_json(&mean));
    }
    if let Some(r) = &refiner {
        out.insert("model".into(), json!(r.model_id()));
    }
    if let Some(sg) = &segmenter {
        out.insert("segmenter".into(), json!(sg.model_id()));
        if seg_2d_iou != IouCounts::default() {
            println!("seg_2d IoU {}", iou_json(&seg_2d_iou));
            out.insert(
                "seg_2d".into(),
                json!({ "iou": iou_json(&seg_2d_iou), "iou_pixels": iou_pixels_json(&seg_2d_iou) }),
            );
        }
    }
    for s in &skipped {
        eprintln!("skipped {s}");
    }
    out.insert("frames".into(), json!(evaluated));
    out.insert("points".into(), json!(a.points));
    out.insert("sigma".into(), json!(a.sigma == SigmaUse::Given));
    out.insert("image".into(), json!(a.image.name()));
    out.insert("dataset".into(), json!(a.dataset.display().to_string()));
    out.insert("skipped".into(), json!(skipped));
    out.insert("per_frame".into(), Value::Array(per_frame));
    let result = Value::Object(out);
    if let Some(p) = &a.json {
        std::fs::write(p, serde_json::to_string_pretty(&result)?)?;
    }
    if let Some(dir) = &a.figures {
        for (i, row) in figure_rows.iter().enumerate() {
            terrainmesh_dataset::io::write_rgb(&dir.join(format!("frame_{i:02}.png")), row)?;
        }
        let fig = viz::stack_rows(&figure_rows);
        let path = dir.join(format!("fig8_{}pts.png", a.points));
        terrainmesh_dataset::io::write_rgb(&path, &fig)?;
        eprintln!("figure: {}", path.display());
    }
    Ok(result)
}

pub fn ceiling_name(grid_n: usize) -> String {
    format!("grid_ceiling_{}", grid_n * grid_n)
}

/// The refinement model: a file or the committed one (pure-Rust backend by default).
pub fn load_refiner(model: Option<&Path>) -> Result<terrainmesh_refine::Refiner> {
    let cfg = terrainmesh_refine::BackendConfig::default();
    Ok(match model {
        Some(p) => terrainmesh_refine::Refiner::from_file(p, cfg)?,
        None => terrainmesh_refine::Refiner::default_model(cfg)?,
    })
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
