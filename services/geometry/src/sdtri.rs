//! SD-tri baseline (paper section VI-C): a Delaunay triangulation of the sparse points'
//! pixel positions, each vertex lifted along its pixel ray to its measured depth.

use crate::{GeometryError, Intrinsics, SparsePoint, TriMesh, init::InitSolver};
use spade::{DelaunayTriangulation, HasPosition, Point2, Triangulation};

#[derive(Debug, Clone, Copy)]
struct IndexedPixel {
    position: Point2<f64>,
    index: usize,
}

impl HasPosition for IndexedPixel {
    type Scalar = f64;
    fn position(&self) -> Point2<f64> {
        self.position
    }
}

/// Builds the SD-tri mesh in the camera frame. Points at an identical pixel position keep
/// one of them. Faces are wound like the grid mesh (normal away from the camera).
pub fn sdtri_mesh(k: &Intrinsics, points: &[SparsePoint]) -> Result<TriMesh, GeometryError> {
    InitSolver::validate_points(k, points)?;
    let pixels: Vec<IndexedPixel> = points
        .iter()
        .enumerate()
        .map(|(index, p)| IndexedPixel {
            position: Point2::new(p.u, p.v),
            index,
        })
        .collect();
    let tri = DelaunayTriangulation::<IndexedPixel>::bulk_load(pixels)
        .map_err(|e| GeometryError::Solver(format!("delaunay: {e:?}")))?;
    if tri.num_inner_faces() == 0 {
        return Err(GeometryError::TooFewPoints(tri.num_vertices()));
    }
    // Compact vertex list in triangulation order.
    let mut vertices = Vec::with_capacity(tri.num_vertices());
    for v in tri.vertices() {
        let p = points[v.data().index];
        vertices.push(k.unproject(p.u, p.v, p.depth_m));
    }
    let mut faces = Vec::with_capacity(tri.num_inner_faces());
    for f in tri.inner_faces() {
        let [a, b, c] = f.vertices().map(|v| v.fix().index() as u32);
        let [pa, pb, pc] = f.positions();
        // Same orientation as the grid: positive cross product in (u, v) pixel coordinates.
        let cross = (pb.x - pa.x) * (pc.y - pa.y) - (pc.x - pa.x) * (pb.y - pa.y);
        faces.push(if cross > 0.0 { [a, b, c] } else { [a, c, b] });
    }
    Ok(TriMesh::new(vertices, faces))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn delaunay_properties_hold() {
        let k = Intrinsics::sensat_urban();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let pts: Vec<SparsePoint> = (0..300)
            .map(|_| {
                SparsePoint::at_pixel(
                    rng.random_range(0..512),
                    rng.random_range(0..512),
                    rng.random_range(50.0..90.0),
                )
            })
            .collect();
        let mesh = sdtri_mesh(&k, &pts).expect("mesh");
        let pix: Vec<(f64, f64)> = mesh
            .vertices
            .iter()
            .map(|v| k.project(v).expect("front"))
            .collect();
        let mut distinct: Vec<(i64, i64)> = pts.iter().map(|p| (p.u as i64, p.v as i64)).collect();
        distinct.sort_unstable();
        distinct.dedup();
        assert_eq!(mesh.vertices.len(), distinct.len());
        // Lifted vertices lie on their measured depths.
        for v in &mesh.vertices {
            assert!(v.z >= 50.0 && v.z <= 90.0);
        }
        // Empty circumcircle: no vertex strictly inside any face's circumcircle.
        for f in &mesh.faces {
            let [a, b, c] = f.map(|i| pix[i as usize]);
            let d = 2.0 * (a.0 * (b.1 - c.1) + b.0 * (c.1 - a.1) + c.0 * (a.1 - b.1));
            let sq = |p: (f64, f64)| p.0 * p.0 + p.1 * p.1;
            let ux = (sq(a) * (b.1 - c.1) + sq(b) * (c.1 - a.1) + sq(c) * (a.1 - b.1)) / d;
            let uy = (sq(a) * (c.0 - b.0) + sq(b) * (a.0 - c.0) + sq(c) * (b.0 - a.0)) / d;
            let r2 = (a.0 - ux).powi(2) + (a.1 - uy).powi(2);
            for p in &pix {
                assert!((p.0 - ux).powi(2) + (p.1 - uy).powi(2) >= r2 * (1.0 - 1e-9));
            }
            // Orientation: normal away from the camera.
            let [va, vb, vc] = f.map(|i| mesh.vertices[i as usize]);
            assert!((vb - va).cross(&(vc - va)).dot(&va) > 0.0);
        }
        // Euler: a triangulated convex hull with V vertices and h hull vertices has
        // 2V - h - 2 faces.
        let hull = pix.len() * 2 - 2 - mesh.faces.len();
        assert!(hull >= 3 && hull < pix.len());
    }

    #[test]
    fn collinear_points_are_an_error() {
        let k = Intrinsics::sensat_urban();
        let pts: Vec<_> = (0..5)
            .map(|i| SparsePoint::at_pixel(10, 10 + i, 5.0))
            .collect();
        assert!(sdtri_mesh(&k, &pts).is_err());
    }
}
