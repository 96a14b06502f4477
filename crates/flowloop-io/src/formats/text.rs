//! Line-oriented parsing of whitespace-separated numbers with precise error locations.

use std::path::{Path, PathBuf};

/// An error in a file, with its location.
#[derive(Debug, thiserror::Error)]
pub enum FormatError {
    /// The file could not be opened, read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// A line could not be parsed.
    #[error("{path}:{line}: {message}")]
    Line {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// The file as a whole is malformed (bad header, truncated, empty).
    #[error("{path}: {message}")]
    File {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

impl FormatError {
    /// An I/O error on `path`.
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        Self::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    /// An error at `line` (1-based) of `path`.
    pub fn line(path: &Path, line: usize, message: impl Into<String>) -> Self {
        Self::Line {
            path: path.to_path_buf(),
            line,
            message: message.into(),
        }
    }

    /// An error about `path` as a whole.
    pub fn file(path: &Path, message: impl Into<String>) -> Self {
        Self::File {
            path: path.to_path_buf(),
            message: message.into(),
        }
    }
}

/// Creates the missing parent folders of a file about to be written (`out/demo.txt` creates
/// `out/`), so that every writer accepts a path into a folder that does not exist yet.
///
/// # Errors
/// [`FormatError::Io`] naming the folder that could not be created.
pub fn create_parent_dirs(path: &Path) -> Result<(), FormatError> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| FormatError::io(dir, e))?;
    }
    Ok(())
}

/// Creates (truncates) `path` for writing after creating its missing parent folders.
///
/// # Errors
/// [`FormatError::Io`] naming the folder or the file.
pub fn create_file(path: &Path) -> Result<std::fs::File, FormatError> {
    create_parent_dirs(path)?;
    std::fs::File::create(path).map_err(|e| FormatError::io(path, e))
}

/// Reads `path` and yields `(line_number, trimmed_line)` for every line that is not empty and does
/// not start with `#`. Line numbers are 1-based.
///
/// # Errors
/// [`FormatError::Io`] if the file cannot be read; [`FormatError::Line`] if it is not UTF-8.
pub fn data_lines(path: &Path) -> Result<Vec<(usize, String)>, FormatError> {
    let bytes = std::fs::read(path).map_err(|e| FormatError::io(path, e))?;
    let mut out = Vec::new();
    for (i, raw) in bytes.split(|&b| b == b'\n').enumerate() {
        let line = std::str::from_utf8(raw)
            .map_err(|_| FormatError::line(path, i + 1, "line is not valid UTF-8"))?
            .trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        out.push((i + 1, line.to_string()));
    }
    Ok(out)
}

/// Parses the whitespace- or comma-separated numbers of one line, requiring `expected` of them
/// when given, and rejecting NaN and infinities.
///
/// # Errors
/// [`FormatError::Line`] naming the offending token or count.
pub fn parse_floats(
    path: &Path,
    line_no: usize,
    line: &str,
    expected: Option<usize>,
) -> Result<Vec<f64>, FormatError> {
    let mut vals = Vec::with_capacity(expected.unwrap_or(8));
    for tok in line
        .split(|c: char| c.is_whitespace() || c == ',')
        .filter(|t| !t.is_empty())
    {
        let v: f64 = tok
            .parse()
            .map_err(|_| FormatError::line(path, line_no, format!("'{tok}' is not a number")))?;
        if !v.is_finite() {
            return Err(FormatError::line(
                path,
                line_no,
                format!("non-finite value '{tok}'"),
            ));
        }
        vals.push(v);
    }
    if let Some(n) = expected
        && vals.len() != n
    {
        return Err(FormatError::line(
            path,
            line_no,
            format!("expected {n} numbers, found {}", vals.len()),
        ));
    }
    Ok(vals)
}
