//! `terrainmesh run`, `replay`, `demo`, `service` and `bench-system`: the live pipeline.

use crate::progress;
use anyhow::{Context, Result, bail};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use terrainmesh::drone::{
    Delivery, Drone, RetryPolicy, keyframe_from_frame, keyframe_from_sequence,
};
use terrainmesh::system::{System, SystemConfig};
use terrainmesh_dataset::derived_classes::ClassLabels;
use terrainmesh_dataset::flight::FlightPlan;
use terrainmesh_dataset::generate::{
    RenderSettings, SurfaceSource, build_surface, flight_poses, render_frame,
};
use terrainmesh_dataset::layout::Sequence;
use terrainmesh_dataset::procedural::SceneParams;
use terrainmesh_dataset::sparse::NoiseModel;
use terrainmesh_geometry::keyframe::Keyframe;
use terrainmesh_geometry::{Intrinsics, Pose};
use terrainmesh_runtime::{Metrics, ZenohConfig};

/// Where the refinement network runs.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct BackendArgs {
    /// ONNX Runtime library (builds with `--features onnxruntime`; default
    /// `ORT_DYLIB_PATH`, then the system's libonnxruntime.so).
    #[arg(long)]
    pub onnxruntime_lib: Option<PathBuf>,
    /// Execution provider of ONNX Runtime: `cpu`, `cuda` or `tensorrt`.
    #[arg(long, default_value = "cpu")]
    pub execution_provider: String,
    /// Intra-op threads per ONNX Runtime session.
    #[arg(long, default_value_t = 1)]
    pub intra_threads: usize,
}

impl BackendArgs {
    pub fn config(&self) -> Result<terrainmesh_refine::BackendConfig> {
        let ep: terrainmesh_refine::ExecutionProvider = self
            .execution_provider
            .parse()
            .map_err(|e: String| anyhow::anyhow!(e))?;
        let wants_ort = self.onnxruntime_lib.is_some() || ep != Default::default();
        if wants_ort && terrainmesh_refine::backend_name() != "onnxruntime" {
            anyhow::bail!(
                "this build runs the model with tract; --onnxruntime-lib and --execution-provider \
                 need `cargo build --release --no-default-features --features onnxruntime`"
            );
        }
        Ok(terrainmesh_refine::BackendConfig {
            onnxruntime_library: self.onnxruntime_lib.clone(),
            execution_provider: ep,
            intra_threads: self.intra_threads,
        })
    }
}

/// Ingest's limits on what a drone may send.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct IngestLimitArgs {
    /// Largest keyframe payload in bytes (larger ones: TOO_LARGE, not decoded) [default:
    /// 33554432].
    #[arg(long)]
    pub max_keyframe_bytes: Option<usize>,
    /// Most image pixels (width x height; from the intrinsics and the image header, before
    /// decoding) [default: 36000000].
    #[arg(long)]
    pub max_pixels: Option<u64>,
    /// Most keypoints per keyframe [default: 20000].
    #[arg(long)]
    pub max_keypoints: Option<usize>,
    /// Sustained keyframes a second per drone (0: unlimited; over it: RATE_LIMITED)
    /// [default: 20].
    #[arg(long)]
    pub max_rate_hz: Option<f64>,
    /// Keyframes a drone may send at once after a quiet spell [default: 40].
    #[arg(long)]
    pub rate_burst: Option<f64>,
    /// Do not decode images at ingest (a truncated PNG/JPEG then fails at a worker).
    #[arg(long)]
    pub no_verify_images: bool,
    /// Keyframes per map the retry table remembers; an older keyframe is refused as a
    /// stale DUPLICATE instead of being taken twice [default: 65536].
    #[arg(long)]
    pub retry_window: Option<usize>,
}

impl IngestLimitArgs {
    /// The ingest configuration with these limits.
    pub fn config(
        &self,
        base: terrainmesh_ingest::IngestConfig,
    ) -> terrainmesh_ingest::IngestConfig {
        let d = terrainmesh_proto::codec::KeyframeLimits::default();
        let rate = terrainmesh_ingest::limits::DEFAULT_RATE_LIMIT;
        terrainmesh_ingest::IngestConfig {
            keyframe_limits: terrainmesh_proto::codec::KeyframeLimits {
                max_payload_bytes: self.max_keyframe_bytes.unwrap_or(d.max_payload_bytes),
                max_pixels: self.max_pixels.unwrap_or(d.max_pixels),
                max_keypoints: self.max_keypoints.unwrap_or(d.max_keypoints),
            },
            verify_images: !self.no_verify_images,
            limits: terrainmesh_ingest::scheduler::Limits {
                retry_window: self.retry_window.unwrap_or(base.limits.retry_window).max(1),
                ..base.limits.clone()
            },
            rate_limit: match self.max_rate_hz.unwrap_or(rate.per_second) {
                hz if hz > 0.0 => Some(terrainmesh_ingest::limits::RateLimit {
                    per_second: hz,
                    burst: self.rate_burst.unwrap_or(rate.burst).max(1.0),
                }),
                _ => None,
            },
            ..base
        }
    }
}

#[derive(clap::Args, Debug, Clone)]
pub struct RunArgs {
    /// HTTP address of the map server.
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub http: SocketAddr,
    /// Folder of the durable state: ingest's journal of accepted keyframes and the
    /// merger's maps, both replayed at start [default: in memory only].
    #[arg(long)]
    pub state: Option<PathBuf>,
    /// Reconstruction workers in this process.
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// zenoh router endpoint to listen on (drones connect here) [default:
    /// tcp/127.0.0.1:7447, with `--secure` the first endpoint of its `router.json5`].
    #[arg(long)]
    pub listen: Option<String>,
    /// Secured: a folder written by `terrainmesh deploy acl` (TLS, passwords and the
    /// fleet's access control for the router; each in-process service uses its role's
    /// credentials; the HTTP API requires the viewers' bearer tokens).
    #[arg(long)]
    pub secure: Option<PathBuf>,
    #[command(flatten)]
    pub http_security: HttpSecurityArgs,
    #[command(flatten)]
    pub worker: WorkerArgs,
    #[command(flatten)]
    pub merge: MergeArgs,
    #[command(flatten)]
    pub limits: IngestLimitArgs,
}

/// How the merger builds each map.
#[derive(clap::Args, Debug, Clone)]
pub struct MergeArgs {
    /// Merge strategy of new maps: `paper` (one global mesh: duplicates skipped by
    /// coverage, CPD, cut and constrained-Delaunay stitch) or `stacking` (every local mesh
    /// side by side).
    #[arg(long, default_value = "paper")]
    pub merge: terrainmesh_geometry::merge::MergeKind,
    /// The paper merge: keep the paper's behaviour (CPD moves vertices the whole way;
    /// duplicates change nothing) instead of fusing repeated observations.
    #[arg(long)]
    pub no_fuse: bool,
    /// The paper merge: leave open the local faces the stitch does not cover, seen from
    /// above, and the holes and cracks that remain (the paper's behaviour), instead of
    /// putting the faces back, stitching again, closing the holes and zipping the cracks
    /// (far fewer holes; about twice the cost of a keyframe that is not a duplicate).
    #[arg(long)]
    pub no_fill: bool,
    /// The paper merge: a keyframe whose image the map already covers this much is a
    /// duplicate (nothing of it is added).
    #[arg(long, default_value_t = 0.85)]
    pub duplicate_coverage: f64,
    /// Geodetic origin of a map's ENU frame, `MAP=LAT,LON,HEIGHT` (WGS84 degrees,
    /// ellipsoidal metres); repeat for more maps. Without one a map takes the origin of
    /// its first keyframe that carries one.
    #[arg(long = "origin", value_parser = parse_map_origin)]
    pub origins: Vec<(String, terrainmesh_geometry::geodesy::GeodeticOrigin)>,
    /// `Access-Control-Allow-Origin` of the merger's HTTP API (`*` or an origin such as
    /// `https://viewer.example`), for browser viewers (CesiumJS) served from elsewhere.
    #[arg(long)]
    pub cors_allow_origin: Option<String>,
    /// Seconds without a keyframe after which a map is `idle` rather than `live` (in
    /// `/maps`, the list of maps and the viewer).
    #[arg(long, default_value_t = terrainmesh_merger::DEFAULT_MAP_IDLE_AFTER.as_secs_f64())]
    pub map_idle_s: f64,
    /// Seconds without a keyframe after which a map is finished (ingest refuses its
    /// keyframes until `POST /maps/{map}/reopen`) [default: only by `POST
    /// /maps/{map}/finish`].
    #[arg(long)]
    pub map_finish_s: Option<f64>,
}

/// `LAT,LON,HEIGHT` (WGS84 degrees, ellipsoidal metres).
pub fn parse_origin(s: &str) -> Result<terrainmesh_geometry::geodesy::GeodeticOrigin, String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>().map_err(|e| format!("`{x}`: {e}")))
        .collect::<Result<_, _>>()?;
    let [lat, lon, h] = v[..] else {
        return Err(format!("`{s}`: expected LAT,LON,HEIGHT"));
    };
    terrainmesh_geometry::geodesy::GeodeticOrigin::new(lat, lon, h).map_err(|e| e.to_string())
}

fn parse_map_origin(
    s: &str,
) -> Result<(String, terrainmesh_geometry::geodesy::GeodeticOrigin), String> {
    let (map, origin) = s
        .split_once('=')
        .ok_or_else(|| format!("`{s}`: expected MAP=LAT,LON,HEIGHT"))?;
    if !terrainmesh_proto::keys::valid_id(map) {
        return Err(format!("`{map}` is not a map id"));
    }
    Ok((map.to_string(), parse_origin(origin)?))
}

impl MergeArgs {
    /// `--map-idle-s` as a duration (a bad value: the default).
    pub fn map_idle_after(&self) -> Duration {
        Duration::try_from_secs_f64(self.map_idle_s)
            .unwrap_or(terrainmesh_merger::DEFAULT_MAP_IDLE_AFTER)
    }

    /// `--map-finish-s` as a duration (a negative or non-finite value: never).
    pub fn map_finish_after(&self) -> Option<Duration> {
        self.map_finish_s
            .and_then(|s| Duration::try_from_secs_f64(s).ok())
    }

    pub fn origins(
        &self,
    ) -> std::collections::BTreeMap<String, terrainmesh_geometry::geodesy::GeodeticOrigin> {
        self.origins.iter().cloned().collect()
    }

    pub fn paper(&self) -> terrainmesh_geometry::merge::PaperMergeConfig {
        terrainmesh_geometry::merge::PaperMergeConfig {
            fuse: !self.no_fuse,
            fill_holes: !self.no_fill,
            duplicate_coverage: self.duplicate_coverage,
            ..Default::default()
        }
    }
}

/// What the reconstruction workers run.
#[derive(clap::Args, Debug, Clone)]
pub struct WorkerArgs {
    /// Mesh method: `refine` (the init the model was trained on, on its grid, then the
    /// learned refinement, checked by the keypoint guard), `refine_raw` (the same without
    /// the guard), `init` (32 x 32 grid), `init_N`, `init_tri` / `init_tri_N` (the same
    /// with the SD-tri prior) or `sdtri`.
    #[arg(long, default_value = "refine")]
    pub method: String,
    /// Refinement model for `refine` (default: the committed model).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// 2D segmenter of the vertices' class scores: `default` (the committed one), `none`
    /// (meshes without classes) or an ONNX file.
    #[arg(long, default_value = "default")]
    pub segmenter: String,
    /// How the segmenter labels the mesh: `sampled` (its 2D segmentation sampled at the
    /// vertices: Geo Init / Geo Refine) or `sem-refine` (the semantic graph-convolution
    /// stage of a `terrainmesh-segment/2` model, which also moves refined vertices).
    /// Default: the one measured better on the held-out lanes (docs/RESULTS.md, *Semantics*).
    #[arg(long, value_enum, default_value_t = SemanticsArg::default())]
    pub semantics: SemanticsArg,
    #[command(flatten)]
    pub backend: BackendArgs,
}

/// `--semantics`.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum SemanticsArg {
    Sampled,
    SemRefine,
}

impl Default for SemanticsArg {
    fn default() -> Self {
        Self::from(terrainmesh_reconstruct::pipeline::Semantics::default())
    }
}

impl From<terrainmesh_reconstruct::pipeline::Semantics> for SemanticsArg {
    fn from(s: terrainmesh_reconstruct::pipeline::Semantics) -> Self {
        use terrainmesh_reconstruct::pipeline::Semantics;
        match s {
            Semantics::Sampled => Self::Sampled,
            Semantics::SemRefine => Self::SemRefine,
        }
    }
}

impl From<SemanticsArg> for terrainmesh_reconstruct::pipeline::Semantics {
    fn from(s: SemanticsArg) -> Self {
        match s {
            SemanticsArg::Sampled => Self::Sampled,
            SemanticsArg::SemRefine => Self::SemRefine,
        }
    }
}

impl WorkerArgs {
    /// The init method, the refinement and its backend.
    pub fn settings(&self) -> Result<WorkerSettings> {
        let (method, refine, guard) =
            crate::evaluate::worker_method(&self.method, self.model.as_deref())?;
        Ok(WorkerSettings {
            method,
            refine,
            guard,
            segment: segment_mode(&self.segmenter),
            semantics: self.semantics.into(),
            backend: self.backend.config()?,
        })
    }
}

/// `--segmenter`: `default`, `none` or a file.
pub fn segment_mode(arg: &str) -> terrainmesh_reconstruct::SegmentMode {
    use terrainmesh_reconstruct::SegmentMode;
    match arg {
        "default" => SegmentMode::DefaultModel,
        "none" => SegmentMode::Off,
        path => SegmentMode::File(PathBuf::from(path)),
    }
}

/// What [`WorkerArgs`] selects.
#[derive(Debug, Clone)]
pub struct WorkerSettings {
    pub method: terrainmesh_geometry::reconstruct::Method,
    pub refine: terrainmesh_reconstruct::RefineMode,
    pub guard: Option<terrainmesh_geometry::guard::RefineGuard>,
    pub segment: terrainmesh_reconstruct::SegmentMode,
    pub semantics: terrainmesh_reconstruct::pipeline::Semantics,
    pub backend: terrainmesh_refine::BackendConfig,
}

impl RunArgs {
    pub fn config(&self) -> Result<SystemConfig> {
        let metrics = Metrics::new();
        let WorkerSettings {
            method,
            refine,
            guard,
            segment,
            semantics,
            backend,
        } = self.worker.settings()?;
        let listen = match (&self.listen, &self.secure) {
            (Some(l), _) => l.clone(),
            (None, Some(dir)) => terrainmesh::deploy::router_listen(dir)?,
            (None, None) => terrainmesh_runtime::DEFAULT_ROUTER_ENDPOINT.into(),
        };
        let http_tokens = match (self.http_security.tokens()?, &self.secure) {
            (Some(t), _) => Some(t),
            (None, Some(dir)) => Some(terrainmesh_merger::auth::HttpTokens::from_file(
                &dir.join("http-tokens.txt"),
            )?),
            (None, None) => None,
        };
        Ok(SystemConfig {
            router_endpoint: Some(listen),
            security: self.secure.clone(),
            http_tokens,
            http_limits: self.http_security.limits()?,
            http_addr: self.http,
            state_dir: self.state.clone(),
            workers: self.workers,
            method,
            refine,
            guard,
            segment,
            semantics,
            backend,
            ingest: self.limits.config(terrainmesh_ingest::IngestConfig {
                metrics: metrics.clone(),
                ..Default::default()
            }),
            glb_limit_bytes: terrainmesh_merger::state::GLB_LIMIT_BYTES,
            merge: self.merge.merge,
            paper: self.merge.paper(),
            origins: self.merge.origins(),
            cors_allow_origin: self.merge.cors_allow_origin.clone(),
            map_idle_after: self.merge.map_idle_after(),
            map_finish_after: self.merge.map_finish_after(),
            tiles: Default::default(),
            metrics,
        })
    }
}

async fn ctrl_c() {
    terrainmesh_runtime::termination().await;
}

/// `terrainmesh run`: every service in this process until Ctrl-C.
pub async fn run(a: &RunArgs) -> Result<()> {
    let config = a.config()?;
    if config.security.is_none()
        && let Some(endpoint) = &config.router_endpoint
    {
        warn_if_open(endpoint);
    }
    let sys = System::start(config).await?;
    println!(
        "terrainmesh running: zenoh {} | http://{}/maps",
        sys.router_endpoint, sys.http_addr
    );
    ctrl_c().await;
    sys.stop().await;
    Ok(())
}

#[derive(clap::Args, Debug, Clone)]
pub struct ReplayArgs {
    /// Sequence folder (TerrainMesh layout).
    pub dataset: PathBuf,
    #[arg(long)]
    pub map: String,
    #[arg(long)]
    pub drone: String,
    /// Keyframes per second (0: as fast as ingest answers).
    #[arg(long, default_value_t = 2.0)]
    pub rate: f64,
    /// zenoh router to connect to [default: tcp/127.0.0.1:7447, or the endpoints of
    /// `--zenoh-config`].
    #[arg(long)]
    pub connect: Option<String>,
    /// A zenoh configuration file for the drone's session (credentials, TLS).
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// Which sparse point set to send.
    #[arg(long, default_value_t = 1000)]
    pub points: usize,
    /// The drone's boot id (`drone_session`); give a new one when the drone restarted its
    /// counter, keep it to resume an interrupted replay without duplicates.
    #[arg(long, default_value = "")]
    pub session: String,
    /// Attempts per keyframe (OVERLOADED, INTERNAL and timeouts are retried with backoff).
    #[arg(long, default_value_t = 30)]
    pub max_attempts: u32,
    /// The geodetic origin of the sequence's ENU frame, `LAT,LON,HEIGHT` (WGS84 degrees,
    /// ellipsoidal metres), sent with every keyframe. Default: a sequence rendered from
    /// LiDAR of a known CRS (`dataset render --las`) sends its recorded place, its poses
    /// turned from grid north to true north; others none.
    #[arg(long, value_parser = parse_origin)]
    pub geodetic_origin: Option<terrainmesh_geometry::geodesy::GeodeticOrigin>,
}

/// What a flight delivered.
#[derive(Debug, Default)]
pub struct FlightReport {
    pub accepted: usize,
    /// Rejected for good (the keyframe was wrong).
    pub rejected: usize,
    /// Could not be delivered within the retry policy: these drone_seqs.
    pub undelivered: Vec<u64>,
}

/// Sends keyframes with retries, printing every final rejection and every keyframe it
/// could not deliver.
async fn fly(
    drone: &Drone,
    kfs: impl Iterator<Item = Result<Keyframe>>,
    rate: f64,
    policy: &RetryPolicy,
) -> Result<FlightReport> {
    let period = if rate > 0.0 {
        Duration::from_secs_f64(1.0 / rate)
    } else {
        Duration::ZERO
    };
    let mut report = FlightReport::default();
    for kf in kfs {
        let kf = kf?;
        let t = Instant::now();
        match drone.send_with_retry(&kf, policy).await {
            Delivery::Accepted { map_seq, attempts } => {
                report.accepted += 1;
                tracing::debug!(drone = %drone.drone_id, drone_seq = kf.id.drone_seq, map_seq, attempts, "accepted");
            }
            Delivery::Rejected(e) => {
                report.rejected += 1;
                println!(
                    "{} keyframe {} rejected: {e}",
                    drone.drone_id, kf.id.drone_seq
                );
            }
            Delivery::Refused { attempts, reason } => {
                // Every later keyframe of this drone and map would be refused the same way.
                bail!(
                    "{} keyframe {} refused after {attempts} attempts, stopping: {reason}",
                    drone.drone_id,
                    kf.id.drone_seq
                );
            }
            Delivery::GaveUp {
                attempts,
                last_error,
            } => {
                report.undelivered.push(kf.id.drone_seq);
                println!(
                    "{} keyframe {} NOT delivered after {attempts} attempts: {last_error}",
                    drone.drone_id, kf.id.drone_seq
                );
            }
        }
        if let Some(rest) = period.checked_sub(t.elapsed()) {
            tokio::time::sleep(rest).await;
        }
    }
    Ok(report)
}

/// The host and port of a zenoh locator (`tls/router:7447#iface=eth0` -> `router:7447`);
/// `None` for protocols without one (unix sockets, serial).
fn locator_address(endpoint: &str) -> Option<&str> {
    let (protocol, rest) = endpoint.split_once('/')?;
    if !matches!(protocol, "tcp" | "tls" | "udp" | "quic" | "ws") {
        return None;
    }
    Some(rest.split(['?', '#']).next().unwrap_or(rest))
}

/// A client session to the router of `--connect`, or of the endpoints in `file`: fails at
/// once when none of the endpoints resolves on this machine (a container name such as
/// `router` used from the host), and says every 10 s that it is still waiting for a router
/// instead of hanging silently.
pub async fn open_client(
    connect: Option<&str>,
    file: Option<&std::path::Path>,
) -> Result<zenoh::Session> {
    let config = ZenohConfig::client_from(connect, file.map(PathBuf::from));
    let endpoints: Vec<String> = serde_json::from_str(
        &config
            .to_zenoh()?
            .get_json("connect/endpoints")
            .map_err(|e| anyhow::anyhow!("the zenoh configuration's connect endpoints: {e}"))?,
    )?;
    let source = match (connect, file) {
        (None, Some(f)) => format!(" (from {})", f.display()),
        _ => String::new(),
    };
    anyhow::ensure!(
        !endpoints.is_empty(),
        "no router endpoint to connect to{source}: pass --connect, e.g. --connect tls/127.0.0.1:7447"
    );
    let mut unresolved = Vec::new();
    for endpoint in &endpoints {
        let Some(address) = locator_address(endpoint) else {
            continue;
        };
        match tokio::net::lookup_host(address).await {
            Ok(mut found) => {
                if found.next().is_none() {
                    unresolved.push(format!("{endpoint}: no address"));
                }
            }
            Err(e) => unresolved.push(format!("{endpoint}: {e}")),
        }
    }
    if unresolved.len() == endpoints.len() {
        bail!(
            "no router endpoint{source} resolves on this machine ({}); a name such as `router` \
             is the router's name inside the containers: from the host pass --connect with an \
             address its certificate names, e.g. --connect tls/127.0.0.1:7447",
            unresolved.join("; ")
        );
    }
    println!(
        "connecting to the zenoh router at {}{source}",
        endpoints.join(", ")
    );
    let opening = config.open();
    tokio::pin!(opening);
    let started = Instant::now();
    let mut ticks = tokio::time::interval_at(
        tokio::time::Instant::now() + Duration::from_secs(10),
        Duration::from_secs(10),
    );
    loop {
        tokio::select! {
            session = &mut opening => return Ok(session?),
            _ = ticks.tick() => eprintln!(
                "still no zenoh router at {} after {:.0} s{source}: is it running and reachable \
                 from here, and do its TLS names and credentials match? (retrying)",
                endpoints.join(", "),
                started.elapsed().as_secs_f64()
            ),
        }
    }
}

/// `terrainmesh replay`: a drone publishing a recorded sequence.
pub async fn replay(a: &ReplayArgs) -> Result<()> {
    let seq = Sequence::open(&a.dataset, None)?;
    let session = open_client(a.connect.as_deref(), a.zenoh_config.as_deref()).await?;
    let drone = Drone::new(session.clone(), &a.map, &a.drone);
    let n = seq.frames.len();
    let policy = RetryPolicy {
        max_attempts: a.max_attempts.max(1),
        ..Default::default()
    };
    // A sequence rendered from LiDAR of a known CRS knows its place: its frame's axes are
    // the CRS's grid, turned here to the origin's east-north-up.
    let (origin, enu_from_sequence) = match (a.geodetic_origin, seq.globe_place()) {
        (Some(o), _) => (Some(o), None),
        (None, Some(g)) => {
            println!(
                "{}: on the globe at {:.6}, {:.6} (EPSG:{}, from its provenance)",
                a.dataset.display(),
                g.frame.origin.latitude_deg,
                g.frame.origin.longitude_deg,
                g.epsg
            );
            (Some(g.frame.origin), Some(g.frame.enu_from_grid()))
        }
        (None, None) => (None, None),
    };
    let report = fly(
        &drone,
        (0..n).map(|i| {
            keyframe_from_sequence(&seq, i, a.points, &a.map, &a.drone).map(|mut k| {
                k.drone_session = a.session.clone();
                k.geodetic_origin = origin;
                if let Some(r) = enu_from_sequence {
                    k.world_from_camera = Pose {
                        translation_m: r * k.world_from_camera.translation_m,
                        rotation: r * k.world_from_camera.rotation,
                    };
                }
                k
            })
        }),
        a.rate,
        &policy,
    )
    .await?;
    println!(
        "{}: {} keyframes accepted, {} rejected, {} not delivered{}",
        a.drone,
        report.accepted,
        report.rejected,
        report.undelivered.len(),
        if report.undelivered.is_empty() {
            String::new()
        } else {
            format!(" (drone_seq {:?})", report.undelivered)
        }
    );
    if let Err(e) = session.close().await {
        tracing::warn!("closing the zenoh session: {e}");
    }
    if !report.undelivered.is_empty() {
        bail!(
            "{} keyframes could not be delivered",
            report.undelivered.len()
        );
    }
    Ok(())
}

#[derive(clap::Args, Debug, Clone)]
pub struct DemoArgs {
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub http: SocketAddr,
    /// LAS/LAZ point cloud to fly over instead of the procedural scene.
    #[arg(long)]
    pub las: Option<PathBuf>,
    /// Orthophoto for `--las` (world file beside it).
    #[arg(long)]
    pub ortho: Option<PathBuf>,
    /// Keyframes per drone.
    #[arg(long, default_value_t = 30)]
    pub frames: usize,
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// Keyframes per second per drone.
    #[arg(long, default_value_t = 4.0)]
    pub rate: f64,
    /// zenoh router endpoint.
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    pub listen: String,
    /// Exit after the flights instead of serving until Ctrl-C.
    #[arg(long)]
    pub exit: bool,
    /// Where the drones say their ENU frame is on the globe, `LAT,LON,HEIGHT`, or `none`.
    /// The procedural scene has no real place: by default it is put in a field near Delft
    /// (52.0,4.37,45), so the tileset lands somewhere on a globe. With `--las` the default
    /// is where the data is: the centre of the tiles, unprojected from their CRS, with the
    /// drones' poses turned from the CRS's grid axes to east-north-up there.
    #[arg(long)]
    pub geodetic_origin: Option<String>,
    /// The EPSG code of the `--las` file's CRS. By default it is the one the file names
    /// (a GeoTIFF key or its WKT's authority) or, for a WKT that names none (Autzen's),
    /// the EPSG definition with the same projection parameters; a file without any CRS
    /// (Delft's AHN3 tiles: EPSG:28992) needs this.
    #[arg(long, requires = "las")]
    pub las_epsg: Option<u32>,
    #[command(flatten)]
    pub worker: WorkerArgs,
    #[command(flatten)]
    pub merge: MergeArgs,
}

/// Renders each drone's flight (keyframes are made on the fly, as a drone would).
fn drone_flights(
    source: &SurfaceSource,
    frames: usize,
    map: &str,
) -> Result<Vec<(String, Vec<Keyframe>)>> {
    let hf = build_surface(source)?;
    let k = Intrinsics::sensat_urban();
    let mut out = Vec::new();
    for (d, heading, seed) in [("drone-a", 0.0, 1u64), ("drone-b", 90.0, 2)] {
        let s = RenderSettings {
            intrinsics: k,
            plan: FlightPlan {
                frames,
                heading_deg: heading,
                seed,
                ..Default::default()
            },
            counts: vec![1000],
            noise: NoiseModel::Slam,
            noise_scale: 1.0,
            seed,
        };
        let kfs = flight_poses(&hf, &s)
            .iter()
            .enumerate()
            .map(|(i, pose)| {
                keyframe_from_frame(&render_frame(&hf, &s, pose, i), k, i as u64, map, d)
            })
            .collect::<Result<Vec<_>>>()?;
        out.push((d.to_string(), kfs));
    }
    Ok(out)
}

/// Where the demo's map lies on the globe, and the rotation from the scene's axes to its
/// ENU frame (for a LiDAR file's grid axes; none for the procedural scene or an origin
/// given by hand). See [`DemoArgs::geodetic_origin`].
fn demo_place(
    a: &DemoArgs,
) -> Result<(
    Option<terrainmesh_geometry::geodesy::GeodeticOrigin>,
    Option<nalgebra::UnitQuaternion<f64>>,
)> {
    let given = |o: &str| -> Result<_> {
        Ok(match o {
            "none" => None,
            o => Some(parse_origin(o).map_err(|e| anyhow::anyhow!("--geodetic-origin {e}"))?),
        })
    };
    if let Some(o) = &a.geodetic_origin {
        return Ok((given(o)?, None));
    }
    let Some(las) = &a.las else {
        return Ok((given("52.0,4.37,45")?, None));
    };
    let Some(place) =
        terrainmesh_dataset::lidar::globe_place(std::slice::from_ref(las), a.las_epsg)
            .with_context(|| format!("the CRS of {}", las.display()))?
    else {
        println!(
            "{} names no CRS: the map stays in its local frame (give --las-epsg CODE to place \
             it on the globe)",
            las.display()
        );
        return Ok((None, None));
    };
    println!(
        "{} (EPSG:{}, {}): the map's origin is {:.6}, {:.6} (the tiles' centre); true north \
         lies {:.3} deg from grid north there",
        las.display(),
        place.epsg,
        place.found.describe(),
        place.frame.origin.latitude_deg,
        place.frame.origin.longitude_deg,
        place.frame.north_bearing_deg
    );
    Ok((Some(place.frame.origin), Some(place.frame.enu_from_grid())))
}

/// `terrainmesh demo`: `run` plus two drones flying into map `demo`.
pub async fn demo(a: &DemoArgs) -> Result<()> {
    let source = match &a.las {
        Some(p) => SurfaceSource::Las {
            paths: vec![p.clone()],
            ortho: a.ortho.clone(),
            unit_m: None,
            cell_m: None,
            classes: ClassLabels::file(),
        },
        None => SurfaceSource::Procedural(SceneParams {
            size_m: 300.0,
            cell_m: 0.25,
            seed: 0,
        }),
    };
    let run = RunArgs {
        http: a.http,
        state: None,
        workers: a.workers,
        listen: Some(a.listen.clone()),
        secure: None,
        http_security: Default::default(),
        worker: a.worker.clone(),
        merge: a.merge.clone(),
        limits: IngestLimitArgs::default(),
    };
    let sys = System::start(run.config()?).await?;
    println!(
        "terrainmesh demo: zenoh {} | live view http://{}/maps/demo/view | maps http://{}/ | \
         GLB http://{}/maps/demo/mesh.glb | 3D Tiles http://{}/maps/demo/tileset.json",
        sys.router_endpoint, sys.http_addr, sys.http_addr, sys.http_addr, sys.http_addr
    );
    let (origin, enu_from_scene) = demo_place(a)?;
    let mut flights = tokio::task::spawn_blocking({
        let (source, frames) = (source.clone(), a.frames);
        move || drone_flights(&source, frames, "demo")
    })
    .await??;
    for kf in flights.iter_mut().flat_map(|f| f.1.iter_mut()) {
        kf.geodetic_origin = origin;
        if let Some(r) = enu_from_scene {
            kf.world_from_camera = Pose {
                translation_m: r * kf.world_from_camera.translation_m,
                rotation: r * kf.world_from_camera.rotation,
            };
        }
    }
    let pb = progress::bar(flights.iter().map(|f| f.1.len()).sum(), "flying");
    let mut tasks = Vec::new();
    for (d, kfs) in flights {
        let session = ZenohConfig::client(&sys.router_endpoint).open().await?;
        let drone = Drone::new(session, "demo", &d);
        let (pb, rate) = (pb.clone(), a.rate);
        tasks.push(tokio::spawn(async move {
            let r = fly(
                &drone,
                kfs.into_iter().map(|k| {
                    pb.inc(1);
                    Ok(k)
                }),
                rate,
                &RetryPolicy::default(),
            )
            .await;
            if let Err(e) = drone.session.close().await {
                tracing::warn!("closing a drone's zenoh session: {e}");
            }
            r
        }));
    }
    let mut accepted = 0;
    for t in tasks {
        accepted += t.await??.accepted;
    }
    pb.finish_and_clear();
    println!(
        "{accepted} keyframes accepted; map at http://{}/maps/demo/mesh.glb",
        sys.http_addr
    );
    if !a.exit {
        println!("serving until Ctrl-C");
        ctrl_c().await;
    } else {
        // Give the workers time to finish what was accepted.
        let deadline = Instant::now() + Duration::from_secs(120);
        while Instant::now() < deadline
            && !sys.metrics.render().contains(&format!(
                "terrainmesh_map_version{{map=\"demo\"}} {accepted}"
            ))
        {
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        match get_text(sys.http_addr, "/maps").await {
            Ok(body) => println!("{body}"),
            Err(e) => tracing::warn!("reading /maps: {e}"),
        }
    }
    sys.stop().await;
    Ok(())
}

/// The body of a plain HTTP/1.0 GET (for the demo's summary).
async fn get_text(addr: SocketAddr, path: &str) -> Result<String> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let fetch = async {
        let mut s = tokio::net::TcpStream::connect(addr).await?;
        s.write_all(format!("GET {path} HTTP/1.0\r\nHost: {addr}\r\n\r\n").as_bytes())
            .await?;
        let mut raw = Vec::new();
        s.read_to_end(&mut raw).await?;
        anyhow::Ok(raw)
    };
    let raw = tokio::time::timeout(Duration::from_secs(10), fetch).await??;
    let text = String::from_utf8_lossy(&raw).to_string();
    Ok(text
        .split_once("\r\n\r\n")
        .map_or(text.clone(), |(_, body)| body.to_string()))
}

/// The flags every service shares.
#[derive(clap::Args, Debug, Clone)]
pub struct ServiceArgs {
    /// zenoh router to connect to [default: tcp/127.0.0.1:7447, or the endpoints of
    /// `--zenoh-config`].
    #[arg(long)]
    pub connect: Option<String>,
    /// A zenoh configuration file (zenoh's JSON5: TLS, user/password, ...); `--connect`
    /// overrides its endpoints.
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// Where `/metrics`, `/healthz` and `/readyz` listen (port 0: any free port; without
    /// it the merger serves them on `--http`).
    #[arg(long)]
    pub metrics_addr: Option<SocketAddr>,
}

/// Who may read the merger's HTTP API and how long a client may hold it.
#[derive(clap::Args, Debug, Clone)]
pub struct HttpSecurityArgs {
    /// Bearer tokens required for map data: `ID TOKEN MAPS` lines (`MAPS`: `*` or a
    /// comma list), as `terrainmesh deploy acl` writes to `http-tokens.txt`.
    #[arg(long)]
    pub http_tokens: Option<PathBuf>,
    /// Most HTTP connections at once (more are closed as they arrive).
    #[arg(long, default_value_t = HttpSecurityArgs::default().http_max_connections)]
    pub http_max_connections: usize,
    /// Seconds a client has to send a request head (slow clients are disconnected).
    #[arg(long, default_value_t = HttpSecurityArgs::default().http_header_timeout_s)]
    pub http_header_timeout_s: f64,
    /// Seconds a handler may take to start its answer (then 503; streamed bodies are not
    /// cut).
    #[arg(long, default_value_t = HttpSecurityArgs::default().http_handler_timeout_s)]
    pub http_handler_timeout_s: f64,
}

impl Default for HttpSecurityArgs {
    /// What the command line gives when no flag is set.
    fn default() -> Self {
        let l = terrainmesh_runtime::http::HttpLimits::default();
        Self {
            http_tokens: None,
            http_max_connections: l.max_connections,
            http_header_timeout_s: l.header_read_timeout.as_secs_f64(),
            http_handler_timeout_s: l.handler_timeout.as_secs_f64(),
        }
    }
}

impl HttpSecurityArgs {
    pub fn tokens(&self) -> Result<Option<terrainmesh_merger::auth::HttpTokens>> {
        self.http_tokens
            .as_deref()
            .map(terrainmesh_merger::auth::HttpTokens::from_file)
            .transpose()
            .map_err(Into::into)
    }

    pub fn limits(&self) -> Result<terrainmesh_runtime::http::HttpLimits> {
        let seconds = |s: f64, what: &str| {
            std::time::Duration::try_from_secs_f64(s)
                .map_err(|e| anyhow::anyhow!("{what} {s}: {e}"))
        };
        Ok(terrainmesh_runtime::http::HttpLimits {
            max_connections: self.http_max_connections,
            header_read_timeout: seconds(self.http_header_timeout_s, "--http-header-timeout-s")?,
            handler_timeout: seconds(self.http_handler_timeout_s, "--http-handler-timeout-s")?,
            ..Default::default()
        })
    }
}

#[derive(clap::Subcommand, Debug, Clone)]
pub enum ServiceCommand {
    /// Keyframe ingest.
    Ingest {
        #[command(flatten)]
        common: ServiceArgs,
        /// Folder of the journal (`ingest.redb`): accepted keyframes survive restarts.
        #[arg(long)]
        state: Option<PathBuf>,
        #[command(flatten)]
        limits: IngestLimitArgs,
    },
    /// One reconstruction worker.
    Reconstruct {
        #[command(flatten)]
        common: ServiceArgs,
        #[arg(long)]
        id: Option<String>,
        #[command(flatten)]
        worker: WorkerArgs,
        /// Keyframes this worker reconstructs at once.
        #[arg(long, default_value_t = 1)]
        concurrency: usize,
    },
    /// The map merger and its HTTP API.
    Merger {
        #[command(flatten)]
        common: ServiceArgs,
        #[arg(long, default_value = "127.0.0.1:8080")]
        http: SocketAddr,
        /// Folder of the map state (`merger.redb`).
        #[arg(long)]
        state: Option<PathBuf>,
        /// Every this many applied keyframes of a map become one stored snapshot segment.
        #[arg(long, default_value_t = 256)]
        segment_keyframes: u64,
        #[command(flatten)]
        merge: MergeArgs,
        #[command(flatten)]
        http_security: HttpSecurityArgs,
    },
}

/// Serves `/metrics`, `/healthz`, `/readyz` when `--metrics-addr` is given; prints the
/// bound address (`metrics http://ADDR`) on stdout.
async fn service_http(
    common: &ServiceArgs,
    metrics: &Metrics,
    readiness: &terrainmesh_runtime::http::Readiness,
    shutdown: &terrainmesh_runtime::Shutdown,
) -> Result<()> {
    if let Some(addr) = common.metrics_addr {
        let (bound, _task) = terrainmesh_runtime::http::spawn_service_http(
            addr,
            metrics.clone(),
            readiness.clone(),
            shutdown.clone(),
        )
        .await?;
        println!("metrics http://{bound}");
    }
    Ok(())
}

/// `terrainmesh service ...`: one service, connected to a zenoh router. Ctrl-C and
/// SIGTERM drain it.
pub async fn service(c: &ServiceCommand) -> Result<()> {
    let shutdown = terrainmesh_runtime::ctrl_c_shutdown();
    let metrics = Metrics::new();
    match c {
        ServiceCommand::Ingest {
            common,
            state,
            limits,
        } => {
            let s = open_client(common.connect.as_deref(), common.zenoh_config.as_deref()).await?;
            let readiness = terrainmesh_runtime::http::Readiness::new(s.clone(), None);
            service_http(common, &metrics, &readiness, &shutdown).await?;
            let config = limits.config(terrainmesh_ingest::IngestConfig {
                state_dir: state.clone(),
                metrics,
                ..Default::default()
            });
            terrainmesh_ingest::run_with(config, s.clone(), shutdown, Some(readiness)).await?;
            s.close()
                .await
                .map_err(|e| anyhow::anyhow!("closing zenoh: {e}"))?;
        }
        ServiceCommand::Reconstruct {
            common,
            id,
            worker,
            concurrency,
        } => {
            let s = open_client(common.connect.as_deref(), common.zenoh_config.as_deref()).await?;
            let readiness = terrainmesh_runtime::http::Readiness::new(s.clone(), None);
            service_http(common, &metrics, &readiness, &shutdown).await?;
            let WorkerSettings {
                method,
                refine,
                guard,
                segment,
                semantics,
                backend,
            } = worker.settings()?;
            let config = terrainmesh_reconstruct::ReconstructConfig {
                worker_id: id.clone(),
                method,
                refine,
                guard,
                segment,
                semantics,
                backend,
                concurrency: *concurrency,
                metrics,
                started: readiness.started.clone(),
            };
            terrainmesh_reconstruct::run(config, s.clone(), shutdown).await?;
            s.close()
                .await
                .map_err(|e| anyhow::anyhow!("closing zenoh: {e}"))?;
        }
        ServiceCommand::Merger {
            common,
            http,
            state,
            segment_keyframes,
            merge,
            http_security,
        } => {
            let s = open_client(common.connect.as_deref(), common.zenoh_config.as_deref()).await?;
            let config = terrainmesh_merger::MergerConfig {
                http_addr: *http,
                state_dir: state.clone(),
                metrics: metrics.clone(),
                segment_keyframes: *segment_keyframes,
                merge: merge.merge,
                paper: merge.paper(),
                origins: merge.origins(),
                cors_allow_origin: merge.cors_allow_origin.clone(),
                map_idle_after: merge.map_idle_after(),
                map_finish_after: merge.map_finish_after(),
                http_tokens: http_security.tokens()?,
                http_limits: http_security.limits()?,
                // `/metrics` moves there (an internal interface for Prometheus); without
                // it, the API's port serves it (with tokens: to a token for every map).
                metrics_addr: common.metrics_addr,
                ..Default::default()
            };
            let (tx, rx) = tokio::sync::oneshot::channel();
            let run = tokio::spawn(terrainmesh_merger::run_with(
                config,
                s.clone(),
                shutdown,
                Some(tx),
            ));
            if let Ok(addr) = rx.await {
                println!("merger http://{addr}");
            }
            run.await??;
            s.close()
                .await
                .map_err(|e| anyhow::anyhow!("closing zenoh: {e}"))?;
        }
    }
    Ok(())
}

/// A router without TLS, passwords or access control on an address other than loopback
/// lets anyone who reaches it in: say so, loudly, once.
fn warn_if_open(endpoint: &str) {
    let host = endpoint
        .split_once('/')
        .map_or(endpoint, |(_, rest)| rest)
        .rsplit_once(':')
        .map_or(endpoint, |(h, _)| h)
        .trim_matches(['[', ']']);
    let loopback = host
        .parse::<std::net::IpAddr>()
        .map_or(host == "localhost", |ip| ip.is_loopback());
    if !loopback {
        tracing::warn!(
            "the zenoh router on {endpoint} has no TLS, passwords or access control: anyone who \
             reaches it can send keyframes, publish meshes and pose as a worker (see the README's \
             \"Securing a deployment\": `terrainmesh deploy acl`, then `--secure` or `--zenoh-config`)"
        );
    }
}

#[derive(clap::Args, Debug, Clone)]
pub struct RouterArgs {
    /// Endpoint to listen on [default: tcp/127.0.0.1:7447, or the endpoints of
    /// `--zenoh-config`].
    #[arg(long)]
    pub listen: Option<String>,
    /// A zenoh configuration file (zenoh's JSON5: TLS, authentication, access control);
    /// `--listen` overrides its endpoints.
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
}

/// `terrainmesh router`: a plain zenoh router (multicast scouting off) until Ctrl-C or
/// SIGTERM.
pub async fn router(a: &RouterArgs) -> Result<()> {
    let config = terrainmesh::deploy::router_config_as_found(ZenohConfig::router_from(
        a.listen.as_deref(),
        a.zenoh_config.clone(),
    ))?;
    if a.zenoh_config.is_none() {
        for endpoint in &config.listen {
            warn_if_open(endpoint);
        }
    }
    let session = config.open().await?;
    match (&a.listen, &a.zenoh_config) {
        (None, Some(file)) => println!("zenoh router on the endpoints of {}", file.display()),
        _ => println!("zenoh router on {}", config.listen.join(", ")),
    }
    terrainmesh_runtime::termination().await;
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing the router: {e}"))?;
    Ok(())
}

/// `terrainmesh bench-system`: end-to-end keyframes per second.
pub async fn bench_system(workers: &[usize], frames: usize, method_name: &str) -> Result<()> {
    let (method, refine, guard) = crate::evaluate::worker_method(method_name, None)?;
    let flights = tokio::task::spawn_blocking(move || {
        drone_flights(
            &SurfaceSource::Procedural(SceneParams {
                size_m: 300.0,
                cell_m: 0.25,
                seed: 0,
            }),
            frames,
            "bench",
        )
    })
    .await??;
    let total: usize = flights.iter().map(|f| f.1.len()).sum();
    for &w in workers {
        let sys = System::start(SystemConfig {
            workers: w,
            method,
            refine: refine.clone(),
            guard,
            ..Default::default()
        })
        .await?;
        let deadline = Instant::now() + Duration::from_secs(30);
        while !sys
            .metrics
            .render()
            .contains(&format!("terrainmesh_workers_live {w}"))
        {
            if Instant::now() > deadline {
                bail!("workers did not come up");
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        let start = Instant::now();
        let mut tasks = Vec::new();
        for (d, kfs) in flights.clone() {
            let session = ZenohConfig::client(&sys.router_endpoint).open().await?;
            let drone = Drone::new(session, "bench", &d);
            tasks.push(tokio::spawn(async move {
                fly(
                    &drone,
                    kfs.into_iter().map(Ok),
                    0.0,
                    &RetryPolicy::default(),
                )
                .await
            }));
        }
        for t in tasks {
            t.await??;
        }
        let want = format!("terrainmesh_map_version{{map=\"bench\"}} {total}");
        let deadline = Instant::now() + Duration::from_secs(600);
        while !sys.metrics.render().contains(&want) {
            if Instant::now() > deadline {
                bail!("the map did not complete");
            }
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        let secs = start.elapsed().as_secs_f64();
        println!(
            "workers {w}: {total} keyframes (512x512 PNG, 1000 points, method {method_name}) in {secs:.2} s = {:.1} keyframes/s end to end",
            total as f64 / secs
        );
        sys.stop().await;
    }
    Ok(())
}
