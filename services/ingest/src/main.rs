//! `terrainmesh-ingest [ROUTER_ENDPOINT]`: the keyframe ingest service alone.

use anyhow::Result;

#[tokio::main]
async fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .init();
    let connect = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "tcp/127.0.0.1:7447".into());
    let session = terrainmesh_runtime::ZenohConfig::client(&connect)
        .open()
        .await?;
    let (trigger, shutdown) = terrainmesh_runtime::shutdown_pair();
    tokio::spawn(async move {
        let _ = tokio::signal::ctrl_c().await;
        trigger.trigger();
    });
    terrainmesh_ingest::run(Default::default(), session, shutdown).await?;
    Ok(())
}
