//! PNG figures: depth colour maps and labelled panels (the paper's Fig. 8 layout).

use terrainmesh_geometry::{DepthImage, Image, SparsePoint, classes};

/// The Turbo colour map (polynomial approximation), `t` in 0..1.
pub fn turbo(t: f64) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0);
    let r = 0.13572138
        + t * (4.61539260
            + t * (-42.66032258 + t * (132.13108234 + t * (-152.94239396 + t * 59.28637943))));
    let g = 0.09140261
        + t * (2.19418839
            + t * (4.84296658 + t * (-14.18503333 + t * (4.27729857 + t * 2.82956604))));
    let b = 0.10667330
        + t * (12.64194608
            + t * (-60.58204836 + t * (110.36276771 + t * (-89.90310912 + t * 27.34824973))));
    [r, g, b].map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
}

/// The 2nd and 98th percentile of the valid depths: a shared colour range.
pub fn depth_range(depth: &DepthImage) -> (f64, f64) {
    let mut v: Vec<f32> = depth
        .data
        .iter()
        .copied()
        .filter(|d| *d > 0.0 && d.is_finite())
        .collect();
    if v.is_empty() {
        return (0.0, 1.0);
    }
    v.sort_unstable_by(f32::total_cmp);
    let lo = v[v.len() * 2 / 100] as f64;
    let hi = v[(v.len() * 98 / 100).min(v.len() - 1)] as f64;
    (lo, hi.max(lo + 1e-3))
}

/// Colours a depth image over `range` (near = red end, far = blue end); invalid is black.
pub fn colorize_depth(depth: &DepthImage, range: (f64, f64)) -> Image<u8> {
    let mut data = Vec::with_capacity(depth.data.len() * 3);
    for &d in &depth.data {
        if d > 0.0 && d.is_finite() {
            data.extend_from_slice(&turbo(1.0 - (d as f64 - range.0) / (range.1 - range.0)));
        } else {
            data.extend_from_slice(&[0, 0, 0]);
        }
    }
    Image {
        width: depth.width,
        height: depth.height,
        channels: 3,
        data,
    }
}

/// Sparse points as 3x3 dots coloured by depth over a darkened copy of `rgb`.
pub fn draw_points(rgb: &Image<u8>, points: &[SparsePoint], range: (f64, f64)) -> Image<u8> {
    let mut img = rgb.clone();
    for v in img.data.iter_mut() {
        *v /= 4;
    }
    let (w, h) = (img.width as i64, img.height as i64);
    for p in points {
        let col = turbo(1.0 - (p.depth_m - range.0) / (range.1 - range.0));
        let (c, r) = (p.u.floor() as i64, p.v.floor() as i64);
        for dr in -1..=1 {
            for dc in -1..=1 {
                let (rr, cc) = (r + dr, c + dc);
                if rr >= 0 && cc >= 0 && rr < h && cc < w {
                    let i = ((rr * w + cc) * 3) as usize;
                    img.data[i..i + 3].copy_from_slice(&col);
                }
            }
        }
    }
    img
}

/// Class ids to the TerrainMesh palette.
pub fn colorize_labels(labels: &Image<u8>) -> Image<u8> {
    let data = labels
        .data
        .iter()
        .flat_map(|&l| classes::COLORS[(l as usize).min(classes::COUNT - 1)])
        .collect();
    Image {
        width: labels.width,
        height: labels.height,
        channels: 3,
        data,
    }
}

/// 5x7 glyphs for captions: rows top to bottom, 5 bits each (MSB left).
fn glyph(ch: char) -> [u8; 7] {
    match ch.to_ascii_uppercase() {
        'A' => [14, 17, 17, 31, 17, 17, 17],
        'B' => [30, 17, 17, 30, 17, 17, 30],
        'C' => [14, 17, 16, 16, 16, 17, 14],
        'D' => [30, 17, 17, 17, 17, 17, 30],
        'E' => [31, 16, 16, 30, 16, 16, 31],
        'F' => [31, 16, 16, 30, 16, 16, 16],
        'G' => [14, 17, 16, 23, 17, 17, 15],
        'H' => [17, 17, 17, 31, 17, 17, 17],
        'I' => [14, 4, 4, 4, 4, 4, 14],
        'J' => [7, 2, 2, 2, 2, 18, 12],
        'K' => [17, 18, 20, 24, 20, 18, 17],
        'L' => [16, 16, 16, 16, 16, 16, 31],
        'M' => [17, 27, 21, 21, 17, 17, 17],
        'N' => [17, 17, 25, 21, 19, 17, 17],
        'O' => [14, 17, 17, 17, 17, 17, 14],
        'P' => [30, 17, 17, 30, 16, 16, 16],
        'Q' => [14, 17, 17, 17, 21, 18, 13],
        'R' => [30, 17, 17, 30, 20, 18, 17],
        'S' => [15, 16, 16, 14, 1, 1, 30],
        'T' => [31, 4, 4, 4, 4, 4, 4],
        'U' => [17, 17, 17, 17, 17, 17, 14],
        'V' => [17, 17, 17, 17, 17, 10, 4],
        'W' => [17, 17, 17, 21, 21, 21, 10],
        'X' => [17, 17, 10, 4, 10, 17, 17],
        'Y' => [17, 17, 10, 4, 4, 4, 4],
        'Z' => [31, 1, 2, 4, 8, 16, 31],
        '0' => [14, 17, 19, 21, 25, 17, 14],
        '1' => [4, 12, 4, 4, 4, 4, 14],
        '2' => [14, 17, 1, 2, 4, 8, 31],
        '3' => [30, 1, 1, 14, 1, 1, 30],
        '4' => [2, 6, 10, 18, 31, 2, 2],
        '5' => [31, 16, 30, 1, 1, 17, 14],
        '6' => [6, 8, 16, 30, 17, 17, 14],
        '7' => [31, 1, 2, 4, 8, 8, 8],
        '8' => [14, 17, 17, 14, 17, 17, 14],
        '9' => [14, 17, 17, 15, 1, 2, 12],
        '.' => [0, 0, 0, 0, 0, 12, 12],
        '-' => [0, 0, 0, 14, 0, 0, 0],
        '=' => [0, 0, 31, 0, 31, 0, 0],
        ':' => [0, 12, 12, 0, 12, 12, 0],
        '/' => [1, 1, 2, 4, 8, 16, 16],
        '_' => [0, 0, 0, 0, 0, 0, 31],
        '(' => [2, 4, 8, 8, 8, 4, 2],
        ')' => [8, 4, 2, 2, 2, 4, 8],
        '%' => [24, 25, 2, 4, 8, 19, 3],
        _ => [0; 7],
    }
}

/// Draws `text` at (`x`, `y`) with `scale`-pixel dots.
pub fn draw_text(img: &mut Image<u8>, text: &str, x: u32, y: u32, scale: u32, color: [u8; 3]) {
    let mut cx = x;
    for ch in text.chars() {
        let g = glyph(ch);
        for (row, bits) in g.iter().enumerate() {
            for col in 0..5u32 {
                if bits & (1 << (4 - col)) == 0 {
                    continue;
                }
                for dy in 0..scale {
                    for dx in 0..scale {
                        let px = cx + col * scale + dx;
                        let py = y + row as u32 * scale + dy;
                        if px < img.width && py < img.height {
                            let i = ((py * img.width + px) * img.channels) as usize;
                            img.data[i..i + 3].copy_from_slice(&color);
                        }
                    }
                }
            }
        }
        cx += 6 * scale;
    }
}

/// Panels side by side with captions above them, on white.
pub fn panel_row(panels: &[(&str, &Image<u8>)]) -> Image<u8> {
    let gap = 6u32;
    let caption = 24u32;
    let h = panels.iter().map(|p| p.1.height).max().unwrap_or(0) + caption;
    let w = panels.iter().map(|p| p.1.width).sum::<u32>()
        + gap * (panels.len().saturating_sub(1) as u32);
    let mut out = Image::filled(w.max(1), h.max(1), 3, 255u8);
    let mut x0 = 0;
    for (title, img) in panels {
        draw_text(&mut out, title, x0 + 4, 5, 2, [20, 20, 20]);
        for r in 0..img.height {
            for c in 0..img.width {
                let src = img.pixel(r, c);
                let px: [u8; 3] = if img.channels == 1 {
                    [src[0]; 3]
                } else {
                    [src[0], src[1], src[2]]
                };
                let i = (((r + caption) * w + x0 + c) * 3) as usize;
                out.data[i..i + 3].copy_from_slice(&px);
            }
        }
        x0 += img.width + gap;
    }
    out
}

/// Stacks images vertically (same width expected; narrower ones are padded white).
pub fn stack_rows(rows: &[Image<u8>]) -> Image<u8> {
    let w = rows.iter().map(|r| r.width).max().unwrap_or(1);
    let h: u32 = rows.iter().map(|r| r.height).sum();
    let mut out = Image::filled(w, h.max(1), 3, 255u8);
    let mut y0 = 0;
    for img in rows {
        for r in 0..img.height {
            let src = &img.data[(r * img.width * 3) as usize..((r + 1) * img.width * 3) as usize];
            let dst = (((y0 + r) * w) * 3) as usize;
            out.data[dst..dst + src.len()].copy_from_slice(src);
        }
        y0 += img.height;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn turbo_runs_blue_green_red() {
        // Turbo: blue at the low end, green in the middle, red at the high end.
        let [r, g, b] = turbo(0.1);
        assert!(b > r && b > g);
        let [r, g, b] = turbo(0.5);
        assert!(g > r && g > b);
        let [r, g, b] = turbo(0.9);
        assert!(r > g && r > b);
    }
}
