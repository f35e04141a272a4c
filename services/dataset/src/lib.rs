//! terrainmesh datasets: reading and writing the TerrainMesh folder layout, building
//! 2.5-D surfaces from LAS/LAZ point clouds or a procedural scene, planning drone flights
//! and rendering keyframes (RGB, depth, semantics, feature-like sparse depth).

pub mod derived_classes;
pub mod flight;
pub mod generate;
pub mod io;
pub mod layout;
pub mod lidar;
pub mod npy;
pub mod procedural;
pub mod render;
pub mod sparse;
pub mod surface;
pub mod viz;

use std::path::PathBuf;
use thiserror::Error;

/// Where the real data lives: `TERRAINMESH_DATA`, default `../shared/data`.
pub fn data_root() -> PathBuf {
    std::env::var_os("TERRAINMESH_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("../shared/data"))
}

#[derive(Debug, Error)]
pub enum DatasetError {
    #[error("{path}: {reason}")]
    Image { path: PathBuf, reason: String },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {reason}")]
    Las { path: PathBuf, reason: String },
    #[error("dataset layout: {0}")]
    Layout(String),
    #[error(transparent)]
    Geometry(#[from] terrainmesh_geometry::GeometryError),
    #[error("{0}")]
    Invalid(String),
}

impl DatasetError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }
}
