//! `terrainmesh bench-ingest`: how many keyframes a second ingest decodes, image-checks,
//! journals (fsync) and acknowledges, with camera-sized images, several drones at once and
//! no workers (nothing else competes for the cores).

use anyhow::{Context, Result};
use std::time::Instant;
use terrainmesh::system::{System, SystemConfig};
use terrainmesh_geometry::keyframe::{ImageData, Keyframe};

#[derive(clap::Args, Debug, Clone)]
pub struct BenchIngestArgs {
    /// Drones sending at once (each waits for its answer before the next keyframe).
    #[arg(long, default_value_t = 8)]
    pub drones: usize,
    /// Keyframes per drone.
    #[arg(long, default_value_t = 12)]
    pub frames: usize,
    #[arg(long, default_value_t = 4000)]
    pub width: u32,
    #[arg(long, default_value_t = 3000)]
    pub height: u32,
    /// `jpeg` or `png`.
    #[arg(long, default_value = "jpeg")]
    pub format: String,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// A keyframe whose image is the procedural frame tiled to `width` x `height`, its
/// intrinsics and keypoints scaled to match (ingest checks ranges, not geometry).
fn camera_keyframe(a: &BenchIngestArgs) -> Result<Keyframe> {
    let (frame, k) = crate::bench::bench_frame();
    let mut kf = terrainmesh::drone::keyframe_from_frame(&frame, k, 0, "bench", "drone-0")?;
    let (w, h) = (a.width, a.height);
    let tiled = crate::bench::tiled_rgb(&frame.rgb, w, h);
    let format = match a.format.as_str() {
        "jpeg" => image::ImageFormat::Jpeg,
        "png" => image::ImageFormat::Png,
        other => anyhow::bail!("--format {other}: jpeg or png"),
    };
    let bytes = crate::bench::encode_rgb(w, h, &tiled, format)?;
    let (sx, sy) = (w as f64 / k.width as f64, h as f64 / k.height as f64);
    kf.image = match format {
        image::ImageFormat::Png => ImageData::Png(bytes),
        _ => ImageData::Jpeg(bytes),
    };
    kf.intrinsics = terrainmesh_geometry::Intrinsics {
        fx: k.fx * sx,
        fy: k.fy * sy,
        cx: k.cx * sx,
        cy: k.cy * sy,
        width: w,
        height: h,
    };
    for p in &mut kf.keypoints {
        p.u *= sx;
        p.v *= sy;
    }
    Ok(kf)
}

pub async fn run(a: &BenchIngestArgs) -> Result<()> {
    let template = {
        let a = a.clone();
        tokio::task::spawn_blocking(move || camera_keyframe(&a)).await??
    };
    let payload_bytes = terrainmesh_proto::codec::encode_keyframe(&template).len();
    let state =
        std::env::temp_dir().join(format!("terrainmesh-bench-ingest-{}", std::process::id()));
    let total = a.drones * a.frames;
    let mut config = SystemConfig {
        workers: 0,
        state_dir: Some(state.clone()),
        ..Default::default()
    };
    config.ingest.limits.queue_capacity = total + 1;
    config.ingest.limits.retained_capacity = total + 1;
    config.ingest.rate_limit = None;
    let sys = System::start(config).await?;
    let started = Instant::now();
    let mut tasks = Vec::new();
    for d in 0..a.drones {
        let session = terrainmesh_runtime::ZenohConfig::client(&sys.router_endpoint)
            .open()
            .await?;
        let mut kf = template.clone();
        kf.id.drone_id = format!("drone-{d}");
        let frames = a.frames;
        tasks.push(tokio::spawn(async move {
            let drone = terrainmesh_drone::Drone::new(session.clone(), "bench", &kf.id.drone_id);
            let mut latencies = Vec::new();
            for i in 0..frames {
                kf.id.drone_seq = i as u64;
                let t = Instant::now();
                let d = drone
                    .send_with_retry(&kf, &terrainmesh_drone::RetryPolicy::default())
                    .await;
                anyhow::ensure!(
                    matches!(d, terrainmesh_drone::Delivery::Accepted { .. }),
                    "not accepted: {d:?}"
                );
                latencies.push(t.elapsed().as_secs_f64() * 1e3);
            }
            session
                .close()
                .await
                .map_err(|e| anyhow::anyhow!("closing: {e}"))?;
            Ok::<_, anyhow::Error>(latencies)
        }));
    }
    let mut latencies = Vec::new();
    for t in tasks {
        latencies.extend(t.await.context("drone task")??);
    }
    let seconds = started.elapsed().as_secs_f64();
    sys.stop().await;
    if let Err(e) = std::fs::remove_dir_all(&state) {
        tracing::warn!("leaving {}: {e}", state.display());
    }
    latencies.sort_unstable_by(f64::total_cmp);
    let pct = |q: f64| latencies[((latencies.len() - 1) as f64 * q).round() as usize];
    let result = serde_json::json!({
        "image": format!("{}x{} {}", a.width, a.height, a.format),
        "payload_bytes": payload_bytes,
        "drones": a.drones,
        "keyframes": total,
        "seconds": seconds,
        "keyframes_per_s": total as f64 / seconds,
        "ack_ms_median": pct(0.5),
        "ack_ms_p95": pct(0.95),
        "ack_ms_max": pct(1.0),
        "cores": std::thread::available_parallelism().map_or(1, |n| n.get()),
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&result)?);
    } else {
        println!(
            "{} keyframes ({}, {} B each) from {} drones acknowledged in {:.2} s: {:.1} keyframes/s; ack median {:.0} ms, p95 {:.0} ms, max {:.0} ms",
            total,
            result["image"].as_str().unwrap_or(""),
            payload_bytes,
            a.drones,
            seconds,
            total as f64 / seconds,
            pct(0.5),
            pct(0.95),
            pct(1.0)
        );
    }
    Ok(())
}
