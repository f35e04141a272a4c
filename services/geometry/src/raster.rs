//! Perspective-correct triangle rasterizer.
//!
//! Triangles are projected with the pinhole model and scanned over pixel centres
//! `(c + 0.5, r + 0.5)`. Screen-space barycentrics interpolate `1/z` linearly (which is
//! exact for planar triangles under perspective), so the depth at every pixel centre is
//! the exact depth of the triangle's plane along that pixel's ray. Attributes use the
//! perspective-correct weights `b_i z_i^-1 / sum_j b_j z_j^-1`. A z-buffer keeps the
//! nearest surface. Triangles with a vertex closer than [`NEAR_PLANE_M`] are skipped, as
//! are triangles whose projection has no area (seen exactly edge-on).

use crate::{DepthImage, Image, Intrinsics, TriMesh, classes};
use nalgebra::Vector3;

/// Triangles with any vertex at or closer than this camera depth are not drawn, metres.
pub const NEAR_PLANE_M: f64 = 1e-3;
/// Marks pixels that no face covers.
pub const NO_FACE: u32 = u32::MAX;

/// Per-pixel rasterization result (a G-buffer).
#[derive(Debug, Clone)]
pub struct Raster {
    pub width: u32,
    pub height: u32,
    /// Depth along camera z, metres; 0 where nothing was drawn.
    pub depth_m: Vec<f32>,
    /// Index of the visible face, [`NO_FACE`] where nothing was drawn.
    pub face: Vec<u32>,
    /// Perspective-correct barycentric weights of the visible face's three vertices.
    pub bary: Vec<[f32; 3]>,
}

impl Raster {
    pub fn new(width: u32, height: u32) -> Self {
        let n = (width * height) as usize;
        Self {
            width,
            height,
            depth_m: vec![0.0; n],
            face: vec![NO_FACE; n],
            bary: vec![[0.0; 3]; n],
        }
    }

    /// Clears the buffer for reuse.
    pub fn clear(&mut self) {
        self.depth_m.fill(0.0);
        self.face.fill(NO_FACE);
        self.bary.fill([0.0; 3]);
    }

    /// The rendered depth image.
    pub fn depth_image(&self) -> DepthImage {
        Image {
            width: self.width,
            height: self.height,
            channels: 1,
            data: self.depth_m.clone(),
        }
    }

    /// Depth (metres) drawn at the pixel containing image point `(u, v)`; `None` outside
    /// the image or where nothing was drawn.
    pub fn depth_at(&self, u: f64, v: f64) -> Option<f64> {
        let (c, r) = (u.floor(), v.floor());
        if c < 0.0 || r < 0.0 || c >= self.width as f64 || r >= self.height as f64 {
            return None;
        }
        let d = self.depth_m[r as usize * self.width as usize + c as usize];
        (d > 0.0).then_some(d as f64)
    }

    /// Fraction of pixels covered by some face.
    pub fn coverage(&self) -> f64 {
        self.face.iter().filter(|f| **f != NO_FACE).count() as f64 / self.face.len().max(1) as f64
    }

    /// Interpolates a per-vertex `f32` attribute of dimension `D`; uncovered pixels get `fill`.
    pub fn interpolate<const D: usize>(
        &self,
        faces: &[[u32; 3]],
        attr: &[[f32; D]],
        fill: [f32; D],
    ) -> Vec<[f32; D]> {
        self.face
            .iter()
            .zip(&self.bary)
            .map(|(&f, b)| {
                if f == NO_FACE {
                    return fill;
                }
                let tri = faces[f as usize];
                let mut out = [0.0f32; D];
                for k in 0..3 {
                    let a = &attr[tri[k] as usize];
                    for d in 0..D {
                        out[d] += b[k] * a[d];
                    }
                }
                out
            })
            .collect()
    }

    /// Label image: per-pixel argmax of interpolated per-vertex class scores; uncovered
    /// pixels are [`classes::UNKNOWN`].
    pub fn label_image(&self, faces: &[[u32; 3]], scores: &[[f32; classes::COUNT]]) -> Image<u8> {
        let interp = self.interpolate(faces, scores, [0.0; classes::COUNT]);
        let data = interp
            .iter()
            .zip(&self.face)
            .map(|(s, &f)| {
                if f == NO_FACE {
                    return classes::UNKNOWN;
                }
                let mut best = 0;
                for c in 1..classes::COUNT {
                    if s[c] > s[best] {
                        best = c;
                    }
                }
                best as u8
            })
            .collect();
        Image {
            width: self.width,
            height: self.height,
            channels: 1,
            data,
        }
    }

    /// RGB image from per-vertex colours; uncovered pixels get `background`.
    pub fn color_image(
        &self,
        faces: &[[u32; 3]],
        colors: &[[u8; 3]],
        background: [u8; 3],
    ) -> Image<u8> {
        let attr: Vec<[f32; 3]> = colors.iter().map(|c| c.map(|x| x as f32)).collect();
        let interp = self.interpolate(faces, &attr, background.map(|x| x as f32));
        let data = interp
            .iter()
            .flat_map(|c| c.map(|x| x.round().clamp(0.0, 255.0) as u8))
            .collect();
        Image {
            width: self.width,
            height: self.height,
            channels: 3,
            data,
        }
    }

    /// RGB image from per-vertex texture coordinates (0..1, v down) and an RGB texture,
    /// sampled bilinearly. Where the coordinates leave the texture, the per-vertex
    /// `fallback` colours are interpolated instead (edge-clamped texture without them).
    /// Uncovered pixels get `background`.
    pub fn texture_image(
        &self,
        faces: &[[u32; 3]],
        uvs: &[[f32; 2]],
        texture: &Image<u8>,
        fallback: Option<&[[u8; 3]]>,
        background: [u8; 3],
    ) -> Image<u8> {
        let interp = self.interpolate(faces, uvs, [f32::NAN; 2]);
        let mut data = Vec::with_capacity(interp.len() * 3);
        for (i, (uv, &f)) in interp.iter().zip(&self.face).enumerate() {
            if f == NO_FACE {
                data.extend_from_slice(&background);
                continue;
            }
            let inside = (0.0..=1.0).contains(&uv[0]) && (0.0..=1.0).contains(&uv[1]);
            match fallback {
                Some(colors) if !inside => {
                    let tri = faces[f as usize];
                    let b = self.bary[i];
                    let mut c = [0.0f32; 3];
                    for k in 0..3 {
                        for d in 0..3 {
                            c[d] += b[k] * colors[tri[k] as usize][d] as f32;
                        }
                    }
                    data.extend(c.map(|x| x.round().clamp(0.0, 255.0) as u8));
                }
                _ => data.extend_from_slice(&sample_bilinear(texture, uv[0], uv[1])),
            }
        }
        Image {
            width: self.width,
            height: self.height,
            channels: 3,
            data,
        }
    }
}

/// Bilinear RGB sample of `texture` at texture coordinates (0..1, v down), edge-clamped.
pub fn sample_bilinear(texture: &Image<u8>, u: f32, v: f32) -> [u8; 3] {
    let w = texture.width as f32;
    let h = texture.height as f32;
    let x = (u * w - 0.5).clamp(0.0, w - 1.0);
    let y = (v * h - 0.5).clamp(0.0, h - 1.0);
    let x0 = x.floor() as u32;
    let y0 = y.floor() as u32;
    let x1 = (x0 + 1).min(texture.width - 1);
    let y1 = (y0 + 1).min(texture.height - 1);
    let fx = x - x0 as f32;
    let fy = y - y0 as f32;
    let ch = texture.channels as usize;
    let at = |xx: u32, yy: u32, k: usize| {
        texture.data[(yy as usize * texture.width as usize + xx as usize) * ch + k.min(ch - 1)]
            as f32
    };
    let mut out = [0u8; 3];
    for k in 0..3 {
        let top = at(x0, y0, k) * (1.0 - fx) + at(x1, y0, k) * fx;
        let bot = at(x0, y1, k) * (1.0 - fx) + at(x1, y1, k) * fx;
        out[k] = (top * (1.0 - fy) + bot * fy).round().clamp(0.0, 255.0) as u8;
    }
    out
}

/// Rasterizes camera-frame triangles into `out` (z-tested against what is already there).
pub fn rasterize_into(
    k: &Intrinsics,
    vertices_camera_m: &[Vector3<f64>],
    faces: &[[u32; 3]],
    out: &mut Raster,
) {
    // Project once per vertex: (u, v, 1/z); NaN marks vertices that cannot be drawn.
    let projected: Vec<[f64; 3]> = vertices_camera_m
        .iter()
        .map(|p| {
            if p.z > NEAR_PLANE_M && p.x.is_finite() && p.y.is_finite() {
                let iz = 1.0 / p.z;
                [k.cx + k.fx * p.x * iz, k.cy + k.fy * p.y * iz, iz]
            } else {
                [f64::NAN; 3]
            }
        })
        .collect();
    rasterize_projected(&projected, faces, 0, out);
}

/// Rasterizes triangles whose vertices are already projected to `(u, v, 1/z)`.
/// Face ids written to the buffer are `face_offset + index`.
pub fn rasterize_projected(
    projected: &[[f64; 3]],
    faces: &[[u32; 3]],
    face_offset: u32,
    out: &mut Raster,
) {
    let w = out.width as i64;
    let h = out.height as i64;
    for (fi, f) in faces.iter().enumerate() {
        let p0 = projected[f[0] as usize];
        let p1 = projected[f[1] as usize];
        let p2 = projected[f[2] as usize];
        if p0[2].is_nan() || p1[2].is_nan() || p2[2].is_nan() {
            continue;
        }
        let area = (p1[0] - p0[0]) * (p2[1] - p0[1]) - (p2[0] - p0[0]) * (p1[1] - p0[1]);
        if !(area.abs() > 1e-12) {
            continue;
        }
        let umin = p0[0].min(p1[0]).min(p2[0]);
        let umax = p0[0].max(p1[0]).max(p2[0]);
        let vmin = p0[1].min(p1[1]).min(p2[1]);
        let vmax = p0[1].max(p1[1]).max(p2[1]);
        let c0 = ((umin - 0.5).ceil() as i64).max(0);
        let c1 = ((umax - 0.5).floor() as i64).min(w - 1);
        let r0 = ((vmin - 0.5).ceil() as i64).max(0);
        let r1 = ((vmax - 0.5).floor() as i64).min(h - 1);
        if c0 > c1 || r0 > r1 {
            continue;
        }
        let inv_area = 1.0 / area;
        // Barycentric b_i = E_i(p) / area with E_i affine in (px, py).
        let e0 = |px: f64, py: f64| {
            ((p2[0] - p1[0]) * (py - p1[1]) - (p2[1] - p1[1]) * (px - p1[0])) * inv_area
        };
        let e1 = |px: f64, py: f64| {
            ((p0[0] - p2[0]) * (py - p2[1]) - (p0[1] - p2[1]) * (px - p2[0])) * inv_area
        };
        let d0 = -(p2[1] - p1[1]) * inv_area;
        let d1 = -(p0[1] - p2[1]) * inv_area;
        let face_id = face_offset + fi as u32;
        // Each barycentric is affine along a row: b_k(c) = b_k(c0) + (c - c0) d_k. The
        // covered span of a row is where all three are >= 0, found in closed form.
        let d2 = -d0 - d1;
        for r in r0..=r1 {
            let py = r as f64 + 0.5;
            let px0 = c0 as f64 + 0.5;
            let s0 = e0(px0, py);
            let s1 = e1(px0, py);
            let s2 = 1.0 - s0 - s1;
            let (mut lo, mut hi) = (0.0f64, (c1 - c0) as f64);
            for (s, dk) in [(s0, d0), (s1, d1), (s2, d2)] {
                // s + t dk >= -eps for t in [lo, hi].
                let eps = 1e-12;
                if dk > 0.0 {
                    lo = lo.max(((-eps - s) / dk).ceil());
                } else if dk < 0.0 {
                    hi = hi.min(((-eps - s) / dk).floor());
                } else if s < -eps {
                    hi = -1.0;
                }
            }
            if lo > hi {
                continue;
            }
            let row = (r * w) as usize;
            let (t0, t1) = (lo as i64, hi as i64);
            let mut b0 = s0 + t0 as f64 * d0;
            let mut b1 = s1 + t0 as f64 * d1;
            let depth = &mut out.depth_m[row + (c0 + t0) as usize..=row + (c0 + t1) as usize];
            for (j, cur) in depth.iter_mut().enumerate() {
                let b2 = 1.0 - b0 - b1;
                let iz = b0 * p0[2] + b1 * p1[2] + b2 * p2[2];
                // Guard the rounding at span ends.
                if b0 >= -1e-9 && b1 >= -1e-9 && b2 >= -1e-9 && iz > 0.0 {
                    let z = (1.0 / iz) as f32;
                    if *cur == 0.0 || z < *cur {
                        *cur = z;
                        let idx = row + (c0 + t0) as usize + j;
                        out.face[idx] = face_id;
                        let s = 1.0 / iz;
                        out.bary[idx] = [
                            (b0 * p0[2] * s) as f32,
                            (b1 * p1[2] * s) as f32,
                            (b2 * p2[2] * s) as f32,
                        ];
                    }
                }
                b0 += d0;
                b1 += d1;
            }
        }
    }
}

/// Rasterizes a camera-frame mesh into a fresh buffer.
pub fn rasterize(k: &Intrinsics, mesh: &TriMesh) -> Raster {
    let mut out = Raster::new(k.width, k.height);
    rasterize_into(k, &mesh.vertices, &mesh.faces, &mut out);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A tilted plane n.p = d through a 4-vertex quad: every covered pixel centre's depth
    /// must equal the ray-plane intersection `d / (n . ray)`.
    #[test]
    fn tilted_plane_depth_is_exact_at_pixel_centres() {
        let k = Intrinsics::square(128, 100.0);
        let n = Vector3::new(0.3, -0.2, 1.0).normalize();
        let d = 50.0;
        let at = |u: f64, v: f64| {
            let ray = k.ray(u, v);
            ray * (d / n.dot(&ray))
        };
        let corners = [
            at(-10.0, -10.0),
            at(140.0, -10.0),
            at(-10.0, 140.0),
            at(140.0, 140.0),
        ];
        let mesh = TriMesh::new(corners.to_vec(), vec![[0, 1, 3], [0, 3, 2]]);
        let r = rasterize(&k, &mesh);
        assert_eq!(r.coverage(), 1.0);
        let mut worst = 0.0f64;
        for row in 0..128 {
            for col in 0..128 {
                let ray = k.ray(col as f64 + 0.5, row as f64 + 0.5);
                let expect = d / n.dot(&ray) * ray.z;
                let got = r.depth_m[(row * 128 + col) as usize] as f64;
                worst = worst.max((got - expect).abs() / expect);
            }
        }
        // f32 storage: relative error at the level of f32 epsilon.
        assert!(worst < 2e-7, "worst relative error {worst}");
    }

    #[test]
    fn edge_on_triangle_draws_nothing_and_no_nans() {
        let k = Intrinsics::square(64, 64.0);
        // A triangle in the plane x = 0 containing the optical axis: seen exactly edge-on.
        let edge_on = [
            Vector3::new(0.0, -5.0, 10.0),
            Vector3::new(0.0, 5.0, 10.0),
            Vector3::new(0.0, 0.0, 30.0),
        ];
        // A small fronto-parallel triangle behind it.
        let back = [
            Vector3::new(-3.0, -3.0, 40.0),
            Vector3::new(3.0, -3.0, 40.0),
            Vector3::new(0.0, 3.0, 40.0),
        ];
        let mut v = edge_on.to_vec();
        v.extend_from_slice(&back);
        let mesh = TriMesh::new(v, vec![[0, 1, 2], [3, 4, 5]]);
        let r = rasterize(&k, &mesh);
        assert!(r.depth_m.iter().all(|d| d.is_finite()));
        assert!(r.face.iter().all(|f| *f == NO_FACE || *f == 1));
        assert!(
            r.depth_m
                .iter()
                .filter(|d| **d > 0.0)
                .all(|d| (*d - 40.0).abs() < 1e-4)
        );
        assert!(r.coverage() > 0.0);
    }

    #[test]
    fn nearest_surface_wins_and_attributes_interpolate() {
        let k = Intrinsics::square(32, 32.0);
        let quad = |z: f64| {
            vec![
                Vector3::new(-z, -z, z),
                Vector3::new(z, -z, z),
                Vector3::new(-z, z, z),
                Vector3::new(z, z, z),
            ]
        };
        let mut v = quad(20.0);
        v.extend(quad(10.0));
        let faces = vec![[0, 1, 3], [0, 3, 2], [4, 5, 7], [4, 7, 6]];
        let mesh = TriMesh::new(v, faces.clone());
        let r = rasterize(&k, &mesh);
        assert!(r.depth_m.iter().all(|d| (*d - 10.0).abs() < 1e-5));
        let mut scores = vec![[0.0f32; classes::COUNT]; 8];
        for s in scores.iter_mut().skip(4) {
            s[classes::BUILDING as usize] = 1.0;
        }
        let labels = r.label_image(&faces, &scores);
        assert!(labels.data.iter().all(|l| *l == classes::BUILDING));
        let colors: Vec<[u8; 3]> = (0..8)
            .map(|i| if i < 4 { [0, 0, 0] } else { [200, 100, 50] })
            .collect();
        let img = r.color_image(&faces, &colors, [0, 0, 0]);
        assert_eq!(img.pixel(5, 5), &[200, 100, 50]);
    }
}
