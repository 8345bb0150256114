//! The stage logic, independent of the transport: each stage is a struct whose methods
//! take the messages of its input ports and return those of its output ports. The
//! in-process runner ([`super::inprocess`]) and the multi-process one call the same
//! methods; the numerical work is always the tracker's own ([`Tracker::train_sfi`],
//! [`Tracker::refine_sfi`], [`Tracker::refine_sfi_with`], [`Tracker::finish_frame`],
//! [`Tracker::set_reference`], [`Template::warp`]).
//!
//! | stage | input → output |
//! | --- | --- |
//! | [`Capture`] | video file → [`FrameRef`] (gray, seq, capture time) |
//! | [`PatchWarp`] | request [`StateMsg`] + [`FrameRef`] → [`Patch`] |
//! | [`CcaStage`] | [`StateMsg`] + ([`FrameRef`] fused, or [`Patch`]es) + [`RefUpdate`] → [`StateMsg`] |
//! | [`ReferenceUpdate`] | [`StateMsg`] + [`FrameRef`] → [`FinalStateMsg`], [`RefUpdate`]s, seed [`StateMsg`] |
//!
//! The sink's writer and stage are in [`super::sink`] (a [`super::stage::Stage`]).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use thiserror::Error;

use super::messages::{
    format_code, frame_view, status_code, validate_patch, validate_ref_update, FinalStateMsg,
    FrameHeader, MessageError, PatchHeader, PatchMsg, RefUpdateHeader, StateMsg, LINEAGE_CAPTURE,
    LINEAGE_FINAL, LINEAGE_SEED, LINEAGE_SFI, N_LINEAGE, N_SFI,
};
use crate::app::session::{FrameOutcome, Session, SessionOptions};
use crate::frame::{Frame, FrameView};
use crate::io::init::Init;
use crate::io::states_csv::{CsvError, Status};
use crate::model::{Camera, FaceModel, ModelError, State, N_VERTICES};
use crate::track::{TrackError, Tracker, TrackerConfig, TrainedSfi};
use crate::video::{VideoError, VideoReader};
use crate::warp::{Template, WarpError};

/// Errors of the stage logic (the runner adds the stage's name).
#[derive(Debug, Error)]
pub enum StageError {
    /// The video could not be opened or decoded.
    #[error(transparent)]
    Video(#[from] VideoError),
    /// The tracker failed.
    #[error(transparent)]
    Track(#[from] TrackError),
    /// A warp failed.
    #[error(transparent)]
    Warp(#[from] WarpError),
    /// The model file could not be loaded.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// Writing states.csv failed.
    #[error(transparent)]
    Csv(#[from] CsvError),
    /// A message was malformed.
    #[error(transparent)]
    Message(#[from] MessageError),
    /// A trained-model file could not be loaded (boxed: the error is large).
    #[error(transparent)]
    Store(Box<crate::track::store::StoreError>),
    /// A file could not be written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// Messages arrived out of the protocol's order.
    #[error("protocol: {0}")]
    Protocol(String),
    /// The 68-point landmark model could not be loaded (names the file and the package).
    #[error(transparent)]
    Landmarks(#[from] crate::landmarks::LandmarkError),
    /// A landmark check failed.
    #[error(transparent)]
    Correct(#[from] crate::track::correct::CorrectError),
    /// The session (loss judgement, face search, training on a found face) failed.
    #[error(transparent)]
    Session(Box<crate::app::AppError>),
}

impl From<crate::track::store::StoreError> for StageError {
    fn from(e: crate::track::store::StoreError) -> Self {
        StageError::Store(Box::new(e))
    }
}

/// A frame in process: its header and the shared pixels.
#[derive(Debug, Clone)]
pub struct FrameRef {
    /// The header (what would travel over shared memory).
    pub header: FrameHeader,
    /// The pixels.
    pub frame: Arc<Frame>,
}

impl FrameRef {
    /// Wraps `frame` as frame `seq` of run `run_id`, captured at `t_capture_ns`.
    pub fn new(run_id: u64, seq: u64, t_capture_ns: u64, frame: Frame) -> Self {
        let header = FrameHeader {
            run_id,
            seq,
            t_capture_ns,
            width: frame.width as u32,
            height: frame.height as u32,
            stride: frame.stride as u32,
            format: format_code(frame.format),
            payload_len: frame.data.len() as u64,
        };
        Self {
            header,
            frame: Arc::new(frame),
        }
    }

    /// A view checked against the header ([`frame_view`]).
    pub fn view(&self) -> Result<FrameView<'_>, MessageError> {
        frame_view(&self.header, &self.frame.data)
    }
}

/// Anything that carries a frame to a stage: its header and its pixel bytes. In process a
/// [`FrameRef`]; between processes the shared-memory sample itself
/// ([`super::ipc::Frame`]), read in place.
pub trait FrameInput {
    /// The header (never trusted: [`FrameInput::checked_view`] checks it).
    fn frame_header(&self) -> &FrameHeader;
    /// The pixel bytes that arrived.
    fn payload(&self) -> &[u8];
    /// A view checked against the header ([`frame_view`]).
    fn checked_view(&self) -> Result<FrameView<'_>, MessageError> {
        frame_view(self.frame_header(), self.payload())
    }
    /// The frame as pixels that outlive the message, its header checked: in process the
    /// same shared pixels (no copy), between processes a packed copy of the
    /// shared-memory sample.
    fn to_shared(&self) -> Result<Arc<Frame>, MessageError>;
    /// [`FrameInput::checked_view`] of the frame that `what()` (e.g. "state 12", built
    /// only on a mismatch) needs, which must be frame `seq`.
    fn view_for(&self, seq: u64, what: impl FnOnce() -> String) -> Result<FrameView<'_>, StageError>
    where
        Self: Sized,
    {
        let got = self.frame_header().seq;
        if got != seq {
            return Err(StageError::Protocol(format!(
                "{} given frame {got}",
                what()
            )));
        }
        Ok(self.checked_view()?)
    }
}

impl FrameInput for FrameRef {
    fn frame_header(&self) -> &FrameHeader {
        &self.header
    }
    fn payload(&self) -> &[u8] {
        &self.frame.data
    }
    fn to_shared(&self) -> Result<Arc<Frame>, MessageError> {
        self.checked_view()?;
        Ok(self.frame.clone())
    }
}

impl FrameInput for super::ipc::Frame {
    fn frame_header(&self) -> &FrameHeader {
        self.header()
    }
    fn payload(&self) -> &[u8] {
        self.bytes()
    }
    fn to_shared(&self) -> Result<Arc<Frame>, MessageError> {
        Ok(Arc::new(self.checked_view()?.to_owned_frame()))
    }
}

/// Anything that carries a patch: in process a [`Patch`], between processes a
/// [`PatchMsg`].
pub trait PatchInput {
    /// The header.
    fn patch_header(&self) -> &PatchHeader;
    /// The values that arrived (for a fixed-size message, checked against its capacity).
    fn patch_values(&self) -> Result<&[f32], MessageError>;
}

impl PatchInput for Patch {
    fn patch_header(&self) -> &PatchHeader {
        &self.header
    }
    fn patch_values(&self) -> Result<&[f32], MessageError> {
        Ok(&self.data)
    }
}

impl PatchInput for PatchMsg {
    fn patch_header(&self) -> &PatchHeader {
        &self.header
    }
    fn patch_values(&self) -> Result<&[f32], MessageError> {
        self.values()
    }
}

impl<P: PatchInput> PatchInput for Box<P> {
    fn patch_header(&self) -> &PatchHeader {
        (**self).patch_header()
    }
    fn patch_values(&self) -> Result<&[f32], MessageError> {
        (**self).patch_values()
    }
}

/// A patch in process: header and shared values.
#[derive(Debug, Clone)]
pub struct Patch {
    /// The header.
    pub header: PatchHeader,
    /// The normalised patch.
    pub data: Arc<[f32]>,
}

/// A reference update in process: header and the shared new reference `x_ref`.
#[derive(Debug, Clone)]
pub struct RefUpdate {
    /// The header.
    pub header: RefUpdateHeader,
    /// The updated `x_ref` (empty for a lost frame).
    pub data: Arc<[f32]>,
}

/// The camera settings of a capture stage's `width`, `height` and `fps` (when any is
/// given; 0 leaves one as the camera has it).
pub fn camera_size(
    params: &std::collections::BTreeMap<String, crate::graph::Value>,
) -> Option<(usize, usize, f64)> {
    let int = |k: &str| {
        params
            .get(k)
            .and_then(|v| v.as_int())
            .map(|v| v.max(0) as usize)
    };
    let fps = params.get("fps").and_then(|v| v.as_f64());
    (int("width").is_some() || int("height").is_some() || fps.is_some()).then(|| {
        (
            int("width").unwrap_or(0),
            int("height").unwrap_or(0),
            fps.unwrap_or(0.0),
        )
    })
}

/// The capture's window, frames published but not yet back on `done`
/// ([`crate::graph::validate::max_in_flight`], which the frame services' queues are sized
/// from too).
pub fn max_in_flight(graph: &crate::graph::ValidGraph) -> u64 {
    crate::graph::validate::max_in_flight(&graph.stages)
}

/// The SFI index of a CCA kind (`pose-cca` 0, `upper-face-cca` 1, `mouth-cca` 2, with or
/// without `-fused`).
pub fn sfi_of_kind(kind: &str) -> Option<usize> {
    match kind.strip_suffix("-fused").unwrap_or(kind) {
        "pose-cca" => Some(0),
        "upper-face-cca" => Some(1),
        "mouth-cca" => Some(2),
        _ => None,
    }
}

/// What every model-side stage needs: the model, the person (init file) and the camera.
#[derive(Debug, Clone)]
pub struct Person {
    /// The Candide-3 model.
    pub model: FaceModel,
    /// The init file's contents.
    pub init: Init,
    /// The camera (the init's, or the default for the video size).
    pub camera: Camera,
}

impl Person {
    /// The person of `init`, with the camera for frames of `width`×`height` when the init
    /// file has none (as `facetrack track` does).
    pub fn new(model: FaceModel, init: Init, width: usize, height: usize) -> Self {
        let camera = init
            .camera
            .unwrap_or_else(|| Camera::for_image(width, height));
        Self {
            model,
            init,
            camera,
        }
    }

    /// The person of a tracker (its model, b0, shape units and camera), e.g. one
    /// fetched from [`Acquisitions`].
    pub fn of_tracker(t: &Tracker) -> Self {
        Self {
            model: t.model().clone(),
            init: Init::from_state(t.b0(), t.shape_units(), Some(*t.camera())),
            camera: *t.camera(),
        }
    }

    /// The init state b0.
    pub fn b0(&self) -> State {
        self.init.state()
    }

    /// A tracker over `sfis` (built from stored parts, no training).
    pub fn tracker(
        &self,
        config: TrackerConfig,
        sfis: Vec<TrainedSfi>,
    ) -> Result<Tracker, TrackError> {
        Tracker::from_parts(
            &self.model,
            &self.init.shape_units,
            self.camera,
            config,
            self.b0(),
            sfis,
        )
    }
}

/// Where reference-update leaves each tracker it trains on a face it found (a
/// re-acquisition), for the stages that track, warp and project with it: the CCA stages,
/// patch-warp and the sink. A state names its tracker by [`StateMsg::epoch`]; a stage
/// that meets a new epoch fetches that tracker before it handles the state. The tracker
/// is published before the first state of its epoch is sent, and never changes.
pub trait Acquisitions: Send + Sync {
    /// Publishes `tracker`, the tracker of `epoch`.
    fn publish(&self, epoch: u32, tracker: &Tracker) -> Result<(), StageError>;
    /// The tracker of `epoch`, for `model` (the fetching stage's model).
    fn fetch(&self, model: &FaceModel, epoch: u32) -> Result<Tracker, StageError>;
}

/// [`Acquisitions`] between processes: trained-model files ([`crate::track::store`],
/// written to a temporary name and renamed) `acquired-<epoch>.trained` in the run folder
/// (`/dev/shm`, memory). The file format's checks (version, model hash, sizes) apply to
/// what a stage reads.
#[derive(Debug, Clone)]
pub struct DirAcquisitions {
    dir: PathBuf,
}

impl DirAcquisitions {
    /// Acquisitions kept in folder `dir` (the run folder).
    pub fn new(dir: &Path) -> Self {
        Self {
            dir: dir.to_path_buf(),
        }
    }

    /// The file of `epoch`.
    pub fn path(&self, epoch: u32) -> PathBuf {
        self.dir.join(format!("acquired-{epoch}.trained"))
    }
}

impl Acquisitions for DirAcquisitions {
    fn publish(&self, epoch: u32, tracker: &Tracker) -> Result<(), StageError> {
        Ok(crate::track::store::save(tracker, &self.path(epoch))?)
    }

    fn fetch(&self, model: &FaceModel, epoch: u32) -> Result<Tracker, StageError> {
        let path = self.path(epoch);
        if !path.is_file() {
            return Err(StageError::Protocol(format!(
                "a state of tracker {epoch}, but reference-update has not published it ({} \
                 is missing)",
                path.display()
            )));
        }
        Ok(crate::track::store::load(model, &path)?)
    }
}

/// [`Acquisitions`] between the threads of one process (the in-process runner).
#[derive(Debug, Default)]
pub struct MemAcquisitions {
    trackers: std::sync::Mutex<std::collections::HashMap<u32, Tracker>>,
}

impl Acquisitions for MemAcquisitions {
    fn publish(&self, epoch: u32, tracker: &Tracker) -> Result<(), StageError> {
        self.trackers
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(epoch, tracker.clone());
        Ok(())
    }

    fn fetch(&self, _model: &FaceModel, epoch: u32) -> Result<Tracker, StageError> {
        self.trackers
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(&epoch)
            .cloned()
            .ok_or_else(|| {
                StageError::Protocol(format!(
                    "a state of tracker {epoch}, which reference-update has not published"
                ))
            })
    }
}

/// The tracker of the epoch a stage is at (a CCA stage's own SFI, or a projector),
/// following the states' epochs through `acquisitions`.
fn fetch_epoch(
    acquisitions: Option<&dyn Acquisitions>,
    model: &FaceModel,
    epoch: u32,
) -> Result<Tracker, StageError> {
    acquisitions
        .ok_or_else(|| {
            StageError::Protocol(format!(
                "a state of tracker {epoch} (a re-acquired face), but this stage has no way \
                 to fetch it: run the graph with `facetrack run`, which gives every stage the \
                 run folder"
            ))
        })?
        .fetch(model, epoch)
}

mod capture;
mod cca;
mod patch_warp;
mod reference_update;
pub use capture::{Capture, Pacing};
pub use cca::CcaStage;
pub use patch_warp::PatchWarp;
pub use reference_update::{FrameOutputs, FrameStep, ReferenceUpdate};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kinds_map_to_sfis() {
        assert_eq!(sfi_of_kind("pose-cca"), Some(0));
        assert_eq!(sfi_of_kind("upper-face-cca-fused"), Some(1));
        assert_eq!(sfi_of_kind("mouth-cca"), Some(2));
        assert_eq!(sfi_of_kind("sink"), None);
    }
}
