//! `terrainmesh dataset render`.

use crate::progress;
use anyhow::{Context, Result, bail};
use std::path::PathBuf;
use terrainmesh_dataset::derived_classes::{
    ClassLabels, ClassRules, ClassSource, agreement_of, classify, height_above_ground,
};
use terrainmesh_dataset::flight::{FlightPlan, PoseRanges};
use terrainmesh_dataset::generate::{
    RenderSettings, SurfaceSource, build_surface, render_sequence,
};
use terrainmesh_dataset::lidar::{read_point_clouds, terrainmesh_class};
use terrainmesh_dataset::npy::write_npy;
use terrainmesh_dataset::procedural::SceneParams;
use terrainmesh_dataset::sparse::NoiseModel;
use terrainmesh_geometry::Intrinsics;

#[derive(clap::Args, Debug, Clone)]
pub struct RenderArgs {
    /// LAS/LAZ point cloud to fly over (otherwise `--scene procedural`); several
    /// comma-separated adjacent tiles of one CRS make one surface. Clouds without
    /// colours are textured from their classes.
    #[arg(long, value_delimiter = ',')]
    pub las: Vec<PathBuf>,
    /// Orthophoto draped over the LiDAR surface (world file beside it).
    #[arg(long)]
    pub ortho: Option<PathBuf>,
    /// The points' classes: `file` (as they are), `fill` (derived where the file leaves
    /// points never classified or unclassified, ASPRS 0 and 1), `derive` (derived for every
    /// point). The rules: `terrainmesh_dataset::derived_classes`.
    #[arg(long, default_value = "file")]
    pub classes: ClassSource,
    /// Thresholds of the class rules other than the defaults, as JSON (fields of
    /// `ClassRules`, e.g. `{"roads": false}`).
    #[arg(long)]
    pub class_rules_json: Option<String>,
    /// Built-in scene when no `--las` is given.
    #[arg(long, default_value = "procedural")]
    pub scene: String,
    /// Side of the procedural scene, metres.
    #[arg(long, default_value_t = 400.0)]
    pub scene_size_m: f64,
    /// Output sequence folder.
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 100)]
    pub frames: usize,
    #[arg(long, default_value_t = 100.0)]
    pub altitude_m: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Seed of the procedural scene (default: `--seed`), so several flights with their own
    /// seeds can fly one scene.
    #[arg(long)]
    pub scene_seed: Option<u64>,
    /// Sparse depth noise: `none` (exact), `slam` or `sfm` (structure-from-motion-like,
    /// heavy tails biased too far; `terrainmesh_dataset::sparse` documents all three).
    #[arg(long, default_value = "none")]
    pub noise: NoiseModel,
    /// Multiplies the noise model's sigma and outlier magnitudes.
    #[arg(long, default_value_t = 1.0)]
    pub noise_scale: f64,
    /// Random independent poses instead of lanes: altitude log-uniform in
    /// `--altitude-range-m`, tilt uniform in `--pitch-range-deg`, any heading.
    #[arg(long)]
    pub random_poses: bool,
    #[arg(long, value_delimiter = ',', default_value = "25,200")]
    pub altitude_range_m: Vec<f64>,
    #[arg(long, value_delimiter = ',', default_value = "0,25")]
    pub pitch_range_deg: Vec<f64>,
    /// Sparse point counts.
    #[arg(long, value_delimiter = ',', default_value = "500,1000,2000,4000")]
    pub points: Vec<usize>,
    /// Lane direction, degrees counter-clockwise from east.
    #[arg(long, default_value_t = 0.0)]
    pub heading_deg: f64,
    /// Camera tilt from nadir, degrees.
    #[arg(long, default_value_t = 0.0)]
    pub pitch_deg: f64,
    /// Overlap of neighbouring lanes, 0..1.
    #[arg(long, default_value_t = 0.6)]
    pub side_overlap: f64,
    /// DSM / scene grid spacing, metres (LiDAR default: from the point density).
    #[arg(long)]
    pub cell_m: Option<f64>,
    /// Metres per LAS unit (default: from the file's WKT).
    #[arg(long)]
    pub unit_m: Option<f64>,
    /// The EPSG code of the `--las` tiles' CRS, when they name none and their WKT matches
    /// no EPSG definition (Delft's AHN3 tiles: 28992). With a known CRS the sequence
    /// records where its frame lies on the globe, and `replay` sends that origin.
    #[arg(long)]
    pub las_epsg: Option<u32>,
    /// Image size (square) and focal length, pixels.
    #[arg(long, default_value_t = 512)]
    pub size: u32,
    #[arg(long, default_value_t = 512.0)]
    pub focal: f64,
    /// Fly only over this part of the surface: `x0,y0,x1,y1` as fractions of its extent
    /// (camera centres stay inside; footprints reach half a footprint beyond).
    #[arg(long, value_delimiter = ',', default_value = "0,0,1,1")]
    pub region: Vec<f64>,
}

impl RenderArgs {
    pub fn source(&self) -> Result<SurfaceSource> {
        Ok(match self.las.is_empty() {
            false => SurfaceSource::Las {
                paths: self.las.clone(),
                ortho: self.ortho.clone(),
                unit_m: self.unit_m,
                cell_m: self.cell_m,
                classes: ClassLabels {
                    source: self.classes,
                    rules: class_rules(self.class_rules_json.as_deref(), "--class-rules-json")?,
                },
            },
            true => {
                if self.scene != "procedural" {
                    bail!(
                        "unknown scene `{}` (the built-in scene is `procedural`)",
                        self.scene
                    );
                }
                SurfaceSource::Procedural(SceneParams {
                    size_m: self.scene_size_m,
                    cell_m: self.cell_m.unwrap_or(0.25),
                    seed: self.scene_seed.unwrap_or(self.seed),
                })
            }
        })
    }

    /// `--region` as `[x0, y0, x1, y1]` (`run` checks there are four).
    fn region_fractions(&self) -> [f64; 4] {
        let mut r = [0.0, 0.0, 1.0, 1.0];
        for (dst, v) in r.iter_mut().zip(&self.region) {
            *dst = *v;
        }
        r
    }

    pub fn settings(&self) -> RenderSettings {
        RenderSettings {
            intrinsics: Intrinsics::square(self.size, self.focal),
            plan: FlightPlan {
                altitude_m: self.altitude_m,
                side_overlap: self.side_overlap,
                heading_deg: self.heading_deg,
                pitch_deg: self.pitch_deg,
                frames: self.frames,
                seed: self.seed,
                region: self.region_fractions(),
                random: self.random_poses.then(|| PoseRanges {
                    altitude_m: pair(&self.altitude_range_m, [25.0, 200.0]),
                    pitch_deg: pair(&self.pitch_range_deg, [0.0, 25.0]),
                }),
                ..Default::default()
            },
            counts: self.points.clone(),
            noise: self.noise,
            noise_scale: self.noise_scale,
            seed: self.seed,
        }
    }
}

/// The class rules: the defaults, or the JSON of `flag` (fields of `ClassRules`).
fn class_rules(json: Option<&str>, flag: &str) -> Result<ClassRules> {
    match json {
        Some(text) => serde_json::from_str(text).with_context(|| flag.to_string()),
        None => Ok(ClassRules::default()),
    }
}

/// `--region` checked: `x0,y0,x1,y1` fractions with `0 <= x0 < x1 <= 1`, the same for y.
fn checked_region(r: &[f64]) -> Result<[f64; 4]> {
    match r {
        [x0, y0, x1, y1] if x0 < x1 && y0 < y1 && r.iter().all(|v| (0.0..=1.0).contains(v)) => {
            Ok([*x0, *y0, *x1, *y1])
        }
        _ => bail!(
            "--region needs x0,y0,x1,y1 with 0 <= x0 < x1 <= 1 and 0 <= y0 < y1 <= 1, got {r:?}"
        ),
    }
}

fn pair(v: &[f64], default: [f64; 2]) -> [f64; 2] {
    match v {
        [a, b] => [*a, *b],
        _ => default,
    }
}

pub fn run(a: &RenderArgs) -> Result<()> {
    for (name, v) in [
        ("--altitude-range-m", &a.altitude_range_m),
        ("--pitch-range-deg", &a.pitch_range_deg),
    ] {
        if v.len() != 2 || !(v[0] <= v[1]) || v[0] < 0.0 {
            bail!("{name} needs lo,hi with 0 <= lo <= hi, got {v:?}");
        }
    }
    if !(a.noise_scale.is_finite() && a.noise_scale >= 0.0) {
        bail!(
            "--noise-scale must be finite and >= 0, got {}",
            a.noise_scale
        );
    }
    checked_region(&a.region)?;
    let source = a.source()?;
    let t = std::time::Instant::now();
    let hf = build_surface(&source).context("building the surface")?;
    let (x0, y0, x1, y1) = hf.extent();
    let (lo, med, hi) = hf.height_stats();
    eprintln!(
        "surface: {} ({}x{} vertices, {:.2} m cells, {:.0} x {:.0} m, heights {:.1}..{:.1} m, median {:.1}) in {:.1} s",
        hf.source,
        hf.nx,
        hf.ny,
        hf.cell_m,
        x1 - x0,
        y1 - y0,
        lo,
        hi,
        med,
        t.elapsed().as_secs_f64()
    );
    let settings = a.settings();
    let pb = progress::bar(a.frames, "rendering");
    let names: Vec<String> = a.las.iter().map(|p| p.display().to_string()).collect();
    let desc = match a.las.is_empty() {
        false => format!(
            "las {}{}{}",
            names.join(" + "),
            a.ortho
                .as_ref()
                .map(|o| format!(" + ortho {}", o.display()))
                .unwrap_or_default(),
            match a.classes {
                ClassSource::File => "",
                ClassSource::FillUnclassified => " + classes derived where unclassified",
                ClassSource::DeriveAll => " + classes derived",
            }
        ),
        true => format!(
            "procedural seed {} size {} m",
            a.scene_seed.unwrap_or(a.seed),
            a.scene_size_m
        ),
    };
    let globe = match a.las.is_empty() {
        true => None,
        false => terrainmesh_dataset::lidar::globe_place(&a.las, a.las_epsg)
            .context("placing the tiles on the globe")?,
    };
    match &globe {
        Some(g) => eprintln!(
            "on the globe: EPSG:{} ({}), origin {:.6}, {:.6}, true north {:.3} deg from grid north",
            g.epsg,
            g.found.describe(),
            g.frame.origin.latitude_deg,
            g.frame.origin.longitude_deg,
            g.frame.north_bearing_deg
        ),
        None if !a.las.is_empty() => eprintln!(
            "the tiles name no CRS: the sequence has no place on the globe (give --las-epsg)"
        ),
        None => {}
    }
    let summary = render_sequence(&hf, &settings, &a.out, &desc, globe.as_ref(), |done, _| {
        pb.set_position(done as u64)
    })?;
    pb.finish_and_clear();
    println!(
        "wrote {} frames to {} (mean valid depth {:.1} %) in {:.1} s",
        summary.frames,
        summary.root.display(),
        100.0 * summary.mean_valid_fraction,
        t.elapsed().as_secs_f64()
    );
    Ok(())
}

/// `terrainmesh dataset check-classes`: the derived classes against a classified cloud's.
#[derive(clap::Args, Debug, Clone)]
pub struct CheckClassesArgs {
    /// LAS/LAZ tiles (comma-separated, one CRS); classified ones for the agreement.
    #[arg(long, value_delimiter = ',', required = true)]
    pub las: Vec<PathBuf>,
    /// Metres per LAS unit (default: from the file's WKT).
    #[arg(long)]
    pub unit_m: Option<f64>,
    /// Compare inside `x0,y0,x1,y1` (fractions of the cloud's extent) only.
    #[arg(long, value_delimiter = ',', default_value = "0,0,1,1")]
    pub region: Vec<f64>,
    /// Also write the agreement (confusion, IoU) as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Thresholds other than the defaults, as JSON (fields of `ClassRules`, e.g.
    /// `{"green_min": 0.1}`), for sweeping them.
    #[arg(long)]
    pub rules_json: Option<String>,
    /// Also write the TerrainMesh class (0-4, u16) of every point read as .npy, in the
    /// files' order (points of the noise and overlap classes and withheld points are not
    /// read), with the classes `--classes` gives.
    #[arg(long)]
    pub out_npy: Option<PathBuf>,
    /// The classes written to `--out-npy`: `fill` or `derive` (as `render --classes`).
    #[arg(long, default_value = "fill")]
    pub classes: ClassSource,
}

pub fn check_classes(a: &CheckClassesArgs) -> Result<()> {
    let region = checked_region(&a.region)?;
    let cloud = read_point_clouds(&a.las, a.unit_m).context("reading the cloud")?;
    let rules = class_rules(a.rules_json.as_deref(), "--rules-json")?;
    // One ground filter for both the agreement and `--out-npy`.
    let hag = height_above_ground(&cloud, &rules).context("deriving the classes")?;
    let mut derived = cloud.clone();
    classify(&mut derived, ClassSource::DeriveAll, &rules, &hag);
    let found = agreement_of(&cloud, &derived, region);
    println!(
        "{} points compared, {:.1} % agree",
        found.points,
        100.0 * found.accuracy
    );
    for (name, iou) in &found.iou {
        println!("  {name:<10} IoU {iou:.3}");
    }
    let names = terrainmesh_geometry::classes::NAMES;
    println!("confusion (rows: the file's class, columns: derived):");
    println!(
        "  {:<10} {}",
        "",
        names.map(|n| format!("{n:>10}")).join(" ")
    );
    for (c, row) in found.confusion.iter().enumerate() {
        println!(
            "  {:<10} {}",
            names[c],
            row.map(|v| format!("{v:>10}")).join(" ")
        );
    }
    if let Some(path) = &a.out_npy {
        let mut labelled = cloud.clone();
        let counts = classify(&mut labelled, a.classes, &rules, &hag);
        let ids: Vec<u16> = labelled
            .las_class
            .iter()
            .map(|&c| u16::from(terrainmesh_class(c)))
            .collect();
        write_npy(path, &[ids.len()], &ids)?;
        println!(
            "wrote {} point classes to {} ({counts:?})",
            ids.len(),
            path.display()
        );
    }
    if let Some(path) = &a.json {
        let text = serde_json::to_string_pretty(&serde_json::json!({
            "las": a.las,
            "region": a.region,
            "rules": rules,
            "agreement": found,
        }))?;
        std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
