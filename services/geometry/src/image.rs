//! Plain row-major image buffers.

use crate::GeometryError;

/// A row-major image of `T` with `channels` values per pixel.
#[derive(Debug, Clone, PartialEq)]
pub struct Image<T> {
    pub width: u32,
    pub height: u32,
    pub channels: u32,
    pub data: Vec<T>,
}

impl<T: Copy> Image<T> {
    /// An image filled with `value`.
    pub fn filled(width: u32, height: u32, channels: u32, value: T) -> Self {
        Self {
            width,
            height,
            channels,
            data: vec![value; (width * height * channels) as usize],
        }
    }

    /// Wraps a buffer, checking its length.
    pub fn from_vec(
        width: u32,
        height: u32,
        channels: u32,
        data: Vec<T>,
    ) -> Result<Self, GeometryError> {
        let expected = (width as usize) * (height as usize) * (channels as usize);
        if data.len() != expected {
            return Err(GeometryError::BadImageSize {
                got: data.len(),
                expected,
                width,
                height,
            });
        }
        Ok(Self {
            width,
            height,
            channels,
            data,
        })
    }

    /// Number of pixels.
    pub fn pixel_count(&self) -> usize {
        (self.width * self.height) as usize
    }

    /// The values of pixel (`row`, `col`).
    pub fn pixel(&self, row: u32, col: u32) -> &[T] {
        let c = self.channels as usize;
        let i = (row as usize * self.width as usize + col as usize) * c;
        &self.data[i..i + c]
    }
}

/// Depth image in metres along the camera z axis; `0.0` marks "no depth".
pub type DepthImage = Image<f32>;

impl DepthImage {
    /// A depth image with every pixel invalid.
    pub fn empty_depth(width: u32, height: u32) -> Self {
        Self::filled(width, height, 1, 0.0)
    }

    /// Depth of pixel (`row`, `col`) in metres, `None` where invalid.
    pub fn depth_m(&self, row: u32, col: u32) -> Option<f32> {
        let d = self.data[(row * self.width + col) as usize];
        (d > 0.0 && d.is_finite()).then_some(d)
    }

    /// Depth (metres) at the pixel containing image point `(u, v)` (pixel centres at
    /// `c + 0.5`); `None` outside the image (or at a NaN coordinate) or where there is no
    /// depth. A one-channel image.
    pub fn depth_at(&self, u: f64, v: f64) -> Option<f64> {
        depth_at_point(self.width, self.height, &self.data, u, v)
    }

    /// Fraction of pixels with a valid depth.
    pub fn valid_fraction(&self) -> f64 {
        let valid = self
            .data
            .iter()
            .filter(|d| **d > 0.0 && d.is_finite())
            .count();
        valid as f64 / self.data.len().max(1) as f64
    }
}

/// The depth in row-major `depth_m` (`width` x `height`, 0 for none) at the pixel
/// containing `(u, v)`: [`DepthImage::depth_at`] and the rasterizer's G-buffer.
pub(crate) fn depth_at_point(
    width: u32,
    height: u32,
    depth_m: &[f32],
    u: f64,
    v: f64,
) -> Option<f64> {
    let (c, r) = (u.floor(), v.floor());
    // Written so that a NaN coordinate is outside too.
    if !(c >= 0.0 && r >= 0.0 && c < width as f64 && r < height as f64) {
        return None;
    }
    let d = depth_m[r as usize * width as usize + c as usize];
    (d > 0.0).then_some(d as f64)
}
