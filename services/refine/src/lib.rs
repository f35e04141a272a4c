//! Learned refinement of the initialized grid mesh (TerrainMesh paper, section V-B):
//! the ONNX model contract ([`contract`]) and inference with `ort`.
//!
//! Backends (cargo features, exclusive): `tract` (default) runs the model with the pure
//! Rust tract engine through ort's API; `onnxruntime` loads a real ONNX Runtime shared
//! library at run time (CPU, CUDA or TensorRT execution provider) for GPU ground stations.
//! A backend session runs one inference at a time, so a [`Refiner`] keeps a pool of
//! sessions and every concurrently refining thread uses its own.

pub mod contract;
pub mod segment;

pub use contract::{ModelContract, ModelInit, read_contract};
pub use segment::{SegmentContract, Segmenter, read_segment_contract};

use ort::session::Session;
use ort::session::builder::GraphOptimizationLevel;
use ort::value::{Tensor, TensorRef};
use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};
use terrainmesh_geometry::raster::rasterize_depth;
use terrainmesh_geometry::refine_input::{CHANNELS, RefineInput, build_refine_input_in};
use terrainmesh_geometry::{DepthImage, GeometryError, Image, Intrinsics, SparsePoint, TriMesh};

#[cfg(all(feature = "tract", feature = "onnxruntime"))]
compile_error!(
    "features `tract` and `onnxruntime` are exclusive: build with `--no-default-features --features onnxruntime`"
);
#[cfg(not(any(feature = "tract", feature = "onnxruntime")))]
compile_error!("enable one backend feature: `tract` (default) or `onnxruntime`");

/// The committed default model, produced by `bash training/train.sh` (see
/// `services/refine/model/manifest.json`).
pub static DEFAULT_MODEL_ONNX: &[u8] = include_bytes!("../model/terrainmesh-refine.onnx");
/// The manifest beside it: command, seed, data, validation metrics.
pub static DEFAULT_MODEL_MANIFEST: &str = include_str!("../model/manifest.json");

#[derive(Debug, thiserror::Error)]
pub enum RefineError {
    #[error("model contract: {0}")]
    Contract(String),
    #[error("reading the model {path}: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("inference backend: {0}")]
    Backend(String),
    #[error("refinement input: {0}")]
    Input(#[from] GeometryError),
    #[error("the network returned {0}")]
    Output(String),
}

pub(crate) fn backend_err(e: impl std::fmt::Display) -> RefineError {
    RefineError::Backend(e.to_string())
}

/// Execution provider of the `onnxruntime` backend.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ExecutionProvider {
    #[default]
    Cpu,
    Cuda,
    TensorRt,
}

impl std::str::FromStr for ExecutionProvider {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "cpu" => Ok(Self::Cpu),
            "cuda" => Ok(Self::Cuda),
            "tensorrt" => Ok(Self::TensorRt),
            other => Err(format!(
                "unknown execution provider `{other}` (cpu, cuda, tensorrt)"
            )),
        }
    }
}

/// Backend settings.
#[derive(Debug, Clone, Default)]
pub struct BackendConfig {
    /// ONNX Runtime library for the `onnxruntime` backend (default: `ORT_DYLIB_PATH`, then
    /// the system's `libonnxruntime.so`). Ignored by tract.
    pub onnxruntime_library: Option<PathBuf>,
    pub execution_provider: ExecutionProvider,
    /// Intra-op threads per session (`onnxruntime`; tract runs on the calling thread).
    pub intra_threads: usize,
}

/// The name of the backend this build runs.
pub fn backend_name() -> &'static str {
    if cfg!(feature = "tract") {
        "tract"
    } else {
        "onnxruntime"
    }
}

/// The process-wide ort environment, made once.
fn environment(cfg: &BackendConfig) -> Result<&'static ort::environment::Environment, RefineError> {
    static ENV: OnceLock<Result<ort::environment::Environment, String>> = OnceLock::new();
    ENV.get_or_init(|| {
        #[cfg(feature = "tract")]
        let builder = {
            let _ = cfg;
            ort::set_api(ort_tract::api());
            ort::init()
        };
        #[cfg(feature = "onnxruntime")]
        let builder = match &cfg.onnxruntime_library {
            Some(path) => ort::init_from(path)
                .map_err(|e| format!("loading ONNX Runtime from {}: {e}", path.display()))?,
            None => ort::init(),
        };
        builder
            .with_name("terrainmesh")
            .build()
            .map_err(|e| e.to_string())
    })
    .as_ref()
    .map_err(|e| RefineError::Backend(e.clone()))
}

/// The network's answer for one keyframe, in units of the input's `scale_m`.
#[derive(Debug, Clone, PartialEq)]
pub struct RefineOutput {
    /// Final offsets (refined minus initialized vertex), camera frame, / `scale_m`.
    pub offsets_scaled: Vec<[f32; 3]>,
    /// Offsets after the first stage.
    pub offsets_stage1_scaled: Vec<[f32; 3]>,
}

/// A model's bytes and a pool of backend sessions over them: a session runs one
/// inference at a time, so every concurrently inferring thread takes its own.
#[derive(Debug)]
pub(crate) struct SessionPool {
    model: Vec<u8>,
    config: BackendConfig,
    sessions: Mutex<Vec<Session>>,
}

impl SessionPool {
    /// Builds a first session, so an operator the backend lacks fails here, not on the
    /// first keyframe.
    pub(crate) fn new(model: Vec<u8>, config: BackendConfig) -> Result<Self, RefineError> {
        let pool = Self {
            model,
            config,
            sessions: Mutex::new(Vec::new()),
        };
        let first = pool.new_session()?;
        pool.put_back(first);
        Ok(pool)
    }

    fn new_session(&self) -> Result<Session, RefineError> {
        let env = environment(&self.config)?;
        // Graph optimizations on, explicitly: ONNX Runtime enables them by default, but
        // ort-tract's session options start with them off (`perform_optimizations`
        // false), and then tract runs the decluttered typed graph instead of its
        // optimized one (kernel selection, packed weights, fused ops): about 2.4x slower
        // (services/refine/PROFILE.md).
        let mut builder = Session::builder(env)
            .map_err(backend_err)?
            .with_optimization_level(GraphOptimizationLevel::All)
            .map_err(backend_err)?;
        if cfg!(feature = "onnxruntime") {
            builder = builder
                .with_intra_threads(self.config.intra_threads.max(1))
                .map_err(backend_err)?;
        }
        #[cfg(feature = "onnxruntime")]
        {
            use ort::ep;
            let eps = match self.config.execution_provider {
                ExecutionProvider::Cpu => vec![],
                ExecutionProvider::Cuda => vec![ep::CUDA::default().build().error_on_failure()],
                ExecutionProvider::TensorRt => vec![
                    ep::TensorRT::default().build().error_on_failure(),
                    ep::CUDA::default().build().error_on_failure(),
                ],
            };
            builder = builder.with_execution_providers(eps).map_err(backend_err)?;
        }
        builder.commit_from_memory(&self.model).map_err(backend_err)
    }

    pub(crate) fn take(&self) -> Result<Session, RefineError> {
        let pooled = self
            .sessions
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .pop();
        match pooled {
            Some(s) => Ok(s),
            None => self.new_session(),
        }
    }

    pub(crate) fn put_back(&self, s: Session) {
        self.sessions
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .push(s);
    }
}

/// The float32 output `name` of a run: exactly `want` finite values, else a
/// [`RefineError::Output`] naming it (shared by every model of this crate).
pub(crate) fn read_output(
    outputs: &ort::session::SessionOutputs<'_>,
    name: &str,
    want: usize,
) -> Result<Vec<f32>, RefineError> {
    let value = outputs
        .get(name)
        .ok_or_else(|| RefineError::Output(format!("no output `{name}`")))?;
    let (shape, data) = value.try_extract_tensor::<f32>().map_err(backend_err)?;
    if data.len() != want {
        return Err(RefineError::Output(format!(
            "`{name}` with shape {shape:?}, expected {want} values"
        )));
    }
    if data.iter().any(|x| !x.is_finite()) {
        return Err(RefineError::Output(format!(
            "non-finite values in `{name}`"
        )));
    }
    Ok(data.to_vec())
}

/// The bytes of a model file.
fn read_model_file(path: &Path) -> Result<Vec<u8>, RefineError> {
    std::fs::read(path).map_err(|source| RefineError::Read {
        path: path.to_path_buf(),
        source,
    })
}

/// A learned model loaded from ONNX bytes with a committed default: the [`Refiner`] and
/// the [`Segmenter`]. The worker's model settings (`terrainmesh_reconstruct::ModelMode`)
/// load either through it.
pub trait OnnxModel: Sized {
    /// The committed model file, embedded in the build.
    const DEFAULT_ONNX: &'static [u8];

    /// Checks `model` against the contract and builds a first backend session.
    fn from_bytes(model: Vec<u8>, config: BackendConfig) -> Result<Self, RefineError>;

    /// The committed model on the given backend.
    fn default_model(config: BackendConfig) -> Result<Self, RefineError> {
        Self::from_bytes(Self::DEFAULT_ONNX.to_vec(), config)
    }

    /// A model file.
    fn from_file(path: &Path, config: BackendConfig) -> Result<Self, RefineError> {
        Self::from_bytes(read_model_file(path)?, config)
    }
}

impl OnnxModel for Refiner {
    const DEFAULT_ONNX: &'static [u8] = DEFAULT_MODEL_ONNX;
    fn from_bytes(model: Vec<u8>, config: BackendConfig) -> Result<Self, RefineError> {
        Self::new(model, config)
    }
}

/// A loaded, validated refinement model with its pool of backend sessions.
#[derive(Debug)]
pub struct Refiner {
    contract: ModelContract,
    pool: SessionPool,
}

impl Refiner {
    /// Validates `model` against the contract and builds a first session.
    pub fn new(model: Vec<u8>, config: BackendConfig) -> Result<Self, RefineError> {
        let contract = read_contract(&model)?;
        Ok(Self {
            contract,
            pool: SessionPool::new(model, config)?,
        })
    }

    pub fn contract(&self) -> &ModelContract {
        &self.contract
    }

    pub fn model_id(&self) -> &str {
        &self.contract.model_id
    }

    /// Runs the network on prepared inputs, borrowed: the image tensor (1.8 MB at
    /// 256 x 256) goes to the backend as a view, so the worker keeps it for the segmenter
    /// without a copy.
    pub fn run(&self, input: &RefineInput) -> Result<RefineOutput, RefineError> {
        let c = &self.contract;
        let v = c.vertex_count();
        if input.size != c.input_size {
            return Err(RefineError::Contract(format!(
                "input is {0}x{0}, model {1} takes {2}x{2}",
                input.size, c.model_id, c.input_size
            )));
        }
        if input.vertices_scaled.len() != v * 3 {
            return Err(RefineError::Contract(format!(
                "mesh has {} vertices, model {} refines {}x{} = {v}",
                input.vertices_scaled.len() / 3,
                c.model_id,
                c.grid_n,
                c.grid_n
            )));
        }
        let s = input.size as usize;
        if input.image.len() != CHANNELS * s * s {
            return Err(RefineError::Contract(format!(
                "image tensor has {} values, expected {CHANNELS} x {s} x {s}",
                input.image.len()
            )));
        }
        let image = TensorRef::from_array_view(([1usize, CHANNELS, s, s], &input.image[..]))
            .map_err(backend_err)?;
        let vertices = TensorRef::from_array_view(([1usize, v, 3], &input.vertices_scaled[..]))
            .map_err(backend_err)?;
        let camera =
            Tensor::from_array(([1usize, 4], input.camera.to_vec())).map_err(backend_err)?;
        let mut session = self.pool.take()?;
        let result = (|| {
            let outputs = session
                .run(ort::inputs! {
                    contract::INPUT_IMAGE => image,
                    contract::INPUT_VERTICES => vertices,
                    contract::INPUT_CAMERA => camera,
                })
                .map_err(backend_err)?;
            let read = |name: &str| -> Result<Vec<[f32; 3]>, RefineError> {
                let data = read_output(&outputs, name, v * 3)?;
                Ok(data.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect())
            };
            Ok(RefineOutput {
                offsets_scaled: read(contract::OUTPUT_OFFSETS)?,
                offsets_stage1_scaled: read(contract::OUTPUT_OFFSETS_STAGE1)?,
            })
        })();
        self.pool.put_back(session);
        result
    }

    /// Refines a keyframe's initialized grid mesh (camera frame, metres): builds the
    /// inputs (with the keypoints' depth sigmas when the keyframe has them), runs the
    /// network, moves every vertex by its offset times the keyframe's depth scale.
    /// Colours and class scores are dropped (they belong to the old positions).
    pub fn refine_mesh(
        &self,
        k: &Intrinsics,
        rgb: &Image<u8>,
        init_mesh: &TriMesh,
        points: &[SparsePoint],
        sigma_m: Option<&[f64]>,
    ) -> Result<TriMesh, RefineError> {
        self.refine_mesh_in(
            k,
            rgb,
            init_mesh,
            &rasterize_depth(k, init_mesh),
            points,
            sigma_m,
        )
    }

    /// [`Refiner::refine_mesh`] with the initialized mesh already rasterized
    /// (`init_raster`, [`rasterize_depth`] of `init_mesh` with `k`).
    pub fn refine_mesh_in(
        &self,
        k: &Intrinsics,
        rgb: &Image<u8>,
        init_mesh: &TriMesh,
        init_raster: &DepthImage,
        points: &[SparsePoint],
        sigma_m: Option<&[f64]>,
    ) -> Result<TriMesh, RefineError> {
        let input = build_refine_input_in(
            k,
            rgb,
            init_mesh,
            init_raster,
            points,
            sigma_m,
            self.contract.input_size,
        )?;
        self.refine_prepared(init_mesh, &input)
    }

    /// Refines `init_mesh` from inputs already built from it
    /// ([`build_refine_input_in`] with this model's input size).
    pub fn refine_prepared(
        &self,
        init_mesh: &TriMesh,
        input: &RefineInput,
    ) -> Result<TriMesh, RefineError> {
        let scale = input.scale_m;
        let out = self.run(input)?;
        let vertices = init_mesh
            .vertices
            .iter()
            .zip(&out.offsets_scaled)
            .map(|(v, o)| v + nalgebra::Vector3::new(o[0] as f64, o[1] as f64, o[2] as f64) * scale)
            .collect();
        Ok(TriMesh::new(vertices, init_mesh.faces.clone()))
    }
}
