//! Global map merging strategies.
//!
//! A local mesh arrives in its camera frame with faces wound away from the camera; in the
//! map it is moved to the world frame (`V R^T + 1 p^T`, paper section III) and its winding
//! reversed so its normals face the camera that saw it (up, for a nadir drone).

use crate::{Pose, TriMesh};

/// A local mesh in the world frame, normals facing the camera.
pub fn to_world(local_camera_m: &TriMesh, world_from_camera: &Pose) -> TriMesh {
    let mut m = local_camera_m.transformed(world_from_camera);
    for f in &mut m.faces {
        f.swap(1, 2);
    }
    m
}

/// How a map grows by one local mesh at a time. Meshes are added in map-sequence order, so
/// the result depends only on the sequence of meshes.
pub trait MergeStrategy: Send + Sync + std::fmt::Debug {
    /// Short name for logs and `/maps`.
    fn name(&self) -> &'static str;
    /// Adds one world-frame local mesh.
    fn add(&mut self, world_mesh: &TriMesh);
    /// The merged mesh.
    fn mesh(&self) -> &TriMesh;
}

/// Appends a per-vertex attribute; the result has it only if every part had it.
fn concat_attribute<T: Clone>(
    merged: Option<Vec<T>>,
    new: &Option<Vec<T>>,
    merged_has_vertices: bool,
) -> Option<Vec<T>> {
    match (merged, new) {
        (Some(mut m), Some(n)) => {
            m.extend_from_slice(n);
            Some(m)
        }
        (None, Some(n)) if !merged_has_vertices => Some(n.clone()),
        _ => None,
    }
}

/// The paper's "simple stacking" baseline: every local mesh is kept side by side.
#[derive(Debug, Default, Clone)]
pub struct SimpleStacking {
    merged: TriMesh,
}

impl MergeStrategy for SimpleStacking {
    fn name(&self) -> &'static str {
        "stacking"
    }

    fn add(&mut self, world_mesh: &TriMesh) {
        let base = self.merged.vertices.len() as u32;
        let had = !self.merged.vertices.is_empty();
        let n_new = world_mesh.vertices.len();
        self.merged.vertices.extend_from_slice(&world_mesh.vertices);
        self.merged
            .faces
            .extend(world_mesh.faces.iter().map(|f| f.map(|i| i + base)));
        // Attributes are kept only while every part has them.
        self.merged.colors = concat_attribute(self.merged.colors.take(), &world_mesh.colors, had);
        self.merged.class_scores = concat_attribute(
            self.merged.class_scores.take(),
            &world_mesh.class_scores,
            had,
        );
        debug_assert!(
            self.merged
                .colors
                .as_ref()
                .is_none_or(|c| c.len() == base as usize + n_new)
        );
    }

    fn mesh(&self) -> &TriMesh {
        &self.merged
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn stacking_concatenates_and_world_meshes_face_the_camera() {
        // A nadir camera 100 m up looking down at a local triangle.
        let pose = Pose::from_axes(
            Vector3::new(5.0, 6.0, 100.0),
            nalgebra::Matrix3::from_columns(&[
                Vector3::new(0.0, -1.0, 0.0),
                Vector3::new(-1.0, 0.0, 0.0),
                Vector3::new(0.0, 0.0, -1.0),
            ]),
        );
        let local = TriMesh::new(
            vec![
                Vector3::new(0.0, 0.0, 100.0),
                Vector3::new(1.0, 0.0, 100.0),
                Vector3::new(1.0, 1.0, 100.0),
            ],
            vec![[0, 1, 2]],
        );
        // Local winding: normal away from the camera (+z camera).
        let [a, b, c] = local.faces[0].map(|i| local.vertices[i as usize]);
        assert!((b - a).cross(&(c - a)).z > 0.0);
        let w = to_world(&local, &pose);
        let [a, b, c] = w.faces[0].map(|i| w.vertices[i as usize]);
        assert!(
            (b - a).cross(&(c - a)).z > 0.0,
            "world normal must point up"
        );
        assert!(w.vertices.iter().all(|v| v.z.abs() < 1e-9));
        let mut s = SimpleStacking::default();
        s.add(&w);
        s.add(&w);
        assert_eq!(s.mesh().vertices.len(), 6);
        assert_eq!(s.mesh().faces[1], [3, 4, 5].map(|i| w.faces[0][i - 3] + 3));
    }
}
