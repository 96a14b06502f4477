//! NumPy `.npy` (format 1.0) for little-endian `f32` arrays, as TartanAir stores depth.

use super::text::FormatError;
use std::io::Write;
use std::path::Path;

/// Writes a C-order `f32` array of the given shape.
///
/// # Errors
/// [`FormatError::Io`] on write failure; [`FormatError::File`] if `data` does not match `shape`.
pub fn write_npy_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<(), FormatError> {
    if shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d)) != Some(data.len()) {
        return Err(FormatError::file(
            path,
            "array length does not match its shape",
        ));
    }
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_str = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape_str}, }}");
    // magic(6) + version(2) + len(2) + header + '\n' must be a multiple of 64.
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut buf = Vec::with_capacity(10 + header.len() + 4 * data.len());
    buf.extend_from_slice(b"\x93NUMPY\x01\x00");
    buf.extend_from_slice(&(header.len() as u16).to_le_bytes());
    buf.extend_from_slice(header.as_bytes());
    for v in data {
        buf.extend_from_slice(&v.to_le_bytes());
    }
    let mut f = super::text::create_file(path)?;
    f.write_all(&buf).map_err(|e| FormatError::io(path, e))
}

/// Reads a C-order little-endian `f32` array; returns `(shape, data)`.
///
/// # Errors
/// [`FormatError::File`] for a bad magic, an unsupported dtype or order, or a truncated file.
pub fn read_npy_f32(path: &Path) -> Result<(Vec<usize>, Vec<f32>), FormatError> {
    let bytes = std::fs::read(path).map_err(|e| FormatError::io(path, e))?;
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(FormatError::file(path, "not a .npy file (bad magic)"));
    }
    let (hlen, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        v => {
            return Err(FormatError::file(
                path,
                format!("unsupported .npy version {v}"),
            ));
        }
    };
    let header = bytes
        .get(start..start + hlen)
        .and_then(|h| std::str::from_utf8(h).ok())
        .ok_or_else(|| FormatError::file(path, "truncated or non-text .npy header"))?;
    if !header.contains("'descr': '<f4'") {
        return Err(FormatError::file(
            path,
            format!("only '<f4' arrays are supported: {header}"),
        ));
    }
    if header.contains("'fortran_order': True") {
        return Err(FormatError::file(
            path,
            "Fortran-order arrays are not supported",
        ));
    }
    let shape_str = header
        .split("'shape':")
        .nth(1)
        .and_then(|s| s.split(')').next())
        .map(|s| s.trim().trim_start_matches('('))
        .ok_or_else(|| FormatError::file(path, "no shape in .npy header"))?;
    let shape = shape_str
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>())
        .collect::<Result<Vec<_>, _>>()
        .map_err(|_| FormatError::file(path, format!("bad shape '{shape_str}'")))?;
    // A crafted shape must not wrap: the byte count is computed with checked arithmetic.
    let nbytes = shape
        .iter()
        .try_fold(4usize, |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| {
            FormatError::file(
                path,
                format!("shape {shape:?} is too large (its byte count overflows)"),
            )
        })?;
    let body = &bytes[start + hlen..];
    if body.len() < nbytes {
        return Err(FormatError::file(
            path,
            format!(
                "truncated: shape {shape:?} needs {nbytes} bytes, found {}",
                body.len()
            ),
        ));
    }
    let data = body[..nbytes]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    Ok((shape, data))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn npy_with_header(header: &str, body: &[u8]) -> Vec<u8> {
        let mut buf = b"\x93NUMPY\x01\x00".to_vec();
        buf.extend_from_slice(&(header.len() as u16).to_le_bytes());
        buf.extend_from_slice(header.as_bytes());
        buf.extend_from_slice(body);
        buf
    }

    #[test]
    fn overflowing_shape_is_an_error_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("huge.npy");
        // 2^32 * 2^32 * 4 bytes wraps a u64 product to 0: must be refused, not read as empty.
        let header =
            "{'descr': '<f4', 'fortran_order': False, 'shape': (4294967296, 4294967296), }\n";
        std::fs::write(&path, npy_with_header(header, &[])).unwrap();
        let e = read_npy_f32(&path).unwrap_err().to_string();
        assert!(e.contains("huge.npy") && e.contains("too large"), "{e}");
    }

    #[test]
    fn round_trip_and_truncation() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub/a.npy");
        let data: Vec<f32> = (0..6).map(|i| i as f32 * 0.5).collect();
        write_npy_f32(&path, &[2, 3], &data).unwrap();
        let (shape, back) = read_npy_f32(&path).unwrap();
        assert_eq!(shape, vec![2, 3]);
        assert_eq!(back, data);
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 1]).unwrap();
        let e = read_npy_f32(&path).unwrap_err().to_string();
        assert!(e.contains("needs 24 bytes, found 23"), "{e}");
    }
}
