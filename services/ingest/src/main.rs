//! `terrainmesh-ingest [ROUTER_ENDPOINT] [STATE_DIR]`: the keyframe ingest service alone
//! (`terrainmesh service ingest` has the full set of flags).

use anyhow::Result;

#[tokio::main]
async fn main() -> Result<()> {
    terrainmesh_runtime::init_tracing();
    let session = terrainmesh_runtime::client_session_from_args().await?;
    let shutdown = terrainmesh_runtime::ctrl_c_shutdown();
    let config = terrainmesh_ingest::IngestConfig {
        state_dir: std::env::args().nth(2).map(Into::into),
        ..Default::default()
    };
    terrainmesh_ingest::run(config, session, shutdown).await?;
    Ok(())
}
