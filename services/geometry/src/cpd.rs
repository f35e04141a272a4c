//! Non-rigid Coherent Point Drift (Myronenko and Song, "Point Set Registration: Coherent
//! Point Drift", TPAMI 2010, section 5 and Fig. 4), as the merge uses it to deform the
//! global mesh toward a new local mesh.
//!
//! The source points `Y` (M x 3) are the centroids of a Gaussian mixture that moves by a
//! coherent displacement field `v(z) = sum_m G(z, y_m) w_m`, `G(a, b) = exp(-|a-b|^2 /
//! (2 beta^2))`; the target points `X` (N x 3) are its observations. EM alternates the
//! posteriors `P` (E-step, with a uniform outlier component of weight `w`) and the
//! regularised least-squares solve `(diag(P1) G + lambda sigma^2 I) W = P X - diag(P1) Y`
//! (M-step, eq. 22) followed by the closed-form `sigma^2` update (eq. 23).
//!
//! The iteration, the initial `sigma^2` (`sum |x_n - y_m|^2 / (D M N)` unless given) and the
//! stopping rule (`|sigma^2 - sigma^2_prev| <= tolerance`, or `max_iterations`) are those
//! of `pycpd` 2.0.0's `DeformableRegistration`, so the two agree to rounding; the fixture
//! test (`tests/fixtures/cpd/`) checks that. The kernel is exact: the merge caps M (see
//! [`crate::merge::paper::PaperMergeConfig::cpd_source_points`]), and at M <= 128 the M x M
//! LU solve costs less than the E-step, so a low-rank or fast-Gauss-transform approximation
//! would not pay (see the issue-10 closing note for the measurement).

use crate::GeometryError;
use nalgebra::{DMatrix, Vector3};

/// Gaussian terms `exp(-r^2 / (2 s^2))` with `r^2 > CUTOFF s^2` are taken as zero (below
/// 1e-13; the registration still agrees with pycpd to 1e-6 m).
const CUTOFF: f64 = 60.0;

/// Parameters of non-rigid CPD. Lengths are metres (the units of the points).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CpdParams {
    /// Width of the Gaussian kernel of the displacement field (`beta`), metres: points
    /// closer than about `beta` move together.
    pub beta_m: f64,
    /// Regularisation weight (`lambda`, pycpd's `alpha`): larger is smoother and smaller
    /// motion.
    pub lambda: f64,
    /// Weight of the uniform outlier component, `0 <= w < 1`.
    pub w: f64,
    /// Stop when `sigma^2` changes by at most this much between iterations, m^2.
    pub tolerance_m2: f64,
    pub max_iterations: usize,
    /// Initial `sigma^2`, m^2; `None`: pycpd's data-derived value.
    pub sigma2_init_m2: Option<f64>,
}

impl Default for CpdParams {
    /// pycpd's defaults (beta 2, alpha 2, w 0, tolerance 0.001, 100 iterations).
    fn default() -> Self {
        Self {
            beta_m: 2.0,
            lambda: 2.0,
            w: 0.0,
            tolerance_m2: 1e-3,
            max_iterations: 100,
            sigma2_init_m2: None,
        }
    }
}

/// A solved registration: the moved source points and the field that moved them.
#[derive(Debug, Clone)]
pub struct CpdResult {
    /// `Y + G W`, the registered source points.
    pub moved: Vec<Vector3<f64>>,
    /// The source points (the kernel centres of the field).
    pub centres: Vec<Vector3<f64>>,
    /// Field coefficients `W` (M x 3).
    pub coefficients: Vec<Vector3<f64>>,
    pub beta_m: f64,
    pub sigma2_m2: f64,
    pub iterations: usize,
}

impl CpdResult {
    /// The displacement the field gives any point `z` (zero far from every centre).
    /// Kernel terms below `exp(-CUTOFF / 2)` (1e-13) are skipped.
    pub fn displacement(&self, z: &Vector3<f64>) -> Vector3<f64> {
        let b2 = self.beta_m * self.beta_m;
        let k = -0.5 / b2;
        let mut d = Vector3::zeros();
        for (c, w) in self.centres.iter().zip(&self.coefficients) {
            let r2 = (z - c).norm_squared();
            if r2 < CUTOFF * b2 {
                d += w * (k * r2).exp();
            }
        }
        d
    }
}

fn check_points(name: &'static str, p: &[Vector3<f64>]) -> Result<(), GeometryError> {
    if p.is_empty() {
        return Err(GeometryError::EmptyMesh(name));
    }
    if let Some(i) = p.iter().position(|q| !q.iter().all(|x| x.is_finite())) {
        return Err(GeometryError::Mismatch(
            "cpd",
            format!("{name}: point {i} is not finite"),
        ));
    }
    Ok(())
}

/// Registers `source` (Y) to `target` (X) with non-rigid CPD.
pub fn register(
    source: &[Vector3<f64>],
    target: &[Vector3<f64>],
    params: &CpdParams,
) -> Result<CpdResult, GeometryError> {
    check_points("cpd source", source)?;
    check_points("cpd target", target)?;
    let bad = |what: String| Err(GeometryError::Mismatch("cpd", what));
    if !(params.beta_m > 0.0 && params.lambda > 0.0) {
        return bad(format!(
            "beta {} and lambda {} must be positive",
            params.beta_m, params.lambda
        ));
    }
    if !(0.0..1.0).contains(&params.w) {
        return bad(format!("w {} must be in [0, 1)", params.w));
    }
    let (m, n, d) = (source.len(), target.len(), 3.0);
    let mut sigma2 = match params.sigma2_init_m2 {
        Some(s) if s > 0.0 => s,
        Some(s) => return bad(format!("initial sigma^2 {s} must be positive")),
        None => {
            let mut sum = 0.0;
            for y in source {
                for x in target {
                    sum += (x - y).norm_squared();
                }
            }
            sum / (d * m as f64 * n as f64)
        }
    };
    let kb = -0.5 / (params.beta_m * params.beta_m);
    let g = DMatrix::from_fn(m, m, |i, j| {
        (kb * (source[i] - source[j]).norm_squared()).exp()
    });
    let mut moved = source.to_vec();
    let mut coefficients = DMatrix::<f64>::zeros(m, 3);
    let x_sq: Vec<f64> = target.iter().map(|x| x.norm_squared()).collect();
    let mut p = DMatrix::<f64>::zeros(m, n);
    let mut iterations = 0;
    let mut diff = f64::INFINITY;
    while iterations < params.max_iterations && diff > params.tolerance_m2 {
        // E-step.
        let c = (2.0 * std::f64::consts::PI * sigma2).powf(d / 2.0) * params.w / (1.0 - params.w)
            * m as f64
            / n as f64;
        let k = -0.5 / sigma2;
        let cut = CUTOFF * sigma2;
        for j in 0..n {
            let mut den = 0.0;
            for i in 0..m {
                let r2 = (target[j] - moved[i]).norm_squared();
                let e = if r2 < cut { (k * r2).exp() } else { 0.0 };
                p[(i, j)] = e;
                den += e;
            }
            if den == 0.0 {
                den = f64::EPSILON;
            }
            den += c;
            for i in 0..m {
                p[(i, j)] /= den;
            }
        }
        let p1: Vec<f64> = (0..m).map(|i| p.row(i).sum()).collect();
        let pt1: Vec<f64> = (0..n).map(|j| p.column(j).sum()).collect();
        let np: f64 = p1.iter().sum();
        let px = DMatrix::from_fn(m, 3, |i, a| {
            (0..n).map(|j| p[(i, j)] * target[j][a]).sum::<f64>()
        });
        // M-step: (diag(P1) G + lambda sigma^2 I) W = P X - diag(P1) Y.
        let mut a = DMatrix::from_fn(m, m, |i, j| p1[i] * g[(i, j)]);
        for i in 0..m {
            a[(i, i)] += params.lambda * sigma2;
        }
        let b = DMatrix::from_fn(m, 3, |i, c| px[(i, c)] - p1[i] * source[i][c]);
        coefficients = match a.lu().solve(&b) {
            Some(w) => w,
            None => {
                return Err(GeometryError::Solver(
                    "cpd: the M-step system is singular".into(),
                ));
            }
        };
        let gw = &g * &coefficients;
        for i in 0..m {
            moved[i] = source[i] + Vector3::new(gw[(i, 0)], gw[(i, 1)], gw[(i, 2)]);
        }
        // sigma^2 update.
        let previous = sigma2;
        let x_p_x: f64 = pt1.iter().zip(&x_sq).map(|(a, b)| a * b).sum();
        let y_p_y: f64 = p1
            .iter()
            .zip(&moved)
            .map(|(a, y)| a * y.norm_squared())
            .sum();
        let tr_pxy: f64 = (0..m)
            .map(|i| (0..3).map(|c| moved[i][c] * px[(i, c)]).sum::<f64>())
            .sum();
        sigma2 = (x_p_x - 2.0 * tr_pxy + y_p_y) / (np * d);
        if !(sigma2 > 0.0) {
            sigma2 = params.tolerance_m2 / 10.0;
        }
        diff = (sigma2 - previous).abs();
        iterations += 1;
    }
    if moved.iter().any(|q| !q.iter().all(|x| x.is_finite())) {
        return Err(GeometryError::Solver("cpd: the field is not finite".into()));
    }
    Ok(CpdResult {
        moved,
        centres: source.to_vec(),
        coefficients: (0..m)
            .map(|i| {
                Vector3::new(
                    coefficients[(i, 0)],
                    coefficients[(i, 1)],
                    coefficients[(i, 2)],
                )
            })
            .collect(),
        beta_m: params.beta_m,
        sigma2_m2: sigma2,
        iterations,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A target that is the source shifted by a constant: CPD must recover the shift, and
    /// the field must reproduce the moved points at the centres.
    #[test]
    fn recovers_a_smooth_shift() {
        let source: Vec<Vector3<f64>> = (0..49)
            .map(|i| Vector3::new((i % 7) as f64, (i / 7) as f64, 0.1 * ((i % 5) as f64)))
            .collect();
        let shift = Vector3::new(0.0, 0.0, 0.3);
        let target: Vec<Vector3<f64>> = source.iter().map(|p| p + shift).collect();
        let params = CpdParams {
            beta_m: 2.0,
            lambda: 0.5,
            ..CpdParams::default()
        };
        let r = register(&source, &target, &params).expect("cpd");
        let worst = r
            .moved
            .iter()
            .zip(&target)
            .map(|(a, b)| (a - b).norm())
            .fold(0.0, f64::max);
        assert!(worst < 0.05, "worst residual {worst} m");
        for (c, m) in r.centres.iter().zip(&r.moved) {
            assert!(((c + r.displacement(c)) - m).norm() < 1e-9);
        }
        assert!(r.displacement(&Vector3::new(1e3, 0.0, 0.0)).norm() < 1e-12);
    }

    /// The same registrations run by pycpd 2.0.0 (`tests/fixtures/cpd/make_fixture.py`).
    #[test]
    fn agrees_with_pycpd() {
        let fixture: serde_json::Value =
            serde_json::from_str(include_str!("../../../tests/fixtures/cpd/cpd_pycpd.json"))
                .expect("fixture json");
        let points = |v: &serde_json::Value| -> Vec<Vector3<f64>> {
            v.as_array()
                .expect("array")
                .iter()
                .map(|p| {
                    let p: Vec<f64> = serde_json::from_value(p.clone()).expect("xyz");
                    Vector3::new(p[0], p[1], p[2])
                })
                .collect()
        };
        let cases = fixture["cases"].as_array().expect("cases");
        assert_eq!(cases.len(), 2);
        for case in cases {
            let params: CpdParams = serde_json::from_value(case["params"].clone()).expect("params");
            let (source, target) = (points(&case["source"]), points(&case["target"]));
            let expect = points(&case["moved"]);
            let r = register(&source, &target, &params).expect("cpd");
            assert_eq!(r.iterations as u64, case["iterations"].as_u64().expect("n"));
            let sigma2 = case["sigma2_m2"].as_f64().expect("sigma2");
            assert!(
                (r.sigma2_m2 - sigma2).abs() <= 1e-6 * sigma2.max(1e-3),
                "{} vs {sigma2}",
                r.sigma2_m2
            );
            let worst = r
                .moved
                .iter()
                .zip(&expect)
                .map(|(a, b)| (a - b).norm())
                .fold(0.0, f64::max);
            assert!(worst < 1e-6, "largest difference to pycpd {worst} m");
            // The registration did something: the moved source is much nearer the target.
            let before = source
                .iter()
                .zip(&expect)
                .map(|(a, b)| (a - b).norm())
                .fold(0.0, f64::max);
            assert!(before > 0.3, "{before}");
        }
    }

    #[test]
    fn bad_parameters_and_points_are_errors() {
        let p = vec![Vector3::new(0.0, 0.0, 0.0)];
        let nan = vec![Vector3::new(f64::NAN, 0.0, 0.0)];
        assert!(register(&[], &p, &CpdParams::default()).is_err());
        assert!(register(&p, &nan, &CpdParams::default()).is_err());
        let w1 = CpdParams {
            w: 1.0,
            ..CpdParams::default()
        };
        assert!(register(&p, &p, &w1).is_err());
    }
}
