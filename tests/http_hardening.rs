//! The merger's HTTP server as a hostile or careless client meets it: bearer tokens in a
//! header or the `access_token` query parameter (what the browser viewer sends), a token
//! limited to some maps, `/metrics` only to a token for every map, a client that never
//! finishes its request head, a head or URI too large, a body on a read-only API, more
//! connections than allowed. Every refusal is a JSON reason and a counted reason.

mod common;

use common::{http_get, within};
use std::time::Duration;
use terrainmesh::drone::Drone;
use terrainmesh::system::{System, SystemConfig};
use terrainmesh_dataset::procedural::{SceneParams, procedural_scene};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

const OPS: &str = "00112233445566778899aabbccddeeff";
const GROUND: &str = "ffeeddccbbaa99887766554433221100";

async fn raw(addr: std::net::SocketAddr, request: &[u8]) -> (Option<u16>, String) {
    let mut s = within("connect", tokio::net::TcpStream::connect(addr))
        .await
        .expect("connect");
    within("write", s.write_all(request)).await.expect("write");
    let mut out = Vec::new();
    // Read to the end: the server answers and closes, or closes without an answer.
    let _ = within("read", s.read_to_end(&mut out)).await; // a reset is also "closed"
    let text = String::from_utf8_lossy(&out).into_owned();
    let status = text
        .strip_prefix("HTTP/1.1 ")
        .and_then(|t| t.get(..3))
        .and_then(|c| c.parse().ok());
    (status, text)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tokens_limits_and_timeouts_of_the_map_server() {
    let tokens = terrainmesh_merger::auth::HttpTokens::parse(&format!(
        "ops {OPS} *\nground {GROUND} north\n"
    ))
    .expect("tokens");
    let sys = within(
        "start",
        System::start(SystemConfig {
            workers: 1,
            http_tokens: Some(tokens),
            http_limits: terrainmesh_runtime::http::HttpLimits {
                header_read_timeout: Duration::from_secs(2),
                max_connections: 6,
                ..Default::default()
            },
            merge: terrainmesh_geometry::merge::MergeKind::Stacking,
            cors_allow_origin: Some("https://viewer.example".into()),
            ..Default::default()
        }),
    )
    .await
    .expect("system");
    common::wait_for_workers(&sys, 1).await;
    let hf = procedural_scene(&SceneParams {
        size_m: 200.0,
        cell_m: 0.5,
        seed: 3,
    });
    let drone = Drone::new(common::session(&sys).await, "north", "drone-a");
    for k in common::two_drone_keyframes(&hf, 2, 300, 1, "north")
        .iter()
        .take(2)
    {
        let mut k = k.clone();
        k.id.drone_id = "drone-a".into();
        let d = within(
            "send",
            drone.send_with_retry(&k, &terrainmesh_drone::RetryPolicy::default()),
        )
        .await;
        assert!(
            matches!(d, terrainmesh_drone::Delivery::Accepted { .. }),
            "{d:?}"
        );
    }
    let addr = sys.http_addr;
    let auth = |t: &str| format!("Authorization: Bearer {t}\r\n");
    within("map", async {
        loop {
            let (s, _, body) = http_get(addr, "/maps/north", &auth(GROUND)).await;
            if s == 200 {
                let j: serde_json::Value = serde_json::from_slice(&body).expect("json");
                if j["next_seq"] == 2 && j["pending"] == 0 {
                    break;
                }
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    })
    .await;

    // The viewer's way: the token as a query parameter, also beside `?v=` on tiles.
    let (s, _, body) = http_get(
        addr,
        &format!("/maps/north/tileset.json?access_token={GROUND}"),
        "",
    )
    .await;
    assert_eq!(s, 200, "{}", String::from_utf8_lossy(&body));
    let tileset: serde_json::Value = serde_json::from_slice(&body).expect("tileset");
    let uri = tileset["root"]["content"]["uri"]
        .as_str()
        .or_else(|| tileset["root"]["children"][0]["content"]["uri"].as_str())
        .expect("a tile uri")
        .to_owned();
    let (s, _, body) = http_get(
        addr,
        &format!("/maps/north/{uri}&access_token={GROUND}"),
        "",
    )
    .await;
    assert_eq!(s, 200, "{uri}: {}", String::from_utf8_lossy(&body));
    assert_eq!(&body[..4], b"glTF");
    // /metrics: a token for every map only.
    let (s, _, _) = http_get(addr, "/metrics", &auth(GROUND)).await;
    assert_eq!(s, 403);
    let (s, _, body) = http_get(addr, "/metrics", &auth(OPS)).await;
    assert_eq!(s, 200);
    let metrics = String::from_utf8_lossy(&body).into_owned();
    assert!(
        metrics.contains("terrainmesh_http_refused_total{reason=\"forbidden_map\"} 1"),
        "{metrics}"
    );

    // A browser viewer elsewhere (CesiumJS) asks before sending the header: answered
    // without a token; the answer itself carries the origin.
    let (s, text) = raw(
        addr,
        b"OPTIONS /maps/north/tileset.json HTTP/1.1\r\nHost: x\r\nOrigin: https://viewer.example\r\n\
          Access-Control-Request-Method: GET\r\nAccess-Control-Request-Headers: authorization\r\n\
          Connection: close\r\n\r\n",
    )
    .await;
    assert_eq!(s, Some(204), "{text}");
    let lower = text.to_ascii_lowercase();
    assert!(
        lower.contains("access-control-allow-headers: authorization")
            && lower.contains("access-control-allow-origin: https://viewer.example"),
        "{text}"
    );
    let (_, head, _) = http_get(addr, "/maps", &auth(OPS)).await;
    assert!(
        head.to_ascii_lowercase()
            .contains("access-control-allow-origin: https://viewer.example"),
        "{head}"
    );

    // A request head too large (431), a URI too long (414), a body (413): JSON reasons.
    let big = format!(
        "GET /maps HTTP/1.1\r\nHost: x\r\n{}X-Big: {}\r\nConnection: close\r\n\r\n",
        auth(OPS),
        "a".repeat(64 * 1024)
    );
    let (s, text) = raw(addr, big.as_bytes()).await;
    assert_eq!(s, Some(431), "{text}");
    let long = format!(
        "GET /maps/north?{} HTTP/1.1\r\nHost: x\r\n{}Connection: close\r\n\r\n",
        "q".repeat(9000),
        auth(OPS)
    );
    let (s, text) = raw(addr, long.as_bytes()).await;
    assert_eq!(s, Some(414), "{text}");
    assert!(text.contains("\"error\""), "{text}");
    let body = format!(
        "GET /maps HTTP/1.1\r\nHost: x\r\n{}Content-Length: 5\r\nConnection: close\r\n\r\nhello",
        auth(OPS)
    );
    let (s, text) = raw(addr, body.as_bytes()).await;
    assert_eq!(s, Some(413), "{text}");
    assert!(text.contains("read-only"), "{text}");

    // A client that never finishes its head is disconnected (no answer), after the head
    // timeout and well before the test's own limit.
    let started = std::time::Instant::now();
    let (s, text) = raw(addr, b"GET /maps HTTP/1.1\r\nHost: x\r\n").await;
    assert!(s.is_none() || s == Some(408), "{text}");
    assert!(
        started.elapsed() >= Duration::from_millis(1500),
        "closed before the head timeout: {:?}",
        started.elapsed()
    );

    // Six connections that send nothing hold every slot: the seventh is closed unanswered.
    let mut idle = Vec::new();
    for _ in 0..6 {
        idle.push(
            within("connect", tokio::net::TcpStream::connect(addr))
                .await
                .expect("connect"),
        );
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    let request = format!(
        "GET /maps HTTP/1.1\r\nHost: x\r\n{}Connection: close\r\n\r\n",
        auth(OPS)
    );
    let (s, text) = raw(addr, request.as_bytes()).await;
    assert_eq!(s, None, "a seventh connection was served: {text}");
    drop(idle);
    // Once they are gone the server answers again.
    within("slots", async {
        loop {
            if raw(addr, request.as_bytes()).await.0 == Some(200) {
                break;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    })
    .await;
    let (_, _, body) = http_get(addr, "/metrics", &auth(OPS)).await;
    let metrics = String::from_utf8_lossy(&body).into_owned();
    for reason in ["too_large", "connections"] {
        assert!(
            metrics.contains(&format!(
                "terrainmesh_http_refused_total{{reason=\"{reason}\"}}"
            )),
            "{reason}: {metrics}"
        );
    }
    within("close", drone.session.close()).await.expect("close");
    within("stop", sys.stop()).await;
}
