//! `terrainmesh-reconstruct`: one reconstruction worker (see the library docs).

use anyhow::Result;

#[tokio::main]
async fn main() -> Result<()> {
    terrainmesh_runtime::init_tracing();
    let session = terrainmesh_runtime::client_session_from_args().await?;
    let shutdown = terrainmesh_runtime::ctrl_c_shutdown();
    terrainmesh_reconstruct::run(Default::default(), session, shutdown).await?;
    Ok(())
}
