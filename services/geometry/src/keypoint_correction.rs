//! Keypoint correction: the last step of the refinement guard. The refined mesh keeps
//! the network's shape between the keypoints, but where the keypoints are accurate it
//! should also pass through them; where they are noisy it should not follow them.
//!
//! Per keyframe, the ratio `s_k = mesh depth / keypoint depth` at every keypoint's pixel is
//! smoothed into a per-vertex field `f` by the initialization's own least squares (the
//! grid's barycentric data rows, the Laplacian, and a prior row `sqrt(mu) (f_i - 1)` per
//! vertex that pulls the field back to "no correction" away from the keypoints), and every
//! vertex is scaled along its camera ray by `1 / f_i` (its depth becomes `depth / f_i`, its
//! pixel stays). The strength `mu` is chosen per keyframe by cross-validation on the
//! keypoints themselves: of five folds, the first [`KeypointCorrection::scored_folds`]
//! are each held out of a fit on the other four fifths and scored; the candidate with
//! the smallest median held-out residual is applied. With exact
//! keypoints the residuals are the network's smooth errors and a strong correction
//! removes them; with noisy keypoints the held-out keypoints do not share the noise, so
//! the weakest candidate wins and passes only a small part of it (a vertex with one
//! keypoint's data weight, about 0.5, moves by a seventh of its local residual at
//! `mu` = 3). Calibrated on the validation flights and the noiseless harm lanes
//! (training/README.md, "Keypoint correction"): applying the best candidate on every
//! keyframe beat every rule that could also leave the mesh uncorrected.
//!
//! Everything is relative (ratios of depths), so the decision does not depend on the
//! altitude, and the corrected mesh of keypoints `c` times deeper is `c` times the
//! corrected mesh.

use crate::raster::depths_at_pixels;
use crate::{GeometryError, InitSolver, Intrinsics, SparsePoint, TriMesh};

/// Most candidate strengths a rule can have.
pub const MAX_CANDIDATES: usize = 4;

/// Number of cross-validation folds (the `i`-th keypoint the mesh draws is in fold
/// `i % FOLDS`).
pub const FOLDS: usize = 5;

/// How the correction is chosen (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeypointCorrection {
    /// Candidate prior weights `mu` (against data rows of weight at most 1; smaller is a
    /// stronger correction); non-finite or non-positive entries are skipped, none left
    /// turns the correction off.
    pub prior_weights: [f64; MAX_CANDIDATES],
    /// Keypoints whose ratio is off by more than this many times the median `|s - 1|`
    /// weigh less (Cauchy weight `1 / (1 + (r / (c m))^2)`), so outliers (real SfM points
    /// tens of metres off) do not bend the field.
    pub outlier_scale: f64,
    /// How many of the [`FOLDS`] folds score each candidate (1 to [`FOLDS`]; each costs
    /// one solve per candidate).
    pub scored_folds: usize,
}

impl KeypointCorrection {
    /// No correction.
    pub const OFF: Self = Self {
        prior_weights: [f64::NAN; MAX_CANDIDATES],
        outlier_scale: 3.0,
        scored_folds: FOLDS,
    };

    pub fn is_off(&self) -> bool {
        self.candidates().next().is_none()
    }

    fn candidates(&self) -> impl Iterator<Item = f64> + '_ {
        self.prior_weights
            .iter()
            .copied()
            .filter(|w| w.is_finite() && *w > 0.0)
    }
}

/// What the correction did on one keyframe.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CorrectionOutcome {
    /// The prior weight applied, `None` when the mesh was left as it was (off, another
    /// grid, or too few keypoints on the mesh).
    pub prior_weight: Option<f64>,
    /// Median relative residual `|s - 1|` at the keypoints before the correction (the
    /// mesh was made with them, so this one is in-sample; 0 when not run).
    pub before_rel: f64,
    /// The applied candidate's median held-out residual (0 when not run).
    pub held_out_after_rel: f64,
}

/// One keypoint the mesh draws: its pixel, its ratio `s` and its fitting weight.
struct Ratio {
    u: f64,
    v: f64,
    ratio: f64,
    weight: f64,
}

/// Corrects `mesh` (camera frame, one vertex per vertex of `solver`'s grid, in the grid's
/// order: an initialized or refined grid mesh) towards the keypoints, as the module
/// documentation says. Returns the mesh unchanged (and an outcome without a weight) when
/// the correction is off, the mesh is not the solver's grid, or fewer than 10 keypoints
/// per fold fall on the mesh. Errors only when the solver fails.
pub fn correct_to_keypoints(
    solver: &InitSolver,
    k: &Intrinsics,
    mesh: &TriMesh,
    points: &[SparsePoint],
    rule: &KeypointCorrection,
) -> Result<(TriMesh, CorrectionOutcome), GeometryError> {
    let unchanged = || (mesh.clone(), CorrectionOutcome::default());
    if rule.is_off() || mesh.vertices.len() != solver.grid().vertex_count() {
        return Ok(unchanged());
    }
    let (ratios, before_rel) = ratios_at_keypoints(k, mesh, points, rule.outlier_scale);
    if ratios.len() < 10 * FOLDS {
        return Ok(unchanged());
    }
    // Every solve pulls every vertex to "no correction".
    let prior = vec![Some(1.0); solver.grid().vertex_count()];
    let mut best: Option<(f64, f64)> = None;
    for mu in rule.candidates() {
        let held_out = held_out_median_rel(solver, &ratios, &prior, mu, rule.scored_folds)?;
        if best.is_none_or(|(_, b)| held_out < b) {
            best = Some((mu, held_out));
        }
    }
    let Some((mu, after)) = best else {
        return Ok(unchanged());
    };
    let field = ratio_field(solver, ratios.iter(), &prior, mu)?;
    let vertices = mesh
        .vertices
        .iter()
        .zip(&field)
        .map(|(v, f)| v / *f)
        .collect();
    Ok((
        TriMesh::new(vertices, mesh.faces.clone()),
        CorrectionOutcome {
            prior_weight: Some(mu),
            before_rel,
            held_out_after_rel: after,
        },
    ))
}

/// The ratios `mesh depth / keypoint depth` of the keypoints the mesh draws, with their
/// Cauchy weights, and the median `|s - 1|` the weights are scaled by (0 when none).
fn ratios_at_keypoints(
    k: &Intrinsics,
    mesh: &TriMesh,
    points: &[SparsePoint],
    outlier_scale: f64,
) -> (Vec<Ratio>, f64) {
    let points_px: Vec<(f64, f64)> = points.iter().map(|p| (p.u, p.v)).collect();
    let mut ratios: Vec<Ratio> = depths_at_pixels(k, &mesh.vertices, &mesh.faces, &points_px)
        .into_iter()
        .zip(points)
        .filter_map(|(d, p)| match d {
            Some(d) if d > 0.0 && p.depth_m > 0.0 && (d / p.depth_m).is_finite() => Some(Ratio {
                u: p.u,
                v: p.v,
                ratio: d / p.depth_m,
                weight: 1.0,
            }),
            _ => None,
        })
        .collect();
    let median_rel = median(ratios.iter().map(|r| (r.ratio - 1.0).abs()).collect());
    let scale = (outlier_scale * median_rel).max(1e-6);
    for r in &mut ratios {
        r.weight = 1.0 / (1.0 + ((r.ratio - 1.0) / scale).powi(2));
    }
    (ratios, median_rel)
}

/// The smoothed ratio per grid vertex: the initialization's least squares with each
/// ratio as the "inverse depth" of a pseudo point and `prior` (1 at every vertex).
fn ratio_field<'a>(
    solver: &InitSolver,
    ratios: impl Iterator<Item = &'a Ratio>,
    prior: &[Option<f64>],
    prior_weight: f64,
) -> Result<Vec<f64>, GeometryError> {
    let (points, weights): (Vec<SparsePoint>, Vec<f64>) = ratios
        .map(|r| {
            (
                SparsePoint {
                    u: r.u,
                    v: r.v,
                    depth_m: 1.0 / r.ratio,
                },
                r.weight,
            )
        })
        .unzip();
    Ok(solver
        .solve_anchored(&points, Some(&weights), prior, prior_weight)?
        .inverse_depth_per_m)
}

/// The median over the keypoints of the first `scored_folds` folds of `|s_k / f(p_k) - 1|`,
/// each keypoint's `f` fitted without its fold.
fn held_out_median_rel(
    solver: &InitSolver,
    ratios: &[Ratio],
    prior: &[Option<f64>],
    prior_weight: f64,
    scored_folds: usize,
) -> Result<f64, GeometryError> {
    let mut residuals = Vec::with_capacity(ratios.len());
    for fold in 0..scored_folds.clamp(1, FOLDS) {
        let field = ratio_field(
            solver,
            ratios
                .iter()
                .enumerate()
                .filter(|(i, _)| i % FOLDS != fold)
                .map(|(_, r)| r),
            prior,
            prior_weight,
        )?;
        for r in ratios.iter().skip(fold).step_by(FOLDS) {
            let loc = solver.grid().locate(r.u, r.v);
            let f: f64 = (0..3)
                .map(|a| loc.weights[a] * field[loc.vertices[a] as usize])
                .sum();
            residuals.push((r.ratio / f - 1.0).abs());
        }
    }
    Ok(median(residuals))
}

fn median(mut values: Vec<f64>) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::GridMesh;
    use rand::{Rng, SeedableRng};

    fn camera() -> Intrinsics {
        Intrinsics {
            fx: 256.0,
            fy: 256.0,
            cx: 128.0,
            cy: 128.0,
            width: 256,
            height: 256,
        }
    }

    fn solver(k: &Intrinsics) -> InitSolver {
        solver_of(k, 16)
    }

    /// A flat ground plane at `depth_m` seen by the grid.
    fn plane_mesh(solver: &InitSolver, depth_m: f64) -> TriMesh {
        let rays = solver.grid().rays(solver.intrinsics());
        TriMesh::new(
            rays.iter().map(|r| r * depth_m).collect(),
            solver.grid().faces.clone(),
        )
    }

    /// Keypoints on the tilted plane `depth = 50 (1 + 0.1 x)` (x in [-0.5, 0.5] across
    /// the image) with relative noise of standard deviation `noise_rel`.
    fn keypoints(k: &Intrinsics, count: usize, noise_rel: f64, seed: u64) -> Vec<SparsePoint> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..count)
            .map(|_| {
                let u = rng.random_range(1.0..k.width as f64 - 1.0);
                let v = rng.random_range(1.0..k.height as f64 - 1.0);
                let truth = true_depth(k, u);
                let noise: f64 = (0..12).map(|_| rng.random::<f64>()).sum::<f64>() - 6.0;
                SparsePoint {
                    u,
                    v,
                    depth_m: truth * (1.0 + noise_rel * noise),
                }
            })
            .collect()
    }

    fn true_depth(k: &Intrinsics, u: f64) -> f64 {
        50.0 * (1.0 + 0.1 * (u / k.width as f64 - 0.5))
    }

    /// Mean relative depth error of the mesh's vertices against the tilted plane, at
    /// their own pixels.
    fn vertex_error(k: &Intrinsics, mesh: &TriMesh) -> f64 {
        let errors: Vec<f64> = mesh
            .vertices
            .iter()
            .filter_map(|v| {
                let (u, _) = k.project(v)?;
                let truth = true_depth(k, u.clamp(0.0, k.width as f64));
                Some((v.z - truth).abs() / truth)
            })
            .collect();
        errors.iter().sum::<f64>() / errors.len() as f64
    }

    const RULE: KeypointCorrection = KeypointCorrection {
        prior_weights: [0.03, 0.3, 3.0, f64::NAN],
        outlier_scale: 3.0,
        scored_folds: FOLDS,
    };

    #[test]
    fn exact_keypoints_pull_a_biased_mesh_onto_the_surface() {
        let k = camera();
        let s = solver(&k);
        // The "refined" mesh is a flat plane at 50 m: off by up to 5 % at the edges.
        let mesh = plane_mesh(&s, 50.0);
        let points = keypoints(&k, 600, 0.0, 1);
        let (out, outcome) =
            correct_to_keypoints(&s, &k, &mesh, &points, &RULE).expect("correction");
        assert_eq!(outcome.prior_weight, Some(0.03), "{outcome:?}");
        assert!(outcome.held_out_after_rel < 0.2 * outcome.before_rel);
        let (before, after) = (vertex_error(&k, &mesh), vertex_error(&k, &out));
        assert!(after < 0.2 * before, "error {before} -> {after}");
        // Vertices move along their rays: every pixel stays.
        for (a, b) in mesh.vertices.iter().zip(&out.vertices) {
            let (pa, pb) = (
                k.project(a).expect("in front"),
                k.project(b).expect("in front"),
            );
            assert!((pa.0 - pb.0).abs() < 1e-9 && (pa.1 - pb.1).abs() < 1e-9);
        }
    }

    #[test]
    fn noise_the_held_out_keypoints_do_not_share_is_attenuated() {
        let k = camera();
        let s = solver(&k);
        // The mesh is the true surface; the keypoints scatter around it by 3 %.
        let rays = s.grid().rays(&k);
        let truth = TriMesh::new(
            s.grid()
                .pixels
                .iter()
                .zip(&rays)
                .map(|(p, r)| r * true_depth(&k, p[0]))
                .collect(),
            s.grid().faces.clone(),
        );
        let points = keypoints(&k, 600, 0.03, 2);
        let (out, outcome) =
            correct_to_keypoints(&s, &k, &truth, &points, &RULE).expect("correction");
        // The weakest candidate, and the surface stays within a fraction of the noise.
        assert_eq!(outcome.prior_weight, Some(3.0), "{outcome:?}");
        let error = vertex_error(&k, &out);
        assert!(error < 0.1 * 0.03, "mean relative error {error}");
        // The strongest candidate alone would follow the noise much further.
        let strong = KeypointCorrection {
            prior_weights: [0.03, f64::NAN, f64::NAN, f64::NAN],
            ..RULE
        };
        let (followed, _) =
            correct_to_keypoints(&s, &k, &truth, &points, &strong).expect("correction");
        assert!(vertex_error(&k, &followed) > 2.0 * error);
    }

    #[test]
    fn off_too_few_keypoints_or_another_grid_leave_the_mesh() {
        let k = camera();
        let s = solver(&k);
        let mesh = plane_mesh(&s, 50.0);
        let points = keypoints(&k, 600, 0.0, 3);
        let off = correct_to_keypoints(&s, &k, &mesh, &points, &KeypointCorrection::OFF)
            .expect("correction");
        assert_eq!(off.1, CorrectionOutcome::default());
        let few = correct_to_keypoints(&s, &k, &mesh, &points[..40], &RULE).expect("correction");
        assert_eq!(few.1, CorrectionOutcome::default());
        assert_eq!(few.0.vertices, mesh.vertices);
        let other = solver_of(&k, 8);
        let wrong = correct_to_keypoints(&other, &k, &mesh, &points, &RULE).expect("correction");
        assert_eq!(wrong.0.vertices, mesh.vertices);
    }

    fn solver_of(k: &Intrinsics, n: usize) -> InitSolver {
        InitSolver::new(GridMesh::new(n, k.width, k.height).expect("grid"), *k).expect("solver")
    }

    #[test]
    fn outliers_do_not_bend_the_field() {
        let k = camera();
        let s = solver(&k);
        let mesh = plane_mesh(&s, 50.0);
        let mut points = keypoints(&k, 600, 0.0, 4);
        // Every 12th keypoint 40 % too near (real SfM outliers).
        for p in points.iter_mut().step_by(12) {
            p.depth_m *= 0.6;
        }
        let (out, outcome) =
            correct_to_keypoints(&s, &k, &mesh, &points, &RULE).expect("correction");
        assert!(outcome.prior_weight.is_some(), "{outcome:?}");
        let (before, after) = (vertex_error(&k, &mesh), vertex_error(&k, &out));
        assert!(after < 0.35 * before, "error {before} -> {after}");
    }
}
