//! The per-keyframe reconstruction pipeline: an ordered list of stages over a frame
//! context. Today: decode the image, build the mesh (closed-form initialization or
//! SD-tri), sample vertex colours. The learned refinement will be one more stage.

use std::sync::Arc;
use std::time::Instant;
use terrainmesh_geometry::keyframe::{Keyframe, StageTiming};
use terrainmesh_geometry::raster::sample_bilinear;
use terrainmesh_geometry::reconstruct::{Method, Reconstructor};
use terrainmesh_geometry::{Image, TriMesh};

/// Errors of a stage, with the stage's name.
#[derive(Debug, thiserror::Error)]
#[error("stage `{stage}`: {reason}")]
pub struct StageError {
    pub stage: &'static str,
    pub reason: String,
}

/// What the stages read and fill in.
#[derive(Debug)]
pub struct FrameContext<'a> {
    pub keyframe: &'a Keyframe,
    pub rgb: Option<Image<u8>>,
    /// The camera-frame mesh once a stage made it.
    pub mesh: Option<TriMesh>,
    pub grid_n: u32,
    pub method: String,
}

/// One pipeline stage.
pub trait Stage: Send + Sync + std::fmt::Debug {
    fn name(&self) -> &'static str;
    fn run(&self, ctx: &mut FrameContext<'_>) -> Result<(), StageError>;
}

/// Decodes the keyframe image to RGB.
#[derive(Debug)]
pub struct DecodeImage;

impl Stage for DecodeImage {
    fn name(&self) -> &'static str {
        "decode"
    }
    fn run(&self, ctx: &mut FrameContext<'_>) -> Result<(), StageError> {
        let rgb = terrainmesh_proto::codec::decode_image(&ctx.keyframe.image).map_err(|e| {
            StageError {
                stage: "decode",
                reason: e.to_string(),
            }
        })?;
        ctx.rgb = Some(rgb);
        Ok(())
    }
}

/// Builds the mesh from the sparse keypoints.
#[derive(Debug)]
pub struct Initialize {
    pub method: Method,
    /// Shared solver cache (one symbolic factorization per grid size and camera).
    pub reconstructor: Arc<Reconstructor>,
}

impl Stage for Initialize {
    fn name(&self) -> &'static str {
        "init"
    }
    fn run(&self, ctx: &mut FrameContext<'_>) -> Result<(), StageError> {
        let kf = ctx.keyframe;
        let err = |e: terrainmesh_geometry::GeometryError| StageError {
            stage: "init",
            reason: e.to_string(),
        };
        let mesh = self
            .reconstructor
            .run(self.method, &kf.intrinsics, &kf.keypoints)
            .map_err(err)?;
        ctx.grid_n = match self.method {
            Method::SdTri => 0,
            Method::Init { grid_n } => grid_n as u32,
        };
        ctx.method = self.method.name();
        ctx.mesh = Some(mesh);
        Ok(())
    }
}

/// Colours each vertex with the image at its projection (bilinear, edge-clamped).
#[derive(Debug)]
pub struct SampleColors;

impl Stage for SampleColors {
    fn name(&self) -> &'static str {
        "colors"
    }
    fn run(&self, ctx: &mut FrameContext<'_>) -> Result<(), StageError> {
        let k = ctx.keyframe.intrinsics;
        let (Some(rgb), Some(mesh)) = (ctx.rgb.as_ref(), ctx.mesh.as_mut()) else {
            return Err(StageError {
                stage: "colors",
                reason: "needs the decoded image and a mesh".into(),
            });
        };
        let colors = mesh
            .vertices
            .iter()
            .map(|v| match k.project(v) {
                Some((u, vv)) => sample_bilinear(
                    rgb,
                    (u / k.width as f64) as f32,
                    (vv / k.height as f64) as f32,
                ),
                None => [0, 0, 0],
            })
            .collect();
        mesh.colors = Some(colors);
        Ok(())
    }
}

/// The ordered stages.
#[derive(Debug)]
pub struct Pipeline {
    pub stages: Vec<Box<dyn Stage>>,
}

impl Pipeline {
    /// Decode, initialize with `method`, sample colours.
    pub fn standard(method: Method) -> Self {
        Self {
            stages: vec![
                Box::new(DecodeImage),
                Box::new(Initialize {
                    method,
                    reconstructor: Arc::new(Reconstructor::new()),
                }),
                Box::new(SampleColors),
            ],
        }
    }

    /// Runs every stage; returns the mesh, grid size, method name and stage timings.
    pub fn run(
        &self,
        keyframe: &Keyframe,
    ) -> Result<(TriMesh, u32, String, Vec<StageTiming>), StageError> {
        let mut ctx = FrameContext {
            keyframe,
            rgb: None,
            mesh: None,
            grid_n: 0,
            method: String::new(),
        };
        let mut timings = Vec::with_capacity(self.stages.len());
        for stage in &self.stages {
            let t = Instant::now();
            let _span = tracing::debug_span!("stage", name = stage.name()).entered();
            stage.run(&mut ctx)?;
            timings.push(StageTiming {
                stage: stage.name().into(),
                duration_ms: t.elapsed().as_secs_f64() * 1e3,
            });
        }
        let mesh = ctx.mesh.ok_or_else(|| StageError {
            stage: "pipeline",
            reason: "no stage produced a mesh".into(),
        })?;
        Ok((mesh, ctx.grid_n, ctx.method, timings))
    }
}
