//! Delivery promises, in one process (router, ingest, workers, merger, each with its own
//! zenoh session over TCP loopback, free ports, multicast scouting off): ETags after a
//! state loss, a rebooted drone, a reused drone_seq with new content, OVERLOADED with the
//! replay client retrying to completion, two worker deaths on one keyframe, many drones
//! with concurrent downloads.

mod common;

use common::{etag_of, http_get, session, wait_for_map, wait_for_workers, within};
use std::collections::BTreeSet;
use std::time::Duration;
use terrainmesh::drone::{Delivery, Drone, RetryPolicy, keyframe_from_frame};
use terrainmesh::system::{System, SystemConfig};
use terrainmesh_dataset::flight::FlightPlan;
use terrainmesh_dataset::generate::{RenderSettings, flight_poses, render_frame};
use terrainmesh_dataset::procedural::{SceneParams, procedural_scene};
use terrainmesh_dataset::sparse::NoiseModel;
use terrainmesh_geometry::Intrinsics;
use terrainmesh_geometry::keyframe::Keyframe;
use terrainmesh_geometry::reconstruct::Method;
use terrainmesh_proto::ErrorCode;

/// `drones` drones over one small procedural scene, `per_drone` keyframes each.
fn keyframes(drones: usize, per_drone: usize, map: &str) -> Vec<Keyframe> {
    let hf = procedural_scene(&SceneParams {
        size_m: 200.0,
        cell_m: 0.5,
        seed: 8,
    });
    let k = Intrinsics::sensat_urban();
    let mut out = Vec::new();
    for d in 0..drones {
        let s = RenderSettings {
            intrinsics: k,
            plan: FlightPlan {
                frames: per_drone,
                heading_deg: (d * 45) as f64,
                seed: d as u64,
                ..Default::default()
            },
            counts: vec![300],
            noise: NoiseModel::Slam,
            noise_scale: 1.0,
            seed: d as u64,
        };
        for (i, pose) in flight_poses(&hf, &s).iter().enumerate() {
            let f = render_frame(&hf, &s, pose, i);
            out.push(keyframe_from_frame(&f, k, i as u64, map, &format!("drone-{d}")).expect("kf"));
        }
    }
    out
}

fn init_system(workers: usize) -> SystemConfig {
    SystemConfig {
        workers,
        method: Method::Init { grid_n: 32 },
        refine: terrainmesh_reconstruct::RefineMode::Off,
        guard: None,
        ..Default::default()
    }
}

async fn start(config: SystemConfig) -> System {
    within("start", System::start(config))
        .await
        .expect("system")
}

fn frame_ids(frames: &serde_json::Value) -> Vec<(String, u64, u64)> {
    frames
        .as_array()
        .expect("frames")
        .iter()
        .map(|f| {
            (
                f["drone_id"].as_str().unwrap_or("").to_string(),
                f["drone_seq"].as_u64().unwrap_or(u64::MAX),
                f["map_seq"].as_u64().expect("map_seq"),
            )
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_etag_never_matches_after_the_state_was_lost() {
    let kfs = keyframes(1, 2, "etag");
    let mut etags = Vec::new();
    for _run in 0..2 {
        let sys = start(init_system(1)).await;
        wait_for_workers(&sys, 1).await;
        let s = session(&sys).await;
        let d = Drone::new(s.clone(), "etag", "drone-0");
        for kf in &kfs {
            within("send", d.send(kf))
                .await
                .expect("send")
                .expect("accepted");
        }
        wait_for_map(sys.http_addr, "etag", 2).await;
        let (status, head, _) = http_get(sys.http_addr, "/maps/etag/mesh.glb", "").await;
        assert_eq!(status, 200);
        let etag = etag_of(&head);
        if let Some(old) = etags.last() {
            // Same map id, same version, other incarnation: the old ETag must not match.
            let (status, _, _) = http_get(
                sys.http_addr,
                "/maps/etag/mesh.glb",
                &format!("If-None-Match: {old}\r\n"),
            )
            .await;
            assert_eq!(status, 200, "an old incarnation's ETag got 304");
        }
        let (status, _, _) = http_get(
            sys.http_addr,
            "/maps/etag/mesh.glb",
            &format!("If-None-Match: {etag}\r\n"),
        )
        .await;
        assert_eq!(status, 304);
        etags.push(etag);
        s.close().await.ok();
        within("stop", sys.stop()).await;
    }
    assert_ne!(etags[0], etags[1], "{etags:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_map_too_large_for_one_glb_gets_413_naming_the_tiles_not_404() {
    let kfs = keyframes(1, 2, "big");
    // A limit between one and two keyframes' GLB (1024 vertices, ~1922 faces each: about
    // 60 KB with normals, colours and class ids).
    let mut config = init_system(1);
    config.glb_limit_bytes = 90_000;
    let sys = start(config).await;
    wait_for_workers(&sys, 1).await;
    let s = session(&sys).await;
    let d = Drone::new(s.clone(), "big", "drone-0");
    within("send", d.send(&kfs[0]))
        .await
        .expect("send")
        .expect("accepted");
    wait_for_map(sys.http_addr, "big", 1).await;
    let (status, _, _) = http_get(sys.http_addr, "/maps/big/mesh.glb", "").await;
    assert_eq!(status, 200, "one keyframe fits");
    within("send", d.send(&kfs[1]))
        .await
        .expect("send")
        .expect("accepted");
    wait_for_map(sys.http_addr, "big", 2).await;
    let (status, _, body) = http_get(sys.http_addr, "/maps/big/mesh.glb", "").await;
    let body = String::from_utf8_lossy(&body);
    assert_eq!(status, 413, "{body}");
    assert!(body.contains("/maps/big/tileset.json"), "{body}");
    s.close().await.ok();
    within("stop", sys.stop()).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rebooted_drone_loses_nothing_and_a_reused_drone_seq_with_new_content_is_refused() {
    let kfs = keyframes(1, 6, "boot");
    let sys = start(init_system(1)).await;
    wait_for_workers(&sys, 1).await;
    let s = session(&sys).await;
    let d = Drone::new(s.clone(), "boot", "drone-0");
    let with_session = |k: &Keyframe, session: &str, seq: u64| {
        let mut k = k.clone();
        k.drone_session = session.into();
        k.id.drone_seq = seq;
        k
    };
    // Boot 1: drone_seq 0, 1, 2.
    for i in 0..3 {
        let r = within("send", d.send(&with_session(&kfs[i], "boot-1", i as u64)))
            .await
            .expect("send");
        assert_eq!(r.expect("accepted"), i as u64);
    }
    // A retry (same ids, same bytes) keeps its number.
    let again = within("send", d.send(&with_session(&kfs[1], "boot-1", 1)))
        .await
        .expect("send");
    assert_eq!(again.expect("retry"), 1);
    // The same ids with other content (the pose moved 500 m) are refused, with a reason.
    let mut moved = with_session(&kfs[1], "boot-1", 1);
    moved.world_from_camera.translation_m.x += 500.0;
    let refused = within("send", d.send(&moved)).await.expect("send");
    let e = refused.expect_err("other content under used ids");
    assert_eq!(e.code, ErrorCode::Duplicate);
    assert!(e.reason.contains("other content"), "{}", e.reason);
    // Boot 2: the counter restarts at 0 with a new session; nothing is dropped.
    for i in 0..3 {
        let r = within(
            "send",
            d.send(&with_session(&kfs[3 + i], "boot-2", i as u64)),
        )
        .await
        .expect("send");
        assert_eq!(r.expect("accepted"), 3 + i as u64);
    }
    wait_for_map(sys.http_addr, "boot", 6).await;
    let (_, _, body) = http_get(sys.http_addr, "/maps/boot/frames", "").await;
    let frames: serde_json::Value = serde_json::from_slice(&body).expect("json");
    let ids = frame_ids(&frames);
    assert_eq!(ids.len(), 6);
    let seqs: Vec<u64> = ids.iter().map(|x| x.1).collect();
    assert_eq!(
        seqs,
        vec![0, 1, 2, 0, 1, 2],
        "both boots' keyframes are in the map"
    );
    s.close().await.ok();
    within("stop", sys.stop()).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn overloaded_keyframes_are_retried_by_the_replay_client_until_delivered() {
    let dir = common::temp_dir("overload");
    let seq = dir.join("seq");
    let seq_s = seq.to_str().expect("path").to_string();
    within(
        "render",
        tokio::task::spawn_blocking(move || {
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
                "8",
                "--points",
                "300",
                "--noise",
                "slam",
            ])
        }),
    )
    .await
    .expect("render");
    // No workers, and room for only two keyframes in the queue.
    let mut config = init_system(0);
    config.ingest.limits.queue_capacity = 2;
    let sys = start(config).await;
    let (endpoint, seq_s) = (
        sys.router_endpoint.clone(),
        seq.to_str().expect("path").to_string(),
    );
    let replay = tokio::task::spawn_blocking(move || {
        common::terrainmesh(&[
            "replay",
            &seq_s,
            "--map",
            "busy",
            "--drone",
            "d1",
            "--rate",
            "0",
            "--points",
            "300",
            "--connect",
            &endpoint,
        ])
    });
    // Wait until ingest has refused some, then bring a worker up.
    within("overloaded", async {
        while !sys
            .metrics
            .render()
            .contains("terrainmesh_keyframes_rejected_total{reason=\"overloaded\"}")
        {
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    })
    .await;
    let ws = session(&sys).await;
    let (trigger, shutdown) = terrainmesh_runtime::shutdown_pair();
    let worker = tokio::spawn(terrainmesh_reconstruct::run(
        terrainmesh_reconstruct::ReconstructConfig {
            worker_id: Some("late-worker".into()),
            method: Method::Init { grid_n: 32 },
            refine: terrainmesh_reconstruct::RefineMode::Off,
            guard: None,
            ..Default::default()
        },
        ws.clone(),
        shutdown,
    ));
    let out = within("replay", replay).await.expect("replay");
    assert!(
        out.contains("8 keyframes accepted, 0 rejected, 0 not delivered"),
        "{out}"
    );
    let m = wait_for_map(sys.http_addr, "busy", 8).await;
    assert_eq!(m["keyframes"].as_u64(), Some(8));
    trigger.trigger();
    within("worker", worker)
        .await
        .expect("worker task")
        .expect("worker");
    ws.close().await.ok();
    within("stop", sys.stop()).await;
    let _removed = std::fs::remove_dir_all(&dir);
}

/// A fake worker that takes one job and dies holding it: its queryable goes first (the
/// job's query fails at once), its liveliness token 50 ms later, as when a process dies.
async fn doomed_worker(
    sys: &System,
    id: &str,
) -> (
    zenoh::Session,
    impl std::future::Future<Output = ()> + use<>,
) {
    let fake = session(sys).await;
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
    (fake, async move {
        drop(q);
        tokio::time::sleep(Duration::from_millis(50)).await;
        drop(token);
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_worker_deaths_on_one_keyframe_spend_none_of_its_attempts() {
    let kfs = keyframes(1, 1, "deaths");
    // One attempt only: if a death cost an attempt, the keyframe would be given up.
    let mut config = init_system(1);
    config.ingest.limits.max_attempts = 1;
    let sys = start(config).await;
    wait_for_workers(&sys, 1).await;
    // Both fake ids sort before `worker-0`, so they get the job first, one after the other.
    let (fake1, kill1) = doomed_worker(&sys, "a-doomed-1").await;
    let (fake2, kill2) = doomed_worker(&sys, "a-doomed-2").await;
    wait_for_workers(&sys, 3).await;
    let s = session(&sys).await;
    let d = Drone::new(s.clone(), "deaths", "drone-0");
    within("send", d.send(&kfs[0]))
        .await
        .expect("send")
        .expect("accepted");
    let in_flight = |n: i64| {
        let m = sys.metrics.render();
        m.contains(&format!("terrainmesh_dispatch_in_flight {n}"))
    };
    within("first fake holds it", async {
        while !in_flight(1) {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    })
    .await;
    kill1.await;
    within("close 1", fake1.close()).await.ok();
    within("second fake holds it", async {
        while !sys
            .metrics
            .render()
            .contains("terrainmesh_dispatch_retries_total 1")
            || !in_flight(1)
        {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    })
    .await;
    kill2.await;
    within("close 2", fake2.close()).await.ok();
    let m = wait_for_map(sys.http_addr, "deaths", 1).await;
    assert_eq!(
        m["keyframes"].as_u64(),
        Some(1),
        "reconstructed, not given up: {m}"
    );
    assert_eq!(m["failed"].as_u64(), Some(0));
    let (_, _, body) = http_get(sys.http_addr, "/maps/deaths/frames", "").await;
    let frames: serde_json::Value = serde_json::from_slice(&body).expect("json");
    assert_eq!(frames[0]["worker_id"], "worker-0");
    s.close().await.ok();
    within("stop", sys.stop()).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn eight_drones_and_fifty_downloads_end_with_every_keyframe_exactly_once() {
    let kfs = keyframes(8, 8, "fleet");
    let sys = start(init_system(2)).await;
    wait_for_workers(&sys, 2).await;
    let mut tasks = Vec::new();
    for d in 0..8 {
        let mine: Vec<Keyframe> = kfs
            .iter()
            .filter(|k| k.id.drone_id == format!("drone-{d}"))
            .cloned()
            .collect();
        let s = session(&sys).await;
        tasks.push(tokio::spawn(async move {
            let drone = Drone::new(s.clone(), "fleet", &format!("drone-{d}"));
            let mut acks = Vec::new();
            for kf in mine {
                match drone.send_with_retry(&kf, &RetryPolicy::default()).await {
                    Delivery::Accepted { map_seq, .. } => {
                        acks.push((kf.id.drone_id.clone(), kf.id.drone_seq, map_seq))
                    }
                    other => panic!("{other:?}"),
                }
            }
            s.close().await.ok();
            acks
        }));
    }
    // 50 GLB downloads while the drones fly.
    let http = sys.http_addr;
    let downloads = tokio::spawn(async move {
        let mut ok = 0;
        let mut running = Vec::new();
        for _ in 0..50 {
            running.push(tokio::spawn(async move {
                http_get(http, "/maps/fleet/mesh.glb", "").await.0
            }));
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        for r in running {
            let status = r.await.expect("download");
            assert!(status == 200 || status == 404, "download status {status}");
            ok += (status == 200) as usize;
        }
        ok
    });
    let mut acks = BTreeSet::new();
    for t in tasks {
        acks.extend(within("drone", t).await.expect("drone task"));
    }
    let glbs = within("downloads", downloads).await.expect("downloads");
    assert_eq!(acks.len(), 64);
    wait_for_map(sys.http_addr, "fleet", 64).await;
    let (_, _, body) = http_get(sys.http_addr, "/maps/fleet/frames", "").await;
    let frames: serde_json::Value = serde_json::from_slice(&body).expect("json");
    let got: BTreeSet<(String, u64, u64)> = frame_ids(&frames).into_iter().collect();
    assert_eq!(
        got, acks,
        "every acknowledged keyframe exactly once at its map_seq"
    );
    println!("{glbs} of 50 downloads got a map while it grew");
    within("stop", sys.stop()).await;
}
