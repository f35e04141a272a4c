//! Drone flight planning: a lawnmower (serpentine) sweep over an area.

use nalgebra::{Matrix3, Vector3};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use terrainmesh_geometry::{Intrinsics, Pose};

/// A lawnmower flight over a rectangle of a local ENU frame (x east, y north, z up).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FlightPlan {
    /// Altitude above the reference ground height, metres.
    pub altitude_m: f64,
    /// Overlap of neighbouring lanes' footprints, 0..1.
    pub side_overlap: f64,
    /// Direction of the lanes, degrees counter-clockwise from east.
    pub heading_deg: f64,
    /// Camera tilt from nadir towards the direction of travel, degrees (0 = nadir).
    pub pitch_deg: f64,
    /// Number of keyframes (spread evenly along the whole path).
    pub frames: usize,
    /// Random pose perturbation: position (m), altitude fraction and attitude (deg).
    pub jitter_m: f64,
    pub jitter_altitude: f64,
    pub jitter_deg: f64,
    pub seed: u64,
    /// Keyframes are only placed where at least this fraction of the nadir footprint has
    /// surface data (real LiDAR tiles are rarely rectangles).
    #[serde(default = "default_min_coverage")]
    pub min_coverage: f64,
    /// The part of the surface's extent the camera centres stay in, as fractions
    /// `[x0, y0, x1, y1]` of its width and height (default: all of it). Used to fly
    /// disjoint training and test areas over one tile.
    #[serde(default = "default_region")]
    pub region: [f64; 4],
    /// Instead of lanes: independent random poses (training data that spans altitudes,
    /// tilts and headings within one sequence).
    #[serde(default)]
    pub random: Option<PoseRanges>,
}

/// Ranges of [`random_poses`]: altitude log-uniform in `altitude_m`, tilt from nadir
/// uniform in `pitch_deg`, heading uniform over the circle, roll within the plan's
/// `jitter_deg`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseRanges {
    pub altitude_m: [f64; 2],
    pub pitch_deg: [f64; 2],
}

/// `plan.frames` independent random poses over `area` (module docs of [`PoseRanges`]);
/// a pose is kept when the footprint around the point it looks at has at least
/// `plan.min_coverage` data (up to 200 tries per pose, then the best try).
pub fn random_poses(
    plan: &FlightPlan,
    ranges: &PoseRanges,
    k: &Intrinsics,
    area: (f64, f64, f64, f64),
    ground_z_m: f64,
    coverage: &dyn Fn(f64, f64, f64) -> f64,
) -> Vec<Pose> {
    let (xmin, ymin, xmax, ymax) = area;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(plan.seed ^ 0x005e_ed0f_1a9e);
    let [a0, a1] = ranges.altitude_m;
    let [p0, p1] = ranges.pitch_deg;
    let (la0, la1) = (a0.max(1.0).ln(), a1.max(a0.max(1.0)).ln());
    let mut poses = Vec::with_capacity(plan.frames);
    for _ in 0..plan.frames {
        let mut best: Option<(f64, Pose)> = None;
        for _ in 0..200 {
            let alt = if la1 > la0 {
                rng.random_range(la0..=la1).exp()
            } else {
                la0.exp()
            };
            let pitch = if p1 > p0 {
                rng.random_range(p0..=p1)
            } else {
                p0
            }
            .to_radians();
            let psi = rng.random_range(0.0..std::f64::consts::TAU);
            let heading = Vector3::new(psi.cos(), psi.sin(), 0.0);
            let x = rng.random_range(xmin..=xmax.max(xmin + 1e-9));
            let y = rng.random_range(ymin..=ymax.max(ymin + 1e-9));
            let look = Vector3::new(x, y, 0.0) + heading * alt * pitch.tan();
            let footprint = alt * k.width as f64 / k.fx;
            let cov = coverage(look.x, look.y, footprint);
            let mut rot = camera_rotation(heading, pitch);
            let roll = rng.random_range(-1.0..=1.0) * plan.jitter_deg.to_radians();
            rot *= nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), roll).into_inner();
            let pose = Pose::from_axes(Vector3::new(x, y, ground_z_m + alt), rot);
            if best.as_ref().is_none_or(|(c, _)| cov > *c) {
                best = Some((cov, pose));
            }
            if cov >= plan.min_coverage {
                break;
            }
        }
        if let Some((_, pose)) = best {
            poses.push(pose);
        }
    }
    poses
}

fn default_region() -> [f64; 4] {
    [0.0, 0.0, 1.0, 1.0]
}

impl FlightPlan {
    /// The rectangle `region` selects of `extent = (xmin, ymin, xmax, ymax)`.
    pub fn region_of(&self, extent: (f64, f64, f64, f64)) -> (f64, f64, f64, f64) {
        let (x0, y0, x1, y1) = extent;
        let [a, b, c, d] = self.region;
        let (w, h) = (x1 - x0, y1 - y0);
        (x0 + a * w, y0 + b * h, x0 + c * w, y0 + d * h)
    }
}

fn default_min_coverage() -> f64 {
    0.95
}

impl Default for FlightPlan {
    fn default() -> Self {
        Self {
            altitude_m: 100.0,
            side_overlap: 0.6,
            heading_deg: 0.0,
            pitch_deg: 0.0,
            frames: 100,
            jitter_m: 2.0,
            jitter_altitude: 0.05,
            jitter_deg: 2.0,
            seed: 0,
            min_coverage: default_min_coverage(),
            region: default_region(),
            random: None,
        }
    }
}

/// The camera orientation `world_from_camera` for a drone flying along `heading` (unit,
/// horizontal) with the camera tilted `pitch` radians forward from nadir. Image up is the
/// direction of travel.
pub fn camera_rotation(heading: Vector3<f64>, pitch: f64) -> Matrix3<f64> {
    let up = Vector3::z();
    let z_c = (heading * pitch.sin() - up * pitch.cos()).normalize();
    let y_c = -(heading * pitch.cos() + up * pitch.sin()).normalize();
    let x_c = y_c.cross(&z_c);
    Matrix3::from_columns(&[x_c, y_c, z_c])
}

/// Plans the keyframe poses over the rectangle `(xmin, ymin, xmax, ymax)` at
/// `ground_z_m + altitude`. Lanes are spaced so neighbouring nadir footprints overlap by
/// `side_overlap` and alternate direction. `coverage(x, y, side_m)` gives the fraction of a
/// square footprint centred at `(x, y)` that has surface data: keyframes are spread evenly
/// over the parts of the path where it reaches `min_coverage` (over the whole path when no
/// part does).
pub fn plan(
    plan: &FlightPlan,
    k: &Intrinsics,
    area: (f64, f64, f64, f64),
    ground_z_m: f64,
    coverage: &dyn Fn(f64, f64, f64) -> f64,
) -> Vec<Pose> {
    let (xmin, ymin, xmax, ymax) = area;
    let centre = Vector3::new((xmin + xmax) / 2.0, (ymin + ymax) / 2.0, 0.0);
    let psi = plan.heading_deg.to_radians();
    let along = Vector3::new(psi.cos(), psi.sin(), 0.0);
    let across = Vector3::new(-psi.sin(), psi.cos(), 0.0);
    // Extent of the rectangle in the rotated frame.
    let corners = [(xmin, ymin), (xmax, ymin), (xmin, ymax), (xmax, ymax)];
    let (mut a0, mut a1, mut b0, mut b1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for (x, y) in corners {
        let d = Vector3::new(x, y, 0.0) - centre;
        a0 = a0.min(d.dot(&along));
        a1 = a1.max(d.dot(&along));
        b0 = b0.min(d.dot(&across));
        b1 = b1.max(d.dot(&across));
    }
    let footprint = plan.altitude_m * k.width as f64 / k.fx;
    let spacing = (footprint * (1.0 - plan.side_overlap.clamp(0.0, 0.95))).max(1.0);
    // Lanes start half a lane spacing in from the edges.
    let inset = (spacing / 2.0).min((b1 - b0) / 2.0);
    let (b0, b1) = (b0 + inset, b1 - inset);
    let lanes = (((b1 - b0) / spacing).ceil() as usize + 1).max(1);
    let lane_gap = if lanes > 1 {
        (b1 - b0) / (lanes - 1) as f64
    } else {
        0.0
    };
    // Path samples every metre along each lane (serpentine).
    let step = 1.0;
    let per_lane = ((a1 - a0) / step).floor() as usize + 1;
    let mut samples: Vec<(Vector3<f64>, Vector3<f64>)> = Vec::with_capacity(lanes * per_lane);
    for lane in 0..lanes {
        let b = b0 + lane as f64 * lane_gap;
        for j in 0..per_lane {
            let forward = lane % 2 == 0;
            let t = j as f64 * step;
            let a = if forward { a0 + t } else { a1 - t };
            samples.push((
                centre + along * a + across * b,
                if forward { along } else { -along },
            ));
        }
    }
    let mut keep: Vec<usize> = (0..samples.len())
        .filter(|&i| coverage(samples[i].0.x, samples[i].0.y, footprint) >= plan.min_coverage)
        .collect();
    if keep.is_empty() {
        keep = (0..samples.len()).collect();
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(plan.seed);
    let n = plan.frames.max(1);
    let mut poses = Vec::with_capacity(n);
    for i in 0..n {
        let pick = if n == 1 {
            keep[keep.len() / 2]
        } else {
            keep[((keep.len() - 1) as f64 * i as f64 / (n - 1) as f64).round() as usize]
        };
        let (mut p, heading) = samples[pick];
        p.x += rng.random_range(-1.0..=1.0) * plan.jitter_m;
        p.y += rng.random_range(-1.0..=1.0) * plan.jitter_m;
        p.z = ground_z_m
            + plan.altitude_m * (1.0 + rng.random_range(-1.0..=1.0) * plan.jitter_altitude);
        let yaw = rng.random_range(-1.0..=1.0) * plan.jitter_deg.to_radians();
        let h = Vector3::new(
            heading.x * yaw.cos() - heading.y * yaw.sin(),
            heading.x * yaw.sin() + heading.y * yaw.cos(),
            0.0,
        );
        let pitch = plan.pitch_deg.to_radians()
            + rng.random_range(-1.0..=1.0) * plan.jitter_deg.to_radians();
        let mut rot = camera_rotation(h, pitch);
        // Small roll about the optical axis.
        let roll = rng.random_range(-1.0..=1.0) * plan.jitter_deg.to_radians();
        rot *= nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), roll).into_inner();
        poses.push(Pose::from_axes(p, rot));
    }
    poses
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nadir_camera_looks_down_with_image_up_forward() {
        let r = camera_rotation(Vector3::x(), 0.0);
        assert!((r.column(2) - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-12);
        assert!((r.column(1) - Vector3::new(-1.0, 0.0, 0.0)).norm() < 1e-12);
        assert!((r.determinant() - 1.0).abs() < 1e-12);
        let oblique = camera_rotation(Vector3::y(), 30f64.to_radians());
        assert!((oblique.column(2).z + 30f64.to_radians().cos()).abs() < 1e-12);
        assert!((oblique.determinant() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn plan_has_requested_frames_inside_area() {
        let k = Intrinsics::sensat_urban();
        let fp = FlightPlan {
            frames: 120,
            ..Default::default()
        };
        let full = |_: f64, _: f64, _: f64| 1.0;
        let poses = plan(&fp, &k, (0.0, 0.0, 350.0, 370.0), 10.0, &full);
        assert_eq!(poses.len(), 120);
        for p in &poses {
            let t = p.translation_m;
            assert!(t.x > -5.0 && t.x < 355.0 && t.y > -5.0 && t.y < 375.0);
            assert!((t.z - 110.0).abs() <= 5.0 + 1e-9);
        }
        let again = plan(&fp, &k, (0.0, 0.0, 350.0, 370.0), 10.0, &full);
        assert_eq!(poses, again);
    }

    #[test]
    fn random_poses_span_the_ranges() {
        let k = Intrinsics::sensat_urban();
        let fp = FlightPlan {
            frames: 400,
            seed: 5,
            ..Default::default()
        };
        let r = PoseRanges {
            altitude_m: [25.0, 200.0],
            pitch_deg: [0.0, 25.0],
        };
        let full = |_: f64, _: f64, _: f64| 1.0;
        let poses = random_poses(&fp, &r, &k, (0.0, 0.0, 300.0, 300.0), 10.0, &full);
        assert_eq!(poses.len(), 400);
        let alts: Vec<f64> = poses.iter().map(|p| p.translation_m.z - 10.0).collect();
        assert!(
            alts.iter()
                .all(|a| (25.0 - 1e-9..=200.0 + 1e-9).contains(a))
        );
        // Log-uniform: about half below the geometric mean (70.7 m).
        let below = alts.iter().filter(|a| **a < 70.7).count() as f64 / 400.0;
        assert!((below - 0.5).abs() < 0.08, "{below}");
        let tilts: Vec<f64> = poses
            .iter()
            .map(|p| {
                let z = p
                    .rotation
                    .to_rotation_matrix()
                    .matrix()
                    .column(2)
                    .into_owned();
                (-z.z).clamp(-1.0, 1.0).acos().to_degrees()
            })
            .collect();
        assert!(tilts.iter().all(|t| *t <= 25.0 + 2.1));
        assert!(tilts.iter().any(|t| *t > 20.0) && tilts.iter().any(|t| *t < 5.0));
    }

    #[test]
    fn keyframes_avoid_areas_without_data() {
        let k = Intrinsics::sensat_urban();
        let fp = FlightPlan {
            frames: 50,
            jitter_m: 0.0,
            ..Default::default()
        };
        // Data only where x + y > 350 (a triangle, like the France tile).
        let tri = |x: f64, y: f64, _: f64| if x + y > 350.0 { 1.0 } else { 0.0 };
        for p in plan(&fp, &k, (0.0, 0.0, 350.0, 370.0), 0.0, &tri) {
            assert!(p.translation_m.x + p.translation_m.y > 350.0);
        }
    }
}
