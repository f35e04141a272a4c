//! Exact Euclidean distance transform (Felzenszwalb & Huttenlocher, 2012): two passes of
//! the 1-D lower envelope of parabolas give the exact squared distance to the nearest
//! seed pixel, in pixels.

use crate::Image;

const INF: f64 = 1e20;

/// 1-D squared distance transform of `f` (seeds 0, others `INF`) into `d`.
fn dt_1d(f: &[f64], d: &mut [f64], v: &mut [usize], z: &mut [f64]) {
    let n = f.len();
    if n == 0 {
        return;
    }
    let mut k = 0usize;
    v[0] = 0;
    z[0] = -INF;
    z[1] = INF;
    for q in 1..n {
        let mut s;
        loop {
            let p = v[k];
            s = ((f[q] + (q * q) as f64) - (f[p] + (p * p) as f64))
                / (2.0 * q as f64 - 2.0 * p as f64);
            if s <= z[k] && k > 0 {
                k -= 1;
            } else {
                break;
            }
        }
        if s <= z[k] {
            // k == 0 and the new parabola dominates everywhere.
            v[0] = q;
            z[0] = -INF;
            z[1] = INF;
            continue;
        }
        k += 1;
        v[k] = q;
        z[k] = s;
        z[k + 1] = INF;
    }
    k = 0;
    for q in 0..n {
        while z[k + 1] < q as f64 {
            k += 1;
        }
        let p = v[k];
        let dq = q as f64 - p as f64;
        d[q] = dq * dq + f[p];
    }
}

/// Squared Euclidean distance (pixels^2) from every pixel to the nearest `true` pixel of
/// `seeds` (row-major, `width` x `height`). Without seeds every value is `f64::INFINITY`.
///
/// The first (vertical) pass of a binary image only needs the distance to the nearest seed
/// in the same column, found with two linear scans; the second (horizontal) pass is the
/// lower envelope of parabolas.
pub fn squared_edt(seeds: &[bool], width: usize, height: usize) -> Vec<f64> {
    if !seeds.iter().any(|s| *s) {
        return vec![f64::INFINITY; width * height];
    }
    // Vertical pass, row by row so memory is read sequentially: distance (in rows) to the
    // nearest seed above, then below.
    let far = (width + height) as f64;
    let mut up = vec![far; width * height];
    for r in 0..height {
        for c in 0..width {
            let i = r * width + c;
            up[i] = if seeds[i] {
                0.0
            } else if r > 0 {
                up[i - width] + 1.0
            } else {
                far
            };
        }
    }
    let mut grid = vec![0.0f64; width * height];
    let mut below = vec![far; width];
    for r in (0..height).rev() {
        for c in 0..width {
            let i = r * width + c;
            below[c] = if seeds[i] { 0.0 } else { below[c] + 1.0 };
            let d = up[i].min(below[c]);
            grid[i] = if d >= far { INF } else { d * d };
        }
    }
    // Horizontal pass.
    let mut d = vec![0.0; width];
    let mut v = vec![0usize; width];
    let mut z = vec![0.0; width + 1];
    for r in 0..height {
        let row = &mut grid[r * width..(r + 1) * width];
        dt_1d(row, &mut d, &mut v, &mut z);
        row.copy_from_slice(&d);
    }
    grid
}

/// Euclidean distance (pixels) to the nearest valid pixel of a sparse depth image
/// (valid = depth > 0).
pub fn edt_of_sparse_depth(sparse_depth_m: &Image<f32>) -> Image<f32> {
    let seeds: Vec<bool> = sparse_depth_m
        .data
        .iter()
        .map(|d| *d > 0.0 && d.is_finite())
        .collect();
    let w = sparse_depth_m.width as usize;
    let h = sparse_depth_m.height as usize;
    let data = squared_edt(&seeds, w, h)
        .iter()
        .map(|d| d.sqrt() as f32)
        .collect();
    Image {
        width: sparse_depth_m.width,
        height: sparse_depth_m.height,
        channels: 1,
        data,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn matches_brute_force() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        for &(w, h, count) in &[
            (37usize, 23usize, 5usize),
            (64, 64, 60),
            (1, 17, 2),
            (40, 1, 3),
            (30, 30, 1),
        ] {
            let mut seeds = vec![false; w * h];
            let mut pts = Vec::new();
            for _ in 0..count {
                let (r, c) = (rng.random_range(0..h), rng.random_range(0..w));
                seeds[r * w + c] = true;
                pts.push((r as f64, c as f64));
            }
            let got = squared_edt(&seeds, w, h);
            for r in 0..h {
                for c in 0..w {
                    let brute = pts
                        .iter()
                        .map(|(pr, pc)| (pr - r as f64).powi(2) + (pc - c as f64).powi(2))
                        .fold(f64::INFINITY, f64::min);
                    assert_eq!(got[r * w + c], brute, "at ({r}, {c}) of {w}x{h}");
                }
            }
        }
    }

    #[test]
    fn no_seeds_is_infinite() {
        assert!(
            squared_edt(&[false; 12], 4, 3)
                .iter()
                .all(|d| d.is_infinite())
        );
    }
}
