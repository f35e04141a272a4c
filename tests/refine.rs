//! The learned refinement end to end on procedural keyframes (no real data needed):
//! the Rust side reproduces the tensors PyTorch was given for the numerics fixture, and
//! the committed model improves on the initialization it starts from.

mod common;

use common::{temp_dir, terrainmesh};
use std::path::{Path, PathBuf};
use terrainmesh_dataset::io::sparse_points;
use terrainmesh_dataset::layout::Sequence;
use terrainmesh_dataset::npy::read_npy;
use terrainmesh_geometry::metrics::{EvalSettings, GroundTruthSamples, evaluate_mesh};
use terrainmesh_geometry::reconstruct::{Method, Reconstructor};
use terrainmesh_refine::{BackendConfig, Refiner};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("services/refine/tests/fixtures/procedural")
        .join(name)
}

#[test]
fn exported_tensors_reproduce_the_numerics_fixture() {
    // The exact commands of services/refine/tests/fixtures/make_fixture.sh.
    let dir = temp_dir("refine-fixture");
    let seq = dir.join("seq");
    let export = dir.join("export");
    terrainmesh(&[
        "dataset",
        "render",
        "--seed",
        "7",
        "--frames",
        "1",
        "--noise",
        "slam",
        "--points",
        "1000",
        "--scene-size-m",
        "300",
        "--out",
        seq.to_str().expect("utf-8"),
    ]);
    terrainmesh(&[
        "dataset",
        "export-training",
        "--dataset",
        seq.to_str().expect("utf-8"),
        "--out",
        export.to_str().expect("utf-8"),
        "--points",
        "1000",
    ]);
    for name in ["inputs.npy", "vertices.npy", "camera.npy"] {
        let (s1, a) = read_npy::<f32>(&export.join(name)).expect("export");
        let (s2, b) = read_npy::<f32>(&fixture(name)).expect("fixture");
        assert_eq!(s1, s2, "{name}");
        let max = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max);
        assert!(
            max <= 1e-6,
            "{name}: the Rust inputs drifted from the fixture by {max}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn refinement_improves_on_init_on_an_unseen_procedural_scene() {
    // Scene 3 is the procedural test scene: the model never trained on it.
    let dir = temp_dir("refine-scene3");
    let seq_dir = dir.join("seq");
    terrainmesh(&[
        "dataset",
        "render",
        "--seed",
        "3",
        "--frames",
        "6",
        "--noise",
        "slam",
        "--points",
        "1000",
        "--out",
        seq_dir.to_str().expect("utf-8"),
    ]);
    let seq = Sequence::open(&seq_dir, None).expect("sequence");
    let k = seq.intrinsics;
    let refiner = Refiner::default_model(BackendConfig::default()).expect("model");
    let rec = Reconstructor::new();
    let s = EvalSettings::default();
    let (mut init_l1, mut refine_l1) = (0.0, 0.0);
    for i in 0..seq.frames.len() {
        let gt = seq.depth(i).expect("depth");
        let rgb = seq.rgb(i).expect("rgb");
        let points = sparse_points(&seq.sparse(i, 1000).expect("sparse"));
        let gts = GroundTruthSamples::new(&k, &gt, &s).expect("samples");
        let init = rec
            .run(Method::Init { grid_n: 32 }, &k, &points)
            .expect("init");
        let refined = refiner
            .refine_mesh(&k, &rgb, &init, &points)
            .expect("refine");
        assert_eq!(refined.faces, init.faces);
        assert!(
            refined
                .vertices
                .iter()
                .all(|v| v.iter().all(|c| c.is_finite()))
        );
        init_l1 += evaluate_mesh(&k, &init, &gt, &gts, &s)
            .expect("eval")
            .0
            .l1_m;
        refine_l1 += evaluate_mesh(&k, &refined, &gt, &gts, &s)
            .expect("eval")
            .0
            .l1_m;
    }
    let n = seq.frames.len() as f64;
    println!(
        "scene 3, 1000 noisy points: init l1 {:.3} m, refine l1 {:.3} m",
        init_l1 / n,
        refine_l1 / n
    );
    assert!(
        refine_l1 < init_l1,
        "refinement made the depth worse: {refine_l1} vs {init_l1}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
