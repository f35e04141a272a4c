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
}

impl Method {
    /// The name used in tables and JSON: `sdtri`, `init_1024`, ...
    pub fn name(&self) -> String {
        match self {
            Method::SdTri => "sdtri".into(),
            Method::Init { grid_n } => format!("init_{}", grid_n * grid_n),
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
            Method::Init { grid_n } => {
                let solver = self.solver(grid_n, k)?;
                let weights = sigma_m
                    .map(|s| inverse_depth_weights(points, s))
                    .transpose()?;
                let r = solver.solve_weighted(points, weights.as_deref())?;
                Ok(TriMesh::new(
                    r.vertices_camera_m,
                    solver.grid().faces.clone(),
                ))
            }
        }
    }
}
