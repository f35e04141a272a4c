//! What a person sees of a world map from above: interior holes and fins.
//!
//! Both are measured on a top-down grid over world x-y (z up, metres):
//! - **Holes.** A cell is covered when its centre lies inside the x-y projection of a
//!   face of the map. The *footprint* is the same coverage of what the keyframes
//!   reconstructed (the union of their local meshes). An **interior hole** is a
//!   4-connected set of uncovered cells that cannot reach the grid's border through
//!   uncovered cells (the map surrounds it) and holds footprint cells; its area counts
//!   those footprint cells only, so ground no keyframe saw is never a hole. The footprint
//!   the map leaves uncovered at its edges is reported beside, as area.
//! - **Fins.** The true surface is the highest point per cell of the ground truth (a
//!   DSM); its slope per cell is the steepest rise to a 4-neighbour. A face of the map
//!   is a fin when it is at least [`FinParams::steep_deg`] from horizontal and steeper by
//!   [`FinParams::excess_deg`] than the steepest true cell under its x-y bounding box
//!   (grown by one cell): a wall over a real wall is not a fin, a curtain over flat ground
//!   is. Vertices more than [`FinParams::height_tolerance_m`] outside the true surface's
//!   height range are counted too. The fin area near a true wall (a cell at least
//!   `steep_deg - excess_deg` steep within [`FinParams::wall_reach_m`]) is reported apart:
//!   a wall that depth noise placed off the true one, not a curtain over flat ground.

use crate::mesh_check::{cross2, triangle_bounds};
use crate::{GeometryError, TriMesh};
use nalgebra::Vector3;

/// Grids larger than this many cells are refused (a cell size that would exhaust memory).
pub const MAX_CELLS: usize = 100_000_000;

/// A top-down grid over world x-y; cell `(ix, iy)` has its centre at
/// `min_xy + (i + 0.5) * cell_m`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TopDownGrid {
    pub min_xy: [f64; 2],
    pub cell_m: f64,
    pub nx: usize,
    pub ny: usize,
}

impl TopDownGrid {
    /// A grid over the x-y box `lo..hi` plus two cells on every side.
    pub fn over(lo: [f64; 2], hi: [f64; 2], cell_m: f64) -> Result<Self, GeometryError> {
        let bad = |why: String| GeometryError::BadTopDownGrid(why);
        if !(cell_m.is_finite() && cell_m > 0.0) {
            return Err(bad(format!(
                "cell size {cell_m} m is not a positive number"
            )));
        }
        if !(lo.iter().chain(&hi).all(|v| v.is_finite()) && lo[0] <= hi[0] && lo[1] <= hi[1]) {
            return Err(bad(format!("bounds {lo:?}..{hi:?} are not a finite box")));
        }
        let cells = |a: f64, b: f64| ((b - a) / cell_m).ceil() + 4.0;
        let (nx, ny) = (cells(lo[0], hi[0]), cells(lo[1], hi[1]));
        if nx * ny > MAX_CELLS as f64 {
            return Err(bad(format!(
                "{nx} x {ny} cells of {cell_m} m pass the limit of {MAX_CELLS}"
            )));
        }
        Ok(Self {
            min_xy: [lo[0] - 2.0 * cell_m, lo[1] - 2.0 * cell_m],
            cell_m,
            nx: nx as usize,
            ny: ny as usize,
        })
    }

    /// A grid over the x-y bounds of these meshes.
    pub fn over_meshes(meshes: &[&TriMesh], cell_m: f64) -> Result<Self, GeometryError> {
        Self::over_points(meshes.iter().flat_map(|m| &m.vertices), cell_m)
    }

    /// A grid over the x-y bounds of the finite points.
    pub fn over_points<'a>(
        points: impl IntoIterator<Item = &'a Vector3<f64>>,
        cell_m: f64,
    ) -> Result<Self, GeometryError> {
        let mut lo = [f64::INFINITY; 2];
        let mut hi = [f64::NEG_INFINITY; 2];
        for v in points {
            if v.x.is_finite() && v.y.is_finite() {
                lo = [lo[0].min(v.x), lo[1].min(v.y)];
                hi = [hi[0].max(v.x), hi[1].max(v.y)];
            }
        }
        if lo[0] > hi[0] {
            return Err(GeometryError::EmptyMesh("no finite vertex to bound a grid"));
        }
        Self::over(lo, hi, cell_m)
    }

    pub fn len(&self) -> usize {
        self.nx * self.ny
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn cell_area_m2(&self) -> f64 {
        self.cell_m * self.cell_m
    }

    /// The cell holding x-y point `p`, if inside.
    pub fn cell_of(&self, p: [f64; 2]) -> Option<(usize, usize)> {
        let fx = (p[0] - self.min_xy[0]) / self.cell_m;
        let fy = (p[1] - self.min_xy[1]) / self.cell_m;
        (fx >= 0.0 && fy >= 0.0 && fx < self.nx as f64 && fy < self.ny as f64)
            .then_some((fx as usize, fy as usize))
    }

    /// The x-y centre of cell `i` (row-major).
    pub fn centre(&self, i: usize) -> [f64; 2] {
        let (ix, iy) = (i % self.nx, i / self.nx);
        [
            self.min_xy[0] + (ix as f64 + 0.5) * self.cell_m,
            self.min_xy[1] + (iy as f64 + 0.5) * self.cell_m,
        ]
    }

    /// Inclusive cell ranges whose centres may lie in the x-y box `lo..hi`, clamped.
    fn centre_range(&self, lo: [f64; 2], hi: [f64; 2]) -> Option<[usize; 4]> {
        let first = |a: f64, min: f64| ((a - min) / self.cell_m - 0.5).ceil().max(0.0);
        let last = |b: f64, min: f64, n: usize| {
            ((b - min) / self.cell_m - 0.5).floor().min(n as f64 - 1.0)
        };
        let (x0, x1) = (
            first(lo[0], self.min_xy[0]),
            last(hi[0], self.min_xy[0], self.nx),
        );
        let (y0, y1) = (
            first(lo[1], self.min_xy[1]),
            last(hi[1], self.min_xy[1], self.ny),
        );
        (x0.is_finite() && y0.is_finite() && x0 <= x1 && y0 <= y1).then_some([
            x0 as usize,
            x1 as usize,
            y0 as usize,
            y1 as usize,
        ])
    }
}

/// Per cell (row-major, `iy * nx + ix`): whether its centre lies inside the x-y projection
/// of a face of `mesh` (either winding; faces seen edge-on from above cover nothing).
pub fn top_down_coverage(mesh: &TriMesh, grid: &TopDownGrid) -> Vec<bool> {
    let mut covered = vec![false; grid.len()];
    for f in &mesh.faces {
        for_each_cell_of_face(mesh, f, grid, |i| covered[i] = true);
    }
    covered
}

/// The cells a covered-area count uses at most (the cell grows for larger maps).
pub const COVERED_AREA_MAX_CELLS: f64 = 4_000_000.0;

/// The area the map covers seen from above, m²: the cells of a top-down grid whose centre
/// some face covers, times the cell area (layers over the same ground count once). The
/// cell is `min_cell_m`, or larger so the grid stays within [`COVERED_AREA_MAX_CELLS`];
/// returns the area and the cell size used. `None` for a mesh without faces.
pub fn covered_area_m2(mesh: &TriMesh, min_cell_m: f64) -> Option<(f64, f64)> {
    if mesh.faces.is_empty() {
        return None;
    }
    let (lo, hi) = mesh.bounds()?;
    let box_m2 = (hi.x - lo.x).max(0.0) * (hi.y - lo.y).max(0.0);
    let cell_m = min_cell_m.max((box_m2 / COVERED_AREA_MAX_CELLS).sqrt());
    let grid = TopDownGrid::over([lo.x, lo.y], [hi.x, hi.y], cell_m).ok()?;
    let covered = top_down_coverage(mesh, &grid)
        .iter()
        .filter(|c| **c)
        .count();
    Some((covered as f64 * grid.cell_area_m2(), cell_m))
}

/// Calls `visit` with the index of every cell of `grid` whose centre lies inside the x-y
/// projection of face `f` of `mesh` (on its edges included: faces sharing an edge leave
/// no gap).
pub fn for_each_cell_of_face(
    mesh: &TriMesh,
    f: &[u32; 3],
    grid: &TopDownGrid,
    mut visit: impl FnMut(usize),
) {
    let Some(p) = face_xy(mesh, f) else { return };
    let area2 = cross2(p[0], p[1], p[2]);
    if area2.abs() < 1e-12 {
        return;
    }
    let s = area2.signum();
    let (lo, hi) = triangle_bounds(&p);
    let Some([x0, x1, y0, y1]) = grid.centre_range(lo, hi) else {
        return;
    };
    for iy in y0..=y1 {
        let cy = grid.min_xy[1] + (iy as f64 + 0.5) * grid.cell_m;
        for ix in x0..=x1 {
            let c = [grid.min_xy[0] + (ix as f64 + 0.5) * grid.cell_m, cy];
            if (0..3).all(|e| s * cross2(p[e], p[(e + 1) % 3], c) >= 0.0) {
                visit(iy * grid.nx + ix);
            }
        }
    }
}

/// The holes of a map in a footprint; see the module docs.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct HoleReport {
    /// Interior holes that hold footprint cells.
    pub interior_holes: usize,
    /// Their footprint area, m^2.
    pub interior_hole_area_m2: f64,
    pub largest_interior_hole_m2: f64,
    /// Top-down area of the footprint and of the map inside it, m^2.
    pub footprint_area_m2: f64,
    pub covered_footprint_area_m2: f64,
    /// Footprint the map leaves uncovered at its edges (not enclosed by it), m^2.
    pub uncovered_edge_area_m2: f64,
}

/// Per cell, what [`holes`] found: 0 covered by the map, 1 interior hole (in the
/// footprint), 2 uncovered footprint at the map's edge, 3 neither.
pub fn holes(grid: &TopDownGrid, map: &[bool], footprint: &[bool]) -> (HoleReport, Vec<u8>) {
    let (nx, ny) = (grid.nx, grid.ny);
    let n = grid.len();
    assert!(
        map.len() == n && footprint.len() == n,
        "coverage rasters must match the grid"
    );
    // Uncovered cells reachable from the border (4-connected) are outside the map.
    let mut outside = vec![false; n];
    let mut stack: Vec<usize> = Vec::new();
    let seed = |i: usize, outside: &mut Vec<bool>, stack: &mut Vec<usize>| {
        if !map[i] && !outside[i] {
            outside[i] = true;
            stack.push(i);
        }
    };
    for ix in 0..nx {
        seed(ix, &mut outside, &mut stack);
        seed((ny - 1) * nx + ix, &mut outside, &mut stack);
    }
    for iy in 0..ny {
        seed(iy * nx, &mut outside, &mut stack);
        seed(iy * nx + nx - 1, &mut outside, &mut stack);
    }
    while let Some(i) = stack.pop() {
        let (ix, iy) = (i % nx, i / nx);
        let mut push = |j: usize| seed(j, &mut outside, &mut stack);
        if ix > 0 {
            push(i - 1);
        }
        if ix + 1 < nx {
            push(i + 1);
        }
        if iy > 0 {
            push(i - nx);
        }
        if iy + 1 < ny {
            push(i + nx);
        }
    }
    // Enclosed components.
    let cell = grid.cell_area_m2();
    let mut label = vec![3u8; n];
    let mut report = HoleReport::default();
    let mut seen = vec![false; n];
    for i in 0..n {
        if map[i] {
            label[i] = 0;
            if footprint[i] {
                report.covered_footprint_area_m2 += cell;
            }
        }
        if footprint[i] {
            report.footprint_area_m2 += cell;
            if outside[i] {
                label[i] = 2;
                report.uncovered_edge_area_m2 += cell;
            }
        }
    }
    for start in 0..n {
        if map[start] || outside[start] || seen[start] {
            continue;
        }
        seen[start] = true;
        stack.push(start);
        let mut area = 0.0;
        while let Some(i) = stack.pop() {
            if footprint[i] {
                area += cell;
                label[i] = 1;
            }
            let (ix, iy) = (i % nx, i / nx);
            let neighbours = [
                (ix > 0).then(|| i - 1),
                (ix + 1 < nx).then(|| i + 1),
                (iy > 0).then(|| i - nx),
                (iy + 1 < ny).then(|| i + nx),
            ];
            for j in neighbours.into_iter().flatten() {
                if !map[j] && !seen[j] {
                    seen[j] = true;
                    stack.push(j);
                }
            }
        }
        if area > 0.0 {
            report.interior_holes += 1;
            report.interior_hole_area_m2 += area;
            report.largest_interior_hole_m2 = report.largest_interior_hole_m2.max(area);
        }
    }
    (report, label)
}

/// The true surface from above: the highest ground-truth point per cell.
#[derive(Debug, Clone)]
pub struct TrueSurface {
    pub grid: TopDownGrid,
    /// Highest z per cell, metres; NaN where no point fell.
    pub top_z_m: Vec<f64>,
    /// Steepest slope to a 4-neighbour with data, degrees; NaN where unknown.
    pub slope_deg: Vec<f64>,
    pub z_min_m: f64,
    pub z_max_m: f64,
}

impl TrueSurface {
    /// From world points of the ground truth (non-finite ones are skipped) on `grid`.
    pub fn from_points<'a>(
        grid: TopDownGrid,
        points: impl IntoIterator<Item = &'a Vector3<f64>>,
    ) -> Result<Self, GeometryError> {
        let mut top = vec![f64::NAN; grid.len()];
        let (mut z_min, mut z_max) = (f64::INFINITY, f64::NEG_INFINITY);
        for p in points {
            if !(p.x.is_finite() && p.y.is_finite() && p.z.is_finite()) {
                continue;
            }
            z_min = z_min.min(p.z);
            z_max = z_max.max(p.z);
            if let Some((ix, iy)) = grid.cell_of([p.x, p.y]) {
                let t = &mut top[iy * grid.nx + ix];
                if t.is_nan() || *t < p.z {
                    *t = p.z;
                }
            }
        }
        if z_min > z_max {
            return Err(GeometryError::EmptyMesh("no finite ground-truth point"));
        }
        let (nx, ny) = (grid.nx, grid.ny);
        let mut slope = vec![f64::NAN; grid.len()];
        for iy in 0..ny {
            for ix in 0..nx {
                let i = iy * nx + ix;
                if top[i].is_nan() {
                    continue;
                }
                let neighbours = [
                    (ix > 0).then(|| i - 1),
                    (ix + 1 < nx).then(|| i + 1),
                    (iy > 0).then(|| i - nx),
                    (iy + 1 < ny).then(|| i + nx),
                ];
                let rise = neighbours
                    .into_iter()
                    .flatten()
                    .filter(|&j| top[j].is_finite())
                    .map(|j| (top[j] - top[i]).abs())
                    .fold(f64::NAN, f64::max);
                if rise.is_finite() {
                    slope[i] = (rise / grid.cell_m).atan().to_degrees();
                }
            }
        }
        Ok(Self {
            grid,
            top_z_m: top,
            slope_deg: slope,
            z_min_m: z_min,
            z_max_m: z_max,
        })
    }

    /// Steepest known slope of the cells under the x-y box `lo..hi` grown by one cell.
    fn steepest_under(&self, lo: [f64; 2], hi: [f64; 2]) -> Option<f64> {
        self.steepest_near(lo, hi, 1.5 * self.grid.cell_m)
    }

    /// Steepest known slope of the cells whose centres lie in the x-y box `lo..hi` grown by
    /// `grow` metres.
    fn steepest_near(&self, lo: [f64; 2], hi: [f64; 2], grow: f64) -> Option<f64> {
        let g = &self.grid;
        let [x0, x1, y0, y1] =
            g.centre_range([lo[0] - grow, lo[1] - grow], [hi[0] + grow, hi[1] + grow])?;
        let mut best: Option<f64> = None;
        for iy in y0..=y1 {
            for ix in x0..=x1 {
                let s = self.slope_deg[iy * g.nx + ix];
                if s.is_finite() {
                    best = Some(best.map_or(s, |b: f64| b.max(s)));
                }
            }
        }
        best
    }
}

/// What counts as a fin; see the module docs.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct FinParams {
    pub steep_deg: f64,
    pub excess_deg: f64,
    pub height_tolerance_m: f64,
    /// A fin with a true cell at least `steep_deg - excess_deg` steep within this distance
    /// of its x-y bounds is counted apart, as a wall placed off the true one (depth noise
    /// moves walls), not a curtain or spike over flat ground; the fin count itself is
    /// unchanged.
    pub wall_reach_m: f64,
    /// A fin face (or a vertex outside the height range) whose highest point lies more
    /// than this below the map's own upper surface at its x-y centre is counted apart as
    /// hidden under the map: what a view from above never shows, an oblique one does.
    pub hidden_depth_m: f64,
}

impl Default for FinParams {
    fn default() -> Self {
        Self {
            steep_deg: 60.0,
            excess_deg: 30.0,
            height_tolerance_m: 2.0,
            wall_reach_m: 3.0,
            hidden_depth_m: 1.0,
        }
    }
}

/// The fins of a map; see the module docs.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct FinReport {
    pub fin_faces: usize,
    /// 3D area of the fin faces and of the whole map, m^2.
    pub fin_area_m2: f64,
    pub map_area_m2: f64,
    pub fin_area_frac: f64,
    /// Of the fin area, what lies near a true wall ([`FinParams::wall_reach_m`]), m^2, and
    /// its share of the map's area (the rest is curtains and spikes over flatter ground).
    pub fin_area_near_walls_m2: f64,
    pub fin_area_near_walls_frac: f64,
    /// Of the fin area, what lies under the map's own upper surface
    /// ([`FinParams::hidden_depth_m`]), m^2, and its share of the map's area.
    pub fin_area_hidden_m2: f64,
    pub fin_area_hidden_frac: f64,
    /// Faces over known true cells (the others cannot be judged).
    pub judged_faces: usize,
    /// Vertices more than the tolerance below or above the true height range.
    pub vertices_outside_height_range: usize,
    /// Of those, the ones under the map's own upper surface.
    pub vertices_outside_hidden: usize,
    /// The furthest any vertex lies outside the true height range, metres (0 inside).
    pub max_outside_height_m: f64,
    pub true_z_min_m: f64,
    pub true_z_max_m: f64,
    pub map_z_min_m: f64,
    pub map_z_max_m: f64,
}

/// Fins of `mesh` (world frame) over `truth`, and whether each face is one.
pub fn fins(mesh: &TriMesh, truth: &TrueSurface, params: &FinParams) -> (FinReport, Vec<bool>) {
    let mut report = FinReport {
        true_z_min_m: truth.z_min_m,
        true_z_max_m: truth.z_max_m,
        map_z_min_m: f64::INFINITY,
        map_z_max_m: f64::NEG_INFINITY,
        ..Default::default()
    };
    let mut is_fin = vec![false; mesh.faces.len()];
    let top = map_top_z(mesh, &truth.grid);
    let hidden_at = |p: [f64; 2], z: f64| {
        truth
            .grid
            .cell_of(p)
            .is_some_and(|(ix, iy)| top[iy * truth.grid.nx + ix] > z + params.hidden_depth_m)
    };
    for (fi, f) in mesh.faces.iter().enumerate() {
        let [a, b, c] = f.map(|i| mesh.vertices[i as usize]);
        let n = (b - a).cross(&(c - a));
        let area = 0.5 * n.norm();
        if !area.is_finite() {
            continue;
        }
        report.map_area_m2 += area;
        if area < 1e-12 {
            continue;
        }
        let slope_deg = (n.z.abs() / n.norm()).clamp(0.0, 1.0).acos().to_degrees();
        let lo = [a.x.min(b.x).min(c.x), a.y.min(b.y).min(c.y)];
        let hi = [a.x.max(b.x).max(c.x), a.y.max(b.y).max(c.y)];
        let Some(true_slope) = truth.steepest_under(lo, hi) else {
            continue;
        };
        report.judged_faces += 1;
        if slope_deg >= params.steep_deg && slope_deg > true_slope + params.excess_deg {
            is_fin[fi] = true;
            report.fin_faces += 1;
            report.fin_area_m2 += area;
            let wall = truth
                .steepest_near(lo, hi, params.wall_reach_m)
                .is_some_and(|s| s >= params.steep_deg - params.excess_deg);
            if wall {
                report.fin_area_near_walls_m2 += area;
            }
            let centre = (a + b + c) / 3.0;
            if hidden_at([centre.x, centre.y], a.z.max(b.z).max(c.z)) {
                report.fin_area_hidden_m2 += area;
            }
        }
    }
    for v in &mesh.vertices {
        if !v.z.is_finite() {
            continue;
        }
        report.map_z_min_m = report.map_z_min_m.min(v.z);
        report.map_z_max_m = report.map_z_max_m.max(v.z);
        let outside = (truth.z_min_m - v.z).max(v.z - truth.z_max_m).max(0.0);
        report.max_outside_height_m = report.max_outside_height_m.max(outside);
        if outside > params.height_tolerance_m {
            report.vertices_outside_height_range += 1;
            if hidden_at([v.x, v.y], v.z) {
                report.vertices_outside_hidden += 1;
            }
        }
    }
    let share = |a: f64| {
        if report.map_area_m2 > 0.0 {
            a / report.map_area_m2
        } else {
            0.0
        }
    };
    report.fin_area_frac = share(report.fin_area_m2);
    report.fin_area_near_walls_frac = share(report.fin_area_near_walls_m2);
    report.fin_area_hidden_frac = share(report.fin_area_hidden_m2);
    (report, is_fin)
}

/// Per cell of `grid`: the highest z of `mesh` above the cell's centre (its faces'
/// planes there), metres; NaN where no face covers the centre.
pub fn map_top_z(mesh: &TriMesh, grid: &TopDownGrid) -> Vec<f64> {
    let mut top = vec![f64::NAN; grid.len()];
    for f in &mesh.faces {
        let Some(p) = face_xy(mesh, f) else { continue };
        let z = f.map(|i| mesh.vertices[i as usize].z);
        let area2 = cross2(p[0], p[1], p[2]);
        for_each_cell_of_face(mesh, f, grid, |i| {
            let c = grid.centre(i);
            let w = [
                cross2(p[1], p[2], c) / area2,
                cross2(p[2], p[0], c) / area2,
                cross2(p[0], p[1], c) / area2,
            ];
            let zc = w[0] * z[0] + w[1] * z[1] + w[2] * z[2];
            if zc.is_finite() && !(top[i] >= zc) {
                top[i] = zc;
            }
        });
    }
    top
}

fn face_xy(mesh: &TriMesh, f: &[u32; 3]) -> Option<[[f64; 2]; 3]> {
    let p = f.map(|i| mesh.vertices.get(i as usize).map(|v| [v.x, v.y]));
    match p {
        [Some(a), Some(b), Some(c)] if [a, b, c].iter().flatten().all(|x| x.is_finite()) => {
            Some([a, b, c])
        }
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A flat n x n grid of 1 m squares at height `z`, two faces per square, with the
    /// squares in `skip` left out.
    fn flat_grid(n: usize, z: f64, skip: &[(usize, usize)]) -> TriMesh {
        let mut v = Vec::new();
        for iy in 0..=n {
            for ix in 0..=n {
                v.push(Vector3::new(ix as f64, iy as f64, z));
            }
        }
        let id = |ix: usize, iy: usize| (iy * (n + 1) + ix) as u32;
        let mut f = Vec::new();
        for iy in 0..n {
            for ix in 0..n {
                if skip.contains(&(ix, iy)) {
                    continue;
                }
                f.push([id(ix, iy), id(ix + 1, iy), id(ix + 1, iy + 1)]);
                f.push([id(ix, iy), id(ix + 1, iy + 1), id(ix, iy + 1)]);
            }
        }
        TriMesh::new(v, f)
    }

    #[test]
    fn the_covered_area_counts_ground_once_whatever_the_layers() {
        let one = flat_grid(10, 0.0, &[(4, 4), (4, 5)]);
        let (area, cell) = covered_area_m2(&one, 0.1).expect("area");
        assert_eq!(cell, 0.1);
        assert!((area - 98.0).abs() < 1e-6, "{area}");
        // The same ground twice (a second layer 3 m up): still 98 m².
        let mut two = one.clone();
        let n = two.vertices.len() as u32;
        two.vertices
            .extend(one.vertices.iter().map(|v| v + Vector3::new(0.0, 0.0, 3.0)));
        two.faces
            .extend(one.faces.iter().map(|f| [f[0] + n, f[1] + n, f[2] + n]));
        let (area2, _) = covered_area_m2(&two, 0.1).expect("area");
        assert_eq!(area2, area);
        // A wide map takes a coarser cell, within the cell budget.
        let wide = TriMesh::new(
            vec![
                Vector3::new(0.0, 0.0, 0.0),
                Vector3::new(10_000.0, 0.0, 0.0),
                Vector3::new(0.0, 10_000.0, 0.0),
            ],
            vec![[0, 1, 2]],
        );
        let (area, cell) = covered_area_m2(&wide, 0.1).expect("area");
        assert!((cell - 5.0).abs() < 1e-9, "{cell}");
        assert!((area / 5.0e7 - 1.0).abs() < 0.01, "{area}");
        assert!(covered_area_m2(&TriMesh::new(vec![], vec![]), 0.1).is_none());
    }

    #[test]
    fn a_missing_square_inside_is_one_interior_hole_of_its_area() {
        let footprint = flat_grid(10, 0.0, &[]);
        let map = flat_grid(10, 0.0, &[(4, 4), (4, 5)]);
        let grid = TopDownGrid::over_meshes(&[&footprint], 0.1).expect("grid");
        let fp = top_down_coverage(&footprint, &grid);
        let cov = top_down_coverage(&map, &grid);
        let (r, labels) = holes(&grid, &cov, &fp);
        assert_eq!(r.interior_holes, 1);
        // Two 1 m squares: 10 x 20 cells of 0.01 m^2 (cell centres never lie on edges).
        assert!((r.interior_hole_area_m2 - 2.0).abs() < 1e-9, "{r:?}");
        assert!((r.footprint_area_m2 - 100.0).abs() < 1e-9, "{r:?}");
        assert_eq!(r.uncovered_edge_area_m2, 0.0);
        assert_eq!(labels.iter().filter(|l| **l == 1).count(), 200);
        // The footprint itself has no hole.
        assert_eq!(holes(&grid, &fp, &fp).0.interior_holes, 0);
    }

    #[test]
    fn a_notch_at_the_edge_is_uncovered_footprint_not_a_hole() {
        let footprint = flat_grid(10, 0.0, &[]);
        let map = flat_grid(10, 0.0, &[(0, 4), (1, 4), (7, 7)]);
        let grid = TopDownGrid::over_meshes(&[&footprint], 0.1).expect("grid");
        let (r, _) = holes(
            &grid,
            &top_down_coverage(&map, &grid),
            &top_down_coverage(&footprint, &grid),
        );
        assert_eq!(r.interior_holes, 1, "{r:?}");
        assert!((r.interior_hole_area_m2 - 1.0).abs() < 1e-9, "{r:?}");
        // The notch: 2 m x 1 m open to the outside.
        assert!((r.uncovered_edge_area_m2 - 2.0).abs() < 1e-9, "{r:?}");
    }

    #[test]
    fn unseen_ground_enclosed_by_the_map_is_not_a_hole() {
        // Two strips joined at their ends enclose ground that no keyframe saw.
        let skip: Vec<(usize, usize)> = (2..8).flat_map(|x| (2..8).map(move |y| (x, y))).collect();
        let both = flat_grid(10, 0.0, &skip);
        let grid = TopDownGrid::over_meshes(&[&both], 0.1).expect("grid");
        let cov = top_down_coverage(&both, &grid);
        let (r, _) = holes(&grid, &cov, &cov);
        assert_eq!(r.interior_holes, 0, "{r:?}");
    }

    #[test]
    fn a_spike_over_flat_ground_is_a_fin_a_wall_over_a_wall_is_not() {
        let flat = flat_grid(20, 5.0, &[]);
        let points: Vec<Vector3<f64>> = (0..=200)
            .flat_map(|ix| {
                (0..=200).map(move |iy| Vector3::new(ix as f64 * 0.1, iy as f64 * 0.1, 5.0))
            })
            .collect();
        let grid = TopDownGrid::over_meshes(&[&flat], 0.5).expect("grid");
        let truth = TrueSurface::from_points(grid, &points).expect("truth");
        let (r, _) = fins(&flat, &truth, &FinParams::default());
        assert_eq!(r.fin_faces, 0, "{r:?}");
        assert_eq!(r.vertices_outside_height_range, 0);
        assert_eq!(r.judged_faces, flat.faces.len());

        // One vertex 10 m up: its six faces rise at atan(10 / 1) = 84 degrees or
        // atan(10 / 0.707) = 86 degrees.
        let mut spike = flat.clone();
        let centre = 10 * 21 + 10;
        spike.vertices[centre].z = 15.0;
        let (r, is_fin) = fins(&spike, &truth, &FinParams::default());
        let around = spike
            .faces
            .iter()
            .filter(|f| f.contains(&(centre as u32)))
            .count();
        assert_eq!(around, 6);
        assert_eq!(r.fin_faces, 6, "{r:?}");
        assert_eq!(is_fin.iter().filter(|f| **f).count(), 6);
        assert_eq!(r.vertices_outside_height_range, 1);
        assert!((r.max_outside_height_m - 10.0).abs() < 1e-12);
        assert!(r.fin_area_frac > 0.0 && r.fin_area_frac < 0.2);
        assert_eq!(r.fin_area_near_walls_m2, 0.0, "{r:?}");
        // The spike is the map's upper surface: not hidden.
        assert_eq!(r.fin_area_hidden_m2, 0.0, "{r:?}");
        assert_eq!(r.vertices_outside_hidden, 0);

        // A funnel 10 m down under a second layer 3 m up: its faces are hidden fins, its
        // vertex a hidden outlier (the layer's vertices are outliers in plain sight).
        let mut buried = flat.clone();
        buried.vertices[centre].z = -5.0;
        let layer = flat_grid(20, 8.0, &[]);
        let base = buried.vertices.len() as u32;
        buried.vertices.extend_from_slice(&layer.vertices);
        buried
            .faces
            .extend(layer.faces.iter().map(|f| f.map(|i| i + base)));
        let (r, _) = fins(&buried, &truth, &FinParams::default());
        assert_eq!(r.fin_faces, 6, "{r:?}");
        assert!((r.fin_area_hidden_m2 - r.fin_area_m2).abs() < 1e-9, "{r:?}");
        assert_eq!(r.vertices_outside_height_range, 1 + layer.vertices.len());
        assert_eq!(r.vertices_outside_hidden, 1, "{r:?}");
        let top = map_top_z(&buried, &grid);
        let covered: Vec<f64> = top.iter().copied().filter(|z| !z.is_nan()).collect();
        // The 20 m x 20 m layer covers 40 x 40 cells of the (padded) grid.
        assert_eq!(covered.len(), 40 * 40);
        assert!(covered.iter().all(|z| (z - 8.0).abs() < 1e-9));

        // A true 10 m step 2 m beyond the spike's faces (x 9..11; the step at x = 13):
        // still a fin, counted near a wall (within 3 m); 5 m beyond (x = 16) it is not.
        let step_at = |x0: f64| -> Vec<Vector3<f64>> {
            points
                .iter()
                .map(|p| Vector3::new(p.x, p.y, if p.x > x0 { 15.0 } else { 5.0 }))
                .collect()
        };
        let truth = TrueSurface::from_points(grid, &step_at(13.0)).expect("truth");
        let (r, _) = fins(&spike, &truth, &FinParams::default());
        assert_eq!(r.fin_faces, 6, "{r:?}");
        assert!(
            (r.fin_area_near_walls_m2 - r.fin_area_m2).abs() < 1e-9,
            "{r:?}"
        );
        assert!((r.fin_area_near_walls_frac - r.fin_area_frac).abs() < 1e-12);
        let truth = TrueSurface::from_points(grid, &step_at(16.0)).expect("truth");
        let (r, _) = fins(&spike, &truth, &FinParams::default());
        assert_eq!(r.fin_faces, 6, "{r:?}");
        assert_eq!(r.fin_area_near_walls_m2, 0.0, "{r:?}");

        // The same spike where the truth has a 10 m step beside it is not a fin.
        let truth = TrueSurface::from_points(grid, &step_at(10.0)).expect("truth");
        let (r, _) = fins(&spike, &truth, &FinParams::default());
        assert_eq!(r.fin_faces, 0, "{r:?}");
        assert_eq!(r.vertices_outside_height_range, 0);
    }

    #[test]
    fn grids_refuse_bad_cells_and_huge_sizes() {
        for cell in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(TopDownGrid::over([0.0, 0.0], [1.0, 1.0], cell).is_err());
        }
        assert!(TopDownGrid::over([0.0, 0.0], [1e6, 1e6], 0.01).is_err());
        assert!(TopDownGrid::over([1.0, 0.0], [0.0, 1.0], 1.0).is_err());
        let g = TopDownGrid::over([0.0, 0.0], [10.0, 5.0], 1.0).expect("grid");
        assert_eq!((g.nx, g.ny), (14, 9));
        assert_eq!(g.cell_of([0.5, 0.5]), Some((2, 2)));
    }
}
