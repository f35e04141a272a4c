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
/// `side_overlap`; lanes alternate direction.
pub fn plan(plan: &FlightPlan, k: &Intrinsics, area: (f64, f64, f64, f64), ground_z_m: f64) -> Vec<Pose> {
    let (xmin, ymin, xmax, ymax) = area;
    let centre = Vector3::new((xmin + xmax) / 2.0, (ymin + ymax) / 2.0, 0.0);
    let psi = plan.heading_deg.to_radians();
    let along = Vector3::new(psi.cos(), psi.sin(), 0.0);
    let across = Vector3::new(-psi.sin(), psi.cos(), 0.0);
    // Extent of the rectangle in the rotated frame.
    let corners = [(xmin, ymin), (xmax, ymin), (xmin, ymax), (xmax, ymax)];
    let (mut a0, mut a1, mut b0, mut b1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for (x, y) in corners {
        let d = Vector3::new(x, y, 0.0) - centre;
        a0 = a0.min(d.dot(&along));
        a1 = a1.max(d.dot(&along));
        b0 = b0.min(d.dot(&across));
        b1 = b1.max(d.dot(&across));
    }
    let footprint = plan.altitude_m * k.width as f64 / k.fx;
    let spacing = (footprint * (1.0 - plan.side_overlap.clamp(0.0, 0.95))).max(1.0);
    // Keep the footprints inside the area where it is large enough.
    let margin_a = (footprint / 2.0).min((a1 - a0) / 4.0);
    let margin_b = (footprint / 2.0).min((b1 - b0) / 4.0);
    let (a0, a1, b0, b1) = (a0 + margin_a, a1 - margin_a, b0 + margin_b, b1 - margin_b);
    let lanes = (((b1 - b0) / spacing).ceil() as usize + 1).max(1);
    let lane_len = (a1 - a0).max(0.0);
    let lane_gap = if lanes > 1 { (b1 - b0) / (lanes - 1) as f64 } else { 0.0 };
    let total = lane_len * lanes as f64 + lane_gap * (lanes - 1) as f64;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(plan.seed);
    let n = plan.frames.max(1);
    let mut poses = Vec::with_capacity(n);
    for i in 0..n {
        // Arc length along the serpentine; frames on the lane changes are moved onto the
        // end of the lane.
        let s = if n == 1 { total / 2.0 } else { total * i as f64 / (n - 1) as f64 };
        let period = lane_len + lane_gap;
        let lane = ((s / period.max(1e-9)).floor() as usize).min(lanes - 1);
        let within = (s - lane as f64 * period).min(lane_len);
        let forward = lane % 2 == 0;
        let a = if forward { a0 + within } else { a1 - within };
        let b = b0 + lane as f64 * lane_gap;
        let heading = if forward { along } else { -along };
        let mut p = centre + along * a + across * b;
        p.x += rng.random_range(-1.0..=1.0) * plan.jitter_m;
        p.y += rng.random_range(-1.0..=1.0) * plan.jitter_m;
        p.z = ground_z_m + plan.altitude_m * (1.0 + rng.random_range(-1.0..=1.0) * plan.jitter_altitude);
        let yaw = rng.random_range(-1.0..=1.0) * plan.jitter_deg.to_radians();
        let h = Vector3::new(
            heading.x * yaw.cos() - heading.y * yaw.sin(),
            heading.x * yaw.sin() + heading.y * yaw.cos(),
            0.0,
        );
        let pitch = plan.pitch_deg.to_radians() + rng.random_range(-1.0..=1.0) * plan.jitter_deg.to_radians();
        let mut rot = camera_rotation(h, pitch);
        // Small roll about the optical axis direction of travel.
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
        let poses = plan(&fp, &k, (0.0, 0.0, 350.0, 370.0), 10.0);
        assert_eq!(poses.len(), 120);
        for p in &poses {
            let t = p.translation_m;
            assert!(t.x > -5.0 && t.x < 355.0 && t.y > -5.0 && t.y < 375.0);
            assert!((t.z - 110.0).abs() <= 5.0 + 1e-9);
        }
        let again = plan(&fp, &k, (0.0, 0.0, 350.0, 370.0), 10.0);
        assert_eq!(poses, again);
    }
}
