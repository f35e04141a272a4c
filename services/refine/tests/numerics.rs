//! The committed model run by tract in Rust against PyTorch's outputs for the same
//! inputs (`tests/fixtures/procedural`, made by `make_fixture.sh` + `training/export.py`).

use std::path::PathBuf;
use terrainmesh_dataset::npy::read_npy;
use terrainmesh_geometry::refine_input::{CHANNELS, RefineInput};
use terrainmesh_refine::{BackendConfig, Refiner};

/// Largest allowed |tract - PyTorch| of any offset coordinate, in units of the
/// keyframe's depth scale (1e-5 of 100 m = 1 mm).
const MAX_ABS: f32 = 1e-5;
/// Largest allowed mean |tract - PyTorch|, same units.
const MEAN_ABS: f32 = 1e-6;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/procedural")
        .join(name)
}

#[test]
fn tract_matches_pytorch_on_the_fixture() {
    let (ishape, image) = read_npy::<f32>(&fixture("inputs.npy")).expect("inputs");
    let (_, vertices) = read_npy::<f32>(&fixture("vertices.npy")).expect("vertices");
    let (_, camera) = read_npy::<f32>(&fixture("camera.npy")).expect("camera");
    let refiner = Refiner::default_model(BackendConfig::default()).expect("model");
    let want_id = std::fs::read_to_string(fixture("model_id.txt")).expect("model id");
    assert_eq!(
        refiner.model_id(),
        want_id.trim(),
        "the fixture's PyTorch outputs belong to another model: rerun training/export.py"
    );
    let input = RefineInput {
        size: ishape[2] as u32,
        image,
        vertices_scaled: vertices,
        camera: [camera[0], camera[1], camera[2], camera[3]],
        // The network never sees the scale; `run` returns offsets in its units.
        scale_m: 1.0,
    };
    let out = refiner.run(&input).expect("inference");
    for (name, got) in [
        ("offsets_torch.npy", &out.offsets_scaled),
        ("offsets_stage1_torch.npy", &out.offsets_stage1_scaled),
    ] {
        let (shape, want) = read_npy::<f32>(&fixture(name)).expect("PyTorch outputs");
        assert_eq!(shape, vec![1, got.len(), 3]);
        let diffs: Vec<f32> = got
            .iter()
            .flatten()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .collect();
        let max = diffs.iter().cloned().fold(0.0, f32::max);
        let mean = diffs.iter().sum::<f32>() / diffs.len() as f32;
        let scale = want.iter().map(|v| v.abs()).sum::<f32>() / want.len() as f32;
        println!(
            "{name}: max |tract - torch| {max:.2e}, mean {mean:.2e} (mean |offset| {scale:.4}; units of the depth scale)"
        );
        assert!(max <= MAX_ABS, "{name}: max difference {max}");
        assert!(mean <= MEAN_ABS, "{name}: mean difference {mean}");
        assert!(
            scale > 1e-4,
            "{name}: the model moves nothing, the test would prove nothing"
        );
    }
    // A second call reuses the pooled session and gives the same answer.
    let again = refiner.run(&input).expect("second inference");
    assert_eq!(again, out);
}

#[test]
fn rejects_inputs_that_break_the_contract() {
    let refiner = Refiner::default_model(BackendConfig::default()).expect("model");
    let c = refiner.contract().clone();
    let s = c.input_size as usize;
    let wrong_size = RefineInput {
        size: c.input_size / 2,
        image: vec![0.0; CHANNELS * s * s / 4],
        vertices_scaled: vec![1.0; c.vertex_count() * 3],
        camera: [1.0, 1.0, 0.5, 0.5],
        scale_m: 1.0,
    };
    let e = refiner.run(&wrong_size).expect_err("size").to_string();
    assert!(e.contains("takes"), "{e}");
    let wrong_grid = RefineInput {
        size: c.input_size,
        image: vec![0.0; CHANNELS * s * s],
        vertices_scaled: vec![1.0; 576 * 3],
        camera: [1.0, 1.0, 0.5, 0.5],
        scale_m: 1.0,
    };
    let e = refiner.run(&wrong_grid).expect_err("grid").to_string();
    assert!(e.contains("576 vertices"), "{e}");
    let e = Refiner::new(b"garbage".to_vec(), BackendConfig::default())
        .expect_err("not a model")
        .to_string();
    assert!(e.contains("not an ONNX model"), "{e}");
}
