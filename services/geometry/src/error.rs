use thiserror::Error;

/// Errors of the geometry crate. Each names what was wrong with the input.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum GeometryError {
    #[error("no sparse depth points were given")]
    NoSparsePoints,
    #[error("sparse point {index}: depth {depth_m} m is not a finite positive number")]
    BadDepth { index: usize, depth_m: f64 },
    #[error("sparse point {index}: pixel ({u}, {v}) is not inside the {width}x{height} image")]
    PointOutsideImage {
        index: usize,
        u: f64,
        v: f64,
        width: u32,
        height: u32,
    },
    #[error("quaternion (x {x}, y {y}, z {z}, w {w}) is not unit length (norm {norm})")]
    NonUnitQuaternion {
        x: f64,
        y: f64,
        z: f64,
        w: f64,
        norm: f64,
    },
    #[error("intrinsics are invalid: {0}")]
    BadIntrinsics(String),
    #[error("grid size {0} is invalid: need at least 2 vertices per side")]
    BadGridSize(usize),
    #[error("image buffer has {got} elements, expected {expected} for {width}x{height}")]
    BadImageSize {
        got: usize,
        expected: usize,
        width: u32,
        height: u32,
    },
    #[error("{0} image mismatch: {1}")]
    Mismatch(&'static str, String),
    #[error("pose line {line}: {reason}")]
    BadPoseLine { line: usize, reason: String },
    #[error("sparse linear solve failed: {0}")]
    Solver(String),
    #[error("too few points for a triangulation: {0} distinct pixel positions")]
    TooFewPoints(usize),
    #[error("top-down grid is invalid: {0}")]
    BadTopDownGrid(String),
    #[error("CRS: {0}")]
    BadCrs(String),
    #[error("export: {0}")]
    BadExport(String),
    #[error("mesh is empty: {0}")]
    EmptyMesh(&'static str),
}
