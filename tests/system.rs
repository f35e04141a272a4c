//! All three services and HTTP in one process, each service with its own zenoh session over
//! TCP loopback (multicast scouting off, free ports), fed by two drones flying a procedural
//! scene.

mod common;

use common::{etag_of, http_get, wait_for_map, wait_for_workers, within};
use std::collections::BTreeSet;
use terrainmesh::drone::Drone;
use terrainmesh::system::{System, SystemConfig};
use terrainmesh_dataset::procedural::{SceneParams, procedural_scene};
use terrainmesh_geometry::keyframe::Keyframe;
use terrainmesh_geometry::merge::MergeKind;
use terrainmesh_proto::ErrorCode;
use terrainmesh_runtime::ZenohConfig;

async fn get_json(addr: std::net::SocketAddr, path: &str) -> serde_json::Value {
    let (status, _, body) = http_get(addr, path, "").await;
    assert_eq!(status, 200, "{path}: {}", String::from_utf8_lossy(&body));
    serde_json::from_slice(&body).expect("json")
}

/// Keyframes of two drones over one procedural scene (lanes east-west and north-south).
fn flights(per_drone: usize) -> (Vec<Keyframe>, (f64, f64, f64, f64)) {
    flights_over(
        &procedural_scene(&SceneParams {
            size_m: 260.0,
            cell_m: 0.5,
            seed: 21,
        }),
        per_drone,
    )
}

fn flights_over(
    hf: &terrainmesh_dataset::surface::Heightfield,
    per_drone: usize,
) -> (Vec<Keyframe>, (f64, f64, f64, f64)) {
    let all = common::two_drone_keyframes(hf, per_drone, 1000, 3, "valley");
    // Interleave the drones: a0 b0 a1 b1 ...
    let (a, b) = all.split_at(per_drone);
    let inter = a
        .iter()
        .zip(b)
        .flat_map(|(x, y)| [x.clone(), y.clone()])
        .collect();
    (inter, hf.extent())
}

async fn start(workers: usize) -> System {
    start_merging(workers, MergeKind::Paper).await
}

async fn start_merging(workers: usize, merge: MergeKind) -> System {
    within(
        "start",
        System::start(SystemConfig {
            workers,
            merge,
            ..Default::default()
        }),
    )
    .await
    .expect("system")
}

/// The mesh of a GLB, parsed independently (positions and triangles).
fn glb_mesh(glb: &[u8]) -> terrainmesh_geometry::TriMesh {
    let doc = gltf::Gltf::from_slice(glb).expect("gltf parse");
    let blob = doc.blob.clone().expect("binary chunk");
    let prim = doc
        .meshes()
        .next()
        .expect("mesh")
        .primitives()
        .next()
        .expect("primitive");
    let reader = prim.reader(|_| Some(&blob));
    let vertices = reader
        .read_positions()
        .expect("positions")
        .map(|p| nalgebra::Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64))
        .collect();
    let indices: Vec<u32> = reader.read_indices().expect("indices").into_u32().collect();
    let faces = indices
        .chunks_exact(3)
        .map(|f| [f[0], f[1], f[2]])
        .collect();
    terrainmesh_geometry::TriMesh::new(vertices, faces)
}

/// The JSON chunk of a GLB and its binary chunk.
fn glb_chunks(glb: &[u8]) -> (serde_json::Value, Vec<u8>) {
    let json_len = u32::from_le_bytes([glb[12], glb[13], glb[14], glb[15]]) as usize;
    let doc: serde_json::Value = serde_json::from_slice(&glb[20..20 + json_len]).expect("json");
    let bin = glb[20 + json_len + 8..].to_vec();
    (doc, bin)
}

/// The bytes of one vertex attribute's elements (`size` bytes each, the view's stride apart).
fn attribute_elements(
    doc: &serde_json::Value,
    bin: &[u8],
    name: &str,
    size: usize,
) -> Vec<Vec<u8>> {
    let a = &doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"][name]
        .as_u64()
        .unwrap_or_else(|| panic!("attribute {name}")) as usize];
    let v = &doc["bufferViews"][a["bufferView"].as_u64().expect("view") as usize];
    let offset = v["byteOffset"].as_u64().unwrap_or(0) as usize;
    let stride = v["byteStride"].as_u64().map_or(size, |s| s as usize);
    (0..a["count"].as_u64().expect("count") as usize)
        .map(|i| bin[offset + i * stride..offset + i * stride + size].to_vec())
        .collect()
}

/// The map's colour variants: `?color=semantic` colours every vertex with its class, whose
/// id `_FEATURE_ID_0` (EXT_mesh_features) carries and the EXT_structural_metadata table
/// names; `?color=elevation` runs the ramp from the lowest to the highest vertex; each
/// variant has its own ETag; `/maps/{map}` gives the area per class, which sums to the
/// mesh's area; the frames name the committed segmenter.
async fn check_semantic_map(
    addr: std::net::SocketAddr,
    rgb_etag: &str,
    frames: &serde_json::Value,
) {
    let segmenter = terrainmesh_refine::read_segment_contract(
        terrainmesh_refine::segment::DEFAULT_SEGMENTER_ONNX,
    )
    .expect("committed segmenter");
    for f in frames.as_array().expect("frames") {
        assert_eq!(
            f["segmenter_id"].as_str(),
            Some(segmenter.model_id.as_str()),
            "{f}"
        );
    }
    const SEMANTIC: &str = "/maps/valley/mesh.glb?color=semantic";
    let (head, semantic) = get_ok(addr, SEMANTIC).await;
    let semantic_etag = etag_of(&head);
    assert_ne!(semantic_etag, rgb_etag);
    assert_eq!(
        status_if_none_match(addr, SEMANTIC, &semantic_etag).await,
        304
    );
    // The rgb variant's ETag does not stand for the semantic one.
    assert_eq!(status_if_none_match(addr, SEMANTIC, rgb_etag).await, 200);
    save_glb("procedural-semantic.glb", &semantic);
    let (doc, bin) = glb_chunks(&semantic);
    let used: Vec<&str> = doc["extensionsUsed"]
        .as_array()
        .expect("extensionsUsed")
        .iter()
        .filter_map(|v| v.as_str())
        .collect();
    assert!(used.contains(&"EXT_mesh_features") && used.contains(&"EXT_structural_metadata"));
    // The class table, decoded as EXT_structural_metadata lays it out: names as UTF-8 with
    // UINT32 string offsets, colours as UINT8 VEC3, every view 8-byte aligned.
    let table = &doc["extensions"]["EXT_structural_metadata"]["propertyTables"][0];
    assert_eq!(table["count"], 5);
    let view_bytes = |i: &serde_json::Value| -> &[u8] {
        let v = &doc["bufferViews"][i.as_u64().expect("view") as usize];
        let offset = v["byteOffset"].as_u64().unwrap_or(0) as usize;
        assert_eq!(offset % 8, 0, "property views are 8-byte aligned");
        &bin[offset..offset + v["byteLength"].as_u64().expect("length") as usize]
    };
    let names = view_bytes(&table["properties"]["name"]["values"]);
    let offsets: Vec<usize> = view_bytes(&table["properties"]["name"]["stringOffsets"])
        .chunks_exact(4)
        .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
        .collect();
    let decoded: Vec<&str> = offsets
        .windows(2)
        .map(|w| std::str::from_utf8(&names[w[0]..w[1]]).expect("utf-8"))
        .collect();
    assert_eq!(decoded, terrainmesh_geometry::classes::NAMES);
    let table_colors: Vec<[u8; 3]> = view_bytes(&table["properties"]["color"]["values"])
        .chunks_exact(3)
        .map(|c| [c[0], c[1], c[2]])
        .collect();
    assert_eq!(table_colors, terrainmesh_geometry::classes::COLORS);
    let ids: Vec<u8> = attribute_elements(&doc, &bin, "_FEATURE_ID_0", 1)
        .into_iter()
        .map(|b| b[0])
        .collect();
    let colors = attribute_elements(&doc, &bin, "COLOR_0", 4);
    assert_eq!(ids.len(), colors.len());
    let mut seen = BTreeSet::new();
    for (id, c) in ids.iter().zip(&colors) {
        assert!((*id as usize) < terrainmesh_geometry::classes::COUNT);
        assert_eq!(c[..3], terrainmesh_geometry::classes::COLORS[*id as usize]);
        seen.insert(*id);
    }
    let fc = &doc["meshes"][0]["primitives"][0]["extensions"]["EXT_mesh_features"]["featureIds"][0];
    assert_eq!(fc["featureCount"].as_u64(), Some(seen.len() as u64));
    assert!(seen.len() >= 2, "one class everywhere: {seen:?}");
    let (_, elevation) = get_ok(addr, "/maps/valley/mesh.glb?color=elevation").await;
    save_glb("procedural-elevation.glb", &elevation);
    let mesh = glb_mesh(&elevation);
    let (doc, bin) = glb_chunks(&elevation);
    let colors = attribute_elements(&doc, &bin, "COLOR_0", 4);
    // Positions are ENU (the node turns them y-up): the lowest vertex is blue-violet, the
    // highest red.
    let by_height = |pick: fn(f64, f64) -> bool| {
        let mut best = 0;
        for (i, v) in mesh.vertices.iter().enumerate() {
            if pick(v.z, mesh.vertices[best].z) {
                best = i;
            }
        }
        colors[best][..3].to_vec()
    };
    assert_eq!(
        by_height(|a, b| a < b),
        terrainmesh_geometry::gltf::elevation_color(0.0)
    );
    assert_eq!(
        by_height(|a, b| a > b),
        terrainmesh_geometry::gltf::elevation_color(1.0)
    );
    let (status, _, body) = http_get(addr, "/maps/valley/mesh.glb?color=infrared", "").await;
    assert_eq!(status, 400, "{}", String::from_utf8_lossy(&body));
    let summary = get_json(addr, "/maps/valley").await;
    let areas = summary["class_area_m2"].as_object().expect("class areas");
    let total: f64 = areas.values().map(|v| v.as_f64().expect("area")).sum();
    let mesh_area: f64 = mesh
        .faces
        .iter()
        .map(|f| {
            let [a, b, c] = f.map(|i| mesh.vertices[i as usize]);
            0.5 * (b - a).cross(&(c - a)).norm()
        })
        .sum();
    assert!(
        (total - mesh_area).abs() < 1e-3 * mesh_area,
        "class areas {total} m², mesh {mesh_area} m²"
    );
}

/// GET `path`, which must answer 200: its head and body.
async fn get_ok(addr: std::net::SocketAddr, path: &str) -> (String, Vec<u8>) {
    let (status, head, body) = http_get(addr, path, "").await;
    assert_eq!(status, 200, "{path}: {}", String::from_utf8_lossy(&body));
    (head, body)
}

/// The status of GET `path` with `If-None-Match: etag`.
async fn status_if_none_match(addr: std::net::SocketAddr, path: &str, etag: &str) -> u16 {
    http_get(addr, path, &format!("If-None-Match: {etag}\r\n"))
        .await
        .0
}

async fn drone(sys: &System, id: &str) -> Drone {
    Drone::new(common::session(sys).await, "valley", id)
}

/// The distinct (drone, drone_seq) pairs of a `/maps/{map}/frames` listing.
fn keyframe_ids(frames: &[serde_json::Value]) -> BTreeSet<(String, u64)> {
    frames
        .iter()
        .map(|f| {
            (
                f["drone_id"].as_str().expect("drone").to_string(),
                f["drone_seq"].as_u64().expect("seq"),
            )
        })
        .collect()
}

async fn run_flight(
    workers: usize,
    kfs: &[Keyframe],
) -> (Vec<u8>, serde_json::Value, serde_json::Value, String) {
    let sys = start(workers).await;
    wait_for_workers(&sys, workers).await;
    let a = drone(&sys, "drone-a").await;
    let b = drone(&sys, "drone-b").await;
    let mut accepted = BTreeSet::new();
    for kf in kfs {
        let d = if kf.id.drone_id == "drone-a" { &a } else { &b };
        let r = within("send", d.send(kf)).await.expect("send");
        let seq = r.unwrap_or_else(|e| panic!("rejected: {e}"));
        assert!(accepted.insert(seq), "map_seq {seq} assigned twice");
    }
    let map = wait_for_map(sys.http_addr, "valley", kfs.len() as u64).await;
    let (status, head, glb) = http_get(sys.http_addr, "/maps/valley/mesh.glb", "").await;
    assert_eq!(status, 200);
    let etag = head
        .lines()
        .find_map(|l| {
            l.to_ascii_lowercase()
                .starts_with("etag:")
                .then(|| l[5..].trim().to_string())
        })
        .expect("etag");
    let (status, _, _) = http_get(
        sys.http_addr,
        "/maps/valley/mesh.glb",
        &format!("If-None-Match: {etag}\r\n"),
    )
    .await;
    assert_eq!(status, 304);
    let frames = get_json(sys.http_addr, "/maps/valley/frames").await;
    check_semantic_map(sys.http_addr, &etag, &frames).await;
    // The paper merge keeps one global mesh, not one per keyframe.
    let (status, _, body) = http_get(sys.http_addr, "/maps/valley/frames/0/mesh.glb", "").await;
    assert_eq!(status, 404);
    assert!(String::from_utf8_lossy(&body).contains("no separate mesh"));
    let (status, head, png) = http_get(sys.http_addr, "/maps/valley/preview.png", "").await;
    assert_eq!(status, 200);
    assert!(head.to_ascii_lowercase().contains("image/png"));
    assert!(png.starts_with(b"\x89PNG"));
    let (status, _, body) = http_get(sys.http_addr, "/maps/nowhere/mesh.glb", "").await;
    assert_eq!(status, 404);
    assert!(String::from_utf8_lossy(&body).contains("error"));
    let (status, _, metrics) = http_get(sys.http_addr, "/metrics", "").await;
    assert_eq!(status, 200);
    let metrics = String::from_utf8_lossy(&metrics).to_string();
    let (status, _, _) = http_get(sys.http_addr, "/healthz", "").await;
    assert_eq!(status, 200);
    within("close a", a.session.close()).await.ok();
    within("close b", b.session.close()).await.ok();
    within("stop", sys.stop()).await;
    (glb, map, frames, metrics)
}

fn save_glb(name: &str, bytes: &[u8]) {
    // .ci/run validates these with the Khronos glTF validator.
    if let Some(dir) = std::env::var_os("TERRAINMESH_GLB_OUT") {
        let dir = std::path::PathBuf::from(dir);
        std::fs::create_dir_all(&dir).expect("glb dir");
        std::fs::write(dir.join(name), bytes).expect("write glb");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_drones_two_workers_one_map_and_one_worker_gives_the_same_bytes() {
    let per_drone = 20;
    let (kfs, extent) = flights(per_drone);
    let (glb, map, frames, metrics) = run_flight(2, &kfs).await;
    save_glb("procedural-two-workers.glb", &glb);
    // Every accepted keyframe is in the map exactly once.
    let frames = frames.as_array().expect("frames");
    assert_eq!(frames.len(), 2 * per_drone);
    let ids = keyframe_ids(frames);
    assert_eq!(ids.len(), 2 * per_drone);
    let workers: BTreeSet<&str> = frames
        .iter()
        .filter_map(|f| f["worker_id"].as_str())
        .collect();
    assert_eq!(
        workers.len(),
        2,
        "both workers must have worked: {workers:?}"
    );
    // The workers run the learned refinement with the committed model by default.
    let model = terrainmesh_refine::read_contract(terrainmesh_refine::DEFAULT_MODEL_ONNX)
        .expect("committed model");
    // The keypoint guard may keep the initialized mesh of a frame; it says so in the
    // method and counts it in /metrics.
    let fallback = format!("{}_fallback", model.init_method().name());
    let mut fallbacks = 0;
    for f in frames {
        let method = f["method"].as_str().expect("method");
        assert!(method == "refine_1024" || method == fallback, "{f}");
        fallbacks += (method == fallback) as u64;
        assert_eq!(f["model_id"].as_str(), Some(model.model_id.as_str()), "{f}");
    }
    assert!(
        metrics.contains("terrainmesh_keyframes_accepted_total 40"),
        "{metrics}"
    );
    let outcome = |reason: &str| -> u64 {
        let key = format!("terrainmesh_refine_outcomes_total{{reason=\"{reason}\"}} ");
        metrics
            .lines()
            .find_map(|l| l.strip_prefix(key.as_str()))
            .map_or(0, |v| v.trim().parse().expect("counter"))
    };
    assert_eq!(outcome("fallback"), fallbacks, "{metrics}");
    assert_eq!(outcome("accepted") + outcome("fallback"), 40, "{metrics}");
    // Anchoring and despiking are counted (how many vertices depends on the flight, at
    // most all of them).
    let vertices_counter = |name: &str| -> u64 {
        let key = format!("terrainmesh_refine_{name}_vertices_total ");
        metrics
            .lines()
            .find_map(|l| l.strip_prefix(key.as_str()))
            .map(|v| v.trim().parse().expect("counter"))
            .unwrap_or_else(|| panic!("{name} vertices counter in /metrics"))
    };
    for name in ["anchored", "despiked"] {
        let count = vertices_counter(name);
        assert!(count <= 40 * 1024, "{name}: {count}");
    }
    // Parse the GLB independently and check it against the flight: one layer, far fewer
    // vertices than stacking's 1024 per keyframe, a valid oriented manifold, no double
    // layer in any keyframe's view.
    let mesh = glb_mesh(&glb);
    let positions = &mesh.vertices;
    assert_eq!(map["vertices"].as_u64(), Some(positions.len() as u64));
    assert_eq!(map["strategy"].as_str(), Some("paper"), "{map}");
    let stacked = 2 * per_drone * 1024;
    assert!(
        positions.len() * 2 < stacked,
        "{} vertices merged vs {stacked} stacked",
        positions.len()
    );
    let topo = terrainmesh_geometry::mesh_check::check_topology(&mesh);
    assert!(topo.is_valid(), "{topo:?}");
    let merged = frames.iter().filter(|f| f["merge"] == "merged").count();
    let duplicates = frames.iter().filter(|f| f["duplicate"] == true).count();
    assert_eq!(merged + duplicates, frames.len(), "{frames:?}");
    assert!(
        merged >= 2 && duplicates >= 1,
        "{merged} merged, {duplicates} duplicates"
    );
    let mut worst = 0.0f64;
    for kf in &kfs {
        let r = terrainmesh_geometry::mesh_check::image_overlap(
            &mesh,
            &kf.intrinsics,
            &kf.world_from_camera,
            0.05,
            Some(0.05),
        );
        worst = worst.max(r.overlap_area_px / (kf.intrinsics.width * kf.intrinsics.height) as f64);
    }
    // The merge's own guarantee is exact in the view it stitches in (the geometry crate's
    // tests check it); in the other views, seams stitched elsewhere leave slivers
    // (parallax, and CPD moving vertices later). Stacking layers over 300 % of an image on
    // such flights (`terrainmesh eval --merge`). This flight's worst keyframe: 4.9 %
    // without the merge's pit step, 5.1 % with it (the held-out eval flights' worst
    // keyframes: 0.3-13.6 %, docs/RESULTS.md, "The global map").
    assert!(
        worst < 0.06,
        "double layer over {:.3} % of a keyframe's image",
        worst * 100.0
    );
    let (x0, y0, x1, y1) = extent;
    for p in positions {
        let p = [p.x as f32, p.y as f32, p.z as f32];
        // World frame (ENU): inside the scene (plus the overhang of border frames) and
        // near the ground, far below the 100 m flight altitude.
        assert!(
            p[0] as f64 > x0 - 60.0
                && (p[0] as f64) < x1 + 60.0
                && p[1] as f64 > y0 - 60.0
                && (p[1] as f64) < y1 + 60.0,
            "{p:?}"
        );
        assert!(p[2] > -60.0 && p[2] < 90.0, "height {}", p[2]);
    }
    // The same keyframes through one worker: byte-identical map.
    let (glb1, _, frames1, _) = run_flight(1, &kfs).await;
    let workers1: BTreeSet<&str> = frames1
        .as_array()
        .expect("frames")
        .iter()
        .filter_map(|f| f["worker_id"].as_str())
        .collect();
    assert_eq!(workers1.len(), 1);
    assert!(glb1 == glb, "GLB differs between 1 and 2 workers");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_drones_fly_the_autzen_lidar() {
    let Some(dir) = common::real_data("autzen", "two_drones_fly_the_autzen_lidar") else {
        return;
    };
    let hf = terrainmesh_dataset::generate::build_surface(
        &terrainmesh_dataset::generate::SurfaceSource::Las {
            paths: vec![dir.join("autzen_trim.laz")],
            ortho: Some(dir.join("autzen.jpg")),
            unit_m: None,
            cell_m: None,
            classes: terrainmesh_dataset::derived_classes::ClassLabels::file(),
        },
    )
    .expect("surface");
    let (lo, _, hi) = hf.height_stats();
    let per_drone = 10;
    let (kfs, (x0, y0, x1, y1)) = flights_over(&hf, per_drone);
    let (glb, map, frames, _) = run_flight(2, &kfs).await;
    save_glb("autzen-two-workers.glb", &glb);
    assert_eq!(frames.as_array().map(|f| f.len()), Some(2 * per_drone));
    assert_eq!(map["keyframes"].as_u64(), Some(2 * per_drone as u64));
    let mesh = glb_mesh(&glb);
    let topo = terrainmesh_geometry::mesh_check::check_topology(&mesh);
    assert!(topo.is_valid(), "{topo:?}");
    let positions: Vec<[f32; 3]> = mesh
        .vertices
        .iter()
        .map(|p| [p.x as f32, p.y as f32, p.z as f32])
        .collect();
    assert!(
        positions.len() < 2 * per_drone * 1024,
        "{} vertices: no fewer than stacking",
        positions.len()
    );
    // Mostly over the LiDAR tile, at its heights (SLAM noise and the grid overhang aside).
    let inside = positions
        .iter()
        .filter(|p| {
            (p[0] as f64) > x0 - 20.0
                && (p[0] as f64) < x1 + 20.0
                && (p[1] as f64) > y0 - 20.0
                && (p[1] as f64) < y1 + 20.0
                && (p[2] as f64) > lo - 20.0
                && (p[2] as f64) < hi + 20.0
        })
        .count();
    assert!(
        inside as f64 > 0.95 * positions.len() as f64,
        "{inside} of {}",
        positions.len()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_gets_specific_rejections_and_hurts_nothing() {
    let (kfs, _) = flights(2);
    let sys = start(1).await;
    wait_for_workers(&sys, 1).await;
    let a = drone(&sys, "drone-a").await;
    let good = |i: usize| {
        let mut k = kfs[2 * i].clone();
        k.id.drone_seq = 100 + i as u64;
        k
    };
    assert_eq!(
        within("send", a.send(&good(0)))
            .await
            .expect("send")
            .expect("accepted"),
        0
    );
    let code = |r: Result<
        Result<u64, terrainmesh_proto::WireError>,
        terrainmesh::drone::DroneError,
    >| { r.expect("answer").expect_err("rejected").code };
    assert_eq!(
        code(within("send", a.send_bytes(vec![0xde, 0xad, 0xbe, 0xef])).await),
        ErrorCode::Malformed
    );
    let mut k = good(1);
    k.keypoints[3].depth_m = f64::NAN;
    assert_eq!(code(within("send", a.send(&k)).await), ErrorCode::BadDepth);
    let mut k = good(1);
    k.keypoints.clear();
    assert_eq!(
        code(within("send", a.send(&k)).await),
        ErrorCode::NoKeypoints
    );
    let mut k = good(1);
    k.keypoints[0].u = 700.0;
    assert_eq!(
        code(within("send", a.send(&k)).await),
        ErrorCode::KeypointOutsideImage
    );
    let mut k = good(1);
    k.intrinsics.width = 640;
    assert_eq!(
        code(within("send", a.send(&k)).await),
        ErrorCode::WrongImageSize
    );
    let mut k = good(1);
    let mut wire = terrainmesh_proto::codec::keyframe_to_wire(&k);
    if let Some(p) = wire.world_from_camera.as_mut() {
        p.qw += 0.5;
        p.qx += 0.5;
    }
    let bytes = prost::Message::encode_to_vec(&wire);
    assert_eq!(
        code(within("send", a.send_bytes(bytes)).await),
        ErrorCode::NonUnitQuaternion
    );
    // A keyframe sent on another drone's key.
    k.id.drone_id = "drone-z".into();
    assert_eq!(code(within("send", a.send(&k)).await), ErrorCode::BadId);
    // The others are unaffected; a retried keyframe keeps its sequence number.
    assert_eq!(
        within("send", a.send(&good(1)))
            .await
            .expect("send")
            .expect("accepted"),
        1
    );
    assert_eq!(
        within("send", a.send(&good(1)))
            .await
            .expect("send")
            .expect("accepted again"),
        1
    );
    let map = wait_for_map(sys.http_addr, "valley", 2).await;
    assert_eq!(map["keyframes"], 2);
    let metrics = sys.metrics.render();
    for reason in [
        "malformed",
        "bad_depth",
        "no_keypoints",
        "keypoint_outside_image",
        "wrong_image_size",
        "non_unit_quaternion",
        "bad_id",
    ] {
        assert!(
            metrics.contains(&format!(
                "terrainmesh_keyframes_rejected_total{{reason=\"{reason}\"}} 1"
            )),
            "{reason}: {metrics}"
        );
    }
    within("close", a.session.close()).await.ok();
    within("stop", sys.stop()).await;
}

/// A PNG of `w` x `h` black pixels: a few kilobytes that promise `w * h * 3` bytes.
fn png_bomb(w: u32, h: u32) -> Vec<u8> {
    let img = terrainmesh_geometry::Image::from_vec(w, h, 3, vec![0u8; (w * h * 3) as usize])
        .expect("image");
    terrainmesh_proto::codec::encode_png(&img).expect("png")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ingest_limits_reject_before_any_worker_and_hurt_nothing() {
    use terrainmesh_geometry::keyframe::ImageData;
    let (kfs, _) = flights(3);
    let good = |i: usize| {
        let mut k = kfs[2 * i].clone();
        k.id.drone_seq = 200 + i as u64;
        k
    };
    let size = (0..3)
        .map(|i| terrainmesh_proto::codec::encode_keyframe(&good(i)).len())
        .chain([terrainmesh_proto::codec::encode_keyframe(&kfs[1]).len()])
        .max()
        .expect("sizes");
    let points = (0..3)
        .map(|i| good(i).keypoints.len())
        .chain([kfs[1].keypoints.len()])
        .max()
        .expect("counts");
    let (w, h) = (good(0).intrinsics.width, good(0).intrinsics.height);
    let mut config = SystemConfig {
        workers: 1,
        ..Default::default()
    };
    config.ingest.keyframe_limits = terrainmesh_proto::codec::KeyframeLimits {
        max_payload_bytes: size + 4096,
        max_pixels: (w * h) as u64,
        max_keypoints: points,
    };
    // Drone A's eight queries below fit the burst; the ninth does not (a token per 10 s).
    config.ingest.rate_limit = Some(terrainmesh_ingest::limits::RateLimit {
        per_second: 0.1,
        burst: 8.0,
    });
    let sys = within("start", System::start(config))
        .await
        .expect("system");
    wait_for_workers(&sys, 1).await;
    let a = drone(&sys, "drone-a").await;
    let send = |d: &Drone, k: Keyframe| {
        let d = d.clone();
        async move { within("send", d.send(&k)).await.expect("answer") }
    };
    assert_eq!(send(&a, good(0)).await.expect("accepted"), 0);
    let rejection = |r: Result<u64, terrainmesh_proto::WireError>| r.expect_err("rejected");

    // Larger than the payload limit: refused before decoding (not even a keyframe).
    let e = within("send", a.send_bytes(vec![0x0a; size + 5000]))
        .await
        .expect("answer")
        .expect_err("rejected");
    assert_eq!(e.code, ErrorCode::TooLarge, "{}", e.reason);
    // A PNG bomb whose intrinsics admit it, and one that hides behind small intrinsics.
    let mut k = good(1);
    k.intrinsics.width = 4 * w;
    k.intrinsics.height = 4 * h;
    k.image = ImageData::Png(png_bomb(4 * w, 4 * h));
    let e = rejection(send(&a, k).await);
    assert_eq!(e.code, ErrorCode::TooLarge, "{}", e.reason);
    assert!(e.reason.contains("`intrinsics`"), "{}", e.reason);
    let mut k = good(1);
    k.image = ImageData::Png(png_bomb(4 * w, 4 * h));
    let e = rejection(send(&a, k).await);
    assert_eq!(e.code, ErrorCode::TooLarge, "{}", e.reason);
    assert!(e.reason.contains("`image`"), "{}", e.reason);
    // A truncated PNG and one with a corrupted IDAT chunk: the header is fine, the pixels
    // are not.
    let ImageData::Png(png) = good(1).image else {
        panic!("the flights send PNG")
    };
    let mut k = good(1);
    k.image = ImageData::Png(png[..png.len() / 2].to_vec());
    let e = rejection(send(&a, k).await);
    assert_eq!(e.code, ErrorCode::BadImage, "{}", e.reason);
    let mut corrupted = png.clone();
    for b in &mut corrupted[png.len() / 2..png.len() / 2 + 64] {
        *b ^= 0x5a;
    }
    let mut k = good(1);
    k.image = ImageData::Png(corrupted);
    let e = rejection(send(&a, k).await);
    assert_eq!(e.code, ErrorCode::BadImage, "{}", e.reason);
    // One keypoint too many.
    let mut k = good(1);
    while k.keypoints.len() <= points {
        let extra = k.keypoints[0];
        k.keypoints.push(extra);
    }
    let e = rejection(send(&a, k).await);
    assert_eq!(e.code, ErrorCode::TooLarge, "{}", e.reason);
    // A NaN focal length is named.
    let mut k = good(1);
    k.intrinsics.fy = f64::NAN;
    let e = rejection(send(&a, k).await);
    assert_eq!(e.code, ErrorCode::BadIntrinsics);
    assert!(e.reason.contains("`fy`"), "{}", e.reason);

    // The others are unaffected. The payload that was too large took no token (refused
    // before anything else), so this is drone A's eighth: accepted.
    assert_eq!(send(&a, good(1)).await.expect("accepted"), 1);
    // Drone A has spent its burst: it is told to back off, drone B is not.
    let e = rejection(send(&a, good(2)).await);
    assert_eq!(e.code, ErrorCode::RateLimited, "{}", e.reason);
    assert!(terrainmesh::drone::retryable(e.code));
    let b = drone(&sys, "drone-b").await;
    let mut kb = kfs[1].clone();
    kb.id.drone_seq = 300;
    assert_eq!(send(&b, kb).await.expect("accepted"), 2);
    // A backs off and gets through (the drone client's retries).
    let policy = terrainmesh::drone::RetryPolicy {
        initial_backoff: std::time::Duration::from_millis(500),
        ..Default::default()
    };
    match within("retry", a.send_with_retry(&good(2), &policy)).await {
        terrainmesh::drone::Delivery::Accepted { map_seq, attempts } => {
            assert_eq!(map_seq, 3);
            assert!(attempts >= 2, "{attempts}");
        }
        other => panic!("{other:?}"),
    }
    // Only the good keyframes reached a worker, and all of them are in the map.
    let map = wait_for_map(sys.http_addr, "valley", 4).await;
    assert_eq!(map["keyframes"], 4);
    assert_eq!(map["failed"], 0);
    let metrics = sys.metrics.render();
    for (reason, n) in [("too_large", 4), ("bad_image", 2), ("bad_intrinsics", 1)] {
        assert!(
            metrics.contains(&format!(
                "terrainmesh_keyframes_rejected_total{{reason=\"{reason}\"}} {n}"
            )),
            "{reason} x{n}:\n{metrics}"
        );
    }
    assert!(metrics.contains("terrainmesh_keyframes_rejected_total{reason=\"rate_limited\"}"));
    within("close", a.session.close()).await.ok();
    within("close", b.session.close()).await.ok();
    within("stop", sys.stop()).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn keyframes_of_a_dying_worker_are_redispatched() {
    let (kfs, _) = flights(4);
    let sys = start(1).await;
    wait_for_workers(&sys, 1).await;
    // A worker that takes jobs and dies without answering. Its id sorts first, so ingest
    // gives it the first jobs.
    let fake = within(
        "fake session",
        ZenohConfig::client(&sys.router_endpoint).open(),
    )
    .await
    .expect("session");
    let id = "a-doomed-worker";
    let q = within(
        "queryable",
        fake.declare_queryable(terrainmesh_proto::keys::worker_queue(id)),
    )
    .await
    .expect("queryable");
    let token = within(
        "token",
        fake.liveliness()
            .declare_token(terrainmesh_proto::keys::worker_token(id)),
    )
    .await
    .expect("token");
    wait_for_workers(&sys, 2).await;
    let a = drone(&sys, "drone-a").await;
    let b = drone(&sys, "drone-b").await;
    for kf in &kfs {
        let d = if kf.id.drone_id == "drone-a" { &a } else { &b };
        within("send", d.send(kf))
            .await
            .expect("send")
            .expect("accepted");
    }
    // It receives its share of jobs, then its session closes while it holds them.
    let mut held = Vec::new();
    for _ in 0..2 {
        held.push(
            within("fake receives", q.recv_async())
                .await
                .expect("query"),
        );
    }
    drop(token);
    drop(held);
    within("fake close", fake.close()).await.expect("close");
    let map = wait_for_map(sys.http_addr, "valley", kfs.len() as u64).await;
    assert_eq!(map["keyframes"].as_u64(), Some(kfs.len() as u64));
    let frames = get_json(sys.http_addr, "/maps/valley/frames").await;
    let frames = frames.as_array().expect("frames");
    let ids = keyframe_ids(frames);
    assert_eq!(ids.len(), kfs.len(), "every keyframe exactly once");
    assert!(frames.iter().all(|f| f["worker_id"] == "worker-0"));
    // At least the two jobs it held were retried (more if a retry raced the news of its
    // departure and went to it again).
    let metrics = sys.metrics.render();
    let retries: u64 = metrics
        .lines()
        .find_map(|l| l.strip_prefix("terrainmesh_dispatch_retries_total "))
        .and_then(|v| v.trim().parse().ok())
        .expect("retry counter");
    assert!(retries >= 2, "{retries} retries");
    within("close", a.session.close()).await.ok();
    within("close", b.session.close()).await.ok();
    within("stop", sys.stop()).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restart_keeps_the_map_and_the_sequence_numbers() {
    let (kfs, _) = flights(4);
    let state = common::temp_dir("restart-state");
    let config = || SystemConfig {
        workers: 1,
        state_dir: Some(state.clone()),
        ..Default::default()
    };
    let sys = within("start", System::start(config()))
        .await
        .expect("system");
    wait_for_workers(&sys, 1).await;
    let a = drone(&sys, "drone-a").await;
    let b = drone(&sys, "drone-b").await;
    for kf in &kfs[..6] {
        let d = if kf.id.drone_id == "drone-a" { &a } else { &b };
        within("send", d.send(kf))
            .await
            .expect("send")
            .expect("accepted");
    }
    wait_for_map(sys.http_addr, "valley", 6).await;
    let (_, _, glb_before) = http_get(sys.http_addr, "/maps/valley/mesh.glb", "").await;
    within("close", a.session.close()).await.ok();
    within("close", b.session.close()).await.ok();
    within("stop", sys.stop()).await;

    let sys = within("restart", System::start(config()))
        .await
        .expect("system");
    let map = wait_for_map(sys.http_addr, "valley", 6).await;
    assert_eq!(map["keyframes"], 6);
    let (_, _, glb_after) = http_get(sys.http_addr, "/maps/valley/mesh.glb", "").await;
    assert!(glb_before == glb_after, "the replayed map differs");
    wait_for_workers(&sys, 1).await;
    let a = drone(&sys, "drone-a").await;
    let b = drone(&sys, "drone-b").await;
    // An old keyframe keeps its number; new ones continue the sequence.
    let old = within("send", a.send(&kfs[0]))
        .await
        .expect("send")
        .expect("accepted");
    assert_eq!(old, 0);
    let mut seqs = Vec::new();
    for kf in &kfs[6..] {
        let d = if kf.id.drone_id == "drone-a" { &a } else { &b };
        seqs.push(
            within("send", d.send(kf))
                .await
                .expect("send")
                .expect("accepted"),
        );
    }
    assert_eq!(seqs, vec![6, 7]);
    let map = wait_for_map(sys.http_addr, "valley", 8).await;
    assert_eq!(map["keyframes"], 8);
    within("close", a.session.close()).await.ok();
    within("close", b.session.close()).await.ok();
    within("stop", sys.stop()).await;
    let _ = std::fs::remove_dir_all(&state);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_replay_command_flies_a_recorded_sequence() {
    let dir = common::temp_dir("replay");
    let seq = dir.join("seq");
    let seq_s = seq.to_str().expect("path").to_string();
    let render = tokio::task::spawn_blocking(move || {
        common::terrainmesh(&[
            "dataset",
            "render",
            "--scene",
            "procedural",
            "--scene-size-m",
            "200",
            "--cell-m",
            "0.5",
            "--seed",
            "5",
            "--out",
            &seq_s,
            "--frames",
            "5",
            "--points",
            "1000",
            "--noise",
            "slam",
        ])
    });
    within("render", render).await.expect("render");
    // Stacking (still selectable) keeps every keyframe's mesh whole.
    let sys = start_merging(1, MergeKind::Stacking).await;
    wait_for_workers(&sys, 1).await;
    let (endpoint, seq_s) = (
        sys.router_endpoint.clone(),
        seq.to_str().expect("path").to_string(),
    );
    let out = within(
        "replay",
        tokio::task::spawn_blocking(move || {
            common::terrainmesh(&[
                "replay",
                &seq_s,
                "--map",
                "rec",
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
    assert!(out.contains("5 keyframes accepted, 0 rejected"), "{out}");
    let map = wait_for_map(sys.http_addr, "rec", 5).await;
    assert_eq!(map["vertices"].as_u64(), Some(5 * 1024));
    assert_eq!(map["strategy"].as_str(), Some("stacking"));
    let frames = get_json(sys.http_addr, "/maps/rec/frames").await;
    assert!(
        frames
            .as_array()
            .expect("frames")
            .iter()
            .all(|f| f["merge"] == "stacked" && f["added_faces"] == 1922),
        "{frames}"
    );
    let (status, _, one) = http_get(sys.http_addr, "/maps/rec/frames/0/mesh.glb", "").await;
    assert_eq!(status, 200);
    assert!(one.starts_with(b"glTF"));
    save_glb("replay-frame-0.glb", &one);
    within("stop", sys.stop()).await;
    let _ = std::fs::remove_dir_all(&dir);
}
