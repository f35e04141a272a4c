//! Compiles the .proto schema in pure Rust (protox), so no system `protoc` is needed.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "terrainmesh/v1/terrainmesh.proto";
    println!("cargo:rerun-if-changed={proto}");
    let fds = protox::compile([proto], ["."])?;
    prost_build::Config::new().compile_fds(fds)?;
    Ok(())
}
