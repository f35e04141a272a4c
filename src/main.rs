//! The `terrainmesh` command line.

mod bench;
mod bench_ingest;
mod bench_merge;
mod demo;
mod eval_merge;
mod evaluate;
mod export_cmd;
mod live;
mod progress;
mod render_cmd;
mod soak;

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;
use terrainmesh_geometry::Intrinsics;

#[derive(Parser, Debug)]
#[command(
    name = "terrainmesh",
    version,
    about = "Metric-semantic terrain meshes from drone keyframes"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(clap::Args, Debug, Clone)]
struct CameraArgs {
    /// Focal length in pixels (fx = fy).
    #[arg(long, default_value_t = 512.0)]
    f: f64,
    /// Principal point x (default: width / 2).
    #[arg(long)]
    cx: Option<f64>,
    /// Principal point y (default: height / 2).
    #[arg(long)]
    cy: Option<f64>,
    #[arg(long, default_value_t = 512)]
    width: u32,
    #[arg(long, default_value_t = 512)]
    height: u32,
}

impl CameraArgs {
    fn intrinsics(&self) -> Intrinsics {
        Intrinsics {
            fx: self.f,
            fy: self.f,
            cx: self.cx.unwrap_or(self.width as f64 / 2.0),
            cy: self.cy.unwrap_or(self.height as f64 / 2.0),
            width: self.width,
            height: self.height,
        }
    }
}

#[derive(Subcommand, Debug)]
enum Command {
    /// The live demo: all services in this process plus two drones flying a procedural
    /// scene (or `--las` data) into map `demo`, served at http://HTTP/maps/demo/mesh.glb.
    Demo(live::DemoArgs),
    /// Every service in this process (zenoh router, ingest, workers, merger, HTTP).
    Run(live::RunArgs),
    /// A drone replaying a recorded sequence into a running system; prints rejections.
    Replay(live::ReplayArgs),
    /// A plain zenoh router for services and drones run as separate processes.
    Router(live::RouterArgs),
    /// One service on its own, connected to a zenoh router.
    Service {
        #[command(subcommand)]
        command: live::ServiceCommand,
    },
    /// End-to-end keyframes per second of the in-process system.
    BenchSystem {
        /// Worker counts to measure.
        #[arg(long, value_delimiter = ',', default_value = "1,2")]
        workers: Vec<usize>,
        /// Keyframes per drone (two drones).
        #[arg(long, default_value_t = 30)]
        frames: usize,
        /// Worker method (`refine`, `init`, ...).
        #[arg(long, default_value = "refine")]
        method: String,
    },
    /// Keyframes a second ingest checks, journals and acknowledges for camera-sized
    /// images from several drones at once (no workers).
    BenchIngest(bench_ingest::BenchIngestArgs),
    /// Drones streaming for minutes with GLB downloads: sustained keyframes/s,
    /// send-to-applied latency, merger memory and state per keyframe, restart time.
    BenchSoak(soak::SoakArgs),
    /// Offline: render a procedural flight, reconstruct and evaluate every keyframe, write
    /// figures (needs no external data).
    OfflineDemo(demo::DemoArgs),
    /// Evaluate SD-tri, Init (576/1024/2025 vertices), Init-tri (1024) and Refine on one frame folder
    /// (RGB.png, GT_Depth.png, SparseDepth.png[, GT_Semantics.png]).
    EvalFrame {
        dir: PathBuf,
        /// Print one JSON object keyed by method.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        camera: CameraArgs,
        /// Seed of the Chamfer surface samples.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Refinement model for the `refine` entry (default: the committed model).
        #[arg(long)]
        model: Option<PathBuf>,
        /// 2D segmenter of the class scores: `default`, `none` or an ONNX file.
        #[arg(long, default_value = "default")]
        segmenter: String,
        /// Image ablation: `as-is` or `grey` (every pixel mid grey).
        #[arg(long, default_value = "as-is")]
        image: evaluate::ImageUse,
        #[command(flatten)]
        guard: evaluate::GuardOverrides,
    },
    /// Evaluate methods over a sequence: the paper-style table, JSON and figures.
    Eval(evaluate::EvalArgs),
    /// Datasets: render drone flights into the TerrainMesh layout.
    Dataset {
        #[command(subcommand)]
        command: DatasetCommand,
    },
    /// Mutational fuzzing of the network decode paths (keyframes at ingest, mesh results
    /// at the merger): executions, crashes (saved), peak memory.
    Fuzz {
        #[arg(long, value_enum, default_value = "keyframe")]
        target: terrainmesh::fuzz::Target,
        #[arg(long, default_value_t = 1_000_000)]
        executions: u64,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Folder for crashing inputs.
        #[arg(long, default_value = "fuzz-crashes")]
        crash_dir: PathBuf,
    },
    /// Securing a deployment: certificates, credentials, zenoh access control.
    Deploy {
        #[command(subcommand)]
        command: DeployCommand,
    },
    /// Single-threaded micro-benchmarks (median of repeated runs).
    Bench {
        /// Print JSON.
        #[arg(long)]
        json: bool,
        /// Repetitions per measurement.
        #[arg(long, default_value_t = 30)]
        repeats: usize,
        /// Instead: the paper merge over synthetic flights that fly one area repeatedly
        /// (cost per keyframe first and last, size, memory).
        #[arg(long)]
        merge: bool,
        /// Flight sizes for `--merge`, keyframes.
        #[arg(long, value_delimiter = ',', default_value = "100,1000,5000")]
        flights: Vec<usize>,
        /// Refinement model file (default: the committed one), e.g. to time a re-exported
        /// graph against the committed one in the same build.
        #[arg(long, conflicts_with = "merge")]
        model: Option<PathBuf>,
    },
}

#[derive(Subcommand, Debug)]
enum DeployCommand {
    /// From a fleet list: a CA, the router's TLS certificate, a password (and with
    /// `mutual_tls` a client certificate) per client, zenoh configuration files for the
    /// router and every role with the fleet's access control, and HTTP bearer tokens.
    /// Run again after editing the fleet: the CA and existing secrets are kept.
    Acl {
        /// The fleet (TOML: `listen`, `connect`, `router_names`, `mutual_tls`,
        /// `[[drones]] id, maps`, `[[viewers]] id, maps`).
        #[arg(long)]
        fleet: PathBuf,
        /// Output folder (keep it secret: it holds the CA key and every password).
        #[arg(long, default_value = "terrainmesh-secrets")]
        out: PathBuf,
        /// Where the folder will be at run time (overrides the fleet's `installed_at`).
        #[arg(long)]
        installed_at: Option<PathBuf>,
    },
    /// Print the role table the generated access control enforces.
    Roles,
}

#[derive(Subcommand, Debug)]
enum DatasetCommand {
    /// Render a flight over a LAS/LAZ surface or the procedural scene.
    Render(Box<render_cmd::RenderArgs>),
    /// Export the refinement network's inputs and ground truth as .npy for the trainer.
    ExportTraining(export_cmd::ExportArgs),
    /// Derive classes for a classified cloud by the rules `render --classes` uses and
    /// report how they agree with the file's (confusion, IoU per class).
    CheckClasses(render_cmd::CheckClassesArgs),
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?)
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match cli.command {
        Command::EvalFrame {
            dir,
            json,
            camera,
            seed,
            model,
            segmenter,
            image,
            guard,
        } => {
            evaluate::eval_frame(&evaluate::EvalFrameArgs {
                dir: &dir,
                intrinsics: camera.intrinsics(),
                json,
                seed,
                model: model.as_deref(),
                segmenter: &segmenter,
                image,
                guard: &guard,
            })?;
        }
        Command::OfflineDemo(args) => demo::run(&args)?,
        Command::Demo(args) => runtime()?.block_on(live::demo(&args))?,
        Command::Run(args) => runtime()?.block_on(live::run(&args))?,
        Command::Replay(args) => runtime()?.block_on(live::replay(&args))?,
        Command::BenchIngest(args) => runtime()?.block_on(bench_ingest::run(&args))?,
        Command::BenchSoak(args) => runtime()?.block_on(soak::run(&args))?,
        Command::Router(args) => runtime()?.block_on(live::router(&args))?,
        Command::Service { command } => runtime()?.block_on(live::service(&command))?,
        Command::BenchSystem {
            workers,
            frames,
            method,
        } => runtime()?.block_on(live::bench_system(&workers, frames, &method))?,
        Command::Eval(args) => {
            if args.merge {
                eval_merge::eval_merge(&args, args.every)?;
            } else {
                evaluate::eval_dataset(&args)?;
            }
        }
        Command::Dataset {
            command: DatasetCommand::Render(args),
        } => render_cmd::run(&args)?,
        Command::Dataset {
            command: DatasetCommand::ExportTraining(args),
        } => export_cmd::run(&args)?,
        Command::Dataset {
            command: DatasetCommand::CheckClasses(args),
        } => render_cmd::check_classes(&args)?,
        Command::Fuzz {
            target,
            executions,
            seed,
            crash_dir,
        } => {
            let mut config = terrainmesh::fuzz::FuzzConfig::new(target, executions);
            config.seed = seed;
            config.crash_dir = Some(crash_dir.clone());
            let bar = progress::bar(executions as usize, "fuzz");
            let start = std::time::Instant::now();
            let report = terrainmesh::fuzz::fuzz(&config, |i| bar.set_position(i))?;
            bar.finish_and_clear();
            let j = terrainmesh::fuzz::report_json(&config, &report, start.elapsed().as_secs_f64());
            println!("{}", serde_json::to_string_pretty(&j)?);
            if report.crashes > 0 {
                anyhow::bail!(
                    "{} crashing inputs saved in {}",
                    report.crashes,
                    crash_dir.display()
                );
            }
        }
        Command::Deploy {
            command:
                DeployCommand::Acl {
                    fleet,
                    out,
                    installed_at,
                },
        } => {
            let text = std::fs::read_to_string(&fleet)
                .map_err(|e| anyhow::anyhow!("{}: {e}", fleet.display()))?;
            let mut f = terrainmesh::deploy::Fleet::from_toml(&text)?;
            if installed_at.is_some() {
                f.installed_at = installed_at;
            }
            let g = terrainmesh::deploy::generate(&f, &out)?;
            println!("wrote {} (roles.md has the role table)", g.dir.display());
            println!("router: --zenoh-config {}", g.router.display());
            for (name, path) in &g.clients {
                println!("{name}: --zenoh-config {}", path.display());
            }
            println!("merger: --http-tokens {}", g.http_tokens.display());
            if !g.new_credentials.is_empty() {
                println!("new credentials: {}", g.new_credentials.join(", "));
            }
        }
        Command::Deploy {
            command: DeployCommand::Roles,
        } => print!("{}", terrainmesh::deploy::role_table()?),
        Command::Bench {
            json,
            repeats,
            merge,
            flights,
            model,
        } => {
            if merge {
                bench_merge::run(json, &flights)?
            } else {
                bench::run(json, repeats, model.as_deref())?
            }
        }
    }
    Ok(())
}
