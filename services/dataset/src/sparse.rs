//! Sparse depth like a SLAM front end would produce it.
//!
//! Keypoints are placed where a feature tracker finds them: Shi-Tomasi corners (minimum
//! eigenvalue of the 5x5 structure tensor of Sobel gradients), non-maximum suppressed in a
//! 5x5 window and spread over a 16x16 bucket grid (round-robin over buckets, strongest
//! first, as ORB-SLAM distributes its features). Smaller point sets are prefixes of larger
//! ones, so `Pcds_500` is a subset of `Pcds_1000`. Only pixels with ground-truth depth are
//! used. If corners run out, the strongest remaining gradient pixels fill up.
//!
//! Noise models:
//! - `none`: exactly the ground-truth depth at the keypoint (the paper's noiseless setting).
//! - `slam`: triangulation-like error, Gaussian with sigma = 2.5e-4 * d^2 m (0.9 m at 60 m,
//!   2.5 m at 100 m), plus 2 % outliers off by 10-30 % of the depth. Mean |error| is about
//!   1.0 m at 60 m and 2.4 m at 100 m range, like the paper's SLAM points (1-2.5 m).
//! - `sfm`: structure-from-motion-like, fitted to the real SfM points of the SensatUrban
//!   frame (`SparseDepth.png` vs `GT_Depth.png`, depths 55-75 m: median |error| 0.36 m,
//!   30 % > 1 m, 21.7 % > 2 m, 13.6 % > 5 m, 8.1 % > 10 m, 0.2 % > 20 m, mean signed
//!   +1.5 m, 95 % of the > 5 m errors too far). Inliers: Gaussian with
//!   sigma = 8.4e-5 * d^2 m (0.39 m at 68 m); 22 % outliers off by a relative
//!   `0.02 + 0.23 u^1.5` (u uniform in [0, 1): 2-25 % of the depth, median 10 %), too far
//!   with probability 0.9. At 68 m this gives median |error| about 0.35 m, 13-14 % > 5 m,
//!   7 % > 10 m, mean signed +1.4 m (test `sfm_noise_matches_the_real_frame`).
//!
//! Every model takes a scale (`dataset render --noise-scale`) that multiplies its
//! inlier sigma and its outlier magnitudes. A point's noise depends only on the seed
//! and its pixel, so nested sets agree.
//!
//! Reported sigma (what a drone would send as `Keypoints.sigma_m`, written as
//! `Sigmas_N/`): the model's nominal inlier sigma at the measured depth (`none`: 0.2 %
//! of the depth, a drone claiming near-exact depth); for `sfm` each point's own sigma,
//! the nominal one times a log-normal factor (sigma of its log 0.25), with which its
//! inlier error is drawn (per-point covariances vary and mean something). Outliers
//! report a sigma like inliers: the drone does not know which points are wrong.

use rand::{Rng, SeedableRng};
use rand_distr_free::standard_normal;
use serde::{Deserialize, Serialize};
use terrainmesh_geometry::{DepthImage, Image, SparsePoint};

/// Depth noise applied to the keypoints.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NoiseModel {
    None,
    Slam,
    Sfm,
}

impl std::str::FromStr for NoiseModel {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "none" => Ok(Self::None),
            "slam" => Ok(Self::Slam),
            "sfm" => Ok(Self::Sfm),
            other => Err(format!(
                "unknown noise model `{other}` (expected none, slam or sfm)"
            )),
        }
    }
}

/// Sigma of the SLAM model at depth `d` metres.
pub fn slam_sigma_m(d: f64) -> f64 {
    2.5e-4 * d * d
}

/// Fraction of SLAM outliers.
pub const SLAM_OUTLIER_FRACTION: f64 = 0.02;

mod rand_distr_free {
    use rand::Rng;
    /// A standard normal sample (Box-Muller), to avoid another dependency.
    pub fn standard_normal<R: Rng>(rng: &mut R) -> f64 {
        let u1: f64 = rng.random::<f64>().max(1e-300);
        let u2: f64 = rng.random();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
}

/// Sigma of the SfM model's inliers at depth `d` metres.
pub fn sfm_sigma_m(d: f64) -> f64 {
    8.4e-5 * d * d
}

/// Fraction of SfM outliers and the probability that one is too far.
pub const SFM_OUTLIER_FRACTION: f64 = 0.22;
pub const SFM_TOO_FAR: f64 = 0.9;

/// The sigma a drone reports with a `none` (exact) keypoint, as a fraction of the depth.
pub const EXACT_REPORTED_SIGMA_REL: f64 = 0.002;

/// A keypoint as a front end would report it: measured depth and reported sigma.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measurement {
    pub depth_m: f64,
    pub sigma_m: f64,
}

/// The depth a SLAM front end would report for a keypoint of true depth `d` at pixel
/// index `pixel` (noise scale 1).
pub fn noisy_depth(model: NoiseModel, d: f64, pixel: usize, seed: u64) -> f64 {
    measure(model, 1.0, d, pixel, seed).depth_m
}

/// Measured depth and reported sigma of a keypoint of true depth `d` under `model` with
/// its noise scaled by `scale` (module docs).
pub fn measure(model: NoiseModel, scale: f64, d: f64, pixel: usize, seed: u64) -> Measurement {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
        seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ pixel as u64,
    );
    let (depth, nominal) = match model {
        NoiseModel::None => (d, EXACT_REPORTED_SIGMA_REL * d),
        NoiseModel::Slam => {
            let noisy = if rng.random::<f64>() < SLAM_OUTLIER_FRACTION {
                let mag = scale * rng.random_range(0.1..0.3);
                let sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
                d * (1.0 + sign * mag)
            } else {
                d + scale * slam_sigma_m(d) * standard_normal(&mut rng)
            };
            (noisy, scale * slam_sigma_m(d))
        }
        NoiseModel::Sfm => {
            // Per-point sigma (what the drone reports), and inliers are drawn with it.
            let sigma = scale * sfm_sigma_m(d) * (0.25 * standard_normal(&mut rng)).exp();
            let noisy = if rng.random::<f64>() < SFM_OUTLIER_FRACTION {
                let u: f64 = rng.random();
                let mag = scale * (0.02 + 0.23 * u.powf(1.5));
                let sign = if rng.random::<f64>() < SFM_TOO_FAR {
                    1.0
                } else {
                    -1.0
                };
                d * (1.0 + sign * mag)
            } else {
                d + sigma * standard_normal(&mut rng)
            };
            (noisy, sigma)
        }
    };
    let depth_m = depth.max(0.05 * d);
    // Reported from the measured depth (the drone does not know the true one).
    let sigma_m = match model {
        NoiseModel::None => nominal,
        _ => nominal * (depth_m / d).powi(2),
    };
    Measurement { depth_m, sigma_m }
}

/// Shi-Tomasi corner response per pixel of an RGB image.
pub fn corner_response(rgb: &Image<u8>) -> Vec<f32> {
    let w = rgb.width as usize;
    let h = rgb.height as usize;
    let gray: Vec<f32> = rgb
        .data
        .chunks_exact(3)
        .map(|p| 0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32)
        .collect();
    let at = |r: isize, c: isize| {
        gray[(r.clamp(0, h as isize - 1) as usize) * w + c.clamp(0, w as isize - 1) as usize]
    };
    let mut ixx = vec![0f32; w * h];
    let mut iyy = vec![0f32; w * h];
    let mut ixy = vec![0f32; w * h];
    for r in 0..h as isize {
        for c in 0..w as isize {
            let gx = (at(r - 1, c + 1) + 2.0 * at(r, c + 1) + at(r + 1, c + 1))
                - (at(r - 1, c - 1) + 2.0 * at(r, c - 1) + at(r + 1, c - 1));
            let gy = (at(r + 1, c - 1) + 2.0 * at(r + 1, c) + at(r + 1, c + 1))
                - (at(r - 1, c - 1) + 2.0 * at(r - 1, c) + at(r - 1, c + 1));
            let i = r as usize * w + c as usize;
            ixx[i] = gx * gx;
            iyy[i] = gy * gy;
            ixy[i] = gx * gy;
        }
    }
    let box5 = |src: &[f32]| -> Vec<f32> {
        let mut tmp = vec![0f32; w * h];
        for r in 0..h {
            for c in 0..w {
                let mut s = 0.0;
                for dc in -2isize..=2 {
                    s += src[r * w + (c as isize + dc).clamp(0, w as isize - 1) as usize];
                }
                tmp[r * w + c] = s;
            }
        }
        let mut out = vec![0f32; w * h];
        for r in 0..h {
            for c in 0..w {
                let mut s = 0.0;
                for dr in -2isize..=2 {
                    s += tmp[(r as isize + dr).clamp(0, h as isize - 1) as usize * w + c];
                }
                out[r * w + c] = s;
            }
        }
        out
    };
    let (sxx, syy, sxy) = (box5(&ixx), box5(&iyy), box5(&ixy));
    (0..w * h)
        .map(|i| {
            let (a, b, c) = (sxx[i], syy[i], sxy[i]);
            0.5 * (a + b) - (0.25 * (a - b) * (a - b) + c * c).sqrt()
        })
        .collect()
}

/// Keypoint pixels (row-major indices) in selection order, at most `max_count`.
pub fn select_keypoints(
    rgb: &Image<u8>,
    depth: &DepthImage,
    max_count: usize,
    seed: u64,
) -> Vec<usize> {
    let w = rgb.width as usize;
    let h = rgb.height as usize;
    let resp = corner_response(rgb);
    let valid = |i: usize| depth.data[i] > 0.0 && depth.data[i].is_finite();
    // Non-maximum suppression in 5x5 (ties broken by index).
    const BUCKETS: usize = 16;
    let mut buckets: Vec<Vec<(f32, usize)>> = vec![Vec::new(); BUCKETS * BUCKETS];
    let mut is_corner = vec![false; w * h];
    for r in 2..h.saturating_sub(2) {
        for c in 2..w.saturating_sub(2) {
            let i = r * w + c;
            let v = resp[i];
            if !(v > 1.0) || !valid(i) {
                continue;
            }
            let mut is_max = true;
            'win: for dr in -2isize..=2 {
                for dc in -2isize..=2 {
                    let j = (r as isize + dr) as usize * w + (c as isize + dc) as usize;
                    if j != i && (resp[j] > v || (resp[j] == v && j < i)) {
                        is_max = false;
                        break 'win;
                    }
                }
            }
            if is_max {
                is_corner[i] = true;
                buckets[(r * BUCKETS / h) * BUCKETS + c * BUCKETS / w].push((v, i));
            }
        }
    }
    for b in &mut buckets {
        b.sort_unstable_by(|x, y| y.0.total_cmp(&x.0).then(x.1.cmp(&y.1)));
    }
    let mut order = Vec::with_capacity(max_count);
    let mut round = 0;
    loop {
        let mut this_round: Vec<(f32, usize)> = buckets
            .iter()
            .filter_map(|b| b.get(round).copied())
            .collect();
        if this_round.is_empty() || order.len() >= max_count {
            break;
        }
        this_round.sort_unstable_by(|x, y| y.0.total_cmp(&x.0).then(x.1.cmp(&y.1)));
        for (_, i) in this_round {
            if order.len() < max_count {
                order.push(i);
            }
        }
        round += 1;
    }
    if order.len() < max_count {
        // Fill with the strongest remaining textured pixels, ties in random order.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut rest: Vec<(f32, u32, usize)> = (0..w * h)
            .filter(|&i| valid(i) && !is_corner[i])
            .map(|i| (resp[i], rng.random::<u32>(), i))
            .collect();
        rest.sort_unstable_by(|x, y| y.0.total_cmp(&x.0).then(x.1.cmp(&y.1)));
        order.extend(rest.into_iter().take(max_count - order.len()).map(|x| x.2));
    }
    order
}

/// One sparse point set: the points and the sigma each would be reported with.
#[derive(Debug, Clone, PartialEq)]
pub struct SparseSet {
    pub count: usize,
    pub points: Vec<SparsePoint>,
    pub sigma_m: Vec<f64>,
}

/// Nested sparse point sets for every count in `counts`, with `model` noise at `scale`.
pub fn sparse_sets(
    rgb: &Image<u8>,
    depth: &DepthImage,
    counts: &[usize],
    model: NoiseModel,
    scale: f64,
    seed: u64,
) -> Vec<SparseSet> {
    let max = counts.iter().copied().max().unwrap_or(0);
    let order = select_keypoints(rgb, depth, max, seed);
    let w = depth.width as usize;
    let all: Vec<(SparsePoint, f64)> = order
        .iter()
        .map(|&i| {
            let m = measure(model, scale, depth.data[i] as f64, i, seed);
            (SparsePoint::at_pixel(i / w, i % w, m.depth_m), m.sigma_m)
        })
        .collect();
    counts
        .iter()
        .map(|&n| {
            let part = &all[..n.min(all.len())];
            SparseSet {
                count: n,
                points: part.iter().map(|x| x.0).collect(),
                sigma_m: part.iter().map(|x| x.1).collect(),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn checker(size: u32, cell: u32) -> Image<u8> {
        let mut data = Vec::new();
        for r in 0..size {
            for c in 0..size {
                let v = if ((r / cell) + (c / cell)) % 2 == 0 {
                    30
                } else {
                    220
                };
                data.extend_from_slice(&[v, v, v]);
            }
        }
        Image::from_vec(size, size, 3, data).expect("img")
    }

    #[test]
    fn keypoints_sit_on_corners_and_are_nested() {
        let rgb = checker(128, 16);
        let depth = DepthImage::filled(128, 128, 1, 50.0);
        let sets = sparse_sets(&rgb, &depth, &[10, 40], NoiseModel::None, 1.0, 1);
        assert_eq!(sets[0].points.len(), 10);
        assert_eq!(sets[1].points[..10], sets[0].points[..]);
        assert!(sets[1].sigma_m.iter().all(|s| (s - 0.1).abs() < 1e-12));
        // The strongest corners are checkerboard corners: within 2 px of a multiple of 16.
        for p in &sets[0].points {
            let near = |x: f64| {
                let m = x.rem_euclid(16.0);
                m.min(16.0 - m) <= 2.5
            };
            assert!(near(p.u) && near(p.v), "({}, {})", p.u, p.v);
            assert_eq!(p.depth_m, 50.0);
        }
    }

    #[test]
    fn slam_noise_has_the_stated_scale() {
        let n = 20000;
        let d = 80.0;
        let errs: Vec<f64> = (0..n)
            .map(|i| noisy_depth(NoiseModel::Slam, d, i, 3) - d)
            .collect();
        let inliers: Vec<f64> = errs.iter().copied().filter(|e| e.abs() < 0.1 * d).collect();
        let sd = (inliers.iter().map(|e| e * e).sum::<f64>() / inliers.len() as f64).sqrt();
        assert!(
            (sd - slam_sigma_m(d)).abs() < 0.05 * slam_sigma_m(d),
            "sd {sd}"
        );
        let outliers = errs.iter().filter(|e| e.abs() >= 0.1 * d).count() as f64 / n as f64;
        assert!(
            (outliers - SLAM_OUTLIER_FRACTION).abs() < 0.005,
            "{outliers}"
        );
        assert_eq!(
            noisy_depth(NoiseModel::Slam, d, 17, 3),
            noisy_depth(NoiseModel::Slam, d, 17, 3)
        );
    }

    /// The SfM model against the statistics of the real SfM points of the SensatUrban
    /// frame (module docs), at its median depth of 68 m.
    #[test]
    fn sfm_noise_matches_the_real_frame() {
        let n = 40000;
        let d = 68.4;
        let errs: Vec<f64> = (0..n)
            .map(|i| measure(NoiseModel::Sfm, 1.0, d, i, 11).depth_m - d)
            .collect();
        let frac = |t: f64| errs.iter().filter(|e| e.abs() > t).count() as f64 / n as f64;
        let mut abs: Vec<f64> = errs.iter().map(|e| e.abs()).collect();
        abs.sort_by(f64::total_cmp);
        let median = abs[n / 2];
        let mean_signed = errs.iter().sum::<f64>() / n as f64;
        // Real frame: 0.355 m, 13.6 %, 8.1 %, 0.2 %, +1.51 m.
        assert!((median - 0.355).abs() < 0.06, "median |error| {median}");
        assert!((frac(5.0) - 0.136).abs() < 0.02, "> 5 m: {}", frac(5.0));
        assert!((frac(10.0) - 0.081).abs() < 0.02, "> 10 m: {}", frac(10.0));
        assert!(frac(20.0) < 0.01, "> 20 m: {}", frac(20.0));
        assert!(
            (mean_signed - 1.51).abs() < 0.35,
            "mean signed {mean_signed}"
        );
        let far = errs.iter().filter(|e| **e > 5.0).count() as f64;
        assert!(
            far / (frac(5.0) * n as f64) > 0.85,
            "big errors are mostly too far"
        );
        // Noise scale 2 doubles the inlier spread.
        let m2: Vec<f64> = (0..n)
            .map(|i| (measure(NoiseModel::Sfm, 2.0, d, i, 11).depth_m - d).abs())
            .filter(|e| *e < 0.015 * d)
            .collect();
        let m1: Vec<f64> = abs.iter().copied().filter(|e| *e < 0.0075 * d).collect();
        let rms = |v: &[f64]| (v.iter().map(|e| e * e).sum::<f64>() / v.len() as f64).sqrt();
        assert!(
            (rms(&m2) / rms(&m1) - 2.0).abs() < 0.15,
            "{} {}",
            rms(&m2),
            rms(&m1)
        );
        // Reported sigma: nominal inlier sigma with a log-normal spread, outliers too.
        let sig: Vec<f64> = (0..n)
            .map(|i| measure(NoiseModel::Sfm, 1.0, d, i, 11).sigma_m)
            .collect();
        let mut sorted = sig.clone();
        sorted.sort_by(f64::total_cmp);
        let med_sigma = sorted[n / 2];
        assert!(
            (med_sigma / sfm_sigma_m(d) - 1.0).abs() < 0.1,
            "{med_sigma}"
        );
        assert!(sig.iter().all(|s| *s > 0.0 && s.is_finite()));
    }
}
