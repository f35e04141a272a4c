//! `terrainmesh demo`: the whole offline pipeline on the built-in procedural scene.
//!
//! Renders a drone flight over the procedural scene (SLAM-like sparse depth), reconstructs
//! every keyframe with SD-tri and the closed-form initialization, and prints the
//! paper-style table and the figure paths. Needs nothing but this repository.

use crate::evaluate::{EvalArgs, eval_dataset};
use crate::render_cmd::{RenderArgs, run as render};
use anyhow::Result;
use std::path::PathBuf;
use terrainmesh_dataset::sparse::NoiseModel;

#[derive(clap::Args, Debug, Clone)]
pub struct DemoArgs {
    /// Output folder.
    #[arg(long, default_value = "out/demo")]
    pub out: PathBuf,
    #[arg(long, default_value_t = 24)]
    pub frames: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

pub fn run(a: &DemoArgs) -> Result<()> {
    let seq = a.out.join("procedural-slam");
    render(&RenderArgs {
        las: Vec::new(),
        ortho: None,
        classes: terrainmesh_dataset::derived_classes::ClassSource::File,
        class_rules_json: None,
        scene: "procedural".into(),
        scene_size_m: 300.0,
        out: seq.clone(),
        frames: a.frames,
        altitude_m: 100.0,
        seed: a.seed,
        scene_seed: None,
        noise: NoiseModel::Slam,
        noise_scale: 1.0,
        random_poses: false,
        altitude_range_m: vec![25.0, 200.0],
        pitch_range_deg: vec![0.0, 25.0],
        points: vec![500, 1000, 2000, 4000],
        heading_deg: 0.0,
        pitch_deg: 0.0,
        side_overlap: 0.6,
        cell_m: None,
        unit_m: None,
        las_epsg: None,
        size: 512,
        focal: 512.0,
        region: vec![0.0, 0.0, 1.0, 1.0],
    })?;
    let figures = a.out.join("figures");
    eval_dataset(&EvalArgs {
        dataset: seq,
        methods: vec!["sdtri".into(), "init".into()],
        model: None,
        points: 1000,
        grid: 32,
        json: Some(a.out.join("eval_1000pts.json")),
        figures: Some(figures.clone()),
        figure_frames: 4,
        max_frames: None,
        seed: 0,
        sigma: crate::evaluate::SigmaUse::None,
        segmenter: "default".into(),
        guard: Default::default(),
        merge: false,
        every: 10,
        duplicate_coverage: 0.85,
        topdown_cell_m: 0.5,
        no_fill: false,
        image: Default::default(),
        ceiling: false,
    })?;
    println!("figures in {}", figures.display());
    Ok(())
}
