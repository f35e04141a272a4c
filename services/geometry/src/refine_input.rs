//! The input tensors of the learned refinement network (contract `terrainmesh-refine/3`).
//!
//! One function, [`build_refine_input`], makes them, and both sides use it: the workers
//! before every inference and `terrainmesh dataset export-training` for the PyTorch
//! trainer, so training and inference cannot drift apart.
//!
//! Geometry enters and leaves the network in units of the keyframe's **depth scale**
//! `scale_m`, the median depth of its sparse points ([`depth_scale_m`]): the rendered
//! depth channel and the vertices are divided by it and the network's offsets are
//! multiplied by it. A keyframe seen from `s` times as high (every depth and sigma
//! times `s`, same image) therefore gives the network exactly the same tensors and gets
//! offsets `s` times as large: the refinement is scale-equivariant by construction, and
//! a model trained at 100 m means the same thing at 35 m.
//!
//! Channels of `image` (`[7, S, S]`, row-major, float32):
//! 0-2. RGB / 255;
//! 3. the initialized mesh's rendered depth divided by `scale_m`, 0 where it draws
//!    nothing;
//! 4. the Euclidean distance (in full-resolution pixels) to the nearest sparse point,
//!    divided by 20 and clamped to [0, 2] (REFERENCE.md);
//! 5. confidence: the relative depth standard deviation `sigma_m / depth_m` of the
//!    nearest sparse point, times [`SIGMA_CHANNEL_GAIN`], clamped to [0, 2]; the
//!    constant [`SIGMA_UNKNOWN`] (-1) everywhere when the keyframe carries no sigmas;
//! 6. disagreement: the nearest sparse point's depth minus the initialized mesh's
//!    rendered depth at that point's pixel, divided by `scale_m`, times
//!    [`RESIDUAL_CHANNEL_GAIN`], clamped to +-[`RESIDUAL_CLAMP`] (0 for a point the mesh
//!    does not cover). It tells the network where the smooth initialization left its
//!    own points (a roof edge it rounded off, an outlier it bent towards), which the
//!    rendered depth and the EDT alone do not: the network never sees the points'
//!    depths otherwise.
//!
//! Channels 0-4 are computed at the keyframe's resolution and then resampled to `S x S`
//! bilinearly at the output pixel centres (for 512 -> 256 that is the 2x2 mean); channels
//! 5 and 6 are made at `S x S` directly (nearest point by two-pass propagation).
//! `camera` holds the intrinsics normalized by the image size, `[fx/W, fy/H, cx/W, cy/H]`:
//! the network projects a camera-frame vertex to `u = fx/W * X/Z + cx/W` in [0, 1] of the
//! image width (pixel centres at `(c + 0.5) / W`), and likewise `v`; projection does not
//! depend on the depth scale.

use crate::edt::squared_edt_within;
use crate::init::validate_sigmas;
use crate::raster::rasterize_depth;
use crate::{DepthImage, GeometryError, Image, Intrinsics, SparsePoint, TriMesh};

/// The contract name written into (and checked against) the model's metadata.
pub const CONTRACT: &str = "terrainmesh-refine/3";
/// Input channels.
pub const CHANNELS: usize = 7;
/// EDT scaling: pixels are divided by this, then clamped to [`EDT_CLAMP`].
pub const EDT_DIVISOR_PX: f32 = 20.0;
pub const EDT_CLAMP: f32 = 2.0;
/// Relative sigma (sigma / depth) is multiplied by this in channel 5 (0.02 -> 1.0).
pub const SIGMA_CHANNEL_GAIN: f32 = 50.0;
pub const SIGMA_CLAMP: f32 = 2.0;
/// Channel 5 when the keyframe carries no per-point sigma.
pub const SIGMA_UNKNOWN: f32 = -1.0;
/// Relative depth residual (point minus init mesh, over `scale_m`) is multiplied by this
/// in channel 6 (a point 10 % of the depth scale behind the mesh -> 1.0).
pub const RESIDUAL_CHANNEL_GAIN: f32 = 10.0;
pub const RESIDUAL_CLAMP: f32 = 3.0;

/// The network input of one keyframe.
#[derive(Debug, Clone, PartialEq)]
pub struct RefineInput {
    /// Side `S` of the square network input.
    pub size: u32,
    /// `[7, S, S]` row-major.
    pub image: Vec<f32>,
    /// `[V, 3]`: the initialized mesh's vertices, camera frame, in units of `scale_m`.
    pub vertices_scaled: Vec<f32>,
    /// `[fx/W, fy/H, cx/W, cy/H]`.
    pub camera: [f32; 4],
    /// The keyframe's depth scale, metres: the network's offsets are multiplied by it.
    pub scale_m: f64,
}

/// A mesh's vertices as the networks take them: `[V, 3]` row-major, camera frame, in
/// units of the keyframe's depth scale `scale_m`.
pub fn vertices_scaled(mesh: &TriMesh, scale_m: f64) -> Vec<f32> {
    mesh.vertices
        .iter()
        .flat_map(|v| {
            [
                (v.x / scale_m) as f32,
                (v.y / scale_m) as f32,
                (v.z / scale_m) as f32,
            ]
        })
        .collect()
}

/// The depth scale of a keyframe: the median depth of its sparse points, metres (the
/// upper median for an even count). Robust to a minority of outliers.
pub fn depth_scale_m(points: &[SparsePoint]) -> Result<f64, GeometryError> {
    if points.is_empty() {
        return Err(GeometryError::NoSparsePoints);
    }
    let mut d: Vec<f64> = Vec::with_capacity(points.len());
    for (index, p) in points.iter().enumerate() {
        if !(p.depth_m.is_finite() && p.depth_m > 0.0) {
            return Err(GeometryError::BadDepth {
                index,
                depth_m: p.depth_m,
            });
        }
        d.push(p.depth_m);
    }
    d.sort_by(f64::total_cmp);
    Ok(d[d.len() / 2])
}

/// Resamples a one-channel `w x h` plane to `s x s` (bilinear at output pixel centres,
/// edge-clamped) into `out`.
fn resample_into(src: &[f32], w: usize, h: usize, s: usize, out: &mut [f32]) {
    resample_with(|i| src[i], w, h, s, out);
}

/// [`resample_into`] over any source plane (`at(row * w + col)`), so an interleaved image
/// is read in place. The taps depend on the column or the row only, so they are computed
/// once per output column and row; the arithmetic per pixel is unchanged.
fn resample_with(at: impl Fn(usize) -> f32, w: usize, h: usize, s: usize, out: &mut [f32]) {
    let tap = |x: f64, n: usize| -> (usize, usize, f32) {
        let x = x.clamp(0.0, (n - 1) as f64);
        let x0 = x.floor() as usize;
        let x1 = (x0 + 1).min(n - 1);
        (x0, x1, (x - x0 as f64) as f32)
    };
    let sx = w as f64 / s as f64;
    let sy = h as f64 / s as f64;
    let columns: Vec<(usize, usize, f32)> = (0..s)
        .map(|c| tap((c as f64 + 0.5) * sx - 0.5, w))
        .collect();
    for (r, row) in out.chunks_exact_mut(s).take(s).enumerate() {
        let (y0, y1, fy) = tap((r as f64 + 0.5) * sy - 0.5, h);
        let (top_row, bottom_row) = (y0 * w, y1 * w);
        for (dst, &(x0, x1, fx)) in row.iter_mut().zip(&columns) {
            let top = at(top_row + x0) * (1.0 - fx) + at(top_row + x1) * fx;
            let bottom = at(bottom_row + x0) * (1.0 - fx) + at(bottom_row + x1) * fx;
            *dst = top * (1.0 - fy) + bottom * fy;
        }
    }
}

/// Per output pixel (`s x s` over a `w x h` image), the index of the nearest point:
/// seeds at the points' output pixels, then forward and backward raster passes that
/// take a neighbour's nearest point when it is closer (Danielsson's 8SSEDT order;
/// exact almost everywhere, otherwise within a pixel or so of the nearest).
fn nearest_point_index(points: &[SparsePoint], w: usize, h: usize, s: usize) -> Vec<u32> {
    const NONE: u32 = u32::MAX;
    let (fx, fy) = (s as f64 / w as f64, s as f64 / h as f64);
    let pos: Vec<(f64, f64)> = points.iter().map(|p| (p.u * fx, p.v * fy)).collect();
    let mut nearest = vec![NONE; s * s];
    let dist2 = |i: u32, r: usize, c: usize| {
        let (x, y) = pos[i as usize];
        let (dx, dy) = (x - (c as f64 + 0.5), y - (r as f64 + 0.5));
        dx * dx + dy * dy
    };
    for (i, (x, y)) in pos.iter().enumerate() {
        let (c, r) = (x.floor(), y.floor());
        if c >= 0.0 && r >= 0.0 && (c as usize) < s && (r as usize) < s {
            let k = r as usize * s + c as usize;
            if nearest[k] == NONE
                || dist2(i as u32, r as usize, c as usize)
                    < dist2(nearest[k], r as usize, c as usize)
            {
                nearest[k] = i as u32;
            }
        }
    }
    let relax = |nearest: &mut Vec<u32>, r: usize, c: usize, nr: isize, nc: isize| {
        if nr < 0 || nc < 0 || nr as usize >= s || nc as usize >= s {
            return;
        }
        let cand = nearest[nr as usize * s + nc as usize];
        let k = r * s + c;
        // Most neighbours share the pixel's nearest point: nothing to compare.
        if cand == NONE || cand == nearest[k] {
            return;
        }
        if nearest[k] == NONE || dist2(cand, r, c) < dist2(nearest[k], r, c) {
            nearest[k] = cand;
        }
    };
    // 8SSEDT order: each row top to bottom, left to right from the row above and the
    // left, then right to left; then bottom to top mirrored.
    for r in 0..s {
        for c in 0..s {
            let (ri, ci) = (r as isize, c as isize);
            for (dr, dc) in [(-1, -1), (-1, 0), (-1, 1), (0, -1)] {
                relax(&mut nearest, r, c, ri + dr, ci + dc);
            }
        }
        for c in (0..s).rev() {
            relax(&mut nearest, r, c, r as isize, c as isize + 1);
        }
    }
    for r in (0..s).rev() {
        for c in (0..s).rev() {
            let (ri, ci) = (r as isize, c as isize);
            for (dr, dc) in [(1, 1), (1, 0), (1, -1), (0, 1)] {
                relax(&mut nearest, r, c, ri + dr, ci + dc);
            }
        }
        for c in 0..s {
            relax(&mut nearest, r, c, r as isize, c as isize - 1);
        }
    }
    nearest
}

/// Builds the network input for a keyframe: its RGB image, its initialized mesh (camera
/// frame, metres), its sparse points and, when the keyframe has them, the points' depth
/// standard deviations (metres), at network input side `size`.
pub fn build_refine_input(
    k: &Intrinsics,
    rgb: &Image<u8>,
    init_mesh: &TriMesh,
    points: &[SparsePoint],
    sigma_m: Option<&[f64]>,
    size: u32,
) -> Result<RefineInput, GeometryError> {
    build_refine_input_in(
        k,
        rgb,
        init_mesh,
        &rasterize_depth(k, init_mesh),
        points,
        sigma_m,
        size,
    )
}

/// [`build_refine_input`] with the initialized mesh already rasterized (`init_raster`,
/// [`rasterize_depth`] of `init_mesh` with `k`), so a worker that also needs the raster
/// for the guard draws the mesh once.
pub fn build_refine_input_in(
    k: &Intrinsics,
    rgb: &Image<u8>,
    init_mesh: &TriMesh,
    init_raster: &DepthImage,
    points: &[SparsePoint],
    sigma_m: Option<&[f64]>,
    size: u32,
) -> Result<RefineInput, GeometryError> {
    let (w, h) = (k.width as usize, k.height as usize);
    if init_raster.width != k.width || init_raster.height != k.height {
        return Err(GeometryError::Mismatch(
            "refinement input",
            format!(
                "init raster is {}x{}, camera expects {}x{}",
                init_raster.width, init_raster.height, k.width, k.height
            ),
        ));
    }
    if rgb.width != k.width || rgb.height != k.height || rgb.channels != 3 {
        return Err(GeometryError::Mismatch(
            "refinement input",
            format!(
                "image is {}x{}x{}, camera expects {}x{}x3",
                rgb.width, rgb.height, rgb.channels, k.width, k.height
            ),
        ));
    }
    if size == 0 {
        return Err(GeometryError::Mismatch(
            "refinement input",
            "network input size must be positive".into(),
        ));
    }
    let scale_m = depth_scale_m(points)?;
    if let Some(sig) = sigma_m {
        validate_sigmas(points, sig)?;
    }
    let s = size as usize;
    let plane = s * s;
    let mut image = vec![0f32; CHANNELS * plane];
    for ch in 0..3 {
        let at = |i: usize| rgb.data[i * 3 + ch] as f32 / 255.0;
        resample_with(at, w, h, s, &mut image[ch * plane..(ch + 1) * plane]);
    }
    let mut channel = vec![0f32; w * h];
    for (dst, d) in channel.iter_mut().zip(&init_raster.data) {
        *dst = (*d as f64 / scale_m) as f32;
    }
    resample_into(&channel, w, h, s, &mut image[3 * plane..4 * plane]);
    let mut seeds = vec![false; w * h];
    for p in points {
        let (c, r) = (p.u.floor(), p.v.floor());
        if c >= 0.0 && r >= 0.0 && (c as usize) < w && (r as usize) < h {
            seeds[r as usize * w + c as usize] = true;
        }
    }
    // Distances of EDT_DIVISOR_PX * EDT_CLAMP pixels or more all clamp to EDT_CLAMP, so
    // only the nearer ones need to be exact.
    let limit_px = (EDT_DIVISOR_PX * EDT_CLAMP) as f64;
    for (dst, d2) in channel
        .iter_mut()
        .zip(squared_edt_within(&seeds, w, h, limit_px))
    {
        *dst = (d2.sqrt() as f32 / EDT_DIVISOR_PX).clamp(0.0, EDT_CLAMP);
    }
    resample_into(&channel, w, h, s, &mut image[4 * plane..5 * plane]);
    let nearest = nearest_point_index(points, w, h, s);
    let (sigma_plane, residual_plane) = image[5 * plane..].split_at_mut(plane);
    match sigma_m {
        None => sigma_plane.fill(SIGMA_UNKNOWN),
        Some(sig) => {
            let rel: Vec<f32> = points
                .iter()
                .zip(sig)
                .map(|(p, s)| ((s / p.depth_m) as f32 * SIGMA_CHANNEL_GAIN).clamp(0.0, SIGMA_CLAMP))
                .collect();
            for (dst, i) in sigma_plane.iter_mut().zip(&nearest) {
                *dst = rel.get(*i as usize).copied().unwrap_or(SIGMA_UNKNOWN);
            }
        }
    }
    let residual: Vec<f32> = points
        .iter()
        .map(|p| match init_raster.depth_at(p.u, p.v) {
            Some(mesh_m) => (((p.depth_m - mesh_m) / scale_m) as f32 * RESIDUAL_CHANNEL_GAIN)
                .clamp(-RESIDUAL_CLAMP, RESIDUAL_CLAMP),
            None => 0.0,
        })
        .collect();
    for (dst, i) in residual_plane.iter_mut().zip(&nearest) {
        *dst = residual.get(*i as usize).copied().unwrap_or(0.0);
    }
    let vertices_scaled = vertices_scaled(init_mesh, scale_m);
    Ok(RefineInput {
        size,
        image,
        vertices_scaled,
        camera: [
            (k.fx / k.width as f64) as f32,
            (k.fy / k.height as f64) as f32,
            (k.cx / k.width as f64) as f32,
            (k.cy / k.height as f64) as f32,
        ],
        scale_m,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reconstruct::{Method, Reconstructor};

    #[test]
    fn halving_is_the_two_by_two_mean() {
        let src: Vec<f32> = (0..16).map(|i| i as f32).collect();
        let mut out = vec![0f32; 4];
        resample_into(&src, 4, 4, 2, &mut out);
        // Block (0,0) holds 0, 1, 4, 5.
        assert_eq!(out, vec![2.5, 4.5, 10.5, 12.5]);
    }

    /// The RGB planes read the interleaved image in place: each plane of a half-size input
    /// is its own channel's 2x2 block means (hand formula), so no channel is mixed up.
    #[test]
    fn rgb_planes_are_each_channels_block_means() {
        let k = Intrinsics::square(8, 8.0);
        let mut rgb = Image::filled(8, 8, 3, 0u8);
        let value = |x: usize, y: usize, ch: usize| [10 * x, 20 * y, 3 * (x + y) + 1][ch] as u8;
        for y in 0..8 {
            for x in 0..8 {
                for ch in 0..3 {
                    rgb.data[(y * 8 + x) * 3 + ch] = value(x, y, ch);
                }
            }
        }
        let points: Vec<SparsePoint> = (0..8)
            .map(|i| SparsePoint::at_pixel(i, (i * 3) % 8, 10.0))
            .collect();
        let mesh = Reconstructor::new()
            .run(Method::Init { grid_n: 3 }, &k, &points)
            .expect("init");
        let input = build_refine_input(&k, &rgb, &mesh, &points, None, 4).expect("input");
        for ch in 0..3 {
            for r in 0..4 {
                for c in 0..4 {
                    let sum: f32 = [(0, 0), (1, 0), (0, 1), (1, 1)]
                        .iter()
                        .map(|&(dx, dy)| value(2 * c + dx, 2 * r + dy, ch) as f32 / 255.0)
                        .sum();
                    let got = input.image[ch * 16 + r * 4 + c];
                    assert!((got - sum / 4.0).abs() < 1e-6, "ch {ch} ({r}, {c}): {got}");
                }
            }
        }
    }

    fn flat_frame() -> (Intrinsics, Image<u8>, Vec<SparsePoint>) {
        let k = Intrinsics::square(64, 64.0);
        let rgb = Image::filled(64, 64, 3, 51u8);
        // A flat plane 80 m away: every sparse point and the init mesh sit at 80 m.
        let points: Vec<SparsePoint> = (0..40)
            .map(|i| SparsePoint::at_pixel((i * 7) % 64, (i * 13) % 64, 80.0))
            .collect();
        (k, rgb, points)
    }

    #[test]
    fn channels_follow_the_contract() {
        let (k, rgb, points) = flat_frame();
        let mesh = Reconstructor::new()
            .run(Method::Init { grid_n: 8 }, &k, &points)
            .expect("init");
        let input = build_refine_input(&k, &rgb, &mesh, &points, None, 32).expect("input");
        let plane = 32 * 32;
        assert_eq!(input.image.len(), CHANNELS * plane);
        assert_eq!(input.scale_m, 80.0);
        assert!(
            input.image[..3 * plane]
                .iter()
                .all(|v| (v - 0.2).abs() < 1e-6)
        );
        assert!(
            input.image[3 * plane..4 * plane]
                .iter()
                .all(|v| (v - 1.0).abs() < 1e-5),
            "rendered depth in units of the depth scale"
        );
        let edt = &input.image[4 * plane..5 * plane];
        assert!(edt.iter().all(|v| (0.0..=EDT_CLAMP).contains(v)));
        assert!(edt.iter().any(|v| *v > 0.05));
        assert!(
            input.image[5 * plane..6 * plane]
                .iter()
                .all(|v| *v == SIGMA_UNKNOWN)
        );
        assert!(
            input.image[6 * plane..].iter().all(|v| v.abs() < 1e-4),
            "every point lies on the flat init mesh"
        );
        assert_eq!(input.vertices_scaled.len(), 64 * 3);
        assert!(
            input
                .vertices_scaled
                .chunks_exact(3)
                .all(|v| (v[2] - 1.0).abs() < 1e-6)
        );
        assert_eq!(input.camera, [1.0, 1.0, 0.5, 0.5]);
        let bad = Image::filled(32, 64, 3, 0u8);
        assert!(build_refine_input(&k, &bad, &mesh, &points, None, 32).is_err());
        // With the init raster given, the same tensor; a raster of another size is refused.
        let raster = rasterize_depth(&k, &mesh);
        assert_eq!(
            build_refine_input_in(&k, &rgb, &mesh, &raster, &points, None, 32).expect("input"),
            input
        );
        let small = DepthImage::empty_depth(32, 32);
        assert!(build_refine_input_in(&k, &rgb, &mesh, &small, &points, None, 32).is_err());
        let short = vec![1.0; 3];
        assert!(build_refine_input(&k, &rgb, &mesh, &points, Some(&short), 32).is_err());
    }

    /// Channel 5 holds each output pixel's nearest point's relative sigma.
    #[test]
    fn sigma_channel_is_the_nearest_points_relative_sigma() {
        let k = Intrinsics::square(64, 64.0);
        let rgb = Image::filled(64, 64, 3, 0u8);
        // Left half: a point at 50 m with sigma 0.5 m; right half: 100 m, sigma 3 m.
        let points = vec![
            SparsePoint::at_pixel(32, 8, 50.0),
            SparsePoint::at_pixel(32, 56, 100.0),
        ];
        let sigma = vec![0.5, 3.0];
        let mesh = Reconstructor::new()
            .run(Method::Init { grid_n: 4 }, &k, &points)
            .expect("init");
        let input = build_refine_input(&k, &rgb, &mesh, &points, Some(&sigma), 16).expect("input");
        let ch = &input.image[5 * 256..6 * 256];
        for r in 0..16 {
            for c in 0..16 {
                let want = if c < 8 {
                    0.01 * SIGMA_CHANNEL_GAIN
                } else {
                    0.03 * SIGMA_CHANNEL_GAIN
                };
                assert!(
                    (ch[r * 16 + c] - want).abs() < 1e-6,
                    "({r},{c}) {}",
                    ch[r * 16 + c]
                );
            }
        }
        // Brute force on a Fibonacci lattice (spread points, like bucketed keypoints):
        // propagation finds the nearest point almost always, and is never far off. (Two
        // points in one output pixel keep one seed; the other's cell goes to its
        // neighbour, at most a pixel or so further.)
        let pts: Vec<SparsePoint> = (0..60)
            .map(|i| SparsePoint {
                u: 64.0 * (i as f64 * 0.618_033_988_75).fract(),
                v: 64.0 * (i as f64 + 0.5) / 60.0,
                depth_m: 10.0,
            })
            .collect();
        let near = nearest_point_index(&pts, 64, 64, 32);
        let mut worse = 0;
        for r in 0..32 {
            for c in 0..32 {
                let d = |i: usize| {
                    let (x, y) = (
                        pts[i].u / 2.0 - c as f64 - 0.5,
                        pts[i].v / 2.0 - r as f64 - 0.5,
                    );
                    x * x + y * y
                };
                let best = (0..pts.len()).map(d).fold(f64::INFINITY, f64::min);
                let got = d(near[r * 32 + c] as usize);
                assert!(got.sqrt() <= best.sqrt() + 1.5, "({r},{c}) {got} vs {best}");
                worse += (got > best + 1e-9) as usize;
            }
        }
        assert!(
            worse < 1024 / 50,
            "{worse} of 1024 pixels not at the nearest point"
        );
    }

    /// Channel 6 holds the nearest point's depth minus the init mesh's, relative to the
    /// depth scale: checked against the rasterized mesh by hand, and an outlier shows up
    /// with its sign in its own cell only.
    #[test]
    fn residual_channel_is_the_nearest_points_disagreement_with_init() {
        let k = Intrinsics::square(64, 64.0);
        let rgb = Image::filled(64, 64, 3, 0u8);
        // A plane at 80 m, sampled on a regular lattice, and one point 12 m too far.
        let mut points: Vec<SparsePoint> = (0..8)
            .flat_map(|r| (0..8).map(move |c| SparsePoint::at_pixel(4 + 8 * r, 4 + 8 * c, 80.0)))
            .collect();
        let outlier = 27;
        points[outlier].depth_m = 92.0;
        let mesh = Reconstructor::new()
            .run(Method::Init { grid_n: 8 }, &k, &points)
            .expect("init");
        let input = build_refine_input(&k, &rgb, &mesh, &points, None, 64).expect("input");
        let ch = &input.image[6 * 4096..];
        let raster = rasterize_depth(&k, &mesh);
        let scale = input.scale_m;
        assert_eq!(scale, 80.0);
        for (i, p) in points.iter().enumerate() {
            let px = p.v.floor() as usize * 64 + p.u.floor() as usize;
            let want =
                ((p.depth_m - raster.data[px] as f64) / scale) as f32 * RESIDUAL_CHANNEL_GAIN;
            assert!(
                (ch[px] - want.clamp(-RESIDUAL_CLAMP, RESIDUAL_CLAMP)).abs() < 1e-5,
                "point {i}: {} vs {want}",
                ch[px]
            );
        }
        let at = |i: usize| ch[points[i].v.floor() as usize * 64 + points[i].u.floor() as usize];
        // The smooth init is pulled towards the outlier but stays in front of it; its
        // neighbours end up behind the mesh (negative).
        assert!(at(outlier) > 0.3, "outlier residual {}", at(outlier));
        assert!(at(outlier - 1) < 0.0 && at(outlier + 1) < 0.0);
        assert!(
            at(0).abs() < 0.05,
            "a far point is barely affected: {}",
            at(0)
        );
    }

    /// The property the contract is built for: the same scene `s` times farther (depths
    /// and sigmas times `s`, same image) gives the same network tensors, with `scale_m`
    /// times `s`.
    #[test]
    fn inputs_are_scale_free() {
        let k = Intrinsics::square(64, 64.0);
        let mut rgb = Image::filled(64, 64, 3, 0u8);
        for (i, v) in rgb.data.iter_mut().enumerate() {
            *v = (i * 31 % 251) as u8;
        }
        let points: Vec<SparsePoint> = (0..90)
            .map(|i| {
                let (r, c) = ((i * 7) % 64, (i * 13) % 64);
                SparsePoint::at_pixel(r, c, 40.0 + 8.0 * (c as f64 / 9.0).sin() + r as f64 * 0.2)
            })
            .collect();
        let sigma: Vec<f64> = points
            .iter()
            .map(|p| 2.5e-4 * p.depth_m * p.depth_m)
            .collect();
        let rec = Reconstructor::new();
        let m = Method::Init { grid_n: 8 };
        for factor in [0.35, 2.0, 3.7] {
            let far: Vec<SparsePoint> = points
                .iter()
                .map(|p| SparsePoint {
                    depth_m: p.depth_m * factor,
                    ..*p
                })
                .collect();
            let far_sigma: Vec<f64> = sigma.iter().map(|s| s * factor).collect();
            let a_mesh = rec
                .run_with_sigma(m, &k, &points, Some(&sigma))
                .expect("init");
            let b_mesh = rec
                .run_with_sigma(m, &k, &far, Some(&far_sigma))
                .expect("init");
            for (a, b) in a_mesh.vertices.iter().zip(&b_mesh.vertices) {
                assert!(
                    (a * factor - b).norm() < 1e-9 * b.norm(),
                    "init is not scale-equivariant"
                );
            }
            let a =
                build_refine_input(&k, &rgb, &a_mesh, &points, Some(&sigma), 32).expect("input");
            let b =
                build_refine_input(&k, &rgb, &b_mesh, &far, Some(&far_sigma), 32).expect("input");
            assert!((b.scale_m - a.scale_m * factor).abs() < 1e-9 * b.scale_m);
            let max_diff = a
                .image
                .iter()
                .zip(&b.image)
                .chain(a.vertices_scaled.iter().zip(&b.vertices_scaled))
                .map(|(x, y)| (x - y).abs())
                .fold(0f32, f32::max);
            assert!(
                max_diff < 1e-5,
                "factor {factor}: tensors differ by {max_diff}"
            );
            assert_eq!(a.camera, b.camera);
        }
    }
}
