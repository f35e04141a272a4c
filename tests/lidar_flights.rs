//! Flights rendered from the real LiDAR data agree with the point cloud: the median
//! |rendered depth - projected LiDAR depth| is under 0.5 m.

mod common;

use terrainmesh_dataset::flight::FlightPlan;
use terrainmesh_dataset::generate::{
    RenderSettings, SurfaceSource, build_surface, flight_poses, render_frame,
};
use terrainmesh_dataset::lidar::read_point_cloud;
use terrainmesh_dataset::sparse::NoiseModel;
use terrainmesh_geometry::Intrinsics;

fn median_depth_error(
    las: &std::path::Path,
    ortho: Option<std::path::PathBuf>,
    altitude_m: f64,
) -> (f64, usize) {
    let source = SurfaceSource::Las {
        path: las.to_path_buf(),
        ortho,
        unit_m: None,
        cell_m: None,
    };
    let hf = build_surface(&source).expect("surface");
    let cloud = read_point_cloud(las, None).expect("cloud");
    let k = Intrinsics::sensat_urban();
    let s = RenderSettings {
        intrinsics: k,
        plan: FlightPlan {
            frames: 4,
            altitude_m,
            seed: 5,
            ..Default::default()
        },
        counts: vec![500],
        noise: NoiseModel::None,
        seed: 5,
    };
    let mut errors = Vec::new();
    for (i, pose) in flight_poses(&hf, &s).iter().enumerate() {
        let frame = render_frame(&hf, &s, pose, i);
        for p in cloud.xyz.iter().step_by(3) {
            let pc = pose.camera_from_world(&nalgebra::Vector3::new(p[0], p[1], p[2]));
            let Some((u, v)) = k.project(&pc) else {
                continue;
            };
            if !k.contains(u, v) {
                continue;
            }
            if let Some(d) = frame.depth_m.depth_m(v as u32, u as u32) {
                errors.push((d as f64 - pc.z).abs());
            }
        }
    }
    errors.sort_unstable_by(f64::total_cmp);
    (errors[errors.len() / 2], errors.len())
}

#[test]
fn autzen_frames_agree_with_the_point_cloud() {
    let Some(dir) = common::real_data("autzen", "autzen_frames_agree_with_the_point_cloud") else {
        return;
    };
    let (median, n) = median_depth_error(
        &dir.join("autzen_trim.laz"),
        Some(dir.join("autzen.jpg")),
        80.0,
    );
    println!("autzen: median |rendered - LiDAR| = {median:.3} m over {n} projected returns");
    assert!(n > 10_000, "only {n} returns projected");
    assert!(median < 0.5, "median depth error {median} m");
}

#[test]
fn france_frames_agree_with_the_point_cloud() {
    let Some(dir) = common::real_data("lidar-fr", "france_frames_agree_with_the_point_cloud")
    else {
        return;
    };
    let (median, n) = median_depth_error(
        &dir.join("las_with_several_extra_byte_bloc.laz"),
        None,
        100.0,
    );
    println!("france: median |rendered - LiDAR| = {median:.3} m over {n} projected returns");
    assert!(n > 10_000);
    assert!(median < 0.5, "median depth error {median} m");
}
