//! The Python drone client of `examples/python/` (the stock `eclipse-zenoh` package and
//! protobuf code generated from `proto/` by its `setup.sh`, in a venv this test makes)
//! against the whole system in this process: a rendered flight goes in and is in the map,
//! georeferenced; a bad keyframe gets its specific error code back as a normal reply.

mod common;

use common::{run, wait_for_map, wait_for_workers, within};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;
use terrainmesh::system::{System, SystemConfig};

fn venv() -> PathBuf {
    let venv = Path::new(env!("CARGO_TARGET_TMPDIR")).join("python-client-venv");
    let setup = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/python/setup.sh");
    let mut cmd = Command::new("bash");
    cmd.arg(setup).arg(&venv);
    let (ok, out) = run(cmd, Duration::from_secs(600));
    assert!(
        ok,
        "examples/python/setup.sh (pip from PyPI) failed:\n{out}"
    );
    venv
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_python_client_maps_a_flight() {
    let venv = tokio::task::spawn_blocking(venv).await.expect("venv");
    let python = venv.join("bin/python");
    let seq = common::temp_dir("python-client-seq");
    common::terrainmesh(&[
        "dataset",
        "render",
        "--scene",
        "procedural",
        "--seed",
        "5",
        "--frames",
        "6",
        "--out",
        seq.to_str().expect("utf-8 path"),
    ]);
    let sys = within(
        "start",
        System::start(SystemConfig {
            workers: 1,
            ..Default::default()
        }),
    )
    .await
    .expect("system");
    wait_for_workers(&sys, 1).await;
    let drone_py = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/python/drone.py");
    let mut cmd = Command::new(&python);
    cmd.arg(&drone_py)
        .arg(&seq)
        .args(["--map", "py", "--drone", "py-1", "--connect"])
        .arg(&sys.router_endpoint)
        .args(["--origin", "44.0505,-123.0745,128"]);
    let (ok, out) = tokio::task::spawn_blocking(move || run(cmd, Duration::from_secs(120)))
        .await
        .expect("python");
    assert!(ok, "drone.py failed:\n{out}");
    assert!(out.contains("py-1: 6 accepted, 0 rejected"), "{out}");
    let entry = wait_for_map(sys.http_addr, "py", 6).await;
    assert_eq!(entry["keyframes"], 6);
    assert_eq!(entry["geodetic_origin"]["latitude_deg"], 44.0505);
    assert!(entry["faces"].as_u64().expect("faces") > 1000);

    // A keyframe with a negative depth: one reply, ERROR_CODE_BAD_DEPTH, naming the field.
    let script = format!(
        r#"
import sys
sys.path.insert(0, {dir:?})
import drone, zenoh, json
conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", json.dumps([{endpoint:?}]))
conf.insert_json5("scouting/multicast/enabled", "false")
frames = drone.read_sequence({seq:?}, 1000)
idx, pose, png, kp, k = next(frames)
kp[2][3] = -1.0
payload = drone.keyframe("py", "py-2", "", 0, pose, png, kp, k, None)
with zenoh.open(conf) as s:
    r = drone.send(s, "terrainmesh/v1/keyframes/py/py-2", payload, 10.0)
    print(drone.pb.ErrorCode.Name(r.code), r.accepted, r.reason)
"#,
        dir = drone_py.parent().expect("dir").to_str().expect("utf-8"),
        endpoint = sys.router_endpoint,
        seq = seq.to_str().expect("utf-8"),
    );
    let mut cmd = Command::new(&python);
    cmd.arg("-c").arg(script);
    let (ok, out) = tokio::task::spawn_blocking(move || run(cmd, Duration::from_secs(60)))
        .await
        .expect("python");
    assert!(ok, "{out}");
    assert!(
        out.contains("ERROR_CODE_BAD_DEPTH False") && out.contains("depth_m[3]"),
        "{out}"
    );
    within("stop", sys.stop()).await;

    // The same client against a secured system: TLS, mutual TLS and the generated policy,
    // with nothing but the drone's generated zenoh file.
    let port = terrainmesh_runtime::free_loopback_port().expect("port");
    let endpoint = format!("tls/127.0.0.1:{port}");
    let mut fleet = terrainmesh::deploy::Fleet::from_toml(
        "router_names = [\"127.0.0.1\"]\nmutual_tls = true\n[[drones]]\nid = \"py-1\"\n",
    )
    .expect("fleet");
    fleet.listen = vec![endpoint.clone()];
    fleet.connect = vec![endpoint.clone()];
    let secrets = terrainmesh::deploy::generate(&fleet, &common::temp_dir("python-secure"))
        .expect("generate");
    let sys = within(
        "start",
        System::start(SystemConfig {
            workers: 1,
            router_endpoint: Some(endpoint),
            security: Some(secrets.dir.clone()),
            ..Default::default()
        }),
    )
    .await
    .expect("secured system");
    wait_for_workers(&sys, 1).await;
    let mut cmd = Command::new(&python);
    cmd.arg(&drone_py)
        .arg(&seq)
        .args(["--map", "py", "--drone", "py-1", "--zenoh-config"])
        .arg(&secrets.clients["py-1"]);
    let (ok, out) = tokio::task::spawn_blocking(move || run(cmd, Duration::from_secs(120)))
        .await
        .expect("python");
    assert!(ok, "drone.py over TLS failed:\n{out}");
    assert!(out.contains("py-1: 6 accepted, 0 rejected"), "{out}");
    wait_for_map(sys.http_addr, "py", 6).await;
    within("stop", sys.stop()).await;
}
