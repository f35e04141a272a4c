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

/// The tiles' CRS as the files name it: a GeoTIFF key or a WKT's own EPSG authority;
/// Autzen's WKT has none and is matched by its parameters (EPSG:2994, Oregon GIC Lambert
/// in feet, on NAD83(HARN)); Delft's AHN3 tiles carry no CRS (EPSG:28992 by their
/// provenance).
#[test]
fn lidar_tiles_name_their_crs() {
    let Some(root) = common::real_data("autzen", "lidar_tiles_name_their_crs") else {
        return;
    };
    let root = root.parent().expect("data root").to_path_buf();
    let place = |p: &str| terrainmesh_dataset::lidar::tiles_place(&[root.join(p)]).expect("header");
    let epsg = |p: &str| place(p).epsg;
    assert_eq!(epsg("brighton/model.laz"), Some(32615));
    assert_eq!(
        epsg("lidar-fr/las_with_several_extra_byte_bloc.laz"),
        Some(2154)
    );
    assert_eq!(epsg("sevilla/catedral.laz"), Some(3042));
    assert_eq!(epsg("autzen/autzen_trim.laz"), Some(2994));
    assert!(!place("autzen/autzen_trim.laz").epsg_named);
    assert!(place("brighton/model.laz").epsg_named);
    assert_eq!(epsg("delft/ahn3_cropped_1.laz"), None);
}

/// `demo --las` (the real binary, a separate process; the CRS found from the file's WKT)
/// puts the map where its LiDAR is:
/// the exported DSM (UTM 10 N) fits the LiDAR's own points, moved to UTM by pyproj, better
/// than with them turned by 1.5 degrees or shifted by 3 m (tests/exports/check_placement.py).
#[test]
fn demo_las_places_the_map_where_the_lidar_is() {
    let Some(dir) = common::real_data("autzen", "demo_las_places_the_map_where_the_lidar_is")
    else {
        return;
    };
    use std::time::Duration;
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let venv = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("exports-venv");
    let setup = {
        let mut cmd = std::process::Command::new("bash");
        cmd.arg(root.join("tests/exports/setup.sh")).arg(&venv);
        std::thread::spawn(move || common::run(cmd, Duration::from_secs(900)))
    };
    let laz = dir.join("autzen_trim.laz");
    let (mut child, rx) = common::spawn_with_lines(
        std::process::Command::new(env!("CARGO_BIN_EXE_terrainmesh"))
            .args(["demo", "--las"])
            .arg(&laz)
            .args(["--frames", "12", "--rate", "20"])
            .args(["--http", "127.0.0.1:0", "--listen", "tcp/127.0.0.1:0"])
            .stderr(std::process::Stdio::null()),
    );
    let mut said = Vec::new();
    let addr = loop {
        let line = rx
            .recv_timeout(common::TIMEOUT)
            .unwrap_or_else(|_| panic!("demo printed no address: {said:?}"));
        if let Some(rest) = line.split("live view http://").nth(1) {
            break rest.split('/').next().expect("addr").to_string();
        }
        said.push(line);
    };
    let runtime = tokio::runtime::Runtime::new().expect("runtime");
    let (summary, tif) = runtime.block_on(async {
        let summary = common::within("the flights in the map", async {
            loop {
                let (status, _, body) = common::http_get(addr.as_str(), "/maps/demo", "").await;
                if status == 200 {
                    let m: serde_json::Value = serde_json::from_slice(&body).expect("json");
                    if m["keyframes"].as_u64() == Some(24) && m["pending"].as_u64() == Some(0) {
                        break m;
                    }
                }
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
        })
        .await;
        let (status, _, tif) =
            common::http_get(addr.as_str(), "/maps/demo/dsm.tif?cell_m=1", "").await;
        assert_eq!(status, 200, "{}", String::from_utf8_lossy(&tif));
        (summary, tif)
    });
    child.kill().expect("stop the demo");
    child.wait().expect("demo exits");
    let o = &summary["geodetic_origin"];
    let (lat, lon) = (
        o["latitude_deg"].as_f64().expect("lat"),
        o["longitude_deg"].as_f64().expect("lon"),
    );
    // Autzen Stadium, Eugene, Oregon.
    assert!(
        (lat - 44.05).abs() < 0.01 && (lon + 123.07).abs() < 0.01,
        "{o}"
    );
    let out = common::temp_dir("demo-las-placement");
    std::fs::write(out.join("dsm.tif"), tif).expect("write");
    let (ok, text) = setup.join().expect("setup thread");
    assert!(ok, "tests/exports/setup.sh (pip from PyPI) failed:\n{text}");
    let mut cmd = std::process::Command::new(venv.join("bin/python"));
    cmd.arg(root.join("tests/exports/check_placement.py"))
        .arg(out.join("dsm.tif"))
        .arg(&laz)
        .args(["2994", "3740"]);
    let (ok, text) = common::run(cmd, Duration::from_secs(300));
    assert!(ok, "the map is not where its LiDAR is:\n{text}");
    println!("placement: {}", text.trim());
}

/// A flight rendered from LiDAR of a known CRS records its place (`camera.json`'s
/// provenance), and `replay` sends it: the map lands at the tiles' centre, its cameras
/// turned from the CRS's grid axes to east-north-up by the meridian convergence.
#[test]
fn rendered_lidar_flights_carry_their_place_to_the_map() {
    let Some(dir) = common::real_data(
        "autzen",
        "rendered_lidar_flights_carry_their_place_to_the_map",
    ) else {
        return;
    };
    let laz = dir.join("autzen_trim.laz");
    let out = common::temp_dir("lidar-place");
    let seq_dir = out.join("seq");
    common::terrainmesh(&[
        "dataset",
        "render",
        "--las",
        laz.to_str().expect("path"),
        "--out",
        seq_dir.to_str().expect("path"),
        "--frames",
        "4",
        "--altitude-m",
        "70",
        "--points",
        "1000",
    ]);
    let seq = terrainmesh_dataset::layout::Sequence::open(&seq_dir, None).expect("sequence");
    let place = seq.globe_place().expect("a place in the provenance");
    assert_eq!(place.epsg, 2994);
    assert_eq!(place.found, terrainmesh_dataset::lidar::CrsFound::Matched);
    let want = terrainmesh_dataset::lidar::globe_place(&[laz], None)
        .expect("place")
        .expect("a CRS");
    // The same place, to the last digits JSON keeps.
    assert_eq!((place.epsg, place.found), (want.epsg, want.found));
    let (a, b) = (place.frame, want.frame);
    assert!(
        (a.origin.latitude_deg - b.origin.latitude_deg).abs() < 1e-12
            && (a.origin.longitude_deg - b.origin.longitude_deg).abs() < 1e-12
            && (a.north_bearing_deg - b.north_bearing_deg).abs() < 1e-12,
        "{a:?} vs {b:?}"
    );
    // Autzen Stadium; Oregon's Lambert turns 1.79 deg from true north there.
    assert!(
        (a.origin.latitude_deg - 44.0507).abs() < 1e-3
            && (a.origin.longitude_deg + 123.0712).abs() < 1e-3
    );
    assert!(
        (a.north_bearing_deg - 1.794).abs() < 1e-3,
        "{}",
        a.north_bearing_deg
    );
    let runtime = tokio::runtime::Runtime::new().expect("runtime");
    runtime.block_on(async {
        let sys = common::within(
            "start",
            terrainmesh::system::System::start(terrainmesh::system::SystemConfig {
                workers: 1,
                ..Default::default()
            }),
        )
        .await
        .expect("system");
        common::wait_for_workers(&sys, 1).await;
        let (endpoint, seq_s) = (
            sys.router_endpoint.clone(),
            seq_dir.to_str().expect("path").to_string(),
        );
        let said = common::within(
            "replay",
            tokio::task::spawn_blocking(move || {
                common::terrainmesh(&[
                    "replay",
                    &seq_s,
                    "--map",
                    "autzen",
                    "--drone",
                    "d1",
                    "--rate",
                    "0",
                    "--connect",
                    &endpoint,
                ])
            }),
        )
        .await
        .expect("replay");
        assert!(
            said.contains("4 keyframes accepted") && said.contains("EPSG:2994"),
            "{said}"
        );
        common::wait_for_map(sys.http_addr, "autzen", 4).await;
        let (_, _, body) = common::http_get(sys.http_addr, "/maps/autzen", "").await;
        let m: serde_json::Value = serde_json::from_slice(&body).expect("json");
        let o = &m["geodetic_origin"];
        assert_eq!(
            o["latitude_deg"].as_f64(),
            Some(place.frame.origin.latitude_deg),
            "{o}"
        );
        assert_eq!(
            o["longitude_deg"].as_f64(),
            Some(place.frame.origin.longitude_deg),
            "{o}"
        );
        let (_, _, body) = common::http_get(sys.http_addr, "/maps/autzen/frames", "").await;
        let frames: serde_json::Value = serde_json::from_slice(&body).expect("json");
        let r = place.frame.enu_from_grid();
        for f in frames.as_array().expect("frames") {
            let i = f["drone_seq"].as_u64().expect("seq") as usize;
            let p: [f64; 3] = serde_json::from_value(f["camera"]["position_m"].clone()).expect("p");
            let want = r * seq.frames[i].world_from_camera.translation_m;
            assert!(
                (nalgebra::Vector3::from(p) - want).norm() < 1e-6,
                "{p:?} vs {want:?}"
            );
        }
        common::within("stop", sys.stop()).await;
    });
}
