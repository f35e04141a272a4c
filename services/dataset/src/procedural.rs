//! A procedural aerial scene that needs no external data: rolling terrain, roads with lane
//! markings, buildings of varied footprints (rectangles and L-shapes), heights and roofs
//! (flat with parapets and roof units, gable, hip), and trees in clusters and rows, each
//! with its TerrainMesh class and plausible aerial colours and texture. Deterministic for a
//! seed. It is the embedded default of the demo and of the tests that must run anywhere.

use crate::surface::Heightfield;
use rand::{Rng, SeedableRng};
use terrainmesh_geometry::classes;

/// Parameters of [`procedural_scene`].
#[derive(Debug, Clone, Copy)]
pub struct SceneParams {
    /// Side of the square scene, metres.
    pub size_m: f64,
    /// Grid spacing, metres.
    pub cell_m: f64,
    pub seed: u64,
}

impl Default for SceneParams {
    fn default() -> Self {
        Self {
            size_m: 400.0,
            cell_m: 0.25,
            seed: 0,
        }
    }
}

fn hash(ix: i64, iy: i64, seed: u64) -> f64 {
    let mut h = (ix as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (iy as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ seed;
    h ^= h >> 33;
    h = h.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
    h ^= h >> 33;
    h = h.wrapping_mul(0xC4CE_B9FE_1A85_EC53);
    h ^= h >> 33;
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Smooth value noise in [0, 1) with features of about `scale` metres.
pub(crate) fn value_noise(x: f64, y: f64, scale: f64, seed: u64) -> f64 {
    let (fx, fy) = (x / scale, y / scale);
    let (ix, iy) = (fx.floor() as i64, fy.floor() as i64);
    let (tx, ty) = (fx - ix as f64, fy - iy as f64);
    let s = |t: f64| t * t * (3.0 - 2.0 * t);
    let (sx, sy) = (s(tx), s(ty));
    let a = hash(ix, iy, seed);
    let b = hash(ix + 1, iy, seed);
    let c = hash(ix, iy + 1, seed);
    let d = hash(ix + 1, iy + 1, seed);
    (a * (1.0 - sx) + b * sx) * (1.0 - sy) + (c * (1.0 - sx) + d * sx) * sy
}

fn shade(base: [f64; 3], factor: f64, noise: f64) -> [u8; 3] {
    base.map(|v| (v * factor + noise).round().clamp(0.0, 255.0) as u8)
}

#[derive(Debug, Clone, Copy)]
struct Road {
    /// A point on the centre line and the unit direction.
    px: f64,
    py: f64,
    dx: f64,
    dy: f64,
    half_width: f64,
}

impl Road {
    /// Signed distance across and position along the road.
    fn coords(&self, x: f64, y: f64) -> (f64, f64) {
        let (rx, ry) = (x - self.px, y - self.py);
        (rx * -self.dy + ry * self.dx, rx * self.dx + ry * self.dy)
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Roof {
    Flat,
    Gable,
    Hip,
}

#[derive(Debug, Clone, Copy)]
struct Rect {
    cx: f64,
    cy: f64,
    /// Unit axis of the long side.
    ux: f64,
    uy: f64,
    half_long: f64,
    half_short: f64,
}

impl Rect {
    /// Local coordinates (along the long axis, along the short axis).
    fn local(&self, x: f64, y: f64) -> (f64, f64) {
        let (rx, ry) = (x - self.cx, y - self.cy);
        (rx * self.ux + ry * self.uy, -rx * self.uy + ry * self.ux)
    }
    fn contains(&self, x: f64, y: f64, margin: f64) -> bool {
        let (a, b) = self.local(x, y);
        a.abs() <= self.half_long + margin && b.abs() <= self.half_short + margin
    }
    fn radius(&self) -> f64 {
        (self.half_long * self.half_long + self.half_short * self.half_short).sqrt()
    }
}

#[derive(Debug, Clone)]
struct Building {
    parts: Vec<Rect>,
    wall_m: f64,
    roof: Roof,
    /// Roof slope (rise per metre) for gable and hip roofs.
    slope: f64,
    color: [f64; 3],
}

/// Builds the scene's surface (module docs).
pub fn procedural_scene(p: &SceneParams) -> Heightfield {
    let n = (p.size_m / p.cell_m).round() as usize + 1;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(p.seed);
    let seed = p.seed;
    let size = p.size_m;
    let mut hf = Heightfield::new(
        -size / 2.0,
        -size / 2.0,
        p.cell_m,
        n,
        n,
        format!("procedural seed {seed} size {size} m"),
    );
    let terrain = |x: f64, y: f64| {
        12.0 * value_noise(x, y, 160.0, seed ^ 1)
            + 4.0 * value_noise(x, y, 55.0, seed ^ 2)
            + 0.8 * value_noise(x, y, 14.0, seed ^ 3)
    };
    // Roads: a few straight roads across the scene.
    let mut roads = Vec::new();
    for _ in 0..rng.random_range(2..=4) {
        let angle: f64 = rng.random_range(0.0..std::f64::consts::PI);
        roads.push(Road {
            px: rng.random_range(-0.35..0.35) * size,
            py: rng.random_range(-0.35..0.35) * size,
            dx: angle.cos(),
            dy: angle.sin(),
            half_width: rng.random_range(3.5..6.5),
        });
    }
    let near_road = |x: f64, y: f64, margin: f64| {
        roads
            .iter()
            .any(|r| r.coords(x, y).0.abs() < r.half_width + margin)
    };
    // Ground and roads.
    for r in 0..n {
        for c in 0..n {
            let (x, y) = (hf.x0 + c as f64 * p.cell_m, hf.y0 + r as f64 * p.cell_m);
            let k = hf.idx(r, c);
            hf.height_m[k] = terrain(x, y) as f32;
            let fine = hash(c as i64, r as i64, seed ^ 77) - 0.5;
            let patch = value_noise(x, y, 25.0, seed ^ 4);
            let mottle = value_noise(x, y, 2.5, seed ^ 5);
            // Grass to dry field to bare soil.
            let grass = [78.0, 110.0, 52.0];
            let dry = [140.0, 135.0, 85.0];
            let soil = [125.0, 100.0, 75.0];
            let t = patch;
            let base = if t < 0.55 {
                let a = t / 0.55;
                [0, 1, 2].map(|i| grass[i] * (1.0 - a) + dry[i] * a)
            } else {
                let a = ((t - 0.55) / 0.45).min(1.0);
                [0, 1, 2].map(|i| dry[i] * (1.0 - a) + soil[i] * a)
            };
            hf.color[k] = shade(base, 0.8 + 0.4 * mottle, 30.0 * fine);
            hf.class[k] = classes::GROUND;
            for road in &roads {
                let (across, along) = road.coords(x, y);
                let d = across.abs();
                if d < road.half_width {
                    let marking = d < 0.15 && along.rem_euclid(9.0) < 4.5;
                    let edge_line = (road.half_width - d) < 0.35 && (road.half_width - d) > 0.15;
                    hf.color[k] = if marking || edge_line {
                        shade([225.0, 225.0, 215.0], 1.0, 10.0 * fine)
                    } else {
                        shade([98.0, 98.0, 102.0], 0.9 + 0.2 * mottle, 18.0 * fine)
                    };
                    hf.class[k] = classes::ROAD;
                } else if d < road.half_width + 1.8 && hf.class[k] != classes::ROAD {
                    // Footpath (SensatUrban: footpath -> ground).
                    hf.color[k] = shade([170.0, 165.0, 155.0], 0.9 + 0.2 * mottle, 15.0 * fine);
                }
            }
        }
    }
    // Buildings.
    let mut buildings: Vec<Building> = Vec::new();
    let target = (size * size / 4500.0) as usize;
    let mut attempts = 0;
    while buildings.len() < target && attempts < target * 30 {
        attempts += 1;
        let angle: f64 = rng.random_range(0.0..std::f64::consts::PI);
        let main = Rect {
            cx: rng.random_range(-0.45..0.45) * size,
            cy: rng.random_range(-0.45..0.45) * size,
            ux: angle.cos(),
            uy: angle.sin(),
            half_long: rng.random_range(5.0..24.0),
            half_short: rng.random_range(4.0..11.0),
        };
        let mut parts = vec![main];
        if rng.random::<f64>() < 0.35 {
            // L-shape: a wing along the short axis at one end.
            let end = if rng.random::<bool>() { 1.0 } else { -1.0 };
            let wing_half_short = main.half_short * rng.random_range(0.6..1.0);
            let wing_half_long = rng.random_range(5.0..14.0);
            let along = end * (main.half_long - wing_half_short);
            let across = main.half_short + wing_half_long - 0.5;
            parts.push(Rect {
                cx: main.cx + main.ux * along - main.uy * across,
                cy: main.cy + main.uy * along + main.ux * across,
                ux: -main.uy,
                uy: main.ux,
                half_long: wing_half_long,
                half_short: wing_half_short,
            });
        }
        let clear = parts.iter().all(|part| {
            let samples = 12;
            (0..=samples).all(|i| {
                (0..=samples).all(|j| {
                    let a = (i as f64 / samples as f64 * 2.0 - 1.0) * part.half_long;
                    let b = (j as f64 / samples as f64 * 2.0 - 1.0) * part.half_short;
                    let x = part.cx + part.ux * a - part.uy * b;
                    let y = part.cy + part.uy * a + part.ux * b;
                    x.abs() < size / 2.0 - 2.0
                        && y.abs() < size / 2.0 - 2.0
                        && !near_road(x, y, 4.0)
                        && !buildings
                            .iter()
                            .any(|o| o.parts.iter().any(|q| q.contains(x, y, 4.0)))
                })
            })
        });
        if !clear {
            continue;
        }
        let roof = match rng.random_range(0..10) {
            0..=3 => Roof::Flat,
            4..=7 => Roof::Gable,
            _ => Roof::Hip,
        };
        let tall = rng.random::<f64>() < 0.2;
        let wall_m = if tall {
            rng.random_range(15.0..35.0)
        } else {
            rng.random_range(3.5..12.0)
        };
        let palette_flat = [
            [150.0, 150.0, 150.0],
            [95.0, 95.0, 100.0],
            [185.0, 180.0, 170.0],
            [60.0, 62.0, 66.0],
        ];
        let palette_pitched = [
            [165.0, 75.0, 55.0],
            [75.0, 80.0, 92.0],
            [120.0, 85.0, 65.0],
            [140.0, 60.0, 50.0],
        ];
        let color = if roof == Roof::Flat {
            palette_flat[rng.random_range(0..palette_flat.len())]
        } else {
            palette_pitched[rng.random_range(0..palette_pitched.len())]
        };
        buildings.push(Building {
            parts,
            wall_m,
            roof,
            slope: rng.random_range(0.45..0.85),
            color,
        });
    }
    for (bi, b) in buildings.iter().enumerate() {
        let base = b
            .parts
            .iter()
            .map(|q| terrain(q.cx, q.cy))
            .fold(f64::INFINITY, f64::min);
        for part in &b.parts {
            let rad = part.radius() + 1.0;
            let c0 = ((part.cx - rad - hf.x0) / p.cell_m).floor().max(0.0) as usize;
            let c1 = (((part.cx + rad - hf.x0) / p.cell_m).ceil() as usize).min(n - 1);
            let r0 = ((part.cy - rad - hf.y0) / p.cell_m).floor().max(0.0) as usize;
            let r1 = (((part.cy + rad - hf.y0) / p.cell_m).ceil() as usize).min(n - 1);
            for r in r0..=r1 {
                for c in c0..=c1 {
                    let (x, y) = (hf.x0 + c as f64 * p.cell_m, hf.y0 + r as f64 * p.cell_m);
                    if !part.contains(x, y, 0.0) {
                        continue;
                    }
                    let (a, s) = part.local(x, y);
                    let to_long_edge = part.half_short - s.abs();
                    let to_short_edge = part.half_long - a.abs();
                    let fine = hash(c as i64, r as i64, seed ^ 99 ^ bi as u64) - 0.5;
                    let (roof_h, tex) = match b.roof {
                        Roof::Flat => {
                            let parapet = if to_long_edge.min(to_short_edge) < 0.4 {
                                0.6
                            } else {
                                0.0
                            };
                            // A roof unit (HVAC box) near the centre of the main part.
                            let unit = if a.abs() < 1.5 && (s - part.half_short * 0.3).abs() < 1.0 {
                                1.4
                            } else {
                                0.0
                            };
                            let tex = if parapet > 0.0 {
                                1.15
                            } else if unit > 0.0 {
                                0.8
                            } else {
                                1.0
                            };
                            (parapet + unit, tex)
                        }
                        Roof::Gable => {
                            let h = b.slope * to_long_edge;
                            let shingles =
                                0.92 + 0.08 * ((to_long_edge / 0.35).fract() < 0.5) as i32 as f64;
                            // The two slopes are lit differently.
                            (h, shingles * if s > 0.0 { 1.08 } else { 0.85 })
                        }
                        Roof::Hip => {
                            let d = to_long_edge.min(to_short_edge);
                            let shingles = 0.92 + 0.08 * ((d / 0.35).fract() < 0.5) as i32 as f64;
                            let facet = if to_long_edge < to_short_edge {
                                if s > 0.0 { 1.08 } else { 0.85 }
                            } else if a > 0.0 {
                                1.0
                            } else {
                                0.92
                            };
                            (b.slope * d, shingles * facet)
                        }
                    };
                    let z = (base + b.wall_m + roof_h) as f32;
                    let k = hf.idx(r, c);
                    if z > hf.height_m[k] || hf.class[k] != classes::BUILDING {
                        hf.height_m[k] = z.max(hf.height_m[k]);
                        hf.color[k] = shade(b.color, tex, 16.0 * fine);
                        hf.class[k] = classes::BUILDING;
                    }
                }
            }
        }
    }
    // Trees: clusters (parks, hedgerows) and street trees.
    let mut trees: Vec<(f64, f64, f64, f64, [f64; 3])> = Vec::new();
    let clusters = (size * size / 9000.0) as usize + 2;
    for _ in 0..clusters {
        let (cx, cy) = (
            rng.random_range(-0.5..0.5) * size,
            rng.random_range(-0.5..0.5) * size,
        );
        let spread = rng.random_range(8.0..30.0);
        for _ in 0..rng.random_range(4..35) {
            let u1: f64 = rng.random::<f64>().max(1e-9);
            let u2: f64 = rng.random();
            let rr = spread * (-2.0 * u1.ln()).sqrt();
            let th = 2.0 * std::f64::consts::PI * u2;
            trees.push((
                cx + rr * th.cos(),
                cy + rr * th.sin(),
                rng.random_range(2.0..6.0),
                rng.random_range(6.0..20.0),
                [0.0; 3],
            ));
        }
    }
    for road in roads.iter().take(2) {
        let side = road.half_width + 3.5;
        let mut t = -size;
        while t < size {
            for sgn in [-1.0, 1.0] {
                let x = road.px + road.dx * t - road.dy * side * sgn;
                let y = road.py + road.dy * t + road.dx * side * sgn;
                if x.abs() < size / 2.0 && y.abs() < size / 2.0 {
                    trees.push((
                        x,
                        y,
                        rng.random_range(2.0..3.5),
                        rng.random_range(7.0..12.0),
                        [0.0; 3],
                    ));
                }
            }
            t += rng.random_range(10.0..16.0);
        }
    }
    let greens = [
        [45.0, 85.0, 40.0],
        [60.0, 100.0, 45.0],
        [35.0, 70.0, 38.0],
        [80.0, 105.0, 50.0],
    ];
    for (ti, tree) in trees.iter_mut().enumerate() {
        tree.4 = greens[ti % greens.len()];
    }
    for (ti, &(tx, ty, radius, height, color)) in trees.iter().enumerate() {
        if near_road(tx, ty, 0.5)
            || buildings
                .iter()
                .any(|b| b.parts.iter().any(|q| q.contains(tx, ty, radius * 0.5)))
        {
            continue;
        }
        let ground = terrain(tx, ty);
        let crown = height * 0.6;
        let c0 = ((tx - radius - hf.x0) / p.cell_m).floor().max(0.0) as usize;
        let c1 = (((tx + radius - hf.x0) / p.cell_m).ceil().max(0.0) as usize).min(n - 1);
        let r0 = ((ty - radius - hf.y0) / p.cell_m).floor().max(0.0) as usize;
        let r1 = (((ty + radius - hf.y0) / p.cell_m).ceil().max(0.0) as usize).min(n - 1);
        for r in r0..=r1 {
            for c in c0..=c1 {
                let (x, y) = (hf.x0 + c as f64 * p.cell_m, hf.y0 + r as f64 * p.cell_m);
                let d2 = ((x - tx).powi(2) + (y - ty).powi(2)) / (radius * radius);
                if d2 >= 1.0 {
                    continue;
                }
                let k = hf.idx(r, c);
                if hf.class[k] == classes::BUILDING {
                    continue;
                }
                let clump = value_noise(x, y, 0.9, seed ^ 13 ^ ti as u64);
                let z = (ground + height - crown + crown * (1.0 - d2).sqrt() + 0.6 * clump) as f32;
                if z > hf.height_m[k] {
                    hf.height_m[k] = z;
                    let fine = hash(c as i64, r as i64, seed ^ 55) - 0.5;
                    // Sunlit top, darker rim.
                    hf.color[k] = shade(
                        color,
                        0.65 + 0.5 * (1.0 - d2) * (0.6 + 0.4 * clump),
                        22.0 * fine,
                    );
                    hf.class[k] = classes::VEGETATION;
                }
            }
        }
    }
    hf
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scene_has_every_class_and_is_deterministic() {
        let p = SceneParams {
            size_m: 200.0,
            cell_m: 0.5,
            seed: 7,
        };
        let a = procedural_scene(&p);
        let b = procedural_scene(&p);
        assert_eq!(a.height_m, b.height_m);
        assert_eq!(a.color, b.color);
        let mut counts = [0usize; classes::COUNT];
        for &c in &a.class {
            counts[c as usize] += 1;
        }
        for c in [
            classes::GROUND,
            classes::VEGETATION,
            classes::BUILDING,
            classes::ROAD,
        ] {
            assert!(
                counts[c as usize] > a.class.len() / 100,
                "class {c}: {counts:?}"
            );
        }
        assert!(a.height_m.iter().all(|h| h.is_finite()));
        // Buildings stand well above the terrain.
        let (lo, _, hi) = a.height_stats();
        assert!(hi - lo > 10.0);
    }
}
