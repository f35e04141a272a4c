//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// The limit of every wait in the integration tests.
pub const TIMEOUT: Duration = Duration::from_secs(120);

/// Awaits `f`, panicking with `what` if it takes longer than [`TIMEOUT`].
pub async fn within<F: std::future::IntoFuture>(what: &str, f: F) -> F::Output {
    tokio::time::timeout(TIMEOUT, f.into_future())
        .await
        .unwrap_or_else(|_| panic!("{what}: timed out after {TIMEOUT:?}"))
}

/// The `ETag` of a response head from [`http_get`].
pub fn etag_of(head: &str) -> String {
    head.lines()
        .find_map(|l| {
            l.to_ascii_lowercase()
                .starts_with("etag:")
                .then(|| l[5..].trim().to_string())
        })
        .expect("etag")
}

/// Minimal HTTP/1.1 GET with `extra` header lines: (status, head, body).
pub async fn http_get(
    addr: impl tokio::net::ToSocketAddrs,
    path: &str,
    extra: &str,
) -> (u16, String, Vec<u8>) {
    http_request(addr, "GET", path, extra).await
}

/// Minimal HTTP/1.1 request without a body, `extra` header lines: (status, head, body).
pub async fn http_request(
    addr: impl tokio::net::ToSocketAddrs,
    method: &str,
    path: &str,
    extra: &str,
) -> (u16, String, Vec<u8>) {
    let mut s = within("connect", tokio::net::TcpStream::connect(addr))
        .await
        .expect("connect");
    let req =
        format!("{method} {path} HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n{extra}\r\n");
    within("write", s.write_all(req.as_bytes()))
        .await
        .expect("write");
    let mut buf = Vec::new();
    within("read", s.read_to_end(&mut buf)).await.expect("read");
    let split = buf
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .expect("header end");
    let head = String::from_utf8_lossy(&buf[..split]).to_string();
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .expect("status");
    (status, head, buf[split + 4..].to_vec())
}

/// The real-data folder, or `None` (after printing why the test is skipped).
pub fn real_data(sub: &str, test: &str) -> Option<PathBuf> {
    let root = terrainmesh_dataset::data_root();
    let p = root.join(sub);
    if p.exists() {
        Some(p)
    } else {
        println!(
            "SKIPPED {test}: {} not found (set TERRAINMESH_DATA to the folder holding {sub})",
            p.display()
        );
        None
    }
}

/// A fresh empty temporary folder for one test.
pub fn temp_dir(name: &str) -> PathBuf {
    let p = std::env::temp_dir().join(format!("terrainmesh-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&p);
    std::fs::create_dir_all(&p).expect("temp dir");
    p
}

/// Runs the `terrainmesh` binary and returns stdout; panics with stderr on failure.
pub fn terrainmesh(args: &[&str]) -> String {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_terrainmesh"))
        .args(args)
        .output()
        .expect("run terrainmesh");
    assert!(
        out.status.success(),
        "terrainmesh {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).expect("utf8")
}

/// A zenoh client session to the system's router.
pub async fn session(sys: &terrainmesh::system::System) -> zenoh::Session {
    within(
        "session",
        terrainmesh_runtime::ZenohConfig::client(&sys.router_endpoint).open(),
    )
    .await
    .expect("session")
}

/// Waits for ingest to see `n` live workers (liveliness reaches it asynchronously).
pub async fn wait_for_workers(sys: &terrainmesh::system::System, n: usize) {
    within("workers", async {
        while !sys
            .metrics
            .render()
            .contains(&format!("terrainmesh_workers_live {n}"))
        {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await
}

/// Waits until map `map` at the merger's HTTP `addr` has applied `n` sequence numbers with
/// nothing pending; returns its `/maps` entry. A timeout names the last entry seen.
pub async fn wait_for_map(
    addr: impl tokio::net::ToSocketAddrs + Copy,
    map: &str,
    n: u64,
) -> serde_json::Value {
    wait_for_map_as(addr, map, n, "").await
}

/// [`wait_for_map`] with `extra` header lines on every request (e.g. a bearer token).
pub async fn wait_for_map_as(
    addr: impl tokio::net::ToSocketAddrs + Copy,
    map: &str,
    n: u64,
    extra: &str,
) -> serde_json::Value {
    let mut last = String::from("(no such map yet)");
    let done = tokio::time::timeout(TIMEOUT, async {
        loop {
            let (status, _, body) = http_get(addr, "/maps", extra).await;
            if status == 200 {
                let maps: serde_json::Value = serde_json::from_slice(&body).expect("json");
                if let Some(m) = maps
                    .as_array()
                    .and_then(|a| a.iter().find(|m| m["id"] == map))
                {
                    last = m.to_string();
                    if m["next_seq"].as_u64() == Some(n) && m["pending"].as_u64() == Some(0) {
                        return m.clone();
                    }
                }
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    })
    .await;
    done.unwrap_or_else(|_| panic!("map `{map}` did not reach {n} keyframes: {last}"))
}

/// Keyframes of two drones over `hf`: `drone-a` flies east-west lanes, `drone-b`
/// north-south, `per_drone` keyframes each (drone-a's first), `points` SLAM keypoints,
/// flight and noise seed `seed`, into map `map`.
pub fn two_drone_keyframes(
    hf: &terrainmesh_dataset::surface::Heightfield,
    per_drone: usize,
    points: usize,
    seed: u64,
    map: &str,
) -> Vec<terrainmesh_geometry::keyframe::Keyframe> {
    use terrainmesh_dataset::generate::{RenderSettings, flight_poses, render_frame};
    let k = terrainmesh_geometry::Intrinsics::sensat_urban();
    let mut out = Vec::new();
    for (d, heading) in [("drone-a", 0.0), ("drone-b", 90.0)] {
        let s = RenderSettings {
            intrinsics: k,
            plan: terrainmesh_dataset::flight::FlightPlan {
                frames: per_drone,
                heading_deg: heading,
                seed,
                ..Default::default()
            },
            counts: vec![points],
            noise: terrainmesh_dataset::sparse::NoiseModel::Slam,
            noise_scale: 1.0,
            seed,
        };
        for (i, pose) in flight_poses(hf, &s).iter().enumerate() {
            let f = render_frame(hf, &s, pose, i);
            out.push(
                terrainmesh::drone::keyframe_from_frame(&f, k, i as u64, map, d).expect("keyframe"),
            );
        }
    }
    out
}

/// Runs `cmd` to completion, killing it after `limit`; returns (success, stdout + stderr).
pub fn run(mut cmd: std::process::Command, limit: Duration) -> (bool, String) {
    let mut child = cmd
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("spawn");
    let start = std::time::Instant::now();
    loop {
        if let Some(_status) = child.try_wait().expect("wait") {
            let out = child.wait_with_output().expect("output");
            let text = format!(
                "{}{}",
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            );
            return (out.status.success(), text);
        }
        if start.elapsed() > limit {
            child.kill().expect("kill");
            let out = child.wait_with_output().expect("output");
            panic!(
                "{cmd:?} ran over {limit:?}:\n{}{}",
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Starts `cmd` with its stdout piped; its lines arrive on the receiver (read on a thread).
pub fn spawn_with_lines(
    cmd: &mut std::process::Command,
) -> (std::process::Child, std::sync::mpsc::Receiver<String>) {
    use std::io::BufRead;
    let mut child = cmd
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("start the process");
    let stdout = child.stdout.take().expect("stdout");
    let (tx, rx) = std::sync::mpsc::channel::<String>();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stdout)
            .lines()
            .map_while(Result::ok)
        {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    (child, rx)
}
