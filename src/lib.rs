//! The terrainmesh application: all services in one process ([`system`]) and the drone
//! side ([`drone`]). The command line (`src/main.rs`) is built on these.

pub mod deploy;
pub mod drone;
pub mod fuzz;
pub mod system;
