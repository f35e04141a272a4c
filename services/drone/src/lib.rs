//! The drone side of terrainmesh: a small client that sends keyframes to ingest and reads
//! its verdict, with the retry policy every drone should use.
//!
//! The protocol (the README's "Plug in a drone"): a zenoh **query** (`get`) on
//! `terrainmesh/v1/keyframes/{map}/{drone}` whose payload is one protobuf `Keyframe`; ingest
//! answers every query it receives with exactly one reply, a `KeyframeReply` (a rejection is
//! a normal reply with an `ErrorCode`). No reply within the timeout means no ingest got the
//! query: the keyframe was not taken; the client then says why (no router, no ingest, or,
//! with ingest's liveliness token in sight, a refusal by the router's access control).
//! ACCEPTED means it is
//! journaled and queued for a worker; it will be in the map even if services crash. A retry
//! with the same ids and bytes is recognised as such and answered with the same `map_seq`,
//! so OVERLOADED, INTERNAL and timeouts are safe to retry.
//!
//! ```no_run
//! # async fn fly(keyframe: terrainmesh_geometry::keyframe::Keyframe) -> Result<(), terrainmesh_drone::DroneError> {
//! let session = terrainmesh_drone::connect("tcp/127.0.0.1:7447").await?;
//! let drone = terrainmesh_drone::Drone::new(session, "demo", "drone-7");
//! match drone.send_with_retry(&keyframe, &terrainmesh_drone::RetryPolicy::default()).await {
//!     terrainmesh_drone::Delivery::Accepted { map_seq, .. } => println!("in the map as {map_seq}"),
//!     other => eprintln!("not delivered: {other:?}"),
//! }
//! # Ok(()) }
//! ```

use rand::{Rng, SeedableRng};
use std::time::{Duration, Instant};
use terrainmesh_geometry::keyframe::Keyframe;
use terrainmesh_proto::codec::{self, WireError};
use terrainmesh_proto::{ErrorCode, keys};

/// Why a keyframe got no verdict from ingest.
#[derive(Debug, thiserror::Error)]
pub enum DroneError {
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// No answer, and this session has no router: the endpoint is unreachable, or the
    /// router refused the connection (nothing was taken).
    #[error(
        "no answer within {0:?}: not connected to any zenoh router (check the endpoint, TLS and credentials)"
    )]
    NoRouter(Duration),
    /// No answer, and ingest's liveliness token is not visible: no ingest is running or
    /// connected to this router (nothing was taken; retrying is safe).
    #[error("no answer within {0:?}: no ingest reachable (the router is connected, ingest is not)")]
    NoIngest(Duration),
    /// No answer although ingest is up (its liveliness token is visible): the router's
    /// access control dropped the query, because this drone's credentials do not grant its
    /// id or this map; or ingest is stalled (nothing was taken).
    #[error(
        "no answer within {timeout:?} although ingest is up: refused by access control (this drone's id `{drone_id}` or map `{map_id}` is not allowed for its credentials), or ingest is stalled"
    )]
    Refused {
        timeout: Duration,
        map_id: String,
        drone_id: String,
    },
    /// Ingest answered with a query error instead of a reply.
    #[error("ingest error: {0}")]
    Ingest(String),
    /// The reply did not decode.
    #[error("undecodable reply: {0}")]
    BadReply(WireError),
}

/// A zenoh client session to the router at `endpoint` (e.g. `tcp/10.0.0.2:7447`), with
/// multicast scouting off: endpoints are explicit, as everywhere in terrainmesh.
pub async fn connect(endpoint: &str) -> Result<zenoh::Session, DroneError> {
    let z = |e: Box<dyn std::error::Error + Send + Sync>| DroneError::Zenoh(e.to_string());
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", "\"client\"").map_err(z)?;
    c.insert_json5("scouting/multicast/enabled", "false")
        .map_err(z)?;
    let endpoints =
        serde_json::to_string(&[endpoint]).map_err(|e| DroneError::Zenoh(e.to_string()))?;
    c.insert_json5("connect/endpoints", &endpoints).map_err(z)?;
    // A drone that starts before the router keeps trying instead of failing.
    c.insert_json5("connect/timeout_ms", "-1").map_err(z)?;
    zenoh::open(c)
        .await
        .map_err(|e| DroneError::Zenoh(e.to_string()))
}

/// How a drone retries a keyframe: OVERLOADED, INTERNAL and transport failures (no reply,
/// timeouts) are retried with exponential backoff and full jitter until `max_attempts` or
/// `deadline`; ingest recognises a retry by its ids and content, so retrying is idempotent.
/// Every other rejection is final (the keyframe itself is wrong).
#[derive(Debug, Clone)]
pub struct RetryPolicy {
    pub max_attempts: u32,
    /// First backoff; doubles per attempt up to `max_backoff`.
    pub initial_backoff: Duration,
    pub max_backoff: Duration,
    /// Give up after this long in total.
    pub deadline: Duration,
}

impl Default for RetryPolicy {
    fn default() -> Self {
        Self {
            max_attempts: 30,
            initial_backoff: Duration::from_millis(100),
            max_backoff: Duration::from_secs(5),
            deadline: Duration::from_secs(300),
        }
    }
}

impl RetryPolicy {
    /// No retries (one attempt).
    pub fn once() -> Self {
        Self {
            max_attempts: 1,
            ..Self::default()
        }
    }
}

/// What finally became of one keyframe.
#[derive(Debug, Clone, PartialEq)]
pub enum Delivery {
    /// Accepted with this map sequence number after this many attempts.
    Accepted { map_seq: u64, attempts: u32 },
    /// Rejected for good (a final error code).
    Rejected(WireError),
    /// Still failing when the policy ran out: the last error.
    GaveUp { attempts: u32, last_error: String },
    /// Refused by the router's access control on two attempts in a row
    /// ([`DroneError::Refused`]): retrying cannot help; the fleet's files must grant this
    /// drone its id and map. (One refusal is retried: a new ingest may just have replaced
    /// one that died holding the query.)
    Refused { attempts: u32, reason: String },
}

/// Whether a rejection is worth retrying.
pub fn retryable(code: ErrorCode) -> bool {
    matches!(
        code,
        ErrorCode::Overloaded | ErrorCode::Internal | ErrorCode::RateLimited
    )
}

/// How long a drone waits for ingest's liveliness token after a query got no reply.
const LIVELINESS_TIMEOUT: Duration = Duration::from_secs(2);

/// A drone's connection to terrainmesh.
#[derive(Debug, Clone)]
pub struct Drone {
    pub session: zenoh::Session,
    pub map_id: String,
    pub drone_id: String,
    pub timeout: Duration,
}

impl Drone {
    pub fn new(session: zenoh::Session, map_id: &str, drone_id: &str) -> Self {
        Self {
            session,
            map_id: map_id.into(),
            drone_id: drone_id.into(),
            timeout: Duration::from_secs(10),
        }
    }

    /// Sends raw payload bytes on this drone's keyframe key; returns ingest's verdict.
    pub async fn send_bytes(&self, payload: Vec<u8>) -> Result<Result<u64, WireError>, DroneError> {
        let replies = self
            .session
            .get(keys::keyframe(&self.map_id, &self.drone_id))
            .payload(payload)
            .timeout(self.timeout)
            .await
            .map_err(|e| DroneError::Zenoh(e.to_string()))?;
        let reply = match replies.recv_async().await {
            Ok(reply) => reply,
            Err(_) => return Err(self.why_no_reply().await),
        };
        let sample = reply.result().map_err(|e| {
            DroneError::Ingest(String::from_utf8_lossy(&e.payload().to_bytes()).into_owned())
        })?;
        codec::decode_keyframe_reply(&sample.payload().to_bytes()).map_err(DroneError::BadReply)
    }

    /// Why a query got no reply: no router, no ingest, or (ingest's liveliness token is
    /// visible) a refusal. A fleet whose files predate ingest's token cannot read it and
    /// hears `NoIngest`.
    async fn why_no_reply(&self) -> DroneError {
        let timeout = self.timeout;
        if self.session.info().routers_zid().await.next().is_none() {
            return DroneError::NoRouter(timeout);
        }
        let ingest_up = match self
            .session
            .liveliness()
            .get(keys::INGEST_ALIVE)
            .timeout(LIVELINESS_TIMEOUT)
            .await
        {
            Ok(replies) => matches!(replies.recv_async().await, Ok(r) if r.result().is_ok()),
            Err(e) => {
                tracing::debug!("asking for ingest's liveliness token: {e}");
                false
            }
        };
        if ingest_up {
            DroneError::Refused {
                timeout,
                map_id: self.map_id.clone(),
                drone_id: self.drone_id.clone(),
            }
        } else {
            DroneError::NoIngest(timeout)
        }
    }

    /// Sends one keyframe.
    pub async fn send(&self, kf: &Keyframe) -> Result<Result<u64, WireError>, DroneError> {
        self.send_bytes(codec::encode_keyframe(kf)).await
    }

    /// Sends one keyframe, retrying as `policy` says ([`RetryPolicy`]).
    pub async fn send_with_retry(&self, kf: &Keyframe, policy: &RetryPolicy) -> Delivery {
        let payload = codec::encode_keyframe(kf);
        let start = Instant::now();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
            kf.id.drone_seq ^ (start.elapsed().as_nanos() as u64) ^ std::process::id() as u64,
        );
        let mut backoff = policy.initial_backoff;
        let mut attempts = 0;
        let mut refusals = 0;
        loop {
            attempts += 1;
            let (last_error, refused) = match self.send_bytes(payload.clone()).await {
                Ok(Ok(map_seq)) => return Delivery::Accepted { map_seq, attempts },
                Ok(Err(e)) if !retryable(e.code) => return Delivery::Rejected(e),
                Ok(Err(e)) => (e.to_string(), false),
                Err(e) => (e.to_string(), matches!(e, DroneError::Refused { .. })),
            };
            refusals = if refused { refusals + 1 } else { 0 };
            if refusals >= 2 {
                return Delivery::Refused {
                    attempts,
                    reason: last_error,
                };
            }
            if attempts >= policy.max_attempts || start.elapsed() >= policy.deadline {
                return Delivery::GaveUp {
                    attempts,
                    last_error,
                };
            }
            tracing::debug!(drone = %self.drone_id, drone_seq = kf.id.drone_seq, attempts, "retrying: {last_error}");
            // Full jitter: a random wait in [0, backoff], so a fleet does not retry in step.
            let wait = backoff.mul_f64(rng.random_range(0.0..=1.0));
            tokio::time::sleep(wait).await;
            backoff = (backoff * 2).min(policy.max_backoff);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_overloaded_and_internal_are_retried() {
        for code in [
            ErrorCode::Overloaded,
            ErrorCode::Internal,
            ErrorCode::RateLimited,
        ] {
            assert!(retryable(code));
        }
        for code in [
            ErrorCode::Malformed,
            ErrorCode::BadDepth,
            ErrorCode::Duplicate,
            ErrorCode::BadGeodeticOrigin,
            ErrorCode::TooLarge,
            ErrorCode::ReconstructionFailed,
            ErrorCode::MapDeleted,
            ErrorCode::MapFinished,
        ] {
            assert!(!retryable(code), "{code:?}");
        }
    }

    /// With a router but no ingest, a keyframe gets no reply: `NoIngest`, and the retry
    /// policy gives up after its attempts (nothing was taken, so nothing is lost); with
    /// ingest's token visible and still no reply, `Refused`; without the router, `NoRouter`.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn no_ingest_means_no_reply_and_a_retried_give_up() {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free port")
            .port();
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let mut rc = zenoh::Config::default();
        rc.insert_json5("mode", "\"router\"").expect("mode");
        rc.insert_json5("scouting/multicast/enabled", "false")
            .expect("scouting");
        rc.insert_json5(
            "listen/endpoints",
            &serde_json::to_string(&[&endpoint]).expect("json"),
        )
        .expect("listen");
        let within = Duration::from_secs(60);
        let router = tokio::time::timeout(within, zenoh::open(rc))
            .await
            .expect("router in time")
            .expect("router");
        let session = tokio::time::timeout(within, connect(&endpoint))
            .await
            .expect("connect in time")
            .expect("session");
        let mut drone = Drone::new(session.clone(), "m", "d");
        drone.timeout = Duration::from_millis(300);
        let kf = terrainmesh_geometry::keyframe::Keyframe {
            id: terrainmesh_geometry::keyframe::KeyframeId {
                map_id: "m".into(),
                drone_id: "d".into(),
                drone_seq: 0,
            },
            capture_time_ns: 0,
            intrinsics: terrainmesh_geometry::Intrinsics::square(4, 4.0),
            world_from_camera: terrainmesh_geometry::Pose::identity(),
            image: terrainmesh_geometry::keyframe::ImageData::Rgb8(
                terrainmesh_geometry::Image::filled(4, 4, 3, 0),
            ),
            keypoints: vec![terrainmesh_geometry::SparsePoint::at_pixel(1, 1, 10.0)],
            sigma_m: None,
            drone_session: String::new(),
            geodetic_origin: None,
        };
        let r = tokio::time::timeout(within, drone.send(&kf))
            .await
            .expect("in time");
        assert!(matches!(r, Err(DroneError::NoIngest(_))), "{r:?}");
        let policy = RetryPolicy {
            max_attempts: 3,
            initial_backoff: Duration::from_millis(10),
            ..Default::default()
        };
        match tokio::time::timeout(within, drone.send_with_retry(&kf, &policy))
            .await
            .expect("in time")
        {
            Delivery::GaveUp {
                attempts,
                last_error,
            } => {
                assert_eq!(attempts, 3);
                assert!(last_error.contains("no ingest reachable"), "{last_error}");
            }
            other => panic!("{other:?}"),
        }
        // Ingest's token without an answer (what a router's access control refusing the
        // query looks like from the drone): a refusal, final on the second attempt.
        let ingest = tokio::time::timeout(within, connect(&endpoint))
            .await
            .expect("connect in time")
            .expect("session");
        let token = tokio::time::timeout(
            within,
            ingest.liveliness().declare_token(keys::INGEST_ALIVE),
        )
        .await
        .expect("in time")
        .expect("token");
        let r = tokio::time::timeout(within, drone.send(&kf))
            .await
            .expect("in time");
        match r {
            Err(e @ DroneError::Refused { .. }) => {
                let text = e.to_string();
                assert!(text.contains("refused by access control"), "{text}");
                assert!(text.contains("`d`") && text.contains("`m`"), "{text}");
            }
            other => panic!("{other:?}"),
        }
        let policy = RetryPolicy {
            max_attempts: 10,
            initial_backoff: Duration::from_millis(10),
            ..Default::default()
        };
        match tokio::time::timeout(within, drone.send_with_retry(&kf, &policy))
            .await
            .expect("in time")
        {
            Delivery::Refused { attempts, reason } => {
                assert_eq!(attempts, 2);
                assert!(reason.contains("refused by access control"), "{reason}");
            }
            other => panic!("{other:?}"),
        }
        tokio::time::timeout(within, token.undeclare())
            .await
            .expect("in time")
            .expect("undeclare");
        tokio::time::timeout(within, ingest.close())
            .await
            .expect("in time")
            .expect("close");
        tokio::time::timeout(within, router.close())
            .await
            .expect("in time")
            .expect("close");
        // The router gone: the session notices the closed link, then `NoRouter`.
        tokio::time::timeout(within, async {
            while session.info().routers_zid().await.next().is_some() {
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        })
        .await
        .expect("the session sees its router leave");
        let r = tokio::time::timeout(within, drone.send(&kf))
            .await
            .expect("in time");
        assert!(matches!(r, Err(DroneError::NoRouter(_))), "{r:?}");
        tokio::time::timeout(within, session.close())
            .await
            .expect("in time")
            .expect("close");
    }
}
