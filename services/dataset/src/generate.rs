//! Rendering whole flights into the TerrainMesh layout.

use crate::derived_classes::{ClassLabels, derive_classes};
use crate::flight::{FlightPlan, plan, random_poses};
use crate::layout::{FrameData, SequenceInfo, SequenceWriter};
use crate::lidar::{auto_cell_m, dsm, orthophoto_texture, read_point_clouds, read_world_file};
use crate::procedural::{SceneParams, procedural_scene};
use crate::render::render_view;
use crate::sparse::{NoiseModel, sparse_sets};
use crate::surface::Heightfield;
use crate::{DatasetError, io};
use serde_json::json;
use std::path::{Path, PathBuf};
use terrainmesh_geometry::{Intrinsics, Pose, SparsePoint};

/// Where a flight's surface comes from.
#[derive(Debug, Clone)]
pub enum SurfaceSource {
    Procedural(SceneParams),
    Las {
        /// One tile, or adjacent tiles of one CRS merged into one surface.
        paths: Vec<PathBuf>,
        /// Orthophoto with a world file beside it (`.wld`, `.jgw`, `.pgw` or `.tfw`).
        ortho: Option<PathBuf>,
        /// Metres per native unit (default: from the file's WKT).
        unit_m: Option<f64>,
        /// DSM cell size (default: from the point density).
        cell_m: Option<f64>,
        /// The points' classes: the file's, or derived where it has none
        /// (`crate::derived_classes`).
        classes: ClassLabels,
    },
}

/// The world file beside an image.
pub fn world_file_for(image: &Path) -> Option<PathBuf> {
    ["wld", "jgw", "pgw", "tfw", "jpgw", "pngw"]
        .iter()
        .map(|ext| image.with_extension(ext))
        .find(|p| p.is_file())
}

/// Builds the surface of a source.
pub fn build_surface(source: &SurfaceSource) -> Result<Heightfield, DatasetError> {
    match source {
        SurfaceSource::Procedural(p) => Ok(procedural_scene(p)),
        SurfaceSource::Las {
            paths,
            ortho,
            unit_m,
            cell_m,
            classes,
        } => {
            let mut cloud = read_point_clouds(paths, *unit_m)?;
            derive_classes(&mut cloud, classes.source, &classes.rules)?;
            let cell = cell_m.unwrap_or_else(|| auto_cell_m(&cloud));
            let names: Vec<String> = paths.iter().map(|p| p.display().to_string()).collect();
            let mut hf = dsm(&cloud, cell, &names.join(" + "));
            if let Some(img_path) = ortho {
                let wld = world_file_for(img_path).ok_or_else(|| {
                    DatasetError::Invalid(format!(
                        "{}: no world file beside it",
                        img_path.display()
                    ))
                })?;
                let image = io::read_rgb(img_path)?;
                hf.texture = Some(orthophoto_texture(image, read_world_file(&wld)?, &cloud)?);
            }
            Ok(hf)
        }
    }
}

/// How to render a flight.
#[derive(Debug, Clone)]
pub struct RenderSettings {
    pub intrinsics: Intrinsics,
    pub plan: FlightPlan,
    /// Sparse point counts, e.g. 500, 1000, 2000, 4000.
    pub counts: Vec<usize>,
    pub noise: NoiseModel,
    /// Multiplies the noise model's inlier sigma and outlier magnitudes.
    pub noise_scale: f64,
    pub seed: u64,
}

/// One rendered keyframe.
pub fn render_frame(hf: &Heightfield, s: &RenderSettings, pose: &Pose, index: usize) -> FrameData {
    let view = render_view(hf, &s.intrinsics, pose);
    let k = &s.intrinsics;
    let sets = sparse_sets(
        &view.rgb,
        &view.depth_m,
        &s.counts,
        s.noise,
        s.noise_scale,
        s.seed.wrapping_add(index as u64),
    );
    FrameData {
        sigma: sets
            .iter()
            .map(|set| {
                let at: Vec<SparsePoint> = set
                    .points
                    .iter()
                    .zip(&set.sigma_m)
                    .map(|(p, sig)| SparsePoint {
                        depth_m: *sig,
                        ..*p
                    })
                    .collect();
                (set.count, io::sparse_image(k.width, k.height, &at))
            })
            .collect(),
        sparse: sets
            .into_iter()
            .map(|set| (set.count, io::sparse_image(k.width, k.height, &set.points)))
            .collect(),
        rgb: view.rgb,
        depth_m: view.depth_m,
        labels: Some(view.labels),
        world_from_camera: *pose,
    }
}

/// The poses of the flight over the surface.
pub fn flight_poses(hf: &Heightfield, s: &RenderSettings) -> Vec<Pose> {
    let (_, median, _) = hf.height_stats();
    let (area, coverage) = (s.plan.region_of(hf.extent()), hf.coverage_fn());
    match &s.plan.random {
        Some(r) => random_poses(&s.plan, r, &s.intrinsics, area, median, &coverage),
        None => plan(&s.plan, &s.intrinsics, area, median, &coverage),
    }
}

/// Summary of a rendered sequence.
#[derive(Debug, Clone)]
pub struct RenderSummary {
    pub root: PathBuf,
    pub frames: usize,
    /// Mean fraction of pixels with ground-truth depth.
    pub mean_valid_fraction: f64,
}

/// Renders every keyframe of the flight into `out` (the TerrainMesh layout), calling
/// `progress(done, total)` after each. `globe` (a LiDAR surface's place, when its CRS is
/// known) goes into the provenance, where `replay` finds it
/// ([`crate::layout::Sequence::globe_place`]).
pub fn render_sequence(
    hf: &Heightfield,
    s: &RenderSettings,
    out: &Path,
    source_description: &str,
    globe: Option<&crate::lidar::GlobePlace>,
    mut progress: impl FnMut(usize, usize),
) -> Result<RenderSummary, DatasetError> {
    let poses = flight_poses(hf, s);
    let info = SequenceInfo {
        intrinsics: s.intrinsics,
        provenance: json!({
            "globe": globe,
            "source": source_description,
            "surface": {
                "cell_m": hf.cell_m,
                "extent_m": hf.extent(),
                "textured": hf.texture.is_some(),
            },
            "flight": s.plan,
            "noise": s.noise,
            "noise_scale": s.noise_scale,
            "seed": s.seed,
            "sparse_counts": s.counts,
            "world_frame": "local ENU (x east, y north, z up), metres",
        }),
    };
    let mut writer = SequenceWriter::create(out, info)?;
    let mut valid = 0.0;
    for (i, pose) in poses.iter().enumerate() {
        let frame = render_frame(hf, s, pose, i);
        valid += frame.depth_m.valid_fraction();
        writer.write(&frame)?;
        progress(i + 1, poses.len());
    }
    let root = writer.finish()?;
    Ok(RenderSummary {
        root,
        frames: poses.len(),
        mean_valid_fraction: valid / poses.len().max(1) as f64,
    })
}
