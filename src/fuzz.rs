//! A mutational fuzzer on stable Rust for the two decode paths that take bytes from the
//! network: a drone's keyframe (ingest: `decode_keyframe_within` and `verify_image`, what
//! runs before anything is acknowledged) and a mesh result (the merger:
//! `decode_mesh_result`). cargo-fuzz needs a nightly toolchain, so this is a plain loop:
//! seeds are valid messages; each execution mutates one (bit flips, byte overwrites with
//! interesting values, varint-shaped insertions, deletions, duplication of a range, splices
//! with another seed, truncation) and runs the target under `catch_unwind`. A panic is a
//! crash: the input is saved and counted. Errors are the expected outcome of bad input.
//!
//! `terrainmesh fuzz --target keyframe --executions 1000000` prints executions, crashes,
//! accepted and rejected inputs, and the process's peak memory (VmHWM).

use std::path::PathBuf;
use terrainmesh_geometry::keyframe::{ImageData, Keyframe, KeyframeId, LocalMesh};
use terrainmesh_geometry::{Image, Intrinsics, Pose, SparsePoint, TriMesh};
use terrainmesh_proto::codec::{self, KeyframeLimits, MeshResult};

/// What is fuzzed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Target {
    /// Keyframe decode, validation and image verification (ingest's path).
    Keyframe,
    /// Mesh result decode (the merger's path).
    MeshResult,
}

/// What a run found.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Report {
    pub executions: u64,
    /// Inputs that panicked (each saved when a crash folder is given).
    pub crashes: u64,
    /// Inputs the target accepted (valid after mutation).
    pub accepted: u64,
    /// Inputs rejected with an error, by error label (`malformed`, `bad_image`, ...).
    pub rejected: std::collections::BTreeMap<String, u64>,
    /// Peak resident memory of the process (VmHWM), KiB; 0 where /proc is unavailable.
    pub peak_rss_kib: u64,
}

/// xorshift64*: a small deterministic generator (runs are reproducible from the seed).
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }

    pub fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            (self.next_u64() % n as u64) as usize
        }
    }
}

/// Bytes worth writing: boundaries of varints, lengths and protobuf tags.
const INTERESTING: [u8; 12] = [
    0x00, 0x01, 0x7f, 0x80, 0xff, 0x08, 0x10, 0x12, 0x1a, 0x22, 0x2a, 0x3a,
];

/// One mutation of `input` (with `other` for splices); at most `max_len` bytes.
pub fn mutate(input: &[u8], other: &[u8], rng: &mut Rng, max_len: usize) -> Vec<u8> {
    let mut out = input.to_vec();
    let rounds = 1 + rng.below(4);
    for _ in 0..rounds {
        let len = out.len();
        match rng.below(8) {
            0 if len > 0 => {
                let i = rng.below(len);
                out[i] ^= 1 << rng.below(8);
            }
            1 if len > 0 => {
                let i = rng.below(len);
                out[i] = INTERESTING[rng.below(INTERESTING.len())];
            }
            2 => {
                // A varint of a random size class (a length or a field value).
                let mut v = match rng.below(4) {
                    0 => rng.below(128) as u64,
                    1 => rng.below(1 << 16) as u64,
                    2 => u32::MAX as u64 + rng.below(1000) as u64,
                    _ => rng.next_u64(),
                };
                let at = rng.below(len + 1);
                let mut bytes = Vec::new();
                loop {
                    let b = (v & 0x7f) as u8;
                    v >>= 7;
                    if v == 0 {
                        bytes.push(b);
                        break;
                    }
                    bytes.push(b | 0x80);
                }
                out.splice(at..at, bytes);
            }
            3 if len > 1 => {
                let a = rng.below(len);
                let b = (a + 1 + rng.below(64)).min(len);
                out.drain(a..b);
            }
            4 if len > 1 => {
                let a = rng.below(len);
                let b = (a + 1 + rng.below(256)).min(len);
                let copy = out[a..b].to_vec();
                let at = rng.below(len + 1);
                out.splice(at..at, copy);
            }
            5 if !other.is_empty() => {
                let cut = rng.below(len + 1);
                let from = rng.below(other.len());
                out.truncate(cut);
                out.extend_from_slice(&other[from..]);
            }
            6 if len > 0 => out.truncate(rng.below(len)),
            _ if len > 0 => {
                let i = rng.below(len);
                out[i] = rng.next_u64() as u8;
            }
            _ => out.push(rng.next_u64() as u8),
        }
    }
    out.truncate(max_len);
    out
}

/// A small valid keyframe: a 48 x 32 PNG, 40 keypoints, a nadir camera 60 m up.
pub fn seed_keyframe(seq: u64, png: bool) -> Keyframe {
    let (w, h) = (48u32, 32u32);
    let pixels: Vec<u8> = (0..w * h * 3).map(|i| (i * 37 % 251) as u8).collect();
    let img = Image::from_vec(w, h, 3, pixels).unwrap_or_else(|_| Image::filled(w, h, 3, 128));
    let image = if png {
        codec::encode_png(&img).map_or(ImageData::Rgb8(img.clone()), ImageData::Png)
    } else {
        ImageData::Rgb8(img)
    };
    let keypoints = (0..40)
        .map(|i| SparsePoint {
            u: 1.0 + (i * 7 % 46) as f64,
            v: 1.0 + (i * 5 % 30) as f64,
            depth_m: 55.0 + (i % 9) as f64,
        })
        .collect();
    Keyframe {
        id: KeyframeId {
            map_id: "fuzz".into(),
            drone_id: "drone-1".into(),
            drone_seq: seq,
        },
        capture_time_ns: 1_700_000_000_000_000_000 + seq,
        intrinsics: Intrinsics {
            fx: 40.0,
            fy: 40.0,
            cx: 24.0,
            cy: 16.0,
            width: w,
            height: h,
        },
        world_from_camera: Pose::from_axes(
            nalgebra::Vector3::new(seq as f64, 0.0, 60.0),
            nalgebra::Matrix3::from_columns(&[
                nalgebra::Vector3::x(),
                -nalgebra::Vector3::y(),
                -nalgebra::Vector3::z(),
            ]),
        ),
        image,
        keypoints,
        sigma_m: (seq % 2 == 0).then(|| vec![0.5; 40]),
        drone_session: "boot-1".into(),
        geodetic_origin: terrainmesh_geometry::geodesy::GeodeticOrigin::new(52.0, 4.37, 45.0).ok(),
    }
}

/// A small valid mesh result: a 6 x 6 grid with colours, and a failure notice.
pub fn seed_mesh_results() -> Vec<Vec<u8>> {
    let n = 6u32;
    let vertices = (0..n * n)
        .map(|i| nalgebra::Vector3::new((i % n) as f64, (i / n) as f64, 50.0 + (i % 3) as f64))
        .collect();
    let mut faces = Vec::new();
    for j in 0..n - 1 {
        for i in 0..n - 1 {
            let a = j * n + i;
            faces.push([a, a + 1, a + n + 1]);
            faces.push([a, a + n + 1, a + n]);
        }
    }
    let mut mesh = TriMesh::new(vertices, faces);
    mesh.colors = Some((0..n * n).map(|i| [i as u8, 9, 200]).collect());
    let kf = seed_keyframe(3, true);
    let local = LocalMesh {
        id: kf.id.clone(),
        map_seq: 3,
        capture_time_ns: kf.capture_time_ns,
        world_from_camera: kf.world_from_camera,
        intrinsics: kf.intrinsics,
        grid_n: n,
        mesh_camera_m: mesh,
        timings: vec![terrainmesh_geometry::keyframe::StageTiming {
            stage: "init".into(),
            duration_ms: 1.5,
        }],
        method: "init".into(),
        worker_id: "worker-0".into(),
        model_id: String::new(),
        segmenter_id: String::new(),
        geodetic_origin: kf.geodetic_origin,
    };
    vec![
        codec::encode_mesh_result(&MeshResult::Mesh(Box::new(local))),
        codec::encode_mesh_result(&MeshResult::Failure {
            map_id: "fuzz".into(),
            map_seq: 4,
            code: terrainmesh_proto::ErrorCode::ReconstructionFailed,
            reason: "no worker reconstructed it".into(),
        }),
    ]
}

/// The seeds of a target.
pub fn seeds(target: Target) -> Vec<Vec<u8>> {
    match target {
        Target::Keyframe => vec![
            codec::encode_keyframe(&seed_keyframe(1, true)),
            codec::encode_keyframe(&seed_keyframe(2, false)),
        ],
        Target::MeshResult => seed_mesh_results(),
    }
}

/// Runs the target once: `Ok` accepted, `Err(label)` rejected with that error label.
fn run_target(target: Target, input: &[u8], limits: &KeyframeLimits) -> Result<(), String> {
    match target {
        Target::Keyframe => {
            let kf =
                codec::decode_keyframe_within(input, limits).map_err(|e| e.label().to_owned())?;
            codec::verify_image(&kf.image, limits).map_err(|e| e.label().to_owned())
        }
        Target::MeshResult => codec::decode_mesh_result(input)
            .map(|_| ())
            .map_err(|e| e.label().to_owned()),
    }
}

/// Peak resident memory (VmHWM), KiB.
pub fn peak_rss_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|v| v.parse().ok())
        })
        .unwrap_or(0)
}

/// How a run goes.
#[derive(Debug, Clone)]
pub struct FuzzConfig {
    pub target: Target,
    pub executions: u64,
    pub seed: u64,
    /// Where crashing inputs are written (`crash-<n>.bin`); `None`: not saved.
    pub crash_dir: Option<PathBuf>,
    /// The limits the keyframe target runs under (ingest's defaults, with a smaller pixel
    /// budget so a mutated header cannot make one execution decode a huge image).
    pub limits: KeyframeLimits,
}

impl FuzzConfig {
    pub fn new(target: Target, executions: u64) -> Self {
        Self {
            target,
            executions,
            seed: 1,
            crash_dir: None,
            limits: KeyframeLimits {
                max_pixels: 1 << 20,
                ..KeyframeLimits::default()
            },
        }
    }
}

/// Runs `config.executions` mutated inputs through the target with `check` (the target by
/// default; tests pass a planted bug to see crashes counted). Inputs that were accepted join
/// the corpus, so mutations build on valid messages.
pub fn fuzz_with(
    config: &FuzzConfig,
    mut check: impl FnMut(&[u8]) -> Result<(), String>,
    mut progress: impl FnMut(u64),
) -> std::io::Result<Report> {
    let mut corpus = seeds(config.target);
    let max_len = corpus.iter().map(Vec::len).max().unwrap_or(64) * 2;
    let mut rng = Rng::new(config.seed);
    let mut report = Report::default();
    if let Some(d) = &config.crash_dir {
        std::fs::create_dir_all(d)?;
    }
    // A panic is the finding: keep the default hook from printing every one.
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    for i in 0..config.executions {
        let a = rng.below(corpus.len());
        let b = rng.below(corpus.len());
        let input = mutate(&corpus[a], &corpus[b], &mut rng, max_len);
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| check(&input)));
        report.executions += 1;
        match outcome {
            Err(_) => {
                report.crashes += 1;
                if let Some(d) = &config.crash_dir {
                    std::fs::write(d.join(format!("crash-{}.bin", report.crashes)), &input)?;
                }
            }
            Ok(Ok(())) => {
                report.accepted += 1;
                if corpus.len() < 256 {
                    corpus.push(input);
                }
            }
            Ok(Err(label)) => *report.rejected.entry(label).or_default() += 1,
        }
        if i % 4096 == 0 {
            progress(i);
        }
    }
    std::panic::set_hook(hook);
    report.peak_rss_kib = peak_rss_kib();
    Ok(report)
}

/// [`fuzz_with`] on the real target.
pub fn fuzz(config: &FuzzConfig, progress: impl FnMut(u64)) -> std::io::Result<Report> {
    let (target, limits) = (config.target, config.limits);
    fuzz_with(config, |input| run_target(target, input, &limits), progress)
}

/// Writes a report as JSON.
pub fn report_json(config: &FuzzConfig, r: &Report, seconds: f64) -> serde_json::Value {
    serde_json::json!({
        "target": format!("{:?}", config.target),
        "executions": r.executions,
        "crashes": r.crashes,
        "accepted": r.accepted,
        "rejected": r.rejected,
        "peak_rss_kib": r.peak_rss_kib,
        "seconds": seconds,
        "executions_per_second": r.executions as f64 / seconds.max(1e-9),
        "seed": config.seed,
    })
}
