//! The refinement guard: a learned refinement must not contradict the keyframe's own
//! measurements. The refined and the initialized mesh are both compared with the sparse
//! keypoints (relative depth residual at each keypoint's pixel); when the refined mesh
//! is much further from them than the initialized one, the worker keeps the initialized
//! mesh. With accurate keypoints the initialized mesh fits them closely, so a refinement
//! that moves the surface away from them is rejected ("do no harm"); with noisy keypoints
//! the initialized mesh itself is off by about the noise, and a refinement that stays
//! within a few times that is accepted.
//!
//! Everything is relative (residual / depth), so the decision does not depend on the
//! altitude.

use crate::raster::rasterize;
use crate::{Intrinsics, SparsePoint, TriMesh};

/// How well a mesh fits the keypoints.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeypointFit {
    /// Median over keypoints of `|mesh depth - keypoint depth| / keypoint depth` at the
    /// keypoint's pixel (1.0 where the mesh draws nothing there).
    pub median_rel: f64,
}

/// Relative depth residuals of `mesh` (camera frame) at the keypoints.
pub fn keypoint_fit(k: &Intrinsics, mesh: &TriMesh, points: &[SparsePoint]) -> KeypointFit {
    let raster = rasterize(k, mesh);
    let (w, h) = (k.width as usize, k.height as usize);
    let mut rel: Vec<f64> = points
        .iter()
        .map(|p| {
            let (c, r) = (p.u.floor(), p.v.floor());
            let inside = c >= 0.0 && r >= 0.0 && (c as usize) < w && (r as usize) < h;
            let d = if inside {
                raster.depth_m[r as usize * w + c as usize] as f64
            } else {
                0.0
            };
            if d > 0.0 && p.depth_m > 0.0 {
                ((d - p.depth_m) / p.depth_m).abs()
            } else {
                1.0
            }
        })
        .collect();
    if rel.is_empty() {
        return KeypointFit { median_rel: 1.0 };
    }
    rel.sort_by(f64::total_cmp);
    KeypointFit {
        median_rel: rel[rel.len() / 2],
    }
}

/// The acceptance rule: keep the refined mesh iff
/// `refined.median_rel <= max_ratio * init.median_rel + slack_rel`, or, when the keyframe
/// reports sigmas, iff `refined.median_rel <= sigma_factor * median(sigma / depth)` (the
/// refinement stays within what the drone says its keypoints are worth).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefineGuard {
    pub max_ratio: f64,
    pub slack_rel: f64,
    /// 0 turns the sigma rule off.
    pub sigma_factor: f64,
}

impl Default for RefineGuard {
    /// `max_ratio` and `slack_rel` calibrated for the committed model on the validation
    /// flights by `training/calibrate_guard.py` (the best noisy-flight gain that keeps
    /// every noiseless validation flight within 2 % of init). The calibration also chose
    /// `sigma_factor` 0.5, but on the held-out flights that let the network add
    /// centimetres to exact keypoints (France's 2 cm fields: up to -193 % l2), so the
    /// sigma rule is off (training/README.md, "Refinement guard").
    fn default() -> Self {
        Self {
            max_ratio: 1.1,
            slack_rel: 0.0,
            sigma_factor: 0.0,
        }
    }
}

/// What the guard decided for one keyframe.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GuardDecision {
    pub init: KeypointFit,
    pub refined: KeypointFit,
    /// Median of the keypoints' reported `sigma / depth`, when the keyframe has sigmas.
    pub sigma_median_rel: Option<f64>,
    pub accepted: bool,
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
        let sigma_median_rel = sigma_m
            .filter(|s| s.len() == points.len() && !s.is_empty())
            .map(|s| {
                let mut rel: Vec<f64> = points.iter().zip(s).map(|(p, s)| s / p.depth_m).collect();
                rel.sort_by(f64::total_cmp);
                rel[rel.len() / 2]
            });
        let by_init = refined.median_rel <= self.max_ratio * init.median_rel + self.slack_rel;
        let by_sigma = sigma_median_rel.is_some_and(|s| {
            self.sigma_factor > 0.0 && refined.median_rel <= self.sigma_factor * s
        });
        GuardDecision {
            init,
            refined,
            sigma_median_rel,
            accepted: by_init || by_sigma,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reconstruct::{Method, Reconstructor};

    fn plane(depth: f64) -> (Intrinsics, Vec<SparsePoint>) {
        let k = Intrinsics::square(64, 64.0);
        let pts = (0..50)
            .map(|i| SparsePoint::at_pixel((i * 7) % 64, (i * 13) % 64, depth))
            .collect();
        (k, pts)
    }

    #[test]
    fn fit_is_relative_and_exact_on_a_plane() {
        let (k, pts) = plane(80.0);
        let mesh = Reconstructor::new()
            .run(Method::Init { grid_n: 6 }, &k, &pts)
            .expect("init");
        assert!(keypoint_fit(&k, &mesh, &pts).median_rel < 1e-9);
        let mut pushed = mesh.clone();
        for v in &mut pushed.vertices {
            *v *= 1.05;
        }
        let f = keypoint_fit(&k, &pushed, &pts).median_rel;
        assert!((f - 0.05).abs() < 1e-6, "{f}");
    }

    #[test]
    fn rejects_a_refinement_that_leaves_accurate_points_and_accepts_one_within_the_noise() {
        let (k, pts) = plane(50.0);
        let rec = Reconstructor::new();
        let init = rec.run(Method::Init { grid_n: 6 }, &k, &pts).expect("init");
        let mut off = init.clone();
        for v in &mut off.vertices {
            *v *= 1.02;
        }
        let g = RefineGuard {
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
        // Init fits part of this noise (2.1 % against the true plane's 3.1 %), so the
        // calibrated default (ratio 1.1) is conservative and keeps init even here.
        let strict = RefineGuard::default().decide(&k, &noisy_init, &init, &noisy, None);
        assert!(!strict.accepted, "{strict:?}");
    }
}
