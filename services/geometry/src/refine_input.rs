//! The input tensors of the learned refinement network (contract `terrainmesh-refine/1`).
//!
//! One function, [`build_refine_input`], makes them, and both sides use it: the workers
//! before every inference and `terrainmesh dataset export-training` for the PyTorch
//! trainer, so training and inference cannot drift apart.
//!
//! Channels of `image` (`[5, S, S]`, row-major, float32), following REFERENCE.md:
//! 0-2. RGB / 255;
//! 3. the initialized mesh's rendered depth in kilometres (metres / 1000), 0 where it
//!    draws nothing;
//! 4. the Euclidean distance (in full-resolution pixels) to the nearest sparse point,
//!    divided by 20 and clamped to [0, 2].
//!
//! Every channel is computed at the keyframe's resolution and then resampled to `S x S`
//! bilinearly at the output pixel centres (for 512 -> 256 that is the 2x2 mean).
//! `camera` holds the intrinsics normalized by the image size, `[fx/W, fy/H, cx/W, cy/H]`:
//! the network projects a camera-frame vertex to `u = fx/W * X/Z + cx/W` in [0, 1] of the
//! image width (pixel centres at `(c + 0.5) / W`), and likewise `v`.

use crate::edt::squared_edt;
use crate::raster::rasterize;
use crate::{GeometryError, Image, Intrinsics, SparsePoint, TriMesh};

/// The contract name written into (and checked against) the model's metadata.
pub const CONTRACT: &str = "terrainmesh-refine/1";
/// Input channels.
pub const CHANNELS: usize = 5;
/// EDT scaling: pixels are divided by this, then clamped to [`EDT_CLAMP`].
pub const EDT_DIVISOR_PX: f32 = 20.0;
pub const EDT_CLAMP: f32 = 2.0;
/// Rendered depth is given to the network in kilometres.
pub const DEPTH_SCALE_PER_M: f32 = 1e-3;

/// The network input of one keyframe.
#[derive(Debug, Clone, PartialEq)]
pub struct RefineInput {
    /// Side `S` of the square network input.
    pub size: u32,
    /// `[5, S, S]` row-major.
    pub image: Vec<f32>,
    /// `[V, 3]`: the initialized mesh's vertices, camera frame, metres.
    pub vertices_camera_m: Vec<f32>,
    /// `[fx/W, fy/H, cx/W, cy/H]`.
    pub camera: [f32; 4],
}

/// Resamples a one-channel `w x h` plane to `s x s` (bilinear at output pixel centres,
/// edge-clamped) into `out`.
fn resample_into(src: &[f32], w: usize, h: usize, s: usize, out: &mut [f32]) {
    let sx = w as f64 / s as f64;
    let sy = h as f64 / s as f64;
    let tap = |x: f64, n: usize| -> (usize, usize, f32) {
        let x = x.clamp(0.0, (n - 1) as f64);
        let x0 = x.floor() as usize;
        let x1 = (x0 + 1).min(n - 1);
        (x0, x1, (x - x0 as f64) as f32)
    };
    for r in 0..s {
        let (y0, y1, fy) = tap((r as f64 + 0.5) * sy - 0.5, h);
        for c in 0..s {
            let (x0, x1, fx) = tap((c as f64 + 0.5) * sx - 0.5, w);
            let top = src[y0 * w + x0] * (1.0 - fx) + src[y0 * w + x1] * fx;
            let bottom = src[y1 * w + x0] * (1.0 - fx) + src[y1 * w + x1] * fx;
            out[r * s + c] = top * (1.0 - fy) + bottom * fy;
        }
    }
}

/// Builds the network input for a keyframe: its RGB image, its initialized mesh (camera
/// frame, metres) and its sparse points, at network input side `size`.
pub fn build_refine_input(
    k: &Intrinsics,
    rgb: &Image<u8>,
    init_mesh: &TriMesh,
    points: &[SparsePoint],
    size: u32,
) -> Result<RefineInput, GeometryError> {
    let (w, h) = (k.width as usize, k.height as usize);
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
    if points.is_empty() {
        return Err(GeometryError::NoSparsePoints);
    }
    let s = size as usize;
    let plane = s * s;
    let mut image = vec![0f32; CHANNELS * plane];
    let mut channel = vec![0f32; w * h];
    for ch in 0..3 {
        for (i, px) in channel.iter_mut().enumerate() {
            *px = rgb.data[i * 3 + ch] as f32 / 255.0;
        }
        resample_into(&channel, w, h, s, &mut image[ch * plane..(ch + 1) * plane]);
    }
    let raster = rasterize(k, init_mesh);
    for (dst, d) in channel.iter_mut().zip(&raster.depth_m) {
        *dst = d * DEPTH_SCALE_PER_M;
    }
    resample_into(&channel, w, h, s, &mut image[3 * plane..4 * plane]);
    let mut seeds = vec![false; w * h];
    for p in points {
        let (c, r) = (p.u.floor(), p.v.floor());
        if c >= 0.0 && r >= 0.0 && (c as usize) < w && (r as usize) < h {
            seeds[r as usize * w + c as usize] = true;
        }
    }
    for (dst, d2) in channel.iter_mut().zip(squared_edt(&seeds, w, h)) {
        *dst = (d2.sqrt() as f32 / EDT_DIVISOR_PX).clamp(0.0, EDT_CLAMP);
    }
    resample_into(&channel, w, h, s, &mut image[4 * plane..5 * plane]);
    let vertices_camera_m = init_mesh
        .vertices
        .iter()
        .flat_map(|v| [v.x as f32, v.y as f32, v.z as f32])
        .collect();
    Ok(RefineInput {
        size,
        image,
        vertices_camera_m,
        camera: [
            (k.fx / k.width as f64) as f32,
            (k.fy / k.height as f64) as f32,
            (k.cx / k.width as f64) as f32,
            (k.cy / k.height as f64) as f32,
        ],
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

    #[test]
    fn channels_follow_the_contract() {
        let k = Intrinsics::square(64, 64.0);
        let rgb = Image::filled(64, 64, 3, 51u8);
        // A flat plane 80 m away: every sparse point and the init mesh sit at 80 m.
        let points: Vec<SparsePoint> = (0..40)
            .map(|i| SparsePoint::at_pixel((i * 7) % 64, (i * 13) % 64, 80.0))
            .collect();
        let mesh = Reconstructor::new()
            .run(Method::Init { grid_n: 8 }, &k, &points)
            .expect("init");
        let input = build_refine_input(&k, &rgb, &mesh, &points, 32).expect("input");
        let plane = 32 * 32;
        assert_eq!(input.image.len(), 5 * plane);
        assert!(
            input.image[..3 * plane]
                .iter()
                .all(|v| (v - 0.2).abs() < 1e-6)
        );
        assert!(
            input.image[3 * plane..4 * plane]
                .iter()
                .all(|v| (v - 0.08).abs() < 1e-5),
            "rendered depth in km"
        );
        let edt = &input.image[4 * plane..];
        assert!(edt.iter().all(|v| (0.0..=EDT_CLAMP).contains(v)));
        assert!(edt.iter().any(|v| *v > 0.05));
        assert_eq!(input.vertices_camera_m.len(), 64 * 3);
        assert_eq!(input.camera, [1.0, 1.0, 0.5, 0.5]);
        let bad = Image::filled(32, 64, 3, 0u8);
        assert!(build_refine_input(&k, &bad, &mesh, &points, 32).is_err());
    }
}
