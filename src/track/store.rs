//! Trained tracker files: save and load G, x_ref, b0, the configuration and the model hash.
//!
//! Layout (version 1): the ASCII line `facetrack-trained-model\n`, a little-endian `u32`
//! format version, a `u64` header length, that many bytes of JSON header
//! ([`Header`]), then for each SFI its `G` (p×n `f32`, row-major) and `x_ref` (n `f32`),
//! little-endian. Every length in the header is checked against the model's templates and
//! against the file's size before anything is read.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::{TrackError, Tracker, TrackerConfig, TrainedSfi};
use crate::cca::LinearMap;
use crate::model::{Camera, FaceModel, State};
use crate::warp::Template;

const MAGIC: &[u8] = b"facetrack-trained-model\n";
/// The format version this build writes and reads.
pub const FORMAT_VERSION: u32 = 1;

/// Errors saving or loading a trained tracker.
#[derive(Debug, Error)]
pub enum StoreError {
    /// File system error.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// Not a trained model file, or a damaged one.
    #[error(
        "{path}: {message}; give a file written by `facetrack track --save-model` (or save \
         it again)"
    )]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong and what to do.
        message: String,
    },
    /// Written by another format version.
    #[error("{path}: trained model format version {found}, this facetrack reads version {FORMAT_VERSION}: retrain it (facetrack track --save-model)")]
    Version {
        /// The file.
        path: PathBuf,
        /// The version found.
        found: u32,
    },
    /// Trained with another model file.
    #[error("{path}: trained with the Candide model whose SHA-256 is {trained}, but the model in use ({model_path}) has {current}: use the same model file or retrain")]
    ModelMismatch {
        /// The file.
        path: PathBuf,
        /// Hash recorded in the file.
        trained: String,
        /// Hash of the model in use.
        current: String,
        /// The model in use.
        model_path: String,
    },
    /// The stored parts do not make a valid tracker.
    #[error("{path}: {source}")]
    Tracker {
        /// The file.
        path: PathBuf,
        /// The tracker error.
        #[source]
        source: TrackError,
    },
}

/// Per-SFI header entry.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SfiHeader {
    /// SFI name.
    pub name: String,
    /// Patch length n.
    pub n: usize,
    /// Corrected parameters p.
    pub p: usize,
    /// CCA rank kept.
    pub rank: usize,
    /// Canonical correlations.
    pub correlations: Vec<f64>,
}

/// The JSON header.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Header {
    /// SHA-256 of the Candide model file used for training.
    pub model_sha256: String,
    /// Tracker configuration.
    pub config: TrackerConfig,
    /// Initial state b0.
    pub b0: State,
    /// Shape unit values.
    pub shape_units: Vec<f64>,
    /// Camera.
    pub camera: Camera,
    /// SFIs, in the order of the payload.
    pub sfis: Vec<SfiHeader>,
}

/// Saves a trained tracker (its current references) to `path`.
pub fn save(tracker: &Tracker, path: &Path) -> Result<(), StoreError> {
    let header = Header {
        model_sha256: tracker.model().sha256.clone(),
        config: tracker.config().clone(),
        b0: *tracker.b0(),
        shape_units: tracker.shape_units().to_vec(),
        camera: *tracker.camera(),
        sfis: tracker
            .sfis()
            .iter()
            .map(|s| SfiHeader {
                name: s.template.spec().name.clone(),
                n: s.template.len(),
                p: s.params.len(),
                rank: s.g.rank,
                correlations: s.g.correlations.clone(),
            })
            .collect(),
    };
    let json = serde_json::to_vec(&header).map_err(|e| StoreError::Format {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    let mut bytes = Vec::new();
    bytes.extend_from_slice(MAGIC);
    bytes.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    bytes.extend_from_slice(&(json.len() as u64).to_le_bytes());
    bytes.extend_from_slice(&json);
    for s in tracker.sfis() {
        for v in s.g.gt.iter().chain(&s.x_ref) {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
    }
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, &bytes)
        .and_then(|_| std::fs::rename(&tmp, path))
        .map_err(|source| StoreError::Io {
            path: path.to_path_buf(),
            source,
        })
}

/// Loads a trained tracker from `path` for `model`.
pub fn load(model: &FaceModel, path: &Path) -> Result<Tracker, StoreError> {
    let bytes = std::fs::read(path).map_err(|source| StoreError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let fmt = |message: String| StoreError::Format {
        path: path.to_path_buf(),
        message,
    };
    if !bytes.starts_with(MAGIC) {
        return Err(fmt(
            "not a facetrack trained model (missing the `facetrack-trained-model` signature)"
                .into(),
        ));
    }
    let mut pos = MAGIC.len();
    let take = |pos: &mut usize, n: usize| -> Result<&[u8], StoreError> {
        let end = pos
            .checked_add(n)
            .filter(|e| *e <= bytes.len())
            .ok_or_else(|| {
                fmt(format!(
                    "truncated: needs {} more bytes at offset {}, the file has {}",
                    n,
                    *pos,
                    bytes.len()
                ))
            })?;
        let s = &bytes[*pos..end];
        *pos = end;
        Ok(s)
    };
    let version = u32::from_le_bytes(take(&mut pos, 4)?.try_into().unwrap_or([0; 4]));
    if version != FORMAT_VERSION {
        return Err(StoreError::Version {
            path: path.to_path_buf(),
            found: version,
        });
    }
    let hlen = u64::from_le_bytes(take(&mut pos, 8)?.try_into().unwrap_or([0; 8]));
    let hlen = usize::try_from(hlen).map_err(|_| fmt("header length too large".into()))?;
    let header: Header = serde_json::from_slice(take(&mut pos, hlen)?)
        .map_err(|e| fmt(format!("bad header: {e}")))?;
    if header.model_sha256 != model.sha256 {
        return Err(StoreError::ModelMismatch {
            path: path.to_path_buf(),
            trained: header.model_sha256,
            current: model.sha256.clone(),
            model_path: model.source.clone(),
        });
    }
    if header.sfis.len() != header.config.sfis.len() {
        return Err(fmt(format!(
            "header lists {} SFIs but the configuration has {}",
            header.sfis.len(),
            header.config.sfis.len()
        )));
    }
    let mut sfis = Vec::new();
    for (h, sc) in header.sfis.iter().zip(&header.config.sfis) {
        let template = Template::new(model, &sc.spec).map_err(|e| fmt(e.to_string()))?;
        if h.n != template.len() || h.p != sc.params.len() {
            return Err(fmt(format!(
                "SFI `{}` claims n = {}, p = {} but the model's template has n = {} and the configuration p = {}",
                h.name,
                h.n,
                h.p,
                template.len(),
                sc.params.len()
            )));
        }
        let count =
            h.n.checked_mul(h.p + 1)
                .and_then(|c| c.checked_mul(4))
                .ok_or_else(|| fmt("sizes overflow".into()))?;
        let raw = take(&mut pos, count)?;
        let floats: Vec<f32> = raw
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        if floats.iter().any(|v| !v.is_finite()) {
            return Err(fmt(format!("SFI `{}` holds non-finite values", h.name)));
        }
        let (gt, x_ref) = floats.split_at(h.n * h.p);
        sfis.push(TrainedSfi {
            template,
            params: sc.params.clone(),
            g: LinearMap {
                n_inputs: h.n,
                n_outputs: h.p,
                gt: gt.to_vec(),
                rank: h.rank,
                correlations: h.correlations.clone(),
            },
            x_ref: x_ref.to_vec(),
        });
    }
    if pos != bytes.len() {
        return Err(fmt(format!(
            "{} unexpected bytes after the last SFI",
            bytes.len() - pos
        )));
    }
    Tracker::from_parts(
        model,
        &header.shape_units,
        header.camera,
        header.config,
        header.b0,
        sfis,
    )
    .map_err(|source| StoreError::Tracker {
        path: path.to_path_buf(),
        source,
    })
}
