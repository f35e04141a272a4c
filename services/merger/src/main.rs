//! `terrainmesh-merger [ROUTER_ENDPOINT] [HTTP_ADDR] [STATE_DIR]`: the map merger alone.

use anyhow::Result;

#[tokio::main]
async fn main() -> Result<()> {
    terrainmesh_runtime::init_tracing();
    let mut args = std::env::args().skip(1);
    let connect = args
        .next()
        .unwrap_or_else(|| terrainmesh_runtime::DEFAULT_ROUTER_ENDPOINT.into());
    let http_addr = args
        .next()
        .unwrap_or_else(|| "127.0.0.1:8080".into())
        .parse()?;
    let state_dir = args.next().map(Into::into);
    let session = terrainmesh_runtime::ZenohConfig::client(&connect)
        .open()
        .await?;
    let shutdown = terrainmesh_runtime::ctrl_c_shutdown();
    let config = terrainmesh_merger::MergerConfig {
        http_addr,
        state_dir,
        metrics: terrainmesh_runtime::Metrics::new(),
        ..Default::default()
    };
    terrainmesh_merger::run(config, session, shutdown).await?;
    Ok(())
}
