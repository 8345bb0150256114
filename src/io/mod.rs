//! File input and output.
//!
//! - [`states_csv`]: the per-frame tracking output `states.csv` and the ground truth
//!   `gt.csv`, which share one CSV layout (angles in degrees, translations in model
//!   units, vertex positions in pixels).
//! - [`init`]: initialisation files (`init.ron`): b0, shape units and camera.
//! - [`pts`]: 68-point iBUG/menpo landmark files.

/// The folder of the sample media fetched by `tools/fetch-samples`: `FACETRACK_SAMPLES`
/// if set, else `samples/` in the current directory if it exists, else `samples/` beside
/// this crate's sources.
pub fn samples_dir() -> std::path::PathBuf {
    if let Some(d) = std::env::var_os("FACETRACK_SAMPLES") {
        return d.into();
    }
    let local = std::path::PathBuf::from("samples");
    if local.is_dir() {
        local
    } else {
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("samples")
    }
}

/// Where [`write_atomic`] writes before renaming: `DIR/.NAME.partial` for `DIR/NAME`.
pub fn partial_path(path: &std::path::Path) -> std::path::PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.partial"))
}

/// Writes `bytes` to `path` through a partial file renamed when complete, so that a file
/// under its final name is always whole (a report, a plot, a list of events). The error
/// is the OS's, for the caller to name the file.
pub fn write_atomic(path: &std::path::Path, bytes: &[u8]) -> std::io::Result<()> {
    let partial = partial_path(path);
    std::fs::write(&partial, bytes)?;
    std::fs::rename(&partial, path)
}

pub mod init;
pub mod pts;
pub mod states_csv;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_atomic_write_leaves_only_the_whole_file() {
        let dir = std::env::temp_dir().join(format!("ft-atomic-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("report.json");
        assert_eq!(partial_path(&path), dir.join(".report.json.partial"));
        write_atomic(&path, b"{}\n").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"{}\n");
        assert!(!partial_path(&path).exists());
        // Over an existing file: replaced whole.
        write_atomic(&path, b"[1]\n").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"[1]\n");
        // Into a missing folder: the OS error, nothing written.
        assert!(write_atomic(&dir.join("no/such/x.json"), b"x").is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
