//! PNG encodings of the TerrainMesh layout: 8-bit RGB, 16-bit depth (metres = value / 100,
//! 0 = invalid) and 8-bit class ids.

use crate::DatasetError;
use image::{ImageBuffer, Luma, Rgb};
use std::path::Path;
use terrainmesh_geometry::{DepthImage, Image, SparsePoint};

/// Depth PNG scale: stored value = depth in metres x 100.
pub const DEPTH_PNG_SCALE: f64 = 100.0;

fn open(path: &Path) -> Result<image::DynamicImage, DatasetError> {
    image::open(path).map_err(|e| DatasetError::Image {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })
}

fn save_err(path: &Path, e: image::ImageError) -> DatasetError {
    DatasetError::Image {
        path: path.to_path_buf(),
        reason: e.to_string(),
    }
}

/// Saves a raw buffer as an image of pixel type `P` (format from the extension).
fn save<P>(path: &Path, width: u32, height: u32, data: Vec<P::Subpixel>) -> Result<(), DatasetError>
where
    P: image::Pixel + image::PixelWithColorType,
    [P::Subpixel]: image::EncodableLayout,
{
    let buf: ImageBuffer<P, Vec<P::Subpixel>> = ImageBuffer::from_raw(width, height, data)
        .ok_or_else(|| DatasetError::Image {
            path: path.to_path_buf(),
            reason: "buffer size does not match the image size".into(),
        })?;
    buf.save(path).map_err(|e| save_err(path, e))
}

/// Reads an RGB image (any PNG/JPEG colour type is converted to RGB8).
pub fn read_rgb(path: &Path) -> Result<Image<u8>, DatasetError> {
    let img = open(path)?.into_rgb8();
    let (w, h) = img.dimensions();
    Ok(Image::from_vec(w, h, 3, img.into_raw())?)
}

/// Writes an RGB8 image as PNG.
pub fn write_rgb(path: &Path, img: &Image<u8>) -> Result<(), DatasetError> {
    save::<Rgb<u8>>(path, img.width, img.height, img.data.clone())
}

/// Reads a 16-bit depth PNG into metres (0 stays invalid).
pub fn read_depth(path: &Path) -> Result<DepthImage, DatasetError> {
    let img = open(path)?;
    if !matches!(
        img.color(),
        image::ColorType::L16 | image::ColorType::La16 | image::ColorType::Rgb16
    ) {
        return Err(DatasetError::Image {
            path: path.to_path_buf(),
            reason: format!(
                "depth PNG must be 16-bit grayscale, found {:?}",
                img.color()
            ),
        });
    }
    let img = img.into_luma16();
    let (w, h) = img.dimensions();
    let data = img
        .into_raw()
        .into_iter()
        .map(|v| (v as f64 / DEPTH_PNG_SCALE) as f32)
        .collect();
    Ok(Image::from_vec(w, h, 1, data)?)
}

/// Encodes metres as 16-bit centimetres; depths that do not fit (or are invalid) become 0.
pub fn encode_depth(d: f32) -> u16 {
    if !(d > 0.0 && d.is_finite()) {
        return 0;
    }
    let v = (d as f64 * DEPTH_PNG_SCALE).round();
    if v >= 1.0 && v <= u16::MAX as f64 {
        v as u16
    } else {
        0
    }
}

/// Writes a depth image (metres) as a 16-bit PNG.
pub fn write_depth(path: &Path, depth: &DepthImage) -> Result<(), DatasetError> {
    let data: Vec<u16> = depth.data.iter().map(|d| encode_depth(*d)).collect();
    save::<Luma<u16>>(path, depth.width, depth.height, data)
}

/// Reads an 8-bit label image (class ids).
pub fn read_labels(path: &Path) -> Result<Image<u8>, DatasetError> {
    let img = open(path)?.into_luma8();
    let (w, h) = img.dimensions();
    Ok(Image::from_vec(w, h, 1, img.into_raw())?)
}

/// Writes an 8-bit single-channel image.
pub fn write_gray(path: &Path, img: &Image<u8>) -> Result<(), DatasetError> {
    save::<Luma<u8>>(path, img.width, img.height, img.data.clone())
}

/// The valid pixels of a sparse depth image as points at pixel centres, row-major order.
pub fn sparse_points(sparse: &DepthImage) -> Vec<SparsePoint> {
    let w = sparse.width as usize;
    sparse
        .data
        .iter()
        .enumerate()
        .filter(|(_, d)| **d > 0.0 && d.is_finite())
        .map(|(i, d)| SparsePoint::at_pixel(i / w, i % w, *d as f64))
        .collect()
}

/// The points of a sparse depth image and, when a sigma image is given, each point's
/// sigma (the sigma image's value at the point's pixel). Errors when a point has no
/// sigma there.
pub fn sparse_points_with_sigma(
    sparse: &DepthImage,
    sigma: Option<&DepthImage>,
) -> Result<(Vec<SparsePoint>, Option<Vec<f64>>), DatasetError> {
    let points = sparse_points(sparse);
    let Some(sig) = sigma else {
        return Ok((points, None));
    };
    if sig.width != sparse.width || sig.height != sparse.height {
        return Err(DatasetError::Layout(
            "sigma image size differs from the sparse depth image".into(),
        ));
    }
    let w = sparse.width as usize;
    let mut out = Vec::with_capacity(points.len());
    for p in &points {
        let v = sig.data[p.v.floor() as usize * w + p.u.floor() as usize];
        if !(v > 0.0 && v.is_finite()) {
            return Err(DatasetError::Layout(format!(
                "no sigma at sparse point ({}, {})",
                p.u, p.v
            )));
        }
        out.push(v as f64);
    }
    Ok((points, Some(out)))
}

/// A sparse depth image holding `points` (at their pixels; later points overwrite).
pub fn sparse_image(width: u32, height: u32, points: &[SparsePoint]) -> DepthImage {
    let mut img = DepthImage::empty_depth(width, height);
    for p in points {
        let (c, r) = (p.u.floor(), p.v.floor());
        if c >= 0.0 && r >= 0.0 && (c as u32) < width && (r as u32) < height {
            img.data[r as usize * width as usize + c as usize] = p.depth_m as f32;
        }
    }
    img
}
