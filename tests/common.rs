//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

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
