//! The regular n x n grid mesh of TerrainMesh with its fixed topology.
//!
//! Vertex pixel positions are `linspace(-2, W + 1, n)` along x and `linspace(-2, H + 1, n)`
//! along y (for 512x512 images the authors' `linspace(-2, 513, n)`): the grid slightly
//! overhangs the image so that every pixel lies in a triangle. Vertex index
//! `k = row * n + col`, column fastest. Each cell `(a, b; c, d)` (a top-left, b top-right,
//! c bottom-left, d bottom-right) is split along the a-d diagonal into `(a, b, d)` and
//! `(a, d, c)`, wound so the normal points away from the camera (+z).

use crate::{GeometryError, Intrinsics};
use nalgebra::Vector3;

/// Fixed topology and flat image-plane positions of a grid mesh.
#[derive(Debug, Clone)]
pub struct GridMesh {
    /// Vertices per side.
    pub n: usize,
    /// Image size the grid was laid out for.
    pub width: u32,
    pub height: u32,
    /// First vertex position and spacing, pixels.
    pub x0: f64,
    pub y0: f64,
    pub dx: f64,
    pub dy: f64,
    /// Vertex positions in continuous pixel coordinates, index `row * n + col`.
    pub pixels: Vec<[f64; 2]>,
    /// Triangles (vertex indices), two per cell; cell (r, c) owns faces `2(r(n-1)+c)` and `+1`.
    pub faces: Vec<[u32; 3]>,
    /// Unique undirected edges `(i, j)` with `i < j`.
    pub edges: Vec<[u32; 2]>,
    /// Sorted neighbour lists (the mesh's 1-ring).
    pub neighbors: Vec<Vec<u32>>,
}

/// Where a pixel falls in the flat grid: a face and its barycentric weights.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridLocation {
    pub face: usize,
    pub vertices: [u32; 3],
    pub weights: [f64; 3],
}

impl GridMesh {
    /// The grid for a `width` x `height` image with `n` vertices per side.
    pub fn new(n: usize, width: u32, height: u32) -> Result<Self, GeometryError> {
        if !(2..=1024).contains(&n) {
            return Err(GeometryError::BadGridSize(n));
        }
        let x0 = -2.0;
        let y0 = -2.0;
        let dx = (width as f64 + 1.0 - x0) / (n - 1) as f64;
        let dy = (height as f64 + 1.0 - y0) / (n - 1) as f64;
        let mut pixels = Vec::with_capacity(n * n);
        for r in 0..n {
            for c in 0..n {
                pixels.push([x0 + dx * c as f64, y0 + dy * r as f64]);
            }
        }
        let mut faces = Vec::with_capacity(2 * (n - 1) * (n - 1));
        for r in 0..n - 1 {
            for c in 0..n - 1 {
                let a = (r * n + c) as u32;
                let b = a + 1;
                let cc = a + n as u32;
                let d = cc + 1;
                faces.push([a, b, d]);
                faces.push([a, d, cc]);
            }
        }
        let mut neighbors: Vec<Vec<u32>> = vec![Vec::new(); n * n];
        for f in &faces {
            for k in 0..3 {
                let (i, j) = (f[k], f[(k + 1) % 3]);
                neighbors[i as usize].push(j);
                neighbors[j as usize].push(i);
            }
        }
        let mut edges = Vec::new();
        for (i, nb) in neighbors.iter_mut().enumerate() {
            nb.sort_unstable();
            nb.dedup();
            for &j in nb.iter() {
                if (i as u32) < j {
                    edges.push([i as u32, j]);
                }
            }
        }
        Ok(Self {
            n,
            width,
            height,
            x0,
            y0,
            dx,
            dy,
            pixels,
            faces,
            edges,
            neighbors,
        })
    }

    pub fn vertex_count(&self) -> usize {
        self.n * self.n
    }

    /// Locates a continuous pixel coordinate in the flat grid. Points outside the grid's
    /// rectangle are clamped to the border cell (their weights may then leave [0, 1]).
    pub fn locate(&self, u: f64, v: f64) -> GridLocation {
        let m = (self.n - 1) as f64;
        let fx = ((u - self.x0) / self.dx).clamp(0.0, m);
        let fy = ((v - self.y0) / self.dy).clamp(0.0, m);
        let c = (fx.floor() as usize).min(self.n - 2);
        let r = (fy.floor() as usize).min(self.n - 2);
        // Local coordinates in the cell, unclamped so border points stay exact.
        let s = (u - self.pixels[r * self.n + c][0]) / self.dx;
        let t = (v - self.pixels[r * self.n + c][1]) / self.dy;
        let cell = r * (self.n - 1) + c;
        if s >= t {
            let face = 2 * cell;
            GridLocation {
                face,
                vertices: self.faces[face],
                weights: [1.0 - s, s - t, t],
            }
        } else {
            let face = 2 * cell + 1;
            GridLocation {
                face,
                vertices: self.faces[face],
                weights: [1.0 - t, s, t - s],
            }
        }
    }

    /// Vertex rays on the z = 1 plane, `((u - cx) / fx, (v - cy) / fy, 1)`.
    pub fn rays(&self, k: &Intrinsics) -> Vec<Vector3<f64>> {
        self.pixels.iter().map(|p| k.ray(p[0], p[1])).collect()
    }

    /// Camera-frame vertices for per-vertex depths (camera z, metres).
    pub fn vertices_from_depths(&self, k: &Intrinsics, depth_m: &[f64]) -> Vec<Vector3<f64>> {
        self.rays(k)
            .iter()
            .zip(depth_m)
            .map(|(r, d)| r * *d)
            .collect()
    }

    /// Rows of the uniform degree-normalized Laplacian `L_n = I - G^-1 A`, as
    /// `(column, value)` lists (diagonal first).
    pub fn laplacian_rows(&self) -> Vec<Vec<(usize, f64)>> {
        self.neighbors
            .iter()
            .enumerate()
            .map(|(i, nb)| {
                let w = 1.0 / nb.len() as f64;
                let mut row = Vec::with_capacity(nb.len() + 1);
                row.push((i, 1.0));
                row.extend(nb.iter().map(|&j| (j as usize, -w)));
                row
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn topology_counts() {
        let g = GridMesh::new(32, 512, 512).expect("grid");
        assert_eq!(g.vertex_count(), 1024);
        assert_eq!(g.faces.len(), 2 * 31 * 31);
        // Edges: horizontal + vertical + one diagonal per cell.
        assert_eq!(g.edges.len(), 2 * 32 * 31 + 31 * 31);
        // Euler characteristic of a disc: V - E + F = 1.
        assert_eq!(1024 - g.edges.len() as i64 + g.faces.len() as i64, 1);
        assert_eq!(g.pixels[0], [-2.0, -2.0]);
        assert!((g.pixels[1023][0] - 513.0).abs() < 1e-12);
        // Interior vertices have degree 6.
        assert_eq!(g.neighbors[5 * 32 + 5].len(), 6);
    }

    #[test]
    fn faces_point_away_from_camera() {
        let g = GridMesh::new(8, 64, 64).expect("grid");
        let k = Intrinsics::square(64, 64.0);
        let v = g.vertices_from_depths(&k, &vec![10.0; 64]);
        for f in &g.faces {
            let [a, b, c] = f.map(|i| v[i as usize]);
            assert!((b - a).cross(&(c - a)).z > 0.0);
        }
    }

    #[test]
    fn locate_reproduces_position() {
        let g = GridMesh::new(24, 512, 512).expect("grid");
        for &(u, v) in &[
            (0.5, 0.5),
            (255.5, 17.5),
            (511.5, 511.5),
            (100.0, 400.25),
            (-1.0, 512.9),
        ] {
            let loc = g.locate(u, v);
            let (mut pu, mut pv, mut sum) = (0.0, 0.0, 0.0);
            for k in 0..3 {
                let p = g.pixels[loc.vertices[k] as usize];
                pu += loc.weights[k] * p[0];
                pv += loc.weights[k] * p[1];
                sum += loc.weights[k];
                assert!(loc.weights[k] >= -1e-12 && loc.weights[k] <= 1.0 + 1e-12);
            }
            assert!((pu - u).abs() < 1e-9 && (pv - v).abs() < 1e-9 && (sum - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn laplacian_annihilates_constants() {
        let g = GridMesh::new(6, 32, 32).expect("grid");
        for row in g.laplacian_rows() {
            let s: f64 = row.iter().map(|(_, v)| v).sum();
            assert!(s.abs() < 1e-12);
        }
    }
}
