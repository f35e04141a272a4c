//! Binary glTF 2.0 (GLB) export of world-frame meshes.
//!
//! World convention: vertex data stay in the map's local ENU frame (x east, y north, z up,
//! metres); the root node carries the rotation of -90 degrees about x that turns ENU z-up
//! into glTF's y-up (glTF x = east, y = up, z = -north). Attributes: `POSITION` (f32),
//! `NORMAL` (f32, unit, area-weighted per vertex), `COLOR_0` (normalized u8 RGBA: the
//! image colours, the class colours or an elevation ramp, [`GlbColor`]), `u32` indices.
//! When every vertex has class scores, the primitive also carries each vertex's class id
//! (argmax of its scores) as `_FEATURE_ID_0` (`EXT_mesh_features`, u8 with a 4-byte
//! stride), and the root `EXT_structural_metadata` names the classes and their colours
//! in a property table indexed by that id. The bytes are a pure function of the mesh and
//! the colour choice: the JSON is written with sorted keys and the buffers in a fixed
//! order.

use crate::merge::MapPart;
use crate::{GeometryError, TriMesh, classes};
use nalgebra::Vector3;
use serde_json::{Value, json};

const GLB_MAGIC: u32 = 0x4654_6C67;
const CHUNK_JSON: u32 = 0x4E4F_534A;
const CHUNK_BIN: u32 = 0x004E_4942;
const ARRAY_BUFFER: u32 = 34962;
const ELEMENT_ARRAY_BUFFER: u32 = 34963;
const FLOAT: u32 = 5126;
const UNSIGNED_BYTE: u32 = 5121;
const UNSIGNED_INT: u32 = 5125;

/// What `COLOR_0` shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum GlbColor {
    /// The image colours sampled at the vertices (no `COLOR_0` when a part has none).
    #[default]
    Rgb,
    /// Each vertex's class colour ([`crate::classes::COLORS`]); needs class scores.
    Semantic,
    /// Height (ENU z) on a colour ramp from the map's lowest to its highest vertex.
    Elevation,
}

impl GlbColor {
    pub fn name(&self) -> &'static str {
        match self {
            GlbColor::Rgb => "rgb",
            GlbColor::Semantic => "semantic",
            GlbColor::Elevation => "elevation",
        }
    }
}

impl std::str::FromStr for GlbColor {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "rgb" => Ok(Self::Rgb),
            "semantic" => Ok(Self::Semantic),
            "elevation" => Ok(Self::Elevation),
            other => Err(format!(
                "unknown colour `{other}` (rgb, semantic, elevation)"
            )),
        }
    }
}

/// The elevation ramp: `t` in [0, 1] from low to high, through blue, cyan, green, yellow
/// and red (piecewise linear between five stops).
pub fn elevation_color(t: f32) -> [u8; 3] {
    const STOPS: [[f32; 3]; 5] = [
        [48.0, 18.0, 160.0],
        [0.0, 160.0, 220.0],
        [40.0, 190.0, 60.0],
        [240.0, 220.0, 40.0],
        [200.0, 30.0, 30.0],
    ];
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let x = t * (STOPS.len() - 1) as f32;
    let i = (x.floor() as usize).min(STOPS.len() - 2);
    let f = x - i as f32;
    std::array::from_fn(|c| (STOPS[i][c] * (1.0 - f) + STOPS[i + 1][c] * f).round() as u8)
}

/// Class id of a score vector (argmax; the first on ties).
fn class_of(s: &[f32; classes::COUNT]) -> u8 {
    crate::semantics::argmax(s)
}

/// Area-weighted unit vertex normals (faces' winding gives the direction); vertices on no
/// face, or only on degenerate ones, get +z.
pub fn vertex_normals(mesh: &TriMesh) -> Vec<Vector3<f64>> {
    area_weighted_normals(mesh.vertices.len(), &mesh.faces, |i| mesh.vertices[i])
}

fn area_weighted_normals(
    n: usize,
    faces: &[[u32; 3]],
    vertex: impl Fn(usize) -> Vector3<f64>,
) -> Vec<Vector3<f64>> {
    let mut acc = vec![Vector3::zeros(); n];
    for f in faces {
        let [a, b, c] = f.map(|i| vertex(i as usize));
        let fn_ = (b - a).cross(&(c - a));
        for &i in f {
            acc[i as usize] += fn_;
        }
    }
    acc.into_iter()
        .map(|v| {
            let len = v.norm();
            if len > 1e-12 && len.is_finite() {
                v / len
            } else {
                Vector3::z()
            }
        })
        .collect()
}

/// Encodes a world-frame mesh (ENU, metres) as GLB bytes.
pub fn mesh_to_glb(mesh: &TriMesh, name: &str) -> Result<Vec<u8>, GeometryError> {
    parts_to_glb(&[std::sync::Arc::new(MapPart::from_world(mesh))], name)
}

/// [`mesh_to_glb`] with the root node's `extras`.
pub fn mesh_to_glb_with(
    mesh: &TriMesh,
    name: &str,
    extras: Option<&Value>,
) -> Result<Vec<u8>, GeometryError> {
    parts_to_glb_with(
        &[std::sync::Arc::new(MapPart::from_world(mesh))],
        name,
        extras,
    )
}

/// Area-weighted unit normals of one part (f64 arithmetic on its f32 positions), in f32.
fn part_normals(p: &MapPart) -> Vec<[f32; 3]> {
    area_weighted_normals(p.positions_m.len(), &p.faces, |i| {
        let q = p.positions_m[i];
        Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64)
    })
    .into_iter()
    .map(|u| {
        let u32_ = Vector3::new(u.x as f32, u.y as f32, u.z as f32).normalize();
        [u32_.x, u32_.y, u32_.z]
    })
    .collect()
}

/// The root node's `extras` of a map's GLB: its frame and, when the map is georeferenced,
/// its geodetic origin and the 4x4 `ecef_from_enu` (column-major, like glTF matrices),
/// so that `p_ecef = ecef_from_enu * p_vertex` for the vertex data (ENU, before the node's
/// y-up rotation).
pub fn georeference_extras(origin: Option<&crate::geodesy::GeodeticOrigin>) -> Value {
    let mut t = json!({
        "frame": "local ENU: x east, y north, z up, metres (the node rotation turns it y-up)",
    });
    if let Some(o) = origin {
        t["geodetic_origin"] = json!({
            "latitude_deg": o.latitude_deg,
            "longitude_deg": o.longitude_deg,
            "height_m": o.height_m,
            "datum": "WGS84 (EPSG:4979), ellipsoidal height",
        });
        t["ecef_from_enu"] = json!(crate::geodesy::column_major(&o.ecef_from_enu()));
    }
    json!({ "terrainmesh": t })
}

/// Encodes the parts of a merged map (world frame, ENU, metres) as one GLB primitive:
/// parts concatenated in order, `COLOR_0` only when every part has colours.
pub fn parts_to_glb(
    parts: &[std::sync::Arc<MapPart>],
    name: &str,
) -> Result<Vec<u8>, GeometryError> {
    parts_to_glb_with(parts, name, None)
}

/// [`parts_to_glb`] with the root node's `extras` (e.g. [`georeference_extras`]).
pub fn parts_to_glb_with(
    parts: &[std::sync::Arc<MapPart>],
    name: &str,
    extras: Option<&Value>,
) -> Result<Vec<u8>, GeometryError> {
    parts_to_glb_colored(parts, name, extras, GlbColor::Rgb)
}

/// Whether every part has class scores (one per vertex), so the GLB can carry classes.
pub fn parts_have_classes(parts: &[std::sync::Arc<MapPart>]) -> bool {
    !parts.is_empty()
        && parts.iter().all(|p| {
            p.class_scores
                .as_ref()
                .is_some_and(|s| s.len() == p.positions_m.len())
        })
}

/// The class property table of `EXT_structural_metadata`: names (UTF-8, UINT32 string
/// offsets) and colours (UINT8 VEC3), each section padded to 8 bytes as the extension
/// asks of property buffer views.
fn class_table_bytes() -> (Vec<u8>, [(usize, usize); 3]) {
    let pad8 = |b: &mut Vec<u8>| {
        while b.len() % 8 != 0 {
            b.push(0);
        }
    };
    let mut out = Vec::new();
    let mut offsets = Vec::with_capacity(classes::COUNT + 1);
    for n in classes::NAMES {
        offsets.push(out.len() as u32);
        out.extend_from_slice(n.as_bytes());
    }
    offsets.push(out.len() as u32);
    let names = (0, out.len());
    pad8(&mut out);
    let start = out.len();
    for o in &offsets {
        out.extend_from_slice(&o.to_le_bytes());
    }
    let string_offsets = (start, out.len() - start);
    pad8(&mut out);
    let start = out.len();
    for c in classes::COLORS {
        out.extend_from_slice(&c);
    }
    let colors = (start, out.len() - start);
    pad8(&mut out);
    (out, [names, string_offsets, colors])
}

/// [`parts_to_glb_with`] with `COLOR_0` chosen by `color`. [`GlbColor::Semantic`] on parts
/// without class scores is an error.
pub fn parts_to_glb_colored(
    parts: &[std::sync::Arc<MapPart>],
    name: &str,
    extras: Option<&Value>,
    color: GlbColor,
) -> Result<Vec<u8>, GeometryError> {
    let n: usize = parts.iter().map(|p| p.positions_m.len()).sum();
    let n_faces: usize = parts.iter().map(|p| p.faces.len()).sum();
    if n == 0 || n_faces == 0 {
        return Err(GeometryError::EmptyMesh(
            "a glTF mesh needs at least one face",
        ));
    }
    for p in parts {
        if let Some(f) = p
            .faces
            .iter()
            .find(|f| f.iter().any(|&i| i as usize >= p.positions_m.len()))
        {
            return Err(GeometryError::Mismatch(
                "mesh",
                format!("face {f:?} indexes past the vertices"),
            ));
        }
        if p.colors
            .as_ref()
            .is_some_and(|c| c.len() != p.positions_m.len())
        {
            return Err(GeometryError::Mismatch(
                "mesh",
                "one colour per vertex expected".into(),
            ));
        }
    }
    let has_classes = parts_have_classes(parts);
    if color == GlbColor::Semantic && !has_classes {
        return Err(GeometryError::Mismatch(
            "mesh",
            "semantic colours need class scores on every vertex".into(),
        ));
    }
    let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
    for p in parts.iter().flat_map(|p| p.positions_m.iter()) {
        if p.iter().any(|x| !x.is_finite()) {
            return Err(GeometryError::Mismatch(
                "mesh",
                "a vertex is not finite in f32".into(),
            ));
        }
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    // Every section is a multiple of 4 bytes (the class table, first, of 8), so they
    // follow each other unpadded; the output is allocated once, at its final size, and
    // written section by section.
    let vertex_colors: Option<Vec<[u8; 3]>> = match color {
        GlbColor::Rgb => parts.iter().all(|p| p.colors.is_some()).then(|| {
            parts
                .iter()
                .filter_map(|p| p.colors.as_ref())
                .flatten()
                .copied()
                .collect()
        }),
        GlbColor::Semantic => Some(
            parts
                .iter()
                .filter_map(|p| p.class_scores.as_ref())
                .flatten()
                .map(|s| classes::COLORS[class_of(s) as usize])
                .collect(),
        ),
        GlbColor::Elevation => {
            let span = (hi[2] - lo[2]).max(1e-6);
            Some(
                parts
                    .iter()
                    .flat_map(|p| p.positions_m.iter())
                    .map(|q| elevation_color((q[2] - lo[2]) / span))
                    .collect(),
            )
        }
    };
    let (table, table_views) = if has_classes {
        class_table_bytes()
    } else {
        (Vec::new(), [(0, 0); 3])
    };
    let base = table.len();
    let (pos_len, nor_len) = (n * 12, n * 12);
    let col_len = if vertex_colors.is_some() { n * 4 } else { 0 };
    let fid_len = if has_classes { n * 4 } else { 0 };
    let idx_len = n_faces * 12;
    let bin_len = base + pos_len + nor_len + col_len + fid_len + idx_len;
    let view = |offset: usize, len: usize, target: u32| json!({"buffer": 0, "byteOffset": offset, "byteLength": len, "target": target});
    let mut views = vec![
        view(base, pos_len, ARRAY_BUFFER),
        view(base + pos_len, nor_len, ARRAY_BUFFER),
    ];
    let mut accessors = vec![
        json!({"bufferView": 0, "componentType": FLOAT, "count": n, "type": "VEC3", "min": lo, "max": hi}),
        json!({"bufferView": 1, "componentType": FLOAT, "count": n, "type": "VEC3"}),
    ];
    let mut attributes = json!({"POSITION": 0, "NORMAL": 1});
    let mut at = base + pos_len + nor_len;
    if vertex_colors.is_some() {
        views.push(view(at, col_len, ARRAY_BUFFER));
        accessors.push(json!({"bufferView": views.len() - 1, "componentType": UNSIGNED_BYTE, "count": n, "type": "VEC4", "normalized": true}));
        attributes["COLOR_0"] = json!(accessors.len() - 1);
        at += col_len;
    }
    let mut primitive_extensions = None;
    let mut root_extensions = None;
    if has_classes {
        let mut v = view(at, fid_len, ARRAY_BUFFER);
        v["byteStride"] = json!(4);
        views.push(v);
        accessors.push(json!({"bufferView": views.len() - 1, "componentType": UNSIGNED_BYTE, "count": n, "type": "SCALAR"}));
        attributes["_FEATURE_ID_0"] = json!(accessors.len() - 1);
        at += fid_len;
        let mut present = [false; classes::COUNT];
        for s in parts
            .iter()
            .filter_map(|p| p.class_scores.as_ref())
            .flatten()
        {
            present[class_of(s) as usize] = true;
        }
        let feature_count = present.iter().filter(|&&p| p).count();
        primitive_extensions = Some(json!({"EXT_mesh_features": {"featureIds": [{
            "featureCount": feature_count, "attribute": 0, "propertyTable": 0,
            "label": "terrainmesh_class",
        }]}}));
        let first = views.len();
        for (offset, len) in table_views {
            views.push(json!({"buffer": 0, "byteOffset": offset, "byteLength": len}));
        }
        root_extensions = Some(json!({"EXT_structural_metadata": {
            "schema": {
                "id": "terrainmesh",
                "classes": {"terrain_class": {
                    "name": "TerrainMesh class",
                    "description": "Per-vertex class of the TerrainMesh paper (argmax of the vertex's class scores); the feature id is the class id",
                    "properties": {
                        "name": {"type": "STRING", "required": true},
                        "color": {"type": "VEC3", "componentType": "UINT8", "required": true,
                                  "description": "display colour, sRGB"},
                    },
                }},
            },
            "propertyTables": [{
                "name": "classes",
                "class": "terrain_class",
                "count": classes::COUNT,
                "properties": {
                    "name": {"values": first, "stringOffsets": first + 1},
                    "color": {"values": first + 2},
                },
            }],
        }}));
    }
    views.push(view(at, idx_len, ELEMENT_ARRAY_BUFFER));
    // The table's views come after the vertex and index views in the JSON, but first in the
    // buffer; the index view is the last pushed.
    accessors.push(json!({"bufferView": views.len() - 1, "componentType": UNSIGNED_INT, "count": n_faces * 3, "type": "SCALAR"}));
    let indices = accessors.len() - 1;
    let half = std::f32::consts::FRAC_1_SQRT_2;
    let mut node = json!({"name": name, "mesh": 0, "rotation": [-half, 0.0, 0.0, half]});
    let mut node_extras = extras.cloned().unwrap_or_else(|| json!({}));
    if color != GlbColor::Rgb {
        let mut c = json!({"color": color.name()});
        if color == GlbColor::Elevation {
            c["elevation_min_m"] = json!(lo[2]);
            c["elevation_max_m"] = json!(hi[2]);
        }
        node_extras["terrainmesh_color"] = c;
    }
    if node_extras != json!({}) {
        node["extras"] = node_extras;
    }
    let mut primitive = json!({"attributes": attributes, "indices": indices, "mode": 4});
    if let Some(e) = primitive_extensions {
        primitive["extensions"] = e;
    }
    let mut doc: Value = json!({
        "asset": {"version": "2.0", "generator": "terrainmesh"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [node],
        "meshes": [{"name": name, "primitives": [primitive]}],
        "accessors": accessors,
        "bufferViews": views,
        "buffers": [{"byteLength": bin_len}],
    });
    if let Some(e) = root_extensions {
        doc["extensions"] = e;
        doc["extensionsUsed"] = json!(["EXT_mesh_features", "EXT_structural_metadata"]);
    }
    let mut json_bytes =
        serde_json::to_vec(&doc).map_err(|e| GeometryError::Mismatch("gltf", e.to_string()))?;
    while json_bytes.len() % 4 != 0 {
        json_bytes.push(b' ');
    }
    let total = 12 + 8 + json_bytes.len() + 8 + bin_len;
    let total = u32::try_from(total)
        .map_err(|_| GeometryError::Mismatch("gltf", "mesh too large for GLB".into()))?;
    let mut out = Vec::with_capacity(total as usize);
    out.extend_from_slice(&GLB_MAGIC.to_le_bytes());
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&total.to_le_bytes());
    out.extend_from_slice(&(json_bytes.len() as u32).to_le_bytes());
    out.extend_from_slice(&CHUNK_JSON.to_le_bytes());
    out.extend_from_slice(&json_bytes);
    out.extend_from_slice(&(bin_len as u32).to_le_bytes());
    out.extend_from_slice(&CHUNK_BIN.to_le_bytes());
    out.extend_from_slice(&table);
    for p in parts.iter().flat_map(|p| p.positions_m.iter()) {
        for x in p {
            out.extend_from_slice(&x.to_le_bytes());
        }
    }
    for p in parts {
        for v in part_normals(p) {
            for x in v {
                out.extend_from_slice(&x.to_le_bytes());
            }
        }
    }
    if let Some(colors) = &vertex_colors {
        for c in colors {
            out.extend_from_slice(&[c[0], c[1], c[2], 255]);
        }
    }
    if has_classes {
        for s in parts
            .iter()
            .filter_map(|p| p.class_scores.as_ref())
            .flatten()
        {
            out.extend_from_slice(&[class_of(s), 0, 0, 0]);
        }
    }
    let mut base = 0u32;
    for p in parts {
        for i in p.faces.iter().flatten() {
            out.extend_from_slice(&(i + base).to_le_bytes());
        }
        base += p.positions_m.len() as u32;
    }
    debug_assert_eq!(out.len(), total as usize);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn quad() -> TriMesh {
        let mut m = TriMesh::new(
            vec![
                Vector3::new(0.0, 0.0, 1.0),
                Vector3::new(1.0, 0.0, 1.0),
                Vector3::new(0.0, 1.0, 1.0),
                Vector3::new(1.0, 1.0, 2.0),
            ],
            vec![[0, 1, 3], [0, 3, 2]],
        );
        m.colors = Some(vec![[10, 20, 30]; 4]);
        m
    }

    #[test]
    fn glb_structure_and_determinism() {
        let a = mesh_to_glb(&quad(), "t").expect("glb");
        let b = mesh_to_glb(&quad(), "t").expect("glb");
        assert_eq!(a, b);
        assert_eq!(&a[0..4], b"glTF");
        assert_eq!(
            u32::from_le_bytes([a[8], a[9], a[10], a[11]]) as usize,
            a.len()
        );
        assert_eq!(a.len() % 4, 0);
        let json_len = u32::from_le_bytes([a[12], a[13], a[14], a[15]]) as usize;
        let doc: Value = serde_json::from_slice(&a[20..20 + json_len]).expect("json");
        assert_eq!(doc["accessors"][0]["count"], 4);
        assert_eq!(doc["accessors"][0]["max"][2], 2.0);
        assert!(mesh_to_glb(&TriMesh::default(), "e").is_err());
    }

    #[test]
    fn parts_encode_like_their_concatenation() {
        let a = std::sync::Arc::new(MapPart::from_world(&quad()));
        let mut q2 = quad();
        for v in &mut q2.vertices {
            v.x += 5.0;
        }
        let b = std::sync::Arc::new(MapPart::from_world(&q2));
        let parts = [a, b];
        let merged = crate::merge::concat_parts(&parts);
        assert_eq!(
            parts_to_glb(&parts, "m").expect("parts"),
            mesh_to_glb(&merged, "m").expect("merged")
        );
    }

    #[test]
    fn normals_follow_winding() {
        let n = vertex_normals(&quad());
        // Counter-clockwise seen from +z: normals point to +z (tilted by the raised corner).
        assert!(
            n.iter()
                .all(|v| v.z > 0.5 && (v.norm() - 1.0).abs() < 1e-12)
        );
    }
}
