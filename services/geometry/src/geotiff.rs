//! A cloud-optimized GeoTIFF of one float32 band: what a DSM export is ([`crate::export`]).
//!
//! Classic little-endian TIFF, 256 x 256 tiles compressed with Deflate (TIFF compression
//! 8), and internal overviews (each half the size of the one before, the mean of the
//! valid pixels under it) until the smallest fits one tile. The layout is the one the
//! COG specification asks for: the header, then every IFD (full resolution first, then
//! the overviews) with its tag values, then the tile data, smallest overview first and
//! the full resolution last, each level's tiles in row-major order, so a reader that asks
//! for ranges finds every IFD in the first bytes.
//!
//! Georeferencing is GeoTIFF 1.1's: ModelPixelScale and ModelTiepoint (the north-west
//! corner of the north-west pixel: PixelIsArea) and, with an EPSG code, a GeoKey
//! directory with the projected CRS (GTModelType 1, ProjectedCSTypeGeoKey). The nodata
//! value is in GDAL's GDAL_NODATA tag (42113) on every level.

use crate::GeometryError;
use crate::export::{DSM_NODATA, Dsm};
use std::io::Write as _;

/// Tile side, pixels.
pub const TILE_PX: usize = 256;

const SHORT: u16 = 3;
const LONG: u16 = 4;
const ASCII: u16 = 2;
const DOUBLE: u16 = 12;

enum Value {
    Short(Vec<u16>),
    Long(Vec<u32>),
    Ascii(Vec<u8>),
    Double(Vec<f64>),
}

impl Value {
    fn kind_count(&self) -> (u16, u32) {
        let (k, n) = match self {
            Self::Short(v) => (SHORT, v.len()),
            Self::Long(v) => (LONG, v.len()),
            Self::Ascii(v) => (ASCII, v.len()),
            Self::Double(v) => (DOUBLE, v.len()),
        };
        (k, n as u32)
    }

    fn bytes(&self) -> Vec<u8> {
        match self {
            Self::Short(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            Self::Long(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            Self::Ascii(v) => v.clone(),
            Self::Double(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        }
    }
}

fn ascii(s: &str) -> Value {
    let mut b: Vec<u8> = s.bytes().filter(|c| c.is_ascii() && *c != 0).collect();
    b.push(0);
    Value::Ascii(b)
}

/// Bytes an IFD takes with its out-of-line values (each padded to 8 bytes).
fn ifd_len(entries: &[(u16, Value)]) -> usize {
    let values: usize = entries
        .iter()
        .map(|(_, v)| v.bytes().len())
        .filter(|&n| n > 4)
        .map(|n| n.next_multiple_of(8))
        .sum();
    (2 + 12 * entries.len() + 4).next_multiple_of(8) + values
}

/// Writes an IFD at `at` (the buffer's current length); `next` is the next IFD's offset.
fn write_ifd(out: &mut Vec<u8>, entries: &[(u16, Value)], next: u32) {
    let at = out.len();
    let mut values_at = at + (2 + 12 * entries.len() + 4).next_multiple_of(8);
    let mut values = Vec::new();
    out.extend_from_slice(&(entries.len() as u16).to_le_bytes());
    for (tag, v) in entries {
        let (kind, count) = v.kind_count();
        out.extend_from_slice(&tag.to_le_bytes());
        out.extend_from_slice(&kind.to_le_bytes());
        out.extend_from_slice(&count.to_le_bytes());
        let mut b = v.bytes();
        if b.len() <= 4 {
            b.resize(4, 0);
            out.extend_from_slice(&b);
        } else {
            out.extend_from_slice(&(values_at as u32).to_le_bytes());
            let padded = b.len().next_multiple_of(8);
            b.resize(padded, 0);
            values_at += padded;
            values.extend_from_slice(&b);
        }
    }
    out.extend_from_slice(&next.to_le_bytes());
    out.resize((2 + 12 * entries.len() + 4).next_multiple_of(8) + at, 0);
    out.extend_from_slice(&values);
}

/// One level of the pyramid: its size and its pixels (row-major, nodata where empty).
struct Level {
    width: usize,
    height: usize,
    pixels: Vec<f32>,
}

impl Level {
    /// Half the size (rounded up): each pixel the mean of the valid ones under it.
    fn halved(&self) -> Self {
        let (w, h) = (self.width.div_ceil(2), self.height.div_ceil(2));
        let mut pixels = vec![DSM_NODATA; w * h];
        for r in 0..h {
            for c in 0..w {
                let (mut sum, mut n) = (0.0f64, 0u32);
                for (rr, cc) in [
                    (2 * r, 2 * c),
                    (2 * r, 2 * c + 1),
                    (2 * r + 1, 2 * c),
                    (2 * r + 1, 2 * c + 1),
                ] {
                    if rr < self.height && cc < self.width {
                        let v = self.pixels[rr * self.width + cc];
                        if v != DSM_NODATA {
                            sum += f64::from(v);
                            n += 1;
                        }
                    }
                }
                if n > 0 {
                    pixels[r * w + c] = (sum / f64::from(n)) as f32;
                }
            }
        }
        Self {
            width: w,
            height: h,
            pixels,
        }
    }

    fn tiles_across(&self) -> usize {
        self.width.div_ceil(TILE_PX)
    }

    fn tiles_down(&self) -> usize {
        self.height.div_ceil(TILE_PX)
    }

    /// The Deflate-compressed tiles, row-major (edge tiles padded with nodata).
    fn compressed_tiles(&self) -> Result<Vec<Vec<u8>>, GeometryError> {
        let mut tiles = Vec::with_capacity(self.tiles_across() * self.tiles_down());
        let mut raw = Vec::with_capacity(TILE_PX * TILE_PX * 4);
        for tr in 0..self.tiles_down() {
            for tc in 0..self.tiles_across() {
                raw.clear();
                for r in tr * TILE_PX..(tr + 1) * TILE_PX {
                    for c in tc * TILE_PX..(tc + 1) * TILE_PX {
                        let v = if r < self.height && c < self.width {
                            self.pixels[r * self.width + c]
                        } else {
                            DSM_NODATA
                        };
                        raw.extend_from_slice(&v.to_le_bytes());
                    }
                }
                let mut z =
                    flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
                let done = z.write_all(&raw).and_then(|()| z.finish());
                tiles.push(done.map_err(|e| {
                    GeometryError::BadExport(format!("compressing a DSM tile: {e}"))
                })?);
            }
        }
        Ok(tiles)
    }
}

/// The DSM as a cloud-optimized GeoTIFF; `epsg` is its projected CRS (none for a map's
/// local frame: then the file has a geotransform but no CRS). `description` goes into
/// the ImageDescription tag.
pub fn encode_dsm(
    dsm: &Dsm,
    epsg: Option<u16>,
    description: &str,
) -> Result<Vec<u8>, GeometryError> {
    if dsm.width == 0 || dsm.height == 0 || dsm.heights_m.len() != dsm.width * dsm.height {
        return Err(GeometryError::BadExport(format!(
            "{} heights for {} x {} pixels",
            dsm.heights_m.len(),
            dsm.width,
            dsm.height
        )));
    }
    let mut levels = vec![Level {
        width: dsm.width,
        height: dsm.height,
        pixels: dsm.heights_m.clone(),
    }];
    while let Some(last) = levels.last().filter(|l| l.width.max(l.height) > TILE_PX) {
        let next = last.halved();
        levels.push(next);
    }
    let tiles: Vec<Vec<Vec<u8>>> = levels
        .iter()
        .map(Level::compressed_tiles)
        .collect::<Result<_, _>>()?;
    let entries_of = |i: usize, offsets: Vec<u32>| -> Vec<(u16, Value)> {
        let l = &levels[i];
        let counts: Vec<u32> = tiles[i].iter().map(|t| t.len() as u32).collect();
        let mut e = vec![
            (254, Value::Long(vec![u32::from(i > 0)])),
            (256, Value::Long(vec![l.width as u32])),
            (257, Value::Long(vec![l.height as u32])),
            (258, Value::Short(vec![32])),
            (259, Value::Short(vec![8])),
            (262, Value::Short(vec![1])),
        ];
        if i == 0 {
            e.push((270, ascii(description)));
        }
        e.extend([
            (277, Value::Short(vec![1])),
            (284, Value::Short(vec![1])),
            (322, Value::Short(vec![TILE_PX as u16])),
            (323, Value::Short(vec![TILE_PX as u16])),
            (324, Value::Long(offsets)),
            (325, Value::Long(counts)),
            (339, Value::Short(vec![3])),
        ]);
        if i == 0 {
            e.push((33550, Value::Double(vec![dsm.cell_m, dsm.cell_m, 0.0])));
            e.push((
                33922,
                Value::Double(vec![0.0, 0.0, 0.0, dsm.west_m, dsm.north_m, 0.0]),
            ));
            if let Some(code) = epsg {
                // Version 1.1.0, 3 keys: model type projected, raster type pixel is
                // area, the projected CRS.
                e.push((
                    34735,
                    Value::Short(vec![
                        1, 1, 1, 3, 1024, 0, 1, 1, 1025, 0, 1, 1, 3072, 0, 1, code,
                    ]),
                ));
            }
        }
        e.push((42113, ascii(&format!("{DSM_NODATA}"))));
        e
    };
    // The IFDs' sizes do not depend on the offsets' values: lay them out, then the data.
    let placeholder = |i: usize| vec![0u32; tiles[i].len()];
    let ifd_at: Vec<usize> = {
        let mut at = 8;
        (0..levels.len())
            .map(|i| {
                let here = at;
                at += ifd_len(&entries_of(i, placeholder(i)));
                here
            })
            .collect()
    };
    let data_start = ifd_at.last().copied().unwrap_or(8)
        + ifd_len(&entries_of(levels.len() - 1, placeholder(levels.len() - 1)));
    let mut offsets: Vec<Vec<u32>> = vec![Vec::new(); levels.len()];
    let mut at = data_start;
    for i in (0..levels.len()).rev() {
        for t in &tiles[i] {
            offsets[i].push(
                u32::try_from(at)
                    .map_err(|_| GeometryError::BadExport("a GeoTIFF over 4 GiB".into()))?,
            );
            at += t.len();
        }
    }
    u32::try_from(at).map_err(|_| GeometryError::BadExport("a GeoTIFF over 4 GiB".into()))?;
    let mut out = Vec::with_capacity(at);
    out.extend_from_slice(b"II");
    out.extend_from_slice(&42u16.to_le_bytes());
    out.extend_from_slice(&8u32.to_le_bytes());
    for i in 0..levels.len() {
        debug_assert_eq!(out.len(), ifd_at[i]);
        let next = ifd_at.get(i + 1).map_or(0, |&n| n as u32);
        write_ifd(
            &mut out,
            &entries_of(i, std::mem::take(&mut offsets[i])),
            next,
        );
    }
    debug_assert_eq!(out.len(), data_start);
    for i in (0..levels.len()).rev() {
        for t in &tiles[i] {
            out.extend_from_slice(t);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dsm(width: usize, height: usize) -> Dsm {
        let mut heights_m = Vec::with_capacity(width * height);
        for r in 0..height {
            for c in 0..width {
                // A ramp, with a nodata notch in the north-west corner.
                heights_m.push(if r < 3 && c < 5 {
                    DSM_NODATA
                } else {
                    100.0 + 0.25 * c as f32 - 0.5 * r as f32
                });
            }
        }
        Dsm {
            west_m: 500_000.0,
            north_m: 4_000_000.0,
            cell_m: 0.5,
            width,
            height,
            heights_m,
        }
    }

    /// Read back by the `tiff` crate (an independent decoder): sizes, every pixel, the
    /// overviews' sizes, the georeferencing tags and the COG layout (IFDs before data,
    /// the full resolution's tiles last).
    #[test]
    fn the_tiff_crate_reads_back_every_level() {
        use tiff::decoder::{Decoder, DecodingResult};
        use tiff::tags::Tag;
        let d = dsm(600, 300);
        let bytes = encode_dsm(&d, Some(32610), "test DSM").expect("encodes");
        let mut dec = Decoder::new(std::io::Cursor::new(&bytes)).expect("a TIFF");
        assert_eq!(dec.dimensions().expect("dims"), (600, 300));
        match dec.read_image().expect("reads") {
            DecodingResult::F32(px) => assert_eq!(px, d.heights_m),
            other => panic!("not float32: {:?}", std::mem::discriminant(&other)),
        }
        let scale = dec.get_tag_f64_vec(Tag::ModelPixelScaleTag).expect("scale");
        assert_eq!(scale, vec![0.5, 0.5, 0.0]);
        let tie = dec
            .get_tag_f64_vec(Tag::ModelTiepointTag)
            .expect("tiepoint");
        assert_eq!(tie, vec![0.0, 0.0, 0.0, 500_000.0, 4_000_000.0, 0.0]);
        let keys = dec
            .get_tag_u16_vec(Tag::GeoKeyDirectoryTag)
            .expect("geokeys");
        assert_eq!(&keys[12..16], &[3072, 0, 1, 32610]);
        assert_eq!(
            dec.get_tag_ascii_string(Tag::GdalNodata).expect("nodata"),
            "-9999"
        );
        let main_offsets = dec.get_tag_u32_vec(Tag::TileOffsets).expect("offsets");
        assert!(dec.more_images());
        dec.next_image().expect("overview");
        assert_eq!(dec.dimensions().expect("dims"), (300, 150));
        let ovr_offsets = dec.get_tag_u32_vec(Tag::TileOffsets).expect("offsets");
        assert!(
            ovr_offsets.iter().max() < main_offsets.iter().min(),
            "overview data first"
        );
        match dec.read_image().expect("reads") {
            DecodingResult::F32(px) => {
                // The notch's 2 x 2 blocks: all nodata stays nodata, a mixed one is the
                // mean of its valid pixels.
                assert_eq!(px[0], DSM_NODATA);
                let want = (f64::from(d.heights_m[2 * 600 + 5])
                    + f64::from(d.heights_m[3 * 600 + 4])
                    + f64::from(d.heights_m[3 * 600 + 5]))
                    / 3.0;
                assert!(
                    (f64::from(px[300 + 2]) - want).abs() < 1e-4,
                    "{} vs {want}",
                    px[302]
                );
            }
            _ => panic!("not float32"),
        }
        // 300 pixels are still more than a tile: one more, 150 x 75, with the first data.
        assert!(dec.more_images());
        dec.next_image().expect("second overview");
        assert_eq!(dec.dimensions().expect("dims"), (150, 75));
        let last_offsets = dec.get_tag_u32_vec(Tag::TileOffsets).expect("offsets");
        assert!(last_offsets.iter().max() < ovr_offsets.iter().min());
        assert!(!dec.more_images());
        // Every IFD lies before the first tile (3 IFDs of about 200 bytes each).
        let first = *last_offsets.iter().min().expect("a tile") as usize;
        assert!((400..2048).contains(&first), "{first}");
    }

    #[test]
    fn a_one_tile_dsm_has_no_overviews_and_a_local_one_no_crs() {
        use tiff::decoder::Decoder;
        use tiff::tags::Tag;
        let bytes = encode_dsm(&dsm(10, 7), None, "local").expect("encodes");
        let mut dec = Decoder::new(std::io::Cursor::new(&bytes)).expect("a TIFF");
        assert_eq!(dec.dimensions().expect("dims"), (10, 7));
        assert!(
            dec.find_tag(Tag::GeoKeyDirectoryTag)
                .expect("tags")
                .is_none()
        );
        assert!(!dec.more_images());
        let mut bad = dsm(10, 7);
        bad.heights_m.pop();
        assert!(encode_dsm(&bad, None, "").is_err());
    }
}
