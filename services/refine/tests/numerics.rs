//! The committed model run by tract in Rust against PyTorch's outputs for the same
//! inputs (`tests/fixtures/procedural`, made by `make_fixture.sh` + `training/export.py`).

use std::path::PathBuf;
use terrainmesh_dataset::npy::read_npy;
use terrainmesh_geometry::refine_input::{CHANNELS, RefineInput};
use terrainmesh_refine::{BackendConfig, OnnxModel, Refiner, Segmenter};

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

/// Max and mean of |got - want| element by element, and the mean |want| (the scale).
fn abs_differences<'a>(got: impl Iterator<Item = &'a f32>, want: &[f32]) -> (f32, f32, f32) {
    let diffs: Vec<f32> = got.zip(want).map(|(a, b)| (a - b).abs()).collect();
    let max = diffs.iter().cloned().fold(0.0, f32::max);
    let mean = diffs.iter().sum::<f32>() / diffs.len() as f32;
    let scale = want.iter().map(|v| v.abs()).sum::<f32>() / want.len() as f32;
    (max, mean, scale)
}

/// The committed segmenter + Sem Refine model run by tract against PyTorch's outputs for
/// the fixture's inputs (written by `training/train_sem_refine.py`): Sem Refine's vertex
/// logits and offsets on the refined mesh, the 2D logits, and the class scores the
/// workers sample from them: probabilities that sum to one, and the argmax of tract's
/// logits wherever PyTorch's top two logits are not within the tolerance of each other.
#[test]
fn segmenter_matches_pytorch_on_the_fixture() {
    let (ishape, image) = read_npy::<f32>(&fixture("inputs.npy")).expect("inputs");
    let segmenter = Segmenter::default_model(BackendConfig::default()).expect("segmenter");
    let want_id = std::fs::read_to_string(fixture("segment_model_id.txt")).expect("model id");
    assert_eq!(
        segmenter.model_id(),
        want_id.trim(),
        "the fixture's PyTorch logits belong to another segmenter: rerun training/train_sem_refine.py --export-only"
    );
    let (_, camera) = read_npy::<f32>(&fixture("camera.npy")).expect("camera");
    let (_, init) = read_npy::<f32>(&fixture("vertices.npy")).expect("vertices");
    let (_, offsets) =
        read_npy::<f32>(&fixture("sem_input_offsets_torch.npy")).expect("refine offsets");
    // Sem Refine labels the refined mesh, as in a worker: the fixture's init vertices
    // plus the refinement offsets train_sem_refine.py gave PyTorch (the refinement model
    // of its time; a later one rewrites offsets_torch.npy, not these).
    let refined: Vec<f32> = init.iter().zip(&offsets).map(|(a, b)| a + b).collect();
    let out = segmenter
        .run_parts(
            ishape[2] as u32,
            &image,
            &refined,
            [camera[0], camera[1], camera[2], camera[3]],
        )
        .expect("segmentation");
    let sem = out
        .sem_refine
        .as_ref()
        .expect("the committed segmenter has the Sem Refine stage");
    for (name, got, tolerance) in [
        (
            "sem_vertex_logits_torch.npy",
            sem.vertex_logits
                .iter()
                .flatten()
                .copied()
                .collect::<Vec<f32>>(),
            (1e-3, 1e-4),
        ),
        (
            "sem_vertex_offsets_torch.npy",
            sem.offsets_scaled.iter().flatten().copied().collect(),
            (MAX_ABS, MEAN_ABS),
        ),
    ] {
        let (shape, want) = read_npy::<f32>(&fixture(name)).expect("PyTorch outputs");
        assert_eq!(shape.iter().product::<usize>(), got.len(), "{name}");
        let (max, mean, scale) = abs_differences(got.iter(), &want);
        println!(
            "{name}: max |tract - torch| {max:.2e}, mean {mean:.2e} (mean |value| {scale:.4})"
        );
        assert!(
            max <= tolerance.0 && mean <= tolerance.1,
            "{name}: max {max}, mean {mean}"
        );
        // The offsets may all be zero (the shipped stage keeps the refined geometry:
        // docs/RESULTS.md, *Semantics*); the logits must not be.
        assert!(
            name.contains("offsets") || scale > 0.1,
            "{name}: all near zero, the test would prove nothing"
        );
    }
    // Against sampling the 2D logits alone (Geo Refine) at each refined vertex: a trained
    // stage relabels some vertices, else it would be a no-op and this test would prove
    // little; a shipped stage selected at epoch 0 (its class head still zero: no epoch
    // beat it on validation, `train_sem_refine.py`) gives exactly the samples, which also
    // checks the model's sampling against `ClassLogits::logits_at`.
    let manifest: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("model/segment-manifest.json"),
        )
        .expect("segment manifest"),
    )
    .expect("manifest JSON");
    let untrained = manifest["selected_epoch"].as_u64().expect("selected_epoch") == 0;
    let (mut changed, mut max_from_sampled) = (0, 0.0f32);
    for ((p, o), l) in init
        .chunks_exact(3)
        .zip(offsets.chunks_exact(3))
        .zip(&sem.vertex_logits)
    {
        let (x, y, z) = (p[0] + o[0], p[1] + o[1], (p[2] + o[2]).max(1e-3));
        let u = camera[0] * x / z + camera[2];
        let v = camera[1] * y / z + camera[3];
        let sampled = out.logits.logits_at(u as f64, v as f64);
        if terrainmesh_geometry::semantics::argmax(&sampled)
            != terrainmesh_geometry::semantics::argmax(l)
        {
            changed += 1;
        }
        for (a, b) in sampled.iter().zip(l) {
            max_from_sampled = max_from_sampled.max((a - b).abs());
        }
    }
    println!(
        "Sem Refine relabels {changed} of {} vertices (max |stage - sampled logit| {max_from_sampled:.2e}; stage selected at epoch 0: {untrained})",
        sem.vertex_logits.len()
    );
    if untrained {
        assert!(
            max_from_sampled <= 1e-3,
            "an untrained stage must give the sampled logits: {max_from_sampled}"
        );
    } else {
        assert!(
            changed > 0,
            "Sem Refine labels every vertex as sampling does"
        );
    }
    let got = out.logits;
    let (shape, want) = read_npy::<f32>(&fixture("segment_logits_torch.npy")).expect("logits");
    let side = got.side;
    assert_eq!(shape, vec![1, 5, side, side]);
    let (max, mean, scale) = abs_differences(got.data.iter(), &want);
    println!(
        "segment logits: max |tract - torch| {max:.2e}, mean {mean:.2e} (mean |logit| {scale:.3})"
    );
    assert!(max <= 1e-3 && mean <= 1e-4, "max {max}, mean {mean}");
    assert!(
        scale > 0.1,
        "the logits are all near zero: the test would prove nothing"
    );
    let plane = side * side;
    let mut classes_seen = std::collections::BTreeSet::new();
    for i in 0..plane {
        let cell = |d: &[f32]| -> [f32; 5] { std::array::from_fn(|c| d[c * plane + i]) };
        let (g, w) = (cell(&got.data), cell(&want));
        let mut sorted = w;
        sorted.sort_by(|a, b| b.total_cmp(a));
        if sorted[0] - sorted[1] > 1e-3 {
            assert_eq!(
                terrainmesh_geometry::semantics::argmax(&g),
                terrainmesh_geometry::semantics::argmax(&w),
                "cell {i}"
            );
        }
        classes_seen.insert(terrainmesh_geometry::semantics::argmax(&w));
    }
    assert!(
        classes_seen.len() >= 2,
        "one class everywhere: {classes_seen:?}"
    );
    let p = got.probabilities_at(0.37, 0.61);
    assert!((p.iter().sum::<f32>() - 1.0).abs() < 1e-5 && p.iter().all(|&v| v >= 0.0));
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
        let (max, mean, scale) = abs_differences(got.iter().flatten(), &want);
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
