//! A 2.5-D surface: a regular height grid in a local world frame (ENU, z up, metres) with
//! per-vertex colour and TerrainMesh class, optionally draped with a texture. Both the
//! LiDAR DSM and the procedural scene are built as one of these, and keyframes are
//! rendered from it.

use nalgebra::Vector3;
use terrainmesh_geometry::{Image, TriMesh, classes};

/// Affine map from local world metres `(x, y)` to texture coordinates `(u, v)` in 0..1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UvMap {
    /// `u = a[0] x + a[1] y + a[2]`
    pub a: [f64; 3],
    /// `v = b[0] x + b[1] y + b[2]`
    pub b: [f64; 3],
}

impl UvMap {
    pub fn uv(&self, x: f64, y: f64) -> [f32; 2] {
        [
            (self.a[0] * x + self.a[1] * y + self.a[2]) as f32,
            (self.b[0] * x + self.b[1] * y + self.b[2]) as f32,
        ]
    }
}

/// An RGB texture and how world positions map onto it.
#[derive(Debug, Clone)]
pub struct Texture {
    pub image: Image<u8>,
    pub map: UvMap,
}

/// Height grid with attributes. Vertex (row `r`, col `c`) is at
/// `(x0 + c * cell_m, y0 + r * cell_m)`; rows run along +y (north).
#[derive(Debug, Clone)]
pub struct Heightfield {
    pub x0: f64,
    pub y0: f64,
    pub cell_m: f64,
    pub nx: usize,
    pub ny: usize,
    /// Height per vertex, metres; NaN = no data (no faces touch it).
    pub height_m: Vec<f32>,
    pub color: Vec<[u8; 3]>,
    pub class: Vec<u8>,
    pub texture: Option<Texture>,
    /// What the surface came from (for provenance).
    pub source: String,
}

impl Heightfield {
    pub fn new(
        x0: f64,
        y0: f64,
        cell_m: f64,
        nx: usize,
        ny: usize,
        source: impl Into<String>,
    ) -> Self {
        Self {
            x0,
            y0,
            cell_m,
            nx,
            ny,
            height_m: vec![f32::NAN; nx * ny],
            color: vec![[0, 0, 0]; nx * ny],
            class: vec![classes::UNKNOWN; nx * ny],
            texture: None,
            source: source.into(),
        }
    }

    #[inline]
    pub fn idx(&self, r: usize, c: usize) -> usize {
        r * self.nx + c
    }

    #[inline]
    pub fn position(&self, r: usize, c: usize) -> Vector3<f64> {
        Vector3::new(
            self.x0 + c as f64 * self.cell_m,
            self.y0 + r as f64 * self.cell_m,
            self.height_m[self.idx(r, c)] as f64,
        )
    }

    /// Extent in x and y: `(xmin, ymin, xmax, ymax)`.
    pub fn extent(&self) -> (f64, f64, f64, f64) {
        (
            self.x0,
            self.y0,
            self.x0 + (self.nx - 1) as f64 * self.cell_m,
            self.y0 + (self.ny - 1) as f64 * self.cell_m,
        )
    }

    /// Min, median and max of the valid heights.
    pub fn height_stats(&self) -> (f64, f64, f64) {
        let mut h: Vec<f32> = self
            .height_m
            .iter()
            .copied()
            .filter(|v| v.is_finite())
            .collect();
        if h.is_empty() {
            return (0.0, 0.0, 0.0);
        }
        h.sort_unstable_by(f32::total_cmp);
        (h[0] as f64, h[h.len() / 2] as f64, h[h.len() - 1] as f64)
    }

    /// Bilinear height at a world position, `None` outside or without data.
    pub fn height_at(&self, x: f64, y: f64) -> Option<f64> {
        let fc = (x - self.x0) / self.cell_m;
        let fr = (y - self.y0) / self.cell_m;
        if fc < 0.0 || fr < 0.0 || fc > (self.nx - 1) as f64 || fr > (self.ny - 1) as f64 {
            return None;
        }
        let c = (fc.floor() as usize).min(self.nx - 2);
        let r = (fr.floor() as usize).min(self.ny - 2);
        let (tx, ty) = (fc - c as f64, fr - r as f64);
        let h = |rr, cc| self.height_m[self.idx(rr, cc)] as f64;
        let v = (1.0 - ty) * ((1.0 - tx) * h(r, c) + tx * h(r, c + 1))
            + ty * ((1.0 - tx) * h(r + 1, c) + tx * h(r + 1, c + 1));
        v.is_finite().then_some(v)
    }

    /// The sub-grid `rows x cols` (inclusive vertex ranges) as a world-frame mesh with
    /// colours, class one-hot scores and texture coordinates. Cells touching a vertex
    /// without data get no faces. Faces are wound counter-clockwise seen from above.
    pub fn window_mesh(&self, r0: usize, r1: usize, c0: usize, c1: usize) -> TriMesh {
        let r1 = r1.min(self.ny - 1);
        let c1 = c1.min(self.nx - 1);
        let wn = c1 + 1 - c0;
        let hn = r1 + 1 - r0;
        let mut vertices = Vec::with_capacity(wn * hn);
        let mut colors = Vec::with_capacity(wn * hn);
        let mut scores = Vec::with_capacity(wn * hn);
        let mut uvs = self.texture.as_ref().map(|_| Vec::with_capacity(wn * hn));
        for r in r0..=r1 {
            for c in c0..=c1 {
                let i = self.idx(r, c);
                let p = self.position(r, c);
                vertices.push(p);
                colors.push(self.color[i]);
                let mut s = [0.0f32; classes::COUNT];
                s[(self.class[i] as usize).min(classes::COUNT - 1)] = 1.0;
                scores.push(s);
                if let (Some(uv), Some(t)) = (uvs.as_mut(), self.texture.as_ref()) {
                    uv.push(t.map.uv(p.x, p.y));
                }
            }
        }
        let mut faces = Vec::with_capacity(2 * wn * hn);
        let valid = |r: usize, c: usize| self.height_m[self.idx(r, c)].is_finite();
        for r in r0..r1 {
            for c in c0..c1 {
                let a = ((r - r0) * wn + (c - c0)) as u32;
                let b = a + 1;
                let cc = a + wn as u32;
                let d = cc + 1;
                // Split along the diagonal with the smaller height difference (keeps roof
                // ridges and wall edges sharp).
                let (va, vb, vc, vd) = (
                    valid(r, c),
                    valid(r, c + 1),
                    valid(r + 1, c),
                    valid(r + 1, c + 1),
                );
                let h = |rr, cc2| self.height_m[self.idx(rr, cc2)];
                let ad = (h(r, c) - h(r + 1, c + 1)).abs();
                let bc = (h(r, c + 1) - h(r + 1, c)).abs();
                if !(bc < ad) {
                    if va && vb && vd {
                        faces.push([a, b, d]);
                    }
                    if va && vd && vc {
                        faces.push([a, d, cc]);
                    }
                } else {
                    if va && vb && vc {
                        faces.push([a, b, cc]);
                    }
                    if vb && vd && vc {
                        faces.push([b, d, cc]);
                    }
                }
            }
        }
        TriMesh {
            vertices,
            faces,
            colors: Some(colors),
            uvs,
            class_scores: Some(scores),
        }
    }

    /// A function giving the fraction of a square of side `side_m` centred at `(x, y)`
    /// that has data (an integral image over the valid vertices).
    pub fn coverage_fn(&self) -> impl Fn(f64, f64, f64) -> f64 + '_ {
        let (nx, ny) = (self.nx, self.ny);
        let mut integral = vec![0u32; (nx + 1) * (ny + 1)];
        for r in 0..ny {
            let mut row = 0u32;
            for c in 0..nx {
                row += self.height_m[self.idx(r, c)].is_finite() as u32;
                integral[(r + 1) * (nx + 1) + c + 1] = integral[r * (nx + 1) + c + 1] + row;
            }
        }
        move |x: f64, y: f64, side_m: f64| {
            let half = side_m / 2.0;
            let to_c = |v: f64| ((v - self.x0) / self.cell_m).round();
            let to_r = |v: f64| ((v - self.y0) / self.cell_m).round();
            let (c0, c1) = (to_c(x - half), to_c(x + half));
            let (r0, r1) = (to_r(y - half), to_r(y + half));
            let total = ((c1 - c0 + 1.0) * (r1 - r0 + 1.0)).max(1.0);
            let cc = |v: f64| v.clamp(0.0, nx as f64) as usize;
            let rr = |v: f64| v.clamp(0.0, ny as f64) as usize;
            let (a0, a1, b0, b1) = (cc(c0), cc(c1 + 1.0), rr(r0), rr(r1 + 1.0));
            let at = |r: usize, c: usize| integral[r * (nx + 1) + c] as f64;
            (at(b1, a1) - at(b0, a1) - at(b1, a0) + at(b0, a0)) / total
        }
    }

    /// Fills cells without data from their valid neighbours (mean), `iterations` rings deep.
    /// Larger gaps stay without data.
    pub fn fill_holes(&mut self, iterations: usize) {
        for _ in 0..iterations {
            let snapshot = self.height_m.clone();
            let mut changed = false;
            for r in 0..self.ny {
                for c in 0..self.nx {
                    let i = self.idx(r, c);
                    if snapshot[i].is_finite() {
                        continue;
                    }
                    let (mut sum, mut n) = (0.0f32, 0u32);
                    let mut best: Option<usize> = None;
                    for (dr, dc) in [
                        (-1i64, 0i64),
                        (1, 0),
                        (0, -1),
                        (0, 1),
                        (-1, -1),
                        (1, 1),
                        (-1, 1),
                        (1, -1),
                    ] {
                        let (rr, cc) = (r as i64 + dr, c as i64 + dc);
                        if rr < 0 || cc < 0 || rr >= self.ny as i64 || cc >= self.nx as i64 {
                            continue;
                        }
                        let j = self.idx(rr as usize, cc as usize);
                        if snapshot[j].is_finite() {
                            sum += snapshot[j];
                            n += 1;
                            if best.is_none_or(|b| snapshot[j] > snapshot[b]) {
                                best = Some(j);
                            }
                        }
                    }
                    if let Some(b) = best {
                        self.height_m[i] = sum / n as f32;
                        self.color[i] = self.color[b];
                        self.class[i] = self.class[b];
                        changed = true;
                    }
                }
            }
            if !changed {
                break;
            }
        }
    }
}
