//! The per-frame reconstruction methods that need no learned model.

use crate::init::inverse_depth_weights;
use crate::{
    GeometryError, GridMesh, InitSolver, Intrinsics, SparsePoint, TriMesh, sdtri::sdtri_mesh,
};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// A reconstruction method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Method {
    /// Delaunay over the sparse points, lifted by their depths.
    SdTri,
    /// Closed-form grid initialization with `n x n` vertices.
    Init { grid_n: usize },
    /// The same grid initialization with a prior from SD-tri: every vertex inside the
    /// points' triangulation gains a row pulling its inverse depth to the
    /// triangulation's at its pixel, weighted [`TRIANGULATION_PRIOR_WEIGHT`]. The mesh
    /// then interpolates between the points as SD-tri does instead of only smoothing
    /// them, and the paper's Laplacian carries it on beyond the points' hull. It keeps
    /// the grid, which the learned stages read.
    InitTri { grid_n: usize },
}

/// Weight of [`Method::InitTri`]'s prior row per vertex, against data rows of mean weight
/// one: a vertex's prior weighs as much as one average keypoint. Chosen from 0.3, 1, 2, 3
/// and 10 on flights over the training areas (`training/README.md`): 1 has the best
/// worst case and within 0.3 % of the best mean.
pub const TRIANGULATION_PRIOR_WEIGHT: f64 = 1.0;

impl Method {
    /// The name used in tables and JSON: `sdtri`, `init_1024`, ...
    pub fn name(&self) -> String {
        match self {
            Method::SdTri => "sdtri".into(),
            Method::Init { grid_n } => format!("init_{}", grid_n * grid_n),
            Method::InitTri { grid_n } => format!("init_tri_{}", grid_n * grid_n),
        }
    }

    /// The grid's vertices per side (`None` for SD-tri).
    pub fn grid_n(&self) -> Option<usize> {
        match self {
            Method::SdTri => None,
            Method::Init { grid_n } | Method::InitTri { grid_n } => Some(*grid_n),
        }
    }
}

/// Grid size and camera (focal lengths and principal point as bits, image size).
type SolverKey = (usize, [u64; 4], u32, u32);

/// Caches one [`InitSolver`] per grid size and camera, so the symbolic factorization is
/// made once and reused for every frame. Shareable between threads.
#[derive(Debug, Default)]
pub struct Reconstructor {
    solvers: Mutex<HashMap<SolverKey, Arc<InitSolver>>>,
}

impl Reconstructor {
    pub fn new() -> Self {
        Self::default()
    }

    /// The solver for a grid size and camera, built on first use.
    pub fn solver(&self, grid_n: usize, k: &Intrinsics) -> Result<Arc<InitSolver>, GeometryError> {
        let key = (
            grid_n,
            [k.fx, k.fy, k.cx, k.cy].map(f64::to_bits),
            k.width,
            k.height,
        );
        // The cache only ever gains complete entries, so a poisoned lock is still valid.
        let mut map = self.solvers.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(s) = map.get(&key) {
            return Ok(s.clone());
        }
        let solver = Arc::new(InitSolver::new(
            GridMesh::new(grid_n, k.width, k.height)?,
            *k,
        )?);
        map.insert(key, solver.clone());
        Ok(solver)
    }

    /// Runs `method` on one frame's sparse points; the mesh is in the camera frame, metres.
    pub fn run(
        &self,
        method: Method,
        k: &Intrinsics,
        points: &[SparsePoint],
    ) -> Result<TriMesh, GeometryError> {
        self.run_with_sigma(method, k, points, None)
    }

    /// [`Reconstructor::run`] with optional per-point depth standard deviations (metres):
    /// the initialization then weighs each point by its inverse-depth precision
    /// ([`inverse_depth_weights`]); SD-tri ignores them.
    pub fn run_with_sigma(
        &self,
        method: Method,
        k: &Intrinsics,
        points: &[SparsePoint],
        sigma_m: Option<&[f64]>,
    ) -> Result<TriMesh, GeometryError> {
        match method {
            Method::SdTri => sdtri_mesh(k, points),
            Method::Init { grid_n } | Method::InitTri { grid_n } => {
                let solver = self.solver(grid_n, k)?;
                let weights = sigma_m
                    .map(|s| inverse_depth_weights(points, s))
                    .transpose()?;
                let r = if matches!(method, Method::InitTri { .. }) {
                    let prior = triangulation_prior(k, solver.grid(), points)?;
                    solver.solve_anchored(
                        points,
                        weights.as_deref(),
                        &prior,
                        TRIANGULATION_PRIOR_WEIGHT,
                    )?
                } else {
                    solver.solve_weighted(points, weights.as_deref())?
                };
                Ok(TriMesh::new(
                    r.vertices_camera_m,
                    solver.grid().faces.clone(),
                ))
            }
        }
    }
}

/// SD-tri's inverse depth (1/m) at every grid vertex's pixel, `None` outside the points'
/// triangulation. Points that cannot be triangulated (fewer than three distinct pixels,
/// or all on one line) give no prior at all: the paper's init then stands alone.
pub fn triangulation_prior(
    k: &Intrinsics,
    grid: &GridMesh,
    points: &[SparsePoint],
) -> Result<Vec<Option<f64>>, GeometryError> {
    let tri = match sdtri_mesh(k, points) {
        Ok(mesh) => mesh,
        Err(GeometryError::TooFewPoints(_) | GeometryError::Solver(_)) => {
            return Ok(vec![None; grid.vertex_count()]);
        }
        Err(e) => return Err(e),
    };
    let pixels: Vec<(f64, f64)> = grid.pixels.iter().map(|p| (p[0], p[1])).collect();
    Ok(
        crate::raster::depths_at_pixels(k, &tri.vertices, &tri.faces, &pixels)
            .into_iter()
            .map(|depth_m| {
                depth_m
                    .filter(|z| z.is_finite() && *z > 0.0)
                    .map(|z| 1.0 / z)
            })
            .collect(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Inverse depth of a tilted plane, affine in the pixel: `1/z = a + b u + c v`.
    fn plane_inverse_depth(u: f64, v: f64) -> f64 {
        1.0 / 80.0 + 2e-5 * (u - 256.0) - 1.2e-5 * (v - 256.0)
    }

    fn plane_points(count: usize, seed: u64) -> Vec<SparsePoint> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..count)
            .map(|_| {
                let (row, col) = (rng.random_range(0..512), rng.random_range(0..512));
                let p = SparsePoint::at_pixel(row, col, 1.0);
                SparsePoint {
                    depth_m: 1.0 / plane_inverse_depth(p.u, p.v),
                    ..p
                }
            })
            .collect()
    }

    /// SD-tri is exact on a plane (its triangles lie in it), so the prior is the plane's
    /// depth at every anchored vertex, and the anchored init follows a tilted plane closely
    /// where the paper's Laplacian, which annihilates only constants, bends it.
    #[test]
    fn the_triangulation_prior_follows_a_tilted_plane() {
        let k = Intrinsics::sensat_urban();
        let rec = Reconstructor::new();
        let pts = plane_points(1000, 21);
        let grid = GridMesh::new(32, 512, 512).expect("grid");
        let prior = triangulation_prior(&k, &grid, &pts).expect("prior");
        let anchored: Vec<usize> = (0..prior.len()).filter(|i| prior[*i].is_some()).collect();
        assert!(anchored.len() > 800, "{} anchored", anchored.len());
        // The prior is the plane's at the centre of the pixel holding the vertex, at most
        // half a pixel away in u and in v: off by at most (2e-5 + 1.2e-5) / 2 per metre.
        for &i in &anchored {
            let [u, v] = grid.pixels[i];
            let off = (prior[i].expect("anchored") - plane_inverse_depth(u, v)).abs();
            assert!(off <= 1.6e-5 + 1e-12, "vertex {i}: prior off by {off} / m");
        }
        let worst = |method: Method| {
            let mesh = rec.run(method, &k, &pts).expect("init");
            anchored
                .iter()
                .map(|&i| {
                    let [u, v] = grid.pixels[i];
                    (mesh.vertices[i].z * plane_inverse_depth(u, v) - 1.0).abs()
                })
                .fold(0.0f64, f64::max)
        };
        let (paper, tri) = (
            worst(Method::Init { grid_n: 32 }),
            worst(Method::InitTri { grid_n: 32 }),
        );
        assert!(
            tri < 5e-3 && tri < 0.5 * paper,
            "init_tri {tri}, paper {paper}"
        );
    }

    /// Points that cannot be triangulated give no prior: the anchored init is the paper's.
    #[test]
    fn collinear_points_leave_the_paper_init() {
        let k = Intrinsics::sensat_urban();
        let rec = Reconstructor::new();
        let pts: Vec<SparsePoint> = (0..40)
            .map(|i| SparsePoint::at_pixel(100 + 5 * i, 100 + 5 * i, 50.0 + i as f64))
            .collect();
        let grid = GridMesh::new(8, 512, 512).expect("grid");
        assert!(
            triangulation_prior(&k, &grid, &pts)
                .expect("prior")
                .iter()
                .all(Option::is_none)
        );
        let paper = rec.run(Method::Init { grid_n: 8 }, &k, &pts).expect("init");
        let tri = rec
            .run(Method::InitTri { grid_n: 8 }, &k, &pts)
            .expect("init");
        assert_eq!(paper.vertices, tri.vertices);
        assert_eq!(Method::InitTri { grid_n: 8 }.name(), "init_tri_64");
    }
}
