//! Minimal `.npy` (NumPy format 1.0) writer and reader for little-endian `f32`, `i32` and
//! `u16` arrays: the exchange format between `terrainmesh dataset export-training`, the
//! PyTorch trainer and the numerics fixtures.

use crate::DatasetError;
use std::io::Write;
use std::path::Path;

/// An element type `.npy` can hold here.
pub trait NpyElement: Copy {
    /// NumPy dtype string, e.g. `<f4`.
    const DESCR: &'static str;
    fn write_le(self, out: &mut Vec<u8>);
    fn read_le(bytes: &[u8]) -> Self;
    const SIZE: usize;
}

macro_rules! npy_element {
    ($t:ty, $descr:literal) => {
        impl NpyElement for $t {
            const DESCR: &'static str = $descr;
            const SIZE: usize = std::mem::size_of::<$t>();
            fn write_le(self, out: &mut Vec<u8>) {
                out.extend_from_slice(&self.to_le_bytes());
            }
            fn read_le(b: &[u8]) -> Self {
                let mut a = [0u8; std::mem::size_of::<$t>()];
                a.copy_from_slice(&b[..std::mem::size_of::<$t>()]);
                <$t>::from_le_bytes(a)
            }
        }
    };
}

npy_element!(f32, "<f4");
npy_element!(i32, "<i4");
npy_element!(u16, "<u2");

fn io_err(path: &Path, e: impl std::fmt::Display) -> DatasetError {
    DatasetError::Image {
        path: path.to_path_buf(),
        reason: e.to_string(),
    }
}

/// Writes `data` (row-major, C order) with `shape`.
pub fn write_npy<T: NpyElement>(
    path: &Path,
    shape: &[usize],
    data: &[T],
) -> Result<(), DatasetError> {
    let count: usize = shape.iter().product();
    if count != data.len() {
        return Err(io_err(
            path,
            format!("shape {shape:?} holds {count} values, got {}", data.len()),
        ));
    }
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_txt = match dims.len() {
        1 => format!("({},)", dims[0]),
        _ => format!("({})", dims.join(", ")),
    };
    let mut header = format!(
        "{{'descr': '{}', 'fortran_order': False, 'shape': {}, }}",
        T::DESCR,
        shape_txt
    );
    // Magic (6) + version (2) + length (2) + header + '\n' is a multiple of 64.
    let pad = (64 - (10 + header.len() + 1) % 64) % 64;
    header.push_str(&" ".repeat(pad));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len() * T::SIZE);
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in data {
        v.write_le(&mut out);
    }
    let mut f = std::fs::File::create(path).map_err(|e| DatasetError::io(path, e))?;
    f.write_all(&out).map_err(|e| DatasetError::io(path, e))
}

/// Reads an array written by [`write_npy`] (or by NumPy with the same dtype, C order);
/// returns its shape and values.
pub fn read_npy<T: NpyElement>(path: &Path) -> Result<(Vec<usize>, Vec<T>), DatasetError> {
    let bytes = std::fs::read(path).map_err(|e| DatasetError::io(path, e))?;
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(io_err(path, "not a .npy file"));
    }
    let (hlen, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        v => return Err(io_err(path, format!("unsupported .npy version {v}"))),
    };
    let header = bytes
        .get(start..start + hlen)
        .and_then(|h| std::str::from_utf8(h).ok())
        .ok_or_else(|| io_err(path, "truncated header"))?;
    if !header.contains(&format!("'descr': '{}'", T::DESCR)) {
        return Err(io_err(path, format!("dtype is not {}: {header}", T::DESCR)));
    }
    if header.contains("'fortran_order': True") {
        return Err(io_err(path, "Fortran order is not supported"));
    }
    let shape_txt = header
        .split("'shape':")
        .nth(1)
        .and_then(|s| s.split(')').next())
        .map(|s| s.trim().trim_start_matches('('))
        .ok_or_else(|| io_err(path, "no shape in the header"))?;
    let shape: Vec<usize> = shape_txt
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>().map_err(|e| io_err(path, e)))
        .collect::<Result<_, _>>()?;
    let count: usize = shape.iter().product();
    let body = &bytes[start + hlen..];
    if body.len() != count * T::SIZE {
        return Err(io_err(
            path,
            format!("{} data bytes for shape {shape:?}", body.len()),
        ));
    }
    let data = body.chunks_exact(T::SIZE).map(T::read_le).collect();
    Ok((shape, data))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_alignment() {
        let dir = std::env::temp_dir().join(format!("npy-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let p = dir.join("a.npy");
        let data: Vec<f32> = (0..24).map(|i| i as f32 * 0.5).collect();
        write_npy(&p, &[2, 3, 4], &data).expect("write");
        let bytes = std::fs::read(&p).expect("read");
        let hlen = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        assert_eq!((10 + hlen) % 64, 0);
        assert_eq!(bytes.len(), 10 + hlen + 24 * 4);
        let (shape, back) = read_npy::<f32>(&p).expect("read back");
        assert_eq!(shape, vec![2, 3, 4]);
        assert_eq!(back, data);
        assert!(read_npy::<u16>(&p).is_err());
        write_npy(&p, &[3], &[1u16, 2, 3]).expect("write 1-d");
        assert_eq!(read_npy::<u16>(&p).expect("1-d").0, vec![3]);
        assert!(write_npy(&p, &[2, 2], &[1i32]).is_err());
        std::fs::remove_dir_all(&dir).ok();
    }
}
