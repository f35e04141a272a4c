//! Closed-form mesh initialization (paper eq. 11-14).
//!
//! For sparse points with inverse depths `rho` and the barycentric rows `B` of their
//! pixel centres in the flat grid, the vertex inverse depths are
//! `lambda* = (B^T B + w L_n^T L_n)^-1 B^T rho`, with `w = (w_lap * N_s / n)^2`,
//! `w_lap = 0.5` (REFERENCE.md: the authors append `L_n` rows scaled by `w_lap N_s / n`).
//!
//! The normal matrix is solved with faer's sparse Cholesky. Its pattern lies inside that of
//! `L_n^T L_n + I` (a face's vertices are mutual neighbours), so that pattern, the
//! factorization's symbolic part, and the slots each face writes to are built once per
//! grid and reused for every frame. The fill-reducing ordering is a nested dissection of
//! the grid with two-vertex-wide separators (the pattern couples vertices two rings
//! apart), and the factorization is supernodal: on a 32 x 32 grid this numeric
//! factorization is about 4x faster than faer's default (AMD, simplicial).

use crate::{GeometryError, GridMesh, Intrinsics, SparsePoint};
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::perm::PermRef;
use faer::sparse::linalg::SupernodalThreshold;
use faer::sparse::linalg::cholesky::{
    CholeskySymbolicParams, LltRef, SymbolicCholesky, SymmetricOrdering,
    factorize_symbolic_cholesky,
};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMat};
use faer::{Conj, Mat, Par, Side};
use nalgebra::Vector3;
use std::sync::{Arc, Mutex};

/// Nested-dissection order of the vertices of rows `r0..r1` x columns `c0..c1` of an
/// `n`-wide grid: both halves first, then the two-vertex-wide separator between them.
fn nested_dissection(r0: usize, r1: usize, c0: usize, c1: usize, n: usize, out: &mut Vec<usize>) {
    let (h, w) = (r1 - r0, c1 - c0);
    if h * w <= 16 || (h < 5 && w < 5) {
        for r in r0..r1 {
            for c in c0..c1 {
                out.push(r * n + c);
            }
        }
        return;
    }
    if w >= h {
        let m = c0 + w / 2 - 1;
        nested_dissection(r0, r1, c0, m, n, out);
        nested_dissection(r0, r1, m + 2, c1, n, out);
        for r in r0..r1 {
            out.push(r * n + m);
            out.push(r * n + m + 1);
        }
    } else {
        let m = r0 + h / 2 - 1;
        nested_dissection(r0, m, c0, c1, n, out);
        nested_dissection(m + 2, r1, c0, c1, n, out);
        for r in m..m + 2 {
            for c in c0..c1 {
                out.push(r * n + c);
            }
        }
    }
}

/// Reusable numeric storage: factor values and scratch memory.
struct Workspace {
    l_values: Vec<f64>,
    stack: MemBuffer,
}

impl std::fmt::Debug for Workspace {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Workspace")
            .field("l_values", &self.l_values.len())
            .finish()
    }
}

/// The paper's Laplacian weight before scaling by `N_s / n`.
pub const DEFAULT_LAPLACIAN_WEIGHT: f64 = 0.5;

/// Smallest depth standard deviation a weight assumes, as a fraction of the depth (a
/// reported sigma of 0 would otherwise give one point all the weight).
pub const MIN_RELATIVE_SIGMA: f64 = 1e-3;
/// Weights are kept within this factor of their median, so a handful of points with
/// tiny reported sigmas cannot pin the mesh on their own.
pub const MAX_WEIGHT_RATIO: f64 = 30.0;

/// Checks per-point depth standard deviations: one per point, each finite and >= 0.
pub fn validate_sigmas(points: &[SparsePoint], sigma_m: &[f64]) -> Result<(), GeometryError> {
    if sigma_m.len() != points.len() {
        return Err(GeometryError::Mismatch(
            "keypoint sigmas",
            format!("{} sigmas for {} points", sigma_m.len(), points.len()),
        ));
    }
    if let Some(i) = sigma_m.iter().position(|s| !(s.is_finite() && *s >= 0.0)) {
        return Err(GeometryError::Mismatch(
            "keypoint sigmas",
            format!("sigma_m[{i}] = {}: must be finite and >= 0", sigma_m[i]),
        ));
    }
    Ok(())
}

/// Data-row weights of eq. 13 from per-point depth standard deviations: the solve is in
/// inverse depth, whose standard deviation is `sigma_rho = sigma_d / d^2`, so a point
/// weighs `1 / sigma_rho^2`. Weights are bounded to [`MAX_WEIGHT_RATIO`] around their
/// median and scaled to mean 1, so the data term keeps the paper's total weight `N_s`
/// against the Laplacian. Scaling every depth and sigma by one factor leaves the
/// weights unchanged. Errors on a length mismatch or a negative or non-finite sigma.
pub fn inverse_depth_weights(
    points: &[SparsePoint],
    sigma_m: &[f64],
) -> Result<Vec<f64>, GeometryError> {
    validate_sigmas(points, sigma_m)?;
    let mut raw = Vec::with_capacity(points.len());
    for (index, (p, s)) in points.iter().zip(sigma_m).enumerate() {
        if !(p.depth_m.is_finite() && p.depth_m > 0.0) {
            return Err(GeometryError::BadDepth {
                index,
                depth_m: p.depth_m,
            });
        }
        let sigma_d = s.max(MIN_RELATIVE_SIGMA * p.depth_m);
        let sigma_rho = sigma_d / (p.depth_m * p.depth_m);
        raw.push(1.0 / (sigma_rho * sigma_rho));
    }
    if raw.is_empty() {
        return Ok(raw);
    }
    let mut sorted = raw.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[sorted.len() / 2];
    for w in &mut raw {
        *w = w.clamp(median / MAX_WEIGHT_RATIO, median * MAX_WEIGHT_RATIO);
    }
    let mean = raw.iter().sum::<f64>() / raw.len() as f64;
    Ok(raw.into_iter().map(|w| w / mean).collect())
}

/// Reusable solver for one grid size and camera.
#[derive(Debug, Clone)]
pub struct InitSolver {
    grid: GridMesh,
    intrinsics: Intrinsics,
    laplacian_weight: f64,
    /// Lower-triangular CSC pattern of `L^T L + I`.
    pattern: SymbolicSparseColMat<usize>,
    /// Values of `L^T L` in that pattern.
    ltl_values: Vec<f64>,
    /// Per face, the value slots of its 3x3 block, `[p][q]` for row = max, col = min.
    face_slots: Vec<[[usize; 3]; 3]>,
    /// Per vertex, the value slot of its diagonal entry.
    diagonal_slots: Vec<usize>,
    symbolic: Arc<SymbolicCholesky<usize>>,
    rays: Vec<Vector3<f64>>,
    /// Buffers reused across solves (a solver shared between threads allocates its own
    /// when another thread holds them).
    workspace: Arc<Mutex<Option<Workspace>>>,
}

/// The initialized mesh: per-vertex inverse depths and camera-frame vertices.
#[derive(Debug, Clone)]
pub struct InitResult {
    /// Solved inverse depth per vertex, 1/m (after clamping, see [`InitSolver::solve`]).
    pub inverse_depth_per_m: Vec<f64>,
    /// Vertices in the camera frame, metres.
    pub vertices_camera_m: Vec<Vector3<f64>>,
    /// Number of vertices whose inverse depth had to be clamped.
    pub clamped: usize,
}

impl InitSolver {
    /// Builds the pattern and symbolic factorization for `grid` seen by `intrinsics`.
    pub fn new(grid: GridMesh, intrinsics: Intrinsics) -> Result<Self, GeometryError> {
        Self::with_weight(grid, intrinsics, DEFAULT_LAPLACIAN_WEIGHT)
    }

    pub fn with_weight(
        grid: GridMesh,
        intrinsics: Intrinsics,
        laplacian_weight: f64,
    ) -> Result<Self, GeometryError> {
        intrinsics.validate()?;
        let nv = grid.vertex_count();
        // Dense-per-column accumulation of L^T L: (L^T L)_{ab} = sum_k L_ka L_kb.
        let rows = grid.laplacian_rows();
        let mut cols: Vec<Vec<(usize, f64)>> = vec![Vec::new(); nv];
        for row in &rows {
            for &(a, va) in row {
                for &(b, vb) in row {
                    if a >= b {
                        cols[b].push((a, va * vb));
                    }
                }
            }
        }
        let mut col_ptr = Vec::with_capacity(nv + 1);
        let mut row_idx = Vec::new();
        let mut ltl_values = Vec::new();
        col_ptr.push(0usize);
        for (j, col) in cols.iter_mut().enumerate() {
            col.push((j, 0.0)); // the identity's diagonal keeps every column non-empty
            col.sort_unstable_by_key(|e| e.0);
            let mut last: Option<usize> = None;
            for &(i, v) in col.iter() {
                if last == Some(i) {
                    if let Some(x) = ltl_values.last_mut() {
                        *x += v;
                    }
                } else {
                    row_idx.push(i);
                    ltl_values.push(v);
                    last = Some(i);
                }
            }
            col_ptr.push(row_idx.len());
        }
        let slot = |r: usize, c: usize| -> Result<usize, GeometryError> {
            let (r, c) = if r >= c { (r, c) } else { (c, r) };
            let range = col_ptr[c]..col_ptr[c + 1];
            row_idx[range.clone()]
                .binary_search(&r)
                .map(|k| range.start + k)
                .map_err(|_| {
                    GeometryError::Solver(format!("entry ({r}, {c}) missing from the pattern"))
                })
        };
        let mut face_slots = Vec::with_capacity(grid.faces.len());
        for f in &grid.faces {
            let mut s = [[0usize; 3]; 3];
            for p in 0..3 {
                for q in 0..3 {
                    s[p][q] = slot(f[p] as usize, f[q] as usize)?;
                }
            }
            face_slots.push(s);
        }
        let pattern = SymbolicSparseColMat::new_checked(nv, nv, col_ptr, None, row_idx);
        let mut perm = Vec::with_capacity(nv);
        nested_dissection(0, grid.n, 0, grid.n, grid.n, &mut perm);
        let mut inverse = vec![0usize; nv];
        for (new, &old) in perm.iter().enumerate() {
            inverse[old] = new;
        }
        let params = CholeskySymbolicParams {
            supernodal_flop_ratio_threshold: SupernodalThreshold::FORCE_SUPERNODAL,
            ..Default::default()
        };
        let symbolic = factorize_symbolic_cholesky(
            pattern.as_ref(),
            Side::Lower,
            SymmetricOrdering::Custom(PermRef::new_checked(&perm, &inverse, nv)),
            params,
        )
        .map_err(|e| GeometryError::Solver(format!("{e:?}")))?;
        let rays = grid.rays(&intrinsics);
        // Every grid vertex is a corner of some face, so each gets its diagonal slot.
        let mut diagonal_slots = vec![usize::MAX; nv];
        for (face, slots) in grid.faces.iter().zip(&face_slots) {
            for a in 0..3 {
                diagonal_slots[face[a] as usize] = slots[a][a];
            }
        }
        if diagonal_slots.contains(&usize::MAX) {
            return Err(GeometryError::Solver(
                "a grid vertex belongs to no face".into(),
            ));
        }
        Ok(Self {
            grid,
            intrinsics,
            laplacian_weight,
            pattern,
            ltl_values,
            face_slots,
            diagonal_slots,
            symbolic: Arc::new(symbolic),
            rays,
            workspace: Arc::new(Mutex::new(None)),
        })
    }

    pub fn grid(&self) -> &GridMesh {
        &self.grid
    }

    pub fn intrinsics(&self) -> &Intrinsics {
        &self.intrinsics
    }

    /// Checks sparse points: non-empty, finite positive depths, inside the image.
    pub fn validate_points(
        intrinsics: &Intrinsics,
        points: &[SparsePoint],
    ) -> Result<(), GeometryError> {
        if points.is_empty() {
            return Err(GeometryError::NoSparsePoints);
        }
        for (index, p) in points.iter().enumerate() {
            if !(p.depth_m.is_finite() && p.depth_m > 0.0) {
                return Err(GeometryError::BadDepth {
                    index,
                    depth_m: p.depth_m,
                });
            }
            if !(p.u.is_finite() && p.v.is_finite() && intrinsics.contains(p.u, p.v)) {
                return Err(GeometryError::PointOutsideImage {
                    index,
                    u: p.u,
                    v: p.v,
                    width: intrinsics.width,
                    height: intrinsics.height,
                });
            }
        }
        Ok(())
    }

    /// Solves eq. 14 for the given sparse points.
    ///
    /// Solved vertex depths are clamped to `[d_min / 2, 2 d_max]` of the measured depths
    /// (in inverse depth: `[rho_min / 2, 2 rho_max]`). With few points the Laplacian weight
    /// `(0.5 N_s / n)^2` is weak and a vertex whose only constraint is a point near its
    /// opposite edge can overshoot far past every measurement (seen: 514 m from points at
    /// 80-110 m with 500 SLAM points), and such huge triangles dominate area-weighted
    /// samples. [`InitResult::clamped`] counts the clamped vertices.
    pub fn solve(&self, points: &[SparsePoint]) -> Result<InitResult, GeometryError> {
        self.solve_weighted(points, None)
    }

    /// [`InitSolver::solve`] with one weight per point on its data row (squared-residual
    /// weight, as from [`inverse_depth_weights`]); `None` weighs every point 1.
    pub fn solve_weighted(
        &self,
        points: &[SparsePoint],
        weights: Option<&[f64]>,
    ) -> Result<InitResult, GeometryError> {
        self.solve_with_prior(points, weights, None)
    }

    /// [`InitSolver::solve_weighted`] with a per-vertex prior on the inverse depth: the
    /// system gains a row `sqrt(prior_weight) (lambda_i - prior_i)` for every vertex
    /// whose prior is `Some` (1/m), on the same sparsity pattern. A prior weight far above
    /// one pins those vertices and the Laplacian carries them on smoothly to the vertices
    /// without a prior. Errors when the prior has not one entry per vertex, or an entry
    /// or the weight is not finite and > 0.
    pub fn solve_anchored(
        &self,
        points: &[SparsePoint],
        weights: Option<&[f64]>,
        prior_inverse_depth_per_m: &[Option<f64>],
        prior_weight: f64,
    ) -> Result<InitResult, GeometryError> {
        self.solve_with_prior(
            points,
            weights,
            Some((prior_inverse_depth_per_m, prior_weight)),
        )
    }

    fn solve_with_prior(
        &self,
        points: &[SparsePoint],
        weights: Option<&[f64]>,
        prior: Option<(&[Option<f64>], f64)>,
    ) -> Result<InitResult, GeometryError> {
        Self::validate_points(&self.intrinsics, points)?;
        if let Some((values, weight)) = prior {
            if values.len() != self.grid.vertex_count() {
                return Err(GeometryError::Mismatch(
                    "vertex prior",
                    format!(
                        "{} priors for {} vertices",
                        values.len(),
                        self.grid.vertex_count()
                    ),
                ));
            }
            let bad = |x: f64| !(x.is_finite() && x > 0.0);
            if bad(weight) || values.iter().flatten().any(|x| bad(*x)) {
                return Err(GeometryError::Mismatch(
                    "vertex prior",
                    format!("weight {weight}: the weight and every prior must be finite and > 0"),
                ));
            }
        }
        if let Some(w) = weights
            && (w.len() != points.len() || w.iter().any(|x| !(x.is_finite() && *x > 0.0)))
        {
            return Err(GeometryError::Mismatch(
                "point weights",
                format!(
                    "{} weights for {} points (each finite and > 0)",
                    w.len(),
                    points.len()
                ),
            ));
        }
        let nv = self.grid.vertex_count();
        let w = (self.laplacian_weight * points.len() as f64 / nv as f64).powi(2);
        let mut values: Vec<f64> = self.ltl_values.iter().map(|v| v * w).collect();
        let mut rhs = Mat::<f64>::zeros(nv, 1);
        let mut min_rho = f64::INFINITY;
        let mut max_rho = 0.0f64;
        for (i, p) in points.iter().enumerate() {
            let loc = self.grid.locate(p.u, p.v);
            let rho = 1.0 / p.depth_m;
            let row_weight = weights.map_or(1.0, |w| w[i]);
            min_rho = min_rho.min(rho);
            max_rho = max_rho.max(rho);
            let slots = &self.face_slots[loc.face];
            for a in 0..3 {
                rhs[(loc.vertices[a] as usize, 0)] += row_weight * loc.weights[a] * rho;
                for b in 0..3 {
                    if loc.vertices[a] >= loc.vertices[b] {
                        values[slots[a][b]] += row_weight * loc.weights[a] * loc.weights[b];
                    }
                }
            }
        }
        if let Some((priors, prior_weight)) = prior {
            for (vertex, prior_rho) in priors.iter().enumerate() {
                if let Some(rho) = prior_rho {
                    values[self.diagonal_slots[vertex]] += prior_weight;
                    rhs[(vertex, 0)] += prior_weight * rho;
                    min_rho = min_rho.min(*rho);
                    max_rho = max_rho.max(*rho);
                }
            }
        }
        let mat = SparseColMatRef::new(self.pattern.as_ref(), &values);
        let mut guard = self.workspace.try_lock().ok();
        let mut local = None;
        let slot = match guard.as_deref_mut() {
            Some(shared) => shared,
            None => &mut local,
        };
        let ws = slot.get_or_insert_with(|| {
            let sym = &self.symbolic;
            let req = sym
                .factorize_numeric_llt_scratch::<f64>(Par::Seq, Default::default())
                .or(sym.solve_in_place_scratch::<f64>(1, Par::Seq));
            Workspace {
                l_values: vec![0.0; sym.len_val()],
                stack: MemBuffer::new(req),
            }
        });
        self.symbolic
            .factorize_numeric_llt(
                &mut ws.l_values,
                mat,
                Side::Lower,
                Default::default(),
                Par::Seq,
                MemStack::new(&mut ws.stack),
                Default::default(),
            )
            .map_err(|e| {
                GeometryError::Solver(format!("normal matrix is not positive definite: {e:?}"))
            })?;
        LltRef::new(&self.symbolic, &ws.l_values).solve_in_place_with_conj(
            Conj::No,
            rhs.as_mut(),
            Par::Seq,
            MemStack::new(&mut ws.stack),
        );
        let (floor, ceiling) = (0.5 * min_rho, 2.0 * max_rho);
        let mut clamped = 0;
        let mut inverse_depth_per_m = Vec::with_capacity(nv);
        for i in 0..nv {
            let solved = rhs[(i, 0)];
            let l = if solved.is_finite() {
                solved.clamp(floor, ceiling)
            } else {
                floor
            };
            clamped += (l != solved) as usize;
            inverse_depth_per_m.push(l);
        }
        let vertices_camera_m = self
            .rays
            .iter()
            .zip(&inverse_depth_per_m)
            .map(|(r, l)| r / *l)
            .collect();
        Ok(InitResult {
            inverse_depth_per_m,
            vertices_camera_m,
            clamped,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, DVector};
    use rand::{Rng, SeedableRng};

    fn random_points(k: &Intrinsics, count: usize, seed: u64) -> Vec<SparsePoint> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..count)
            .map(|_| {
                let row = rng.random_range(0..k.height as usize);
                let col = rng.random_range(0..k.width as usize);
                let depth = 50.0 + 10.0 * (col as f64 / 7.0).sin() + rng.random_range(0.0..5.0);
                SparsePoint::at_pixel(row, col, depth)
            })
            .collect()
    }

    #[test]
    fn sigma_weights_are_scale_free_and_down_weight_uncertain_points() {
        let k = Intrinsics::square(64, 64.0);
        let pts = random_points(&k, 50, 3);
        let sigma: Vec<f64> = pts
            .iter()
            .enumerate()
            .map(|(i, p)| 2.5e-4 * p.depth_m * p.depth_m * (1.0 + (i % 5) as f64))
            .collect();
        let w = inverse_depth_weights(&pts, &sigma).expect("weights");
        assert!((w.iter().sum::<f64>() / w.len() as f64 - 1.0).abs() < 1e-12);
        let scaled: Vec<SparsePoint> = pts
            .iter()
            .map(|p| SparsePoint {
                depth_m: 3.0 * p.depth_m,
                ..*p
            })
            .collect();
        let s3: Vec<f64> = sigma.iter().map(|s| 3.0 * s).collect();
        let w3 = inverse_depth_weights(&scaled, &s3).expect("weights");
        for (a, b) in w.iter().zip(&w3) {
            assert!(
                (a - b).abs() < 1e-9 * a,
                "weights depend on the depth scale"
            );
        }
        // sigma_rho = 2.5e-4 (1 + i%5): weight ~ 1 / (1 + i%5)^2.
        assert!((w[0] / w[4] - 25.0).abs() < 1e-9);
        assert!(inverse_depth_weights(&pts, &sigma[1..]).is_err());
        let mut bad = sigma.clone();
        bad[3] = f64::NAN;
        assert!(inverse_depth_weights(&pts, &bad).is_err());
    }

    /// Equal weights are the unweighted solve; a point with a huge sigma stops mattering
    /// (the weighted solve approaches the solve without it).
    #[test]
    fn weighted_solve_limits() {
        let k = Intrinsics::square(64, 64.0);
        let solver = InitSolver::new(GridMesh::new(8, 64, 64).expect("grid"), k).expect("solver");
        let pts = random_points(&k, 60, 9);
        let plain = solver.solve(&pts).expect("solve");
        let ones = vec![1.0; pts.len()];
        let same = solver.solve_weighted(&pts, Some(&ones)).expect("solve");
        assert_eq!(plain.inverse_depth_per_m, same.inverse_depth_per_m);
        // Corrupt point 0 by +50 %, then give it a tiny weight.
        let mut bad = pts.clone();
        bad[0].depth_m *= 1.5;
        let mut w = vec![1.0; pts.len()];
        w[0] = 1e-9;
        let without: Vec<SparsePoint> = pts[1..].to_vec();
        // Same Laplacian weight: the weight is (0.5 N_s / n)^2 with N_s = 60 in both.
        let weighted = solver.solve_weighted(&bad, Some(&w)).expect("solve");
        let mut w_without = vec![1.0; without.len()];
        w_without[0] = 1.0;
        let reference = InitSolver::with_weight(
            GridMesh::new(8, 64, 64).expect("grid"),
            k,
            DEFAULT_LAPLACIAN_WEIGHT * 60.0 / 59.0,
        )
        .expect("solver")
        .solve_weighted(&without, Some(&w_without))
        .expect("solve");
        for (a, b) in weighted
            .inverse_depth_per_m
            .iter()
            .zip(&reference.inverse_depth_per_m)
        {
            assert!((a - b).abs() < 1e-6 * b, "{a} vs {b}");
        }
        assert!(solver.solve_weighted(&pts, Some(&ones[1..])).is_err());
    }

    /// The stacked system `[B; sqrt(w) L_n] lambda = [rho; 0]` as dense matrices, with
    /// barycentric weights found independently (the 2x2 solve in the containing triangle,
    /// by brute-force search over all faces).
    fn dense_stacked(grid: &GridMesh, pts: &[SparsePoint]) -> (DMatrix<f64>, DVector<f64>) {
        let (count, nv) = (pts.len(), grid.vertex_count());
        let scale = 0.5 * count as f64 / nv as f64;
        let mut a = DMatrix::<f64>::zeros(count + nv, nv);
        let mut b = DVector::<f64>::zeros(count + nv);
        for (r, p) in pts.iter().enumerate() {
            let mut found = false;
            for f in &grid.faces {
                let [p0, p1, p2] = f.map(|i| grid.pixels[i as usize]);
                let det = (p1[0] - p0[0]) * (p2[1] - p0[1]) - (p2[0] - p0[0]) * (p1[1] - p0[1]);
                let l1 = ((p.u - p0[0]) * (p2[1] - p0[1]) - (p2[0] - p0[0]) * (p.v - p0[1])) / det;
                let l2 = ((p1[0] - p0[0]) * (p.v - p0[1]) - (p.u - p0[0]) * (p1[1] - p0[1])) / det;
                let l0 = 1.0 - l1 - l2;
                if l0 >= -1e-12 && l1 >= -1e-12 && l2 >= -1e-12 {
                    a[(r, f[0] as usize)] = l0;
                    a[(r, f[1] as usize)] = l1;
                    a[(r, f[2] as usize)] = l2;
                    found = true;
                    break;
                }
            }
            assert!(found);
            b[r] = 1.0 / p.depth_m;
        }
        for (i, row) in grid.laplacian_rows().iter().enumerate() {
            for &(j, v) in row {
                a[(count + i, j)] = scale * v;
            }
        }
        (a, b)
    }

    fn assert_close(got: &[f64], reference: &DVector<f64>, what: &str) {
        for (i, g) in got.iter().enumerate() {
            let rel = (g - reference[i]).abs() / reference[i].abs();
            assert!(rel < 1e-8, "{what} vertex {i}: {g} vs {}", reference[i]);
        }
    }

    /// Independent reference: a dense least-squares solve of the stacked system
    /// `[B; sqrt(w) L_n] lambda = [rho; 0]` by SVD.
    #[test]
    fn matches_dense_stacked_least_squares() {
        let k = Intrinsics::square(64, 64.0);
        for (n, count) in [(6usize, 40usize), (9, 12), (5, 200)] {
            let grid = GridMesh::new(n, 64, 64).expect("grid");
            let solver = InitSolver::new(grid.clone(), k).expect("solver");
            let pts = random_points(&k, count, n as u64);
            let got = solver.solve(&pts).expect("solve");
            let (a, b) = dense_stacked(&grid, &pts);
            let reference = a.svd(true, true).solve(&b, 1e-14).expect("svd solve");
            assert_close(&got.inverse_depth_per_m, &reference, &format!("n {n}"));
        }
    }

    /// The vertex prior is one more row per anchored vertex, `sqrt(mu) (lambda_i -
    /// prior_i)`: the same dense reference with those rows appended. No prior at all is
    /// the plain solve, to the bit; a huge prior weight pins the anchored vertices.
    #[test]
    fn anchored_solve_matches_dense_stacked_least_squares() {
        let k = Intrinsics::square(64, 64.0);
        // Enough points that nothing is clamped (the dense reference does not clamp).
        for (n, count, mu) in [(6usize, 40usize, 1.0), (9, 120, 0.3), (5, 200, 7.0)] {
            let grid = GridMesh::new(n, 64, 64).expect("grid");
            let solver = InitSolver::new(grid.clone(), k).expect("solver");
            let pts = random_points(&k, count, 100 + n as u64);
            let nv = n * n;
            // Every third vertex anchored, to inverse depths of 1/20 .. 1/60 m.
            let prior: Vec<Option<f64>> = (0..nv)
                .map(|i| (i % 3 == 0).then(|| 1.0 / (20.0 + (i * 7 % 41) as f64)))
                .collect();
            let got = solver
                .solve_anchored(&pts, None, &prior, mu)
                .expect("solve");
            assert_eq!(got.clamped, 0);
            let (a, b) = dense_stacked(&grid, &pts);
            let anchored: Vec<(usize, f64)> = prior
                .iter()
                .enumerate()
                .filter_map(|(i, p)| p.map(|rho| (i, rho)))
                .collect();
            let rows = a.nrows();
            let mut a = a.resize_vertically(rows + anchored.len(), 0.0);
            let mut b = b.resize_vertically(rows + anchored.len(), 0.0);
            for (r, (i, rho)) in anchored.iter().enumerate() {
                a[(rows + r, *i)] = mu.sqrt();
                b[rows + r] = mu.sqrt() * rho;
            }
            let reference = a.svd(true, true).solve(&b, 1e-14).expect("svd solve");
            assert_close(
                &got.inverse_depth_per_m,
                &reference,
                &format!("n {n} mu {mu}"),
            );
            let none = solver
                .solve_anchored(&pts, None, &vec![None; nv], mu)
                .expect("solve");
            let plain = solver.solve(&pts).expect("solve");
            assert_eq!(none.inverse_depth_per_m, plain.inverse_depth_per_m);
            let pinned = solver
                .solve_anchored(&pts, None, &prior, 1e9)
                .expect("solve");
            for (i, rho) in &anchored {
                let rel = (pinned.inverse_depth_per_m[*i] - rho).abs() / rho;
                assert!(rel < 1e-6, "vertex {i} not pinned: {rel}");
            }
        }
    }

    #[test]
    fn anchored_solve_rejects_a_bad_prior() {
        let k = Intrinsics::square(64, 64.0);
        let solver = InitSolver::new(GridMesh::new(4, 64, 64).expect("grid"), k).expect("solver");
        let pts = random_points(&k, 30, 5);
        let good = vec![Some(0.05); 16];
        assert!(solver.solve_anchored(&pts, None, &good, 1.0).is_ok());
        let err = |prior: &[Option<f64>], mu: f64| {
            solver
                .solve_anchored(&pts, None, prior, mu)
                .expect_err("must fail")
                .to_string()
        };
        assert!(err(&good[1..], 1.0).contains("15 priors for 16 vertices"));
        assert!(err(&good, 0.0).contains("weight 0"));
        assert!(err(&good, f64::NAN).contains("weight NaN"));
        let mut bad = good.clone();
        bad[3] = Some(-0.1);
        assert!(err(&bad, 1.0).contains("must be finite and > 0"));
        bad[3] = Some(f64::INFINITY);
        assert!(err(&bad, 1.0).contains("must be finite and > 0"));
    }

    #[test]
    fn recovers_a_fronto_parallel_plane_exactly() {
        // Inverse depth of a plane is affine in pixel coordinates, which barycentric
        // interpolation reproduces and L_n annihilates only for constants; a constant
        // depth is recovered exactly.
        let k = Intrinsics::sensat_urban();
        let solver =
            InitSolver::new(GridMesh::new(32, 512, 512).expect("grid"), k).expect("solver");
        let pts: Vec<_> = random_points(&k, 1000, 3)
            .into_iter()
            .map(|p| SparsePoint { depth_m: 80.0, ..p })
            .collect();
        let r = solver.solve(&pts).expect("solve");
        for v in &r.vertices_camera_m {
            assert!((v.z - 80.0).abs() < 1e-8);
        }
        assert_eq!(r.clamped, 0);
    }

    #[test]
    fn vertex_depths_stay_within_the_clamp() {
        let k = Intrinsics::sensat_urban();
        let solver =
            InitSolver::new(GridMesh::new(32, 512, 512).expect("grid"), k).expect("solver");
        // Few, noisy points: the weak Laplacian lets unclamped vertices overshoot.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let pts: Vec<SparsePoint> = (0..60)
            .map(|_| {
                SparsePoint::at_pixel(
                    rng.random_range(0..512),
                    rng.random_range(0..512),
                    rng.random_range(40.0..160.0),
                )
            })
            .collect();
        let (dmin, dmax) = pts.iter().fold((f64::INFINITY, 0.0f64), |(a, b), p| {
            (a.min(p.depth_m), b.max(p.depth_m))
        });
        let r = solver.solve(&pts).expect("solve");
        for v in &r.vertices_camera_m {
            assert!(
                v.z >= dmin / 2.0 - 1e-9 && v.z <= 2.0 * dmax + 1e-9,
                "depth {}",
                v.z
            );
        }
    }

    #[test]
    fn rejects_bad_input() {
        let k = Intrinsics::sensat_urban();
        let solver = InitSolver::new(GridMesh::new(8, 512, 512).expect("grid"), k).expect("solver");
        assert_eq!(
            solver.solve(&[]).expect_err("empty"),
            GeometryError::NoSparsePoints
        );
        let nan = [SparsePoint {
            u: 3.0,
            v: 3.0,
            depth_m: f64::NAN,
        }];
        assert!(matches!(
            solver.solve(&nan),
            Err(GeometryError::BadDepth { index: 0, .. })
        ));
        let neg = [SparsePoint {
            u: 3.0,
            v: 3.0,
            depth_m: -1.0,
        }];
        assert!(matches!(
            solver.solve(&neg),
            Err(GeometryError::BadDepth { .. })
        ));
        let out = [SparsePoint {
            u: 600.0,
            v: 3.0,
            depth_m: 10.0,
        }];
        assert!(matches!(
            solver.solve(&out),
            Err(GeometryError::PointOutsideImage { .. })
        ));
    }
}
