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

pub mod init;
pub mod pts;
pub mod states_csv;
