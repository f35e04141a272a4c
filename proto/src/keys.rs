//! Every zenoh key expression terrainmesh uses, with its payload.
//!
//! Map and drone ids are restricted to `[A-Za-z0-9_-]{1,64}`, so they never contain key
//! expression syntax.

/// Prefix of all keys (schema version 1).
pub const ROOT: &str = "terrainmesh/v1";

/// Drones send a keyframe with a zenoh `get` on this key; the query payload is a protobuf
/// `Keyframe`, the reply payload a `KeyframeReply` (accepted with its map sequence number, or
/// rejected with an `ErrorCode` and a reason).
pub fn keyframe(map_id: &str, drone_id: &str) -> String {
    format!("{ROOT}/keyframes/{map_id}/{drone_id}")
}

/// Ingest's queryable for every keyframe key (payloads as [`keyframe`]).
pub const KEYFRAMES_ALL: &str = "terrainmesh/v1/keyframes/*/*";

/// Liveliness token ingest holds while its keyframe queryable is declared (no payload).
/// Drones may read it: a keyframe query that gets no answer while this token is visible
/// was refused by the router's access control (or ingest is stalled), not lost to an
/// outage.
pub const INGEST_ALIVE: &str = "terrainmesh/v1/alive/ingest";

/// Liveliness token a reconstruction worker holds while it is alive (no payload).
pub fn worker_token(worker_id: &str) -> String {
    format!("{ROOT}/workers/{worker_id}")
}

/// All worker liveliness tokens (ingest subscribes to learn the live workers).
pub const WORKERS_ALL: &str = "terrainmesh/v1/workers/*";

/// A worker's own queryable: query payload `ReconstructRequest`, reply payload
/// `ReconstructReply` (sent after the worker published the `MeshResult`).
pub fn worker_queue(worker_id: &str) -> String {
    format!("{ROOT}/work/{worker_id}")
}

/// Published by workers (a `LocalMesh`) and by ingest (a `MeshFailure` for a keyframe that
/// no worker could reconstruct): payload `MeshResult`.
pub fn mesh(map_id: &str, map_seq: u64) -> String {
    format!("{ROOT}/meshes/{map_id}/{map_seq}")
}

/// The merger's subscription to every mesh result (payloads as [`mesh`]).
pub const MESHES_ALL: &str = "terrainmesh/v1/meshes/*/*";

/// Published by the merger after each change of a map and once a second for every map
/// (a heartbeat): payload `MapUpdate`, whose `durable_seq` is the map's durable watermark
/// (ingest forgets keyframes below it).
pub fn map_updates(map_id: &str) -> String {
    format!("{ROOT}/maps/{map_id}/updates")
}

/// Every map's updates (ingest subscribes for the watermarks).
pub const MAP_UPDATES_ALL: &str = "terrainmesh/v1/maps/*/updates";

/// The merger's queryable of a map's current `MapUpdate` (no query payload): ingest asks at
/// start, before re-dispatching its journal, so it does not redo what is already applied.
pub fn map_state(map_id: &str) -> String {
    format!("{ROOT}/maps/{map_id}/state")
}

/// Every map's state (the merger's queryable, and ingest's query at start).
pub const MAP_STATES_ALL: &str = "terrainmesh/v1/maps/*/state";

/// Put by the merger when a map has a gap (later sequence numbers arrived, an earlier one
/// did not): payload `RepairRequest`; ingest sends those keyframes' results again.
pub fn repair(map_id: &str) -> String {
    format!("{ROOT}/repair/{map_id}")
}

/// Every map's repair requests (ingest subscribes).
pub const REPAIRS_ALL: &str = "terrainmesh/v1/repair/*";

/// Published by ingest twice a second: payload `IngestStatus` (its queues, in total and
/// per map); the merger subscribes and serves it to ground stations.
pub const INGEST_STATUS: &str = "terrainmesh/v1/status/ingest";

/// Last component of a worker token key: the worker id.
pub fn worker_id_of_token(key: &str) -> Option<&str> {
    key.strip_prefix(ROOT)?.strip_prefix("/workers/")
}

/// Whether an id may be used in keys.
pub fn valid_id(id: &str) -> bool {
    !id.is_empty()
        && id.len() <= 64
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_and_ids() {
        assert_eq!(keyframe("m1", "d-2"), "terrainmesh/v1/keyframes/m1/d-2");
        assert_eq!(worker_id_of_token(&worker_token("abc")), Some("abc"));
        assert!(valid_id("drone_7-a"));
        assert!(!valid_id("a/b") && !valid_id("") && !valid_id("*") && !valid_id(&"x".repeat(65)));
    }
}
