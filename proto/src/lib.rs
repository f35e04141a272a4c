//! The terrainmesh wire contract: the protobuf schema (`terrainmesh/v1/terrainmesh.proto`,
//! compiled in pure Rust by protox + prost), the zenoh key expressions ([`keys`]), and the one
//! codec ([`codec`]) between wire messages and the domain types of
//! `terrainmesh_geometry::keyframe`.

/// Generated protobuf types, package `terrainmesh.v1`.
#[allow(missing_debug_implementations, clippy::all)]
pub mod pb {
    include!(concat!(env!("OUT_DIR"), "/terrainmesh.v1.rs"));
}

pub mod codec;
pub mod keys;

pub use codec::WireError;
pub use pb::ErrorCode;
