//! Per-pixel class logits of a 2D segmentation and what is made of them: per-vertex class
//! scores (the paper's semantic initialization, section V-C: the 2D segmentation sampled
//! at the vertices' projections), label images, and pixel-count intersection over union.

use crate::{Image, Intrinsics, TriMesh, classes};

/// Class logits on a regular grid over the whole image (`side` x `side` cells, class-major:
/// `data[c * side * side + row * side + col]`). Cell `(row, col)` is centred at the
/// normalized image coordinate `((col + 0.5) / side, (row + 0.5) / side)`, as a
/// PyTorch `interpolate(..., align_corners=False)` upsampling assumes.
#[derive(Debug, Clone, PartialEq)]
pub struct ClassLogits {
    pub side: usize,
    pub data: Vec<f32>,
}

impl ClassLogits {
    /// Checks the size: `classes::COUNT * side * side` finite values.
    pub fn new(side: usize, data: Vec<f32>) -> Result<Self, crate::GeometryError> {
        if side == 0 || data.len() != classes::COUNT * side * side {
            return Err(crate::GeometryError::Mismatch(
                "class logits",
                format!(
                    "{} values for a {side} x {side} grid of {} classes",
                    data.len(),
                    classes::COUNT
                ),
            ));
        }
        if data.iter().any(|v| !v.is_finite()) {
            return Err(crate::GeometryError::Mismatch(
                "class logits",
                "non-finite values".into(),
            ));
        }
        Ok(Self { side, data })
    }

    /// Bilinear logits at a normalized image coordinate (`x` = u / width, `y` = v /
    /// height); outside the grid's cell centres the edge value is kept.
    pub fn logits_at(&self, x: f64, y: f64) -> [f32; classes::COUNT] {
        let s = self.side;
        let coord = |t: f64| -> (usize, usize, f32) {
            let f = (t * s as f64 - 0.5).clamp(0.0, (s - 1) as f64);
            let i0 = f.floor() as usize;
            let i1 = (i0 + 1).min(s - 1);
            (i0, i1, (f - i0 as f64) as f32)
        };
        let (c0, c1, fx) = coord(if x.is_finite() { x } else { 0.5 });
        let (r0, r1, fy) = coord(if y.is_finite() { y } else { 0.5 });
        let plane = s * s;
        std::array::from_fn(|c| {
            let at = |r: usize, col: usize| self.data[c * plane + r * s + col];
            let top = at(r0, c0) * (1.0 - fx) + at(r0, c1) * fx;
            let bottom = at(r1, c0) * (1.0 - fx) + at(r1, c1) * fx;
            top * (1.0 - fy) + bottom * fy
        })
    }

    /// Class probabilities (softmax of [`ClassLogits::logits_at`]).
    pub fn probabilities_at(&self, x: f64, y: f64) -> [f32; classes::COUNT] {
        softmax(self.logits_at(x, y))
    }

    /// Per-vertex class probabilities of a camera-frame mesh: the segmentation at each
    /// vertex's projection (a vertex that does not project gets equal scores).
    pub fn vertex_scores(&self, k: &Intrinsics, mesh: &TriMesh) -> Vec<[f32; classes::COUNT]> {
        mesh.vertices
            .iter()
            .map(|v| match k.project(v) {
                Some((u, vv)) => self.probabilities_at(u / k.width as f64, vv / k.height as f64),
                None => [1.0 / classes::COUNT as f32; classes::COUNT],
            })
            .collect()
    }

    /// The label image of the segmentation itself (argmax at every pixel centre).
    pub fn label_image(&self, width: u32, height: u32) -> Image<u8> {
        let mut data = Vec::with_capacity(width as usize * height as usize);
        for r in 0..height {
            for c in 0..width {
                let l = self.logits_at(
                    (c as f64 + 0.5) / width as f64,
                    (r as f64 + 0.5) / height as f64,
                );
                data.push(argmax(&l));
            }
        }
        Image {
            width,
            height,
            channels: 1,
            data,
        }
    }
}

/// The class whose display colour ([`classes::COLORS`]) is nearest to `rgb` (squared
/// distance), e.g. to read a label texture back.
pub fn nearest_class(rgb: [u8; 3]) -> u8 {
    let d = |c: &[u8; 3]| -> i32 { (0..3).map(|i| (rgb[i] as i32 - c[i] as i32).pow(2)).sum() };
    let mut best = 0;
    for (i, c) in classes::COLORS.iter().enumerate() {
        if d(c) < d(&classes::COLORS[best]) {
            best = i;
        }
    }
    best as u8
}

/// One-hot scores of a class id.
pub fn one_hot(class: u8) -> [f32; classes::COUNT] {
    std::array::from_fn(|c| if c == class as usize { 1.0 } else { 0.0 })
}

/// Surface area per class of a map's parts, m² (index = class id): each face counts for the
/// class of the mean of its vertices' scores. `None` unless every part has class scores.
pub fn class_areas_m2(
    parts: &[std::sync::Arc<crate::merge::MapPart>],
) -> Option<[f64; classes::COUNT]> {
    if !crate::gltf::parts_have_classes(parts) {
        return None;
    }
    let mut area = [0.0f64; classes::COUNT];
    for p in parts {
        let scores = p.class_scores.as_ref()?;
        for f in p.faces.iter() {
            let [a, b, c] = f.map(|i| {
                let q = p.positions_m[i as usize];
                nalgebra::Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64)
            });
            let a2 = 0.5 * (b - a).cross(&(c - a)).norm();
            let mean: [f32; classes::COUNT] = std::array::from_fn(|k| {
                f.iter().map(|&i| scores[i as usize][k]).sum::<f32>() / 3.0
            });
            if a2.is_finite() {
                area[argmax(&mean) as usize] += a2;
            }
        }
    }
    Some(area)
}

/// Softmax of one score vector.
pub fn softmax(l: [f32; classes::COUNT]) -> [f32; classes::COUNT] {
    let m = l.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let e = l.map(|v| (v - m).exp());
    let sum: f32 = e.iter().sum();
    e.map(|v| v / sum)
}

/// Index of the largest score (the first on ties).
pub fn argmax(s: &[f32; classes::COUNT]) -> u8 {
    let mut best = 0;
    for c in 1..classes::COUNT {
        if s[c] > s[best] {
            best = c;
        }
    }
    best as u8
}

/// Pixel counts for intersection over union, summed over any number of label images
/// (dataset IoU: counts are added before dividing). Ground-truth unknown pixels are
/// not counted.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct IouCounts {
    pub intersection: [u64; classes::COUNT],
    pub union: [u64; classes::COUNT],
    /// Ground-truth pixels of each class.
    pub truth: [u64; classes::COUNT],
}

impl IouCounts {
    /// Adds one predicted / ground-truth label pair (same size).
    pub fn add(&mut self, pred: &Image<u8>, gt: &Image<u8>) -> Result<(), crate::GeometryError> {
        if pred.data.len() != gt.data.len() {
            return Err(crate::GeometryError::Mismatch(
                "label",
                format!(
                    "prediction {}x{}, ground truth {}x{}",
                    pred.width, pred.height, gt.width, gt.height
                ),
            ));
        }
        for (&p, &g) in pred.data.iter().zip(&gt.data) {
            let g = g as usize;
            if g == classes::UNKNOWN as usize || g >= classes::COUNT {
                continue;
            }
            let p = (p as usize).min(classes::COUNT - 1);
            self.truth[g] += 1;
            self.union[g] += 1;
            if p == g {
                self.intersection[g] += 1;
            } else {
                self.union[p] += 1;
            }
        }
        Ok(())
    }

    /// IoU of every class with ground-truth pixels (`None` for the others and for unknown).
    pub fn iou(&self) -> [Option<f64>; classes::COUNT] {
        std::array::from_fn(|c| {
            (c != classes::UNKNOWN as usize && self.truth[c] > 0)
                .then(|| self.intersection[c] as f64 / self.union[c] as f64)
        })
    }

    /// Mean IoU over the classes with ground-truth pixels.
    pub fn miou(&self) -> Option<f64> {
        let v: Vec<f64> = self.iou().into_iter().flatten().collect();
        (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn logits_with(side: usize, f: impl Fn(usize, usize, usize) -> f32) -> ClassLogits {
        let mut data = vec![0.0; classes::COUNT * side * side];
        for c in 0..classes::COUNT {
            for r in 0..side {
                for col in 0..side {
                    data[c * side * side + r * side + col] = f(c, r, col);
                }
            }
        }
        ClassLogits::new(side, data).expect("logits")
    }

    /// At cell centres the value is the cell's; halfway between two centres it is their
    /// mean; beyond the outer centres it is the edge value (PyTorch's `align_corners=False`
    /// bilinear upsampling with border clamping).
    #[test]
    fn bilinear_sampling_follows_cell_centres() {
        let l = logits_with(4, |c, r, col| (c * 100 + r * 10 + col) as f32);
        let at = |x: f64, y: f64| l.logits_at(x, y);
        assert_eq!(at(0.125, 0.125)[1], 100.0);
        assert_eq!(at(0.375, 0.125)[1], 101.0);
        assert!((at(0.25, 0.125)[1] - 100.5).abs() < 1e-5);
        assert!((at(0.25, 0.25)[2] - 205.5).abs() < 1e-4);
        assert_eq!(at(0.0, 0.0)[3], 300.0);
        assert_eq!(at(1.0, 1.0)[3], 333.0);
    }

    #[test]
    fn probabilities_sum_to_one_and_follow_the_largest_logit() {
        let l = logits_with(2, |c, _, _| if c == 3 { 4.0 } else { c as f32 * 0.1 });
        let p = l.probabilities_at(0.5, 0.5);
        assert!((p.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert_eq!(argmax(&p), classes::BUILDING);
        let img = l.label_image(8, 8);
        assert!(img.data.iter().all(|&v| v == classes::BUILDING));
    }

    #[test]
    fn class_colours_read_back_to_their_classes() {
        for (i, c) in classes::COLORS.iter().enumerate() {
            assert_eq!(nearest_class(*c) as usize, i);
            let off = c.map(|v| v.saturating_sub(12));
            assert_eq!(nearest_class(off) as usize, i);
        }
        assert_eq!(argmax(&one_hot(classes::ROAD)), classes::ROAD);
    }

    /// Two unit right triangles (0.5 m² each) of a ground and a building vertex pair:
    /// each face goes to the class its mean score favours.
    #[test]
    fn class_areas_split_faces_by_their_mean_scores() {
        use crate::merge::MapPart;
        let part = MapPart {
            positions_m: vec![
                [0.0, 0.0, 0.0],
                [1.0, 0.0, 0.0],
                [0.0, 1.0, 0.0],
                [1.0, 1.0, 0.0],
            ],
            faces: std::sync::Arc::new(vec![[0, 1, 2], [1, 3, 2]]),
            colors: None,
            class_scores: Some(vec![
                one_hot(classes::GROUND),
                one_hot(classes::GROUND),
                one_hot(classes::BUILDING),
                one_hot(classes::BUILDING),
            ]),
        };
        let mut without = part.clone();
        without.class_scores = None;
        let a = class_areas_m2(&[std::sync::Arc::new(part.clone())]).expect("scores");
        assert!((a[classes::GROUND as usize] - 0.5).abs() < 1e-12);
        assert!((a[classes::BUILDING as usize] - 0.5).abs() < 1e-12);
        assert_eq!(a.iter().sum::<f64>(), 1.0);
        let mixed = [std::sync::Arc::new(part), std::sync::Arc::new(without)];
        assert!(class_areas_m2(&mixed).is_none());
    }

    #[test]
    fn rejects_a_wrong_size_or_non_finite_logits() {
        assert!(ClassLogits::new(4, vec![0.0; 10]).is_err());
        let mut d = vec![0.0; classes::COUNT * 4];
        d[3] = f32::NAN;
        assert!(ClassLogits::new(2, d).is_err());
    }

    /// Counts summed over images, ground-truth unknown ignored, classes absent from the
    /// ground truth reported as `None` (their false positives still lower the others).
    #[test]
    fn iou_counts_add_up_over_images() {
        let img = |d: Vec<u8>| Image {
            width: d.len() as u32,
            height: 1,
            channels: 1,
            data: d,
        };
        let mut counts = IouCounts::default();
        // ground truth: ground ground veg unknown; prediction: ground veg veg building
        counts
            .add(&img(vec![1, 2, 2, 3]), &img(vec![1, 1, 2, 0]))
            .expect("same size");
        counts
            .add(&img(vec![1, 1]), &img(vec![1, 1]))
            .expect("same size");
        let iou = counts.iou();
        // ground: intersection 3, union 4 (one ground pixel predicted veg)
        assert_eq!(iou[1], Some(0.75));
        // vegetation: intersection 1, union 2
        assert_eq!(iou[2], Some(0.5));
        assert_eq!(iou[3], None);
        assert_eq!(counts.miou(), Some(0.625));
        assert!(counts.add(&img(vec![1]), &img(vec![1, 1])).is_err());
    }
}
