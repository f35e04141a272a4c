//! Classes for the points of a cloud that has none: a ground filter, the height above
//! that ground, and colour rules.
//!
//! Photogrammetric clouds (Brighton) carry no classes, and some LiDAR tiles leave trees
//! and buildings "unclassified" (Autzen's class 1; Delft's trees). Training a segmenter
//! on their real colours needs labels, so [`derive_classes`] gives such points an ASPRS
//! class by rules a person can check:
//!
//! 1. **Ground surface**: the lowest point per cell (`cell_m`), then the progressive
//!    morphological filter of Zhang et al. (2003): openings (erosion then dilation) with
//!    windows growing to `max_window_m`; a cell rising more than
//!    `dh0_m + slope * (window growth)` (at most `dh_max_m`) above its opening is off the
//!    ground. The ground cells' heights, with the others filled from their neighbours, are
//!    the ground surface, read bilinearly between cell centres.
//! 2. **Height above ground** (`hag`) of each point decides its kind: below
//!    `ground_tolerance_m` it lies on the ground, from `high_m` up it is a tree or a
//!    building, between is low clutter (bushes, cars, benches).
//! 3. **On the ground**: road (ASPRS 11) where `roads` is on and the colour is asphalt
//!    (saturation at most `road_max_saturation`, value in `road_value`), otherwise ground
//!    (2). Without colours: ground. Colour tells asphalt from grass (Brighton's park), not
//!    from grey fields or paved paths (France's tile, Autzen's paths): `roads` is off there.
//! 4. **High**: vegetation (5) where the colour is green (excess green
//!    `(2g - r - b) / (r + g + b)` above `green_min`), otherwise building (6). Without
//!    colours a high point is left unclassified: shape alone did not tell trees from roofs
//!    (a plane-fit roughness and a beam-penetration share both called most of Delft's and
//!    Sevilla's pitched roofs trees; training/README.md has the figures).
//! 5. **Low clutter**: vegetation (3) where green; otherwise left unclassified (1), which
//!    the TerrainMesh classes map to unknown and training ignores: a car is road in
//!    SensatUrban's classes, a bench ground, and the rules cannot tell them apart.
//!
//! [`ClassSource::FillUnclassified`] derives only the points the file leaves at ASPRS 0 or
//! 1; [`ClassSource::DeriveAll`] ignores the file's classes (how [`agreement`] checks the
//! rules against a classified tile).

use crate::DatasetError;
use crate::lidar::{PointCloud, terrainmesh_class};
use terrainmesh_geometry::classes;

/// The most cells the ground filter's grid may have (1 m cells over 10 x 10 km; a few
/// grids of this size fit in memory).
const MAX_GRID_CELLS: f64 = 1e8;

/// Where a rendered surface's classes come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ClassSource {
    /// The file's classes as they are.
    #[default]
    File,
    /// The file's classes; points it leaves never classified (0) or unclassified (1) get
    /// derived ones.
    FillUnclassified,
    /// Derived classes for every point (the file's are ignored).
    DeriveAll,
}

impl std::str::FromStr for ClassSource {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "file" => Ok(Self::File),
            "fill" => Ok(Self::FillUnclassified),
            "derive" => Ok(Self::DeriveAll),
            other => Err(format!(
                "unknown class source `{other}` (file, fill or derive)"
            )),
        }
    }
}

/// The thresholds of the rules (module docs). The ground filter's are the usual ones of
/// Zhang et al. for 1 m cells; the colour thresholds were read off Brighton's colours
/// (its asphalt loop against its grass); `terrainmesh dataset check-classes` checks them
/// against the classified tiles (France, Delft, Sevilla; figures in training/README.md).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ClassRules {
    pub cell_m: f64,
    pub max_window_m: f64,
    pub slope: f64,
    pub dh0_m: f64,
    pub dh_max_m: f64,
    pub ground_tolerance_m: f64,
    pub high_m: f64,
    /// Whether asphalt-coloured ground becomes road at all (off where paths and grey
    /// fields share the colour, as on Autzen's and France's tiles).
    pub roads: bool,
    pub road_max_saturation: f64,
    /// Value (max channel / 255) range of asphalt, `[low, high]`.
    pub road_value: [f64; 2],
    pub green_min: f64,
}

impl Default for ClassRules {
    fn default() -> Self {
        Self {
            cell_m: 1.0,
            max_window_m: 33.0,
            slope: 0.3,
            dh0_m: 0.3,
            dh_max_m: 3.0,
            ground_tolerance_m: 0.5,
            high_m: 2.0,
            roads: true,
            road_max_saturation: 0.12,
            road_value: [0.15, 0.9],
            green_min: 0.05,
        }
    }
}

/// Where a surface's classes come from and, when derived, by which thresholds.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ClassLabels {
    pub source: ClassSource,
    pub rules: ClassRules,
}

impl ClassLabels {
    /// The file's classes as they are.
    pub fn file() -> Self {
        Self::default()
    }
}

/// Points given each ASPRS class by [`derive_classes`].
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct DerivedCounts {
    pub ground: usize,
    pub road: usize,
    pub low_vegetation: usize,
    pub high_vegetation: usize,
    pub building: usize,
    pub left_unclassified: usize,
    /// Points whose file class was kept.
    pub kept: usize,
}

/// A grid over the cloud's xy bounds.
struct Grid {
    lo: [f64; 2],
    cell_m: f64,
    nx: usize,
    ny: usize,
}

impl Grid {
    /// A grid of `cell_m` cells over the cloud, refused when the cell is not positive or
    /// the grid would pass [`MAX_GRID_CELLS`].
    fn over(cloud: &PointCloud, cell_m: f64) -> Result<Self, DatasetError> {
        if !(cell_m > 0.0) {
            return Err(DatasetError::Invalid(format!(
                "class rules: cell {cell_m} m is not positive"
            )));
        }
        let (lo, hi) = cloud.xy_bounds();
        let (nx, ny) = (
            (hi[0] - lo[0]) / cell_m + 1.0,
            (hi[1] - lo[1]) / cell_m + 1.0,
        );
        if !(nx * ny <= MAX_GRID_CELLS) {
            return Err(DatasetError::Invalid(format!(
                "class rules: {cell_m} m cells over {:.0} x {:.0} m make {:.3e} cells (at most {MAX_GRID_CELLS:.0e})",
                hi[0] - lo[0],
                hi[1] - lo[1],
                nx * ny
            )));
        }
        Ok(Self {
            lo,
            cell_m,
            nx: nx.floor() as usize,
            ny: ny.floor() as usize,
        })
    }

    fn cell_of(&self, p: &[f64; 3]) -> usize {
        let c = (((p[0] - self.lo[0]) / self.cell_m).floor() as usize).min(self.nx - 1);
        let r = (((p[1] - self.lo[1]) / self.cell_m).floor() as usize).min(self.ny - 1);
        r * self.nx + c
    }

    /// Bilinear between cell centres, clamped at the border.
    fn sample(&self, values: &[f64], x: f64, y: f64) -> f64 {
        let fx = ((x - self.lo[0]) / self.cell_m - 0.5).clamp(0.0, (self.nx - 1) as f64);
        let fy = ((y - self.lo[1]) / self.cell_m - 0.5).clamp(0.0, (self.ny - 1) as f64);
        let (c0, r0) = (fx.floor() as usize, fy.floor() as usize);
        let (c1, r1) = ((c0 + 1).min(self.nx - 1), (r0 + 1).min(self.ny - 1));
        let (tx, ty) = (fx - c0 as f64, fy - r0 as f64);
        let v = |r: usize, c: usize| values[r * self.nx + c];
        let top = v(r0, c0) * (1.0 - tx) + v(r0, c1) * tx;
        let bottom = v(r1, c0) * (1.0 - tx) + v(r1, c1) * tx;
        top * (1.0 - ty) + bottom * ty
    }

    /// Fills the NaN cells from the mean of their known 8-neighbours, ring by ring.
    /// False when there was nothing to fill from.
    fn fill(&self, values: &mut [f64]) -> bool {
        if values.iter().all(|v| v.is_nan()) {
            return false;
        }
        loop {
            let snapshot = values.to_vec();
            let mut missing = false;
            for r in 0..self.ny {
                for c in 0..self.nx {
                    let k = r * self.nx + c;
                    if !snapshot[k].is_nan() {
                        continue;
                    }
                    let (mut sum, mut n) = (0.0, 0usize);
                    for rr in r.saturating_sub(1)..=(r + 1).min(self.ny - 1) {
                        for cc in c.saturating_sub(1)..=(c + 1).min(self.nx - 1) {
                            let v = snapshot[rr * self.nx + cc];
                            if !v.is_nan() {
                                sum += v;
                                n += 1;
                            }
                        }
                    }
                    if n > 0 {
                        values[k] = sum / n as f64;
                    } else {
                        missing = true;
                    }
                }
            }
            if !missing {
                return true;
            }
        }
    }

    /// Min (`take_min`) or max over a square window of `radius` cells (separable).
    fn window(&self, values: &[f64], radius: usize, take_min: bool) -> Vec<f64> {
        let pick = |a: f64, b: f64| if take_min { a.min(b) } else { a.max(b) };
        let mut rows = vec![0.0; values.len()];
        for r in 0..self.ny {
            for c in 0..self.nx {
                let mut v = values[r * self.nx + c];
                for cc in c.saturating_sub(radius)..=(c + radius).min(self.nx - 1) {
                    v = pick(v, values[r * self.nx + cc]);
                }
                rows[r * self.nx + c] = v;
            }
        }
        let mut out = vec![0.0; values.len()];
        for r in 0..self.ny {
            for c in 0..self.nx {
                let mut v = rows[r * self.nx + c];
                for rr in r.saturating_sub(radius)..=(r + radius).min(self.ny - 1) {
                    v = pick(v, rows[rr * self.nx + c]);
                }
                out[r * self.nx + c] = v;
            }
        }
        out
    }
}

/// The ground surface of a cloud (step 1 of the module docs), per cell of `grid`.
fn ground_surface(cloud: &PointCloud, grid: &Grid, rules: &ClassRules) -> Option<Vec<f64>> {
    let mut zmin = vec![f64::NAN; grid.nx * grid.ny];
    for p in &cloud.xyz {
        let k = grid.cell_of(p);
        if zmin[k].is_nan() || p[2] < zmin[k] {
            zmin[k] = p[2];
        }
    }
    let empty: Vec<bool> = zmin.iter().map(|v| v.is_nan()).collect();
    let mut surface = zmin.clone();
    if !grid.fill(&mut surface) {
        return None;
    }
    let mut off_ground = vec![false; surface.len()];
    let max_radius = ((rules.max_window_m / rules.cell_m - 1.0) / 2.0).max(1.0) as usize;
    // Zhang et al.: the first window (3 cells) uses dh0 alone.
    let (mut radius, mut previous_window) = (1usize, 3usize);
    while radius <= max_radius {
        let window = 2 * radius + 1;
        let growth_m = (window - previous_window) as f64 * rules.cell_m;
        let dh = (rules.dh0_m + rules.slope * growth_m).min(rules.dh_max_m);
        let opened = grid.window(&grid.window(&surface, radius, true), radius, false);
        for k in 0..surface.len() {
            if surface[k] - opened[k] > dh {
                off_ground[k] = true;
            }
        }
        surface = opened;
        previous_window = window;
        radius *= 2;
    }
    let mut ground: Vec<f64> = (0..zmin.len())
        .map(|k| {
            if empty[k] || off_ground[k] {
                f64::NAN
            } else {
                zmin[k]
            }
        })
        .collect();
    grid.fill(&mut ground).then_some(ground)
}

/// Excess green `(2g - r - b) / (r + g + b)`, saturation and value of a colour.
fn colour_features(rgb: [u8; 3]) -> (f64, f64, f64) {
    let [r, g, b] = rgb.map(f64::from);
    let sum = (r + g + b).max(1.0);
    let max = r.max(g).max(b);
    let min = r.min(g).min(b);
    let saturation = if max > 0.0 { (max - min) / max } else { 0.0 };
    ((2.0 * g - r - b) / sum, saturation, max / 255.0)
}

/// Gives the points `source` selects an ASPRS class by the rules (module docs). `File`
/// changes nothing.
pub fn derive_classes(
    cloud: &mut PointCloud,
    source: ClassSource,
    rules: &ClassRules,
) -> Result<DerivedCounts, DatasetError> {
    if !cloud.las_class.iter().any(|&c| selects(source, c)) {
        return Ok(DerivedCounts {
            kept: cloud.xyz.len(),
            ..DerivedCounts::default()
        });
    }
    let hag = height_above_ground(cloud, rules)?;
    Ok(classify(cloud, source, rules, &hag))
}

/// Whether `source` derives a class for a point of file class `las_class`.
fn selects(source: ClassSource, las_class: u8) -> bool {
    match source {
        ClassSource::File => false,
        ClassSource::FillUnclassified => las_class <= 1,
        ClassSource::DeriveAll => true,
    }
}

/// Every point's height above the cloud's ground surface (steps 1 and 2 of the module
/// docs; the whole cloud makes the ground whatever the points' classes).
pub fn height_above_ground(
    cloud: &PointCloud,
    rules: &ClassRules,
) -> Result<Vec<f64>, DatasetError> {
    let grid = Grid::over(cloud, rules.cell_m)?;
    let ground = ground_surface(cloud, &grid, rules)
        .ok_or_else(|| DatasetError::Invalid("class rules: no ground cells".into()))?;
    Ok(cloud
        .xyz
        .iter()
        .map(|p| p[2] - grid.sample(&ground, p[0], p[1]))
        .collect())
}

/// [`derive_classes`] with the heights above ground already known
/// ([`height_above_ground`] of this cloud and rules), for deriving more than once.
pub fn classify(
    cloud: &mut PointCloud,
    source: ClassSource,
    rules: &ClassRules,
    hag: &[f64],
) -> DerivedCounts {
    let mut counts = DerivedCounts::default();
    for i in 0..cloud.xyz.len() {
        if !selects(source, cloud.las_class[i]) {
            counts.kept += 1;
            continue;
        }
        let (green, saturation, value) = colour_features(cloud.rgb[i]);
        let coloured = cloud.has_color;
        let is_green = coloured && green > rules.green_min;
        let h = hag[i];
        let class = if h < rules.ground_tolerance_m {
            let asphalt = coloured
                && rules.roads
                && saturation <= rules.road_max_saturation
                && (rules.road_value[0]..=rules.road_value[1]).contains(&value);
            if asphalt {
                counts.road += 1;
                11
            } else {
                counts.ground += 1;
                2
            }
        } else if h >= rules.high_m && coloured {
            if is_green {
                counts.high_vegetation += 1;
                5
            } else {
                counts.building += 1;
                6
            }
        } else if is_green {
            counts.low_vegetation += 1;
            3
        } else {
            counts.left_unclassified += 1;
            1
        };
        cloud.las_class[i] = class;
    }
    counts
}

/// How derived classes agree with a classified cloud's own, per TerrainMesh class.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ClassAgreement {
    /// Points compared: the file's class is a known TerrainMesh class.
    pub points: usize,
    /// `confusion[file][derived]` over TerrainMesh classes 0..5 (points only).
    pub confusion: [[usize; classes::COUNT]; classes::COUNT],
    /// IoU per class present in the file (class names as in `classes::NAMES`).
    pub iou: Vec<(String, f64)>,
    /// Share of compared points whose derived class is the file's.
    pub accuracy: f64,
}

/// Derives classes for every point of `cloud` inside `region` (`[x0, y0, x1, y1]`
/// fractions of its xy extent) and compares them with the file's classes there. The
/// ground surface is derived from the whole cloud.
pub fn agreement(
    cloud: &PointCloud,
    rules: &ClassRules,
    region: [f64; 4],
) -> Result<ClassAgreement, DatasetError> {
    let mut derived = cloud.clone();
    derive_classes(&mut derived, ClassSource::DeriveAll, rules)?;
    Ok(agreement_of(cloud, &derived, region))
}

/// [`agreement`] of a cloud with its classes derived by [`ClassSource::DeriveAll`]
/// (`derived`: the same points).
pub fn agreement_of(cloud: &PointCloud, derived: &PointCloud, region: [f64; 4]) -> ClassAgreement {
    let (lo, hi) = cloud.xy_bounds();
    let inside = |p: &[f64; 3]| {
        let fx = (p[0] - lo[0]) / (hi[0] - lo[0]).max(1e-9);
        let fy = (p[1] - lo[1]) / (hi[1] - lo[1]).max(1e-9);
        fx >= region[0] && fx <= region[2] && fy >= region[1] && fy <= region[3]
    };
    let mut confusion = [[0usize; classes::COUNT]; classes::COUNT];
    for (i, p) in cloud.xyz.iter().enumerate() {
        let file = terrainmesh_class(cloud.las_class[i]) as usize;
        if file == classes::UNKNOWN as usize || !inside(p) {
            continue;
        }
        confusion[file][terrainmesh_class(derived.las_class[i]) as usize] += 1;
    }
    let points: usize = confusion.iter().flatten().sum();
    let mut iou = Vec::new();
    for c in 1..classes::COUNT {
        let row: usize = confusion[c].iter().sum();
        if row == 0 {
            continue;
        }
        let column: usize = confusion.iter().map(|r| r[c]).sum();
        let inter = confusion[c][c];
        iou.push((
            classes::NAMES[c].to_string(),
            inter as f64 / (row + column - inter) as f64,
        ));
    }
    let correct: usize = (0..classes::COUNT).map(|c| confusion[c][c]).sum();
    ClassAgreement {
        points,
        confusion,
        iou,
        accuracy: correct as f64 / points.max(1) as f64,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 60 x 60 m scene on a 5 % slope at 2 points per m²: grey asphalt in the west
    /// third, brown-green grass elsewhere, a flat-roofed 12 x 12 m building 8 m high
    /// (grey roof) and a green, bumpy 8 m tree crown 10 m across, and a 1 m high grey
    /// box (a car). Returns the cloud and the true ASPRS class of every point.
    fn scene() -> (PointCloud, Vec<u8>) {
        let mut cloud = PointCloud {
            xyz: vec![],
            rgb: vec![],
            las_class: vec![],
            origin_native: [0.0, 0.0],
            unit_m: 1.0,
            has_color: true,
        };
        let mut truth = vec![];
        let step = 0.7;
        let n = (60.0 / step) as usize;
        for iy in 0..n {
            for ix in 0..n {
                let (x, y) = (ix as f64 * step, iy as f64 * step);
                let ground = 100.0 + 0.05 * x;
                let (dx, dy) = (x - 40.0, y - 40.0);
                let in_building = (10.0..22.0).contains(&x) && (35.0..47.0).contains(&y);
                let in_tree = dx * dx + dy * dy < 25.0;
                let in_car = (28.0..30.0).contains(&x) && (10.0..14.0).contains(&y);
                let (z, rgb, class) = if in_building {
                    (ground + 8.0, [150, 150, 155], 6)
                } else if in_tree {
                    let bump = 0.8 * ((x * 1.7).sin() * (y * 2.3).cos());
                    let crown = 8.0 - 0.1 * (dx * dx + dy * dy);
                    (ground + crown + bump, [60, 110, 40], 5)
                } else if in_car {
                    (ground + 1.0, [90, 90, 95], 1)
                } else if x < 20.0 {
                    (ground, [70, 70, 74], 11)
                } else {
                    (ground, [110, 140, 70], 2)
                };
                cloud.xyz.push([x, y, z]);
                cloud.rgb.push(rgb);
                cloud.las_class.push(0);
                truth.push(class);
            }
        }
        (cloud, truth)
    }

    #[test]
    fn rules_separate_ground_road_building_tree_and_leave_clutter_unknown() {
        let (mut cloud, truth) = scene();
        let counts = derive_classes(
            &mut cloud,
            ClassSource::FillUnclassified,
            &ClassRules::default(),
        )
        .expect("derive");
        assert_eq!(counts.kept, 0);
        let mut wrong = [0usize; 12];
        let mut total = [0usize; 12];
        for (i, &t) in truth.iter().enumerate() {
            total[t as usize] += 1;
            if cloud.las_class[i] != t {
                wrong[t as usize] += 1;
            }
        }
        for class in [1usize, 2, 5, 6, 11] {
            assert!(total[class] > 0);
            let share = wrong[class] as f64 / total[class] as f64;
            // The tree's rim is below 2 m above ground (low vegetation, 3), the rest exact.
            let allowed = if class == 5 { 0.25 } else { 0.02 };
            assert!(
                share <= allowed,
                "class {class}: {share:.3} of {} wrong",
                total[class]
            );
        }
    }

    #[test]
    fn fill_keeps_the_files_classes_and_file_changes_nothing() {
        let (mut cloud, _) = scene();
        cloud.las_class.iter_mut().step_by(3).for_each(|c| *c = 9);
        let before = cloud.las_class.clone();
        let counts =
            derive_classes(&mut cloud, ClassSource::File, &ClassRules::default()).expect("file");
        assert_eq!(cloud.las_class, before);
        assert_eq!(counts.kept, cloud.xyz.len());
        derive_classes(
            &mut cloud,
            ClassSource::FillUnclassified,
            &ClassRules::default(),
        )
        .expect("fill");
        for (i, c) in cloud.las_class.iter().enumerate() {
            if i % 3 == 0 {
                assert_eq!(*c, 9);
            } else {
                assert_ne!(*c, 0);
            }
        }
    }

    #[test]
    fn agreement_counts_only_known_file_classes_in_the_region() {
        let (mut cloud, truth) = scene();
        cloud.las_class = truth;
        let all = agreement(&cloud, &ClassRules::default(), [0.0, 0.0, 1.0, 1.0]).expect("all");
        // The car (ASPRS 1) is unknown in the file: not compared.
        let cars = cloud.las_class.iter().filter(|&&c| c == 1).count();
        assert_eq!(all.points, cloud.xyz.len() - cars);
        assert!(all.accuracy > 0.97, "{all:?}");
        let west = agreement(&cloud, &ClassRules::default(), [0.0, 0.0, 0.3, 1.0]).expect("west");
        assert!(west.points < all.points / 2);
        let road = west.iou.iter().find(|(n, _)| n == "road").expect("road");
        assert!(road.1 > 0.97, "{west:?}");
    }

    /// Without colours only the ground is derived: high and low points stay unclassified.
    #[test]
    fn colourless_clouds_get_ground_only() {
        let (mut cloud, truth) = scene();
        cloud.has_color = false;
        derive_classes(
            &mut cloud,
            ClassSource::FillUnclassified,
            &ClassRules::default(),
        )
        .expect("derive");
        for (i, &t) in truth.iter().enumerate() {
            let expected = match t {
                2 | 11 => 2,
                _ => 1,
            };
            // Points at the rims of the building and the crown may read as ground.
            if t == 2 || t == 11 {
                assert_eq!(cloud.las_class[i], expected, "point {i} of class {t}");
            } else {
                assert!(
                    matches!(cloud.las_class[i], 1 | 2),
                    "point {i} of class {t}"
                );
            }
        }
    }

    /// Rules that would need a grid too large for memory, or no cell size, are refused
    /// with an error, and the cloud keeps its classes.
    #[test]
    fn rules_that_need_an_impossible_grid_are_refused() {
        let (mut cloud, _) = scene();
        let before = cloud.las_class.clone();
        for cell_m in [1e-4, 0.0, f64::NAN] {
            let rules = ClassRules {
                cell_m,
                ..ClassRules::default()
            };
            let err =
                derive_classes(&mut cloud, ClassSource::DeriveAll, &rules).expect_err("refused");
            assert!(matches!(err, DatasetError::Invalid(_)), "{err}");
            assert_eq!(cloud.las_class, before);
        }
    }
}
