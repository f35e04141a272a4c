//! `terrainmesh dataset export-training`: the refinement network's inputs, made by the
//! same Rust code the workers run (`terrainmesh_geometry::refine_input`), plus the
//! ground truth, as `.npy` arrays for the PyTorch trainer in `training/`.

use crate::progress;
use anyhow::{Context, Result, bail};
use serde_json::json;
use std::path::PathBuf;
use terrainmesh_dataset::layout::Sequence;
use terrainmesh_dataset::npy::write_npy;
use terrainmesh_geometry::reconstruct::Reconstructor;
use terrainmesh_geometry::refine_input::{CHANNELS, CONTRACT, build_refine_input};
use terrainmesh_refine::ModelInit;

#[derive(clap::Args, Debug, Clone)]
pub struct ExportArgs {
    /// Sequence folder in the TerrainMesh layout (from `dataset render`).
    #[arg(long)]
    pub dataset: PathBuf,
    /// Output folder (created).
    #[arg(long)]
    pub out: PathBuf,
    /// Sparse point counts to export (one sample per frame and count).
    #[arg(long, value_delimiter = ',', default_value = "1000")]
    pub points: Vec<usize>,
    /// Grid vertices per side.
    #[arg(long, default_value_t = 32)]
    pub grid: usize,
    /// Side of the square network input.
    #[arg(long, default_value_t = 256)]
    pub input_size: u32,
    /// Keypoint sigmas in the samples: `none` (every sample as from a drone that sends
    /// none), `given` (every sample with the sequence's `Sigmas_N/`) or `alternate`
    /// (even frames with, odd frames without: one model for both kinds of drone).
    #[arg(long, default_value = "alternate")]
    pub sigma: SigmaExport,
    /// The initialization the samples' meshes come from, and so the one a model trained
    /// on them refines (its `terrainmesh.init`): `paper` (the closed form) or
    /// `triangulation` (the closed form with the SD-tri prior, method `init_tri`).
    #[arg(long, default_value = "paper")]
    pub init: InitExport,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum InitExport {
    Paper,
    Triangulation,
}

impl InitExport {
    fn model_init(self) -> ModelInit {
        match self {
            InitExport::Paper => ModelInit::Paper,
            InitExport::Triangulation => ModelInit::Triangulation,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SigmaExport {
    None,
    Given,
    Alternate,
}

/// Writes `inputs.npy` `[N, 6, S, S]` f32, `vertices.npy` `[N, V, 3]` f32 (initialized
/// mesh, camera frame, in units of the sample's depth scale), `scale_m.npy` `[N]` f32
/// (that scale, metres), `camera.npy` `[N, 4]` f32 (`[fx/W, fy/H, cx/W, cy/H]`),
/// `depth_cm.npy` `[N, H, W]` u16 (ground-truth depth in centimetres, 0 = none),
/// `faces.npy` `[F, 3]` i32 and `meta.json`.
pub fn run(a: &ExportArgs) -> Result<()> {
    let seq = Sequence::open(&a.dataset, None)
        .with_context(|| format!("opening {}", a.dataset.display()))?;
    for p in &a.points {
        crate::evaluate::check_points(&seq, *p)?;
    }
    let k = seq.intrinsics;
    let rec = Reconstructor::new();
    let method = a.init.model_init().method(a.grid);
    let faces: Vec<i32> = rec
        .solver(a.grid, &k)?
        .grid()
        .faces
        .iter()
        .flat_map(|f| f.map(|i| i as i32))
        .collect();
    let (mut inputs, mut vertices, mut cameras, mut depths, mut scales) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut samples = Vec::new();
    let mut skipped = Vec::new();
    let pb = progress::bar(seq.frames.len(), "exporting");
    for i in 0..seq.frames.len() {
        pb.set_position(i as u64);
        let name = &seq.frames[i].name;
        let rgb = seq.rgb(i)?;
        let gt = seq.depth(i)?;
        for &count in &a.points {
            let with_sigma = match a.sigma {
                SigmaExport::None => false,
                SigmaExport::Given => true,
                SigmaExport::Alternate => i % 2 == 0,
            };
            let (points, sigma) = seq.keypoints(i, count, with_sigma)?;
            let built = rec
                .run_with_sigma(method, &k, &points, sigma.as_deref())
                .and_then(|mesh| {
                    build_refine_input(&k, &rgb, &mesh, &points, sigma.as_deref(), a.input_size)
                });
            match built {
                Ok(input) => {
                    inputs.extend_from_slice(&input.image);
                    vertices.extend_from_slice(&input.vertices_scaled);
                    cameras.extend_from_slice(&input.camera);
                    scales.push(input.scale_m as f32);
                    depths.extend(gt.data.iter().map(|d| {
                        if d.is_finite() && *d > 0.0 {
                            (d * 100.0).round().clamp(0.0, 65535.0) as u16
                        } else {
                            0
                        }
                    }));
                    samples.push(json!({"frame": name, "points": count, "sigma": with_sigma}));
                }
                Err(e) => skipped.push(format!("{name} ({count} points): {e}")),
            }
        }
    }
    pb.finish_and_clear();
    let n = samples.len();
    if n == 0 {
        bail!("no frame could be exported: {}", skipped.join("; "));
    }
    let s = a.input_size as usize;
    let v = a.grid * a.grid;
    std::fs::create_dir_all(&a.out)?;
    write_npy(&a.out.join("inputs.npy"), &[n, CHANNELS, s, s], &inputs)?;
    write_npy(&a.out.join("vertices.npy"), &[n, v, 3], &vertices)?;
    write_npy(&a.out.join("camera.npy"), &[n, 4], &cameras)?;
    write_npy(&a.out.join("scale_m.npy"), &[n], &scales)?;
    write_npy(
        &a.out.join("depth_cm.npy"),
        &[n, k.height as usize, k.width as usize],
        &depths,
    )?;
    write_npy(&a.out.join("faces.npy"), &[faces.len() / 3, 3], &faces)?;
    let meta = json!({
        "contract": CONTRACT,
        "grid_n": a.grid,
        "init": a.init.model_init().name(),
        "input_size": a.input_size,
        "image_width": k.width,
        "image_height": k.height,
        "intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy},
        "source": a.dataset.display().to_string(),
        "provenance": seq.provenance,
        "samples": samples,
        "skipped": skipped,
    });
    std::fs::write(
        a.out.join("meta.json"),
        serde_json::to_string_pretty(&meta)?,
    )?;
    for s in &skipped {
        eprintln!("skipped {s}");
    }
    println!("exported {n} samples to {}", a.out.display());
    Ok(())
}
