//! `terrainmesh bench-soak`: drones streaming at a fixed rate for minutes, with GLB
//! downloads every `--download-every-s`, into the in-process system (with a state folder)
//! or a running one (`--connect` + `--http`). Reports sustained keyframes/s, the
//! send-to-durably-applied latency (from the drone's send to the merger's watermark
//! passing the keyframe, seen on the map-update key), merger memory and state bytes per
//! keyframe, and the time a restart takes to serve the map again.

use crate::progress;
use anyhow::{Context, Result, bail};
use serde_json::json;
use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use terrainmesh::drone::{Delivery, Drone, RetryPolicy, keyframe_from_frame};
use terrainmesh::system::{System, SystemConfig};
use terrainmesh_dataset::flight::FlightPlan;
use terrainmesh_dataset::generate::{RenderSettings, flight_poses, render_frame};
use terrainmesh_dataset::procedural::{SceneParams, procedural_scene};
use terrainmesh_dataset::sparse::NoiseModel;
use terrainmesh_geometry::Intrinsics;
use terrainmesh_geometry::keyframe::Keyframe;
use terrainmesh_proto::{codec, keys};
use terrainmesh_runtime::ZenohConfig;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

#[derive(clap::Args, Debug, Clone)]
pub struct SoakArgs {
    #[arg(long, default_value_t = 10)]
    pub drones: usize,
    /// Keyframes per second per drone.
    #[arg(long, default_value_t = 2.0)]
    pub rate: f64,
    #[arg(long, default_value_t = 5.0)]
    pub minutes: f64,
    /// Workers of the in-process system.
    #[arg(long, default_value_t = 3)]
    pub workers: usize,
    /// Worker method of the in-process system (the soak measures delivery, so `init`).
    #[arg(long, default_value = "init")]
    pub method: String,
    /// A full GLB download this often, seconds (0: none).
    #[arg(long, default_value_t = 30.0)]
    pub download_every_s: f64,
    /// A running system's zenoh router (needs `--http`); default: the in-process system.
    #[arg(long)]
    pub connect: Option<String>,
    /// The running system's merger HTTP address.
    #[arg(long)]
    pub http: Option<SocketAddr>,
    /// State folder of the in-process system (default: a fresh temporary folder).
    #[arg(long)]
    pub state: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

/// GET `path`: (status, body, milliseconds).
async fn http_get(addr: SocketAddr, path: &str) -> Result<(u16, Vec<u8>, f64)> {
    let t = Instant::now();
    let mut s = tokio::net::TcpStream::connect(addr).await?;
    let req = format!("GET {path} HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n");
    s.write_all(req.as_bytes()).await?;
    let mut buf = Vec::new();
    s.read_to_end(&mut buf).await?;
    let split = buf
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .context("no HTTP header end")?;
    let status = String::from_utf8_lossy(&buf[..split])
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .context("no HTTP status")?;
    let body = buf.split_off(split + 4);
    Ok((status, body, t.elapsed().as_secs_f64() * 1e3))
}

/// One sample of the Prometheus text at `/metrics`.
async fn metric(addr: SocketAddr, name: &str) -> Result<Option<f64>> {
    let (_, body, _) = http_get(addr, "/metrics").await?;
    Ok(String::from_utf8_lossy(&body).lines().find_map(|l| {
        let (k, v) = l.split_once(' ')?;
        (k == name).then(|| v.trim().parse().ok())?
    }))
}

fn rss_bytes() -> Option<u64> {
    let statm = std::fs::read_to_string("/proc/self/statm").ok()?;
    let pages: u64 = statm.split_whitespace().nth(1)?.parse().ok()?;
    Some(pages * 4096)
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// A pool of keyframes per drone (sent round-robin with increasing drone_seq).
fn pools(drones: usize) -> Result<Vec<Vec<Keyframe>>> {
    let hf = procedural_scene(&SceneParams {
        size_m: 300.0,
        cell_m: 0.5,
        seed: 0,
    });
    let k = Intrinsics::sensat_urban();
    (0..drones)
        .map(|d| {
            let s = RenderSettings {
                intrinsics: k,
                plan: FlightPlan {
                    frames: 6,
                    heading_deg: (d * 36) as f64,
                    seed: d as u64,
                    ..Default::default()
                },
                counts: vec![1000],
                noise: NoiseModel::Slam,
                noise_scale: 1.0,
                seed: d as u64,
            };
            flight_poses(&hf, &s)
                .iter()
                .enumerate()
                .map(|(i, pose)| {
                    keyframe_from_frame(
                        &render_frame(&hf, &s, pose, i),
                        k,
                        i as u64,
                        "soak",
                        &format!("drone-{d}"),
                    )
                })
                .collect()
        })
        .collect()
}

pub async fn run(a: &SoakArgs) -> Result<()> {
    if a.connect.is_some() != a.http.is_some() {
        bail!("--connect and --http go together");
    }
    let pools = tokio::task::spawn_blocking({
        let n = a.drones;
        move || pools(n)
    })
    .await??;
    let temp = std::env::temp_dir().join(format!("terrainmesh-soak-{}", std::process::id()));
    let state = a.state.clone().unwrap_or(temp.clone());
    let config = || -> Result<SystemConfig> {
        let (method, refine, guard) = crate::evaluate::worker_method(&a.method, None)?;
        Ok(SystemConfig {
            workers: a.workers,
            method,
            refine,
            guard,
            state_dir: Some(state.clone()),
            ..Default::default()
        })
    };
    let rss0 = rss_bytes();
    let (system, endpoint, http) = match (&a.connect, a.http) {
        (Some(c), Some(h)) => (None, c.clone(), h),
        _ => {
            let sys = System::start(config()?).await?;
            let (e, h) = (sys.router_endpoint.clone(), sys.http_addr);
            (Some(sys), e, h)
        }
    };
    let session = ZenohConfig::client(&endpoint).open().await?;
    // Watermarks as the merger publishes them.
    let applied_at: Arc<Mutex<BTreeMap<u64, Instant>>> = Arc::default();
    let updates = session
        .declare_subscriber(keys::map_updates("soak"))
        .await
        .map_err(|e| anyhow::anyhow!("subscribing to map updates: {e}"))?;
    let watcher = {
        let applied_at = applied_at.clone();
        tokio::spawn(async move {
            let mut durable = 0u64;
            while let Ok(sample) = updates.recv_async().await {
                let Ok(p) = codec::decode_map_update(&sample.payload().to_bytes()) else {
                    continue;
                };
                let now = Instant::now();
                let mut a = applied_at.lock().unwrap_or_else(|p| p.into_inner());
                for s in durable..p.durable_seq {
                    a.entry(s).or_insert(now);
                }
                durable = durable.max(p.durable_seq);
            }
        })
    };
    let sent_at: Arc<Mutex<BTreeMap<u64, Instant>>> = Arc::default();
    let duration = Duration::from_secs_f64(a.minutes * 60.0);
    let per_drone = (a.rate * duration.as_secs_f64()).round() as usize;
    let total = per_drone * a.drones;
    let pb = progress::bar(total, "soak");
    let start = Instant::now();
    let mut tasks = Vec::new();
    for (d, pool) in pools.into_iter().enumerate() {
        let (session, sent_at, pb) = (session.clone(), sent_at.clone(), pb.clone());
        let period = Duration::from_secs_f64(1.0 / a.rate);
        tasks.push(tokio::spawn(async move {
            let drone = Drone::new(session, "soak", &format!("drone-{d}"));
            let mut tick = tokio::time::interval(period);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            let mut undelivered = 0usize;
            for i in 0..per_drone {
                tick.tick().await;
                let mut kf = pool[i % pool.len()].clone();
                kf.id.drone_seq = i as u64;
                let t = Instant::now();
                match drone.send_with_retry(&kf, &RetryPolicy::default()).await {
                    Delivery::Accepted { map_seq, .. } => {
                        sent_at
                            .lock()
                            .unwrap_or_else(|p| p.into_inner())
                            .insert(map_seq, t);
                    }
                    other => {
                        undelivered += 1;
                        tracing::warn!("drone-{d} keyframe {i}: {other:?}");
                    }
                }
                pb.inc(1);
            }
            undelivered
        }));
    }
    // Process RSS at the middle of the run (warm-up vs growth).
    let rss_mid = tokio::spawn(async move {
        tokio::time::sleep(duration / 2).await;
        rss_bytes()
    });
    let downloads = {
        let every = a.download_every_s;
        tokio::spawn(async move {
            let mut out = Vec::new();
            if every <= 0.0 {
                return out;
            }
            let mut tick = tokio::time::interval(Duration::from_secs_f64(every));
            tick.tick().await;
            while start.elapsed() < duration {
                tick.tick().await;
                match http_get(http, "/maps/soak/mesh.glb").await {
                    Ok((200, body, ms)) => out.push((body.len(), ms)),
                    Ok((status, _, _)) => tracing::warn!("GLB download: HTTP {status}"),
                    Err(e) => tracing::warn!("GLB download: {e}"),
                }
            }
            out
        })
    };
    let mut undelivered = 0;
    for t in tasks {
        undelivered += t.await?;
    }
    let accepted = sent_at.lock().unwrap_or_else(|p| p.into_inner()).len();
    // Wait for the last keyframes to be applied (at most a minute).
    let deadline = Instant::now() + Duration::from_secs(60);
    while applied_at.lock().unwrap_or_else(|p| p.into_inner()).len() < accepted
        && Instant::now() < deadline
    {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let elapsed = start.elapsed().as_secs_f64();
    pb.finish_and_clear();
    let downloads = downloads.await?;
    watcher.abort();
    let (sent, applied) = (
        sent_at.lock().unwrap_or_else(|p| p.into_inner()).clone(),
        applied_at.lock().unwrap_or_else(|p| p.into_inner()).clone(),
    );
    let mut lat: Vec<f64> = sent
        .iter()
        .filter_map(|(s, t)| {
            Some(applied.get(s)?.saturating_duration_since(*t).as_secs_f64() * 1e3)
        })
        .collect();
    lat.sort_unstable_by(f64::total_cmp);
    let applied_n = lat.len();
    let heap = metric(http, "terrainmesh_map_heap_bytes{map=\"soak\"}").await?;
    let rss1 = rss_bytes();
    let rss_mid = rss_mid.await?;
    let mut restart_s = None;
    let mut state_bytes = None;
    if let Some(sys) = system {
        sys.stop().await;
        state_bytes = Some(
            ["ingest.redb", "merger.redb"]
                .iter()
                .filter_map(|f| std::fs::metadata(state.join(f)).ok())
                .map(|m| m.len())
                .sum::<u64>(),
        );
        let t = Instant::now();
        let sys = System::start(config()?).await?;
        // Serving again: the restored map answers with every applied keyframe.
        loop {
            let (status, body, _) = http_get(sys.http_addr, "/maps").await?;
            if status == 200 && body.len() > 2 {
                break;
            }
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        restart_s = Some(t.elapsed().as_secs_f64());
        sys.stop().await;
        if a.state.is_none()
            && let Err(e) = std::fs::remove_dir_all(&temp)
        {
            tracing::warn!("removing {}: {e}", temp.display());
        }
    }
    if let Err(e) = session.close().await {
        tracing::warn!("closing the zenoh session: {e}");
    }
    let per_kf = |b: f64| b / applied_n.max(1) as f64;
    let rss_mib = [rss0, rss_mid, rss1].map(|r| r.map(|b| b as f64 / (1 << 20) as f64));
    let download_ms_max = downloads.iter().map(|d| d.1).fold(0.0, f64::max);
    let report = json!({
        "drones": a.drones,
        "rate_hz_per_drone": a.rate,
        "minutes": a.minutes,
        "workers": if a.connect.is_some() { None } else { Some(a.workers) },
        "method": a.method,
        "keyframes_accepted": accepted,
        "keyframes_applied": applied_n,
        "keyframes_undelivered": undelivered,
        "keyframes_per_s": applied_n as f64 / elapsed,
        "latency_ms_p50": percentile(&lat, 0.5),
        "latency_ms_p99": percentile(&lat, 0.99),
        "latency_ms_max": lat.last().copied().unwrap_or(f64::NAN),
        "merger_kib_per_keyframe": heap.map(|h| per_kf(h) / 1024.0),
        "process_rss_kib_per_keyframe": match (rss0, rss1, a.connect.is_some()) {
            (Some(r0), Some(r1), false) => Some(per_kf(r1.saturating_sub(r0) as f64) / 1024.0),
            _ => None,
        },
        "process_rss_mib_start_mid_end": rss_mib,
        "state_bytes_per_keyframe": state_bytes.map(|b| per_kf(b as f64)),
        "restart_s": restart_s,
        "glb_downloads": downloads.len(),
        "glb_download_ms_max": download_ms_max,
        "glb_mib_last": downloads.last().map(|d| d.0 as f64 / (1 << 20) as f64),
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "{} drones x {} Hz for {} min: {applied_n} of {accepted} accepted keyframes applied ({undelivered} undelivered), {:.1} keyframes/s; send-to-applied p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms; {} GLB downloads (slowest {:.0} ms); merger {} KiB/keyframe; state {} B/keyframe; restart {}",
            a.drones,
            a.rate,
            a.minutes,
            applied_n as f64 / elapsed,
            percentile(&lat, 0.5),
            percentile(&lat, 0.99),
            lat.last().copied().unwrap_or(f64::NAN),
            downloads.len(),
            download_ms_max,
            report["merger_kib_per_keyframe"],
            report["state_bytes_per_keyframe"],
            restart_s.map_or("n/a".to_string(), |s| format!("{s:.2} s")),
        );
    }
    Ok(())
}
