//! Deleting a map (`DELETE /maps/{map}`), the whole system in this process with a state
//! folder and bearer tokens: only an admin token may; the map is gone from the API at once,
//! ingest forgets its keyframes and refuses new ones (`MAP_DELETED`), a late mesh result
//! does not bring it back, and after a restart of every service from the same folder it is
//! still gone while the other map is intact. A map is `live` while keyframes arrive and
//! `idle` after a restart until the next one; a finished map (asked, or idle for the
//! finish time) refuses new keyframes, also after a restart, until it is reopened.

mod common;

use common::{http_get, http_request, within};
use std::time::Duration;
use terrainmesh::drone::Drone;
use terrainmesh::system::{System, SystemConfig};
use terrainmesh_dataset::procedural::{SceneParams, procedural_scene};
use terrainmesh_geometry::keyframe::Keyframe;
use terrainmesh_geometry::reconstruct::Method;
use terrainmesh_proto::{ErrorCode, keys};

const ADMIN: &str = "admin-token-0123456789abcdef0123";
const READER: &str = "reader-token-0123456789abcdef012";

fn config(state: &std::path::Path) -> SystemConfig {
    SystemConfig {
        workers: 1,
        method: Method::Init { grid_n: 32 },
        refine: terrainmesh_reconstruct::RefineMode::Off,
        segment: terrainmesh_reconstruct::SegmentMode::Off,
        guard: None,
        state_dir: Some(state.to_path_buf()),
        http_tokens: Some(
            terrainmesh_merger::auth::HttpTokens::parse(&format!(
                "ops {ADMIN} * admin\nground-1 {READER} *\n"
            ))
            .expect("tokens"),
        ),
        ..Default::default()
    }
}

fn bearer(token: &str) -> String {
    format!("Authorization: Bearer {token}\r\n")
}

fn keyframes(map: &str, n: usize, first_seq: u64) -> Vec<Keyframe> {
    let hf = procedural_scene(&SceneParams {
        size_m: 200.0,
        cell_m: 0.5,
        seed: 5,
    });
    common::two_drone_keyframes(&hf, n, 300, 2, map)
        .into_iter()
        .filter(|k| k.id.drone_id == "drone-a")
        .take(n)
        .enumerate()
        .map(|(i, mut k)| {
            k.id.map_id = map.to_owned();
            k.id.drone_seq = first_seq + i as u64;
            k
        })
        .collect()
}

async fn send(sys: &System, k: &Keyframe) -> Result<u64, terrainmesh_proto::codec::WireError> {
    let session = common::session(sys).await;
    let drone = Drone::new(session.clone(), &k.id.map_id, &k.id.drone_id);
    let r = within("send", drone.send(k)).await.expect("a reply");
    within("close", session.close()).await.expect("close");
    r
}

async fn json(sys: &System, path: &str) -> (u16, serde_json::Value) {
    let (status, _, body) = http_get(sys.http_addr, path, &bearer(ADMIN)).await;
    (
        status,
        serde_json::from_slice(&body).unwrap_or(serde_json::Value::Null),
    )
}

/// `GET /maps/{map}` is 404 saying the map was deleted.
async fn assert_deleted(sys: &System, map: &str) {
    let (status, gone) = json(sys, &format!("/maps/{map}")).await;
    assert_eq!(status, 404);
    assert!(
        gone["error"]
            .as_str()
            .is_some_and(|e| e.contains("deleted")),
        "{gone}"
    );
}

async fn listed(sys: &System) -> Vec<String> {
    let (status, maps) = json(sys, "/maps").await;
    assert_eq!(status, 200);
    maps.as_array()
        .expect("a list")
        .iter()
        .filter_map(|m| m["id"].as_str().map(str::to_owned))
        .collect()
}

fn metric(sys: &System, line_start: &str) -> Option<f64> {
    sys.metrics
        .render()
        .lines()
        .find(|l| l.starts_with(line_start))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_deleted_map_is_gone_for_good_and_its_keyframes_are_refused() {
    let dir = common::temp_dir("map-management");
    let sys = within("start", System::start(config(&dir)))
        .await
        .expect("system");
    common::wait_for_workers(&sys, 1).await;
    for k in keyframes("trash", 3, 0)
        .iter()
        .chain(&keyframes("keep", 2, 0))
    {
        send(&sys, k).await.expect("accepted");
    }
    common::wait_for_map_as(sys.http_addr, "trash", 3, &bearer(ADMIN)).await;
    common::wait_for_map_as(sys.http_addr, "keep", 2, &bearer(ADMIN)).await;
    // Keyframes arrive: the maps are live.
    let (_, keep) = json(&sys, "/maps/keep").await;
    assert_eq!(keep["state"], "live", "{keep}");
    assert!(
        keep["last_keyframe_age_s"]
            .as_f64()
            .is_some_and(|a| a < 120.0),
        "{keep}"
    );

    // Only an admin token deletes; without a token: 401.
    let (status, _, body) =
        http_request(sys.http_addr, "DELETE", "/maps/trash", &bearer(READER)).await;
    assert_eq!(status, 403, "{}", String::from_utf8_lossy(&body));
    assert!(String::from_utf8_lossy(&body).contains("admin"));
    let (status, _, _) = http_request(sys.http_addr, "DELETE", "/maps/trash", "").await;
    assert_eq!(status, 401);
    assert_eq!(listed(&sys).await, vec!["keep", "trash"]);

    // A viewer following the map (its first event read): the stream says `deleted` and ends.
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut following = within("connect", tokio::net::TcpStream::connect(sys.http_addr))
        .await
        .expect("connect");
    let request = format!(
        "GET /maps/trash/events HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n{}\r\n",
        bearer(ADMIN)
    );
    within("write", following.write_all(request.as_bytes()))
        .await
        .expect("write");
    let mut stream = Vec::new();
    within("the first event", async {
        let mut chunk = [0u8; 4096];
        while !String::from_utf8_lossy(&stream).contains("event: map") {
            let n = following.read(&mut chunk).await.expect("read");
            assert!(n > 0, "{}", String::from_utf8_lossy(&stream));
            stream.extend_from_slice(&chunk[..n]);
        }
    })
    .await;
    let (status, _, body) =
        http_request(sys.http_addr, "DELETE", "/maps/trash", &bearer(ADMIN)).await;
    assert_eq!(status, 200, "{}", String::from_utf8_lossy(&body));
    within("the event stream ends", following.read_to_end(&mut stream))
        .await
        .expect("read");
    let stream = String::from_utf8_lossy(&stream);
    assert!(stream.contains("event: deleted"), "{stream}");
    let answer: serde_json::Value = serde_json::from_slice(&body).expect("json");
    assert_eq!(answer["deleted"], "trash");
    assert_eq!(answer["keyframes"], 3);
    assert_deleted(&sys, "trash").await;
    assert_eq!(listed(&sys).await, vec!["keep"]);
    let (status, _, body) =
        http_request(sys.http_addr, "DELETE", "/maps/trash", &bearer(ADMIN)).await;
    assert_eq!(status, 404, "{}", String::from_utf8_lossy(&body));
    let (status, _, _) = http_request(sys.http_addr, "DELETE", "/maps/never", &bearer(ADMIN)).await;
    assert_eq!(status, 404);

    // Ingest hears it (within a heartbeat) and refuses the map's keyframes for good.
    let late = keyframes("trash", 1, 10).remove(0);
    let refusal = within("ingest refuses the deleted map", async {
        loop {
            match send(&sys, &late).await {
                Err(e) if e.code == ErrorCode::MapDeleted => return e,
                Ok(_) | Err(_) => tokio::time::sleep(Duration::from_millis(200)).await,
            }
        }
    })
    .await;
    assert!(refusal.reason.contains("trash"), "{}", refusal.reason);
    // A mesh result of the deleted map arriving late (a worker that held it) is ignored.
    let ignored_before =
        metric(&sys, "terrainmesh_merge_ignored_total{reason=\"deleted\"}").unwrap_or(0.0);
    let session = common::session(&sys).await;
    {
        use terrainmesh_proto::codec::{self, MeshResult};
        let seed = terrainmesh::fuzz::seed_mesh_results().remove(0);
        let Ok(MeshResult::Mesh(mut local)) = codec::decode_mesh_result(&seed) else {
            panic!("the first seed is a LocalMesh");
        };
        local.id.map_id = "trash".into();
        local.map_seq = 3;
        within(
            "put",
            session.put(
                keys::mesh("trash", 3),
                codec::encode_mesh_result(&MeshResult::Mesh(local)),
            ),
        )
        .await
        .expect("put");
    }
    within("the late result is ignored", async {
        while metric(&sys, "terrainmesh_merge_ignored_total{reason=\"deleted\"}").unwrap_or(0.0)
            <= ignored_before
        {
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    })
    .await;
    within("close", session.close()).await.expect("close");
    assert_eq!(listed(&sys).await, vec!["keep"]);
    within("stop", sys.stop()).await;

    // Every service restarts from the folder: still gone, and still refused.
    let sys = within("restart", System::start(config(&dir)))
        .await
        .expect("system");
    common::wait_for_workers(&sys, 1).await;
    assert_deleted(&sys, "trash").await;
    assert_eq!(listed(&sys).await, vec!["keep"]);
    let (_, keep) = json(&sys, "/maps/keep").await;
    assert_eq!(keep["keyframes"], 2, "{keep}");
    // Nothing arrived since the restart: idle, and no age to tell.
    assert_eq!(keep["state"], "idle", "{keep}");
    assert!(keep["last_keyframe_age_s"].is_null(), "{keep}");
    let e = send(&sys, &late).await.expect_err("refused");
    assert_eq!(e.code, ErrorCode::MapDeleted, "{}", e.reason);
    // Ingest holds nothing of it: a kept keyframe of the deleted map would be dispatched,
    // ignored by the merger and never acknowledged, so this would never reach 0.
    within("ingest retains nothing", async {
        while metric(&sys, "terrainmesh_retained_keyframes ") != Some(0.0) {
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    })
    .await;
    // The other map takes keyframes as before.
    for k in keyframes("keep", 3, 0).iter().skip(2) {
        send(&sys, k).await.expect("accepted");
    }
    common::wait_for_map_as(sys.http_addr, "keep", 3, &bearer(ADMIN)).await;
    let (_, keep) = json(&sys, "/maps/keep").await;
    assert_eq!(keep["state"], "live", "{keep}");

    // Finished: only by an admin; new keyframes are refused, a retry of an accepted one
    // still gets its map_seq; it stays finished through a restart; reopened, it takes
    // keyframes again.
    let (status, _, _) =
        http_request(sys.http_addr, "POST", "/maps/keep/finish", &bearer(READER)).await;
    assert_eq!(status, 403);
    let (status, _, body) =
        http_request(sys.http_addr, "POST", "/maps/keep/finish", &bearer(ADMIN)).await;
    assert_eq!(status, 200, "{}", String::from_utf8_lossy(&body));
    let (_, keep) = json(&sys, "/maps/keep").await;
    assert_eq!(keep["state"], "finished", "{keep}");
    assert!(keep["finished_at_unix_s"].as_u64().is_some(), "{keep}");
    let next = keyframes("keep", 4, 0).remove(3);
    let mut extra = refused_with(&sys, &next, ErrorCode::MapFinished, 100).await;
    let again = keyframes("keep", 3, 0).remove(2);
    assert_eq!(send(&sys, &again).await.map_err(|e| e.reason), Ok(2));
    within("stop", sys.stop()).await;
    let sys = within("restart", System::start(config(&dir)))
        .await
        .expect("system");
    common::wait_for_workers(&sys, 1).await;
    let (_, keep) = json(&sys, "/maps/keep").await;
    assert_eq!(keep["state"], "finished", "{keep}");
    extra += refused_with(&sys, &next, ErrorCode::MapFinished, 200).await;
    let (status, _, body) =
        http_request(sys.http_addr, "POST", "/maps/keep/reopen", &bearer(ADMIN)).await;
    assert_eq!(status, 200, "{}", String::from_utf8_lossy(&body));
    within("ingest takes the reopened map", async {
        while send(&sys, &next).await.is_err() {
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    })
    .await;
    // Keyframes taken before ingest heard of the finish (if any) are in the map too.
    common::wait_for_map_as(sys.http_addr, "keep", 4 + extra, &bearer(ADMIN)).await;
    let (_, keep) = json(&sys, "/maps/keep").await;
    assert_eq!(keep["state"], "live", "{keep}");
    within("stop", sys.stop()).await;
    let _removed = std::fs::remove_dir_all(&dir);
}

/// Ingest refuses `k` with `code`, at once or once the merger's update reaches it; each
/// attempt is a new keyframe (`drone_seq` from `first_seq` on: a retry of an accepted one
/// would get its map_seq back). Returns how many were accepted before the refusal.
async fn refused_with(sys: &System, k: &Keyframe, code: ErrorCode, first_seq: u64) -> u64 {
    within("ingest refuses it", async {
        for accepted in 0.. {
            let mut attempt = k.clone();
            attempt.id.drone_seq = first_seq + accepted;
            match send(sys, &attempt).await {
                Err(e) if e.code == code => return accepted,
                Ok(_) => {}
                Err(e) => panic!("refused otherwise: {e:?}"),
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
        unreachable!("the loop returns")
    })
    .await
}

/// With `--map-finish-s`, a map that gets no keyframe for that long is finished.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_idle_map_is_finished_after_its_time() {
    let dir = common::temp_dir("map-finish");
    let sys = within(
        "start",
        System::start(SystemConfig {
            map_finish_after: Some(Duration::from_secs(2)),
            ..config(&dir)
        }),
    )
    .await
    .expect("system");
    common::wait_for_workers(&sys, 1).await;
    let kfs = keyframes("mission", 2, 0);
    send(&sys, &kfs[0]).await.expect("accepted");
    common::wait_for_map_as(sys.http_addr, "mission", 1, &bearer(ADMIN)).await;
    within("finished after 2 s without keyframes", async {
        while json(&sys, "/maps/mission").await.1["state"] != "finished" {
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    })
    .await;
    let extra = refused_with(&sys, &kfs[1], ErrorCode::MapFinished, 100).await;
    assert_eq!(
        extra, 0,
        "the finish reached ingest before the next keyframe"
    );
    within("stop", sys.stop()).await;
    let _removed = std::fs::remove_dir_all(&dir);
}
