//! Invariants of a merged map, for tests and debugging (like spade's `sanity_check`):
//! topology ([`check_topology`]: no degenerate or duplicate faces, consistent winding,
//! edge- and vertex-manifold with boundary) and layering ([`image_overlap`]: no two
//! front-facing faces overlap in a camera's image plane), plus the exact 2D
//! triangle-intersection area they and the merge share.

use crate::{Intrinsics, Pose, TriMesh};
use std::collections::{BTreeMap, HashMap};

/// A point of the image plane, pixels.
pub type Pixel = [f64; 2];

/// Twice the signed area of triangle `abc` (positive counter-clockwise in x-right y-up
/// terms; in image terms with v down, positive is clockwise on screen).
pub fn cross2(a: Pixel, b: Pixel, c: Pixel) -> f64 {
    (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
}

/// The bounding box `(min, max)` of a triangle of the plane.
pub fn triangle_bounds(t: &[Pixel; 3]) -> (Pixel, Pixel) {
    let lo = [
        t[0][0].min(t[1][0]).min(t[2][0]),
        t[0][1].min(t[1][1]).min(t[2][1]),
    ];
    let hi = [
        t[0][0].max(t[1][0]).max(t[2][0]),
        t[0][1].max(t[1][1]).max(t[2][1]),
    ];
    (lo, hi)
}

/// Area of the intersection of two triangles of the plane (any winding), exactly (up to
/// rounding) by clipping one by the other's half-planes (Sutherland-Hodgman).
pub fn intersection_area(a: [Pixel; 3], b: [Pixel; 3]) -> f64 {
    intersection(a, b).map_or(0.0, |(area, _)| area)
}

/// The intersection of two triangles: its area and centroid (`None` when empty).
pub fn intersection(a: [Pixel; 3], b: [Pixel; 3]) -> Option<(f64, Pixel)> {
    let orient = |t: [Pixel; 3]| {
        if cross2(t[0], t[1], t[2]) < 0.0 {
            [t[0], t[2], t[1]]
        } else {
            t
        }
    };
    let (a, b) = (orient(a), orient(b));
    let mut poly: Vec<Pixel> = a.to_vec();
    for k in 0..3 {
        let (p, q) = (b[k], b[(k + 1) % 3]);
        let side = |x: Pixel| cross2(p, q, x);
        let mut out = Vec::with_capacity(poly.len() + 2);
        for i in 0..poly.len() {
            let (s, e) = (poly[i], poly[(i + 1) % poly.len()]);
            let (ds, de) = (side(s), side(e));
            if ds >= 0.0 {
                out.push(s);
            }
            if (ds >= 0.0) != (de >= 0.0) {
                let t = ds / (ds - de);
                out.push([s[0] + t * (e[0] - s[0]), s[1] + t * (e[1] - s[1])]);
            }
        }
        poly = out;
        if poly.len() < 3 {
            return None;
        }
    }
    let (mut twice, mut cx, mut cy) = (0.0, 0.0, 0.0);
    for i in 0..poly.len() {
        let (p, q) = (poly[i], poly[(i + 1) % poly.len()]);
        let c = p[0] * q[1] - q[0] * p[1];
        twice += c;
        cx += (p[0] + q[0]) * c;
        cy += (p[1] + q[1]) * c;
    }
    if twice == 0.0 {
        return Some((0.0, poly[0]));
    }
    Some((
        (0.5 * twice).abs(),
        [cx / (3.0 * twice), cy / (3.0 * twice)],
    ))
}

/// The depth at image point `p` of a projected triangle with per-vertex depths `z`, if
/// `p` is inside it (or on its edges).
pub fn depth_in_triangle(t: [Pixel; 3], z: [f64; 3], p: Pixel) -> Option<f64> {
    let area = cross2(t[0], t[1], t[2]);
    if area == 0.0 {
        return None;
    }
    let b0 = cross2(t[1], t[2], p) / area;
    let b1 = cross2(t[2], t[0], p) / area;
    let b2 = 1.0 - b0 - b1;
    let eps = -1e-9;
    if b0 < eps || b1 < eps || b2 < eps {
        return None;
    }
    let d = 1.0 / (b0 / z[0] + b1 / z[1] + b2 / z[2]);
    d.is_finite().then_some(d)
}

/// Depth at image point `p` of the plane of a projected triangle with per-vertex depths
/// (1/z is affine in the image).
fn depth_at(t: [Pixel; 3], z: [f64; 3], p: Pixel) -> f64 {
    let area = cross2(t[0], t[1], t[2]);
    let b0 = cross2(t[1], t[2], p) / area;
    let b1 = cross2(t[2], t[0], p) / area;
    let b2 = 1.0 - b0 - b1;
    1.0 / (b0 / z[0] + b1 / z[1] + b2 / z[2])
}

/// Whether point `p` is strictly inside triangle `t` (any winding), with a margin of
/// `eps` times twice the area.
pub fn inside_triangle(p: Pixel, t: [Pixel; 3]) -> bool {
    let s = cross2(t[0], t[1], t[2]);
    if s == 0.0 {
        return false;
    }
    let eps = 1e-9 * s.abs();
    let d = [
        cross2(t[0], t[1], p) * s.signum(),
        cross2(t[1], t[2], p) * s.signum(),
        cross2(t[2], t[0], p) * s.signum(),
    ];
    d.iter().all(|x| *x > eps)
}

/// Disjoint sets over `0..n` (union-find with path halving): which items are joined.
#[derive(Debug, Clone)]
pub(crate) struct DisjointSets {
    parent: Vec<u32>,
}

impl DisjointSets {
    pub(crate) fn new(n: usize) -> Self {
        Self {
            parent: (0..n as u32).collect(),
        }
    }

    /// The representative of `i`'s set.
    pub(crate) fn root(&mut self, mut i: u32) -> u32 {
        while self.parent[i as usize] != i {
            let up = self.parent[self.parent[i as usize] as usize];
            self.parent[i as usize] = up;
            i = up;
        }
        i
    }

    /// Joins the sets of `a` and `b`.
    pub(crate) fn join(&mut self, a: u32, b: u32) {
        let (ra, rb) = (self.root(a), self.root(b));
        if ra != rb {
            self.parent[ra.max(rb) as usize] = ra.min(rb);
        }
    }
}

/// Whether a vertex whose link edges (the edge opposite it in each incident face) are
/// `links` is manifold: the link is one path or one cycle (connected, no link vertex of
/// degree above two). One fan of faces, not two glued at the vertex (a bowtie).
pub fn is_single_fan<T: Copy + Ord>(links: &[[T; 2]]) -> bool {
    let mut nodes: Vec<T> = links.iter().flatten().copied().collect();
    nodes.sort_unstable();
    nodes.dedup();
    let at = |x: &T| nodes.binary_search(x).unwrap_or(0) as u32;
    let mut degree = vec![0u32; nodes.len()];
    let mut sets = DisjointSets::new(nodes.len());
    for [a, b] in links {
        let (i, j) = (at(a), at(b));
        degree[i as usize] += 1;
        degree[j as usize] += 1;
        sets.join(i, j);
    }
    if degree.iter().any(|d| *d > 2) {
        return false;
    }
    let first = sets.root(0);
    (1..nodes.len() as u32).all(|i| sets.root(i) == first)
}

/// What is wrong with a mesh's topology (empty when nothing is).
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct TopologyReport {
    /// Faces with a repeated vertex, an index out of range or zero area.
    pub degenerate_faces: Vec<usize>,
    /// Faces with the same three vertices as an earlier face.
    pub duplicate_faces: Vec<usize>,
    /// Directed edges used by more than one face (inconsistent winding, or more than two
    /// faces on an edge).
    pub repeated_directed_edges: Vec<[u32; 2]>,
    /// Undirected edges with more than two faces.
    pub non_manifold_edges: Vec<[u32; 2]>,
    /// Vertices whose faces do not form one fan (a "bowtie").
    pub non_manifold_vertices: Vec<u32>,
    /// Boundary edges (one face), for information.
    pub boundary_edges: usize,
}

impl TopologyReport {
    pub fn is_valid(&self) -> bool {
        self.degenerate_faces.is_empty()
            && self.duplicate_faces.is_empty()
            && self.repeated_directed_edges.is_empty()
            && self.non_manifold_edges.is_empty()
            && self.non_manifold_vertices.is_empty()
    }
}

/// Checks the topology of a mesh: see [`TopologyReport`]. Faces are expected consistently
/// wound (each directed edge at most once), so a valid mesh is an oriented 2-manifold with
/// boundary.
pub fn check_topology(mesh: &TriMesh) -> TopologyReport {
    let mut r = TopologyReport::default();
    let n = mesh.vertices.len() as u32;
    let mut seen_faces: HashMap<[u32; 3], usize> = HashMap::new();
    let mut directed: HashMap<[u32; 2], u32> = HashMap::new();
    let mut undirected: HashMap<[u32; 2], u32> = HashMap::new();
    // Per vertex: the link edges (the opposite edge of each incident face).
    let mut link: BTreeMap<u32, Vec<[u32; 2]>> = BTreeMap::new();
    for (fi, f) in mesh.faces.iter().enumerate() {
        if f.iter().any(|i| *i >= n) || f[0] == f[1] || f[1] == f[2] || f[0] == f[2] {
            r.degenerate_faces.push(fi);
            continue;
        }
        let [a, b, c] = f.map(|i| mesh.vertices[i as usize]);
        if !((b - a).cross(&(c - a)).norm() > 1e-12) {
            r.degenerate_faces.push(fi);
        }
        let mut key = *f;
        key.sort_unstable();
        if seen_faces.insert(key, fi).is_some() {
            r.duplicate_faces.push(fi);
        }
        for k in 0..3 {
            let (p, q) = (f[k], f[(k + 1) % 3]);
            *directed.entry([p, q]).or_default() += 1;
            *undirected.entry([p.min(q), p.max(q)]).or_default() += 1;
            link.entry(f[k])
                .or_default()
                .push([f[(k + 1) % 3], f[(k + 2) % 3]]);
        }
    }
    let edges_used_more_than = |counts: &HashMap<[u32; 2], u32>, n: u32| {
        let mut e: Vec<[u32; 2]> = counts
            .iter()
            .filter(|(_, c)| **c > n)
            .map(|(e, _)| *e)
            .collect();
        e.sort_unstable();
        e
    };
    r.repeated_directed_edges = edges_used_more_than(&directed, 1);
    r.non_manifold_edges = edges_used_more_than(&undirected, 2);
    r.boundary_edges = undirected.values().filter(|c| **c == 1).count();
    for (v, edges) in &link {
        if !is_single_fan(edges) {
            r.non_manifold_vertices.push(*v);
        }
    }
    r
}

/// Overlap of a mesh with itself as one camera sees it.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct OverlapReport {
    /// Front-facing faces projected (inside the image or not).
    pub front_faces: usize,
    /// Pairs of front-facing faces whose projections overlap by more than the tolerance,
    /// with the overlap area in pixels.
    pub overlapping_pairs: Vec<(u32, u32, f64)>,
    /// Sum of all pairwise overlap areas, pixels.
    pub overlap_area_px: f64,
}

/// Projects a world-frame mesh (normals facing the cameras that saw it) into the camera
/// `world_from_camera` and finds pairs of front-facing faces whose projections overlap
/// by more than `tolerance_px2` (faces that share an edge or a vertex do not overlap).
/// Faces with a vertex behind the camera, or entirely outside the image, are not
/// considered. With `max_depth_gap` (a fraction), only overlaps where the two faces'
/// depths (at the overlap's centroid) differ by less than that fraction count: a double
/// layer rather than one surface occluding another (a roof in front of the ground, seen
/// obliquely), which a 3D scene has in most views.
pub fn image_overlap(
    world_mesh: &TriMesh,
    k: &Intrinsics,
    world_from_camera: &Pose,
    tolerance_px2: f64,
    max_depth_gap: Option<f64>,
) -> OverlapReport {
    let cam: Vec<Option<(Pixel, f64)>> = world_mesh
        .vertices
        .iter()
        .map(|p| {
            let c = world_from_camera.camera_from_world(p);
            (c.z > 1e-3).then(|| ([k.cx + k.fx * c.x / c.z, k.cy + k.fy * c.y / c.z], c.z))
        })
        .collect();
    let proj: Vec<Option<Pixel>> = cam.iter().map(|c| c.map(|c| c.0)).collect();
    let depth = |f: [u32; 3]| f.map(|i| cam[i as usize].map_or(f64::NAN, |c| c.1));
    let (w, h) = (k.width as f64, k.height as f64);
    let bucket_px = 16.0;
    let (bw, bh) = (
        (w / bucket_px).ceil() as usize,
        (h / bucket_px).ceil() as usize,
    );
    let mut buckets: Vec<Vec<u32>> = vec![Vec::new(); bw * bh];
    let mut tris: Vec<Option<[Pixel; 3]>> = vec![None; world_mesh.faces.len()];
    let mut report = OverlapReport::default();
    for (fi, f) in world_mesh.faces.iter().enumerate() {
        let (Some(a), Some(b), Some(c)) = (
            proj[f[0] as usize],
            proj[f[1] as usize],
            proj[f[2] as usize],
        ) else {
            continue;
        };
        // World faces face their camera: front-facing is clockwise on screen with v down,
        // i.e. a negative cross2 (x right, y down).
        if !(cross2(a, b, c) < 0.0) {
            continue;
        }
        let (lo, hi) = triangle_bounds(&[a, b, c]);
        if hi[0] < 0.0 || hi[1] < 0.0 || lo[0] > w || lo[1] > h {
            continue;
        }
        report.front_faces += 1;
        tris[fi] = Some([a, b, c]);
        let c0 = (lo[0] / bucket_px).floor().max(0.0) as usize;
        let c1 = ((hi[0] / bucket_px).floor() as usize).min(bw - 1);
        let r0 = (lo[1] / bucket_px).floor().max(0.0) as usize;
        let r1 = ((hi[1] / bucket_px).floor() as usize).min(bh - 1);
        for r in r0..=r1 {
            for c in c0..=c1 {
                buckets[r * bw + c].push(fi as u32);
            }
        }
    }
    let mut tested: std::collections::HashSet<(u32, u32)> = std::collections::HashSet::new();
    for bucket in &buckets {
        for (i, &fa) in bucket.iter().enumerate() {
            for &fb in &bucket[i + 1..] {
                let key = (fa.min(fb), fa.max(fb));
                if !tested.insert(key) {
                    continue;
                }
                let (Some(ta), Some(tb)) = (tris[fa as usize], tris[fb as usize]) else {
                    continue;
                };
                let Some((area, centroid)) = intersection(ta, tb) else {
                    continue;
                };
                if let Some(gap) = max_depth_gap {
                    let za = depth_at(ta, depth(world_mesh.faces[fa as usize]), centroid);
                    let zb = depth_at(tb, depth(world_mesh.faces[fb as usize]), centroid);
                    if !((za - zb).abs() < gap * za.min(zb)) {
                        continue;
                    }
                }
                if area > tolerance_px2 {
                    report.overlapping_pairs.push((key.0, key.1, area));
                    report.overlap_area_px += area;
                }
            }
        }
    }
    report.overlapping_pairs.sort_by_key(|p| (p.0, p.1));
    report
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn intersection_areas_of_known_triangles() {
        let a = [[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]];
        assert!((intersection_area(a, a) - 8.0).abs() < 1e-12);
        // Sharing an edge: no overlap.
        let b = [[4.0, 0.0], [0.0, 4.0], [4.0, 4.0]];
        assert!(intersection_area(a, b).abs() < 1e-12);
        // The unit corner triangle inside a, in the other winding.
        let c = [[0.0, 0.0], [0.0, 1.0], [1.0, 0.0]];
        assert!((intersection_area(a, c) - 0.5).abs() < 1e-12);
        // Half of a square: a shifted by 2 in x overlaps a in the triangle (2,0),(4,0),(2,2).
        let d = [[2.0, 0.0], [6.0, 0.0], [2.0, 4.0]];
        assert!((intersection_area(a, d) - 2.0).abs() < 1e-12);
        assert!(inside_triangle([1.0, 1.0], a) && !inside_triangle([3.0, 3.0], a));
    }

    fn quad_grid(n: usize) -> TriMesh {
        let mut v = Vec::new();
        for r in 0..n {
            for c in 0..n {
                v.push(Vector3::new(c as f64, r as f64, 0.0));
            }
        }
        let grid = crate::GridMesh::new(n, 64, 64).expect("grid");
        TriMesh::new(v, grid.faces)
    }

    #[test]
    fn a_grid_is_valid_and_defects_are_found() {
        let g = quad_grid(4);
        let r = check_topology(&g);
        assert!(r.is_valid(), "{r:?}");
        assert_eq!(r.boundary_edges, 12);
        let mut bad = g.clone();
        bad.faces.push(bad.faces[0]);
        assert_eq!(check_topology(&bad).duplicate_faces, vec![18]);
        let mut flipped = g.clone();
        flipped.faces[1].swap(1, 2);
        assert!(!check_topology(&flipped).repeated_directed_edges.is_empty());
        let mut degenerate = g.clone();
        degenerate.faces.push([0, 0, 1]);
        assert_eq!(check_topology(&degenerate).degenerate_faces, vec![18]);
        // Two fans glued at one vertex (a bowtie): vertex 5 of the grid plus a far triangle.
        let mut bowtie = quad_grid(2);
        bowtie.vertices.push(Vector3::new(-1.0, -1.0, 0.0));
        bowtie.vertices.push(Vector3::new(-1.0, -2.0, 0.0));
        bowtie.faces.push([0, 4, 5]);
        assert_eq!(check_topology(&bowtie).non_manifold_vertices, vec![0]);
    }

    #[test]
    fn a_double_layer_is_an_overlap() {
        // A nadir camera 50 m above a flat grid (world faces wound to face up).
        let pose = Pose::from_axes(
            Vector3::new(1.5, 1.5, 50.0),
            nalgebra::Matrix3::from_columns(&[
                Vector3::new(1.0, 0.0, 0.0),
                Vector3::new(0.0, -1.0, 0.0),
                Vector3::new(0.0, 0.0, -1.0),
            ]),
        );
        let k = Intrinsics::square(64, 400.0);
        let g = quad_grid(4);
        let r = image_overlap(&g, &k, &pose, 1e-6, None);
        assert_eq!(r.front_faces, 18);
        assert!(r.overlapping_pairs.is_empty(), "{r:?}");
        let mut layered = g.clone();
        let base = layered.vertices.len() as u32;
        layered
            .vertices
            .extend(g.vertices.iter().map(|v| v + Vector3::new(0.3, 0.0, 1.0)));
        layered
            .faces
            .extend(g.faces.iter().map(|f| f.map(|i| i + base)));
        let r = image_overlap(&layered, &k, &pose, 1e-6, Some(0.05));
        assert!(r.overlap_area_px > 100.0, "{r:?}");
    }
}
