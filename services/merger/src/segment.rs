//! Compact snapshots of applied keyframes ("segments"): a run of consecutive map sequence
//! numbers as the merger holds them (frame record + world-frame part), in a versioned
//! little-endian binary format that decodes at memory speed. The merger replaces every
//! `segment_keyframes` stored results by one segment, so its state holds a snapshot plus a
//! short tail of results, and a restart does not decode and re-transform every result.
//!
//! Format (version 4): `"TMSG"`, u32 version, u64 first map_seq, (version 3) u8 has_origin
//! and the map's geodetic origin (3 x f64: latitude_deg, longitude_deg, height_m), u32
//! topologies, each u32 face count + faces (3 x u32); u32 entries, each u8 kind: 0 mesh
//! (str drone_id, u64 drone_seq, str worker_id, str method, str model_id, (version 4) str
//! segmenter_id, outcome (u8: 0
//! stacked, 1 merged + f32 coverage + u32 added faces, 2 duplicate + f32 coverage, 3
//! rejected + str reason; absent in version 1, which is read as stacked), (version 3) u8
//! has_camera + camera (u64 capture_time_ns, 7 x f64 world_from_camera in the map frame:
//! t xyz, q xyzw; 4 x f64 fx fy cx cy, 2 x u32 width height), u8 has_part; part: u32
//! vertices, 3 x f32 each, u32 topology index, u8 has_colors + 3 x u8 each, (version 4) u8
//! has_class_scores + 5 x f32 each) or 1 failed (str reason). Versions 1 to 3 are still
//! read (no origin, no cameras before 3; no class scores or segmenter before 4).
//! Strings are u32 length + UTF-8.
//! The paper merge's map is one mesh, not parts: its segments hold the records only, and
//! the mesh is stored beside them as a strategy state ([`crate::store`]).

use crate::state::{Applied, FrameCamera, FrameOutcome, FrameRecord};
use std::sync::Arc;
use terrainmesh_geometry::geodesy::GeodeticOrigin;
use terrainmesh_geometry::merge::MapPart;
use terrainmesh_geometry::{Intrinsics, Pose, classes};

const MAGIC: &[u8; 4] = b"TMSG";
const VERSION: u32 = 4;

/// A segment that does not decode.
#[derive(Debug, thiserror::Error)]
#[error("map segment: {0}")]
pub struct SegmentError(String);

/// One restored entry: the frame record (its part not yet in a map) or a failure.
#[derive(Debug)]
pub enum Entry {
    Mesh {
        record: Box<FrameRecord>,
        part: Option<MapPart>,
    },
    Failed {
        reason: String,
    },
}

fn put_u32(out: &mut Vec<u8>, v: u32) {
    out.extend_from_slice(&v.to_le_bytes());
}

fn put_str(out: &mut Vec<u8>, s: &str) {
    put_u32(out, s.len() as u32);
    out.extend_from_slice(s.as_bytes());
}

fn put_f64(out: &mut Vec<u8>, v: f64) {
    out.extend_from_slice(&v.to_le_bytes());
}

/// A decoded segment.
#[derive(Debug)]
pub struct Segment {
    pub first_seq: u64,
    /// The map's geodetic origin when the segment was written.
    pub origin: Option<GeodeticOrigin>,
    pub entries: Vec<Entry>,
}

/// Encodes consecutive entries starting at `first_seq`, with the map's origin.
pub fn encode(first_seq: u64, origin: Option<&GeodeticOrigin>, entries: &[&Applied]) -> Vec<u8> {
    let mut topologies: Vec<Arc<Vec<[u32; 3]>>> = Vec::new();
    let mut topo_of = |faces: &Arc<Vec<[u32; 3]>>| -> u32 {
        if let Some(i) = topologies
            .iter()
            .position(|t| Arc::ptr_eq(t, faces) || t.as_slice() == faces.as_slice())
        {
            return i as u32;
        }
        topologies.push(faces.clone());
        (topologies.len() - 1) as u32
    };
    let mut body = Vec::new();
    put_u32(&mut body, entries.len() as u32);
    for e in entries {
        match e {
            Applied::Mesh(r) => {
                body.push(0);
                put_str(&mut body, &r.drone_id);
                body.extend_from_slice(&r.drone_seq.to_le_bytes());
                put_str(&mut body, &r.worker_id);
                put_str(&mut body, &r.method);
                put_str(&mut body, &r.model_id);
                put_str(&mut body, &r.segmenter_id);
                match &r.outcome {
                    FrameOutcome::Stacked => body.push(0),
                    FrameOutcome::Merged {
                        coverage,
                        added_faces,
                    } => {
                        body.push(1);
                        body.extend_from_slice(&coverage.to_le_bytes());
                        put_u32(&mut body, *added_faces);
                    }
                    FrameOutcome::Duplicate { coverage } => {
                        body.push(2);
                        body.extend_from_slice(&coverage.to_le_bytes());
                    }
                    FrameOutcome::Rejected { reason } => {
                        body.push(3);
                        put_str(&mut body, reason);
                    }
                }
                match &r.camera {
                    None => body.push(0),
                    Some(c) => {
                        body.push(1);
                        body.extend_from_slice(&c.capture_time_ns.to_le_bytes());
                        let p = &c.world_from_camera;
                        let q = p.rotation.quaternion();
                        for v in [
                            p.translation_m.x,
                            p.translation_m.y,
                            p.translation_m.z,
                            q.i,
                            q.j,
                            q.k,
                            q.w,
                        ] {
                            put_f64(&mut body, v);
                        }
                        let k = &c.intrinsics;
                        for v in [k.fx, k.fy, k.cx, k.cy] {
                            put_f64(&mut body, v);
                        }
                        put_u32(&mut body, k.width);
                        put_u32(&mut body, k.height);
                    }
                }
                match &r.part {
                    None => body.push(0),
                    Some(p) => {
                        body.push(1);
                        put_u32(&mut body, p.positions_m.len() as u32);
                        for q in &p.positions_m {
                            for x in q {
                                body.extend_from_slice(&x.to_le_bytes());
                            }
                        }
                        put_u32(&mut body, topo_of(&p.faces));
                        match &p.colors {
                            Some(c) if c.len() == p.positions_m.len() => {
                                body.push(1);
                                body.extend(c.iter().flatten());
                            }
                            _ => body.push(0),
                        }
                        match &p.class_scores {
                            Some(s) if s.len() == p.positions_m.len() => {
                                body.push(1);
                                for x in s.iter().flatten() {
                                    body.extend_from_slice(&x.to_le_bytes());
                                }
                            }
                            _ => body.push(0),
                        }
                    }
                }
            }
            Applied::Failed { reason } => {
                body.push(1);
                put_str(&mut body, reason);
            }
        }
    }
    let mut out = Vec::with_capacity(body.len() + 64);
    out.extend_from_slice(MAGIC);
    put_u32(&mut out, VERSION);
    out.extend_from_slice(&first_seq.to_le_bytes());
    match origin {
        None => out.push(0),
        Some(o) => {
            out.push(1);
            for v in [o.latitude_deg, o.longitude_deg, o.height_m] {
                put_f64(&mut out, v);
            }
        }
    }
    put_u32(&mut out, topologies.len() as u32);
    for t in &topologies {
        put_u32(&mut out, t.len() as u32);
        for f in t.iter() {
            for i in f {
                put_u32(&mut out, *i);
            }
        }
    }
    out.extend_from_slice(&body);
    out
}

struct Reader<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], SegmentError> {
        let end = self
            .at
            .checked_add(n)
            .filter(|e| *e <= self.b.len())
            .ok_or_else(|| SegmentError(format!("truncated at byte {}", self.at)))?;
        let s = &self.b[self.at..end];
        self.at = end;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8, SegmentError> {
        Ok(self.take(1)?[0])
    }
    fn u32(&mut self) -> Result<u32, SegmentError> {
        let s = self.take(4)?;
        Ok(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
    }
    fn u64(&mut self) -> Result<u64, SegmentError> {
        let s = self.take(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(s);
        Ok(u64::from_le_bytes(a))
    }
    fn f64(&mut self) -> Result<f64, SegmentError> {
        Ok(f64::from_bits(self.u64()?))
    }
    fn str(&mut self) -> Result<String, SegmentError> {
        let n = self.u32()? as usize;
        String::from_utf8(self.take(n)?.to_vec()).map_err(|e| SegmentError(e.to_string()))
    }
    /// A count whose items take at least `item_bytes` each (bounds allocations by the
    /// bytes actually left).
    fn count(&mut self, item_bytes: usize) -> Result<usize, SegmentError> {
        let n = self.u32()? as usize;
        if n.saturating_mul(item_bytes.max(1)) > self.b.len() - self.at {
            return Err(SegmentError(format!("count {n} exceeds the data")));
        }
        Ok(n)
    }
}

/// Decodes a segment.
pub fn decode(bytes: &[u8]) -> Result<Segment, SegmentError> {
    let mut r = Reader { b: bytes, at: 0 };
    if r.take(4)? != MAGIC {
        return Err(SegmentError("not a segment".into()));
    }
    let version = r.u32()?;
    if !(1..=VERSION).contains(&version) {
        return Err(SegmentError(format!("unknown version {version}")));
    }
    let first = r.u64()?;
    let origin = if version >= 3 && r.u8()? != 0 {
        let (lat, lon, h) = (r.f64()?, r.f64()?, r.f64()?);
        Some(GeodeticOrigin::new(lat, lon, h).map_err(|e| SegmentError(e.to_string()))?)
    } else {
        None
    };
    let n_topo = r.count(4)?;
    let mut topologies = Vec::with_capacity(n_topo);
    for _ in 0..n_topo {
        let nf = r.count(12)?;
        let mut faces = Vec::with_capacity(nf);
        for _ in 0..nf {
            faces.push([r.u32()?, r.u32()?, r.u32()?]);
        }
        topologies.push(Arc::new(faces));
    }
    let n = r.count(1)?;
    let mut entries = Vec::with_capacity(n);
    for _ in 0..n {
        entries.push(match r.u8()? {
            0 => {
                let drone_id = r.str()?;
                let drone_seq = r.u64()?;
                let worker_id = r.str()?;
                let method = r.str()?;
                let model_id = r.str()?;
                let segmenter_id = if version >= 4 {
                    r.str()?
                } else {
                    String::new()
                };
                let outcome = if version == 1 {
                    FrameOutcome::Stacked
                } else {
                    match r.u8()? {
                        0 => FrameOutcome::Stacked,
                        1 => FrameOutcome::Merged {
                            coverage: f32::from_bits(r.u32()?),
                            added_faces: r.u32()?,
                        },
                        2 => FrameOutcome::Duplicate {
                            coverage: f32::from_bits(r.u32()?),
                        },
                        3 => FrameOutcome::Rejected { reason: r.str()? },
                        k => return Err(SegmentError(format!("unknown outcome {k}"))),
                    }
                };
                let camera = if version >= 3 && r.u8()? != 0 {
                    let capture_time_ns = r.u64()?;
                    let mut v = [0.0; 11];
                    for x in &mut v {
                        *x = r.f64()?;
                    }
                    let world_from_camera =
                        Pose::from_tum([v[0], v[1], v[2]], [v[3], v[4], v[5], v[6]])
                            .map_err(|e| SegmentError(format!("camera pose: {e}")))?;
                    let (width, height) = (r.u32()?, r.u32()?);
                    Some(Box::new(FrameCamera {
                        world_from_camera,
                        intrinsics: Intrinsics {
                            fx: v[7],
                            fy: v[8],
                            cx: v[9],
                            cy: v[10],
                            width,
                            height,
                        },
                        capture_time_ns,
                    }))
                } else {
                    None
                };
                let part = match r.u8()? {
                    0 => None,
                    _ => {
                        let nv = r.count(12)?;
                        let raw = r.take(nv * 12)?;
                        let positions_m: Vec<[f32; 3]> = raw
                            .chunks_exact(12)
                            .map(|c| {
                                let f = |k: usize| {
                                    f32::from_le_bytes([c[k], c[k + 1], c[k + 2], c[k + 3]])
                                };
                                [f(0), f(4), f(8)]
                            })
                            .collect();
                        let t = r.u32()? as usize;
                        let faces = topologies
                            .get(t)
                            .cloned()
                            .ok_or_else(|| SegmentError(format!("no topology {t}")))?;
                        if faces.iter().flatten().any(|&i| i as usize >= nv) {
                            return Err(SegmentError("a face indexes past its part".into()));
                        }
                        let colors = match r.u8()? {
                            0 => None,
                            _ => Some(
                                r.take(nv * 3)?
                                    .chunks_exact(3)
                                    .map(|c| [c[0], c[1], c[2]])
                                    .collect(),
                            ),
                        };
                        let class_scores = if version >= 4 && r.u8()? != 0 {
                            let raw = r.take(nv * 4 * classes::COUNT)?;
                            let mut scores = Vec::with_capacity(nv);
                            for v in raw.chunks_exact(4 * classes::COUNT) {
                                let s: [f32; classes::COUNT] = std::array::from_fn(|c| {
                                    let k = 4 * c;
                                    f32::from_le_bytes([v[k], v[k + 1], v[k + 2], v[k + 3]])
                                });
                                if s.iter().any(|x| !x.is_finite()) {
                                    return Err(SegmentError("non-finite class scores".into()));
                                }
                                scores.push(s);
                            }
                            Some(scores)
                        } else {
                            None
                        };
                        Some(MapPart {
                            positions_m,
                            faces,
                            colors,
                            class_scores,
                        })
                    }
                };
                Entry::Mesh {
                    record: Box::new(FrameRecord {
                        drone_id,
                        drone_seq,
                        worker_id,
                        method,
                        model_id,
                        segmenter_id,
                        part: None,
                        outcome,
                        camera,
                        received_at: None,
                    }),
                    part,
                }
            }
            1 => Entry::Failed { reason: r.str()? },
            k => return Err(SegmentError(format!("unknown entry kind {k}"))),
        });
    }
    if r.at != bytes.len() {
        return Err(SegmentError("trailing bytes".into()));
    }
    Ok(Segment {
        first_seq: first,
        origin,
        entries,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::state::MapState;
    use nalgebra::Vector3;
    use terrainmesh_geometry::keyframe::{KeyframeId, LocalMesh};
    use terrainmesh_geometry::{GridMesh, Pose, TriMesh};
    use terrainmesh_proto::ErrorCode;
    use terrainmesh_proto::codec::MeshResult;

    fn result(seq: u64) -> MeshResult {
        if seq == 3 {
            return MeshResult::Failure {
                map_id: "m".into(),
                map_seq: seq,
                code: ErrorCode::ReconstructionFailed,
                reason: "no worker".into(),
            };
        }
        let grid = GridMesh::new(4, 64, 64).expect("grid");
        let vertices: Vec<Vector3<f64>> = (0..16)
            .map(|i| {
                Vector3::new(
                    (i % 4) as f64 + 0.1 * seq as f64,
                    (i / 4) as f64,
                    50.0 + (i * 7 % 5) as f64 * 0.37,
                )
            })
            .collect();
        let mut mesh = TriMesh::new(vertices, grid.faces.clone());
        mesh.colors = Some((0..16).map(|i| [i as u8, seq as u8, 7]).collect());
        // Class scores on all but keyframe 5 (a worker without a segmenter).
        if seq != 5 {
            mesh.class_scores = Some(
                (0..16)
                    .map(|i| std::array::from_fn(|c| ((i + c as u64 + seq) % 5) as f32 * 0.1))
                    .collect(),
            );
        }
        MeshResult::Mesh(Box::new(LocalMesh {
            id: KeyframeId {
                map_id: "m".into(),
                drone_id: format!("d{}", seq % 2),
                drone_seq: seq,
            },
            map_seq: seq,
            capture_time_ns: 0,
            world_from_camera: Pose::identity(),
            intrinsics: terrainmesh_geometry::Intrinsics::square(64, 64.0),
            grid_n: 4,
            mesh_camera_m: mesh,
            timings: vec![],
            method: "init_16".into(),
            worker_id: "w".into(),
            model_id: String::new(),
            segmenter_id: String::new(),
            geodetic_origin: origin(seq),
        }))
    }

    /// Keyframe 0 has no origin (the map's frame), odd ones take off at A, even ones at B
    /// 600 m away.
    fn origin(seq: u64) -> Option<GeodeticOrigin> {
        let a = GeodeticOrigin::new(52.0116, 4.3571, 45.0).expect("a");
        let b = GeodeticOrigin::new(52.0160, 4.3620, 47.5).expect("b");
        match seq {
            0 => None,
            s if s % 2 == 1 => Some(a),
            _ => Some(b),
        }
    }

    #[test]
    fn a_map_restored_from_segments_equals_the_map_built_from_its_results() {
        let stacking = || Box::new(terrainmesh_geometry::merge::SimpleStacking::default());
        let mut built = MapState::new("m", 9, stacking());
        for seq in 0..10 {
            built.receive(result(seq));
        }
        let mut restored = MapState::new("m", 9, stacking());
        for (from, to) in [(0u64, 4u64), (4, 10)] {
            let bytes = encode(
                from,
                built.origin.as_ref(),
                &built.entries(from, to).expect("applied"),
            );
            let seg = decode(&bytes).expect("decode");
            assert_eq!(seg.first_seq, from);
            restored.origin = seg.origin;
            for (i, e) in seg.entries.into_iter().enumerate() {
                restored.restore_entry(from + i as u64, e).expect("restore");
            }
        }
        assert_eq!(restored.progress(), built.progress());
        // The map took keyframe 1's origin; the even ones (4 of them with meshes) were
        // moved from B's frame into A's, and the cameras survive the segments exactly.
        assert_eq!(built.origin, origin(1));
        assert_eq!(restored.origin, origin(1));
        assert_eq!(built.reframed, 4);
        let cameras = |m: &MapState| -> Vec<FrameCamera> {
            m.frames
                .values()
                .filter_map(|f| match f {
                    Applied::Mesh(r) => r.camera.as_deref().copied(),
                    Applied::Failed { .. } => None,
                })
                .collect()
        };
        assert_eq!(cameras(&restored), cameras(&built));
        assert_eq!(cameras(&built).len(), 9);
        let (a, b) = (origin(1).expect("a"), origin(2).expect("b"));
        let Some(Applied::Mesh(r2)) = built.frames.get(&2) else {
            panic!("keyframe 2 is a mesh")
        };
        let in_map = r2
            .camera
            .as_ref()
            .expect("camera")
            .world_from_camera
            .translation_m;
        let d = (a.enu_to_ecef(&in_map) - b.enu_to_ecef(&Pose::identity().translation_m)).norm();
        assert!(
            d < 1e-6,
            "keyframe 2's camera is {d} m from where B's frame put it"
        );
        assert!(in_map.norm() > 400.0, "B is 600 m from A: {in_map}");
        assert_eq!(
            terrainmesh_geometry::gltf::parts_to_glb(&restored.parts(), "m").expect("glb"),
            terrainmesh_geometry::gltf::parts_to_glb(&built.parts(), "m").expect("glb"),
            "byte-identical GLB"
        );
        // Class scores survive exactly, and so does their absence (keyframe 5).
        let scores = |m: &MapState| -> Vec<Option<Vec<[f32; classes::COUNT]>>> {
            m.parts().iter().map(|p| p.class_scores.clone()).collect()
        };
        assert_eq!(scores(&restored), scores(&built));
        assert_eq!(scores(&built).iter().filter(|s| s.is_none()).count(), 1);
        assert_eq!(restored.keyframes(), 9);
        // Restored grid parts share one face list.
        let p = restored.parts();
        assert!(Arc::ptr_eq(&p[0].faces, &p[8].faces));
        // Truncated or foreign bytes are errors, not panics.
        let bytes = encode(
            0,
            built.origin.as_ref(),
            &built.entries(0, 4).expect("applied"),
        );
        for cut in [0, 3, 10, bytes.len() - 1] {
            assert!(decode(&bytes[..cut]).is_err(), "cut at {cut}");
        }
        assert!(decode(b"TMSG\x03\0\0\0").is_err());
    }
}

#[cfg(test)]
mod paper_tests {
    use super::*;
    use crate::state::MapState;
    use nalgebra::Vector3;
    use terrainmesh_geometry::keyframe::{KeyframeId, LocalMesh};
    use terrainmesh_geometry::merge::MergeKind;
    use terrainmesh_geometry::{GridMesh, Intrinsics, Pose, TriMesh};
    use terrainmesh_proto::codec::MeshResult;

    /// A nadir keyframe over a tilted plane, 8 m further east each time.
    fn result(seq: u64) -> MeshResult {
        let k = Intrinsics::square(64, 64.0);
        let grid = GridMesh::new(8, 64, 64).expect("grid");
        let vertices: Vec<Vector3<f64>> = grid
            .pixels
            .iter()
            .map(|p| {
                let ray = k.ray(p[0], p[1]);
                ray * (40.0 + 0.02 * p[0] + 0.3 * ((p[1] + seq as f64) * 0.4).sin())
            })
            .collect();
        let mut mesh = TriMesh::new(vertices, grid.faces.clone());
        mesh.colors = Some(vec![[seq as u8, 1, 2]; 64]);
        let pose = Pose::from_axes(
            Vector3::new(8.0 * seq as f64, 0.0, 40.0),
            nalgebra::Matrix3::from_columns(&[
                Vector3::new(1.0, 0.0, 0.0),
                Vector3::new(0.0, -1.0, 0.0),
                Vector3::new(0.0, 0.0, -1.0),
            ]),
        );
        MeshResult::Mesh(Box::new(LocalMesh {
            id: KeyframeId {
                map_id: "m".into(),
                drone_id: "d".into(),
                drone_seq: seq,
            },
            map_seq: seq,
            capture_time_ns: 0,
            world_from_camera: pose,
            intrinsics: k,
            grid_n: 8,
            mesh_camera_m: mesh,
            timings: vec![],
            method: "init_64".into(),
            worker_id: "w".into(),
            model_id: String::new(),
            segmenter_id: String::new(),
            geodetic_origin: None,
        }))
    }

    fn paper_map() -> MapState {
        MapState::new("m", 5, MergeKind::Paper.strategy(&Default::default()))
    }

    /// What the merger stores for a paper map (segment of records + the strategy state)
    /// and replays (the tail) rebuilds it exactly.
    #[test]
    fn a_paper_map_restored_from_records_state_and_tail_equals_the_built_one() {
        let mut built = paper_map();
        for seq in 0..12 {
            built.receive(result(seq));
        }
        let mut at = paper_map();
        for seq in 0..7 {
            at.receive(result(seq));
        }
        let segment = encode(0, None, &at.entries(0, 7).expect("applied"));
        let state = at.strategy.encode_state().expect("paper state");
        let mut restored = paper_map();
        restored.strategy.restore_state(&state).expect("state");
        for (i, e) in decode(&segment)
            .expect("segment")
            .entries
            .into_iter()
            .enumerate()
        {
            restored.restore_entry(i as u64, e).expect("record");
        }
        for seq in 7..12 {
            restored.receive(result(seq));
        }
        assert_eq!(restored.progress(), built.progress());
        let glb =
            |m: &MapState| terrainmesh_geometry::gltf::parts_to_glb(&m.parts(), "m").expect("glb");
        assert_eq!(glb(&restored), glb(&built), "byte-identical GLB");
        let outcomes = |m: &MapState| -> Vec<String> {
            m.frames
                .values()
                .map(|f| match f {
                    Applied::Mesh(r) => format!("{:?}", r.outcome),
                    Applied::Failed { reason } => reason.clone(),
                })
                .collect()
        };
        assert_eq!(outcomes(&restored), outcomes(&built));
        assert!(
            outcomes(&built).iter().any(|o| o.starts_with("Merged")),
            "{:?}",
            outcomes(&built)
        );
        // A paper map keeps no per-keyframe parts; stacking's restore of one is an error.
        let mut stacking = MapState::new("m", 5, MergeKind::Stacking.strategy(&Default::default()));
        assert!(stacking.strategy.restore_state(&state).is_err());
    }
}
