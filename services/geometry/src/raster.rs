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
    /// the image (or at a NaN coordinate) or where nothing was drawn.
    pub fn depth_at(&self, u: f64, v: f64) -> Option<f64> {
        crate::image::depth_at_point(self.width, self.height, &self.depth_m, u, v)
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

/// Projects camera-frame vertices once: `(u, v, 1/z)`, NaN for a vertex that cannot be
/// drawn (at or before [`NEAR_PLANE_M`], or not finite).
fn project_vertices(k: &Intrinsics, vertices_camera_m: &[Vector3<f64>]) -> Vec<[f64; 3]> {
    vertices_camera_m
        .iter()
        .map(|p| {
            if p.z > NEAR_PLANE_M && p.x.is_finite() && p.y.is_finite() {
                let iz = 1.0 / p.z;
                [k.cx + k.fx * p.x * iz, k.cy + k.fy * p.y * iz, iz]
            } else {
                [f64::NAN; 3]
            }
        })
        .collect()
}

/// Rasterizes camera-frame triangles into `out` (z-tested against what is already there).
pub fn rasterize_into(
    k: &Intrinsics,
    vertices_camera_m: &[Vector3<f64>],
    faces: &[[u32; 3]],
    out: &mut Raster,
) {
    rasterize_projected(&project_vertices(k, vertices_camera_m), faces, 0, out);
}

/// One projected triangle's scan set-up, shared by [`rasterize_projected`] and
/// [`depths_at_pixels`] so both visit the same pixels with the same arithmetic.
struct ScanTriangle {
    p: [[f64; 3]; 3],
    inv_area: f64,
    /// The barycentrics' steps per column.
    d: [f64; 3],
    /// Pixel bounds (inclusive) of the triangle's bounding box within the image.
    c0: i64,
    c1: i64,
    r0: i64,
    r1: i64,
}

/// The covered columns of one row of a [`ScanTriangle`]: columns `c0 + t0 ..= c0 + t1`,
/// and the first two barycentrics at column `c0 + t0`.
struct RowSpan {
    t0: i64,
    t1: i64,
    b0: f64,
    b1: f64,
}

impl ScanTriangle {
    /// The set-up of face `f` over `projected` vertices; see [`ScanTriangle::new`].
    fn of_face(projected: &[[f64; 3]], f: &[u32; 3], w: i64, h: i64) -> Option<Self> {
        Self::new(
            projected[f[0] as usize],
            projected[f[1] as usize],
            projected[f[2] as usize],
            w,
            h,
        )
    }

    /// `None` for a triangle that draws nothing: a vertex that cannot be drawn, no
    /// projected area, or no pixel centre of a `w x h` image in its bounding box.
    fn new(p0: [f64; 3], p1: [f64; 3], p2: [f64; 3], w: i64, h: i64) -> Option<Self> {
        if p0[2].is_nan() || p1[2].is_nan() || p2[2].is_nan() {
            return None;
        }
        let area = (p1[0] - p0[0]) * (p2[1] - p0[1]) - (p2[0] - p0[0]) * (p1[1] - p0[1]);
        if !(area.abs() > 1e-12) {
            return None;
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
            return None;
        }
        let inv_area = 1.0 / area;
        let d0 = -(p2[1] - p1[1]) * inv_area;
        let d1 = -(p0[1] - p2[1]) * inv_area;
        Some(Self {
            p: [p0, p1, p2],
            inv_area,
            d: [d0, d1, -d0 - d1],
            c0,
            c1,
            r0,
            r1,
        })
    }

    /// Row `r`'s covered span. Barycentric `b_i = E_i(p) / area` with `E_i` affine in the
    /// pixel centre, so along a row `b_k(c) = b_k(c0) + (c - c0) d_k`, and the span where
    /// all three are >= 0 is found in closed form.
    fn row_span(&self, r: i64) -> Option<RowSpan> {
        let [p0, p1, p2] = self.p;
        let py = r as f64 + 0.5;
        let px = self.c0 as f64 + 0.5;
        let s0 = ((p2[0] - p1[0]) * (py - p1[1]) - (p2[1] - p1[1]) * (px - p1[0])) * self.inv_area;
        let s1 = ((p0[0] - p2[0]) * (py - p2[1]) - (p0[1] - p2[1]) * (px - p2[0])) * self.inv_area;
        let s2 = 1.0 - s0 - s1;
        let (mut lo, mut hi) = (0.0f64, (self.c1 - self.c0) as f64);
        for (s, dk) in [(s0, self.d[0]), (s1, self.d[1]), (s2, self.d[2])] {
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
            return None;
        }
        let (t0, t1) = (lo as i64, hi as i64);
        Some(RowSpan {
            t0,
            t1,
            b0: s0 + t0 as f64 * self.d[0],
            b1: s1 + t0 as f64 * self.d[1],
        })
    }

    /// `1/z` at a pixel with first barycentrics `b0, b1`, when the pixel is drawn (the
    /// span ends are rounded, so each pixel is checked again).
    #[inline(always)]
    fn inverse_depth(&self, b0: f64, b1: f64) -> Option<f64> {
        let b2 = 1.0 - b0 - b1;
        let iz = b0 * self.p[0][2] + b1 * self.p[1][2] + b2 * self.p[2][2];
        (b0 >= -1e-9 && b1 >= -1e-9 && b2 >= -1e-9 && iz > 0.0).then_some(iz)
    }
}

/// Draws projected triangles into the z-buffer `depth_m` (`width` x `height`, 0 where
/// nothing is drawn yet), faces in order; for every pixel where a face is now the nearest
/// surface, `nearer(pixel index, face index, triangle, b0, b1, 1/z)`. Inlined into each
/// caller, so that `nearer` is inlined into the pixel loop.
#[inline(always)]
fn scan_projected(
    projected: &[[f64; 3]],
    faces: &[[u32; 3]],
    width: u32,
    height: u32,
    depth_m: &mut [f32],
    mut nearer: impl FnMut(usize, u32, &ScanTriangle, f64, f64, f64),
) {
    let (w, h) = (width as i64, height as i64);
    for (fi, f) in faces.iter().enumerate() {
        let Some(tri) = ScanTriangle::of_face(projected, f, w, h) else {
            continue;
        };
        for r in tri.r0..=tri.r1 {
            let Some(span) = tri.row_span(r) else {
                continue;
            };
            let row = (r * w) as usize;
            let first = row + (tri.c0 + span.t0) as usize;
            let (mut b0, mut b1) = (span.b0, span.b1);
            let (d0, d1) = (tri.d[0], tri.d[1]);
            let depth = &mut depth_m[first..=row + (tri.c0 + span.t1) as usize];
            for (j, cur) in depth.iter_mut().enumerate() {
                if let Some(iz) = tri.inverse_depth(b0, b1) {
                    let z = (1.0 / iz) as f32;
                    if *cur == 0.0 || z < *cur {
                        *cur = z;
                        nearer(first + j, fi as u32, &tri, b0, b1, iz);
                    }
                }
                b0 += d0;
                b1 += d1;
            }
        }
    }
}

/// Rasterizes triangles whose vertices are already projected to `(u, v, 1/z)`.
/// Face ids written to the buffer are `face_offset + index`.
pub fn rasterize_projected(
    projected: &[[f64; 3]],
    faces: &[[u32; 3]],
    face_offset: u32,
    out: &mut Raster,
) {
    let (width, height) = (out.width, out.height);
    let (face, bary) = (&mut out.face, &mut out.bary);
    scan_projected(
        projected,
        faces,
        width,
        height,
        &mut out.depth_m,
        |idx, fi, tri, b0, b1, iz| {
            face[idx] = face_offset + fi;
            let [p0, p1, p2] = tri.p;
            let s = 1.0 / iz;
            let b2 = 1.0 - b0 - b1;
            bary[idx] = [
                (b0 * p0[2] * s) as f32,
                (b1 * p1[2] * s) as f32,
                (b2 * p2[2] * s) as f32,
            ];
        },
    );
}

/// The depth image of a camera-frame mesh: the same depths as [`rasterize`], without
/// the face ids and barycentrics.
pub fn rasterize_depth(k: &Intrinsics, mesh: &TriMesh) -> DepthImage {
    let mut out = DepthImage::empty_depth(k.width, k.height);
    let projected = project_vertices(k, &mesh.vertices);
    scan_projected(
        &projected,
        &mesh.faces,
        k.width,
        k.height,
        &mut out.data,
        |_, _, _, _, _, _| {},
    );
    out
}

/// The depth (metres) that [`rasterize`] would draw at the pixel containing each image
/// point `(u, v)`, `None` where it draws nothing or outside the image: the same value to
/// the bit, without drawing the other pixels. Each face visits only the rows and columns
/// of its span that hold a queried pixel, so a few thousand keypoints cost a small
/// fraction of a full raster.
pub fn depths_at_pixels(
    k: &Intrinsics,
    vertices_camera_m: &[Vector3<f64>],
    faces: &[[u32; 3]],
    points_px: &[(f64, f64)],
) -> Vec<Option<f64>> {
    let (w, h) = (k.width as i64, k.height as i64);
    // The queried pixels, each once, sorted by row then column; a row's entries are
    // `targets[row_start[r]..row_start[r + 1]]`.
    let mut pixel_of: Vec<Option<(i64, i64)>> = Vec::with_capacity(points_px.len());
    for &(u, v) in points_px {
        let (c, r) = (u.floor(), v.floor());
        pixel_of.push(
            (c >= 0.0 && r >= 0.0 && c < w as f64 && r < h as f64).then_some((r as i64, c as i64)),
        );
    }
    let mut targets: Vec<(i64, i64)> = pixel_of.iter().flatten().copied().collect();
    targets.sort_unstable();
    targets.dedup();
    let mut row_start = vec![0usize; h as usize + 1];
    for &(r, _) in &targets {
        row_start[r as usize + 1] += 1;
    }
    for r in 0..h as usize {
        row_start[r + 1] += row_start[r];
    }
    let mut depth = vec![0f32; targets.len()];
    let projected = project_vertices(k, vertices_camera_m);
    for f in faces {
        let Some(tri) = ScanTriangle::of_face(&projected, f, w, h) else {
            continue;
        };
        for r in tri.r0..=tri.r1 {
            let (lo, hi) = (row_start[r as usize], row_start[r as usize + 1]);
            let row = &targets[lo..hi];
            // Most rows of a small face hold no queried pixel within its bounding box:
            // those skip the span computation.
            let in_box = row.partition_point(|&(_, c)| c < tri.c0);
            if row.get(in_box).is_none_or(|&(_, c)| c > tri.c1) {
                continue;
            }
            let Some(span) = tri.row_span(r) else {
                continue;
            };
            let (first, last) = (tri.c0 + span.t0, tri.c0 + span.t1);
            let from = in_box + row[in_box..].partition_point(|&(_, c)| c < first);
            // The barycentrics are stepped column by column from the span's start, as
            // the full rasterizer does, so the sums round the same way.
            let (mut b0, mut b1, mut c) = (span.b0, span.b1, first);
            for (j, &(_, target_c)) in row.iter().enumerate().skip(from) {
                if target_c > last {
                    break;
                }
                while c < target_c {
                    b0 += tri.d[0];
                    b1 += tri.d[1];
                    c += 1;
                }
                if let Some(iz) = tri.inverse_depth(b0, b1) {
                    let z = (1.0 / iz) as f32;
                    let cur = &mut depth[lo + j];
                    if *cur == 0.0 || z < *cur {
                        *cur = z;
                    }
                }
            }
        }
    }
    pixel_of
        .iter()
        .map(|px| {
            let px = (*px)?;
            let i = targets.binary_search(&px).ok()?;
            (depth[i] > 0.0).then_some(depth[i] as f64)
        })
        .collect()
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

    /// The keypoint-only and the depth-only rasterizer must return exactly what the full
    /// raster draws: on a folded, self-overlapping grid (a refinement gone wrong), with
    /// vertices behind the near plane, queried at every pixel centre, at random sub-pixel
    /// points, at duplicates and outside the image.
    #[test]
    fn depths_at_pixels_equal_the_full_raster_to_the_bit() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let k = Intrinsics {
            fx: 90.0,
            fy: 80.0,
            cx: 61.3,
            cy: 47.9,
            width: 120,
            height: 96,
        };
        let n = 12;
        let mut vertices = Vec::new();
        for r in 0..n {
            for c in 0..n {
                let u = -10.0 + 140.0 * c as f64 / (n - 1) as f64 + rng.random_range(-9.0..9.0);
                let v = -10.0 + 116.0 * r as f64 / (n - 1) as f64 + rng.random_range(-9.0..9.0);
                let z = if rng.random_bool(0.03) {
                    -1.0
                } else {
                    rng.random_range(20.0..40.0)
                };
                vertices.push(Vector3::new(
                    (u - k.cx) / k.fx * z,
                    (v - k.cy) / k.fy * z,
                    z,
                ));
            }
        }
        let mut faces = Vec::new();
        for r in 0..n - 1 {
            for c in 0..n - 1 {
                let i = (r * n + c) as u32;
                let n = n as u32;
                faces.push([i, i + 1, i + n + 1]);
                faces.push([i, i + n + 1, i + n]);
            }
        }
        // Large overlapping triangles across the grid, in both windings.
        for _ in 0..6 {
            let base = vertices.len() as u32;
            for _ in 0..3 {
                let (u, v, z) = (
                    rng.random_range(-20.0..140.0),
                    rng.random_range(-20.0..116.0),
                    rng.random_range(15.0..45.0),
                );
                vertices.push(Vector3::new(
                    (u - k.cx) / k.fx * z,
                    (v - k.cy) / k.fy * z,
                    z,
                ));
            }
            faces.push([base, base + 1, base + 2]);
        }
        let mesh = TriMesh::new(vertices, faces);
        let full = rasterize(&k, &mesh);
        // The depth-only raster is the full one's depth image.
        assert_eq!(rasterize_depth(&k, &mesh).data, full.depth_m);
        let mut points: Vec<(f64, f64)> = (0..k.height)
            .flat_map(|r| (0..k.width).map(move |c| (c as f64 + 0.5, r as f64 + 0.5)))
            .collect();
        for _ in 0..3000 {
            points.push((rng.random_range(-5.0..125.0), rng.random_range(-5.0..101.0)));
        }
        points.push((3.2, 4.9));
        points.push((3.7, 4.1));
        points.push((f64::NAN, 2.0));
        let got = depths_at_pixels(&k, &mesh.vertices, &mesh.faces, &points);
        assert_eq!(got.len(), points.len());
        let mut drawn = 0;
        for (&(u, v), g) in points.iter().zip(&got) {
            let expect = full.depth_at(u, v);
            assert_eq!(
                g.map(f64::to_bits),
                expect.map(f64::to_bits),
                "at ({u}, {v})"
            );
            drawn += usize::from(g.is_some());
        }
        // The case is not vacuous: most pixels are drawn, some are not.
        assert!(drawn > points.len() / 2 && drawn < points.len(), "{drawn}");
    }
}
