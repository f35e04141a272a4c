//! Indexed triangle meshes with optional per-vertex attributes.

use crate::{GeometryError, Pose, classes};
use nalgebra::Vector3;
use rand::Rng;

/// An indexed triangle mesh. Frame and units are those of the producer (camera-frame
/// metres for local meshes, world-frame metres after [`TriMesh::transformed`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TriMesh {
    pub vertices: Vec<Vector3<f64>>,
    pub faces: Vec<[u32; 3]>,
    /// Optional per-vertex RGB colours.
    pub colors: Option<Vec<[u8; 3]>>,
    /// Optional per-vertex texture coordinates (0..1, v down, like images).
    pub uvs: Option<Vec<[f32; 2]>>,
    /// Optional per-vertex class scores (logits or probabilities), one per class.
    pub class_scores: Option<Vec<[f32; classes::COUNT]>>,
}

impl TriMesh {
    pub fn new(vertices: Vec<Vector3<f64>>, faces: Vec<[u32; 3]>) -> Self {
        Self {
            vertices,
            faces,
            ..Default::default()
        }
    }

    /// Area of each face.
    pub fn face_areas(&self) -> Vec<f64> {
        self.faces
            .iter()
            .map(|f| {
                let [a, b, c] = f.map(|i| self.vertices[i as usize]);
                0.5 * (b - a).cross(&(c - a)).norm()
            })
            .collect()
    }

    /// Total surface area.
    pub fn area(&self) -> f64 {
        self.face_areas().iter().sum()
    }

    /// Axis-aligned bounds `(min, max)`; `None` for a mesh without vertices.
    pub fn bounds(&self) -> Option<(Vector3<f64>, Vector3<f64>)> {
        let first = *self.vertices.first()?;
        Some(
            self.vertices
                .iter()
                .fold((first, first), |(lo, hi), v| (lo.inf(v), hi.sup(v))),
        )
    }

    /// Draws `count` points uniformly over the surface (area-weighted face choice, then a
    /// uniform point in the face). Degenerate meshes give an error.
    pub fn sample_surface<R: Rng>(
        &self,
        count: usize,
        rng: &mut R,
    ) -> Result<Vec<[f64; 3]>, GeometryError> {
        let areas = self.face_areas();
        let mut cumulative = Vec::with_capacity(areas.len());
        let mut total = 0.0;
        for a in &areas {
            total += a;
            cumulative.push(total);
        }
        if !(total > 0.0) || !total.is_finite() {
            return Err(GeometryError::EmptyMesh("surface has zero area"));
        }
        let mut out = Vec::with_capacity(count);
        for _ in 0..count {
            let x = rng.random::<f64>() * total;
            let fi = cumulative.partition_point(|c| *c < x).min(areas.len() - 1);
            let [a, b, c] = self.faces[fi].map(|i| self.vertices[i as usize]);
            let (mut r1, mut r2) = (rng.random::<f64>(), rng.random::<f64>());
            if r1 + r2 > 1.0 {
                r1 = 1.0 - r1;
                r2 = 1.0 - r2;
            }
            let p = a + (b - a) * r1 + (c - a) * r2;
            out.push([p.x, p.y, p.z]);
        }
        Ok(out)
    }

    /// This mesh with every vertex mapped by `pose` (e.g. camera frame to world frame).
    pub fn transformed(&self, world_from_camera: &Pose) -> Self {
        let mut out = self.clone();
        for v in &mut out.vertices {
            *v = world_from_camera.world_from_camera(v);
        }
        out
    }

    /// Wavefront OBJ text (positions and faces; 1-based indices).
    pub fn to_obj(&self) -> String {
        let mut s = String::with_capacity(self.vertices.len() * 40 + self.faces.len() * 20);
        for (i, v) in self.vertices.iter().enumerate() {
            match &self.colors {
                Some(c) => {
                    let c = c[i];
                    s.push_str(&format!(
                        "v {:.6} {:.6} {:.6} {:.4} {:.4} {:.4}\n",
                        v.x,
                        v.y,
                        v.z,
                        c[0] as f64 / 255.0,
                        c[1] as f64 / 255.0,
                        c[2] as f64 / 255.0
                    ));
                }
                None => s.push_str(&format!("v {:.6} {:.6} {:.6}\n", v.x, v.y, v.z)),
            }
        }
        for f in &self.faces {
            s.push_str(&format!("f {} {} {}\n", f[0] + 1, f[1] + 1, f[2] + 1));
        }
        s
    }

    /// The texture coordinate of every vertex of an OBJ file (`f v/vt ...` lines; the first
    /// use of each vertex wins; `None` for a vertex no face gives one), for reading a
    /// per-vertex attribute back from a texture.
    pub fn obj_vertex_texcoords(text: &str) -> Result<Vec<Option<[f64; 2]>>, GeometryError> {
        let bad = |ln: usize, what: &str| {
            GeometryError::Mismatch("obj", format!("line {}: {what}", ln + 1))
        };
        let (mut nv, mut vts, mut uv) = (0usize, Vec::new(), Vec::new());
        for (ln, line) in text.lines().enumerate() {
            let mut it = line.split_whitespace();
            match it.next() {
                Some("v") => nv += 1,
                Some("vt") => {
                    let t: Vec<f64> = it.take(2).filter_map(|s| s.parse().ok()).collect();
                    if t.len() != 2 || t.iter().any(|v| !v.is_finite()) {
                        return Err(bad(ln, "bad texture coordinate"));
                    }
                    vts.push([t[0], t[1]]);
                }
                Some("f") => {
                    uv.resize(nv, None);
                    for tok in it {
                        let mut parts = tok.split('/');
                        let (Some(v), Some(t)) = (parts.next(), parts.next()) else {
                            return Err(bad(ln, "face without texture coordinates"));
                        };
                        let (v, t): (usize, usize) = match (v.parse(), t.parse()) {
                            (Ok(v), Ok(t)) if v >= 1 && t >= 1 => (v, t),
                            _ => return Err(bad(ln, "bad face index")),
                        };
                        let (Some(slot), Some(coord)) = (uv.get_mut(v - 1), vts.get(t - 1)) else {
                            return Err(bad(ln, "face index out of range"));
                        };
                        slot.get_or_insert(*coord);
                    }
                }
                _ => {}
            }
        }
        uv.resize(nv, None);
        Ok(uv)
    }

    /// Parses the positions and triangles of a Wavefront OBJ file (`v` and `f` records;
    /// texture/normal references and polygons are handled, polygons fan-triangulated).
    pub fn from_obj(text: &str) -> Result<Self, GeometryError> {
        let mut vertices = Vec::new();
        let mut faces = Vec::new();
        for (ln, line) in text.lines().enumerate() {
            let mut it = line.split_whitespace();
            match it.next() {
                Some("v") => {
                    let xyz: Vec<f64> = it.take(3).filter_map(|s| s.parse().ok()).collect();
                    if xyz.len() != 3 || xyz.iter().any(|v| !v.is_finite()) {
                        return Err(GeometryError::Mismatch(
                            "obj",
                            format!("line {}: bad vertex", ln + 1),
                        ));
                    }
                    vertices.push(Vector3::new(xyz[0], xyz[1], xyz[2]));
                }
                Some("f") => {
                    let mut idx = Vec::new();
                    for tok in it {
                        let first = tok.split('/').next().unwrap_or("");
                        let i: i64 = first.parse().map_err(|_| {
                            GeometryError::Mismatch(
                                "obj",
                                format!("line {}: bad face index", ln + 1),
                            )
                        })?;
                        let i = if i < 0 {
                            vertices.len() as i64 + i
                        } else {
                            i - 1
                        };
                        if i < 0 || i as usize >= vertices.len() {
                            return Err(GeometryError::Mismatch(
                                "obj",
                                format!("line {}: index out of range", ln + 1),
                            ));
                        }
                        idx.push(i as u32);
                    }
                    for k in 1..idx.len().saturating_sub(1) {
                        faces.push([idx[0], idx[k], idx[k + 1]]);
                    }
                }
                _ => {}
            }
        }
        if faces.is_empty() {
            return Err(GeometryError::EmptyMesh("obj has no faces"));
        }
        Ok(Self::new(vertices, faces))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn samples_are_uniform_over_area() {
        // Two triangles covering [0,1]x[0,1] and [1,3]x[0,1]: 1/3 of the samples fall left.
        let v = vec![
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::new(1.0, 1.0, 0.0),
            Vector3::new(0.0, 1.0, 0.0),
            Vector3::new(3.0, 0.0, 0.0),
            Vector3::new(3.0, 1.0, 0.0),
        ];
        let m = TriMesh::new(v, vec![[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2]]);
        assert!((m.area() - 3.0).abs() < 1e-12);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let s = m.sample_surface(30000, &mut rng).expect("samples");
        let left = s.iter().filter(|p| p[0] < 1.0).count() as f64 / s.len() as f64;
        assert!((left - 1.0 / 3.0).abs() < 0.01, "{left}");
        assert!(
            s.iter()
                .all(|p| p[0] >= 0.0 && p[0] <= 3.0 && p[1] >= 0.0 && p[1] <= 1.0)
        );
    }

    #[test]
    fn obj_round_trip() {
        let m = TriMesh::new(
            vec![
                Vector3::new(0.0, 0.0, 1.0),
                Vector3::new(1.0, 0.0, 1.0),
                Vector3::new(0.0, 1.0, 2.0),
            ],
            vec![[0, 1, 2]],
        );
        let back = TriMesh::from_obj(&m.to_obj()).expect("parse");
        assert_eq!(back.faces, m.faces);
        assert!((back.vertices[2] - m.vertices[2]).norm() < 1e-6);
    }
}
