//! The 2D segmenter (TerrainMesh paper, section V-C: class scores initialized from a 2D
//! segmentation sampled at the vertices) and, in the same model, Sem Refine: the paper's
//! joint geometric-semantic graph-convolution stage that turns the sampled scores into the
//! mesh's class logits and moves its vertices once more. An ONNX model over the
//! refinement network's own input tensor, run with the same backends and session pooling
//! as the [`crate::Refiner`].
//!
//! Contract `terrainmesh-segment/1` (a 2D segmenter alone):
//!
//! | name | kind | dtype | shape | meaning |
//! |---|---|---|---|---|
//! | `image` | input | float32 | `[1, 7, S, S]` | the refinement input tensor (contract named by `terrainmesh.input_contract`, [`terrainmesh_geometry::refine_input`]) |
//! | `logits` | output | float32 | `[1, 5, S/r, S/r]` | class logits (unknown, ground, vegetation, building, road) on a grid over the whole image, `r` = `terrainmesh.output_stride` |
//!
//! Contract `terrainmesh-segment/2` (segmenter + Sem Refine, `training/train_sem_refine.py`)
//! has the same `image` and `logits` and also:
//!
//! | name | kind | dtype | shape | meaning |
//! |---|---|---|---|---|
//! | `vertices` | input | float32 | `[1, V, 3]` | the mesh to label (the refined grid, `V` = `grid_n`²), camera frame, in units of the keyframe's depth scale |
//! | `camera` | input | float32 | `[1, 4]` | `[fx/W, fy/H, cx/W, cy/H]` |
//! | `vertex_logits` | output | float32 | `[1, V, 5]` | Sem Refine's class logits per vertex |
//! | `vertex_offsets` | output | float32 | `[1, V, 3]` | Sem Refine's vertex offsets, units of the depth scale |
//!
//! Metadata: `terrainmesh.contract`, `terrainmesh.model_id`, `terrainmesh.input_contract`
//! (= the refinement contract this build makes inputs for), `terrainmesh.input_size`
//! (`S`), `terrainmesh.output_stride` (`r`), `terrainmesh.classes` (the class names in
//! order, which must be this build's); `/2` adds `terrainmesh.grid_n`.

use crate::contract::{ModelHeader, bad, expect_shape};
use crate::{BackendConfig, RefineError, SessionPool, backend_err, read_output};
use ort::value::{Tensor, TensorRef};
use std::collections::BTreeMap;
use terrainmesh_geometry::classes;
use terrainmesh_geometry::refine_input::{CHANNELS, CONTRACT as INPUT_CONTRACT, RefineInput};
use terrainmesh_geometry::semantics::ClassLogits;

/// A 2D segmenter alone.
pub const SEGMENT_CONTRACT: &str = "terrainmesh-segment/1";
/// A 2D segmenter with the Sem Refine stage.
pub const SEM_REFINE_CONTRACT: &str = "terrainmesh-segment/2";
pub const INPUT_IMAGE: &str = "image";
pub const INPUT_VERTICES: &str = "vertices";
pub const INPUT_CAMERA: &str = "camera";
pub const OUTPUT_LOGITS: &str = "logits";
pub const OUTPUT_VERTEX_LOGITS: &str = "vertex_logits";
pub const OUTPUT_VERTEX_OFFSETS: &str = "vertex_offsets";

/// The committed segmenter, produced by `training/train_segmenter.py` (see
/// `services/refine/model/segment-manifest.json`).
pub static DEFAULT_SEGMENTER_ONNX: &[u8] = include_bytes!("../model/terrainmesh-segment.onnx");
/// The manifest beside it: command, data, class weights, validation IoU.
pub static DEFAULT_SEGMENTER_MANIFEST: &str = include_str!("../model/segment-manifest.json");

/// What a loaded segmenter promises.
#[derive(Debug, Clone, PartialEq)]
pub struct SegmentContract {
    pub model_id: String,
    /// Side of the square input.
    pub input_size: u32,
    /// Side of the square logit grid.
    pub output_side: usize,
    /// Grid vertices per side of the Sem Refine stage (contract `/2`); `None` for a 2D
    /// segmenter alone.
    pub sem_refine_grid_n: Option<usize>,
    pub metadata: BTreeMap<String, String>,
}

/// What one run gives.
#[derive(Debug, Clone, PartialEq)]
pub struct SegmentOutput {
    /// The 2D segmentation.
    pub logits: ClassLogits,
    /// Sem Refine's per-vertex results, from a contract `/2` model.
    pub sem_refine: Option<SemRefineOutput>,
}

/// Sem Refine's results for the mesh the model was given.
#[derive(Debug, Clone, PartialEq)]
pub struct SemRefineOutput {
    /// Class logits per vertex.
    pub vertex_logits: Vec<[f32; classes::COUNT]>,
    /// Vertex offsets, camera frame, in units of the keyframe's depth scale.
    pub offsets_scaled: Vec<[f32; 3]>,
}

/// Reads and checks a segmenter's contract.
pub fn read_segment_contract(model: &[u8]) -> Result<SegmentContract, RefineError> {
    let header = ModelHeader::read(model)?;
    let sem_refine = header.get("terrainmesh.contract")? == SEM_REFINE_CONTRACT;
    let model_id = header.expect_contract(if sem_refine {
        SEM_REFINE_CONTRACT
    } else {
        SEGMENT_CONTRACT
    })?;
    let input_contract = header.get("terrainmesh.input_contract")?;
    if input_contract != INPUT_CONTRACT {
        return Err(bad(format!(
            "segmenter {model_id} takes `{input_contract}` inputs, this build makes `{INPUT_CONTRACT}`"
        )));
    }
    let number = |k: &str| -> Result<u32, RefineError> {
        header.get(k)?.parse().map_err(|e| bad(format!("{k}: {e}")))
    };
    let (size, stride) = (
        number("terrainmesh.input_size")?,
        number("terrainmesh.output_stride")?,
    );
    if size == 0 || stride == 0 || size % stride != 0 {
        return Err(bad(format!(
            "input_size {size} / output_stride {stride} are not usable"
        )));
    }
    let names = classes::NAMES.join(",");
    if header.get("terrainmesh.classes")? != &names {
        return Err(bad(format!(
            "segmenter classes `{}`, this build's are `{names}`",
            header.get("terrainmesh.classes")?
        )));
    }
    let (s, o) = (size as i64, (size / stride) as i64);
    expect_shape(
        &header.inputs,
        "input",
        INPUT_IMAGE,
        &[1, CHANNELS as i64, s, s],
    )?;
    expect_shape(
        &header.outputs,
        "output",
        OUTPUT_LOGITS,
        &[1, classes::COUNT as i64, o, o],
    )?;
    let sem_refine_grid_n = if sem_refine {
        let grid_n = number("terrainmesh.grid_n")? as usize;
        if grid_n < 2 {
            return Err(bad(format!("grid_n {grid_n} is not usable")));
        }
        let v = (grid_n * grid_n) as i64;
        expect_shape(&header.inputs, "input", INPUT_VERTICES, &[1, v, 3])?;
        expect_shape(&header.inputs, "input", INPUT_CAMERA, &[1, 4])?;
        expect_shape(
            &header.outputs,
            "output",
            OUTPUT_VERTEX_LOGITS,
            &[1, v, classes::COUNT as i64],
        )?;
        expect_shape(&header.outputs, "output", OUTPUT_VERTEX_OFFSETS, &[1, v, 3])?;
        Some(grid_n)
    } else {
        None
    };
    let want_inputs = if sem_refine { 3 } else { 1 };
    if header.inputs.len() != want_inputs {
        return Err(bad(format!(
            "the segmenter takes {} inputs, the contract has {want_inputs}",
            header.inputs.len()
        )));
    }
    Ok(SegmentContract {
        model_id,
        input_size: size,
        output_side: o as usize,
        sem_refine_grid_n,
        metadata: header.metadata,
    })
}

impl crate::OnnxModel for Segmenter {
    const DEFAULT_ONNX: &'static [u8] = DEFAULT_SEGMENTER_ONNX;
    fn from_bytes(model: Vec<u8>, config: BackendConfig) -> Result<Self, RefineError> {
        Self::new(model, config)
    }
}

/// A loaded, validated segmenter with its pool of backend sessions.
#[derive(Debug)]
pub struct Segmenter {
    contract: SegmentContract,
    pool: SessionPool,
}

impl Segmenter {
    pub fn new(model: Vec<u8>, config: BackendConfig) -> Result<Self, RefineError> {
        let contract = read_segment_contract(&model)?;
        Ok(Self {
            contract,
            pool: SessionPool::new(model, config)?,
        })
    }

    pub fn contract(&self) -> &SegmentContract {
        &self.contract
    }

    pub fn model_id(&self) -> &str {
        &self.contract.model_id
    }

    /// Whether the model has the Sem Refine stage (contract `/2`).
    pub fn has_sem_refine(&self) -> bool {
        self.contract.sem_refine_grid_n.is_some()
    }

    /// One keyframe from its refinement input tensor; a Sem Refine model labels the
    /// tensor's own (initialized) mesh.
    pub fn run(&self, input: &RefineInput) -> Result<SegmentOutput, RefineError> {
        self.run_parts(
            input.size,
            &input.image,
            &input.vertices_scaled,
            input.camera,
        )
    }

    /// [`Segmenter::run`] on the parts, borrowed (they go to the backend as views, as
    /// the refiner's do): the tensor (`CHANNELS x size x size`), the mesh to label
    /// (`[V, 3]`, camera frame / the depth scale; ignored by a 2D segmenter alone) and
    /// `[fx/W, fy/H, cx/W, cy/H]`.
    pub fn run_parts(
        &self,
        size: u32,
        image: &[f32],
        vertices_scaled: &[f32],
        camera: [f32; 4],
    ) -> Result<SegmentOutput, RefineError> {
        let c = &self.contract;
        if size != c.input_size {
            return Err(RefineError::Contract(format!(
                "input is {size}x{size}, segmenter {} takes {1}x{1}",
                c.model_id, c.input_size
            )));
        }
        let s = size as usize;
        if image.len() != CHANNELS * s * s {
            return Err(RefineError::Contract(format!(
                "image tensor has {} values, expected {CHANNELS} x {s} x {s}",
                image.len()
            )));
        }
        let v = c.sem_refine_grid_n.map(|n| n * n);
        if let Some(v) = v
            && vertices_scaled.len() != v * 3
        {
            return Err(RefineError::Contract(format!(
                "mesh has {} vertices, Sem Refine of {} labels {v}",
                vertices_scaled.len() / 3,
                c.model_id
            )));
        }
        let tensor =
            TensorRef::from_array_view(([1usize, CHANNELS, s, s], image)).map_err(backend_err)?;
        let mesh_inputs = match v {
            Some(v) => Some((
                TensorRef::from_array_view(([1usize, v, 3], vertices_scaled))
                    .map_err(backend_err)?,
                Tensor::from_array(([1usize, 4], camera.to_vec())).map_err(backend_err)?,
            )),
            None => None,
        };
        let mut session = self.pool.take()?;
        let result = (|| {
            let outputs = match mesh_inputs {
                Some((vertices, camera)) => session.run(ort::inputs! {
                    INPUT_IMAGE => tensor,
                    INPUT_VERTICES => vertices,
                    INPUT_CAMERA => camera,
                }),
                None => session.run(ort::inputs! { INPUT_IMAGE => tensor }),
            }
            .map_err(backend_err)?;
            let read = |name: &str, want: usize| read_output(&outputs, name, want);
            let side = c.output_side;
            let logits = ClassLogits::new(side, read(OUTPUT_LOGITS, classes::COUNT * side * side)?)
                .map_err(|e| RefineError::Output(format!("`{OUTPUT_LOGITS}`: {e}")))?;
            let sem_refine = match v {
                Some(v) => Some(SemRefineOutput {
                    vertex_logits: read(OUTPUT_VERTEX_LOGITS, v * classes::COUNT)?
                        .chunks_exact(classes::COUNT)
                        .map(|l| std::array::from_fn(|k| l[k]))
                        .collect(),
                    offsets_scaled: read(OUTPUT_VERTEX_OFFSETS, v * 3)?
                        .chunks_exact(3)
                        .map(|o| [o[0], o[1], o[2]])
                        .collect(),
                }),
                None => None,
            };
            Ok(SegmentOutput { logits, sem_refine })
        })();
        self.pool.put_back(session);
        result
    }
}
