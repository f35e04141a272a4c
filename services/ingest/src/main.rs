//! `terrainmesh-ingest [ROUTER_ENDPOINT]`: the keyframe ingest service alone.

use anyhow::Result;

#[tokio::main]
async fn main() -> Result<()> {
    terrainmesh_runtime::init_tracing();
    let connect = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "tcp/127.0.0.1:7447".into());
    let session = terrainmesh_runtime::ZenohConfig::client(&connect)
        .open()
        .await?;
    let shutdown = terrainmesh_runtime::ctrl_c_shutdown();
    terrainmesh_ingest::run(Default::default(), session, shutdown).await?;
    Ok(())
}
