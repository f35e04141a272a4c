//! Conversions between wire messages and domain types. Decoding validates everything a
//! service relies on and reports the first problem as a [`WireError`] with the protocol's
//! [`ErrorCode`] and a reason that names the field.

use crate::keys::valid_id;
use crate::pb::{self, ErrorCode};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use prost::Message;
use terrainmesh_geometry::camera::QUATERNION_NORM_TOLERANCE;
use terrainmesh_geometry::geodesy::GeodeticOrigin;
use terrainmesh_geometry::keyframe::{ImageData, Keyframe, KeyframeId, LocalMesh, StageTiming};
use terrainmesh_geometry::{Image, Intrinsics, Pose, SparsePoint, TriMesh, classes};

/// A message that cannot be accepted: the protocol error code and a readable reason.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{}: {reason}", code.as_str_name())]
pub struct WireError {
    pub code: ErrorCode,
    pub reason: String,
}

impl WireError {
    pub fn new(code: ErrorCode, reason: impl Into<String>) -> Self {
        Self {
            code,
            reason: reason.into(),
        }
    }

    /// A short label for metrics (`malformed`, `bad_depth`, ...).
    pub fn label(&self) -> &'static str {
        code_label(self.code)
    }
}

/// A short snake_case label of an error code.
pub fn code_label(code: ErrorCode) -> &'static str {
    match code {
        ErrorCode::Unspecified => "unspecified",
        ErrorCode::Malformed => "malformed",
        ErrorCode::MissingField => "missing_field",
        ErrorCode::BadId => "bad_id",
        ErrorCode::BadIntrinsics => "bad_intrinsics",
        ErrorCode::NonUnitQuaternion => "non_unit_quaternion",
        ErrorCode::BadImage => "bad_image",
        ErrorCode::WrongImageSize => "wrong_image_size",
        ErrorCode::NoKeypoints => "no_keypoints",
        ErrorCode::BadDepth => "bad_depth",
        ErrorCode::KeypointOutsideImage => "keypoint_outside_image",
        ErrorCode::KeypointArraysMismatch => "keypoint_arrays_mismatch",
        ErrorCode::Duplicate => "duplicate",
        ErrorCode::Overloaded => "overloaded",
        ErrorCode::ReconstructionFailed => "reconstruction_failed",
        ErrorCode::Internal => "internal",
        ErrorCode::BadGeodeticOrigin => "bad_geodetic_origin",
        ErrorCode::TooLarge => "too_large",
        ErrorCode::RateLimited => "rate_limited",
        ErrorCode::MapDeleted => "map_deleted",
        ErrorCode::MapFinished => "map_finished",
    }
}

fn missing(field: &str) -> WireError {
    WireError::new(ErrorCode::MissingField, format!("`{field}` is required"))
}

fn malformed(what: &str, e: prost::DecodeError) -> WireError {
    WireError::new(
        ErrorCode::Malformed,
        format!("not a valid {what} message: {e}"),
    )
}

// ---------- intrinsics and pose ----------

pub fn intrinsics_to_wire(k: &Intrinsics) -> pb::Intrinsics {
    pb::Intrinsics {
        fx: k.fx,
        fy: k.fy,
        cx: k.cx,
        cy: k.cy,
        width: k.width,
        height: k.height,
    }
}

pub fn intrinsics_from_wire(
    k: Option<&pb::Intrinsics>,
    field: &str,
) -> Result<Intrinsics, WireError> {
    let k = k.ok_or_else(|| missing(field))?;
    let out = Intrinsics {
        fx: k.fx,
        fy: k.fy,
        cx: k.cx,
        cy: k.cy,
        width: k.width,
        height: k.height,
    };
    out.validate()
        .map_err(|e| WireError::new(ErrorCode::BadIntrinsics, format!("`{field}`: {e}")))?;
    if !(out.cx.abs() < 1e6 && out.cy.abs() < 1e6) {
        return Err(WireError::new(
            ErrorCode::BadIntrinsics,
            format!("`{field}`: principal point is implausible"),
        ));
    }
    Ok(out)
}

pub fn pose_to_wire(p: &Pose) -> pb::Pose {
    let [qx, qy, qz, qw] = p.quaternion_xyzw();
    pb::Pose {
        tx_m: p.translation_m.x,
        ty_m: p.translation_m.y,
        tz_m: p.translation_m.z,
        qx,
        qy,
        qz,
        qw,
    }
}

pub fn pose_from_wire(p: Option<&pb::Pose>, field: &str) -> Result<Pose, WireError> {
    let p = p.ok_or_else(|| missing(field))?;
    let t = [p.tx_m, p.ty_m, p.tz_m];
    if t.iter().any(|v| !v.is_finite()) {
        return Err(WireError::new(
            ErrorCode::NonUnitQuaternion,
            format!("`{field}`: translation is not finite ({:?})", t),
        ));
    }
    let (x, y, z, w) = (p.qx, p.qy, p.qz, p.qw);
    let norm = (x * x + y * y + z * z + w * w).sqrt();
    if !norm.is_finite() || (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
        return Err(WireError::new(
            ErrorCode::NonUnitQuaternion,
            format!(
                "`{field}`: quaternion (x {x}, y {y}, z {z}, w {w}) has norm {norm}, expected 1 within {QUATERNION_NORM_TOLERANCE}"
            ),
        ));
    }
    Ok(Pose {
        translation_m: Vector3::from(t),
        rotation: UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)),
    })
}

// ---------- images ----------

/// The pixel size of an image without decoding its pixels.
pub fn image_dimensions(img: &ImageData) -> Result<(u32, u32), WireError> {
    match img {
        ImageData::Rgb8(i) => Ok((i.width, i.height)),
        ImageData::Png(b) | ImageData::Jpeg(b) => image::ImageReader::new(std::io::Cursor::new(b))
            .with_guessed_format()
            .map_err(|e| WireError::new(ErrorCode::BadImage, format!("`image`: {e}")))?
            .into_dimensions()
            .map_err(|e| {
                WireError::new(
                    ErrorCode::BadImage,
                    format!("`image`: cannot read the header: {e}"),
                )
            }),
    }
}

/// Decodes an image to 8-bit RGB.
pub fn decode_image(img: &ImageData) -> Result<Image<u8>, WireError> {
    match img {
        ImageData::Rgb8(i) => Ok(i.clone()),
        ImageData::Png(b) | ImageData::Jpeg(b) => {
            // `into_rgb8` hands an RGB8 decode over as it is; `to_rgb8` would convert it
            // pixel by pixel into a copy (1.1 of the 2.9 ms of a 512x512 PNG)
            let rgb = image::load_from_memory(b)
                .map_err(|e| WireError::new(ErrorCode::BadImage, format!("`image`: {e}")))?
                .into_rgb8();
            let (w, h) = rgb.dimensions();
            Image::from_vec(w, h, 3, rgb.into_raw())
                .map_err(|e| WireError::new(ErrorCode::BadImage, e.to_string()))
        }
    }
}

/// Encodes an RGB image as PNG bytes.
pub fn encode_png(img: &Image<u8>) -> Result<Vec<u8>, WireError> {
    let mut out = Vec::new();
    image::write_buffer_with_format(
        &mut std::io::Cursor::new(&mut out),
        &img.data,
        img.width,
        img.height,
        image::ExtendedColorType::Rgb8,
        image::ImageFormat::Png,
    )
    .map_err(|e| WireError::new(ErrorCode::BadImage, e.to_string()))?;
    Ok(out)
}

fn image_to_wire(img: &ImageData) -> pb::Image {
    pb::Image {
        data: Some(match img {
            ImageData::Png(b) => pb::image::Data::Png(b.clone()),
            ImageData::Jpeg(b) => pb::image::Data::Jpeg(b.clone()),
            ImageData::Rgb8(i) => pb::image::Data::Raw(pb::RawRgb8 {
                width: i.width,
                height: i.height,
                rgb: i.data.clone(),
            }),
        }),
    }
}

fn image_from_wire(img: Option<pb::Image>) -> Result<ImageData, WireError> {
    match img.and_then(|i| i.data) {
        None => Err(missing("image")),
        Some(pb::image::Data::Png(b)) => Ok(ImageData::Png(b)),
        Some(pb::image::Data::Jpeg(b)) => Ok(ImageData::Jpeg(b)),
        Some(pb::image::Data::Raw(r)) => {
            let expected = r.width as usize * r.height as usize * 3;
            if r.rgb.len() != expected {
                return Err(WireError::new(
                    ErrorCode::WrongImageSize,
                    format!(
                        "`image.raw.rgb` has {} bytes, {}x{} RGB needs {expected}",
                        r.rgb.len(),
                        r.width,
                        r.height
                    ),
                ));
            }
            Image::from_vec(r.width, r.height, 3, r.rgb)
                .map(ImageData::Rgb8)
                .map_err(|e| WireError::new(ErrorCode::WrongImageSize, e.to_string()))
        }
    }
}

// ---------- keyframes ----------

fn origin_to_wire(o: &GeodeticOrigin) -> pb::GeodeticOrigin {
    pb::GeodeticOrigin {
        latitude_deg: o.latitude_deg,
        longitude_deg: o.longitude_deg,
        height_m: o.height_m,
    }
}

/// A wire origin checked for range (`ERROR_CODE_BAD_GEODETIC_ORIGIN` naming the field).
pub fn origin_from_wire(
    o: Option<&pb::GeodeticOrigin>,
) -> Result<Option<GeodeticOrigin>, WireError> {
    o.map(|o| {
        GeodeticOrigin::new(o.latitude_deg, o.longitude_deg, o.height_m)
            .map_err(|e| WireError::new(ErrorCode::BadGeodeticOrigin, format!("`{e}`")))
    })
    .transpose()
}

pub fn keyframe_to_wire(kf: &Keyframe) -> pb::Keyframe {
    pb::Keyframe {
        map_id: kf.id.map_id.clone(),
        drone_id: kf.id.drone_id.clone(),
        drone_seq: kf.id.drone_seq,
        capture_time_ns: kf.capture_time_ns,
        intrinsics: Some(intrinsics_to_wire(&kf.intrinsics)),
        world_from_camera: Some(pose_to_wire(&kf.world_from_camera)),
        image: Some(image_to_wire(&kf.image)),
        keypoints: Some(pb::Keypoints {
            u_px: kf.keypoints.iter().map(|p| p.u as f32).collect(),
            v_px: kf.keypoints.iter().map(|p| p.v as f32).collect(),
            depth_m: kf.keypoints.iter().map(|p| p.depth_m as f32).collect(),
            sigma_m: kf
                .sigma_m
                .as_ref()
                .map(|s| s.iter().map(|x| *x as f32).collect())
                .unwrap_or_default(),
        }),
        drone_session: kf.drone_session.clone(),
        geodetic_origin: kf.geodetic_origin.as_ref().map(origin_to_wire),
    }
}

pub fn encode_keyframe(kf: &Keyframe) -> Vec<u8> {
    keyframe_to_wire(kf).encode_to_vec()
}

/// What a keyframe may hold (`ERROR_CODE_TOO_LARGE` above it). Ingest checks the payload
/// size before decoding anything, the image's pixel count from the intrinsics and the
/// image header before decoding pixels, and the keypoint count before reading them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KeyframeLimits {
    pub max_payload_bytes: usize,
    pub max_pixels: u64,
    pub max_keypoints: usize,
}

impl Default for KeyframeLimits {
    fn default() -> Self {
        Self {
            // A 36-megapixel PNG of natural content is about 50-70 MB; drones send JPEG or
            // downscaled keyframes (the refinement sees 256 x 256).
            max_payload_bytes: 32 << 20,
            max_pixels: 36_000_000,
            max_keypoints: 20_000,
        }
    }
}

impl KeyframeLimits {
    /// `ERROR_CODE_TOO_LARGE` for a payload above the limit (before decoding).
    pub fn check_payload(&self, bytes: usize) -> Result<(), WireError> {
        if bytes > self.max_payload_bytes {
            return Err(WireError::new(
                ErrorCode::TooLarge,
                format!(
                    "the keyframe is {bytes} bytes; at most {} are accepted",
                    self.max_payload_bytes
                ),
            ));
        }
        Ok(())
    }

    fn check_pixels(&self, what: &str, w: u32, h: u32) -> Result<(), WireError> {
        let pixels = w as u64 * h as u64;
        if pixels > self.max_pixels {
            return Err(WireError::new(
                ErrorCode::TooLarge,
                format!(
                    "{what} {w}x{h} is {pixels} pixels; at most {} are accepted",
                    self.max_pixels
                ),
            ));
        }
        Ok(())
    }
}

/// Decodes every pixel of the image (within `max_pixels`, also as the decoder's allocation
/// limit), so that a truncated or corrupted PNG/JPEG is `ERROR_CODE_BAD_IMAGE` here rather
/// than a failure later. Raw RGB needs nothing (its size was checked).
pub fn verify_image(img: &ImageData, limits: &KeyframeLimits) -> Result<(), WireError> {
    let bytes = match img {
        ImageData::Rgb8(_) => return Ok(()),
        ImageData::Png(b) | ImageData::Jpeg(b) => b,
    };
    let mut reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| WireError::new(ErrorCode::BadImage, format!("`image`: {e}")))?;
    let mut decoder_limits = image::Limits::default();
    decoder_limits.max_alloc = Some(limits.max_pixels.saturating_mul(4).saturating_add(1 << 20));
    reader.limits(decoder_limits);
    reader.decode().map_err(|e| {
        WireError::new(ErrorCode::BadImage, format!("`image` does not decode: {e}"))
    })?;
    Ok(())
}

/// Validates a wire keyframe into the domain type (every check of DEVELOPERS.md, bad input).
pub fn keyframe_from_wire(m: pb::Keyframe) -> Result<Keyframe, WireError> {
    keyframe_from_wire_within(m, &KeyframeLimits::default())
}

/// [`keyframe_from_wire`] with these limits.
pub fn keyframe_from_wire_within(
    m: pb::Keyframe,
    limits: &KeyframeLimits,
) -> Result<Keyframe, WireError> {
    for (name, v) in [("map_id", &m.map_id), ("drone_id", &m.drone_id)] {
        if !valid_id(v) {
            return Err(WireError::new(
                ErrorCode::BadId,
                format!("`{name}` {v:?} must match [A-Za-z0-9_-]{{1,64}}"),
            ));
        }
    }
    if !(m.drone_session.is_empty() || valid_id(&m.drone_session)) {
        return Err(WireError::new(
            ErrorCode::BadId,
            format!(
                "`drone_session` {:?} must be empty or match [A-Za-z0-9_-]{{1,64}}",
                m.drone_session
            ),
        ));
    }
    let intrinsics = intrinsics_from_wire(m.intrinsics.as_ref(), "intrinsics")?;
    limits.check_pixels("`intrinsics`", intrinsics.width, intrinsics.height)?;
    let world_from_camera = pose_from_wire(m.world_from_camera.as_ref(), "world_from_camera")?;
    let geodetic_origin = origin_from_wire(m.geodetic_origin.as_ref())?;
    let image = image_from_wire(m.image)?;
    let (w, h) = image_dimensions(&image)?;
    limits.check_pixels("`image`", w, h)?;
    if (w, h) != (intrinsics.width, intrinsics.height) {
        return Err(WireError::new(
            ErrorCode::WrongImageSize,
            format!(
                "`image` is {w}x{h} but `intrinsics` say {}x{}",
                intrinsics.width, intrinsics.height
            ),
        ));
    }
    let kp = m.keypoints.ok_or_else(|| missing("keypoints"))?;
    let n = kp.depth_m.len();
    if n > limits.max_keypoints {
        return Err(WireError::new(
            ErrorCode::TooLarge,
            format!(
                "{n} keypoints; at most {} are accepted",
                limits.max_keypoints
            ),
        ));
    }
    if kp.u_px.len() != n || kp.v_px.len() != n || !(kp.sigma_m.is_empty() || kp.sigma_m.len() == n)
    {
        return Err(WireError::new(
            ErrorCode::KeypointArraysMismatch,
            format!(
                "`keypoints` arrays differ: u_px {}, v_px {}, depth_m {}, sigma_m {} (empty or equal)",
                kp.u_px.len(),
                kp.v_px.len(),
                n,
                kp.sigma_m.len()
            ),
        ));
    }
    if n == 0 {
        return Err(WireError::new(
            ErrorCode::NoKeypoints,
            "`keypoints` is empty: at least one is needed",
        ));
    }
    let mut keypoints = Vec::with_capacity(n);
    for i in 0..n {
        let (u, v, d) = (kp.u_px[i] as f64, kp.v_px[i] as f64, kp.depth_m[i] as f64);
        if !(d.is_finite() && d > 0.0) {
            return Err(WireError::new(
                ErrorCode::BadDepth,
                format!("`keypoints.depth_m[{i}]` = {d}: must be finite and > 0"),
            ));
        }
        if !(u.is_finite() && v.is_finite() && intrinsics.contains(u, v)) {
            return Err(WireError::new(
                ErrorCode::KeypointOutsideImage,
                format!(
                    "`keypoints[{i}]` at ({u}, {v}) is outside the {}x{} image",
                    intrinsics.width, intrinsics.height
                ),
            ));
        }
        keypoints.push(SparsePoint { u, v, depth_m: d });
    }
    let sigma_m = if kp.sigma_m.is_empty() {
        None
    } else {
        if let Some((i, s)) = kp
            .sigma_m
            .iter()
            .enumerate()
            .find(|(_, s)| !(s.is_finite() && **s >= 0.0))
        {
            return Err(WireError::new(
                ErrorCode::BadDepth,
                format!("`keypoints.sigma_m[{i}]` = {s}: must be finite and >= 0"),
            ));
        }
        Some(kp.sigma_m.iter().map(|s| *s as f64).collect())
    };
    Ok(Keyframe {
        id: KeyframeId {
            map_id: m.map_id,
            drone_id: m.drone_id,
            drone_seq: m.drone_seq,
        },
        capture_time_ns: m.capture_time_ns,
        intrinsics,
        world_from_camera,
        image,
        keypoints,
        sigma_m,
        drone_session: m.drone_session,
        geodetic_origin,
    })
}

/// Decodes and validates keyframe bytes.
pub fn decode_keyframe(bytes: &[u8]) -> Result<Keyframe, WireError> {
    decode_keyframe_within(bytes, &KeyframeLimits::default())
}

/// Decodes and validates a keyframe within `limits`: the payload size is checked before
/// decoding; pixels and keypoints as in [`keyframe_from_wire_within`]. The image's pixels
/// are not decoded here ([`verify_image`] does).
pub fn decode_keyframe_within(
    bytes: &[u8],
    limits: &KeyframeLimits,
) -> Result<Keyframe, WireError> {
    limits.check_payload(bytes.len())?;
    keyframe_from_wire_within(
        pb::Keyframe::decode(bytes).map_err(|e| malformed("Keyframe", e))?,
        limits,
    )
}

// ---------- replies and requests ----------

/// The reply to a drone.
pub fn encode_keyframe_reply(id: &KeyframeId, result: &Result<u64, WireError>) -> Vec<u8> {
    let (accepted, code, reason, map_seq) = match result {
        Ok(seq) => (true, ErrorCode::Unspecified, String::new(), *seq),
        Err(e) => (false, e.code, e.reason.clone(), 0),
    };
    pb::KeyframeReply {
        accepted,
        code: code as i32,
        reason,
        map_seq,
        map_id: id.map_id.clone(),
        drone_id: id.drone_id.clone(),
        drone_seq: id.drone_seq,
    }
    .encode_to_vec()
}

/// A drone's view of the reply: `Ok(map_seq)` or the rejection.
pub fn decode_keyframe_reply(bytes: &[u8]) -> Result<Result<u64, WireError>, WireError> {
    let r = pb::KeyframeReply::decode(bytes).map_err(|e| malformed("KeyframeReply", e))?;
    Ok(if r.accepted {
        Ok(r.map_seq)
    } else {
        Err(WireError::new(
            ErrorCode::try_from(r.code).unwrap_or(ErrorCode::Unspecified),
            r.reason,
        ))
    })
}

/// A reconstruction job as it travels to a worker.
#[derive(Debug, Clone, PartialEq)]
pub struct ReconstructJob {
    pub keyframe: Keyframe,
    pub map_seq: u64,
    pub attempt: u32,
}

pub fn encode_request(job: &ReconstructJob) -> Vec<u8> {
    pb::ReconstructRequest {
        keyframe: Some(keyframe_to_wire(&job.keyframe)),
        map_seq: job.map_seq,
        attempt: job.attempt,
    }
    .encode_to_vec()
}

pub fn decode_request(bytes: &[u8]) -> Result<ReconstructJob, WireError> {
    let r =
        pb::ReconstructRequest::decode(bytes).map_err(|e| malformed("ReconstructRequest", e))?;
    Ok(ReconstructJob {
        keyframe: keyframe_from_wire(r.keyframe.ok_or_else(|| missing("keyframe"))?)?,
        map_seq: r.map_seq,
        attempt: r.attempt,
    })
}

pub fn encode_reconstruct_reply(worker_id: &str, result: &Result<(), String>) -> Vec<u8> {
    pb::ReconstructReply {
        ok: result.is_ok(),
        reason: result.as_ref().err().cloned().unwrap_or_default(),
        worker_id: worker_id.to_string(),
    }
    .encode_to_vec()
}

pub fn decode_reconstruct_reply(bytes: &[u8]) -> Result<Result<(), String>, WireError> {
    let r = pb::ReconstructReply::decode(bytes).map_err(|e| malformed("ReconstructReply", e))?;
    Ok(if r.ok { Ok(()) } else { Err(r.reason) })
}

// ---------- meshes ----------

/// What arrives on a mesh key.
#[derive(Debug, Clone, PartialEq)]
pub enum MeshResult {
    Mesh(Box<LocalMesh>),
    Failure {
        map_id: String,
        map_seq: u64,
        code: ErrorCode,
        reason: String,
    },
}

impl MeshResult {
    pub fn map_id(&self) -> &str {
        match self {
            MeshResult::Mesh(m) => &m.id.map_id,
            MeshResult::Failure { map_id, .. } => map_id,
        }
    }
    pub fn map_seq(&self) -> u64 {
        match self {
            MeshResult::Mesh(m) => m.map_seq,
            MeshResult::Failure { map_seq, .. } => *map_seq,
        }
    }
}

pub fn local_mesh_to_wire(m: &LocalMesh) -> pb::LocalMesh {
    let mesh = &m.mesh_camera_m;
    pb::LocalMesh {
        map_id: m.id.map_id.clone(),
        drone_id: m.id.drone_id.clone(),
        drone_seq: m.id.drone_seq,
        map_seq: m.map_seq,
        capture_time_ns: m.capture_time_ns,
        world_from_camera: Some(pose_to_wire(&m.world_from_camera)),
        intrinsics: Some(intrinsics_to_wire(&m.intrinsics)),
        grid_n: m.grid_n,
        vertices_camera_m: mesh
            .vertices
            .iter()
            .flat_map(|v| [v.x as f32, v.y as f32, v.z as f32])
            .collect(),
        faces: mesh.faces.iter().flatten().copied().collect(),
        class_scores: mesh
            .class_scores
            .as_ref()
            .map(|s| s.iter().flatten().copied().collect())
            .unwrap_or_default(),
        colors_rgb8: mesh
            .colors
            .as_ref()
            .map(|c| c.iter().flatten().copied().collect())
            .unwrap_or_default(),
        timings: m
            .timings
            .iter()
            .map(|t| pb::StageTiming {
                stage: t.stage.clone(),
                duration_ms: t.duration_ms,
            })
            .collect(),
        method: m.method.clone(),
        worker_id: m.worker_id.clone(),
        model_id: m.model_id.clone(),
        segmenter_id: m.segmenter_id.clone(),
        geodetic_origin: m.geodetic_origin.as_ref().map(origin_to_wire),
    }
}

pub fn local_mesh_from_wire(m: pb::LocalMesh) -> Result<LocalMesh, WireError> {
    let bad = |reason: String| WireError::new(ErrorCode::Malformed, reason);
    if !valid_id(&m.map_id) || !valid_id(&m.drone_id) {
        return Err(WireError::new(
            ErrorCode::BadId,
            "`map_id` / `drone_id` invalid",
        ));
    }
    let world_from_camera = pose_from_wire(m.world_from_camera.as_ref(), "world_from_camera")?;
    let intrinsics = intrinsics_from_wire(m.intrinsics.as_ref(), "intrinsics")?;
    let geodetic_origin = origin_from_wire(m.geodetic_origin.as_ref())?;
    if m.vertices_camera_m.len() % 3 != 0 || m.faces.len() % 3 != 0 {
        return Err(bad(
            "`vertices_camera_m` and `faces` need three values per element".into(),
        ));
    }
    let nv = m.vertices_camera_m.len() / 3;
    if let Some(i) = m.vertices_camera_m.iter().position(|v| !v.is_finite()) {
        return Err(bad(format!("`vertices_camera_m[{i}]` is not finite")));
    }
    if let Some(i) = m.faces.iter().position(|f| *f as usize >= nv) {
        return Err(bad(format!(
            "`faces[{i}]` = {} indexes past {nv} vertices",
            m.faces[i]
        )));
    }
    let vertices = m
        .vertices_camera_m
        .chunks_exact(3)
        .map(|c| Vector3::new(c[0] as f64, c[1] as f64, c[2] as f64))
        .collect();
    let faces = m
        .faces
        .chunks_exact(3)
        .map(|c| [c[0], c[1], c[2]])
        .collect();
    let mut mesh = TriMesh::new(vertices, faces);
    if !m.class_scores.is_empty() {
        if m.class_scores.len() != nv * classes::COUNT {
            return Err(bad(format!(
                "`class_scores` needs {} values per vertex",
                classes::COUNT
            )));
        }
        if m.class_scores.iter().any(|s| !s.is_finite()) {
            return Err(bad("`class_scores` has non-finite values".into()));
        }
        mesh.class_scores = Some(
            m.class_scores
                .chunks_exact(classes::COUNT)
                .map(|c| {
                    let mut s = [0.0f32; classes::COUNT];
                    s.copy_from_slice(c);
                    s
                })
                .collect(),
        );
    }
    if !m.colors_rgb8.is_empty() {
        if m.colors_rgb8.len() != nv * 3 {
            return Err(bad("`colors_rgb8` needs 3 bytes per vertex".into()));
        }
        mesh.colors = Some(
            m.colors_rgb8
                .chunks_exact(3)
                .map(|c| [c[0], c[1], c[2]])
                .collect(),
        );
    }
    Ok(LocalMesh {
        id: KeyframeId {
            map_id: m.map_id,
            drone_id: m.drone_id,
            drone_seq: m.drone_seq,
        },
        map_seq: m.map_seq,
        capture_time_ns: m.capture_time_ns,
        world_from_camera,
        intrinsics,
        grid_n: m.grid_n,
        mesh_camera_m: mesh,
        timings: m
            .timings
            .into_iter()
            .map(|t| StageTiming {
                stage: t.stage,
                duration_ms: t.duration_ms,
            })
            .collect(),
        method: m.method,
        worker_id: m.worker_id,
        model_id: m.model_id,
        segmenter_id: m.segmenter_id,
        geodetic_origin,
    })
}

pub fn encode_mesh_result(r: &MeshResult) -> Vec<u8> {
    let result = match r {
        MeshResult::Mesh(m) => pb::mesh_result::Result::Mesh(local_mesh_to_wire(m)),
        MeshResult::Failure {
            map_id,
            map_seq,
            code,
            reason,
        } => pb::mesh_result::Result::Failure(pb::MeshFailure {
            map_id: map_id.clone(),
            map_seq: *map_seq,
            code: *code as i32,
            reason: reason.clone(),
        }),
    };
    pb::MeshResult {
        result: Some(result),
    }
    .encode_to_vec()
}

pub fn decode_mesh_result(bytes: &[u8]) -> Result<MeshResult, WireError> {
    let r = pb::MeshResult::decode(bytes).map_err(|e| malformed("MeshResult", e))?;
    match r.result.ok_or_else(|| missing("result"))? {
        pb::mesh_result::Result::Mesh(m) => {
            Ok(MeshResult::Mesh(Box::new(local_mesh_from_wire(m)?)))
        }
        pb::mesh_result::Result::Failure(f) => {
            if !valid_id(&f.map_id) {
                return Err(WireError::new(ErrorCode::BadId, "`map_id` invalid"));
            }
            Ok(MeshResult::Failure {
                map_id: f.map_id,
                map_seq: f.map_seq,
                code: ErrorCode::try_from(f.code).unwrap_or(ErrorCode::Unspecified),
                reason: f.reason,
            })
        }
    }
}

/// What the merger says of one map (the `MapUpdate` message).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct MapProgress {
    pub map_id: String,
    /// Increases by one per applied keyframe with a mesh.
    pub version: u64,
    pub keyframes: u64,
    pub vertices: u64,
    pub faces: u64,
    /// Every map_seq below this is applied and stored (ingest may forget it).
    pub durable_seq: u64,
    /// Random id of the map's stored state (part of every ETag).
    pub incarnation: u64,
    /// The map was deleted (its other fields are zero).
    pub deleted: bool,
    /// The map is finished: no keyframes until it is reopened.
    pub finished: bool,
}

impl MapProgress {
    /// What the merger says of a deleted map.
    pub fn deleted(map_id: &str) -> Self {
        Self {
            map_id: map_id.to_owned(),
            version: 0,
            keyframes: 0,
            vertices: 0,
            faces: 0,
            durable_seq: 0,
            incarnation: 0,
            deleted: true,
            finished: false,
        }
    }
}

/// One map's share of ingest's queues (the `MapQueue` message).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct MapQueueDepth {
    pub map_id: String,
    pub queued: u64,
    pub in_flight: u64,
    pub awaiting_merge: u64,
}

/// Ingest's queues (the `IngestStatus` message).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct IngestQueues {
    pub queued: u64,
    pub in_flight: u64,
    pub retained: u64,
    pub workers_live: u32,
    pub queue_capacity: u64,
    pub retained_capacity: u64,
    pub maps: Vec<MapQueueDepth>,
}

pub fn encode_ingest_status(q: &IngestQueues) -> Vec<u8> {
    pb::IngestStatus {
        queued: q.queued,
        in_flight: q.in_flight,
        retained: q.retained,
        workers_live: q.workers_live,
        queue_capacity: q.queue_capacity,
        retained_capacity: q.retained_capacity,
        maps: q
            .maps
            .iter()
            .map(|m| pb::MapQueue {
                map_id: m.map_id.clone(),
                queued: m.queued,
                in_flight: m.in_flight,
                awaiting_merge: m.awaiting_merge,
            })
            .collect(),
    }
    .encode_to_vec()
}

/// Decodes ingest's status; a map entry with an invalid id is an error (it never names a
/// real map).
pub fn decode_ingest_status(bytes: &[u8]) -> Result<IngestQueues, WireError> {
    let m = pb::IngestStatus::decode(bytes).map_err(|e| malformed("IngestStatus", e))?;
    let mut maps = Vec::with_capacity(m.maps.len());
    for q in m.maps {
        if !valid_id(&q.map_id) {
            return Err(WireError::new(
                ErrorCode::BadId,
                format!(
                    "`maps.map_id` {:?} must match [A-Za-z0-9_-]{{1,64}}",
                    q.map_id
                ),
            ));
        }
        maps.push(MapQueueDepth {
            map_id: q.map_id,
            queued: q.queued,
            in_flight: q.in_flight,
            awaiting_merge: q.awaiting_merge,
        });
    }
    Ok(IngestQueues {
        queued: m.queued,
        in_flight: m.in_flight,
        retained: m.retained,
        workers_live: m.workers_live,
        queue_capacity: m.queue_capacity,
        retained_capacity: m.retained_capacity,
        maps,
    })
}

/// A map-update notice.
pub fn encode_map_update(p: &MapProgress) -> Vec<u8> {
    pb::MapUpdate {
        map_id: p.map_id.clone(),
        version: p.version,
        keyframes: p.keyframes,
        vertices: p.vertices,
        faces: p.faces,
        durable_seq: p.durable_seq,
        incarnation: p.incarnation,
        deleted: p.deleted,
        finished: p.finished,
    }
    .encode_to_vec()
}

/// Decodes a map update; the map id must be a valid id.
pub fn decode_map_update(bytes: &[u8]) -> Result<MapProgress, WireError> {
    let m = pb::MapUpdate::decode(bytes).map_err(|e| malformed("MapUpdate", e))?;
    if !valid_id(&m.map_id) {
        return Err(WireError::new(
            ErrorCode::BadId,
            format!("`map_id` {:?} must match [A-Za-z0-9_-]{{1,64}}", m.map_id),
        ));
    }
    Ok(MapProgress {
        map_id: m.map_id,
        version: m.version,
        keyframes: m.keyframes,
        vertices: m.vertices,
        faces: m.faces,
        durable_seq: m.durable_seq,
        incarnation: m.incarnation,
        deleted: m.deleted,
        finished: m.finished,
    })
}

/// The merger's request to send these sequence numbers of a map again.
pub fn encode_repair_request(map_id: &str, map_seqs: &[u64]) -> Vec<u8> {
    pb::RepairRequest {
        map_id: map_id.to_string(),
        map_seq: map_seqs.to_vec(),
    }
    .encode_to_vec()
}

/// Decodes a repair request: (map id, sequence numbers).
pub fn decode_repair_request(bytes: &[u8]) -> Result<(String, Vec<u64>), WireError> {
    let m = pb::RepairRequest::decode(bytes).map_err(|e| malformed("RepairRequest", e))?;
    if !valid_id(&m.map_id) {
        return Err(WireError::new(
            ErrorCode::BadId,
            format!("`map_id` {:?} must match [A-Za-z0-9_-]{{1,64}}", m.map_id),
        ));
    }
    Ok((m.map_id, m.map_seq))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Keyframe {
        Keyframe {
            id: KeyframeId {
                map_id: "m".into(),
                drone_id: "d1".into(),
                drone_seq: 4,
            },
            capture_time_ns: 17,
            intrinsics: Intrinsics::square(8, 8.0),
            world_from_camera: Pose::identity(),
            image: ImageData::Rgb8(Image::filled(8, 8, 3, 100)),
            keypoints: vec![
                SparsePoint {
                    u: 1.5,
                    v: 2.5,
                    depth_m: 10.0,
                },
                SparsePoint {
                    u: 7.5,
                    v: 0.5,
                    depth_m: 11.0,
                },
            ],
            sigma_m: Some(vec![0.5, 0.25]),
            drone_session: "boot-7".into(),
            geodetic_origin: Some(GeodeticOrigin::new(52.0116, 4.3571, 45.0).expect("origin")),
        }
    }

    #[test]
    fn map_updates_and_repairs_round_trip() {
        let p = MapProgress {
            map_id: "m".into(),
            version: 3,
            keyframes: 3,
            vertices: 9,
            faces: 4,
            durable_seq: 5,
            incarnation: 0xdead_beef,
            deleted: false,
            finished: true,
        };
        assert_eq!(
            decode_map_update(&encode_map_update(&p)).expect("decode"),
            p
        );
        let gone = MapProgress::deleted("m");
        assert_eq!(
            decode_map_update(&encode_map_update(&gone)).expect("decode"),
            gone
        );
        assert_eq!(
            decode_repair_request(&encode_repair_request("m", &[4, 9])).expect("decode"),
            ("m".to_string(), vec![4, 9])
        );
        assert_eq!(
            decode_repair_request(&encode_repair_request("a/b", &[1]))
                .expect_err("bad id")
                .code,
            ErrorCode::BadId
        );
    }

    #[test]
    fn ingest_status_round_trips_and_checks_map_ids() {
        let mut q = IngestQueues {
            queued: 7,
            in_flight: 2,
            retained: 12,
            workers_live: 3,
            queue_capacity: 256,
            retained_capacity: 1024,
            maps: vec![MapQueueDepth {
                map_id: "valley".into(),
                queued: 7,
                in_flight: 2,
                awaiting_merge: 3,
            }],
        };
        assert_eq!(
            decode_ingest_status(&encode_ingest_status(&q)).expect("decode"),
            q
        );
        q.maps[0].map_id = "../x".into();
        assert_eq!(
            decode_ingest_status(&encode_ingest_status(&q))
                .expect_err("bad id")
                .code,
            ErrorCode::BadId
        );
        assert!(decode_ingest_status(&[0xff, 0xff]).is_err());
    }

    #[test]
    fn a_bad_drone_session_is_a_bad_id() {
        let mut m = keyframe_to_wire(&sample());
        m.drone_session = "a b".into();
        assert_eq!(code_of(m), ErrorCode::BadId);
    }

    #[test]
    fn keyframe_round_trip() {
        let kf = sample();
        assert_eq!(decode_keyframe(&encode_keyframe(&kf)).expect("decode"), kf);
        let png = ImageData::Png(encode_png(&Image::filled(8, 8, 3, 7)).expect("png"));
        let kf2 = Keyframe {
            image: png,
            ..sample()
        };
        let back = decode_keyframe(&encode_keyframe(&kf2)).expect("decode");
        assert_eq!(
            decode_image(&back.image).expect("img"),
            Image::filled(8, 8, 3, 7)
        );
    }

    fn code_of(m: pb::Keyframe) -> ErrorCode {
        keyframe_from_wire(m).expect_err("must be rejected").code
    }

    #[test]
    fn bad_input_gets_specific_codes() {
        assert_eq!(
            decode_keyframe(&[0xff, 0xff, 0xff])
                .expect_err("garbage")
                .code,
            ErrorCode::Malformed
        );
        let good = keyframe_to_wire(&sample());
        let mut m = good.clone();
        m.keypoints.as_mut().expect("kp").depth_m[1] = f32::NAN;
        assert_eq!(code_of(m), ErrorCode::BadDepth);
        let mut m = good.clone();
        m.keypoints.as_mut().expect("kp").depth_m[0] = -3.0;
        assert_eq!(code_of(m), ErrorCode::BadDepth);
        let mut m = good.clone();
        m.keypoints = Some(pb::Keypoints::default());
        assert_eq!(code_of(m), ErrorCode::NoKeypoints);
        let mut m = good.clone();
        m.keypoints.as_mut().expect("kp").u_px[0] = 8.0;
        assert_eq!(code_of(m), ErrorCode::KeypointOutsideImage);
        let mut m = good.clone();
        m.keypoints.as_mut().expect("kp").v_px.pop();
        assert_eq!(code_of(m), ErrorCode::KeypointArraysMismatch);
        let mut m = good.clone();
        m.intrinsics.as_mut().expect("k").width = 16;
        assert_eq!(code_of(m), ErrorCode::WrongImageSize);
        let mut m = good.clone();
        m.world_from_camera.as_mut().expect("pose").qw = 2.0;
        assert_eq!(code_of(m), ErrorCode::NonUnitQuaternion);
        let mut m = good.clone();
        m.world_from_camera = None;
        assert_eq!(code_of(m), ErrorCode::MissingField);
        let mut m = good.clone();
        m.map_id = "a/b".into();
        assert_eq!(code_of(m), ErrorCode::BadId);
        let mut m = good.clone();
        m.intrinsics.as_mut().expect("k").fx = f64::NAN;
        assert_eq!(code_of(m), ErrorCode::BadIntrinsics);
        let mut m = good.clone();
        m.geodetic_origin.as_mut().expect("origin").latitude_deg = 95.0;
        assert_eq!(code_of(m), ErrorCode::BadGeodeticOrigin);
        let mut m = good.clone();
        m.geodetic_origin.as_mut().expect("origin").height_m = f64::NAN;
        let e = keyframe_from_wire(m).expect_err("NaN height");
        assert_eq!(e.code, ErrorCode::BadGeodeticOrigin);
        assert!(e.reason.contains("height_m"), "{}", e.reason);
        let mut m = good;
        m.image = Some(pb::Image {
            data: Some(pb::image::Data::Png(vec![1, 2, 3])),
        });
        assert_eq!(code_of(m), ErrorCode::BadImage);
    }

    #[test]
    fn mesh_result_round_trip() {
        let mut mesh = TriMesh::new(
            vec![
                Vector3::new(0.0, 0.0, 1.0),
                Vector3::new(1.0, 0.0, 1.0),
                Vector3::new(0.0, 1.0, 1.0),
            ],
            vec![[0, 1, 2]],
        );
        mesh.colors = Some(vec![[1, 2, 3], [4, 5, 6], [7, 8, 9]]);
        let lm = LocalMesh {
            id: sample().id,
            map_seq: 9,
            capture_time_ns: 1,
            world_from_camera: Pose::identity(),
            intrinsics: Intrinsics::square(8, 8.0),
            grid_n: 0,
            mesh_camera_m: mesh,
            timings: vec![StageTiming {
                stage: "init".into(),
                duration_ms: 0.5,
            }],
            method: "sdtri".into(),
            worker_id: "w".into(),
            model_id: String::new(),
            segmenter_id: String::new(),
            geodetic_origin: Some(GeodeticOrigin::new(44.05, -123.08, 120.5).expect("origin")),
        };
        let r = MeshResult::Mesh(Box::new(lm));
        assert_eq!(
            decode_mesh_result(&encode_mesh_result(&r)).expect("decode"),
            r
        );
        let f = MeshResult::Failure {
            map_id: "m".into(),
            map_seq: 3,
            code: ErrorCode::ReconstructionFailed,
            reason: "x".into(),
        };
        assert_eq!(
            decode_mesh_result(&encode_mesh_result(&f)).expect("decode"),
            f
        );
    }
}
