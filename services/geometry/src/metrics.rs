//! Evaluation metrics (REFERENCE.md, Metrics; NeuralRecon definitions).
//!
//! 2D, over pixels where both the rendered and the ground-truth depth are valid:
//! Abs Diff (the paper's l2, mean |p - g|), RMSE, Abs Rel (mean |p - g| / g), Sq Rel
//! (mean (p - g)^2 / g). 3D, between area-weighted surface samples of the mesh (P) and of
//! a pseudo ground-truth mesh triangulated densely from the depth image (Q):
//! Chamfer l3 = 1/2 d(P, Q) + 1/2 d(Q, P) with squared distances (paper eq. 3-4),
//! Accuracy = mean dist P -> Q, Completeness = mean dist Q -> P, Precision / Recall = the
//! fraction of P / Q within the threshold of the other set, F-score their harmonic mean.

use crate::raster::{Raster, rasterize};
use crate::{DepthImage, GeometryError, Intrinsics, TriMesh};
use kiddo::SquaredEuclidean;
use kiddo::immutable::float::kdtree::ImmutableKdTree;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

/// Number of surface samples per side for Chamfer and F-score (the paper's 10,000).
pub const DEFAULT_SAMPLES: usize = 10_000;
/// Distance threshold for precision / recall, metres (the paper's 0.5 m).
pub const DEFAULT_THRESHOLD_M: f64 = 0.5;

/// Depth-image metrics over pixels valid in both images.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct DepthMetrics {
    pub l1_m: f64,
    pub rmse_m: f64,
    pub abs_rel: f64,
    pub sq_rel: f64,
    /// Pixels valid in both images.
    pub valid_pixels: usize,
    /// Fraction of valid ground-truth pixels that the prediction covers.
    pub coverage: f64,
}

/// Compares a predicted depth image with the ground truth.
pub fn depth_metrics(pred: &DepthImage, gt: &DepthImage) -> Result<DepthMetrics, GeometryError> {
    if pred.width != gt.width || pred.height != gt.height {
        return Err(GeometryError::Mismatch(
            "depth",
            format!(
                "{}x{} vs {}x{}",
                pred.width, pred.height, gt.width, gt.height
            ),
        ));
    }
    let (mut n, mut gt_valid) = (0usize, 0usize);
    let (mut l1, mut l2, mut rel, mut sqrel) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    for (&p, &g) in pred.data.iter().zip(&gt.data) {
        if !(g > 0.0 && g.is_finite()) {
            continue;
        }
        gt_valid += 1;
        if !(p > 0.0 && p.is_finite()) {
            continue;
        }
        let (p, g) = (p as f64, g as f64);
        let e = p - g;
        n += 1;
        l1 += e.abs();
        l2 += e * e;
        rel += e.abs() / g;
        sqrel += e * e / g;
    }
    if n == 0 {
        return Err(GeometryError::EmptyMesh(
            "no pixel is valid in both depth images",
        ));
    }
    let nf = n as f64;
    Ok(DepthMetrics {
        l1_m: l1 / nf,
        rmse_m: (l2 / nf).sqrt(),
        abs_rel: rel / nf,
        sq_rel: sqrel / nf,
        valid_pixels: n,
        coverage: nf / gt_valid as f64,
    })
}

/// Point-set metrics.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct PointMetrics {
    /// Chamfer l3, squared metres.
    pub chamfer_m2: f64,
    pub accuracy_m: f64,
    pub completeness_m: f64,
    pub precision: f64,
    pub recall: f64,
    pub fscore: f64,
}

/// A static 3-D nearest-neighbour index.
#[derive(Debug)]
pub struct PointIndex {
    tree: ImmutableKdTree<f64, u64, 3, 32>,
}

impl PointIndex {
    pub fn new(points: &[[f64; 3]]) -> Self {
        Self {
            tree: ImmutableKdTree::new_from_slice(points),
        }
    }

    /// Squared distance to the nearest indexed point.
    pub fn nearest_squared(&self, q: &[f64; 3]) -> f64 {
        self.tree.nearest_one::<SquaredEuclidean>(q).distance
    }
}

/// Squared nearest-neighbour distances from each of `from` to `to`.
pub fn nearest_squared_distances(from: &[[f64; 3]], to: &PointIndex) -> Vec<f64> {
    from.iter().map(|p| to.nearest_squared(p)).collect()
}

/// Chamfer, accuracy, completeness, precision, recall and F-score between the predicted
/// samples `p` and the ground-truth samples `q`.
pub fn point_metrics(
    p: &[[f64; 3]],
    q: &[[f64; 3]],
    threshold_m: f64,
) -> Result<PointMetrics, GeometryError> {
    if p.is_empty() || q.is_empty() {
        return Err(GeometryError::EmptyMesh("point set is empty"));
    }
    let dpq = nearest_squared_distances(p, &PointIndex::new(q));
    let dqp = nearest_squared_distances(q, &PointIndex::new(p));
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let mean_sqrt = |v: &[f64]| v.iter().map(|d| d.sqrt()).sum::<f64>() / v.len() as f64;
    let t2 = threshold_m * threshold_m;
    let within = |v: &[f64]| v.iter().filter(|d| **d < t2).count() as f64 / v.len() as f64;
    let precision = within(&dpq);
    let recall = within(&dqp);
    let fscore = if precision + recall > 0.0 {
        2.0 * precision * recall / (precision + recall)
    } else {
        0.0
    };
    Ok(PointMetrics {
        chamfer_m2: 0.5 * mean(&dpq) + 0.5 * mean(&dqp),
        accuracy_m: mean_sqrt(&dpq),
        completeness_m: mean_sqrt(&dqp),
        precision,
        recall,
        fscore,
    })
}

/// The pseudo ground-truth mesh of a depth image: every `stride`-th valid pixel centre
/// back-projected, neighbouring samples joined by two triangles per 2x2 block whose corners
/// are all valid (the paper's "elevated mesh" M_D).
pub fn pseudo_gt_mesh(k: &Intrinsics, depth: &DepthImage, stride: usize) -> TriMesh {
    let stride = stride.max(1);
    let w = depth.width as usize;
    let h = depth.height as usize;
    let cols: Vec<usize> = (0..w).step_by(stride).collect();
    let rows: Vec<usize> = (0..h).step_by(stride).collect();
    let mut index = vec![u32::MAX; rows.len() * cols.len()];
    let mut vertices = Vec::new();
    for (ri, &r) in rows.iter().enumerate() {
        for (ci, &c) in cols.iter().enumerate() {
            let d = depth.data[r * w + c];
            if d > 0.0 && d.is_finite() {
                index[ri * cols.len() + ci] = vertices.len() as u32;
                vertices.push(k.unproject(c as f64 + 0.5, r as f64 + 0.5, d as f64));
            }
        }
    }
    let mut faces = Vec::new();
    let nc = cols.len();
    for ri in 0..rows.len().saturating_sub(1) {
        for ci in 0..nc.saturating_sub(1) {
            let a = index[ri * nc + ci];
            let b = index[ri * nc + ci + 1];
            let c = index[(ri + 1) * nc + ci];
            let d = index[(ri + 1) * nc + ci + 1];
            let ok = |x: u32| x != u32::MAX;
            if ok(a) && ok(b) && ok(d) {
                faces.push([a, b, d]);
            }
            if ok(a) && ok(d) && ok(c) {
                faces.push([a, d, c]);
            }
        }
    }
    TriMesh::new(vertices, faces)
}

/// Settings of [`evaluate_mesh`].
#[derive(Debug, Clone, Copy)]
pub struct EvalSettings {
    pub samples: usize,
    pub threshold_m: f64,
    /// Pixel stride of the pseudo ground-truth mesh.
    pub gt_stride: usize,
    /// Seed for the surface samples (same seed, same numbers).
    pub seed: u64,
}

impl Default for EvalSettings {
    fn default() -> Self {
        Self {
            samples: DEFAULT_SAMPLES,
            threshold_m: DEFAULT_THRESHOLD_M,
            gt_stride: 1,
            seed: 0,
        }
    }
}

/// Every metric of one mesh against one ground-truth depth image.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct FrameMetrics {
    pub l1_m: f64,
    pub rmse_m: f64,
    pub abs_rel: f64,
    pub sq_rel: f64,
    pub chamfer_m2: f64,
    pub accuracy_m: f64,
    pub completeness_m: f64,
    pub precision: f64,
    pub recall: f64,
    pub fscore: f64,
    pub coverage: f64,
}

impl FrameMetrics {
    pub fn combine(d: &DepthMetrics, p: &PointMetrics) -> Self {
        Self {
            l1_m: d.l1_m,
            rmse_m: d.rmse_m,
            abs_rel: d.abs_rel,
            sq_rel: d.sq_rel,
            chamfer_m2: p.chamfer_m2,
            accuracy_m: p.accuracy_m,
            completeness_m: p.completeness_m,
            precision: p.precision,
            recall: p.recall,
            fscore: p.fscore,
            coverage: d.coverage,
        }
    }

    /// Field-wise mean.
    pub fn mean(all: &[FrameMetrics]) -> FrameMetrics {
        let n = all.len().max(1) as f64;
        let mut m = FrameMetrics::default();
        for f in all {
            m.l1_m += f.l1_m / n;
            m.rmse_m += f.rmse_m / n;
            m.abs_rel += f.abs_rel / n;
            m.sq_rel += f.sq_rel / n;
            m.chamfer_m2 += f.chamfer_m2 / n;
            m.accuracy_m += f.accuracy_m / n;
            m.completeness_m += f.completeness_m / n;
            m.precision += f.precision / n;
            m.recall += f.recall / n;
            m.fscore += f.fscore / n;
            m.coverage += f.coverage / n;
        }
        m
    }
}

/// Samples of the ground truth, computed once per frame and shared by all methods.
#[derive(Debug, Clone)]
pub struct GroundTruthSamples {
    pub points: Vec<[f64; 3]>,
}

impl GroundTruthSamples {
    pub fn new(
        k: &Intrinsics,
        gt: &DepthImage,
        settings: &EvalSettings,
    ) -> Result<Self, GeometryError> {
        let mesh = pseudo_gt_mesh(k, gt, settings.gt_stride);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(settings.seed ^ 0x9e37_79b9_7f4a_7c15);
        Ok(Self {
            points: mesh.sample_surface(settings.samples, &mut rng)?,
        })
    }
}

/// Renders `mesh` (camera frame) and computes every metric against `gt`.
/// Returns the metrics and the raster (for figures and label images).
pub fn evaluate_mesh(
    k: &Intrinsics,
    mesh: &TriMesh,
    gt: &DepthImage,
    gt_samples: &GroundTruthSamples,
    settings: &EvalSettings,
) -> Result<(FrameMetrics, Raster), GeometryError> {
    let raster = rasterize(k, mesh);
    let d = depth_metrics(&raster.depth_image(), gt)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(settings.seed);
    let samples = mesh.sample_surface(settings.samples, &mut rng)?;
    let p = point_metrics(&samples, &gt_samples.points, settings.threshold_m)?;
    Ok((FrameMetrics::combine(&d, &p), raster))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Image;
    use nalgebra::Vector3;

    #[test]
    fn depth_metrics_by_formula() {
        let gt = Image::from_vec(2, 2, 1, vec![10.0, 20.0, 0.0, 40.0]).expect("img");
        let pred = Image::from_vec(2, 2, 1, vec![12.0, 18.0, 5.0, 0.0]).expect("img");
        let m = depth_metrics(&pred, &gt).expect("metrics");
        assert_eq!(m.valid_pixels, 2);
        assert!((m.l1_m - 2.0).abs() < 1e-12);
        assert!((m.rmse_m - 2.0).abs() < 1e-12);
        assert!((m.abs_rel - 0.5 * (0.2 + 0.1)).abs() < 1e-12);
        assert!((m.sq_rel - 0.5 * (0.4 + 0.2)).abs() < 1e-12);
        assert!((m.coverage - 2.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn point_metrics_on_analytic_sets() {
        // Q: unit-spaced 10x10 lattice at z = 0; P: the same lattice shifted by 0.3 in z
        // plus one far outlier at distance 2 above the lattice point (0, 0).
        let mut q = Vec::new();
        for i in 0..10 {
            for j in 0..10 {
                q.push([i as f64, j as f64, 0.0]);
            }
        }
        let mut p: Vec<[f64; 3]> = q.iter().map(|x| [x[0], x[1], 0.3]).collect();
        p.push([0.0, 0.0, 2.0]);
        let m = point_metrics(&p, &q, 0.5).expect("metrics");
        let d_pq = (100.0 * 0.09 + 4.0) / 101.0;
        let d_qp = 0.09;
        assert!((m.chamfer_m2 - 0.5 * (d_pq + d_qp)).abs() < 1e-12);
        assert!((m.accuracy_m - (100.0 * 0.3 + 2.0) / 101.0).abs() < 1e-12);
        assert!((m.completeness_m - 0.3).abs() < 1e-12);
        assert!((m.precision - 100.0 / 101.0).abs() < 1e-12);
        assert!((m.recall - 1.0).abs() < 1e-12);
        let f = 2.0 * m.precision / (m.precision + 1.0);
        assert!((m.fscore - f).abs() < 1e-12);
    }

    #[test]
    fn kd_tree_matches_brute_force() {
        use rand::Rng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let pts: Vec<[f64; 3]> = (0..2000)
            .map(|_| [rng.random(), rng.random(), rng.random::<f64>() * 0.1])
            .collect();
        let idx = PointIndex::new(&pts);
        for _ in 0..200 {
            let q: [f64; 3] = [rng.random(), rng.random(), rng.random()];
            let brute = pts
                .iter()
                .map(|p| (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2))
                .fold(f64::INFINITY, f64::min);
            assert!((idx.nearest_squared(&q) - brute).abs() < 1e-15);
        }
    }

    #[test]
    fn mesh_of_its_own_depth_scores_perfectly() {
        let k = Intrinsics::square(64, 64.0);
        let plane = |u: f64, v: f64| k.unproject(u, v, 30.0 + 0.05 * u);
        let corners: Vec<Vector3<f64>> = vec![
            plane(0.0, 0.0),
            plane(64.0, 0.0),
            plane(0.0, 64.0),
            plane(64.0, 64.0),
        ];
        // The mesh spans exactly the image, so its own rendered depth is a perfect target.
        let mesh = TriMesh::new(corners, vec![[0, 1, 3], [0, 3, 2]]);
        let gt = crate::raster::rasterize(&k, &mesh).depth_image();
        let s = EvalSettings::default();
        let gts = GroundTruthSamples::new(&k, &gt, &s).expect("gt");
        let (m, _) = evaluate_mesh(&k, &mesh, &gt, &gts, &s).expect("eval");
        assert!(m.l1_m < 1e-5 && m.coverage == 1.0);
        assert!(m.precision > 0.99 && m.recall > 0.99);
    }
}
