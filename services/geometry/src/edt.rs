//! Exact Euclidean distance transform (Felzenszwalb & Huttenlocher, 2012): two passes of
//! the 1-D lower envelope of parabolas give the exact squared distance to the nearest
//! seed pixel, in pixels.

use crate::Image;

const INF: f64 = 1e20;

/// 1-D squared distance transform of `f` (seeds 0, others `INF`) into `d`.
///
/// The lower envelope of the parabolas `(x - p)^2 + f[p]` over the finite `f[p]` (an
/// `INF` one is never the lowest at any pixel while a finite one exists, and a row of
/// `INF` only happens without seeds, which `squared_edt` answers before). Every `f` here
/// is a squared pixel distance, an integer, so the envelope's breakpoints are kept as
/// fractions `z_num / z_den` and compared by cross-multiplication: exact in `f64` (the
/// products stay below 2^53 for images up to 2^17 pixels a side), and without the
/// division per step that dominated the EDT.
fn dt_1d(f: &[f64], d: &mut [f64], v: &mut [usize], z_num: &mut [f64], z_den: &mut [f64]) {
    let n = f.len();
    let Some(first) = f.iter().position(|x| *x < INF) else {
        // No parabola in this line (every column's seeds beyond the limit).
        d.fill(f64::INFINITY);
        return;
    };
    let mut k = 0usize;
    v[0] = first;
    z_num[0] = -INF;
    z_den[0] = 1.0;
    z_num[1] = INF;
    z_den[1] = 1.0;
    for q in first + 1..n {
        if f[q] >= INF {
            continue;
        }
        let fq = f[q] + (q * q) as f64;
        let (mut num, mut den);
        loop {
            let p = v[k];
            num = fq - (f[p] + (p * p) as f64);
            den = 2.0 * (q - p) as f64;
            // s = num / den <= z[k], both denominators positive
            if k > 0 && num * z_den[k] <= z_num[k] * den {
                k -= 1;
            } else {
                break;
            }
        }
        k += 1;
        v[k] = q;
        z_num[k] = num;
        z_den[k] = den;
        z_num[k + 1] = INF;
        z_den[k + 1] = 1.0;
    }
    k = 0;
    for q in 0..n {
        // z[k + 1] < q
        while z_num[k + 1] < q as f64 * z_den[k + 1] {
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
    squared_edt_within(seeds, width, height, f64::INFINITY)
}

/// [`squared_edt`] for a caller that only tells distances below `limit_px` apart: exact
/// wherever the distance is less than `limit_px`, and elsewhere some value at least
/// `limit_px^2` (`f64::INFINITY` where no seed is within `limit_px` rows of any pixel
/// of the row). A seed whose column distance is `limit_px` or more cannot be the nearest
/// of a pixel nearer than that, so the horizontal pass leaves those parabolas out: with
/// sparse seeds most of them.
pub fn squared_edt_within(seeds: &[bool], width: usize, height: usize, limit_px: f64) -> Vec<f64> {
    if !seeds.iter().any(|s| *s) {
        return vec![f64::INFINITY; width * height];
    }
    // Vertical pass, row by row so memory is read sequentially: distance (in rows) to the
    // nearest seed above (kept in `grid`), then below, and the square of the smaller.
    let far = (width + height) as f64;
    let mut grid = vec![far; width * height];
    let mut above = vec![far; width];
    for (row_seeds, row) in seeds.chunks_exact(width).zip(grid.chunks_exact_mut(width)) {
        for ((seed, a), g) in row_seeds.iter().zip(&mut above).zip(row) {
            *a = if *seed { 0.0 } else { *a + 1.0 };
            *g = *a;
        }
    }
    let mut below = vec![far; width];
    for (row_seeds, row) in seeds
        .chunks_exact(width)
        .zip(grid.chunks_exact_mut(width))
        .rev()
    {
        for ((seed, b), g) in row_seeds.iter().zip(&mut below).zip(row) {
            *b = if *seed { 0.0 } else { *b + 1.0 };
            let d = g.min(*b);
            *g = if d >= far || d >= limit_px {
                INF
            } else {
                d * d
            };
        }
    }
    // Horizontal pass.
    let mut d = vec![0.0; width];
    let mut v = vec![0usize; width];
    let mut z_num = vec![0.0; width + 1];
    let mut z_den = vec![0.0; width + 1];
    for r in 0..height {
        let row = &mut grid[r * width..(r + 1) * width];
        dt_1d(row, &mut d, &mut v, &mut z_num, &mut z_den);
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

    /// `count` random seed pixels of a `w x h` image (repeats allowed), and their (row,
    /// column) list.
    fn random_seeds(
        rng: &mut impl Rng,
        w: usize,
        h: usize,
        count: usize,
    ) -> (Vec<bool>, Vec<(f64, f64)>) {
        let mut seeds = vec![false; w * h];
        let mut pts = Vec::new();
        for _ in 0..count {
            let (r, c) = (rng.random_range(0..h), rng.random_range(0..w));
            seeds[r * w + c] = true;
            pts.push((r as f64, c as f64));
        }
        (seeds, pts)
    }

    /// The squared distance from pixel (r, c) to the nearest of `pts`, by trying them all.
    fn brute_force(pts: &[(f64, f64)], r: usize, c: usize) -> f64 {
        pts.iter()
            .map(|(pr, pc)| (pr - r as f64).powi(2) + (pc - c as f64).powi(2))
            .fold(f64::INFINITY, f64::min)
    }

    #[test]
    fn matches_brute_force() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        for &(w, h, count) in &[
            (37usize, 23usize, 5usize),
            (64, 64, 60),
            (1, 17, 2),
            (40, 1, 3),
            (30, 30, 1),
            (200, 150, 300),
            (512, 7, 4),
            (7, 512, 4),
        ] {
            let (seeds, pts) = random_seeds(&mut rng, w, h, count);
            let got = squared_edt(&seeds, w, h);
            for r in 0..h {
                for c in 0..w {
                    let brute = brute_force(&pts, r, c);
                    assert_eq!(got[r * w + c], brute, "at ({r}, {c}) of {w}x{h}");
                }
            }
        }
    }

    /// Within the limit the distances are exact; beyond it they are at least the limit
    /// (squared), including lines that keep no parabola at all.
    #[test]
    fn within_a_limit_is_exact_below_it() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for &(w, h, count, limit) in &[
            (64usize, 48usize, 12usize, 6.0f64),
            (120, 90, 40, 9.5),
            (200, 150, 60, 20.0),
            (33, 70, 1, 3.0),
            (50, 50, 5, 1.0),
        ] {
            let (seeds, pts) = random_seeds(&mut rng, w, h, count);
            let got = squared_edt_within(&seeds, w, h, limit);
            let mut beyond = 0;
            for r in 0..h {
                for c in 0..w {
                    let brute = brute_force(&pts, r, c);
                    let g = got[r * w + c];
                    if brute < limit * limit {
                        assert_eq!(g, brute, "at ({r}, {c}) of {w}x{h}, limit {limit}");
                    } else {
                        assert!(g >= limit * limit, "at ({r}, {c}): {g} < {limit}^2");
                        beyond += 1;
                    }
                }
            }
            assert!(beyond > 0, "{w}x{h}: the limit never mattered");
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
