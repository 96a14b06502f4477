//! Helpers shared by the fuzz targets: the fuzz input as a file (most flowloop readers take a
//! path, and their errors must name it), and the checks every reader promises.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// A folder for this process's files (on tmpfs when there is one).
pub fn scratch() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let base = if Path::new("/dev/shm").is_dir() {
            PathBuf::from("/dev/shm")
        } else {
            std::env::temp_dir()
        };
        let dir = base.join(format!("flowloop-fuzz-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("create the scratch folder");
        dir
    })
}

/// Writes `data` to `name` in the scratch folder and returns its path.
pub fn file(name: &str, data: &[u8]) -> PathBuf {
    let p = scratch().join(name);
    std::fs::write(&p, data).expect("write the fuzz input");
    p
}

/// An error of a reader must name the file it read (the file name is enough: the message
/// also gives the line or byte offset where it applies).
pub fn assert_names(err: &dyn std::fmt::Display, path: &Path) {
    let msg = err.to_string();
    let name = path
        .file_name()
        .and_then(|n| n.to_str())
        .expect("a file name");
    assert!(msg.contains(name), "error does not name {name}: {msg}");
}

/// Two floats equal up to the relative precision a text writer keeps.
pub fn close(a: f64, b: f64, rel: f64) -> bool {
    (a - b).abs() <= rel * a.abs().max(b.abs()).max(1.0)
}
