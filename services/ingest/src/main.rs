//! `terrainmesh-ingest [ROUTER_ENDPOINT]`: the keyframe ingest service alone.

use anyhow::Result;

#[tokio::main]
async fn main() -> Result<()> {
    terrainmesh_runtime::init_tracing();
    let session = terrainmesh_runtime::client_session_from_args().await?;
    let shutdown = terrainmesh_runtime::ctrl_c_shutdown();
    terrainmesh_ingest::run(Default::default(), session, shutdown).await?;
    Ok(())
}
