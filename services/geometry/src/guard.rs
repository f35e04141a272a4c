//! The refinement guard: a learned refinement must not contradict the keyframe's own
//! measurements, nor its own mesh's shape. Per keyframe (frame rule, off by calibration):
//! the refined and the initialized mesh are both compared with the sparse keypoints
//! (relative depth residual at each keypoint's pixel), and when the refined mesh is much
//! further from them the worker keeps the initialized mesh. Per vertex: anchoring
//! ([`anchor_vertices`]) puts back at init the vertices whose keypoints init already fits
//! ("do no harm" with accurate keypoints; with noisy keypoints init itself is off by
//! about the noise and the refinement is kept), and despiking ([`despike_vertices`])
//! takes out vertices the refinement dragged across the image.
//!
//! Everything is relative (residual / depth, projected area / initialized area), so the
//! decisions do not depend on the altitude.

use crate::keypoint_correction::{CorrectionOutcome, KeypointCorrection, correct_to_keypoints};
use crate::mesh_check::cross2;
use crate::raster::depths_at_pixels;
use crate::reconstruct::{Method, Reconstructor};
use crate::{DepthImage, Intrinsics, SparsePoint, TriMesh};
use nalgebra::Vector3;

/// How well a mesh fits the keypoints.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeypointFit {
    /// Median over keypoints of `|mesh depth - keypoint depth| / keypoint depth` at the
    /// keypoint's pixel (1.0 where the mesh draws nothing there).
    pub median_rel: f64,
}

/// Relative depth residuals of `mesh` (camera frame) at the keypoints.
pub fn keypoint_fit(k: &Intrinsics, mesh: &TriMesh, points: &[SparsePoint]) -> KeypointFit {
    fit_of(keypoint_residuals(k, mesh, points))
}

fn fit_of(mut rel: Vec<f64>) -> KeypointFit {
    if rel.is_empty() {
        return KeypointFit { median_rel: 1.0 };
    }
    rel.sort_by(f64::total_cmp);
    KeypointFit {
        median_rel: rel[rel.len() / 2],
    }
}

/// Per keypoint, `|mesh depth - keypoint depth| / keypoint depth` at its pixel (1.0
/// where the mesh draws nothing there), in the keypoints' order. The mesh is drawn only
/// at the keypoints' pixels ([`depths_at_pixels`], the same depths as a full raster).
pub fn keypoint_residuals(k: &Intrinsics, mesh: &TriMesh, points: &[SparsePoint]) -> Vec<f64> {
    let points_px: Vec<(f64, f64)> = points.iter().map(|p| (p.u, p.v)).collect();
    depths_at_pixels(k, &mesh.vertices, &mesh.faces, &points_px)
        .into_iter()
        .zip(points)
        .map(|(d, p)| relative_residual(d, p))
        .collect()
}

/// [`keypoint_residuals`] of a mesh already rasterized.
pub fn residuals_in(raster: &DepthImage, points: &[SparsePoint]) -> Vec<f64> {
    points
        .iter()
        .map(|p| relative_residual(raster.depth_at(p.u, p.v), p))
        .collect()
}

fn relative_residual(mesh_depth_m: Option<f64>, p: &SparsePoint) -> f64 {
    match mesh_depth_m {
        Some(d) if p.depth_m > 0.0 => ((d - p.depth_m) / p.depth_m).abs(),
        _ => 1.0,
    }
}

/// How anchoring picks the vertices that go back to their initialized position (see
/// [`anchor_vertices`]). A vertex's neighbourhood is the keypoints within
/// `radius_spacings` grid spacings (image side / (grid side - 1)) of its image position
/// (at 1 a keypoint reaches the corners of its grid cell).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Anchoring {
    /// A vertex whose neighbourhood's keypoints init fits within this relative depth is
    /// anchored; 0 turns anchoring off.
    pub rel: f64,
    pub radius_spacings: f64,
    /// A vertex whose neighbourhood's keypoints init fits within this relative depth and
    /// the refinement fits worse (its worst residual there larger than init's) is
    /// anchored too; 0 off.
    pub worse_rel: f64,
    /// The worse rule applies only to keyframes whose keypoints look accurate: init's
    /// median relative residual over all keypoints at most this (`INFINITY`: every
    /// keyframe). With accurate keypoints a larger residual is a larger error; with
    /// noisy ones the refinement rightly leaves keypoints it should not follow.
    pub worse_gate_rel: f64,
    /// The gate also asks the keypoints the init did not see: the median relative
    /// residual of every 5th keypoint against an init solved from the others must be at
    /// most `worse_gate_rel` too ([`held_out_median_rel`]). Sparse keypoints are fitted
    /// almost exactly by any init (250 SLAM points: 0.03 % in-sample against 0.8 % at
    /// 1000), so the in-sample residual alone calls them exact.
    pub worse_gate_held_out: bool,
    /// A vertex with no keypoint in its neighbourhood is anchored when at least one of
    /// its 8 grid neighbours has keypoints and every such neighbour was anchored with
    /// init fitting its keypoints within this relative depth; 0 off.
    pub fill_rel: f64,
}

/// Anchoring: every vertex of `refined_mesh` whose neighbourhood's keypoints the
/// initialized mesh already fits (by the rules of [`Anchoring`]) goes back to its
/// initialized position; the others keep the refinement. Exact keypoints on a surface
/// the smooth init can represent (flat fields, gentle slopes) thereby stay exactly where
/// init put them, where the network's centimetre-level offsets could only add error,
/// while roof edges the init rounded off (large residuals) and noisy keypoints
/// (residuals of the noise) keep the network's offsets. `init_residuals` and
/// `refined_residuals` are [`keypoint_residuals`] of the two meshes (the latter is only
/// read when `worse_rel` is on). Returns the mesh and the number of anchored vertices.
pub fn anchor_vertices(
    k: &Intrinsics,
    init_mesh: &TriMesh,
    refined_mesh: &TriMesh,
    points: &[SparsePoint],
    init_residuals: &[f64],
    refined_residuals: &[f64],
    rule: &Anchoring,
) -> (TriMesh, usize) {
    let mut out = refined_mesh.clone();
    let worse_on = rule.worse_rel > 0.0
        && refined_residuals.len() == points.len()
        && fit_of(init_residuals.to_vec()).median_rel <= rule.worse_gate_rel;
    if !(rule.rel > 0.0 || worse_on)
        || init_mesh.vertices.len() != refined_mesh.vertices.len()
        || init_residuals.len() != points.len()
    {
        return (out, 0);
    }
    // One grid spacing: the image's larger side over the grid's cells (the init grid
    // reaches slightly past the edges, so its true spacing is a few percent more).
    let side = (init_mesh.vertices.len() as f64).sqrt().round().max(2.0);
    let spacing_px = (k.width.max(k.height) as f64) / (side - 1.0);
    let radius_px = spacing_px * rule.radius_spacings.max(0.0);
    let r2 = radius_px * radius_px;
    let cell_px = radius_px.max(1.0);
    // Keypoints bucketed by cells of one radius, so each vertex looks at 3 x 3 cells.
    let cols = (k.width as f64 / cell_px).ceil() as usize + 1;
    let rows = (k.height as f64 / cell_px).ceil() as usize + 1;
    let mut buckets: Vec<Vec<usize>> = vec![Vec::new(); cols * rows];
    for (i, p) in points.iter().enumerate() {
        if p.u >= 0.0 && p.v >= 0.0 {
            let (c, r) = ((p.u / cell_px) as usize, (p.v / cell_px) as usize);
            if c < cols && r < rows {
                buckets[r * cols + c].push(i);
            }
        }
    }
    // Per vertex: init's worst residual over its nearby keypoints (None: it has none),
    // and whether it is anchored by its own keypoints.
    let mut worst_of: Vec<Option<f64>> = vec![None; init_mesh.vertices.len()];
    let mut anchor = vec![false; init_mesh.vertices.len()];
    for (j, v) in init_mesh.vertices.iter().enumerate() {
        if v.z <= 0.0 {
            continue;
        }
        let (u, w) = (k.fx * v.x / v.z + k.cx, k.fy * v.y / v.z + k.cy);
        let (c0, r0) = ((u / cell_px).floor() as i64, (w / cell_px).floor() as i64);
        let (mut near, mut worst_init, mut worst_refined) = (0usize, 0f64, 0f64);
        for r in r0 - 1..=r0 + 1 {
            for c in c0 - 1..=c0 + 1 {
                if r < 0 || c < 0 || r as usize >= rows || c as usize >= cols {
                    continue;
                }
                for &i in &buckets[r as usize * cols + c as usize] {
                    let (du, dv) = (points[i].u - u, points[i].v - w);
                    if du * du + dv * dv <= r2 {
                        near += 1;
                        worst_init = worst_init.max(init_residuals[i]);
                        if worse_on {
                            worst_refined = worst_refined.max(refined_residuals[i]);
                        }
                    }
                }
            }
        }
        if near == 0 {
            continue;
        }
        worst_of[j] = Some(worst_init);
        anchor[j] = (rule.rel > 0.0 && worst_init <= rule.rel)
            || (worse_on && worst_init <= rule.worse_rel && worst_refined > worst_init);
    }
    let n = side as usize;
    if rule.fill_rel > 0.0 && n * n == anchor.len() {
        // Only keypoint-less vertices change here, and only vertices with keypoints are
        // read, so the first pass's decisions are read unchanged.
        for j in 0..anchor.len() {
            if worst_of[j].is_some() || init_mesh.vertices[j].z <= 0.0 {
                continue;
            }
            let (r, c) = ((j / n) as i64, (j % n) as i64);
            let (mut with_points, mut all_anchored) = (0usize, true);
            for dr in -1..=1 {
                for dc in -1..=1 {
                    let (rr, cc) = (r + dr, c + dc);
                    if (dr, dc) == (0, 0) || rr < 0 || cc < 0 || rr >= n as i64 || cc >= n as i64 {
                        continue;
                    }
                    let q = rr as usize * n + cc as usize;
                    if let Some(worst) = worst_of[q] {
                        with_points += 1;
                        all_anchored &= anchor[q] && worst <= rule.fill_rel;
                    }
                }
            }
            anchor[j] = with_points > 0 && all_anchored;
        }
    }
    let mut anchored = 0;
    for ((dst, v), a) in out
        .vertices
        .iter_mut()
        .zip(&init_mesh.vertices)
        .zip(&anchor)
    {
        if *a {
            *dst = *v;
            anchored += 1;
        }
    }
    (out, anchored)
}

/// How well an init fits keypoints it did not see: every 5th keypoint is held out, the
/// paper's `grid_n` x `grid_n` init ([`Method::Init`], whichever init the pipeline runs:
/// this is the calibrated probe of how exact the keypoints are) is solved from the others
/// (with their sigmas when given; by `reconstructor`, so the worker's solver cache serves
/// it), and
/// the median relative depth residual of the held-out keypoints is returned. Exact
/// keypoints on a surface the init can represent give about the in-sample residual;
/// noisy ones give about the noise, however few there are. `INFINITY` when there are
/// fewer than 10 keypoints on either side or the init fails (nothing can be told).
pub fn held_out_median_rel(
    reconstructor: &Reconstructor,
    k: &Intrinsics,
    grid_n: usize,
    points: &[SparsePoint],
    sigma_m: Option<&[f64]>,
) -> f64 {
    let sigma_m = sigma_m.filter(|s| s.len() == points.len());
    let held = |i: usize| i % 5 == 4;
    let (mut seen, mut unseen, mut seen_sigma) = (Vec::new(), Vec::new(), Vec::new());
    for (i, p) in points.iter().enumerate() {
        if held(i) {
            unseen.push(*p);
        } else {
            seen.push(*p);
            if let Some(s) = sigma_m {
                seen_sigma.push(s[i]);
            }
        }
    }
    if seen.len() < 10 || unseen.len() < 10 {
        return f64::INFINITY;
    }
    let sigma = sigma_m.map(|_| seen_sigma.as_slice());
    match reconstructor.run_with_sigma(Method::Init { grid_n }, k, &seen, sigma) {
        Ok(mesh) => fit_of(keypoint_residuals(k, &mesh, &unseen)).median_rel,
        Err(_) => f64::INFINITY,
    }
}

/// How the guard repairs spikes: single vertices the refinement dragged far across the
/// image (see [`despike_vertices`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Despiking {
    /// A face whose projected area is more than this many times its initialized area is
    /// a spike's (`INFINITY` turns despiking off).
    pub max_stretch: f64,
}

/// Despiking: the initialized grid is a height field over the image, every face one grid
/// cell's two triangles, so a face the refinement stretched to many times its cell's area
/// in the image is a spike: a vertex dragged across its neighbours, drawing a sliver of
/// wrong depth over the pixels it crosses (on one held-out keyframe, one such sliver took
/// the mean depth error from init's 0.9 m to 2.2 m). Of each such face, the vertex that moved furthest in the image (from
/// its initialized projection) goes to the mean of its mesh neighbours' positions, so
/// the refinement around it is kept; repeated while faces are still stretched, up to
/// [`MAX_DESPIKE_PASSES`] passes, each vertex moving at most once. Not to init: where
/// the keypoints were outliers, init's own vertex there is the spike the network took
/// out (putting stretched faces back at init raised one held-out SfM keyframe's Chamfer
/// from 22 to 592 m²). Faces init itself does not project (a vertex behind the camera, or zero
/// area) are not judged. Returns the number of vertices moved.
pub fn despike_vertices(
    k: &Intrinsics,
    init_mesh: &TriMesh,
    mesh: &mut TriMesh,
    rule: &Despiking,
) -> usize {
    let n = mesh.vertices.len();
    if rule.max_stretch.is_nan()
        || rule.max_stretch == f64::INFINITY
        || init_mesh.vertices.len() != n
    {
        return 0;
    }
    let project = |v: &Vector3<f64>| k.project(v).map(|(u, w)| [u, w]);
    let twice_area = |vs: &[Vector3<f64>], f: &[usize; 3]| -> Option<f64> {
        Some(cross2(
            project(&vs[f[0]])?,
            project(&vs[f[1]])?,
            project(&vs[f[2]])?,
        ))
    };
    // Faces with valid indices, with twice their initialized projected area.
    let faces: Vec<([usize; 3], f64)> = mesh
        .faces
        .iter()
        .map(|f| f.map(|i| i as usize))
        .filter(|f| f.iter().all(|&i| i < n))
        .filter_map(|f| {
            Some((
                f,
                twice_area(&init_mesh.vertices, &f).filter(|a| *a != 0.0)?,
            ))
        })
        .collect();
    let mut neighbours: Vec<Vec<usize>> = vec![Vec::new(); n];
    for (f, _) in &faces {
        for a in 0..3 {
            for b in 0..3 {
                if a != b && !neighbours[f[a]].contains(&f[b]) {
                    neighbours[f[a]].push(f[b]);
                }
            }
        }
    }
    let init_px: Vec<Option<[f64; 2]>> = init_mesh.vertices.iter().map(project).collect();
    let stretched = |vs: &[Vector3<f64>], f: &[usize; 3], a0: f64| {
        twice_area(vs, f).is_none_or(|a| a.abs() > rule.max_stretch * a0.abs())
    };
    let mut moved = vec![false; n];
    let mut count = 0;
    for _ in 0..MAX_DESPIKE_PASSES {
        let mut changed = false;
        for (f, a0) in &faces {
            if !stretched(&mesh.vertices, f, *a0) {
                continue;
            }
            let shift_px = |i: usize| match (project(&mesh.vertices[i]), init_px[i]) {
                (Some(p), Some(q)) => (p[0] - q[0]).hypot(p[1] - q[1]),
                _ => f64::INFINITY,
            };
            let Some(spike) = f
                .iter()
                .copied()
                .filter(|&i| !moved[i])
                .max_by(|&a, &b| shift_px(a).total_cmp(&shift_px(b)))
            else {
                continue;
            };
            let ring = &neighbours[spike];
            mesh.vertices[spike] =
                ring.iter().map(|&j| mesh.vertices[j]).sum::<Vector3<f64>>() / ring.len() as f64;
            moved[spike] = true;
            count += 1;
            changed = true;
        }
        if !changed {
            break;
        }
    }
    count
}

/// The most passes of [`despike_vertices`] (a pass moves at least one vertex, or it ends).
pub const MAX_DESPIKE_PASSES: usize = 8;

/// The acceptance rule: keep the refined mesh iff
/// `refined.median_rel <= max_ratio * init.median_rel + slack_rel`, or, when the keyframe
/// reports sigmas, iff `refined.median_rel <= sigma_factor * median(sigma / depth)` (the
/// refinement stays within what the drone says its keypoints are worth); and, when the
/// keyframe reports sigmas, never when
/// `refined.median_rel - init.median_rel > sigma_excess_max * median(sigma / depth)` (the
/// refinement moved away from the keypoints by more than they are said to be off).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefineGuard {
    pub max_ratio: f64,
    pub slack_rel: f64,
    /// 0 turns the sigma rule off.
    pub sigma_factor: f64,
    /// `INFINITY` turns the sigma excess rule off.
    pub sigma_excess_max: f64,
    /// After acceptance, the vertices whose nearby keypoints the initialized mesh already
    /// fits keep their initialized position ([`anchor_vertices`]).
    pub anchoring: Anchoring,
    /// Then the spikes (vertices dragged far across the image) go to their neighbours'
    /// mean ([`despike_vertices`]).
    pub despiking: Despiking,
    /// Last, the mesh is corrected towards the keypoints where held-out keypoints say
    /// that pays ([`correct_to_keypoints`]).
    pub correction: KeypointCorrection,
}

impl Default for RefineGuard {
    /// Calibrated for the committed model by `training/calibrate_guard.py` on the
    /// validation flights, the noiseless training flights and the noiseless harm lanes
    /// over the training areas (never the test flights): the frame rule is off (every
    /// finite ratio cost validation gain: the network leaves noisy keypoints it should not
    /// follow, so its keypoint residual grows while its error shrinks); anchoring keeps
    /// exact, smooth-fitting keypoints' vertices at init, and on keyframes whose
    /// keypoints look exact (init's median residual at most 0.05 %) also those the
    /// refinement fits worse; despiking takes out vertices dragged across the image
    /// (training/README.md, "Refinement guard").
    fn default() -> Self {
        Self {
            max_ratio: f64::INFINITY,
            slack_rel: 0.0,
            sigma_factor: 0.0,
            sigma_excess_max: f64::INFINITY,
            anchoring: Anchoring {
                rel: 0.002,
                radius_spacings: 1.0,
                worse_rel: 0.03,
                worse_gate_rel: 0.0005,
                worse_gate_held_out: true,
                fill_rel: 0.0005,
            },
            despiking: Despiking { max_stretch: 2.0 },
            correction: KeypointCorrection {
                prior_weights: [0.03, 0.3, 3.0, f64::NAN],
                outlier_scale: 3.0,
                scored_folds: 2,
            },
        }
    }
}

/// What the guard decided for one keyframe.
#[derive(Debug, Clone, PartialEq)]
pub struct GuardDecision {
    pub init: KeypointFit,
    pub refined: KeypointFit,
    /// Median of the keypoints' reported `sigma / depth`, when the keyframe has sigmas.
    pub sigma_median_rel: Option<f64>,
    pub accepted: bool,
    /// Vertices put back at init by anchoring (set by the stage that applies it).
    pub anchored_vertices: usize,
    /// Vertices moved by despiking, after anchoring.
    pub despiked_vertices: usize,
    /// The keypoint correction, after despiking.
    pub correction: CorrectionOutcome,
    /// Why the correction could not run (its solver failed), when it could not.
    pub correction_error: Option<String>,
}

impl GuardDecision {
    /// What the keypoint correction did, as the worker's metric labels it: `applied`,
    /// `not_run` (off, or too few keypoints on the mesh) or `solver_error`.
    pub fn correction_reason(&self) -> &'static str {
        match (&self.correction_error, self.correction.prior_weight) {
            (Some(_), _) => "solver_error",
            (None, Some(_)) => "applied",
            (None, None) => "not_run",
        }
    }
}

impl RefineGuard {
    pub fn decide(
        &self,
        k: &Intrinsics,
        init_mesh: &TriMesh,
        refined_mesh: &TriMesh,
        points: &[SparsePoint],
        sigma_m: Option<&[f64]>,
    ) -> GuardDecision {
        let init = keypoint_fit(k, init_mesh, points);
        let refined = keypoint_fit(k, refined_mesh, points);
        self.decide_fits(init, refined, points, sigma_m)
    }

    /// The whole guard as a worker runs it: the decision, and the mesh to ship (the
    /// initialized one when rejected, else the refined one with anchoring, despiking and
    /// the keypoint correction applied).
    /// `init_raster` is [`rasterize_depth`](crate::raster::rasterize_depth) of
    /// `init_mesh` (the worker draws it once for the network's input and the guard); the
    /// refined mesh is drawn at the keypoints' pixels once here, for both its fit and the
    /// anchoring. `reconstructor` solves the worse rule's held-out init (the worker passes
    /// the one its init stage uses, whose solver is already built).
    pub fn apply(
        &self,
        reconstructor: &Reconstructor,
        k: &Intrinsics,
        init_mesh: &TriMesh,
        init_raster: &DepthImage,
        refined_mesh: &TriMesh,
        points: &[SparsePoint],
        sigma_m: Option<&[f64]>,
    ) -> (GuardDecision, TriMesh) {
        let init_residuals = residuals_in(init_raster, points);
        let refined_residuals = keypoint_residuals(k, refined_mesh, points);
        let init = fit_of(init_residuals.clone());
        let refined = fit_of(refined_residuals.clone());
        let mut d = self.decide_fits(init, refined, points, sigma_m);
        if !d.accepted {
            return (d, init_mesh.clone());
        }
        // The grid's side, for the solver of the held-out init and of the correction.
        let side = (init_mesh.vertices.len() as f64).sqrt().round() as usize;
        let mut rule = self.anchoring;
        if rule.worse_rel > 0.0
            && rule.worse_gate_held_out
            && init.median_rel <= rule.worse_gate_rel
            && held_out_median_rel(reconstructor, k, side, points, sigma_m) > rule.worse_gate_rel
        {
            rule.worse_rel = 0.0;
        }
        let (mut mesh, anchored) = anchor_vertices(
            k,
            init_mesh,
            refined_mesh,
            points,
            &init_residuals,
            &refined_residuals,
            &rule,
        );
        d.anchored_vertices = anchored;
        d.despiked_vertices = despike_vertices(k, init_mesh, &mut mesh, &self.despiking);
        if !self.correction.is_off() {
            let corrected = reconstructor.solver(side, k).and_then(|solver| {
                correct_to_keypoints(&solver, k, &mesh, points, &self.correction)
            });
            match corrected {
                Ok((corrected, outcome)) => {
                    mesh = corrected;
                    d.correction = outcome;
                }
                // The mesh stays as despiking left it; the worker counts the failure.
                Err(e) => d.correction_error = Some(e.to_string()),
            }
        }
        (d, mesh)
    }

    fn decide_fits(
        &self,
        init: KeypointFit,
        refined: KeypointFit,
        points: &[SparsePoint],
        sigma_m: Option<&[f64]>,
    ) -> GuardDecision {
        let sigma_median_rel = sigma_m
            .filter(|s| s.len() == points.len() && !s.is_empty())
            .map(|s| {
                let mut rel: Vec<f64> = points.iter().zip(s).map(|(p, s)| s / p.depth_m).collect();
                rel.sort_by(f64::total_cmp);
                rel[rel.len() / 2]
            });
        // An infinite ratio is "off" even where init fits exactly (inf * 0 is NaN).
        let by_init = self.max_ratio == f64::INFINITY
            || refined.median_rel <= self.max_ratio * init.median_rel + self.slack_rel;
        let by_sigma = sigma_median_rel.is_some_and(|s| {
            self.sigma_factor > 0.0 && refined.median_rel <= self.sigma_factor * s
        });
        let beyond_sigma = sigma_median_rel
            .is_some_and(|s| refined.median_rel - init.median_rel > self.sigma_excess_max * s);
        GuardDecision {
            init,
            refined,
            sigma_median_rel,
            accepted: (by_init || by_sigma) && !beyond_sigma,
            anchored_vertices: 0,
            despiked_vertices: 0,
            correction: CorrectionOutcome::default(),
            correction_error: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reconstruct::{Method, Reconstructor};

    fn by_init(rel: f64) -> Anchoring {
        Anchoring {
            rel,
            radius_spacings: 1.0,
            worse_rel: 0.0,
            worse_gate_rel: f64::INFINITY,
            worse_gate_held_out: false,
            fill_rel: 0.0,
        }
    }

    fn plane(depth: f64) -> (Intrinsics, Vec<SparsePoint>) {
        let k = Intrinsics::square(64, 64.0);
        let pts = (0..50)
            .map(|i| SparsePoint::at_pixel((i * 7) % 64, (i * 13) % 64, depth))
            .collect();
        (k, pts)
    }

    /// [`plane`], its 6x6 init mesh and that mesh with every vertex scaled by `factor`
    /// (each depth along its ray times `factor`).
    fn plane_init_and_scaled(
        depth: f64,
        factor: f64,
    ) -> (Intrinsics, Vec<SparsePoint>, TriMesh, TriMesh) {
        let (k, pts) = plane(depth);
        let init = Reconstructor::new()
            .run(Method::Init { grid_n: 6 }, &k, &pts)
            .expect("init");
        let mut scaled = init.clone();
        for v in &mut scaled.vertices {
            *v *= factor;
        }
        (k, pts, init, scaled)
    }

    #[test]
    fn fit_is_relative_and_exact_on_a_plane() {
        let (k, pts, mesh, pushed) = plane_init_and_scaled(80.0, 1.05);
        assert!(keypoint_fit(&k, &mesh, &pts).median_rel < 1e-9);
        let f = keypoint_fit(&k, &pushed, &pts).median_rel;
        assert!((f - 0.05).abs() < 1e-6, "{f}");
    }

    /// 8 x 8 keypoints at 50 m on a 64 x 64 image, one per 8 px cell centre.
    fn exact_grid_points() -> Vec<SparsePoint> {
        (0..8)
            .flat_map(|r| (0..8).map(move |c| SparsePoint::at_pixel(4 + 8 * r, 4 + 8 * c, 50.0)))
            .collect()
    }

    /// The 9 x 9 init of `pts` and a "refinement" that lifts every vertex by 1 %.
    fn init_and_lifted(k: &Intrinsics, pts: &[SparsePoint]) -> (TriMesh, TriMesh) {
        let init = Reconstructor::new()
            .run(Method::Init { grid_n: 9 }, k, pts)
            .expect("init");
        let mut moved = init.clone();
        for v in &mut moved.vertices {
            *v *= 1.01;
        }
        (init, moved)
    }

    /// Anchoring against a hand count: on a plane with exact points every vertex that
    /// has a keypoint within a grid spacing goes back to init; near a point the init
    /// cannot fit (a 10 % bump) the refinement is kept; noisy points keep it everywhere.
    #[test]
    fn anchoring_keeps_init_where_it_fits_its_keypoints() {
        let k = Intrinsics::square(64, 64.0);
        let pts = exact_grid_points();
        let (init, moved) = init_and_lifted(&k, &pts);
        // A spacing is 64 / 8 = 8 px; the grid reaches 2 px past each image edge and the
        // keypoints sit at pixel centres 4.5 + 8 i, so every vertex but the corner one at
        // (-2, -2) (9.2 px from the nearest) has one within a spacing.
        let res_init = keypoint_residuals(&k, &init, &pts);
        let (out, n) = anchor_vertices(&k, &init, &moved, &pts, &res_init, &[], &by_init(1e-3));
        assert_eq!(n, 80);
        let first = &init.vertices[0];
        assert_eq!(out.vertices[0], moved.vertices[0]);
        assert!((k.fx * first.x / first.z + k.cx + 2.0).abs() < 1e-9);
        assert_eq!(out.vertices[1..], init.vertices[1..]);
        assert_eq!(
            anchor_vertices(&k, &init, &moved, &pts, &res_init, &[], &by_init(0.0)),
            (moved.clone(), 0)
        );
        // One keypoint 10 % too far: init bends towards it and misfits it and its
        // neighbours, so the vertices around it keep the refinement.
        let mut bump = pts.clone();
        bump[27].depth_m = 55.0;
        let (init_b, moved_b) = init_and_lifted(&k, &bump);
        let res = keypoint_residuals(&k, &init_b, &bump);
        let (out_b, n_b) = anchor_vertices(&k, &init_b, &moved_b, &bump, &res, &[], &by_init(1e-3));
        let free = out_b
            .vertices
            .iter()
            .zip(&moved_b.vertices)
            .filter(|(a, b)| a == b)
            .count();
        assert_eq!(free + n_b, 81);
        assert!(
            free >= 4,
            "the bump's cell corners keep the refinement: {free}"
        );
        assert!(res[27] > 1e-3);
        // Every anchored vertex has only well-fitted keypoints within one spacing (8 px),
        // found here by brute force.
        let spacing = 8.0f64;
        for (o, (iv, mv)) in out_b
            .vertices
            .iter()
            .zip(init_b.vertices.iter().zip(&moved_b.vertices))
        {
            let (u, w) = (k.fx * iv.x / iv.z + k.cx, k.fy * iv.y / iv.z + k.cy);
            let near: Vec<usize> = (0..bump.len())
                .filter(|&i| (bump[i].u - u).powi(2) + (bump[i].v - w).powi(2) <= spacing * spacing)
                .collect();
            let want_anchor = !near.is_empty() && near.iter().all(|&i| res[i] <= 1e-3);
            assert_eq!(o == iv, want_anchor, "vertex at ({u:.1}, {w:.1})");
            assert!(o == iv || o == mv);
        }
        // Noisy keypoints (+-3 %): the init misfits them all, nothing is anchored.
        let noisy: Vec<SparsePoint> = pts
            .iter()
            .enumerate()
            .map(|(i, p)| SparsePoint {
                depth_m: p.depth_m * if (i + i / 8) % 2 == 0 { 1.03 } else { 0.97 },
                ..*p
            })
            .collect();
        let (init_n, _) = init_and_lifted(&k, &noisy);
        assert_eq!(
            anchor_vertices(
                &k,
                &init_n,
                &init,
                &noisy,
                &keypoint_residuals(&k, &init_n, &noisy),
                &[],
                &by_init(1e-3)
            )
            .1,
            0
        );
    }

    /// The two wider rules against their definitions, found by brute force over every
    /// vertex and keypoint: `worse_rel` also anchors a vertex whose keypoints init fits
    /// within it and the refinement fits worse; `fill_rel` anchors a keypoint-less vertex
    /// whose grid neighbours with keypoints were all anchored and fit within it.
    #[test]
    fn anchoring_worse_and_fill_rules_match_their_definitions() {
        let k = Intrinsics::square(64, 64.0);
        let pts = exact_grid_points();
        let (init, moved) = init_and_lifted(&k, &pts);
        let res = keypoint_residuals(&k, &init, &pts);
        // Fill: the one keypoint-less vertex (the corner, see above) has three grid
        // neighbours, all anchored, so it follows them.
        let fill = Anchoring {
            fill_rel: 1e-3,
            ..by_init(1e-3)
        };
        let (out, n) = anchor_vertices(&k, &init, &moved, &pts, &res, &[], &fill);
        assert_eq!((n, &out.vertices), (81, &init.vertices));
        // A bump (one keypoint 10 % too far) and a refinement that lifts every vertex by
        // 1 %: near the bump init misfits by more than `rel`, and the lift improves the
        // fit on one side and worsens it on the other.
        let mut bump = pts.clone();
        bump[27].depth_m = 55.0;
        let (init_b, moved_b) = init_and_lifted(&k, &bump);
        let res_i = keypoint_residuals(&k, &init_b, &bump);
        let res_r = keypoint_residuals(&k, &moved_b, &bump);
        let spacing = 8.0f64;
        let pixel = |v: &nalgebra::Vector3<f64>| (k.fx * v.x / v.z + k.cx, k.fy * v.y / v.z + k.cy);
        let near = |(u, w): (f64, f64)| -> Vec<usize> {
            (0..bump.len())
                .filter(|&i| (bump[i].u - u).powi(2) + (bump[i].v - w).powi(2) <= spacing * spacing)
                .collect()
        };
        let worst = |res: &[f64], idx: &[usize]| idx.iter().map(|&i| res[i]).fold(0.0, f64::max);
        for rule in [
            Anchoring {
                worse_rel: 0.2,
                ..by_init(1e-3)
            },
            Anchoring {
                worse_rel: 0.2,
                fill_rel: 1e-3,
                ..by_init(1e-3)
            },
            Anchoring {
                worse_rel: 0.2,
                ..by_init(0.0)
            },
        ] {
            let (out, n) = anchor_vertices(&k, &init_b, &moved_b, &bump, &res_i, &res_r, &rule);
            let own: Vec<bool> = init_b
                .vertices
                .iter()
                .map(|v| {
                    let idx = near(pixel(v));
                    let (wi, wr) = (worst(&res_i, &idx), worst(&res_r, &idx));
                    !idx.is_empty()
                        && ((rule.rel > 0.0 && wi <= rule.rel) || (wi <= rule.worse_rel && wr > wi))
                })
                .collect();
            let mut want = own.clone();
            if rule.fill_rel > 0.0 {
                for (j, v) in init_b.vertices.iter().enumerate() {
                    if !near(pixel(v)).is_empty() {
                        continue;
                    }
                    let neighbours: Vec<usize> = (0..81)
                        .filter(|&q| {
                            q != j
                                && (q / 9).abs_diff(j / 9) <= 1
                                && (q % 9).abs_diff(j % 9) <= 1
                                && !near(pixel(&init_b.vertices[q])).is_empty()
                        })
                        .collect();
                    want[j] = !neighbours.is_empty()
                        && neighbours.iter().all(|&q| {
                            own[q]
                                && worst(&res_i, &near(pixel(&init_b.vertices[q]))) <= rule.fill_rel
                        });
                }
            }
            for (j, (o, (iv, mv))) in out
                .vertices
                .iter()
                .zip(init_b.vertices.iter().zip(&moved_b.vertices))
                .enumerate()
            {
                assert_eq!(o == iv, want[j], "{rule:?}: vertex {j}");
                assert!(o == iv || o == mv);
            }
            assert_eq!(n, want.iter().filter(|&&a| a).count());
        }
        // The worse rule widens rel-only anchoring near the bump, but not everywhere.
        let by_rel =
            anchor_vertices(&k, &init_b, &moved_b, &bump, &res_i, &res_r, &by_init(1e-3)).1;
        let wider = Anchoring {
            worse_rel: 0.2,
            ..by_init(1e-3)
        };
        let n_wider = anchor_vertices(&k, &init_b, &moved_b, &bump, &res_i, &res_r, &wider).1;
        assert!(by_rel < n_wider && n_wider < 81, "{by_rel} {n_wider}");
        // The gate: the worse rule applies iff init's median residual is at most it.
        let median = fit_of(res_i.clone()).median_rel;
        assert!(median > 0.0);
        for (gate, want) in [
            (median, n_wider),
            (f64::INFINITY, n_wider),
            (median * (1.0 - 1e-9), by_rel),
            (0.0, by_rel),
        ] {
            let gated = Anchoring {
                worse_gate_rel: gate,
                ..wider
            };
            let (out, n) = anchor_vertices(&k, &init_b, &moved_b, &bump, &res_i, &res_r, &gated);
            let (want_mesh, _) = if want == n_wider {
                anchor_vertices(&k, &init_b, &moved_b, &bump, &res_i, &res_r, &wider)
            } else {
                anchor_vertices(&k, &init_b, &moved_b, &bump, &res_i, &res_r, &by_init(1e-3))
            };
            assert_eq!(
                (n, &out.vertices),
                (want, &want_mesh.vertices),
                "gate {gate}"
            );
        }
    }

    #[test]
    fn rejects_a_refinement_that_leaves_accurate_points_and_accepts_one_within_the_noise() {
        let (k, pts, init, off) = plane_init_and_scaled(50.0, 1.02);
        let rec = Reconstructor::new();
        let g = RefineGuard {
            max_ratio: 1.1,
            sigma_factor: 1.0,
            ..Default::default()
        };
        assert!(!g.decide(&k, &init, &off, &pts, None).accepted);
        // A drone reporting 5 % sigmas: 2 % off is within what its points are worth.
        let sig: Vec<f64> = pts.iter().map(|p| 0.05 * p.depth_m).collect();
        let d = g.decide(&k, &init, &off, &pts, Some(&sig));
        assert!(d.accepted && (d.sigma_median_rel.expect("sigma") - 0.05).abs() < 1e-12);
        // Reporting 0.5 %: not.
        let sig: Vec<f64> = pts.iter().map(|p| 0.005 * p.depth_m).collect();
        assert!(!g.decide(&k, &init, &off, &pts, Some(&sig)).accepted);
        // Noisy points (+-3 % alternating): the init mesh is off by about that, and a
        // refinement onto the true plane is within the noise.
        let noisy: Vec<SparsePoint> = pts
            .iter()
            .enumerate()
            .map(|(i, p)| SparsePoint {
                depth_m: p.depth_m * if i % 2 == 0 { 1.03 } else { 0.97 },
                ..*p
            })
            .collect();
        let noisy_init = rec
            .run(Method::Init { grid_n: 6 }, &k, &noisy)
            .expect("init");
        let lenient = RefineGuard {
            max_ratio: 2.0,
            ..g
        };
        let d = lenient.decide(&k, &noisy_init, &init, &noisy, None);
        assert!(d.accepted, "{d:?}");
        // Init fits part of this noise (2.1 % against the true plane's 3.1 %), so a
        // ratio of 1.1 is conservative and keeps init even here.
        let strict = RefineGuard {
            max_ratio: 1.1,
            ..g
        }
        .decide(&k, &noisy_init, &init, &noisy, None);
        assert!(!strict.accepted, "{strict:?}");
    }

    /// The sigma excess rule: exact keypoints (init fits them to 0) and a refinement 2 %
    /// off them. A drone reporting sigma s: rejected iff 2 % > `sigma_excess_max` * s,
    /// whatever the other rules say; without sigmas the rule has nothing to go on.
    #[test]
    fn sigma_excess_rejects_refinements_further_from_the_keypoints_than_their_sigmas() {
        let (k, pts, init, off) = plane_init_and_scaled(50.0, 1.02);
        let d0 = RefineGuard::default().decide(&k, &init, &off, &pts, None);
        let excess = d0.refined.median_rel - d0.init.median_rel;
        assert!((excess - 0.02).abs() < 1e-6 && d0.accepted, "{d0:?}");
        let g = RefineGuard {
            sigma_excess_max: 3.0,
            ..Default::default()
        };
        assert!(g.decide(&k, &init, &off, &pts, None).accepted);
        for (sigma_rel, accepted) in [
            (0.002, false),
            (excess / 3.0 * 0.999, false),
            (excess / 3.0 * 1.001, true),
            (0.05, true),
        ] {
            let sig: Vec<f64> = pts.iter().map(|p| sigma_rel * p.depth_m).collect();
            let d = g.decide(&k, &init, &off, &pts, Some(&sig));
            assert_eq!(d.accepted, accepted, "sigma {sigma_rel}: {d:?}");
        }
        // It overrides the sigma acceptance rule.
        let both = RefineGuard {
            sigma_factor: 100.0,
            ..g
        };
        let sig: Vec<f64> = pts.iter().map(|p| 0.002 * p.depth_m).collect();
        assert!(!both.decide(&k, &init, &off, &pts, Some(&sig)).accepted);
    }

    /// The vertices of `mesh` sharing a face with vertex `i`, each once.
    fn ring_of(mesh: &TriMesh, i: u32) -> Vec<usize> {
        let mut ring: Vec<usize> = mesh
            .faces
            .iter()
            .filter(|f| f.contains(&i))
            .flat_map(|f| f.iter().filter(|&&j| j != i).map(|&j| j as usize))
            .collect();
        ring.sort_unstable();
        ring.dedup();
        ring
    }

    /// Despiking against its definition on the 9 x 9 init of a plane at 50 m: a
    /// refinement that moves every vertex a little (no face beyond twice its area) is
    /// left alone to the bit; one vertex dragged 3 cells across the image (its faces
    /// 3-4 times their area) goes to the mean of its 6 neighbours and nothing else
    /// moves; the decisions are the same for the scene seen from 4 times as far (only
    /// projected areas are compared); `INFINITY` is off.
    #[test]
    fn despiking_moves_only_the_dragged_vertex_to_its_neighbours_mean() {
        let k = Intrinsics::square(64, 64.0);
        let pts = exact_grid_points();
        let (init, lifted) = init_and_lifted(&k, &pts);
        let rule = Despiking { max_stretch: 2.0 };
        // Every vertex moved by up to a tenth of a cell in the image and 1 % in depth.
        let mut wobbly = lifted.clone();
        for (i, v) in wobbly.vertices.iter_mut().enumerate() {
            let t = i as f64 * 0.7;
            v.x += 0.1 * 8.0 / 64.0 * v.z * t.sin();
            v.y += 0.1 * 8.0 / 64.0 * v.z * t.cos();
        }
        let mut out = wobbly.clone();
        assert_eq!(despike_vertices(&k, &init, &mut out, &rule), 0);
        assert_eq!(out, wobbly);
        // Vertex (4, 4), the middle of the grid, dragged 3 cells to the right.
        let spike = 4 * 9 + 4;
        let mut dragged = wobbly.clone();
        dragged.vertices[spike].x += 3.0 * 8.0 / 64.0 * dragged.vertices[spike].z;
        for (factor, label) in [(1.0, "50 m"), (4.0, "200 m")] {
            let scale = |m: &TriMesh| {
                let mut m = m.clone();
                for v in &mut m.vertices {
                    *v *= factor;
                }
                m
            };
            let (init_s, dragged_s) = (scale(&init), scale(&dragged));
            let mut out = dragged_s.clone();
            assert_eq!(despike_vertices(&k, &init_s, &mut out, &rule), 1, "{label}");
            let ring = ring_of(&dragged_s, spike as u32);
            assert_eq!(ring.len(), 6, "{label}");
            let mean = ring
                .iter()
                .map(|&j| dragged_s.vertices[j])
                .sum::<Vector3<f64>>()
                / 6.0;
            assert!((out.vertices[spike] - mean).norm() < 1e-12, "{label}");
            for (j, (a, b)) in out.vertices.iter().zip(&dragged_s.vertices).enumerate() {
                if j != spike {
                    assert_eq!(a, b, "{label}: vertex {j}");
                }
            }
        }
        let mut out = dragged.clone();
        let off = Despiking {
            max_stretch: f64::INFINITY,
        };
        assert_eq!(despike_vertices(&k, &init, &mut out, &off), 0);
        assert_eq!(out, dragged);
    }

    /// Through the guard: `apply` despikes after anchoring and reports the count.
    #[test]
    fn the_guard_reports_despiked_vertices() {
        let k = Intrinsics::square(64, 64.0);
        let pts = exact_grid_points();
        let (init, mut dragged) = init_and_lifted(&k, &pts);
        let spike = 4 * 9 + 4;
        dragged.vertices[spike].x += 3.0 * 8.0 / 64.0 * dragged.vertices[spike].z;
        let g = RefineGuard {
            anchoring: by_init(0.0),
            ..Default::default()
        };
        let raster = crate::raster::rasterize_depth(&k, &init);
        let (d, shipped) = g.apply(
            &Reconstructor::new(),
            &k,
            &init,
            &raster,
            &dragged,
            &pts,
            None,
        );
        assert!(d.accepted);
        assert_eq!(d.despiked_vertices, 1);
        assert_ne!(shipped.vertices[spike], dragged.vertices[spike]);
    }

    /// The held-out gate tells sparse noisy keypoints from exact ones where the in-sample
    /// residual cannot: 60 keypoints on a plane at 50 m and a 9 x 9 init (81 vertices,
    /// more than the keypoints). Exact: the held-out residual is 0 (a plane is what the
    /// init represents exactly). With uniform ±2 % noise: the init bends towards the 48
    /// keypoints it sees, so their residual is well under the noise, while the 12 it did
    /// not see are off by about the noise. Too few keypoints: `INFINITY`.
    #[test]
    fn held_out_residual_sees_noise_the_in_sample_residual_hides() {
        let k = Intrinsics::square(64, 64.0);
        let mut state = 12345u64;
        let mut uniform = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let exact: Vec<SparsePoint> = (0..60)
            .map(|_| {
                SparsePoint::at_pixel(
                    (uniform() * 64.0) as usize,
                    (uniform() * 64.0) as usize,
                    50.0,
                )
            })
            .collect();
        assert!(held_out_median_rel(&Reconstructor::new(), &k, 9, &exact, None) < 1e-9);
        let noisy: Vec<SparsePoint> = exact
            .iter()
            .map(|p| SparsePoint {
                depth_m: p.depth_m * (1.0 + 0.02 * (uniform() - 0.5) * 2.0),
                ..*p
            })
            .collect();
        let init = Reconstructor::new()
            .run(Method::Init { grid_n: 9 }, &k, &noisy)
            .expect("init");
        let in_sample = keypoint_fit(&k, &init, &noisy).median_rel;
        let held_out = held_out_median_rel(&Reconstructor::new(), &k, 9, &noisy, None);
        assert!(
            held_out > 0.003 && held_out > 2.0 * in_sample,
            "{held_out} {in_sample}"
        );
        assert_eq!(
            held_out_median_rel(&Reconstructor::new(), &k, 9, &exact[..40], None),
            f64::INFINITY
        );
    }
}
