//! What a ground station sees: georeferenced maps (drones with their own take-off
//! points), 3D Tiles 1.1 with levels of detail, the event stream, and the live viewer in
//! headless Chromium. The whole system runs in this process (loopback, free ports,
//! multicast scouting off).

mod common;

use common::{http_get, wait_for_map, wait_for_workers, within};
use nalgebra::Vector3;
use std::io::{BufRead, Write};
use std::time::Duration;
use terrainmesh::drone::Drone;
use terrainmesh::system::{System, SystemConfig};
use terrainmesh_dataset::procedural::{SceneParams, procedural_scene};
use terrainmesh_geometry::Pose;
use terrainmesh_geometry::geodesy::{GeodeticOrigin, column_major};
use terrainmesh_geometry::keyframe::Keyframe;

/// Drone A's take-off point: the map's origin.
fn origin_a() -> GeodeticOrigin {
    GeodeticOrigin::new(44.0505, -123.0745, 128.0).expect("origin")
}

/// Keyframes of two drones over one procedural scene, both in the scene's frame.
fn flights(per_drone: usize) -> Vec<Keyframe> {
    let hf = procedural_scene(&SceneParams {
        size_m: 260.0,
        cell_m: 0.5,
        seed: 21,
    });
    common::two_drone_keyframes(&hf, per_drone, 1000, 3, "field")
}

/// Drone B took off 300 m east and 120 m south of A (and 6 m higher): its poses are in its
/// own ENU frame, and it says so with its origin.
fn in_frame_of_b(kf: &mut Keyframe) -> GeodeticOrigin {
    let a = origin_a();
    let [lat, lon, h] = a.enu_to_geodetic(&Vector3::new(300.0, -120.0, 6.0));
    let b = GeodeticOrigin::new(lat, lon, h).expect("origin b");
    let (r, t) = b.enu_from_other_enu(&a);
    let p = kf.world_from_camera;
    let rotation =
        nalgebra::UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix(&r));
    kf.world_from_camera = Pose {
        translation_m: r * p.translation_m + t,
        rotation: rotation * p.rotation,
    };
    kf.geodetic_origin = Some(b);
    b
}

async fn get_json(addr: std::net::SocketAddr, path: &str) -> serde_json::Value {
    let (status, _, body) = http_get(addr, path, "").await;
    assert_eq!(status, 200, "{path}: {}", String::from_utf8_lossy(&body));
    serde_json::from_slice(&body).expect("json")
}

async fn start(max_faces: usize) -> System {
    let sys = within(
        "start",
        System::start(SystemConfig {
            workers: 2,
            tiles: terrainmesh_geometry::tiles::TileParams {
                max_faces,
                ..Default::default()
            },
            // CesiumJS pages served elsewhere may read the tiles.
            cors_allow_origin: Some("*".into()),
            ..Default::default()
        }),
    )
    .await
    .expect("system");
    wait_for_workers(&sys, 2).await;
    sys
}

async fn send_all(sys: &System, kfs: &[Keyframe]) {
    let session = common::session(sys).await;
    let mut drones = std::collections::BTreeMap::new();
    for kf in kfs {
        let d = drones
            .entry(kf.id.drone_id.clone())
            .or_insert_with(|| Drone::new(session.clone(), "field", &kf.id.drone_id));
        let r = within("send", d.send(kf)).await.expect("send");
        assert!(r.is_ok(), "{r:?}");
    }
    within("close", session.close()).await.expect("close");
}

/// Checks the rules of 3D Tiles 1.1 a client relies on and returns (tiles, leaf faces,
/// deepest level): geometric error never grows toward the leaves (0 at the leaves);
/// every child's box lies inside its parent's; every content URI answers with a GLB whose
/// vertices lie inside its tile's box.
async fn check_tiles(
    addr: std::net::SocketAddr,
    tile: &serde_json::Value,
    parent_error: f64,
    level: u32,
    out: &mut (usize, u64, u32),
    glb_out: Option<&std::path::Path>,
) {
    let e = tile["geometricError"].as_f64().expect("geometricError");
    assert!(
        e <= parent_error + 1e-9,
        "error {e} above its parent's {parent_error}"
    );
    assert_eq!(tile["refine"], "REPLACE");
    let b: Vec<f64> = serde_json::from_value(tile["boundingVolume"]["box"].clone()).expect("box");
    assert_eq!(b.len(), 12);
    let (c, h) = ([b[0], b[1], b[2]], [b[3], b[7], b[11]]);
    out.0 += 1;
    out.2 = out.2.max(level);
    let children = tile["children"].as_array().cloned().unwrap_or_default();
    if let Some(uri) = tile["content"]["uri"].as_str() {
        let path = format!("/maps/field/{}", uri.split('?').next().expect("path"));
        let (status, head, glb) = http_get(addr, &path, "").await;
        assert_eq!(status, 200, "{path}");
        assert!(head.to_ascii_lowercase().contains("model/gltf-binary"));
        let doc = gltf::Gltf::from_slice(&glb).expect("tile parses as glTF");
        let mesh = doc.meshes().next().expect("mesh");
        let prim = mesh.primitives().next().expect("primitive");
        let blob = doc.blob.as_deref().expect("bin");
        let reader = prim.reader(|_| Some(blob));
        let positions: Vec<[f32; 3]> = reader.read_positions().expect("positions").collect();
        let faces = reader.read_indices().expect("indices").into_u32().count() / 3;
        for p in &positions {
            for k in 0..3 {
                assert!(
                    (p[k] as f64 - c[k]).abs() <= h[k] + 1e-3,
                    "{path}: vertex {p:?} outside its box"
                );
            }
        }
        if children.is_empty() {
            assert_eq!(e, 0.0, "leaves are full resolution");
            out.1 += faces as u64;
        }
        if let Some(dir) = glb_out {
            let name = path.trim_start_matches('/').replace('/', "_");
            std::fs::write(dir.join(name), &glb).expect("write tile");
        }
    }
    for child in &children {
        let cb: Vec<f64> =
            serde_json::from_value(child["boundingVolume"]["box"].clone()).expect("box");
        for k in 0..3 {
            assert!(cb[k] - [cb[3], cb[7], cb[11]][k] >= c[k] - h[k] - 1e-6);
            assert!(cb[k] + [cb[3], cb[7], cb[11]][k] <= c[k] + h[k] + 1e-6);
        }
        Box::pin(check_tiles(addr, child, e, level + 1, out, glb_out)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn maps_are_georeferenced_and_served_as_3d_tiles() {
    let sys = start(2_000).await;
    let mut kfs = flights(10);
    let mut b_origin = None;
    for kf in &mut kfs {
        if kf.id.drone_id == "drone-a" {
            kf.geodetic_origin = Some(origin_a());
        } else {
            b_origin = Some(in_frame_of_b(kf));
        }
    }
    // The scene-frame poses, to compare with what the map says.
    let scene_poses = flights(10);
    send_all(&sys, &kfs).await;
    let entry = wait_for_map(sys.http_addr, "field", 20).await;
    let addr = sys.http_addr;

    // The map took drone A's origin (its keyframes came first) and moved B's in.
    let m = get_json(addr, "/maps/field").await;
    assert_eq!(m["faces"], entry["faces"]);
    let o = &m["geodetic_origin"];
    assert_eq!(o["latitude_deg"], origin_a().latitude_deg);
    assert_eq!(o["longitude_deg"], origin_a().longitude_deg);
    assert_eq!(m["reframed_keyframes"], 10);
    let ecef: Vec<f64> = serde_json::from_value(m["ecef_from_enu"].clone()).expect("matrix");
    assert_eq!(ecef, column_major(&origin_a().ecef_from_enu()).to_vec());
    assert_eq!(m["bounds_geodetic"].as_array().map(|a| a.len()), Some(4));
    // Ingest's queues reach the summary: both workers, and (its status is up to 0.5 s old)
    // soon nothing left of this map anywhere at ingest.
    let drained = within("ingest's status to drain", async {
        loop {
            let m = get_json(addr, "/maps/field").await;
            let q = &m["ingest"];
            assert_eq!(q["workers_live"], 2, "{m}");
            assert_eq!(q["queue_capacity"], 256);
            let left = ["queued", "in_flight", "awaiting_merge"]
                .map(|k| q["map"][k].as_u64().expect("count"));
            if q["stale"] == false && left == [0, 0, 0] {
                break q.clone();
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    })
    .await;
    assert!(
        drained["queued"].as_u64().is_some_and(|n| n <= 256),
        "{drained}"
    );

    // Every camera is where the scene put it, B's too, after ENU -> ECEF -> ENU.
    let frames = get_json(addr, "/maps/field/frames").await;
    let frames = frames.as_array().expect("frames");
    assert_eq!(frames.len(), 20);
    let mut worst = 0.0f64;
    for f in frames {
        let kf = scene_poses
            .iter()
            .find(|k| k.id.drone_id == f["drone_id"] && k.id.drone_seq == f["drone_seq"])
            .expect("the keyframe");
        let p: [f64; 3] = serde_json::from_value(f["camera"]["position_m"].clone()).expect("p");
        worst = worst.max((Vector3::from(p) - kf.world_from_camera.translation_m).norm());
        let g: [f64; 3] =
            serde_json::from_value(f["camera"]["position_geodetic"].clone()).expect("geo");
        let back = origin_a().enu_to_geodetic(&Vector3::from(p));
        assert!((g[0] - back[0]).abs() < 1e-9 && (g[2] - back[2]).abs() < 1e-4);
    }
    assert!(worst < 1e-6, "a camera is {worst} m from its scene pose");
    let since = get_json(addr, "/maps/field/frames?since=15").await;
    assert_eq!(since.as_array().map(|a| a.len()), Some(5));
    assert!(b_origin.is_some_and(|b| b != origin_a()));

    // The GLB names its frame and origin in the root node's extras.
    let (status, _, glb) = http_get(addr, "/maps/field/mesh.glb", "").await;
    assert_eq!(status, 200);
    gltf::Gltf::from_slice(&glb).expect("glb");
    let json_len = u32::from_le_bytes([glb[12], glb[13], glb[14], glb[15]]) as usize;
    let doc: serde_json::Value = serde_json::from_slice(&glb[20..20 + json_len]).expect("json");
    let extras = &doc["nodes"][0]["extras"]["terrainmesh"];
    assert_eq!(extras["geodetic_origin"]["height_m"], origin_a().height_m);
    let in_glb: Vec<f64> = serde_json::from_value(extras["ecef_from_enu"].clone()).expect("m");
    assert_eq!(in_glb, ecef);

    // 3D Tiles: the root carries ENU -> ECEF; the leaves are the map, split over levels.
    let (status, head, body) = http_get(addr, "/maps/field/tileset.json", "").await;
    assert_eq!(status, 200);
    let tileset: serde_json::Value = serde_json::from_slice(&body).expect("tileset");
    assert!(
        head.to_ascii_lowercase()
            .contains("access-control-allow-origin: *"),
        "{head}"
    );
    assert_eq!(tileset["asset"]["version"], "1.1");
    let root = &tileset["root"];
    let transform: Vec<f64> = serde_json::from_value(root["transform"].clone()).expect("t");
    assert_eq!(transform, ecef);
    let glb_out = std::env::var_os("TERRAINMESH_GLB_OUT").map(std::path::PathBuf::from);
    let mut tally = (0, 0, 0);
    let top = tileset["geometricError"].as_f64().expect("error");
    check_tiles(addr, root, top, 0, &mut tally, glb_out.as_deref()).await;
    let (tiles, leaf_faces, depth) = tally;
    assert_eq!(
        leaf_faces,
        m["faces"].as_u64().expect("faces"),
        "leaves hold every face once"
    );
    assert!(
        tiles >= 5 && depth >= 1,
        "{tiles} tiles, {depth} levels below the root"
    );
    // An unchanged map answers 304 to the tileset's ETag.
    let etag = head
        .lines()
        .find_map(|l| {
            l.strip_prefix("etag: ")
                .or_else(|| l.strip_prefix("ETag: "))
        })
        .expect("etag")
        .to_string();
    let (status, _, _) = http_get(
        addr,
        "/maps/field/tileset.json",
        &format!("If-None-Match: {etag}\r\n"),
    )
    .await;
    assert_eq!(status, 304);
    // RFC 9110 If-None-Match: a list, `*`, and a weak tag all match; another tag does not.
    for (header, expected) in [
        (format!("If-None-Match: \"other\", {etag}\r\n"), 304),
        ("If-None-Match: *\r\n".to_string(), 304),
        (format!("If-None-Match: W/{etag}\r\n"), 304),
        ("If-None-Match: \"other\"\r\n".to_string(), 200),
    ] {
        let (status, _, _) = http_get(addr, "/maps/field/tileset.json", &header).await;
        assert_eq!(status, expected, "{header}");
    }
    let (status, _, body) = http_get(addr, "/maps/field/tiles/9/9/9.glb", "").await;
    assert_eq!(status, 404);
    assert!(String::from_utf8_lossy(&body).contains("tileset.json"));
    // Every error is JSON with a reason: unknown paths, bad path segments, other methods.
    for (request, expected) in [
        ("/maps/../../etc/passwd", 404),
        ("/nothing-here", 404),
        ("/maps/field/frames/abc/mesh.glb", 400),
        ("/maps/field/tiles/x/0/0.glb", 400),
        ("/maps/field/frames?since=minus-one", 400),
    ] {
        let (status, head, body) = http_get(addr, request, "").await;
        assert_eq!(status, expected, "{request}");
        assert!(
            head.to_ascii_lowercase()
                .contains("content-type: application/json"),
            "{request}: {head}"
        );
        let j: serde_json::Value = serde_json::from_slice(&body).expect("a JSON error");
        assert!(
            j["error"].as_str().is_some_and(|e| !e.is_empty()),
            "{request}: {j}"
        );
    }
    let mut s = within("connect", tokio::net::TcpStream::connect(addr))
        .await
        .expect("connect");
    {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        within(
            "write",
            s.write_all(b"POST /maps/field HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"),
        )
        .await
        .expect("write");
        let mut answer = Vec::new();
        within("read", s.read_to_end(&mut answer))
            .await
            .expect("read");
        let answer = String::from_utf8_lossy(&answer);
        assert!(answer.starts_with("HTTP/1.1 405"), "{answer}");
        assert!(answer.contains("GET (and HEAD) only"), "{answer}");
    }

    // The event stream says the map's state at once.
    let mut s = within("connect", tokio::net::TcpStream::connect(addr))
        .await
        .expect("connect");
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    within(
        "write",
        s.write_all(b"GET /maps/field/events HTTP/1.1\r\nHost: x\r\n\r\n"),
    )
    .await
    .expect("write");
    let mut got = Vec::new();
    within("first event", async {
        let mut buf = [0u8; 4096];
        while !String::from_utf8_lossy(&got).contains("\"keyframes\":20") {
            let n = s.read(&mut buf).await.expect("read");
            assert!(n > 0, "the stream ended");
            got.extend_from_slice(&buf[..n]);
        }
    })
    .await;
    let text = String::from_utf8_lossy(&got);
    assert!(text.contains("text/event-stream") && text.contains("event: map"));
    drop(s);
    within("stop", sys.stop()).await;
}

/// A line of the browser driver's output.
fn read_until(
    lines: &mut impl Iterator<Item = std::io::Result<String>>,
    what: &str,
    mut done: impl FnMut(&serde_json::Value) -> bool,
) -> serde_json::Value {
    let start = std::time::Instant::now();
    let mut last = serde_json::Value::Null;
    for line in lines.by_ref() {
        let line = line.expect("driver output");
        let v: serde_json::Value = match serde_json::from_str(&line) {
            Ok(v) => v,
            Err(_) => continue,
        };
        if let Some(e) = v.get("pageerror") {
            panic!("the page failed: {e}");
        }
        if let Some(d) = v.get("data") {
            if done(d) {
                return d.clone();
            }
            last = d.clone();
        }
        if start.elapsed() > common::TIMEOUT {
            break;
        }
    }
    panic!("{what}: the page never got there; last state {last}");
}

fn num(d: &serde_json::Value, k: &str) -> u64 {
    d[k].as_str().and_then(|s| s.parse().ok()).unwrap_or(0)
}

/// Headless Chromium on a page, through `tests/viewer/watch.mjs`: the page's data
/// attributes as they change, and commands (`click`, `fill`, `goto`, `screenshot`).
struct Browser {
    child: std::process::Child,
    stdin: std::process::ChildStdin,
    lines: std::sync::mpsc::Receiver<std::io::Result<String>>,
}

impl Browser {
    /// The browser on `url`, or `None` (after saying why the test skips) without Debian's
    /// chromium or playwright-core.
    fn open(test: &str, url: &str) -> Option<Self> {
        let chromium = std::env::var("CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into());
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let playwright = root.join(".ci/node_modules/playwright-core");
        if !std::path::Path::new(&chromium).exists() || !playwright.exists() {
            println!(
                "SKIPPED {test}: needs {chromium} (Debian package chromium) and {} (`cd .ci && \
                 npm ci`); .ci/run installs both",
                playwright.display()
            );
            return None;
        }
        let mut child = std::process::Command::new("node")
            .arg(root.join("tests/viewer/watch.mjs"))
            .arg(url)
            .env("CHROMIUM", &chromium)
            .stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::piped())
            .spawn()
            .expect("node runs the browser driver");
        let stdout = child.stdout.take().expect("stdout");
        let stdin = child.stdin.take().expect("stdin");
        // The driver's output is read on a thread; the system keeps running on the runtime.
        let (tx, lines) = std::sync::mpsc::channel::<std::io::Result<String>>();
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(stdout).lines() {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Some(Self {
            child,
            stdin,
            lines,
        })
    }

    /// The page's data attributes once `done` holds for them (panics after the timeout).
    fn until(
        &mut self,
        what: &str,
        done: impl FnMut(&serde_json::Value) -> bool,
    ) -> serde_json::Value {
        let rx = &self.lines;
        let mut lines = std::iter::from_fn(|| rx.recv_timeout(common::TIMEOUT).ok());
        tokio::task::block_in_place(|| read_until(&mut lines, what, done))
    }

    /// The page's data attributes for the next `n` reports (every 300 ms), each checked.
    fn holds(&mut self, what: &str, n: usize, mut check: impl FnMut(&serde_json::Value) -> bool) {
        let mut seen = 0;
        self.until(what, |d| {
            assert!(check(d), "{what}: {d}");
            seen += 1;
            seen >= n
        });
    }

    /// Sends a command; waits for the driver's line naming it done (`reply` key).
    fn command(&mut self, command: &str, reply: &str) {
        writeln!(self.stdin, "{command}").expect("driver stdin");
        let rx = &self.lines;
        tokio::task::block_in_place(|| {
            while let Ok(line) = rx.recv_timeout(common::TIMEOUT) {
                if line.expect("line").contains(&format!("\"{reply}\"")) {
                    return;
                }
            }
            panic!("the driver never did {command}");
        });
    }

    /// Quits the driver; panics unless it exits cleanly within 30 s.
    fn quit(mut self) {
        writeln!(self.stdin, "quit").expect("driver stdin");
        let status = tokio::task::block_in_place(|| {
            let deadline = std::time::Instant::now() + Duration::from_secs(30);
            loop {
                if let Some(s) = self.child.try_wait().expect("wait") {
                    return Some(s);
                }
                if std::time::Instant::now() > deadline {
                    self.child.kill().expect("kill the driver");
                    return None;
                }
                std::thread::sleep(Duration::from_millis(100));
            }
        });
        assert!(
            status.is_some_and(|s| s.success()),
            "the driver exits cleanly"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_viewer_shows_the_map_and_follows_it_live() {
    let test = "the_viewer_shows_the_map_and_follows_it_live";
    let sys = start(2_500).await;
    let kfs = flights(8);
    let (first, second): (Vec<_>, Vec<_>) =
        kfs.into_iter().partition(|k| k.id.drone_id == "drone-a");
    send_all(&sys, &first).await;
    let m1 = wait_for_map(sys.http_addr, "field", 8).await;
    let faces1 = m1["faces"].as_u64().expect("faces");

    let url = format!("http://{}/maps/field/view?lod=full", sys.http_addr);
    let Some(mut browser) = Browser::open(test, &url) else {
        within("stop", sys.stop()).await;
        return;
    };
    let d = browser.until("the first flight on screen", |d| {
        num(d, "sceneFaces") == faces1 && num(d, "mapFaces") == faces1 && num(d, "frames") == 8
    });
    assert!(num(&d, "cameras") >= 2, "a trajectory and a frustum: {d}");
    assert_eq!(d["link"], "live", "updates come by server-sent events: {d}");
    assert!(num(&d, "tilesShown") >= 2, "the map is shown by tiles: {d}");
    assert_eq!(d["colorPressed"], "rgb", "{d}");
    assert_eq!(d["legend"], "", "no legend for the image colours: {d}");
    // A scale bar of 1, 2 or 5 x 10^k metres, and a north arrow's angle.
    let scale: f64 = d["scaleBarM"]
        .as_str()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0.0);
    let mantissa = scale / 10f64.powf(scale.log10().floor());
    assert!(
        scale > 0.0 && [1.0, 2.0, 5.0].iter().any(|m| (mantissa - m).abs() < 1e-9),
        "{d}"
    );
    let north: f64 = d["northDeg"]
        .as_str()
        .and_then(|v| v.parse().ok())
        .unwrap_or(f64::NAN);
    assert!(north.abs() <= 180.0, "{d}");

    // Paused, the page keeps showing the first flight while the second arrives.
    browser.command("click #pause", "clicked");
    browser.until("paused", |d| d["paused"] == "true");
    send_all(&sys, &second).await;
    let m2 = wait_for_map(sys.http_addr, "field", 16).await;
    let faces2 = m2["faces"].as_u64().expect("faces");
    assert!(faces2 > faces1);
    browser.holds("held while paused (3 s)", 10, |d| {
        num(d, "mapKeyframes") == 8
    });
    // Resumed: the page follows without a reload.
    browser.command("click #pause", "clicked");
    let d = browser.until("the second flight on screen", |d| {
        num(d, "sceneFaces") == faces2 && num(d, "frames") == 16 && num(d, "drones") == 2
    });
    assert_eq!(num(&d, "mapKeyframes"), 16);
    assert_eq!(
        num(&d, "ingestWorkers"),
        2,
        "ingest's status on the page: {d}"
    );
    // Per drone: its link (drone-b's keyframes arrived seconds ago) and the duplicates the
    // merge skipped, as /frames says.
    let links = d["droneLinks"].as_str().unwrap_or_default();
    assert!(
        links.contains("drone-b:live") && links.contains("drone-a:"),
        "{d}"
    );
    let frames = get_json(sys.http_addr, "/maps/field/frames").await;
    let duplicates = frames
        .as_array()
        .expect("frames")
        .iter()
        .filter(|f| f["merge"] == "duplicate")
        .count() as u64;
    assert_eq!(num(&d, "droneDuplicates"), duplicates, "{d}");
    // The covered area the page shows is the merger's for that version (asked every 3 s).
    let m = get_json(sys.http_addr, "/maps/field").await;
    let covered = m["covered_area_m2"].as_f64().expect("covered area");
    let version = m["version"].as_u64().expect("version");
    let d = browser.until("the covered area of the grown map", |d| {
        num(d, "coveredVersion") == version
    });
    let shown: f64 = d["coveredM2"]
        .as_str()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0.0);
    assert_eq!(shown, covered, "{d}");
    // Within the map's x-y bounds, and most of them (two crossing strips of views).
    let (lo, hi) = (&m["bounds"]["min_m"], &m["bounds"]["max_m"]);
    let extent = |i: usize| hi[i].as_f64().unwrap_or(0.0) - lo[i].as_f64().unwrap_or(0.0);
    let box_m2 = extent(0) * extent(1);
    assert!(
        covered <= box_m2 && covered > 0.3 * box_m2,
        "{covered} m² in a {box_m2} m² box"
    );
    let shot = std::env::var_os("TERRAINMESH_GLB_OUT")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(std::env::temp_dir)
        .join("viewer.png");
    browser.command(&format!("screenshot {}", shot.display()), "screenshot");
    // The class colouring: every vertex on screen takes its class colour from the tiles'
    // `_FEATURE_ID_0` (the default workers run the segmenter, so every tile has classes).
    browser.command("click button[data-color=semantic]", "clicked");
    let d = browser.until("the map in class colours", |d| {
        d["color"] == "semantic"
            && num(d, "sceneVertices") > 0
            && num(d, "sceneClassedVertices") == num(d, "sceneVertices")
    });
    assert_eq!(d["legend"], "classes", "{d}");
    assert_eq!(
        num(&d, "legendEntries"),
        5,
        "unknown and the four classes: {d}"
    );
    assert_eq!(
        num(&d, "sceneFaces"),
        faces2,
        "the same map, recoloured: {d}"
    );
    let semantic_shot = shot.with_file_name("viewer-semantic.png");
    browser.command(
        &format!("screenshot {}", semantic_shot.display()),
        "screenshot",
    );
    // A colouring asked for in the address is the button shown pressed.
    browser.command(&format!("goto {url}&color=elevation"), "went");
    let d = browser.until("the elevation colouring from the URL", |d| {
        d["color"] == "elevation" && num(d, "sceneFaces") == faces2
    });
    assert_eq!(d["colorPressed"], "elevation", "{d}");
    assert_eq!(d["legend"], "elevation", "the ramp with its heights: {d}");
    browser.quit();
    assert!(std::fs::metadata(&shot).expect("screenshot").len() > 10_000);
    assert!(std::fs::metadata(&semantic_shot).expect("screenshot").len() > 10_000);
    println!(
        "viewer screenshots: {} {}",
        shot.display(),
        semantic_shot.display()
    );
    within("stop", sys.stop()).await;
}

/// A map server with tokens, in the browser: without a token the map list says
/// "unauthorized: ... #access_token=..." with a box, and a token pasted there opens it; the
/// viewer with a token that does not grant its map says "forbidden" (not "reconnecting"),
/// and with one that does it goes live.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_pages_ask_for_a_token_and_take_one() {
    let test = "the_pages_ask_for_a_token_and_take_one";
    let (ops, north) = (
        "ops-token-0123456789abcdef0123456",
        "north-token-0123456789abcdef01234",
    );
    let sys = within(
        "start",
        System::start(SystemConfig {
            workers: 1,
            http_tokens: Some(
                terrainmesh_merger::auth::HttpTokens::parse(&format!(
                    "ops {ops} *\nground-1 {north} north\n"
                ))
                .expect("tokens"),
            ),
            ..Default::default()
        }),
    )
    .await
    .expect("system");
    wait_for_workers(&sys, 1).await;
    send_all(&sys, &flights(2)[..2]).await;
    common::wait_for_map_as(
        sys.http_addr,
        "field",
        2,
        &format!("Authorization: Bearer {ops}\r\n"),
    )
    .await;

    let Some(mut browser) = Browser::open(test, &format!("http://{}/", sys.http_addr)) else {
        within("stop", sys.stop()).await;
        return;
    };
    let d = browser.until("the list asks for a token", |d| d["auth"] == "unauthorized");
    let message = d["authMessage"].as_str().unwrap_or_default();
    assert!(
        message.starts_with("unauthorized") && message.contains("#access_token="),
        "{d}"
    );
    browser.command(&format!("fill #auth-token {ops}"), "filled");
    browser.command("click #auth button", "clicked");
    let d = browser.until("the list with the pasted token", |d| num(d, "maps") == 1);
    assert!(
        d.get("auth").is_none(),
        "the box is gone after the reload: {d}"
    );

    let view = format!("http://{}/maps/field/view", sys.http_addr);
    browser.command(&format!("goto {view}#access_token={north}"), "went");
    let d = browser.until("a token without this map", |d| d["link"] == "forbidden");
    assert_eq!(d["auth"], "forbidden", "{d}");
    // Another query string: a new document (a changed fragment alone would not reload).
    browser.command(&format!("goto {view}?lod=full#access_token={ops}"), "went");
    let d = browser.until("the map with its token", |d| {
        d["link"] == "live" && num(d, "mapKeyframes") == 2
    });
    assert!(d.get("auth").is_none(), "{d}");
    browser.quit();
    within("stop", sys.stop()).await;
}

/// `GET /maps/{map}` answered `status`, with a JSON error naming what to do.
async fn refused(addr: std::net::SocketAddr, path: &str, status: u16, says: &str) {
    let (got, _, body) = http_get(addr, path, "").await;
    let text = String::from_utf8_lossy(&body);
    assert_eq!(got, status, "{path}: {text}");
    let e: serde_json::Value = serde_json::from_slice(&body).expect("a JSON error");
    let msg = e["error"].as_str().expect("error");
    assert!(msg.contains(says), "{path}: `{msg}` should say `{says}`");
}

/// The `Content-Disposition` file name of a response head.
fn file_name(head: &str) -> String {
    head.lines()
        .find_map(|l| {
            let l = l.to_ascii_lowercase();
            l.strip_prefix("content-disposition: attachment; filename=")
                .map(|n| n.trim_matches('"').to_string())
        })
        .unwrap_or_else(|| panic!("no attachment name in {head}"))
}

/// The exports in real coordinates, read by independent tools (tests/exports/
/// check_exports.py in a venv of pinned PyPI wheels: GDAL through rasterio, rio-cogeo,
/// pyproj, trimesh, laspy): the DSM is a valid COG in the map's UTM zone whose heights are
/// the map's upper surface within 1 cm where pyproj puts it; the PLY and the LAZ hold the
/// map's vertices where pyproj projects its local OBJ, to 1 mm, the LAZ with its CRS;
/// names say map, version and CRS.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn exports_in_real_coordinates_pass_gdal_pyproj_and_trimesh() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let venv = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("exports-venv");
    let setup = {
        let mut cmd = std::process::Command::new("bash");
        cmd.arg(root.join("tests/exports/setup.sh")).arg(&venv);
        tokio::task::spawn_blocking(move || common::run(cmd, Duration::from_secs(900)))
    };
    let sys = start(2_000).await;
    let mut kfs = flights(4);
    for kf in &mut kfs {
        kf.geodetic_origin = Some(origin_a());
    }
    send_all(&sys, &kfs).await;
    wait_for_map(sys.http_addr, "field", 8).await;
    let addr = sys.http_addr;
    let dir = common::temp_dir("exports");
    let summary = get_json(addr, "/maps/field").await;
    let version = summary["version"].as_u64().expect("version");
    std::fs::write(dir.join("summary.json"), summary.to_string()).expect("write");
    // Autzen's origin lies in UTM zone 10 N.
    let mut names = Vec::new();
    for (path, file) in [
        ("/maps/field/mesh.obj?crs=local", "local.obj"),
        ("/maps/field/mesh.ply", "utm.ply"),
        ("/maps/field/dsm.tif?cell_m=0.5", "dsm.tif"),
        ("/maps/field/mesh.obj?crs=EPSG:32610", "utm.obj"),
        ("/maps/field/mesh.glb?color=elevation", "map.glb"),
        ("/maps/field/points.laz", "utm.laz"),
    ] {
        let (status, head, body) = http_get(addr, path, "").await;
        assert_eq!(status, 200, "{path}: {}", String::from_utf8_lossy(&body));
        std::fs::write(dir.join(file), body).expect("write");
        names.push(file_name(&head));
    }
    assert_eq!(
        names,
        [
            format!("field-v{version}-local.obj"),
            format!("field-v{version}-epsg32610.ply"),
            format!("field-v{version}-dsm-epsg32610.tif"),
            format!("field-v{version}-epsg32610.obj"),
            format!("field-v{version}-elevation.glb"),
            format!("field-v{version}-epsg32610.laz"),
        ]
    );
    // What is refused, and why.
    refused(
        addr,
        "/maps/field/dsm.tif?crs=4326",
        400,
        "not a projected CRS",
    )
    .await;
    refused(addr, "/maps/field/dsm.tif?crs=2994", 400, "not in metres").await;
    refused(addr, "/maps/field/mesh.ply?crs=north", 400, "an EPSG code").await;
    refused(addr, "/maps/field/dsm.tif?cell_m=0", 400, "at least 0.01 m").await;
    refused(
        addr,
        "/maps/field/dsm.tif?cell_m=0.01",
        400,
        "larger cell size",
    )
    .await;
    refused(addr, "/maps/nowhere/dsm.tif", 404, "no map").await;
    within("stop", sys.stop()).await;

    let (ok, out) = setup.await.expect("setup task");
    assert!(ok, "tests/exports/setup.sh (pip from PyPI) failed:\n{out}");
    let mut cmd = std::process::Command::new(venv.join("bin/python"));
    cmd.arg(root.join("tests/exports/check_exports.py"))
        .arg(dir.join("summary.json"))
        .arg(dir.join("local.obj"))
        .arg(dir.join("utm.ply"))
        .arg(dir.join("dsm.tif"))
        .arg(dir.join("utm.laz"))
        .arg("32610");
    let (ok, out) = tokio::task::spawn_blocking(move || common::run(cmd, Duration::from_secs(300)))
        .await
        .expect("check task");
    assert!(ok, "the exports failed their checks:\n{out}");
    println!("exports: {}", out.trim());
    // The OBJ in UTM has the PLY's vertices.
    let obj = std::fs::read_to_string(dir.join("utm.obj")).expect("obj");
    let ply = std::fs::read(dir.join("utm.ply")).expect("ply");
    let vertices = obj.lines().filter(|l| l.starts_with("v ")).count();
    let header = String::from_utf8_lossy(&ply[..ply.len().min(2048)]).to_string();
    assert!(
        header.contains(&format!("element vertex {vertices}\n")),
        "{header}"
    );
}
