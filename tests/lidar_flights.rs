//! Flights rendered from the real LiDAR data agree with the point cloud: the median
//! |rendered depth - projected LiDAR depth| is under 0.5 m.

mod common;

use terrainmesh_dataset::derived_classes::{ClassLabels, ClassRules, agreement};
use terrainmesh_dataset::flight::FlightPlan;
use terrainmesh_dataset::generate::{
    RenderSettings, SurfaceSource, build_surface, flight_poses, render_frame,
};
use terrainmesh_dataset::lidar::read_point_clouds;
use terrainmesh_dataset::sparse::NoiseModel;
use terrainmesh_geometry::Intrinsics;

/// Median |rendered depth - projected LiDAR depth| over 4 frames, the number of returns
/// compared, and the mean per-frame standard deviation of the images' grey level.
/// `classes`: compare only returns of these LAS classes (all when `None`).
fn median_depth_error(
    las: &[std::path::PathBuf],
    ortho: Option<std::path::PathBuf>,
    altitude_m: f64,
    classes: Option<&[u8]>,
) -> (f64, usize, f64) {
    let source = SurfaceSource::Las {
        paths: las.to_vec(),
        ortho,
        unit_m: None,
        cell_m: None,
        classes: ClassLabels::file(),
    };
    let hf = build_surface(&source).expect("surface");
    let cloud = read_point_clouds(las, None).expect("cloud");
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
        noise_scale: 1.0,
        seed: 5,
    };
    let mut errors = Vec::new();
    let mut grey_sd = 0.0;
    let poses = flight_poses(&hf, &s);
    for (i, pose) in poses.iter().enumerate() {
        let frame = render_frame(&hf, &s, pose, i);
        let grey: Vec<f64> = frame
            .rgb
            .data
            .chunks_exact(3)
            .map(|p| (p[0] as f64 + p[1] as f64 + p[2] as f64) / 3.0)
            .collect();
        let mean = grey.iter().sum::<f64>() / grey.len() as f64;
        grey_sd += (grey.iter().map(|g| (g - mean).powi(2)).sum::<f64>() / grey.len() as f64)
            .sqrt()
            / poses.len() as f64;
        for (p, class) in cloud.xyz.iter().zip(&cloud.las_class).step_by(3) {
            if classes.is_some_and(|c| !c.contains(class)) {
                continue;
            }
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
    (errors[errors.len() / 2], errors.len(), grey_sd)
}

#[test]
fn autzen_frames_agree_with_the_point_cloud() {
    let Some(dir) = common::real_data("autzen", "autzen_frames_agree_with_the_point_cloud") else {
        return;
    };
    let (median, n, _) = median_depth_error(
        &[dir.join("autzen_trim.laz")],
        Some(dir.join("autzen.jpg")),
        80.0,
        None,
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
    let (median, n, _) = median_depth_error(
        &[dir.join("las_with_several_extra_byte_bloc.laz")],
        None,
        100.0,
        None,
    );
    println!("france: median |rendered - LiDAR| = {median:.3} m over {n} projected returns");
    assert!(n > 10_000);
    assert!(median < 0.5, "median depth error {median} m");
}

/// Delft: two adjacent AHN3 tiles merged into one surface, textured from their classes
/// (the clouds have no colours): the images are not flat grey and the depths agree.
#[test]
fn delft_tiles_merge_and_get_class_textures() {
    let Some(dir) = common::real_data("delft", "delft_tiles_merge_and_get_class_textures") else {
        return;
    };
    let tiles = [
        dir.join("ahn3_cropped_1.laz"),
        dir.join("ahn3_cropped_2.laz"),
    ];
    let cloud = read_point_clouds(&tiles, None).expect("cloud");
    assert!(!cloud.has_color);
    let (lo, hi) = cloud.xyz.iter().fold(
        ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]),
        |(lo, hi), p| {
            (
                [lo[0].min(p[0]), lo[1].min(p[1])],
                [hi[0].max(p[0]), hi[1].max(p[1])],
            )
        },
    );
    // 192 + 72 m side by side, 228 m tall (data README).
    assert!((hi[0] - lo[0] - 264.0).abs() < 3.0 && (hi[1] - lo[1] - 228.0).abs() < 3.0);
    // Ground, buildings and bridges: Delft's trees (class 1) have many returns under
    // the canopy, which the highest-return surface hides by design.
    let (median, n, grey_sd) = median_depth_error(&tiles, None, 60.0, Some(&[2, 6, 26]));
    println!(
        "delft: median |rendered - LiDAR| = {median:.3} m over {n} returns, grey sd {grey_sd:.1}"
    );
    assert!(n > 10_000);
    assert!(median < 0.5, "median depth error {median} m");
    assert!(grey_sd > 10.0, "class texture too flat: grey sd {grey_sd}");
}

/// Sevilla: tall, steep buildings from sparse LiDAR, class-textured.
#[test]
fn sevilla_frames_agree_with_the_point_cloud() {
    let Some(dir) = common::real_data("sevilla", "sevilla_frames_agree_with_the_point_cloud")
    else {
        return;
    };
    let (median, n, grey_sd) = median_depth_error(&[dir.join("catedral.laz")], None, 120.0, None);
    println!(
        "sevilla: median |rendered - LiDAR| = {median:.3} m over {n} returns, grey sd {grey_sd:.1}"
    );
    assert!(n > 5_000);
    assert!(median < 0.5, "median depth error {median} m");
    assert!(grey_sd > 10.0, "class texture too flat: grey sd {grey_sd}");
}

/// The derived classes (`render --classes`) against the classes of the classified tiles:
/// the ground filter finds the ground of France and Delft, and colour tells France's
/// vegetation from its ground (training/README.md, *Derived classes*, has the table).
#[test]
fn derived_classes_agree_with_the_classified_tiles() {
    let Some(fr) = common::real_data(
        "lidar-fr",
        "derived_classes_agree_with_the_classified_tiles",
    ) else {
        return;
    };
    let Some(delft) = common::real_data("delft", "derived_classes_agree_with_the_classified_tiles")
    else {
        return;
    };
    let rules = ClassRules {
        roads: false,
        ..ClassRules::default()
    };
    let iou = |found: &terrainmesh_dataset::derived_classes::ClassAgreement, name: &str| {
        found
            .iou
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| *v)
            .unwrap_or_else(|| panic!("no {name} IoU in {found:?}"))
    };
    let cloud = read_point_clouds(&[fr.join("las_with_several_extra_byte_bloc.laz")], None)
        .expect("france");
    let found = agreement(&cloud, &rules, [0.0, 0.0, 1.0, 1.0]).expect("agreement");
    assert!(iou(&found, "ground") > 0.99, "{found:?}");
    assert!(iou(&found, "vegetation") > 0.75, "{found:?}");
    let cloud = read_point_clouds(
        &[
            delft.join("ahn3_cropped_1.laz"),
            delft.join("ahn3_cropped_2.laz"),
        ],
        None,
    )
    .expect("delft");
    let found = agreement(&cloud, &rules, [0.0, 0.0, 1.0, 1.0]).expect("agreement");
    assert!(iou(&found, "ground") > 0.9, "{found:?}");
    // No colours: nothing off the ground is guessed.
    let building = terrainmesh_geometry::classes::BUILDING as usize;
    let vegetation = terrainmesh_geometry::classes::VEGETATION as usize;
    assert!(
        found
            .confusion
            .iter()
            .all(|row| row[building] == 0 && row[vegetation] == 0)
    );
}
