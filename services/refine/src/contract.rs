//! The ONNX model contract `terrainmesh-refine/3`, checked when a model is loaded.
//!
//! The model file is read with a minimal protobuf view of ONNX's `ModelProto` (metadata
//! and graph input/output declarations only), so the check is the same whatever backend
//! later runs the graph.
//!
//! | name | kind | dtype | shape | meaning |
//! |---|---|---|---|---|
//! | `image` | input | float32 | `[1, 7, S, S]` | RGB/255, rendered init depth / `scale_m`, EDT/20 clamped to [0, 2], relative sigma of the nearest point x 50 clamped to [0, 2] or -1 when unknown, the nearest point's depth minus the init mesh's / `scale_m` x 10 clamped to [-3, 3] ([`terrainmesh_geometry::refine_input`]) |
//! | `vertices` | input | float32 | `[1, V, 3]` | initialized mesh, camera frame, in units of `scale_m` (`V = n * n`, grid of REFERENCE.md) |
//! | `camera` | input | float32 | `[1, 4]` | `[fx/W, fy/H, cx/W, cy/H]` |
//! | `offsets` | output | float32 | `[1, V, 3]` | refined minus initialized vertex, camera frame, in units of `scale_m` |
//! | `offsets_stage1` | output | float32 | `[1, V, 3]` | the same after the first stage |
//!
//! `scale_m` is the keyframe's median sparse depth
//! ([`terrainmesh_geometry::refine_input::depth_scale_m`]); the caller divides by it before
//! and multiplies the offsets by it after, so the network never sees metres.
//!
//! Metadata (`metadata_props`): `terrainmesh.contract` = [`CONTRACT`],
//! `terrainmesh.model_id`, `terrainmesh.grid_n` (`n`), `terrainmesh.input_size` (`S`),
//! optionally `terrainmesh.init` (the initialization the model was trained on and refines:
//! `paper`, the default when absent, or `triangulation`; [`ModelContract::init_method`]),
//! plus descriptive keys (`terrainmesh.normalization`, `terrainmesh.stages`,
//! `terrainmesh.backbone`, `terrainmesh.trained_on`).

use crate::RefineError;
use prost::Message;
use std::collections::BTreeMap;
use terrainmesh_geometry::reconstruct::Method;
use terrainmesh_geometry::refine_input::{CHANNELS, CONTRACT};

pub const INPUT_IMAGE: &str = "image";
pub const INPUT_VERTICES: &str = "vertices";
pub const INPUT_CAMERA: &str = "camera";
pub const OUTPUT_OFFSETS: &str = "offsets";
pub const OUTPUT_OFFSETS_STAGE1: &str = "offsets_stage1";
/// ONNX `TensorProto.DataType.FLOAT`.
const ONNX_FLOAT: i32 = 1;

#[derive(Clone, PartialEq, Message)]
struct ModelProto {
    #[prost(int64, tag = "1")]
    ir_version: i64,
    #[prost(message, optional, tag = "7")]
    graph: Option<GraphProto>,
    #[prost(message, repeated, tag = "14")]
    metadata_props: Vec<StringStringEntryProto>,
}

#[derive(Clone, PartialEq, Message)]
struct StringStringEntryProto {
    #[prost(string, tag = "1")]
    key: String,
    #[prost(string, tag = "2")]
    value: String,
}

#[derive(Clone, PartialEq, Message)]
struct GraphProto {
    #[prost(message, repeated, tag = "11")]
    input: Vec<ValueInfoProto>,
    #[prost(message, repeated, tag = "12")]
    output: Vec<ValueInfoProto>,
}

#[derive(Clone, PartialEq, Message)]
struct ValueInfoProto {
    #[prost(string, tag = "1")]
    name: String,
    #[prost(message, optional, tag = "2")]
    r#type: Option<TypeProto>,
}

#[derive(Clone, PartialEq, Message)]
struct TypeProto {
    #[prost(message, optional, tag = "1")]
    tensor_type: Option<TensorTypeProto>,
}

#[derive(Clone, PartialEq, Message)]
struct TensorTypeProto {
    #[prost(int32, tag = "1")]
    elem_type: i32,
    #[prost(message, optional, tag = "2")]
    shape: Option<TensorShapeProto>,
}

#[derive(Clone, PartialEq, Message)]
struct TensorShapeProto {
    #[prost(message, repeated, tag = "1")]
    dim: Vec<Dimension>,
}

#[derive(Clone, PartialEq, Message)]
struct Dimension {
    #[prost(int64, optional, tag = "1")]
    dim_value: Option<i64>,
    #[prost(string, optional, tag = "2")]
    dim_param: Option<String>,
}

/// What a loaded model promises.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelContract {
    pub model_id: String,
    /// Grid vertices per side.
    pub grid_n: usize,
    /// Side of the square network input.
    pub input_size: u32,
    /// The initialization whose meshes the model refines.
    pub init: ModelInit,
    /// Every `metadata_props` entry.
    pub metadata: BTreeMap<String, String>,
}

/// The initialization a model was trained on (metadata `terrainmesh.init`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelInit {
    /// The paper's closed form ([`Method::Init`]).
    Paper,
    /// The closed form with the SD-tri prior ([`Method::InitTri`]).
    Triangulation,
}

impl ModelInit {
    /// The init stage of this kind on an `n x n` grid.
    pub fn method(self, grid_n: usize) -> Method {
        match self {
            ModelInit::Paper => Method::Init { grid_n },
            ModelInit::Triangulation => Method::InitTri { grid_n },
        }
    }

    /// The metadata value.
    pub fn name(self) -> &'static str {
        match self {
            ModelInit::Paper => "paper",
            ModelInit::Triangulation => "triangulation",
        }
    }

    fn parse(value: &str) -> Result<Self, RefineError> {
        match value {
            "paper" => Ok(ModelInit::Paper),
            "triangulation" => Ok(ModelInit::Triangulation),
            other => Err(bad(format!(
                "terrainmesh.init `{other}`: expected `paper` or `triangulation`"
            ))),
        }
    }
}

impl ModelContract {
    /// The init stage whose meshes this model refines.
    pub fn init_method(&self) -> Method {
        self.init.method(self.grid_n)
    }

    pub fn vertex_count(&self) -> usize {
        self.grid_n * self.grid_n
    }
}

pub(crate) fn bad(msg: impl Into<String>) -> RefineError {
    RefineError::Contract(msg.into())
}

fn declared(
    values: &[ValueInfoProto],
    what: &str,
) -> Result<BTreeMap<String, Vec<i64>>, RefineError> {
    let mut out = BTreeMap::new();
    for v in values {
        let t = v
            .r#type
            .as_ref()
            .and_then(|t| t.tensor_type.as_ref())
            .ok_or_else(|| bad(format!("{what} `{}` is not a tensor", v.name)))?;
        if t.elem_type != ONNX_FLOAT {
            return Err(bad(format!(
                "{what} `{}` has ONNX element type {}, expected float32 (1)",
                v.name, t.elem_type
            )));
        }
        let dims = t
            .shape
            .as_ref()
            .map(|s| {
                s.dim
                    .iter()
                    .map(|d| d.dim_value.unwrap_or(-1))
                    .collect::<Vec<_>>()
            })
            .unwrap_or_default();
        out.insert(v.name.clone(), dims);
    }
    Ok(out)
}

/// What an ONNX file declares: its metadata and the shapes of its float32 inputs and
/// outputs (every input and output must be float32).
pub(crate) struct ModelHeader {
    pub(crate) metadata: BTreeMap<String, String>,
    pub(crate) inputs: BTreeMap<String, Vec<i64>>,
    pub(crate) outputs: BTreeMap<String, Vec<i64>>,
}

impl ModelHeader {
    pub(crate) fn read(model: &[u8]) -> Result<Self, RefineError> {
        let proto = ModelProto::decode(model)
            .map_err(|e| bad(format!("not an ONNX model (protobuf: {e})")))?;
        let metadata = proto
            .metadata_props
            .into_iter()
            .map(|e| (e.key, e.value))
            .collect();
        let graph = proto.graph.ok_or_else(|| bad("the model has no graph"))?;
        Ok(Self {
            metadata,
            inputs: declared(&graph.input, "input")?,
            outputs: declared(&graph.output, "output")?,
        })
    }

    pub(crate) fn get(&self, key: &str) -> Result<&String, RefineError> {
        self.metadata
            .get(key)
            .ok_or_else(|| bad(format!("metadata `{key}` is missing")))
    }

    /// Checks `terrainmesh.contract` and returns `terrainmesh.model_id`.
    pub(crate) fn expect_contract(&self, want: &str) -> Result<String, RefineError> {
        let contract = self.get("terrainmesh.contract")?;
        if contract != want {
            return Err(bad(format!(
                "model contract is `{contract}`, this build runs `{want}`"
            )));
        }
        Ok(self.get("terrainmesh.model_id")?.clone())
    }
}

pub(crate) fn expect_shape(
    found: &BTreeMap<String, Vec<i64>>,
    what: &str,
    name: &str,
    want: &[i64],
) -> Result<(), RefineError> {
    match found.get(name) {
        None => Err(bad(format!(
            "the model has no {what} `{name}` (it has {:?})",
            found.keys().collect::<Vec<_>>()
        ))),
        Some(dims) if dims.as_slice() != want => Err(bad(format!(
            "{what} `{name}` has shape {dims:?}, the contract needs {want:?}"
        ))),
        Some(_) => Ok(()),
    }
}

/// Reads and checks the contract of an ONNX model file's bytes.
pub fn read_contract(model: &[u8]) -> Result<ModelContract, RefineError> {
    let header = ModelHeader::read(model)?;
    let get = |k: &str| header.get(k);
    let model_id = header.expect_contract(CONTRACT)?;
    let grid_n: usize = get("terrainmesh.grid_n")?
        .parse()
        .map_err(|e| bad(format!("terrainmesh.grid_n: {e}")))?;
    let input_size: u32 = get("terrainmesh.input_size")?
        .parse()
        .map_err(|e| bad(format!("terrainmesh.input_size: {e}")))?;
    if grid_n < 2 || input_size == 0 {
        return Err(bad(format!(
            "grid_n {grid_n} / input_size {input_size} are not usable"
        )));
    }
    let (inputs, outputs) = (&header.inputs, &header.outputs);
    let (s, v) = (input_size as i64, (grid_n * grid_n) as i64);
    expect_shape(inputs, "input", INPUT_IMAGE, &[1, CHANNELS as i64, s, s])?;
    expect_shape(inputs, "input", INPUT_VERTICES, &[1, v, 3])?;
    expect_shape(inputs, "input", INPUT_CAMERA, &[1, 4])?;
    if inputs.len() != 3 {
        return Err(bad(format!(
            "the model takes {} inputs, the contract has 3",
            inputs.len()
        )));
    }
    expect_shape(outputs, "output", OUTPUT_OFFSETS, &[1, v, 3])?;
    expect_shape(outputs, "output", OUTPUT_OFFSETS_STAGE1, &[1, v, 3])?;
    let init = match header.metadata.get("terrainmesh.init") {
        Some(value) => ModelInit::parse(value)?,
        None => ModelInit::Paper,
    };
    Ok(ModelContract {
        model_id,
        grid_n,
        input_size,
        init,
        metadata: header.metadata,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    fn tensor(name: &str, dims: &[i64]) -> ValueInfoProto {
        ValueInfoProto {
            name: name.into(),
            r#type: Some(TypeProto {
                tensor_type: Some(TensorTypeProto {
                    elem_type: ONNX_FLOAT,
                    shape: Some(TensorShapeProto {
                        dim: dims
                            .iter()
                            .map(|d| Dimension {
                                dim_value: Some(*d),
                                dim_param: None,
                            })
                            .collect(),
                    }),
                }),
            }),
        }
    }

    /// A graph-less model header with the given metadata and declarations.
    pub(crate) fn fake_model(meta: &[(&str, &str)], vertices_dims: &[i64]) -> Vec<u8> {
        ModelProto {
            ir_version: 8,
            graph: Some(GraphProto {
                input: vec![
                    tensor(INPUT_IMAGE, &[1, CHANNELS as i64, 64, 64]),
                    tensor(INPUT_VERTICES, vertices_dims),
                    tensor(INPUT_CAMERA, &[1, 4]),
                ],
                output: vec![
                    tensor(OUTPUT_OFFSETS, &[1, 16, 3]),
                    tensor(OUTPUT_OFFSETS_STAGE1, &[1, 16, 3]),
                ],
            }),
            metadata_props: meta
                .iter()
                .map(|(k, v)| StringStringEntryProto {
                    key: (*k).into(),
                    value: (*v).into(),
                })
                .collect(),
        }
        .encode_to_vec()
    }

    const GOOD: [(&str, &str); 4] = [
        ("terrainmesh.contract", CONTRACT),
        ("terrainmesh.model_id", "test-model"),
        ("terrainmesh.grid_n", "4"),
        ("terrainmesh.input_size", "64"),
    ];

    #[test]
    fn accepts_a_conforming_header() {
        let c = read_contract(&fake_model(&GOOD, &[1, 16, 3])).expect("contract");
        assert_eq!(
            (c.grid_n, c.input_size, c.model_id.as_str()),
            (4, 64, "test-model")
        );
        assert_eq!(c.init_method(), Method::Init { grid_n: 4 });
    }

    #[test]
    fn reads_the_initialization_a_model_refines() {
        let with = |value: &str| {
            let mut meta = GOOD.to_vec();
            meta.push(("terrainmesh.init", value));
            read_contract(&fake_model(&meta, &[1, 16, 3]))
        };
        let tri = with("triangulation").expect("contract");
        assert_eq!(tri.init, ModelInit::Triangulation);
        assert_eq!(tri.init_method(), Method::InitTri { grid_n: 4 });
        assert_eq!(
            with("paper").expect("contract").init_method(),
            Method::Init { grid_n: 4 }
        );
        let err = with("lidar")
            .expect_err("an unknown init must fail")
            .to_string();
        assert!(err.contains("terrainmesh.init `lidar`"), "{err}");
    }

    #[test]
    fn names_what_does_not_match() {
        let err = |m: Vec<u8>| read_contract(&m).expect_err("must fail").to_string();
        assert!(err(b"not a model at all".to_vec()).contains("not an ONNX model"));
        let mut meta = GOOD.to_vec();
        meta[0].1 = "terrainmesh-refine/0";
        assert!(err(fake_model(&meta, &[1, 16, 3])).contains("terrainmesh-refine/0"));
        assert!(err(fake_model(&GOOD[..3], &[1, 16, 3])).contains("terrainmesh.input_size"));
        let mut meta = GOOD.to_vec();
        meta[2].1 = "5";
        assert!(err(fake_model(&meta, &[1, 16, 3])).contains("`vertices` has shape [1, 16, 3]"));
        assert!(err(fake_model(&GOOD, &[1, 16, 2])).contains("[1, 16, 3]"));
    }
}
