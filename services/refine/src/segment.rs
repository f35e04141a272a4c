//! The 2D segmenter (TerrainMesh paper, section V-C: class scores initialized from a 2D
//! segmentation sampled at the vertices): an ONNX model over the refinement network's own
//! input tensor, run with the same backends and session pooling as the [`crate::Refiner`].
//!
//! Contract `terrainmesh-segment/1`:
//!
//! | name | kind | dtype | shape | meaning |
//! |---|---|---|---|---|
//! | `image` | input | float32 | `[1, 7, S, S]` | the refinement input tensor (contract named by `terrainmesh.input_contract`, [`terrainmesh_geometry::refine_input`]) |
//! | `logits` | output | float32 | `[1, 5, S/r, S/r]` | class logits (unknown, ground, vegetation, building, road) on a grid over the whole image, `r` = `terrainmesh.output_stride` |
//!
//! Metadata: `terrainmesh.contract`, `terrainmesh.model_id`, `terrainmesh.input_contract`
//! (= the refinement contract this build makes inputs for), `terrainmesh.input_size`
//! (`S`), `terrainmesh.output_stride` (`r`), `terrainmesh.classes` (the class names in
//! order, which must be this build's).

use crate::contract::{ModelHeader, bad, expect_shape};
use crate::{BackendConfig, RefineError, SessionPool, backend_err, read_model_file};
use ort::value::Tensor;
use std::collections::BTreeMap;
use std::path::Path;
use terrainmesh_geometry::classes;
use terrainmesh_geometry::refine_input::{CHANNELS, CONTRACT as INPUT_CONTRACT, RefineInput};
use terrainmesh_geometry::semantics::ClassLogits;

pub const SEGMENT_CONTRACT: &str = "terrainmesh-segment/1";
pub const INPUT_IMAGE: &str = "image";
pub const OUTPUT_LOGITS: &str = "logits";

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
    pub metadata: BTreeMap<String, String>,
}

/// Reads and checks a segmenter's contract.
pub fn read_segment_contract(model: &[u8]) -> Result<SegmentContract, RefineError> {
    let header = ModelHeader::read(model)?;
    let model_id = header.expect_contract(SEGMENT_CONTRACT)?;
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
    if header.inputs.len() != 1 {
        return Err(bad(format!(
            "the segmenter takes {} inputs, the contract has 1",
            header.inputs.len()
        )));
    }
    expect_shape(
        &header.outputs,
        "output",
        OUTPUT_LOGITS,
        &[1, classes::COUNT as i64, o, o],
    )?;
    Ok(SegmentContract {
        model_id,
        input_size: size,
        output_side: o as usize,
        metadata: header.metadata,
    })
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

    /// The committed segmenter on the given backend.
    pub fn default_model(config: BackendConfig) -> Result<Self, RefineError> {
        Self::new(DEFAULT_SEGMENTER_ONNX.to_vec(), config)
    }

    /// A model file.
    pub fn from_file(path: &Path, config: BackendConfig) -> Result<Self, RefineError> {
        Self::new(read_model_file(path)?, config)
    }

    pub fn contract(&self) -> &SegmentContract {
        &self.contract
    }

    pub fn model_id(&self) -> &str {
        &self.contract.model_id
    }

    /// Class logits of one keyframe from its refinement input tensor.
    pub fn run(&self, input: &RefineInput) -> Result<ClassLogits, RefineError> {
        self.run_image(input.size, input.image.clone())
    }

    /// [`Segmenter::run`] on the tensor itself (`CHANNELS x size x size`, consumed).
    pub fn run_image(&self, size: u32, image: Vec<f32>) -> Result<ClassLogits, RefineError> {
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
        let tensor = Tensor::from_array(([1usize, CHANNELS, s, s], image)).map_err(backend_err)?;
        let mut session = self.pool.take()?;
        let result = (|| {
            let outputs = session
                .run(ort::inputs! { INPUT_IMAGE => tensor })
                .map_err(backend_err)?;
            let value = outputs
                .get(OUTPUT_LOGITS)
                .ok_or_else(|| RefineError::Output(format!("no output `{OUTPUT_LOGITS}`")))?;
            let (_, data) = value.try_extract_tensor::<f32>().map_err(backend_err)?;
            ClassLogits::new(c.output_side, data.to_vec())
                .map_err(|e| RefineError::Output(format!("`{OUTPUT_LOGITS}`: {e}")))
        })();
        self.pool.put_back(session);
        result
    }
}
