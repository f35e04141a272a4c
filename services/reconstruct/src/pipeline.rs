//! The per-keyframe reconstruction pipeline: an ordered list of stages over a frame
//! context: decode the image, build the mesh (closed-form initialization or SD-tri,
//! weighting keypoints by their sigmas when the keyframe has them), refine it with the
//! learned model (when one is loaded; the keypoint guard may keep the initialized mesh),
//! segment the image and give every vertex the class scores at its projection (when a
//! segmenter is loaded), sample vertex colours. The workers, `terrainmesh eval`,
//! `eval-frame` and `bench` all run this pipeline.

use std::sync::Arc;
use std::time::Instant;
use terrainmesh_geometry::guard::{GuardDecision, RefineGuard};
use terrainmesh_geometry::keyframe::{Keyframe, StageTiming};
use terrainmesh_geometry::raster::{rasterize_depth, sample_bilinear};
use terrainmesh_geometry::reconstruct::{Method, Reconstructor};
use terrainmesh_geometry::refine_input::{RefineInput, build_refine_input_in, vertices_scaled};
use terrainmesh_geometry::semantics::{ClassLogits, softmax};
use terrainmesh_geometry::{Image, TriMesh};
use terrainmesh_refine::{Refiner, Segmenter};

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
    /// The refinement model's id once the refine stage ran.
    pub model_id: String,
    /// The refinement guard's decision, when the refine stage ran with one.
    pub guard: Option<GuardDecision>,
    /// The networks' input tensor, made from the initialized mesh by the first stage that
    /// needs it (refine or segment) and kept for the other.
    pub network_input: Option<RefineInput>,
    /// The 2D segmentation, once the segment stage ran.
    pub class_logits: Option<ClassLogits>,
    /// The segmenter's id once the segment stage ran.
    pub segmenter_id: String,
    /// How the class scores were made, once the segment stage ran.
    pub semantics: Option<Semantics>,
}

impl FrameContext<'_> {
    /// The networks' input tensor from the current (initialized) mesh, made once.
    fn network_input(
        &mut self,
        stage: &'static str,
        size: u32,
        init_raster: Option<&terrainmesh_geometry::DepthImage>,
    ) -> Result<&RefineInput, StageError> {
        let err = |reason: String| StageError { stage, reason };
        if self.network_input.as_ref().is_some_and(|i| i.size != size) {
            return Err(err(format!(
                "the networks disagree on the input size ({} and {size})",
                self.network_input.as_ref().map_or(0, |i| i.size)
            )));
        }
        if self.network_input.is_none() {
            let kf = self.keyframe;
            let (Some(rgb), Some(mesh)) = (self.rgb.as_ref(), self.mesh.as_ref()) else {
                return Err(err(
                    "needs the decoded image and the initialized mesh".into()
                ));
            };
            let drawn;
            let raster = match init_raster {
                Some(r) => r,
                None => {
                    drawn = rasterize_depth(&kf.intrinsics, mesh);
                    &drawn
                }
            };
            let input = build_refine_input_in(
                &kf.intrinsics,
                rgb,
                mesh,
                raster,
                &kf.keypoints,
                kf.sigma_m.as_deref(),
                size,
            )
            .map_err(|e| err(e.to_string()))?;
            self.network_input = Some(input);
        }
        self.network_input
            .as_ref()
            .ok_or_else(|| err("no network input".into()))
    }
}

/// What the pipeline made of one keyframe.
#[derive(Debug)]
pub struct PipelineOutput {
    pub mesh: TriMesh,
    pub grid_n: u32,
    /// `init_N`, `init_tri_N`, `sdtri`, `refine_N`, or `init_N_fallback` /
    /// `init_tri_N_fallback` when the guard rejected the
    /// refinement and kept the initialized mesh.
    pub method: String,
    pub model_id: String,
    pub guard: Option<GuardDecision>,
    /// The 2D segmentation (when the pipeline has a segment stage); the mesh's
    /// `class_scores` are sampled from it.
    pub class_logits: Option<ClassLogits>,
    /// The segmenter's id (empty without one).
    pub segmenter_id: String,
    /// How the class scores were made (`None` without a segment stage).
    pub semantics: Option<Semantics>,
    pub timings: Vec<StageTiming>,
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
            .run_with_sigma(
                self.method,
                &kf.intrinsics,
                &kf.keypoints,
                kf.sigma_m.as_deref(),
            )
            .map_err(err)?;
        ctx.grid_n = self.method.grid_n().map_or(0, |n| n as u32);
        ctx.method = self.method.name();
        ctx.mesh = Some(mesh);
        Ok(())
    }
}

/// Moves the initialized grid's vertices by the learned model's offsets; with a guard,
/// keeps the initialized mesh when the refined one contradicts the keypoints, puts back
/// at init the vertices whose keypoints init already fits (anchoring) and moves vertices
/// dragged across the image to their neighbours' mean (despiking).
#[derive(Debug)]
pub struct Refine {
    pub refiner: Arc<Refiner>,
    pub guard: Option<RefineGuard>,
    /// The init stage's solver cache, for the guard's held-out init.
    pub reconstructor: Arc<Reconstructor>,
}

impl Stage for Refine {
    fn name(&self) -> &'static str {
        "refine"
    }
    fn run(&self, ctx: &mut FrameContext<'_>) -> Result<(), StageError> {
        let err = |reason: String| StageError {
            stage: "refine",
            reason,
        };
        let kf = ctx.keyframe;
        let n = self.refiner.contract().grid_n;
        if ctx.grid_n as usize != n {
            return Err(err(format!(
                "model {} refines {n}x{n} grids, the mesh is {}",
                self.refiner.model_id(),
                ctx.method
            )));
        }
        let Some(mesh) = ctx.mesh.as_ref() else {
            return Err(err("needs the initialized mesh".into()));
        };
        // Drawn once: the network's init-depth and disagreement channels and the guard.
        let init_raster = rasterize_depth(&kf.intrinsics, mesh);
        ctx.network_input(
            "refine",
            self.refiner.contract().input_size,
            Some(&init_raster),
        )?;
        let (Some(mesh), Some(input)) = (ctx.mesh.as_ref(), ctx.network_input.as_ref()) else {
            return Err(err(
                "needs the initialized mesh and the network input".into()
            ));
        };
        let refined = self
            .refiner
            .refine_prepared(mesh, input)
            .map_err(|e| err(e.to_string()))?;
        ctx.model_id = self.refiner.model_id().to_string();
        let Some(guard) = self.guard else {
            ctx.mesh = Some(refined);
            ctx.method = format!("refine_{}", n * n);
            return Ok(());
        };
        let (decision, shipped) = guard.apply(
            &self.reconstructor,
            &kf.intrinsics,
            mesh,
            &init_raster,
            &refined,
            &kf.keypoints,
            kf.sigma_m.as_deref(),
        );
        if decision.accepted {
            ctx.method = format!("refine_{}", n * n);
        } else {
            tracing::debug!(
                init_median_rel = decision.init.median_rel,
                refined_median_rel = decision.refined.median_rel,
                "refinement contradicts the keypoints: keeping the initialized mesh"
            );
            // The init stage's name (`init_N` or `init_tri_N`): that is the mesh shipped.
            ctx.method = format!("{}_fallback", ctx.method);
        }
        ctx.guard = Some(decision);
        ctx.mesh = Some(shipped);
        Ok(())
    }
}

/// How the segment stage gives the mesh its class scores.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Semantics {
    /// The 2D segmentation sampled at the vertices' projections: the paper's semantic
    /// initialization (Geo Init on an init mesh, Geo Refine on a refined one).
    Sampled,
    /// Sem Refine (a `terrainmesh-segment/2` model): the semantic graph-convolution stage
    /// gives every vertex its class logits and, on a mesh the refinement shipped (not on
    /// the guard's init fallback, which the stage was not trained on), moves the vertices
    /// by its offsets.
    #[default]
    SemRefine,
}

/// Segments the keyframe's image (from the networks' input tensor, made from the
/// initialized mesh) and labels whatever mesh the earlier stages shipped (see
/// [`Semantics`]).
#[derive(Debug)]
pub struct Segment {
    pub segmenter: Arc<Segmenter>,
    pub semantics: Semantics,
}

impl Stage for Segment {
    fn name(&self) -> &'static str {
        "segment"
    }
    fn run(&self, ctx: &mut FrameContext<'_>) -> Result<(), StageError> {
        let err = |reason: String| StageError {
            stage: "segment",
            reason,
        };
        ctx.network_input("segment", self.segmenter.contract().input_size, None)?;
        // The last user of the tensor (the backend borrows it).
        let input = ctx
            .network_input
            .take()
            .ok_or_else(|| err("no network input".into()))?;
        let k = ctx.keyframe.intrinsics;
        let mesh = ctx
            .mesh
            .as_mut()
            .ok_or_else(|| err("needs a mesh".into()))?;
        let sem_refine = self.semantics == Semantics::SemRefine;
        let vertices_scaled = match self.segmenter.contract().sem_refine_grid_n {
            Some(n) if mesh.vertices.len() == n * n => vertices_scaled(mesh, input.scale_m),
            Some(n) if sem_refine => {
                return Err(err(format!(
                    "Sem Refine of {} labels {n}x{n} grids, the mesh has {} vertices",
                    self.segmenter.model_id(),
                    mesh.vertices.len()
                )));
            }
            // Sampled scores from a Sem Refine model on another mesh (SD-tri): the stage's
            // outputs are not used, any vertices of the right count do.
            Some(n) => vec![0.0; n * n * 3],
            None if sem_refine => {
                return Err(err(format!(
                    "segmenter {} has no Sem Refine stage (contract terrainmesh-segment/1)",
                    self.segmenter.model_id()
                )));
            }
            None => Vec::new(),
        };
        let out = self
            .segmenter
            .run_parts(input.size, &input.image, &vertices_scaled, input.camera)
            .map_err(|e| err(e.to_string()))?;
        match (sem_refine, out.sem_refine) {
            (true, Some(sem)) => {
                if ctx.method.starts_with("refine_") {
                    let s = input.scale_m;
                    for (v, o) in mesh.vertices.iter_mut().zip(&sem.offsets_scaled) {
                        v.x += o[0] as f64 * s;
                        v.y += o[1] as f64 * s;
                        v.z += o[2] as f64 * s;
                    }
                }
                mesh.class_scores = Some(sem.vertex_logits.into_iter().map(softmax).collect());
                ctx.semantics = Some(Semantics::SemRefine);
            }
            (true, None) => return Err(err("the model returned no Sem Refine outputs".into())),
            (false, _) => {
                mesh.class_scores = Some(out.logits.vertex_scores(&k, mesh));
                ctx.semantics = Some(Semantics::Sampled);
            }
        }
        ctx.class_logits = Some(out.logits);
        ctx.segmenter_id = self.segmenter.model_id().to_string();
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
        Self::standard_with(method, Arc::new(Reconstructor::new()))
    }

    fn standard_with(method: Method, reconstructor: Arc<Reconstructor>) -> Self {
        Self {
            stages: vec![
                Box::new(DecodeImage),
                Box::new(Initialize {
                    method,
                    reconstructor,
                }),
                Box::new(SampleColors),
            ],
        }
    }

    /// Decode, initialize with the init `refiner` was trained on (its contract's
    /// [`init_method`](terrainmesh_refine::ModelContract::init_method)), refine (checked by
    /// `guard` when given), sample colours.
    pub fn refining(refiner: Arc<Refiner>, guard: Option<RefineGuard>) -> Self {
        let method = refiner.contract().init_method();
        let reconstructor = Arc::new(Reconstructor::new());
        let mut p = Self::standard_with(method, reconstructor.clone());
        p.stages.insert(
            2,
            Box::new(Refine {
                refiner,
                guard,
                reconstructor,
            }),
        );
        p
    }

    /// The same pipeline with a segment stage before the colours: its meshes carry class
    /// scores, made as `semantics` says (Sem Refine needs a model with the stage).
    pub fn with_segmentation(
        self,
        segmenter: Arc<Segmenter>,
        semantics: Semantics,
    ) -> Result<Self, StageError> {
        if semantics == Semantics::SemRefine && !segmenter.has_sem_refine() {
            return Err(StageError {
                stage: "segment",
                reason: format!(
                    "segmenter {} has no Sem Refine stage (contract terrainmesh-segment/1)",
                    segmenter.model_id()
                ),
            });
        }
        Ok(self.with_semantics(segmenter, semantics))
    }

    fn with_semantics(mut self, segmenter: Arc<Segmenter>, semantics: Semantics) -> Self {
        let at = self
            .stages
            .iter()
            .position(|s| s.name() == "colors")
            .unwrap_or(self.stages.len());
        self.stages.insert(
            at,
            Box::new(Segment {
                segmenter,
                semantics,
            }),
        );
        self
    }

    /// Runs every stage.
    pub fn run(&self, keyframe: &Keyframe) -> Result<PipelineOutput, StageError> {
        let mut ctx = FrameContext {
            keyframe,
            rgb: None,
            mesh: None,
            grid_n: 0,
            method: String::new(),
            model_id: String::new(),
            guard: None,
            network_input: None,
            class_logits: None,
            segmenter_id: String::new(),
            semantics: None,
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
        Ok(PipelineOutput {
            mesh,
            grid_n: ctx.grid_n,
            method: ctx.method,
            model_id: ctx.model_id,
            guard: ctx.guard,
            class_logits: ctx.class_logits,
            segmenter_id: ctx.segmenter_id,
            semantics: ctx.semantics,
            timings,
        })
    }
}
