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

/// Minimal HTTP/1.1 GET with `extra` header lines: (status, head, body).
pub async fn http_get(
    addr: impl tokio::net::ToSocketAddrs,
    path: &str,
    extra: &str,
) -> (u16, String, Vec<u8>) {
    let mut s = within("connect", tokio::net::TcpStream::connect(addr))
        .await
        .expect("connect");
    let req = format!("GET {path} HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n{extra}\r\n");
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
