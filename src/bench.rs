//! `terrainmesh bench`: single-threaded micro-benchmarks on a procedural keyframe.

use anyhow::{Context, Result};
use serde_json::json;
use std::time::Instant;
use terrainmesh_dataset::flight::FlightPlan;
use terrainmesh_dataset::generate::{RenderSettings, flight_poses, render_frame};
use terrainmesh_dataset::io::sparse_points;
use terrainmesh_dataset::procedural::{SceneParams, procedural_scene};
use terrainmesh_dataset::sparse::NoiseModel;
use terrainmesh_geometry::edt::edt_of_sparse_depth;
use terrainmesh_geometry::metrics::point_metrics;
use terrainmesh_geometry::raster::{Raster, rasterize_into};
use terrainmesh_geometry::sdtri::sdtri_mesh;
use terrainmesh_geometry::{GridMesh, InitSolver, Intrinsics, TriMesh};

/// Median wall time of `f` over `repeats` runs (after one warm-up), milliseconds.
fn median_ms(repeats: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut t: Vec<f64> = (0..repeats.max(1))
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_unstable_by(f64::total_cmp);
    t[t.len() / 2]
}

/// The benchmarks' keyframe: the second frame of a procedural flight, 512x512, 1000 SLAM
/// keypoints.
pub(crate) fn bench_frame() -> (terrainmesh_dataset::layout::FrameData, Intrinsics) {
    let k = Intrinsics::sensat_urban();
    let hf = procedural_scene(&SceneParams {
        size_m: 240.0,
        cell_m: 0.25,
        seed: 1,
    });
    let settings = RenderSettings {
        intrinsics: k,
        plan: FlightPlan {
            frames: 3,
            ..Default::default()
        },
        counts: vec![1000],
        noise: NoiseModel::Slam,
        noise_scale: 1.0,
        seed: 1,
    };
    let pose = flight_poses(&hf, &settings)[1];
    (render_frame(&hf, &settings, &pose, 1), k)
}

pub fn run(json_out: bool, repeats: usize, model: Option<&std::path::Path>) -> Result<()> {
    let (frame, k) = bench_frame();
    let sparse = &frame.sparse[0].1;
    let points = sparse_points(sparse);
    let solver = InitSolver::new(GridMesh::new(32, k.width, k.height)?, k)?;
    let init_ms = median_ms(repeats, || {
        std::hint::black_box(solver.solve(&points).ok());
    });
    let init = solver.solve(&points).context("init")?;
    let mesh = TriMesh::new(init.vertices_camera_m.clone(), solver.grid().faces.clone());
    let mut raster = Raster::new(k.width, k.height);
    let raster_ms = median_ms(repeats, || {
        raster.clear();
        rasterize_into(&k, &mesh.vertices, &mesh.faces, &mut raster);
    });
    let edt_ms = median_ms(repeats, || {
        std::hint::black_box(edt_of_sparse_depth(sparse));
    });
    let sdtri_ms = median_ms(repeats, || {
        std::hint::black_box(sdtri_mesh(&k, &points).ok());
    });
    let mut rng = rand_chacha_rng(3);
    let p = mesh.sample_surface(10_000, &mut rng)?;
    let gt_mesh = terrainmesh_geometry::metrics::pseudo_gt_mesh(&k, &frame.depth_m, 1);
    let q = gt_mesh.sample_surface(10_000, &mut rng)?;
    let chamfer_ms = median_ms(repeats, || {
        std::hint::black_box(point_metrics(&p, &q, 0.5).ok());
    });
    // The whole worker pipeline on one PNG keyframe: decode, init, render, EDT, network,
    // offsets, guard, segmenter, colours, with the committed models (or `model`) on this
    // build's backend, as the default workers run it.
    let kf = terrainmesh::drone::keyframe_from_frame(&frame, k, 1, "bench", "bench")?;
    let refiner = std::sync::Arc::new(crate::evaluate::load_refiner(model)?);
    let segmenter = std::sync::Arc::new(
        <terrainmesh_refine::Segmenter as terrainmesh_refine::OnnxModel>::default_model(
            terrainmesh_refine::BackendConfig::default(),
        )?,
    );
    let pipeline = terrainmesh_reconstruct::pipeline::Pipeline::refining(
        refiner.clone(),
        Some(terrainmesh_geometry::guard::RefineGuard::default()),
    )
    .with_segmentation(
        segmenter.clone(),
        terrainmesh_reconstruct::pipeline::Semantics::default(),
    )?;
    pipeline.run(&kf)?;
    let frame_repeats = repeats.clamp(1, 20);
    // Each run's stage timings too, for the per-stage medians.
    let mut stage_runs: Vec<Vec<terrainmesh_geometry::keyframe::StageTiming>> = Vec::new();
    let frame_ms = median_ms(frame_repeats, || {
        if let Ok(out) = std::hint::black_box(pipeline.run(&kf)) {
            stage_runs.push(out.timings);
        }
    });
    let frame_stages_ms = stage_medians(&stage_runs);
    // Its two refinement parts alone: the network's input tensor (resampled image, init
    // depth, EDT, sigma and disagreement channels) and one network run on it.
    let input_size = refiner.contract().input_size;
    let input = terrainmesh_geometry::refine_input::build_refine_input(
        &k, &frame.rgb, &mesh, &points, None, input_size,
    )?;
    let refine_input_ms = median_ms(repeats, || {
        std::hint::black_box(
            terrainmesh_geometry::refine_input::build_refine_input(
                &k, &frame.rgb, &mesh, &points, None, input_size,
            )
            .ok(),
        );
    });
    let network_ms = median_ms(frame_repeats, || {
        std::hint::black_box(refiner.run(&input).ok());
    });
    // The segmenter alone on the same input (the workers share it with the refinement).
    let segment_network_ms = median_ms(frame_repeats, || {
        std::hint::black_box(segmenter.run(&input).ok());
    });
    // The refinement guard as the worker runs it (fit of both meshes at the keypoints,
    // anchoring), on the init raster the network's input was built from.
    let init_raster = terrainmesh_geometry::raster::rasterize_depth(&k, &mesh);
    let refined = refiner.refine_mesh_in(&k, &frame.rgb, &mesh, &init_raster, &points, None)?;
    let guard = terrainmesh_geometry::guard::RefineGuard::default();
    // A worker's solver cache, built on its first frame, serves the held-out init.
    let reconstructor = terrainmesh_geometry::reconstruct::Reconstructor::new();
    let guard_ms = median_ms(repeats, || {
        std::hint::black_box(guard.apply(
            &reconstructor,
            &k,
            &mesh,
            &init_raster,
            &refined,
            &points,
            None,
        ));
    });
    // Its last rule alone: the keypoint correction (cross-validated strength) of the
    // refined mesh.
    let solver = reconstructor.solver(refiner.contract().grid_n, &k)?;
    let correction_ms = median_ms(repeats, || {
        std::hint::black_box(
            terrainmesh_geometry::keypoint_correction::correct_to_keypoints(
                &solver,
                &k,
                &refined,
                &points,
                &guard.correction,
            )
            .ok(),
        );
    });
    // Non-rigid CPD on the fixture's point sets (tests/fixtures/cpd: the same sets pycpd
    // registered; its script prints pycpd's time on them).
    let fixture: serde_json::Value =
        serde_json::from_str(include_str!("../tests/fixtures/cpd/cpd_pycpd.json"))?;
    let mut cpd_ms = Vec::new();
    for case in fixture["cases"].as_array().context("cpd fixture cases")? {
        let params: terrainmesh_geometry::cpd::CpdParams =
            serde_json::from_value(case["params"].clone())?;
        let pts = |v: &serde_json::Value| -> Result<Vec<nalgebra::Vector3<f64>>> {
            v.as_array()
                .context("points")?
                .iter()
                .map(|p| {
                    let p: [f64; 3] = serde_json::from_value(p.clone())?;
                    Ok(nalgebra::Vector3::new(p[0], p[1], p[2]))
                })
                .collect()
        };
        let (source, target) = (pts(&case["source"])?, pts(&case["target"])?);
        cpd_ms.push((
            source.len(),
            target.len(),
            median_ms(repeats, || {
                std::hint::black_box(
                    terrainmesh_geometry::cpd::register(&source, &target, &params).ok(),
                );
            }),
            case["pycpd_ms"].as_f64().unwrap_or(f64::NAN),
        ));
    }
    // Ingest's full decode of each new keyframe's image (`verify_image`, the check that a
    // truncated or lying PNG/JPEG never reaches a worker): the 512x512 frame, and the
    // same content tiled to a 12-megapixel (4000x3000) camera image.
    let limits = terrainmesh_proto::codec::KeyframeLimits::default();
    let (tw, th) = (4000u32, 3000u32);
    let src = &frame.rgb;
    let tiled = tiled_rgb(src, tw, th);
    let mut verify = Vec::new();
    for (name, w, h, data) in [
        ("512x512", src.width, src.height, &src.data[..]),
        ("4000x3000", tw, th, &tiled[..]),
    ] {
        for (format, wrap) in [
            (
                image::ImageFormat::Png,
                terrainmesh_geometry::keyframe::ImageData::Png
                    as fn(Vec<u8>) -> terrainmesh_geometry::keyframe::ImageData,
            ),
            (
                image::ImageFormat::Jpeg,
                terrainmesh_geometry::keyframe::ImageData::Jpeg,
            ),
        ] {
            let bytes = encode_rgb(w, h, data, format)?;
            let size = bytes.len();
            let img = wrap(bytes);
            terrainmesh_proto::codec::verify_image(&img, &limits)
                .map_err(|e| anyhow::anyhow!("verify_image: {e}"))?;
            let ms = median_ms(repeats.clamp(1, 10), || {
                std::hint::black_box(terrainmesh_proto::codec::verify_image(&img, &limits).ok());
            });
            verify.push(json!({
                "image": name,
                "format": format!("{format:?}").to_lowercase(),
                "bytes": size,
                "ms": ms,
            }));
        }
    }
    let (frame_key, network_key) = match terrainmesh_refine::backend_name() {
        "tract" => ("frame_ms", "network_ms"),
        _ => ("frame_ms_onnxruntime", "network_ms_onnxruntime"),
    };
    let result = json!({
        frame_key: frame_ms,
        network_key: network_ms,
        "refine_input_ms": refine_input_ms,
        "segment_network_ms": segment_network_ms,
        "segmenter": segmenter.model_id(),
        "guard_ms": guard_ms,
        "correction_ms": correction_ms,
        "frame_stages_ms": frame_stages_ms.iter().map(|(name, ms)| json!({"stage": name, "ms": ms})).collect::<Vec<_>>(),
        "model": refiner.model_id(),
        "backend": terrainmesh_refine::backend_name(),
        "init_ms": init_ms,
        "raster_ms": raster_ms,
        "edt_ms": edt_ms,
        "sdtri_ms": sdtri_ms,
        "chamfer_ms": chamfer_ms,
        "cpd_ms": cpd_ms.last().map(|c| c.2),
        "cpd": cpd_ms.iter().map(|c| json!({"source": c.0, "target": c.1, "rust_ms": c.2, "pycpd_ms_when_fixture_made": c.3})).collect::<Vec<_>>(),
        "verify_image": verify,
        "points": points.len(),
        "grid_vertices": solver.grid().vertex_count(),
        "repeats": repeats,
        "threads": 1,
    });
    if json_out {
        println!("{}", serde_json::to_string_pretty(&result)?);
    } else {
        println!(
            "init_ms    {init_ms:8.3}  (n = 1024, {} points, assemble + factor + solve)",
            points.len()
        );
        println!("raster_ms  {raster_ms:8.3}  (512x512 depth, 1024-vertex mesh)");
        println!("edt_ms     {edt_ms:8.3}  (512x512)");
        println!("sdtri_ms   {sdtri_ms:8.3}  ({} points)", points.len());
        println!("chamfer_ms {chamfer_ms:8.3}  (10,000 vs 10,000, both directions, k-d trees)");
        for (m, n, ms, py) in &cpd_ms {
            println!(
                "cpd_ms     {ms:8.3}  (non-rigid, {m} source x {n} target points; pycpd {py:.1} ms on the same sets)"
            );
        }
        for v in &verify {
            println!(
                "verify_ms  {:8.3}  (ingest's full decode of a {} {}, {} bytes)",
                v["ms"].as_f64().unwrap_or(f64::NAN),
                v["image"].as_str().unwrap_or(""),
                v["format"].as_str().unwrap_or(""),
                v["bytes"]
            );
        }
        println!(
            "refine_input_ms {refine_input_ms:8.3}  (the network's {input_size}x{input_size} input tensor)"
        );
        println!(
            "{network_key:<10} {network_ms:8.3}  (one network run, {} backend)",
            terrainmesh_refine::backend_name()
        );
        println!(
            "segment_network_ms {segment_network_ms:8.3}  (one run of the segment model on the same input: 2D segmenter + Sem Refine stage, {}, {} backend)",
            segmenter.model_id(),
            terrainmesh_refine::backend_name()
        );
        println!(
            "guard_ms   {guard_ms:8.3}  (the refinement guard: both meshes' keypoint fit, anchoring, despiking, keypoint correction)"
        );
        println!(
            "correction_ms {correction_ms:5.3}  (of it, the keypoint correction: candidates scored on held-out folds, then applied)"
        );
        for (name, ms) in &frame_stages_ms {
            println!("  stage {name:<8} {ms:8.3}  (median over the frame runs)");
        }
        println!(
            "{frame_key:<10} {frame_ms:8.3}  (whole worker pipeline, 512x512 PNG keyframe, model {}, segmenter {}, {} backend, median of {frame_repeats})",
            refiner.model_id(),
            segmenter.model_id(),
            terrainmesh_refine::backend_name()
        );
    }
    Ok(())
}

/// Per stage (in pipeline order), the median of its duration over `runs`, milliseconds.
fn stage_medians(runs: &[Vec<terrainmesh_geometry::keyframe::StageTiming>]) -> Vec<(String, f64)> {
    let Some(first) = runs.first() else {
        return Vec::new();
    };
    first
        .iter()
        .enumerate()
        .map(|(i, stage)| {
            let mut t: Vec<f64> = runs
                .iter()
                .filter_map(|run| run.get(i).map(|s| s.duration_ms))
                .collect();
            t.sort_unstable_by(f64::total_cmp);
            (stage.stage.clone(), t[t.len() / 2])
        })
        .collect()
}

/// `src` repeated to fill `width` x `height` (RGB8): camera-sized content for benchmarks.
pub(crate) fn tiled_rgb(src: &terrainmesh_geometry::Image<u8>, width: u32, height: u32) -> Vec<u8> {
    (0..height)
        .flat_map(|y| (0..width).map(move |x| (x, y)))
        .flat_map(|(x, y)| {
            let i = (((y % src.height) * src.width + x % src.width) * 3) as usize;
            [src.data[i], src.data[i + 1], src.data[i + 2]]
        })
        .collect()
}

/// RGB8 pixels encoded as PNG or JPEG.
pub(crate) fn encode_rgb(
    width: u32,
    height: u32,
    data: &[u8],
    format: image::ImageFormat,
) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    image::write_buffer_with_format(
        &mut std::io::Cursor::new(&mut out),
        data,
        width,
        height,
        image::ExtendedColorType::Rgb8,
        format,
    )?;
    Ok(out)
}

fn rand_chacha_rng(seed: u64) -> rand_chacha::ChaCha8Rng {
    use rand::SeedableRng;
    rand_chacha::ChaCha8Rng::seed_from_u64(seed)
}
