//! The whole system over TLS with the policy `terrainmesh deploy acl` generates: every
//! in-process service uses its role's credentials, drones theirs. The fleet's drones map
//! their keyframes end to end; then, with a drone's, a viewer's and a worker's credentials,
//! the attacks of issue 13 are tried again and must all fail, each beside a control that
//! shows the same step succeeding where the policy allows it.

mod common;

use common::{http_get, temp_dir, within};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;
use terrainmesh::deploy::{Fleet, Generated, generate};
use terrainmesh::drone::Drone;
use terrainmesh::system::{System, SystemConfig};
use terrainmesh_dataset::procedural::{SceneParams, procedural_scene};
use terrainmesh_geometry::keyframe::Keyframe;
use terrainmesh_proto::keys;
use terrainmesh_runtime::ZenohConfig;

const FLEET: &str = r#"
router_names = ["127.0.0.1", "localhost"]
[[drones]]
id = "drone-a"
[[drones]]
id = "drone-b"
maps = ["south"]
[[viewers]]
id = "ground-1"
maps = ["north"]
[[viewers]]
id = "ops"
"#;

fn fleet(endpoint: &str, mutual_tls: bool) -> Fleet {
    let mut f = Fleet::from_toml(FLEET).expect("fleet");
    f.listen = vec![endpoint.to_owned()];
    f.connect = vec![endpoint.to_owned()];
    f.mutual_tls = mutual_tls;
    f
}

async fn open(g: &Generated, name: &str) -> zenoh::Result<zenoh::Session> {
    let file = g.clients.get(name).cloned().expect("client file");
    ZenohConfig::client_from(None, Some(file))
        .open()
        .await
        .map_err(|e| e.to_string().into())
}

async fn session(g: &Generated, name: &str) -> zenoh::Session {
    within(name, open(g, name))
        .await
        .unwrap_or_else(|e| panic!("{name}'s credentials refused: {e}"))
}

/// A drone of the fleet (ingest answers well within 30 s even on a loaded CI machine).
fn drone(session: zenoh::Session, map: &str, id: &str) -> Drone {
    let mut d = Drone::new(session, map, id);
    d.timeout = Duration::from_secs(30);
    d
}

/// A query the router denies gets no reply at all: wait 3 s for one.
fn intruder(session: zenoh::Session, map: &str, id: &str) -> Drone {
    let mut d = Drone::new(session, map, id);
    d.timeout = Duration::from_secs(3);
    d
}

/// Keyframes of one procedural flight (rendered once per test binary).
fn keyframes(n: usize, map: &str, id: &str, first_seq: u64) -> Vec<Keyframe> {
    static FLIGHT: std::sync::OnceLock<Vec<Keyframe>> = std::sync::OnceLock::new();
    let flight = FLIGHT.get_or_init(|| {
        let hf = procedural_scene(&SceneParams {
            size_m: 200.0,
            cell_m: 0.5,
            seed: 5,
        });
        common::two_drone_keyframes(&hf, 4, 300, 2, "any")
    });
    flight
        .iter()
        .take(n)
        .cloned()
        .enumerate()
        .map(|(i, mut k)| {
            k.id.map_id = map.to_owned();
            k.id.drone_id = id.to_owned();
            k.id.drone_seq = first_seq + i as u64;
            k
        })
        .collect()
}

/// A valid `LocalMesh` result, first of map `map`.
fn forged_mesh(map: &str) -> Vec<u8> {
    use terrainmesh_proto::codec::{self, MeshResult};
    let seed = terrainmesh::fuzz::seed_mesh_results().remove(0);
    let Ok(MeshResult::Mesh(mut local)) = codec::decode_mesh_result(&seed) else {
        panic!("the first seed is a LocalMesh");
    };
    local.id.map_id = map.to_owned();
    local.map_seq = 0;
    codec::encode_mesh_result(&MeshResult::Mesh(local))
}

/// Sent as a drone does (retrying while ingest's queryable is not yet routed).
async fn accepted(d: &Drone, k: &Keyframe) -> u64 {
    let policy = terrainmesh_drone::RetryPolicy::default();
    match within("send", d.send_with_retry(k, &policy)).await {
        terrainmesh_drone::Delivery::Accepted { map_seq, .. } => map_seq,
        other => panic!("{}/{}: not accepted: {other:?}", d.map_id, d.drone_id),
    }
}

/// A drone of the fleet sent a keyframe its credentials do not grant: no reply, and the
/// drone tells that from an outage (ingest's token is visible to it) and says which id and
/// map; retried, it stops at the second refusal.
async fn refused(d: &Drone, k: &Keyframe, what: &str) {
    match within("send", d.send(k)).await {
        Err(e @ terrainmesh_drone::DroneError::Refused { .. }) => {
            let text = e.to_string();
            assert!(text.contains("refused by access control"), "{what}: {text}");
            assert!(
                text.contains(&format!("`{}`", d.drone_id))
                    && text.contains(&format!("`{}`", d.map_id)),
                "{what}: {text}"
            );
        }
        other => panic!("{what}: expected a refusal (denied at the router), got {other:?}"),
    }
    let policy = terrainmesh_drone::RetryPolicy {
        initial_backoff: Duration::from_millis(10),
        ..Default::default()
    };
    match within("send", d.send_with_retry(k, &policy)).await {
        terrainmesh_drone::Delivery::Refused { attempts: 2, .. } => {}
        other => panic!("{what}: expected a final refusal on the second attempt, got {other:?}"),
    }
}

/// Credentials that may not even read ingest's token (a worker's) hear no ingest.
async fn unheard(d: &Drone, k: &Keyframe, what: &str) {
    match within("send", d.send(k)).await {
        Err(terrainmesh_drone::DroneError::NoIngest(_)) => {}
        other => panic!("{what}: expected no reply and no ingest in sight, got {other:?}"),
    }
}

fn bearer(token: &str) -> String {
    format!("Authorization: Bearer {token}\r\n")
}

fn token_of(g: &Generated, id: &str) -> String {
    terrainmesh_merger::auth::HttpTokens::from_file(&g.http_tokens)
        .expect("tokens")
        .holders()
        .find(|(holder, _)| *holder == id)
        .map(|(_, token)| token.to_owned())
        .expect("token")
}

/// Waits until `map` has applied `n` keyframes, read with `token`.
async fn wait_for_map(sys: &System, map: &str, n: u64, token: &str) {
    common::wait_for_map_as(sys.http_addr, map, n, &bearer(token)).await;
}

async fn maps_listed(sys: &System, token: &str) -> Vec<String> {
    let (status, _, body) = http_get(sys.http_addr, "/maps", &bearer(token)).await;
    assert_eq!(status, 200, "{}", String::from_utf8_lossy(&body));
    let maps: serde_json::Value = serde_json::from_slice(&body).expect("json");
    maps.as_array()
        .expect("list")
        .iter()
        .filter_map(|m| m["id"].as_str().map(str::to_owned))
        .collect()
}

/// Counts the queries a queryable receives (answering none).
async fn counting_queryable(
    s: &zenoh::Session,
    key: &str,
) -> (zenoh::query::Queryable<()>, Arc<AtomicUsize>) {
    let n = Arc::new(AtomicUsize::new(0));
    let n2 = n.clone();
    let q = within(
        "queryable",
        s.declare_queryable(key).callback(move |_| {
            n2.fetch_add(1, Ordering::SeqCst);
        }),
    )
    .await
    .expect("declare (the router drops it, not the client)");
    (q, n)
}

async fn counting_subscriber(
    s: &zenoh::Session,
    key: &str,
) -> (zenoh::pubsub::Subscriber<()>, Arc<AtomicUsize>) {
    let n = Arc::new(AtomicUsize::new(0));
    let n2 = n.clone();
    let sub = within(
        "subscriber",
        s.declare_subscriber(key).callback(move |_| {
            n2.fetch_add(1, Ordering::SeqCst);
        }),
    )
    .await
    .expect("declare");
    (sub, n)
}

async fn secured_system_maps_its_fleet_and_refuses_everyone_else(mutual_tls: bool) {
    let dir = temp_dir(if mutual_tls { "secure-mtls" } else { "secure" });
    let port = terrainmesh_runtime::free_loopback_port().expect("port");
    let endpoint = format!("tls/127.0.0.1:{port}");
    let g = generate(&fleet(&endpoint, mutual_tls), &dir.join("secrets")).expect("generate");
    let sys = within(
        "start",
        System::start(SystemConfig {
            workers: 1,
            router_endpoint: Some(endpoint.clone()),
            security: Some(g.dir.clone()),
            http_tokens: Some(
                terrainmesh_merger::auth::HttpTokens::from_file(&g.http_tokens).expect("tokens"),
            ),
            merge: terrainmesh_geometry::merge::MergeKind::Stacking,
            ..Default::default()
        }),
    )
    .await
    .expect("system");
    common::wait_for_workers(&sys, 1).await;
    let (ops, ground) = (token_of(&g, "ops"), token_of(&g, "ground-1"));

    // The fleet flies: drone-a into `north` (any map allowed), drone-b into `south`.
    let a = drone(session(&g, "drone-a").await, "north", "drone-a");
    let b = drone(session(&g, "drone-b").await, "south", "drone-b");
    let viewer = session(&g, "ground-1").await;
    let (_updates, updates_seen) = counting_subscriber(&viewer, &keys::map_updates("north")).await;
    // (Other sessions: a session hands what it receives to all its matching subscribers.)
    let sniffer = session(&g, "ground-1").await;
    let (_sniffer, sniffed) = counting_subscriber(&sniffer, "terrainmesh/v1/**").await;
    let tap = session(&g, "ground-1").await;
    let (_mesh_tap, meshes_tapped) = counting_subscriber(&tap, keys::MESHES_ALL).await;
    let north = keyframes(4, "north", "drone-a", 0);
    let south = keyframes(2, "south", "drone-b", 0);
    for k in &north[..2] {
        accepted(&a, k).await;
    }
    for k in &south {
        accepted(&b, k).await;
    }
    wait_for_map(&sys, "north", 2, &ops).await;
    wait_for_map(&sys, "south", 2, &ops).await;

    // A drone's credentials: a fake worker (token + work queryable), a thief of keyframes
    // (a queryable on every keyframe key), a forged mesh, another drone's id.
    let intruder_session = session(&g, "drone-a").await;
    let token = within(
        "token",
        intruder_session
            .liveliness()
            .declare_token(keys::worker_token("aaaa-intruder")),
    )
    .await
    .expect("token");
    let (_fake_worker, jobs_stolen) =
        counting_queryable(&intruder_session, &keys::worker_queue("aaaa-intruder")).await;
    let (_thief, keyframes_stolen) =
        counting_queryable(&intruder_session, keys::KEYFRAMES_ALL).await;
    within(
        "forged put",
        intruder_session.put(keys::mesh("forged", 0), forged_mesh("forged")),
    )
    .await
    .expect("put (the router drops it)");
    tokio::time::sleep(Duration::from_secs(1)).await;
    assert!(
        sys.metrics
            .render()
            .contains("terrainmesh_workers_live 1\n"),
        "ingest counts the drone's worker token"
    );
    for k in &north[2..] {
        accepted(&a, k).await;
    }
    wait_for_map(&sys, "north", 4, &ops).await;
    assert_eq!(
        jobs_stolen.load(Ordering::SeqCst),
        0,
        "a job went to the fake worker"
    );
    assert_eq!(
        keyframes_stolen.load(Ordering::SeqCst),
        0,
        "a keyframe reached the drone's queryable"
    );
    // drone-a under drone-b's id; drone-b outside its maps; the worker sending a keyframe.
    let mut as_b = keyframes(1, "south", "drone-b", 10).remove(0);
    // (Another session: zenoh hands a session's own queries to its own queryables.)
    refused(
        &intruder(session(&g, "drone-a").await, "south", "drone-b"),
        &as_b,
        "drone-a as drone-b",
    )
    .await;
    as_b.id.map_id = "north".into();
    refused(
        &intruder(session(&g, "drone-b").await, "north", "drone-b"),
        &as_b,
        "drone-b into north",
    )
    .await;
    let worker = session(&g, "worker").await;
    let as_worker = keyframes(1, "north", "drone-a", 20).remove(0);
    unheard(
        &intruder(worker.clone(), "north", "drone-a"),
        &as_worker,
        "the worker as a drone",
    )
    .await;
    // Control: the worker may publish meshes, so the same forged bytes make a map.
    within(
        "control put",
        worker.put(keys::mesh("control", 0), forged_mesh("control")),
    )
    .await
    .expect("put");
    wait_for_map(&sys, "control", 1, &ops).await;
    let maps = maps_listed(&sys, &ops).await;
    assert!(
        !maps.contains(&"forged".to_owned()),
        "the drone's forged mesh is a map: {maps:?}"
    );
    assert_eq!(keyframes_stolen.load(Ordering::SeqCst), 0);
    within("undeclare", token.undeclare())
        .await
        .expect("undeclare");

    // The viewer followed its map and saw nothing else.
    assert!(
        updates_seen.load(Ordering::SeqCst) > 0,
        "the viewer's map updates"
    );
    assert_eq!(
        sniffed.load(Ordering::SeqCst),
        0,
        "a subscriber on terrainmesh/v1/**"
    );
    assert_eq!(
        meshes_tapped.load(Ordering::SeqCst),
        0,
        "the viewer received meshes"
    );

    // HTTP: the viewer's token reads its map only; no token, a wrong one: 401.
    assert_eq!(maps_listed(&sys, &ground).await, vec!["north".to_owned()]);
    let (status, _, _) = http_get(sys.http_addr, "/maps/north/mesh.glb", &bearer(&ground)).await;
    assert_eq!(status, 200);
    let (status, _, body) = http_get(sys.http_addr, "/maps/south/mesh.glb", &bearer(&ground)).await;
    assert_eq!(status, 403, "{}", String::from_utf8_lossy(&body));
    for auth in [
        "",
        "Authorization: Bearer 0123\r\n",
        "Authorization: Basic b3BzOm9wcw==\r\n",
    ] {
        let (status, head, body) = http_get(sys.http_addr, "/maps", auth).await;
        assert_eq!(status, 401, "{auth:?}: {}", String::from_utf8_lossy(&body));
        assert!(
            head.to_ascii_lowercase()
                .contains("www-authenticate: bearer"),
            "{head}"
        );
        let e: serde_json::Value = serde_json::from_slice(&body).expect("json error");
        assert!(e["error"].as_str().is_some_and(|s| !s.is_empty()), "{e}");
    }
    let (status, _, _) = http_get(sys.http_addr, "/healthz", "").await;
    assert_eq!(status, 200, "health stays open for probes");

    // Credentials the router refuses: a wrong password, none at all, plain TCP.
    let text = std::fs::read_to_string(&g.clients["drone-a"]).expect("file");
    let password = text
        .split("\"password\": \"")
        .nth(1)
        .and_then(|s| s.split('"').next())
        .expect("password")
        .to_owned();
    let mut attempts = vec![
        ("wrong-password", text.replace(&password, "0000")),
        (
            "no-user",
            text.replace("\"user\": \"drone-a\"", "\"user\": \"nobody\""),
        ),
    ];
    if mutual_tls {
        let without_certificate: String = text
            .lines()
            .filter(|l| {
                !l.contains("connect_certificate_base64")
                    && !l.contains("connect_private_key_base64")
            })
            .map(|l| format!("{l}\n"))
            .collect();
        attempts.push(("no-certificate", without_certificate));
    }
    for (name, edited) in attempts {
        let file = dir.join(format!("{name}.json5"));
        std::fs::write(&file, edited).expect("write");
        let mut c = ZenohConfig::client_from(None, Some(file));
        c.connect = vec![endpoint.clone()];
        let file_cfg = c.to_zenoh().expect("config");
        let mut cfg = file_cfg;
        cfg.insert_json5("connect/timeout_ms", "3000")
            .expect("timeout");
        let r = within(name, zenoh::open(cfg)).await;
        assert!(r.is_err(), "{name}: the router accepted the session");
    }
    let r = within(
        "plain tcp",
        zenoh::open({
            let mut c = ZenohConfig::client(&endpoint.replace("tls/", "tcp/"))
                .to_zenoh()
                .expect("config");
            c.insert_json5("connect/timeout_ms", "3000")
                .expect("timeout");
            c
        }),
    )
    .await;
    assert!(r.is_err(), "plain TCP reached the TLS router");

    for s in [
        a.session,
        b.session,
        viewer,
        sniffer,
        tap,
        intruder_session,
        worker,
    ] {
        within("close", s.close()).await.expect("close");
    }
    within("stop", sys.stop()).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_passwords_and_the_generated_policy() {
    secured_system_maps_its_fleet_and_refuses_everyone_else(false).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mutual_tls_with_client_certificates() {
    secured_system_maps_its_fleet_and_refuses_everyone_else(true).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn regenerating_keeps_the_authority_and_every_secret() {
    let dir = temp_dir("secure-regenerate").join("secrets");
    let port = terrainmesh_runtime::free_loopback_port().expect("port");
    let endpoint = format!("tls/127.0.0.1:{port}");
    let mut f = fleet(&endpoint, true);
    let first = generate(&f, &dir).expect("generate");
    let handed_out = dir
        .parent()
        .expect("parent")
        .join("drone-a-as-handed-out.json5");
    std::fs::copy(&first.clients["drone-a"], &handed_out).expect("copy");
    assert_eq!(
        first.new_credentials.len(),
        3 + 2 + 2,
        "{:?}",
        first.new_credentials
    );
    let read = |name: &str| std::fs::read_to_string(dir.join(name)).expect(name);
    let (ca, users, tokens) = (read("ca.pem"), read("users.txt"), read("http-tokens.txt"));
    #[cfg(unix)]
    for secret in [
        "ca-key.pem",
        "users.txt",
        "http-tokens.txt",
        "router.json5",
        "drone-a.json5",
    ] {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(dir.join(secret))
            .expect("meta")
            .permissions()
            .mode();
        assert_eq!(mode & 0o077, 0, "{secret} is readable by others: {mode:o}");
    }
    f.drones.push(terrainmesh::deploy::DroneEntry {
        id: "drone-c".into(),
        maps: vec![],
    });
    f.drones.retain(|d| d.id != "drone-b");
    let second = generate(&f, &dir).expect("regenerate");
    assert_eq!(second.new_credentials, vec!["drone-c".to_owned()]);
    assert_eq!(read("ca.pem"), ca, "the authority changed");
    assert_eq!(read("http-tokens.txt"), tokens);
    let kept: Vec<&str> = users.lines().collect();
    let now = read("users.txt");
    assert!(
        kept.iter()
            .filter(|l| !l.starts_with("drone-b:"))
            .all(|l| now.lines().any(|n| n == *l)),
        "a password changed"
    );
    assert!(now.lines().any(|l| l.starts_with("drone-c:")));
    // The re-issued router certificate chains to the kept authority.
    let router = within(
        "router",
        ZenohConfig::router_from(None, Some(second.router.clone())).open(),
    )
    .await
    .expect("router");
    let drone = within("drone-c", open(&second, "drone-c"))
        .await
        .expect("the new drone connects through the re-issued router certificate");
    within("close", drone.close()).await.expect("close");
    // The file drone-a got before the fleet changed still works; drone-b is gone.
    let old = within(
        "old file",
        ZenohConfig::client_from(None, Some(handed_out)).open(),
    )
    .await
    .expect("a file handed out before regenerating still connects");
    within("close", old.close()).await.expect("close");
    assert!(!second.clients.contains_key("drone-b"));
    assert!(
        !dir.join("drone-b.json5").exists(),
        "drone-b's file is left"
    );
    assert!(!read("users.txt").contains("drone-b:"));
    within("close", router.close()).await.expect("close");
}

/// A `terrainmesh` process, killed when dropped (a failing test leaves nothing running).
struct Running(std::process::Child);

impl Drop for Running {
    fn drop(&mut self) {
        if let Err(e) = self.0.kill() {
            eprintln!("killing terrainmesh run: {e}");
        }
        if let Err(e) = self.0.wait() {
            eprintln!("waiting for terrainmesh run: {e}");
        }
    }
}

/// `terrainmesh ARGS` as a separate process: (success, stdout, stderr).
async fn cli(args: Vec<String>) -> (bool, String, String) {
    let out = within(
        &format!("terrainmesh {}", args.join(" ")),
        tokio::task::spawn_blocking(move || {
            std::process::Command::new(env!("CARGO_BIN_EXE_terrainmesh"))
                .args(&args)
                .output()
                .expect("run terrainmesh")
        }),
    )
    .await
    .expect("join");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// The README's recipe with the real binary, each step a separate process: `deploy acl`
/// on `deploy/fleet.toml` as shipped (its files name the password dictionary at
/// `installed_at`, /etc/terrainmesh/secrets, and the router as `tls/router:7447`, the
/// containers' names), then `run --secure DIR` from where the folder is. A drone's file
/// alone says its router's name does not resolve here and what to pass; with `--connect`
/// it delivers; a drone outside its maps hears that access control refused it, and stops.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_readme_security_recipe_runs_from_where_the_folder_is() {
    let dir = temp_dir("secure-recipe");
    let secrets = dir.join("secrets");
    let s = |p: &std::path::Path| p.to_str().expect("utf-8 path").to_owned();
    let fleet = concat!(env!("CARGO_MANIFEST_DIR"), "/deploy/fleet.toml");
    let (ok, out, err) = cli(["deploy", "acl", "--fleet", fleet, "--out", &s(&secrets)]
        .map(String::from)
        .to_vec())
    .await;
    assert!(ok, "deploy acl: {out}{err}");
    let router = std::fs::read_to_string(secrets.join("router.json5")).expect("router.json5");
    assert!(
        router.contains("/etc/terrainmesh/secrets/users.txt"),
        "the fleet's installed_at is what the file names: {router}"
    );
    let (ok, out, err) = cli([
        "dataset",
        "render",
        "--scene",
        "procedural",
        "--scene-size-m",
        "120",
        "--cell-m",
        "0.5",
        "--seed",
        "5",
        "--out",
        &s(&dir.join("seq")),
        "--frames",
        "2",
        "--points",
        "200",
    ]
    .map(String::from)
    .to_vec())
    .await;
    assert!(ok, "render: {out}{err}");

    let port = terrainmesh_runtime::free_loopback_port().expect("port");
    let endpoint = format!("tls/127.0.0.1:{port}");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_terrainmesh"))
        .args([
            "run",
            "--secure",
            &s(&secrets),
            "--listen",
            &endpoint,
            "--http",
            "127.0.0.1:0",
            "--workers",
            "1",
            "--method",
            "init",
            "--segmenter",
            "none",
        ])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("start terrainmesh run");
    let stdout = child.stdout.take().expect("stdout");
    let stderr = child.stderr.take().expect("stderr");
    let running = Running(child);
    // The first stdout line says it runs; the log (stderr) is kept for the failure message.
    let log = std::thread::spawn(move || std::io::read_to_string(stderr).unwrap_or_default());
    let first = within(
        "terrainmesh run starts",
        tokio::task::spawn_blocking(move || {
            use std::io::BufRead;
            let mut line = String::new();
            std::io::BufReader::new(stdout)
                .read_line(&mut line)
                .map(|_| line)
        }),
    )
    .await
    .expect("join")
    .expect("read stdout");
    if !first.starts_with("terrainmesh running") {
        drop(running);
        panic!(
            "run --secure did not start: {first}\n{}",
            log.join().unwrap_or_default()
        );
    }

    let replay = |drone: &str, map: &str, connect: Option<&str>| {
        let mut args = vec![
            "replay".to_owned(),
            s(&dir.join("seq")),
            "--map".into(),
            map.into(),
            "--drone".into(),
            drone.into(),
            "--rate".into(),
            "0".into(),
            "--points".into(),
            "200".into(),
            "--zenoh-config".into(),
            s(&secrets.join(format!("{drone}.json5"))),
        ];
        if let Some(c) = connect {
            args.extend(["--connect".to_owned(), c.to_owned()]);
        }
        cli(args)
    };
    // The drone's file as written: `router` is a container's name.
    let (ok, out, err) = replay("drone-1", "deploy", None).await;
    assert!(!ok, "{out}{err}");
    assert!(
        err.contains("tls/router:7447") && err.contains("--connect tls/127.0.0.1:7447"),
        "names the endpoint and the fix: {err}"
    );
    // As the README says from the host: delivered.
    let (ok, out, err) = replay("drone-1", "deploy", Some(&endpoint)).await;
    assert!(ok, "{out}{err}");
    assert!(
        out.contains("2 keyframes accepted, 0 rejected, 0 not delivered"),
        "{out}"
    );
    // drone-2 may only map `deploy`: refused, said so, and the replay stops.
    let (ok, out, err) = replay("drone-2", "elsewhere", Some(&endpoint)).await;
    assert!(!ok, "{out}{err}");
    assert!(
        err.contains("refused by access control") && err.contains("`elsewhere`"),
        "{out}{err}"
    );
    assert!(!err.contains("no ingest reachable"), "{err}");
    drop(running);
    let _removed = std::fs::remove_dir_all(&dir);
}
