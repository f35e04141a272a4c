//! The learned refinement end to end on procedural keyframes (no real data needed):
//! the Rust side reproduces the tensors PyTorch was given for the numerics fixture, and
//! the committed model improves on the initialization it starts from.

mod common;

use common::{temp_dir, terrainmesh};
use std::path::{Path, PathBuf};
use terrainmesh::drone::local_keyframe;
use terrainmesh_dataset::io::sparse_points;
use terrainmesh_dataset::layout::Sequence;
use terrainmesh_dataset::npy::read_npy;
use terrainmesh_geometry::metrics::{EvalSettings, GroundTruthSamples, evaluate_mesh};
use terrainmesh_geometry::reconstruct::Reconstructor;
use terrainmesh_refine::{BackendConfig, OnnxModel, Refiner};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("services/refine/tests/fixtures/procedural")
        .join(name)
}

/// `terrainmesh dataset render` of a procedural flight into `out` (1000 points).
fn render(out: &Path, seed: &str, frames: &str, noise: &str, scene_size_m: Option<&str>) {
    let mut args = vec![
        "dataset", "render", "--seed", seed, "--frames", frames, "--noise", noise, "--points",
        "1000", "--out",
    ];
    args.push(out.to_str().expect("utf-8"));
    if let Some(size) = scene_size_m {
        args.extend(["--scene-size-m", size]);
    }
    terrainmesh(&args);
}

/// `terrainmesh dataset export-training` of the sequence at `seq` into `out` (1000
/// points), plus `extra` arguments.
fn export_training(seq: &Path, out: &Path, extra: &[&str]) {
    let mut args = vec![
        "dataset",
        "export-training",
        "--dataset",
        seq.to_str().expect("utf-8"),
        "--out",
        out.to_str().expect("utf-8"),
        "--points",
        "1000",
    ];
    args.extend_from_slice(extra);
    terrainmesh(&args);
}

#[test]
fn exported_tensors_reproduce_the_numerics_fixture() {
    // The exact commands of services/refine/tests/fixtures/make_fixture.sh.
    let dir = temp_dir("refine-fixture");
    let seq = dir.join("seq");
    let export = dir.join("export");
    render(&seq, "7", "1", "slam", Some("300"));
    export_training(&seq, &export, &[]);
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

/// `export-training --init triangulation` makes the meshes a triangulation model refines:
/// its vertices are `init_tri`'s (the library's, with the frame's sigmas, as the export
/// alternates them), its meta.json says so, and they differ from the paper init's export.
#[test]
fn training_exports_carry_the_init_they_were_made_with() {
    use terrainmesh_geometry::reconstruct::Method;
    let dir = temp_dir("export-init");
    let seq_dir = dir.join("seq");
    render(&seq_dir, "7", "1", "slam", Some("300"));
    let export = |init: &str| {
        let out = dir.join(format!("export-{init}"));
        export_training(&seq_dir, &out, &["--init", init]);
        let meta: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(out.join("meta.json")).expect("meta.json"),
        )
        .expect("json");
        assert_eq!(meta["init"].as_str(), Some(init));
        let (_, vertices) = read_npy::<f32>(&out.join("vertices.npy")).expect("vertices");
        let (_, scale) = read_npy::<f32>(&out.join("scale_m.npy")).expect("scale");
        (vertices, scale[0])
    };
    let (tri, scale) = export("triangulation");
    let (paper, _) = export("paper");
    let seq = Sequence::open(&seq_dir, None).expect("sequence");
    // Frame 0 is even: the alternating export gives it its sigmas.
    let (points, sigma) = seq.keypoints(0, 1000, true).expect("keypoints");
    let mesh = Reconstructor::new()
        .run_with_sigma(
            Method::InitTri { grid_n: 32 },
            &seq.intrinsics,
            &points,
            sigma.as_deref(),
        )
        .expect("init_tri");
    let want: Vec<f32> = mesh
        .vertices
        .iter()
        .flat_map(|v| {
            v.iter()
                .map(|c| (c / scale as f64) as f32)
                .collect::<Vec<_>>()
        })
        .collect();
    assert_eq!(tri.len(), want.len());
    let worst = tri
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(worst <= 1e-6, "init_tri export off by {worst}");
    let moved = tri
        .iter()
        .zip(&paper)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(moved > 1e-3, "the two inits exported the same mesh");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn refinement_improves_on_init_on_an_unseen_procedural_scene() {
    // Scene 3 is the procedural test scene: the model never trained on it.
    let dir = temp_dir("refine-scene3");
    let seq_dir = dir.join("seq");
    render(&seq_dir, "3", "6", "slam", None);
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
            .run(refiner.contract().init_method(), &k, &points)
            .expect("init");
        let refined = refiner
            .refine_mesh(&k, &rgb, &init, &points, None)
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

/// The property the contract is designed for, through the workers' pipeline with the
/// committed model: the same keyframe with every keypoint depth (and sigma) times `s`
/// gives the refined mesh times `s` (the network sees identical tensors).
#[test]
fn refinement_is_scale_equivariant_end_to_end() {
    use std::sync::Arc;
    use terrainmesh_geometry::SparsePoint;
    use terrainmesh_reconstruct::pipeline::Pipeline;
    let dir = temp_dir("refine-scale");
    let seq_dir = dir.join("seq");
    render(&seq_dir, "5", "2", "sfm", Some("300"));
    let seq = Sequence::open(&seq_dir, None).expect("sequence");
    let refiner = Arc::new(Refiner::default_model(BackendConfig::default()).expect("model"));
    let init_method = refiner.contract().init_method();
    let pipeline = Pipeline::refining(refiner, None);
    for i in 0..seq.frames.len() {
        let (points, sigma) = seq.keypoints(i, 1000, true).expect("keypoints");
        let keyframe = |factor: f64, with_sigma: bool| {
            let scaled = points
                .iter()
                .map(|p| SparsePoint {
                    depth_m: p.depth_m * factor,
                    ..*p
                })
                .collect();
            let sigma_m = with_sigma
                .then(|| {
                    sigma
                        .as_ref()
                        .map(|s| s.iter().map(|x| x * factor).collect())
                })
                .flatten();
            local_keyframe(seq.intrinsics, seq.rgb(i).expect("rgb"), scaled, sigma_m)
        };
        for with_sigma in [false, true] {
            let base = pipeline.run(&keyframe(1.0, with_sigma)).expect("refine");
            assert_eq!(base.method, "refine_1024");
            let mut moved = 0.0;
            for factor in [0.35, 2.0] {
                let far = pipeline.run(&keyframe(factor, with_sigma)).expect("refine");
                let mut worst = 0.0f64;
                for (a, b) in base.mesh.vertices.iter().zip(&far.mesh.vertices) {
                    worst = worst.max((a * factor - b).norm() / b.norm());
                }
                println!(
                    "frame {i}, sigma {with_sigma}, x{factor}: worst relative vertex difference {worst:.2e}"
                );
                assert!(worst < 1e-4, "refinement is not scale-equivariant: {worst}");
            }
            let init = Pipeline::standard(init_method)
                .run(&keyframe(1.0, with_sigma))
                .expect("init");
            for (a, b) in base.mesh.vertices.iter().zip(&init.mesh.vertices) {
                moved += (a - b).norm();
            }
            assert!(
                moved > 0.0,
                "the model moved nothing: the test would prove nothing"
            );
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The guard's wiring in the workers' pipeline: a rejecting guard ships the initialized
/// mesh and says so in the method, an accepting one ships the network's mesh, and the
/// decision carries both keypoint fits.
#[test]
fn guard_falls_back_to_the_initialized_mesh_and_says_so() {
    use std::sync::Arc;
    use terrainmesh_geometry::guard::{Anchoring, RefineGuard};
    use terrainmesh_reconstruct::pipeline::Pipeline;
    let dir = temp_dir("refine-guard");
    let seq_dir = dir.join("seq");
    render(&seq_dir, "9", "1", "slam", Some("300"));
    let seq = Sequence::open(&seq_dir, None).expect("sequence");
    let kf = local_keyframe(
        seq.intrinsics,
        seq.rgb(0).expect("rgb"),
        sparse_points(&seq.sparse(0, 1000).expect("sparse")),
        None,
    );
    let refiner = Arc::new(Refiner::default_model(BackendConfig::default()).expect("model"));
    let m = refiner.contract().init_method();
    let init = Pipeline::standard(m).run(&kf).expect("init");
    let reject = RefineGuard {
        max_ratio: 0.0,
        slack_rel: -1.0,
        sigma_factor: 0.0,
        sigma_excess_max: f64::INFINITY,
        anchoring: Anchoring {
            rel: 0.0,
            ..RefineGuard::default().anchoring
        },
        ..RefineGuard::default()
    };
    let out = Pipeline::refining(refiner.clone(), Some(reject))
        .run(&kf)
        .expect("run");
    assert_eq!(out.method, format!("{}_fallback", m.name()));
    assert_eq!(out.mesh.vertices, init.mesh.vertices);
    let d = out.guard.expect("decision");
    assert!(!d.accepted && d.init.median_rel > 0.0 && d.refined.median_rel > 0.0);
    let accept = RefineGuard {
        max_ratio: f64::INFINITY,
        slack_rel: 0.0,
        sigma_factor: 0.0,
        sigma_excess_max: f64::INFINITY,
        anchoring: Anchoring {
            rel: 0.0,
            ..RefineGuard::default().anchoring
        },
        ..RefineGuard::default()
    };
    let out = Pipeline::refining(refiner, Some(accept))
        .run(&kf)
        .expect("run");
    assert_eq!(out.method, "refine_1024");
    assert_ne!(out.mesh.vertices, init.mesh.vertices);
    let _ = std::fs::remove_dir_all(&dir);
}

/// The keypoint correction's wiring in the workers' pipeline: it runs last in the guard,
/// on the mesh anchoring and despiking made, with a candidate strength of the shipped
/// rule; it scales vertices along their camera rays (every vertex keeps its pixel) and
/// brings the mesh nearer the keypoints. Exact keypoints, so the network's residual at
/// them is its own smooth error.
#[test]
fn keypoint_correction_moves_vertices_along_their_rays_towards_the_keypoints() {
    use std::sync::Arc;
    use terrainmesh_geometry::guard::{RefineGuard, keypoint_fit};
    use terrainmesh_geometry::keypoint_correction::KeypointCorrection;
    use terrainmesh_reconstruct::pipeline::Pipeline;
    let dir = temp_dir("refine-correction");
    let seq_dir = dir.join("seq");
    render(&seq_dir, "9", "3", "none", Some("300"));
    let seq = Sequence::open(&seq_dir, None).expect("sequence");
    let k = seq.intrinsics;
    let refiner = Arc::new(Refiner::default_model(BackendConfig::default()).expect("model"));
    let on = RefineGuard::default();
    let off = RefineGuard {
        correction: KeypointCorrection::OFF,
        ..on
    };
    let (with, without) = (
        Pipeline::refining(refiner.clone(), Some(on)),
        Pipeline::refining(refiner, Some(off)),
    );
    for i in 0..seq.frames.len() {
        let points = sparse_points(&seq.sparse(i, 1000).expect("sparse"));
        let kf = local_keyframe(k, seq.rgb(i).expect("rgb"), points.clone(), None);
        let corrected = with.run(&kf).expect("run");
        let plain = without.run(&kf).expect("run");
        let d = corrected.guard.expect("decision");
        assert_eq!(
            plain.guard.expect("decision").correction_reason(),
            "not_run"
        );
        assert_eq!(d.correction_reason(), "applied", "{d:?}");
        let mu = d.correction.prior_weight.expect("applied");
        assert!(on.correction.prior_weights.contains(&mu));
        assert_eq!(corrected.mesh.faces, plain.mesh.faces);
        for (a, b) in corrected.mesh.vertices.iter().zip(&plain.mesh.vertices) {
            let (pa, pb) = (
                k.project(a).expect("in front"),
                k.project(b).expect("in front"),
            );
            assert!((pa.0 - pb.0).abs() < 1e-6 && (pa.1 - pb.1).abs() < 1e-6);
        }
        assert_ne!(corrected.mesh.vertices, plain.mesh.vertices);
        let (fit_with, fit_without) = (
            keypoint_fit(&k, &corrected.mesh, &points).median_rel,
            keypoint_fit(&k, &plain.mesh, &points).median_rel,
        );
        println!("frame {i}: prior weight {mu}, keypoint fit {fit_without:.2e} -> {fit_with:.2e}");
        assert!(fit_with < fit_without);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The segment stage's two ways of labelling a mesh on the same keyframe: sampling the
/// 2D segmentation (Geo Refine) leaves the refined vertices where they are; Sem Refine
/// (the committed `terrainmesh-segment/2` model) gives every vertex the stage's class
/// probabilities and moves the refined mesh by the stage's offsets (checked against the
/// model run directly on the same tensors), but never the guard's init fallback (the
/// stage was trained on refined meshes only).
#[test]
fn sem_refine_labels_the_refined_mesh_and_applies_its_offsets_but_not_to_a_fallback() {
    use std::sync::Arc;
    use terrainmesh_geometry::guard::{Anchoring, RefineGuard};
    use terrainmesh_geometry::refine_input::{build_refine_input, vertices_scaled};
    use terrainmesh_geometry::semantics::softmax;
    use terrainmesh_reconstruct::pipeline::{Pipeline, Semantics};
    use terrainmesh_refine::Segmenter;
    let dir = temp_dir("sem-refine");
    let seq_dir = dir.join("seq");
    render(&seq_dir, "3", "1", "slam", None);
    let seq = Sequence::open(&seq_dir, None).expect("sequence");
    let (k, rgb) = (seq.intrinsics, seq.rgb(0).expect("rgb"));
    let points = sparse_points(&seq.sparse(0, 1000).expect("sparse"));
    let kf = local_keyframe(k, rgb.clone(), points.clone(), None);
    let refiner = Arc::new(Refiner::default_model(BackendConfig::default()).expect("model"));
    let segmenter =
        Arc::new(Segmenter::default_model(BackendConfig::default()).expect("segmenter"));
    assert!(
        segmenter.has_sem_refine(),
        "the committed segmenter has the stage"
    );
    let m = refiner.contract().init_method();
    let run = |guard: RefineGuard, semantics: Semantics| {
        Pipeline::refining(refiner.clone(), Some(guard))
            .with_segmentation(segmenter.clone(), semantics)
            .expect("segment stage")
            .run(&kf)
            .expect("run")
    };
    let guard = |max_ratio: f64, slack_rel: f64| RefineGuard {
        max_ratio,
        slack_rel,
        sigma_factor: 0.0,
        sigma_excess_max: f64::INFINITY,
        anchoring: Anchoring {
            rel: 0.0,
            ..RefineGuard::default().anchoring
        },
        ..RefineGuard::default()
    };
    let (accept, reject) = (guard(f64::INFINITY, 0.0), guard(0.0, -1.0));
    let geo = run(accept, Semantics::Sampled);
    let sem = run(accept, Semantics::SemRefine);
    assert_eq!(
        (geo.method.as_str(), sem.method.as_str()),
        ("refine_1024", "refine_1024")
    );
    assert_eq!(geo.semantics, Some(Semantics::Sampled));
    assert_eq!(sem.semantics, Some(Semantics::SemRefine));
    // The model by hand on the same tensors: the network input of the initialized mesh,
    // the refined mesh's vertices in units of the depth scale.
    let init = Pipeline::standard(m).run(&kf).expect("init");
    let input = build_refine_input(&k, &rgb, &init.mesh, &points, None, 256).expect("input");
    let scale = input.scale_m;
    let direct = segmenter
        .run_parts(
            input.size,
            &input.image,
            &vertices_scaled(&geo.mesh, scale),
            input.camera,
        )
        .expect("direct run");
    let stage = direct.sem_refine.expect("Sem Refine outputs");
    for ((g, s), o) in geo
        .mesh
        .vertices
        .iter()
        .zip(&sem.mesh.vertices)
        .zip(&stage.offsets_scaled)
    {
        let want = [g.x, g.y, g.z]
            .iter()
            .zip(o)
            .map(|(c, d)| c + *d as f64 * scale)
            .collect::<Vec<f64>>();
        for (got, want) in [s.x, s.y, s.z].iter().zip(&want) {
            assert!((got - want).abs() <= 1e-9 * scale, "{got} vs {want}");
        }
    }
    let scores = sem.mesh.class_scores.as_ref().expect("sem scores");
    assert_eq!(scores.len(), sem.mesh.vertices.len());
    for (p, l) in scores.iter().zip(&stage.vertex_logits) {
        assert_eq!(*p, softmax(*l));
        assert!((p.iter().sum::<f32>() - 1.0).abs() < 1e-4 && p.iter().all(|&v| v >= 0.0));
    }
    assert_ne!(
        geo.mesh.class_scores.as_ref(),
        Some(scores),
        "Sem Refine's scores are the sampled ones"
    );
    // The same 2D segmentation underneath both.
    assert_eq!(geo.class_logits, sem.class_logits);
    // On the guard's fallback the stage labels but does not move.
    let geo_fallback = run(reject, Semantics::Sampled);
    let sem_fallback = run(reject, Semantics::SemRefine);
    assert_eq!(sem_fallback.method, format!("{}_fallback", m.name()));
    assert_eq!(sem_fallback.mesh.vertices, geo_fallback.mesh.vertices);
    assert!(sem_fallback.mesh.class_scores.is_some());
    let _ = std::fs::remove_dir_all(&dir);
}

/// The image ablation of `eval --image grey`: only the learned stages read the image, so
/// SD-tri and init are the same to the bit with a grey image, and the refinement is not
/// (the committed model reads its RGB channels).
#[test]
fn grey_image_ablation_changes_only_the_stages_that_read_the_image() {
    let dir = temp_dir("refine-grey");
    let seq = dir.join("seq");
    render(&seq, "3", "2", "slam", None);
    let eval = |image: &str| -> serde_json::Value {
        let json = dir.join(format!("eval-{image}.json"));
        terrainmesh(&[
            "eval",
            "--dataset",
            seq.to_str().expect("utf-8"),
            "--methods",
            "sdtri,init,refine",
            "--segmenter",
            "none",
            "--image",
            image,
            "--json",
            json.to_str().expect("utf-8"),
        ]);
        serde_json::from_str(&std::fs::read_to_string(&json).expect("eval json")).expect("json")
    };
    let photo = eval("as-is");
    let grey = eval("grey");
    assert_eq!(photo["image"], "as-is");
    assert_eq!(grey["image"], "grey");
    for key in ["sdtri", "init_1024"] {
        assert!(photo[key]["l1_m"].is_number(), "{key} missing: {photo}");
        assert_eq!(photo[key], grey[key], "{key} read the image");
    }
    let (a, b) = (&photo["refine_1024"]["l1_m"], &grey["refine_1024"]["l1_m"]);
    assert!(
        a.is_number() && b.is_number(),
        "refine_1024 missing: {photo}"
    );
    assert_ne!(a, b, "the refinement ignored the image entirely");
    // Best effort: a temp folder left behind costs nothing and fails no assertion.
    let _ = std::fs::remove_dir_all(&dir);
}
