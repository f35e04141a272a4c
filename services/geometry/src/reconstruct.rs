//! The per-frame reconstruction methods that need no learned model.

use crate::{
    GeometryError, GridMesh, InitSolver, Intrinsics, SparsePoint, TriMesh, sdtri::sdtri_mesh,
};
use std::collections::HashMap;
use std::collections::hash_map::Entry;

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

/// Caches one [`InitSolver`] per grid size and camera, so the symbolic factorization is
/// made once and reused for every frame.
#[derive(Debug, Default)]
pub struct Reconstructor {
    solvers: HashMap<(usize, [u64; 4], u32, u32), InitSolver>,
}

impl Reconstructor {
    pub fn new() -> Self {
        Self::default()
    }

    /// The solver for a grid size and camera, built on first use.
    pub fn solver(&mut self, grid_n: usize, k: &Intrinsics) -> Result<&InitSolver, GeometryError> {
        let key = (
            grid_n,
            [k.fx, k.fy, k.cx, k.cy].map(f64::to_bits),
            k.width,
            k.height,
        );
        match self.solvers.entry(key) {
            Entry::Occupied(e) => Ok(e.into_mut()),
            Entry::Vacant(v) => {
                let solver = InitSolver::new(GridMesh::new(grid_n, k.width, k.height)?, *k)?;
                Ok(v.insert(solver))
            }
        }
    }

    /// Runs `method` on one frame's sparse points; the mesh is in the camera frame, metres.
    pub fn run(
        &mut self,
        method: Method,
        k: &Intrinsics,
        points: &[SparsePoint],
    ) -> Result<TriMesh, GeometryError> {
        match method {
            Method::SdTri => sdtri_mesh(k, points),
            Method::Init { grid_n } => {
                let solver = self.solver(grid_n, k)?;
                let r = solver.solve(points)?;
                Ok(TriMesh::new(
                    r.vertices_camera_m,
                    solver.grid().faces.clone(),
                ))
            }
        }
    }
}
