//! Renders keyframes (RGB, depth, semantic labels) of a [`Heightfield`] from a camera pose.

use crate::surface::Heightfield;
use terrainmesh_geometry::raster::{Raster, rasterize_into};
use terrainmesh_geometry::{DepthImage, Image, Intrinsics, Pose, TriMesh};

/// Background colour for pixels that see no surface (sky or outside the data).
pub const BACKGROUND: [u8; 3] = [0, 0, 0];

/// What a keyframe camera sees of a surface.
#[derive(Debug, Clone)]
pub struct RenderedView {
    pub rgb: Image<u8>,
    pub depth_m: DepthImage,
    pub labels: Image<u8>,
    /// The window mesh that was drawn (world frame) and the raster (face ids index it).
    pub mesh: TriMesh,
    pub raster: Raster,
}

/// Vertex-index window `(r0, r1, c0, c1)` of the heightfield that the camera can see:
/// the frustum between the planes of the lowest and highest surface point, projected to
/// the ground grid. `None` when the camera sees none of the grid.
pub fn visible_window(
    hf: &Heightfield,
    k: &Intrinsics,
    pose: &Pose,
) -> Option<(usize, usize, usize, usize)> {
    let (zmin, _, zmax) = hf.height_stats();
    let (xmin, ymin, xmax, ymax) = hf.extent();
    let c = pose.translation_m;
    let corners = [
        (0.0, 0.0),
        (k.width as f64, 0.0),
        (0.0, k.height as f64),
        (k.width as f64, k.height as f64),
    ];
    let mut lo = (f64::INFINITY, f64::INFINITY);
    let mut hi = (f64::NEG_INFINITY, f64::NEG_INFINITY);
    let mut unbounded = false;
    for (u, v) in corners {
        let d = pose.rotation * k.ray(u, v);
        if d.z > -1e-3 {
            unbounded = true;
            break;
        }
        for h in [zmin, zmax] {
            let t = (h - c.z) / d.z;
            let t = t.max(0.0);
            let p = c + d * t;
            lo = (lo.0.min(p.x), lo.1.min(p.y));
            hi = (hi.0.max(p.x), hi.1.max(p.y));
        }
    }
    if unbounded {
        lo = (xmin, ymin);
        hi = (xmax, ymax);
    }
    let to_c = |x: f64| ((x - hf.x0) / hf.cell_m).floor();
    let to_r = |y: f64| ((y - hf.y0) / hf.cell_m).floor();
    let c0 = to_c(lo.0) - 1.0;
    let c1 = to_c(hi.0) + 2.0;
    let r0 = to_r(lo.1) - 1.0;
    let r1 = to_r(hi.1) + 2.0;
    if c1 < 0.0 || r1 < 0.0 || c0 > (hf.nx - 1) as f64 || r0 > (hf.ny - 1) as f64 {
        return None;
    }
    let clamp_c = |v: f64| v.clamp(0.0, (hf.nx - 1) as f64) as usize;
    let clamp_r = |v: f64| v.clamp(0.0, (hf.ny - 1) as f64) as usize;
    let (c0, c1, r0, r1) = (clamp_c(c0), clamp_c(c1), clamp_r(r0), clamp_r(r1));
    (c1 > c0 && r1 > r0).then_some((r0, r1, c0, c1))
}

/// Renders the view of `hf` from `world_from_camera`.
pub fn render_view(hf: &Heightfield, k: &Intrinsics, world_from_camera: &Pose) -> RenderedView {
    let mut raster = Raster::new(k.width, k.height);
    let Some((r0, r1, c0, c1)) = visible_window(hf, k, world_from_camera) else {
        return RenderedView {
            rgb: Image::filled(k.width, k.height, 3, 0),
            depth_m: DepthImage::empty_depth(k.width, k.height),
            labels: Image::filled(k.width, k.height, 1, 0),
            mesh: TriMesh::default(),
            raster,
        };
    };
    let mesh = hf.window_mesh(r0, r1, c0, c1);
    let rot = world_from_camera.camera_from_world_matrix();
    let t = world_from_camera.translation_m;
    let cam: Vec<_> = mesh.vertices.iter().map(|p| rot * (p - t)).collect();
    rasterize_into(k, &cam, &mesh.faces, &mut raster);
    let rgb = match (&hf.texture, &mesh.uvs) {
        (Some(tex), Some(uvs)) => raster.texture_image(
            &mesh.faces,
            uvs,
            &tex.image,
            mesh.colors.as_deref(),
            BACKGROUND,
        ),
        _ => raster.color_image(
            &mesh.faces,
            mesh.colors.as_deref().unwrap_or(&[]),
            BACKGROUND,
        ),
    };
    let labels = raster.label_image(&mesh.faces, mesh.class_scores.as_deref().unwrap_or(&[]));
    RenderedView {
        rgb,
        depth_m: raster.depth_image(),
        labels,
        mesh,
        raster,
    }
}
