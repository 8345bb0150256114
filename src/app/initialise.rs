//! The state of frame 0, three ways (`--init auto|FILE.ron|FILE.pts`, and the CCA stages'
//! `init` parameter):
//!
//! - an init file (RON, [`crate::io::init`]): pose, animation, shape units, camera;
//! - 68 iBUG landmarks of frame 0 (`.pts`, or `.csv` with one `x,y` row per point):
//!   pose and shape units fitted by [`crate::fit::fit_landmarks`];
//! - `auto`: the largest face found by OpenCV's Haar cascades ([`crate::video::detect`]),
//!   its 68 landmarks predicted in the face box mapped to dlib's
//!   ([`crate::landmarks::LandmarkBox::from_haar`]), and pose, the 14 shape units and the
//!   animation parameters fitted to them ([`crate::fit::fit_landmarks`]): see
//!   [`detection_start`]. Only when that fit fails or is implausible, the eye-based b0
//!   of [`crate::fit::auto::auto_b0`] (frontal, its yaw refined by the face's mirror
//!   symmetry, neutral shape).
//!
//! Landmarks and `auto` use the default camera of the frame size (focal = width).

use std::path::{Path, PathBuf};

use thiserror::Error;

use crate::fit::auto::{auto_b0, Detection};
use crate::fit::{fit_landmarks, FitError, FitOptions};
use crate::frame::FrameView;
use crate::io::init::{Init, InitError};
use crate::io::pts::{read_pts, PtsError, N_PTS};
use crate::landmarks::{self, LandmarkBox, LandmarkError};
use crate::model::{Camera, FaceModel, State};
use crate::video::detect::{DetectError, FaceDetector};

/// Where the state of frame 0 comes from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum InitSource {
    /// Face and eye detection on frame 0.
    Auto,
    /// An init file (RON).
    File(PathBuf),
    /// 68 landmarks of frame 0 (`.pts` or `.csv`).
    Landmarks(PathBuf),
}

impl InitSource {
    /// Whether the tracker started from this source (or from a trained model, `trained`)
    /// has a shape that was given rather than fitted to frame 0's landmarks: an init
    /// file's, a trained model's ([`crate::app::session::SessionOptions::given_start_shape`]).
    pub fn gives_shape(&self, trained: bool) -> bool {
        trained || matches!(self, InitSource::File(_))
    }

    /// `auto`, a `.pts` / `.csv` landmark file, or an init file.
    pub fn parse(s: &str) -> Self {
        if s == "auto" {
            return InitSource::Auto;
        }
        let p = PathBuf::from(s);
        match p.extension().and_then(|e| e.to_str()) {
            Some("pts") | Some("csv") => InitSource::Landmarks(p),
            _ => InitSource::File(p),
        }
    }

    /// The file it names, if any.
    pub fn path(&self) -> Option<&Path> {
        match self {
            InitSource::Auto => None,
            InitSource::File(p) | InitSource::Landmarks(p) => Some(p),
        }
    }
}

impl std::fmt::Display for InitSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            InitSource::Auto => f.write_str("auto"),
            InitSource::File(p) | InitSource::Landmarks(p) => write!(f, "{}", p.display()),
        }
    }
}

/// Errors of [`initialise`].
#[derive(Debug, Error)]
pub enum InitialiseError {
    /// The init file is bad.
    #[error(transparent)]
    Init(#[from] InitError),
    /// The landmark file is bad.
    #[error(transparent)]
    Pts(#[from] PtsError),
    /// A landmark CSV is bad.
    #[error("{}: line {line}: {message}", path.display())]
    Csv {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// The landmark fit failed.
    #[error("{}: {source}", path.display())]
    Fit {
        /// The landmark file.
        path: PathBuf,
        /// Why.
        #[source]
        source: FitError,
    },
    /// The detector could not run.
    #[error(transparent)]
    Detect(#[from] DetectError),
    /// The landmark model could not be loaded.
    #[error(transparent)]
    Landmarks(#[from] LandmarkError),
    /// No face in frame 0.
    #[error(
        "{what}: no face found in frame 0; start the video on a frontal face, or give \
         --init FILE.ron (pose) or --init FILE.pts (68 landmarks of frame 0)"
    )]
    NoFace {
        /// The input.
        what: String,
    },
    /// The detection gave no usable state.
    #[error("{what}: the face found in frame 0 gives no initial state: {source}")]
    Coarse {
        /// The input.
        what: String,
        /// Why.
        #[source]
        source: FitError,
    },
}

/// Largest RMS reprojection error of the landmark fit, in Haar box widths, for the
/// landmarks to be trusted by [`detection_start`] (a plausibility guard: fits of faces
/// the landmarker found stay below 2% on the public clips, docs/landmarks.md).
pub const MAX_FIT_RMS_PER_BOX: f64 = 0.06;

/// Fit options of the landmark-fitted start: pose, the 14 shape units and the animation
/// parameters.
pub fn start_fit_options() -> FitOptions {
    FitOptions {
        fit_animation: true,
        ..FitOptions::default()
    }
}

/// Where tracking of a detected face starts.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectionStart {
    /// The state.
    pub state: State,
    /// The 14 shape units (empty: neutral).
    pub shape_units: Vec<f64>,
    /// `auto (landmarks)`, else `auto (eyes)` or `auto (face box)`.
    pub method: &'static str,
    /// RMS reprojection error of the landmark fit, pixels.
    pub fit_rms_px: Option<f64>,
}

/// The start of the face `det` found in `frame` (the initialisation's and the
/// re-acquisition's): dlib's 68 landmarks ([`landmarks::shared`]) in the Haar box mapped
/// to dlib's, fitted with [`start_fit_options`]; the eye-based [`auto_b0`] (neutral
/// shape) when the fit fails or its RMS error exceeds [`MAX_FIT_RMS_PER_BOX`]. Errors:
/// the landmark model cannot be loaded, or no start at all.
pub fn detection_start(
    model: &FaceModel,
    frame: &FrameView<'_>,
    det: &Detection,
    camera: &Camera,
) -> Result<DetectionStart, InitialiseError> {
    let sp = landmarks::shared()?;
    let pts = sp.predict(frame, &LandmarkBox::from_haar(det.face))?;
    match fit_landmarks(model, &pts, camera, &start_fit_options()) {
        Ok(fit) if fit.rms_px <= MAX_FIT_RMS_PER_BOX * det.face[2] => Ok(DetectionStart {
            state: fit.state,
            shape_units: fit.shape_units,
            method: "auto (landmarks)",
            fit_rms_px: Some(fit.rms_px),
        }),
        fitted => {
            tracing::info!(
                face = ?det.face,
                fit = ?fitted.map(|f| f.rms_px),
                "landmark fit failed or implausible; eye-based start"
            );
            let state =
                auto_b0(model, frame, det, camera).map_err(|source| InitialiseError::Coarse {
                    what: String::new(),
                    source,
                })?;
            Ok(DetectionStart {
                state,
                shape_units: Vec::new(),
                method: if det.eyes.is_some() {
                    "auto (eyes)"
                } else {
                    "auto (face box)"
                },
                fit_rms_px: None,
            })
        }
    }
}

/// How frame 0 was initialised.
#[derive(Debug, Clone, PartialEq)]
pub struct Initialised {
    /// The init (state, shape units, camera).
    pub init: Init,
    /// `file`, `landmarks`, `auto (landmarks)`, `auto (eyes)` or `auto (face box)`.
    pub method: &'static str,
    /// The detection, for `auto`.
    pub detection: Option<Detection>,
    /// RMS reprojection error of the landmark fit, pixels.
    pub fit_rms_px: Option<f64>,
}

/// Reads 68 landmarks: `.pts`, or `.csv` with one `x,y` row per point (a header row
/// without numbers is skipped).
pub fn read_landmarks(path: &Path) -> Result<Vec<[f64; 2]>, InitialiseError> {
    if path.extension().and_then(|e| e.to_str()) != Some("csv") {
        return Ok(read_pts(path)?);
    }
    let text = std::fs::read_to_string(path).map_err(|e| InitialiseError::Csv {
        path: path.to_path_buf(),
        line: 0,
        message: e.to_string(),
    })?;
    let mut pts = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let bad = |message: String| InitialiseError::Csv {
            path: path.to_path_buf(),
            line: i + 1,
            message,
        };
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        let nums: Vec<Option<f64>> = fields.iter().map(|f| f.parse().ok()).collect();
        if i == 0 && nums.iter().all(Option::is_none) {
            continue; // header
        }
        match nums[..] {
            [Some(x), Some(y)] if x.is_finite() && y.is_finite() => pts.push([x, y]),
            _ => {
                return Err(bad(format!(
                    "expected `x,y` (two finite numbers), got `{line}`"
                )))
            }
        }
    }
    if pts.len() != N_PTS {
        return Err(InitialiseError::Csv {
            path: path.to_path_buf(),
            line: text.lines().count(),
            message: format!("{} points, expected {N_PTS} (iBUG order)", pts.len()),
        });
    }
    Ok(pts)
}

/// The state of frame 0 of `what` (the input's name, for errors) from `source`.
pub fn initialise(
    source: &InitSource,
    model: &FaceModel,
    frame0: &FrameView<'_>,
    what: &str,
) -> Result<Initialised, InitialiseError> {
    let camera = Camera::for_image(frame0.width(), frame0.height());
    match source {
        InitSource::File(p) => Ok(Initialised {
            init: Init::read(p)?,
            method: "file",
            detection: None,
            fit_rms_px: None,
        }),
        InitSource::Landmarks(p) => {
            let pts = read_landmarks(p)?;
            let fit =
                fit_landmarks(model, &pts, &camera, &FitOptions::default()).map_err(|source| {
                    InitialiseError::Fit {
                        path: p.clone(),
                        source,
                    }
                })?;
            Ok(Initialised {
                init: Init::from_state(&fit.state, &fit.shape_units, None),
                method: "landmarks",
                detection: None,
                fit_rms_px: Some(fit.rms_px),
            })
        }
        InitSource::Auto => {
            let det =
                FaceDetector::new()?
                    .detect(frame0)?
                    .ok_or_else(|| InitialiseError::NoFace {
                        what: what.to_string(),
                    })?;
            let start = detection_start(model, frame0, &det, &camera).map_err(|e| match e {
                InitialiseError::Coarse { source, .. } => InitialiseError::Coarse {
                    what: what.to_string(),
                    source,
                },
                e => e,
            })?;
            Ok(Initialised {
                init: Init::from_state(&start.state, &start.shape_units, None),
                method: start.method,
                detection: Some(det),
                fit_rms_px: start.fit_rms_px,
            })
        }
    }
}
