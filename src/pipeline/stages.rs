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
    /// The header (never trusted: [`FrameInput::view`] checks it).
    fn frame_header(&self) -> &FrameHeader;
    /// The pixel bytes that arrived.
    fn payload(&self) -> &[u8];
    /// A view checked against the header ([`frame_view`]).
    fn checked_view(&self) -> Result<FrameView<'_>, MessageError> {
        frame_view(self.frame_header(), self.payload())
    }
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
}

impl FrameInput for super::ipc::Frame {
    fn frame_header(&self) -> &FrameHeader {
        self.header()
    }
    fn payload(&self) -> &[u8] {
        self.bytes()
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

/// How the capture stage paces frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pacing {
    /// The next frame as soon as the pipeline takes it.
    AsFastAsPossible,
    /// At the file's frame rate (frames are never dropped in process).
    Realtime,
}

/// The capture stage: decodes a video into gray frames with sequence numbers and
/// capture timestamps.
#[derive(Debug)]
pub struct Capture {
    reader: VideoReader,
    run_id: u64,
    seq: u64,
    max_frames: Option<u64>,
    pacing: Pacing,
    start: Option<Instant>,
    preloaded: Option<std::collections::VecDeque<Frame>>,
}

impl Capture {
    /// Opens `input`; at most `max_frames` frames (frame 0 included) will be produced.
    pub fn open(
        input: &Path,
        run_id: u64,
        max_frames: Option<u64>,
        pacing: Pacing,
    ) -> Result<Self, StageError> {
        Self::open_sized(input, run_id, max_frames, pacing, None)
    }

    /// [`Capture::open`]; a camera (`/dev/videoN`) is asked for `size` (width, height,
    /// fps) when given.
    pub fn open_sized(
        input: &Path,
        run_id: u64,
        max_frames: Option<u64>,
        pacing: Pacing,
        size: Option<(usize, usize, f64)>,
    ) -> Result<Self, StageError> {
        let reader = match crate::video::camera_index(&input.display().to_string()) {
            Some(i) => VideoReader::open_camera(input, i, size)?,
            None => VideoReader::open(input)?,
        };
        Ok(Self {
            reader,
            run_id,
            seq: 0,
            max_frames,
            pacing,
            start: None,
            preloaded: None,
        })
    }

    /// Decodes every frame (up to `max_frames`) now, so that [`Capture::next_frame`]
    /// then hands them out without decoding: benchmarks time the pipeline, not the
    /// decoder. Capture times are taken when a frame is handed out. Returns the count.
    pub fn preload(&mut self) -> Result<usize, StageError> {
        let mut frames = std::collections::VecDeque::new();
        while self.max_frames.is_none_or(|m| (frames.len() as u64) < m) {
            match self.reader.read_gray()? {
                Some(f) => frames.push_back(f),
                None => break,
            }
        }
        let n = frames.len();
        self.preloaded = Some(frames);
        Ok(n)
    }

    /// The next frame, `None` at the end of the input (or after `max_frames`).
    pub fn next_frame(&mut self) -> Result<Option<FrameRef>, StageError> {
        if self.max_frames.is_some_and(|m| self.seq >= m) {
            return Ok(None);
        }
        if self.pacing == Pacing::Realtime {
            let fps = self.reader.info().fps;
            let start = *self.start.get_or_insert_with(Instant::now);
            if fps > 0.0 {
                let due = start + Duration::from_secs_f64(self.seq as f64 / fps);
                if let Some(wait) = due.checked_duration_since(Instant::now()) {
                    std::thread::sleep(wait);
                }
            }
        }
        let next = match self.preloaded.as_mut() {
            Some(frames) => frames.pop_front(),
            None => self.reader.read_gray()?,
        };
        let Some(frame) = next else {
            return Ok(None);
        };
        let f = FrameRef::new(
            self.run_id,
            self.seq,
            super::messages::monotonic_ns(),
            frame,
        );
        self.seq += 1;
        Ok(Some(f))
    }

    /// Skips the first `n` frames (a restarted capture resumes where the run is): a file
    /// is decoded up to frame `n`, so the frames that follow are exactly the ones the
    /// first process would have sent; a camera is live, its next frame becomes frame `n`.
    /// Returns the frames skipped (fewer when the input ends first).
    pub fn skip(&mut self, n: u64) -> Result<u64, StageError> {
        if self.reader.is_camera() {
            self.seq = n;
            return Ok(n);
        }
        while self.seq < n {
            if self.reader.read_gray()?.is_none() {
                break;
            }
            self.seq += 1;
        }
        Ok(self.seq)
    }

    /// Whether [`Capture::preload`] was called.
    pub fn is_preloaded(&self) -> bool {
        self.preloaded.is_some()
    }

    /// Frames produced so far.
    pub fn frames(&self) -> u64 {
        self.seq
    }
}

/// A CCA stage: owns the trained SFI `k` (its G and x_ref) and runs its iterations on
/// (frame, state).
#[derive(Debug, Clone)]
pub struct CcaStage {
    sfi: usize,
    tracker: Tracker,
    run_id: u64,
    /// Frames whose reference update has been applied (0: the frame-0 reference).
    applied_through: u64,
    /// A restarted stage: the first reference update it gets (a full x_ref) may be of any
    /// later frame.
    rejoining: bool,
    /// The last state processed (duplicates sent again after a restart are dropped).
    last_state: Option<u64>,
    /// The tracker this stage's SFI belongs to ([`StateMsg::epoch`]).
    epoch: u32,
}

impl CcaStage {
    /// Trains SFI `k` of `config` alone on frame 0 at the person's b0 (what one stage
    /// process does at start; in process, the runner trains the three in parallel).
    pub fn train(
        k: usize,
        person: &Person,
        frame0: &FrameView<'_>,
        config: TrackerConfig,
        run_id: u64,
    ) -> Result<Self, StageError> {
        let trained = Tracker::train_sfi(
            &person.model,
            frame0,
            &person.b0(),
            &person.init.shape_units,
            person.camera,
            config.clone(),
            k,
        )?;
        Self::from_trained(k, person, config, trained, run_id)
    }

    /// Takes SFI `k` from the trained-model file `path` ([`crate::track::store`]) instead
    /// of training.
    pub fn load(
        k: usize,
        person: &Person,
        config: TrackerConfig,
        path: &Path,
        run_id: u64,
    ) -> Result<Self, StageError> {
        let trained = Self::stored_sfi(person, path, k)?;
        Self::from_trained(k, person, config, trained, run_id)
    }

    /// SFI `index` of the trained-model file `path`.
    fn stored_sfi(person: &Person, path: &Path, index: usize) -> Result<TrainedSfi, StageError> {
        let stored = crate::track::store::load(&person.model, path)?;
        stored.sfis().get(index).cloned().ok_or_else(|| {
            StageError::Protocol(format!(
                "{}: holds {} SFIs, SFI {index} wanted",
                path.display(),
                stored.sfis().len()
            ))
        })
    }

    /// A stage over an already trained SFI `k`.
    pub fn from_trained(
        k: usize,
        person: &Person,
        config: TrackerConfig,
        trained: TrainedSfi,
        run_id: u64,
    ) -> Result<Self, StageError> {
        if config.passes > 1 {
            return Err(StageError::Protocol(format!(
                "the pipeline runs each SFI once per frame; passes = {} is not supported",
                config.passes
            )));
        }
        Ok(Self {
            sfi: k,
            tracker: person.tracker(config, vec![trained])?,
            run_id,
            applied_through: 0,
            rejoining: false,
            last_state: None,
            epoch: 0,
        })
    }

    /// A stage over SFI `k` of `acquired`, the tracker of `epoch` (reference-update
    /// trained it on a face it found), about to process state `seq`, the first of the
    /// epoch it sees: a stage that started without a face (none on frame 0).
    pub fn acquired(
        k: usize,
        acquired: &Tracker,
        config: TrackerConfig,
        run_id: u64,
        epoch: u32,
        seq: u64,
    ) -> Result<Self, StageError> {
        let sfi = Self::sfi_of(acquired, k)?;
        let mut s = Self::from_trained(k, &Person::of_tracker(acquired), config, sfi, run_id)?;
        s.epoch = epoch;
        s.applied_through = seq.saturating_sub(2);
        Ok(s)
    }

    /// Replaces this stage's SFI with SFI `k` of `acquired`, the tracker of `epoch`,
    /// before state `seq`, the first of that epoch it sees. The reference update of the
    /// frame before (the acquisition frame, or for a restarted stage any later frame) is
    /// needed next; older ones, of the tracker before, are skipped.
    pub fn install(&mut self, acquired: &Tracker, epoch: u32, seq: u64) -> Result<(), StageError> {
        let sfi = Self::sfi_of(acquired, self.sfi)?;
        let config = self.tracker.config().clone();
        self.tracker = Person::of_tracker(acquired).tracker(config, vec![sfi])?;
        self.epoch = epoch;
        self.applied_through = seq.saturating_sub(2);
        Ok(())
    }

    /// The stage that must process `state`: `stage` itself when it is at the state's
    /// epoch, else (a face found again by reference-update, or the first face of a clip
    /// that began without one) SFI `k` of the state's tracker, fetched from
    /// `acquisitions` with `model` and installed ([`CcaStage::install`],
    /// [`CcaStage::acquired`]; a stage created here is `rejoining` when `rejoining`).
    #[allow(clippy::too_many_arguments)]
    pub fn follow<'a>(
        stage: &'a mut Option<CcaStage>,
        k: usize,
        state: &StateMsg,
        acquisitions: Option<&dyn Acquisitions>,
        model: &FaceModel,
        config: &TrackerConfig,
        run_id: u64,
        rejoining: bool,
    ) -> Result<&'a mut CcaStage, StageError> {
        let current = stage.as_ref().map(CcaStage::epoch);
        if current != Some(state.epoch) {
            let t = fetch_epoch(acquisitions, model, state.epoch)?;
            match stage.as_mut() {
                Some(s) => s.install(&t, state.epoch, state.seq)?,
                None => {
                    let mut s =
                        Self::acquired(k, &t, config.clone(), run_id, state.epoch, state.seq)?;
                    s.rejoining = rejoining;
                    *stage = Some(s);
                }
            }
        }
        Ok(stage.as_mut().expect("set above"))
    }

    fn sfi_of(acquired: &Tracker, k: usize) -> Result<TrainedSfi, StageError> {
        acquired.sfis().get(k).cloned().ok_or_else(|| {
            StageError::Protocol(format!(
                "the acquired tracker has {} SFIs, SFI {k} wanted",
                acquired.sfis().len()
            ))
        })
    }

    /// The tracker this stage's SFI belongs to ([`StateMsg::epoch`]).
    pub fn epoch(&self) -> u32 {
        self.epoch
    }

    /// A restarted stage: the SFI kept in the run folder (`path`, written by
    /// [`CcaStage::save`] after training). Its reference is brought up to date by the
    /// first reference update it receives, of whatever frame.
    pub fn rejoin(
        k: usize,
        person: &Person,
        config: TrackerConfig,
        path: &Path,
        run_id: u64,
    ) -> Result<Self, StageError> {
        let trained = Self::stored_sfi(person, path, 0)?;
        let want = &config.sfis[k].spec.name;
        if trained.template.spec().name != *want {
            return Err(StageError::Protocol(format!(
                "{}: holds SFI `{}`, this stage tracks `{want}`",
                path.display(),
                trained.template.spec().name
            )));
        }
        let mut s = Self::from_trained(k, person, config, trained, run_id)?;
        s.rejoining = true;
        Ok(s)
    }

    /// Marks a restarted stage that trained anew: its reference comes from the first
    /// reference update it gets, of whatever frame.
    pub fn set_rejoining(&mut self) {
        self.rejoining = true;
    }

    /// Saves the trained SFI to `path` (for [`CcaStage::rejoin`]).
    pub fn save(&self, path: &Path) -> Result<(), StageError> {
        // A tracker of this one SFI (the stored file describes what it holds).
        let t = &self.tracker;
        let mut config = t.config().clone();
        config.sfis = vec![config.sfis[self.sfi].clone()];
        let one = Tracker::from_parts(
            t.model(),
            t.shape_units(),
            *t.camera(),
            config,
            *t.b0(),
            vec![self.trained().clone()],
        )?;
        Ok(crate::track::store::save(&one, path)?)
    }

    /// Whether state `seq` was already handled: it was processed, or its frame is closed
    /// (its reference update arrived). Such states are sent again after a restart.
    pub fn is_stale(&self, seq: u64) -> bool {
        self.last_state.is_some_and(|l| seq <= l) || (seq > 0 && seq <= self.applied_through)
    }

    /// Whether the reference update of frame `seq` was applied already (a duplicate).
    pub fn has_reference(&self, seq: u64) -> bool {
        seq <= self.applied_through && !self.rejoining
    }

    /// The SFI index.
    pub fn sfi(&self) -> usize {
        self.sfi
    }

    /// The trained SFI (template, G, current x_ref).
    pub fn trained(&self) -> &TrainedSfi {
        &self.tracker.sfis()[0]
    }

    /// The frame whose reference update must be applied before state `seq` is
    /// processed, if it has not been yet (a rejoining stage needs one of any frame).
    pub fn reference_needed(&self, seq: u64) -> Option<u64> {
        let need = seq.saturating_sub(1);
        (need > self.applied_through || (self.rejoining && need > 0))
            .then_some(self.applied_through + 1)
    }

    /// Applies the reference update of one frame (they must come in frame order).
    pub fn on_reference(&mut self, r: &RefUpdate) -> Result<(), StageError> {
        self.on_reference_parts(&r.header, &r.data)
    }

    /// [`CcaStage::on_reference`] from a header and the values that arrived.
    pub fn on_reference_parts(
        &mut self,
        header: &RefUpdateHeader,
        data: &[f32],
    ) -> Result<(), StageError> {
        let n = self.trained().x_ref.len();
        validate_ref_update(header, data.len(), self.sfi, n)?;
        if self.rejoining && header.run_id == self.run_id && !data.is_empty() {
            // A full x_ref: where the run is, whatever the frame.
            self.tracker.set_reference(0, data)?;
            self.applied_through = header.seq;
            self.rejoining = false;
            return Ok(());
        }
        if header.run_id != self.run_id || header.seq != self.applied_through + 1 {
            return Err(StageError::Protocol(format!(
                "reference update of frame {} (run {:#x}) after frame {}",
                header.seq, header.run_id, self.applied_through
            )));
        }
        if !data.is_empty() {
            self.tracker.set_reference(0, data)?;
        }
        self.applied_through = header.seq;
        Ok(())
    }

    fn check_state(&self, state: &StateMsg) -> Result<(), StageError> {
        state.validate(self.run_id)?;
        if state.epoch != self.epoch {
            return Err(StageError::Protocol(format!(
                "state {} of tracker {} reached a stage at tracker {} (install it first)",
                state.seq, state.epoch, self.epoch
            )));
        }
        if let Some(s) = self.reference_needed(state.seq) {
            return Err(StageError::Protocol(format!(
                "state {} arrived before the reference update of frame {s}",
                state.seq
            )));
        }
        Ok(())
    }

    fn finish(&mut self, mut state: StateMsg, b: State) -> StateMsg {
        self.last_state = Some(state.seq);
        state.b = b;
        state.stage_iter = self.tracker.config().iterations as u32;
        state.lineage[LINEAGE_SFI + self.sfi] = super::messages::monotonic_ns();
        state
    }

    /// Fused kind: corrects `state` on `frame` (its own warp), returns the new state.
    pub fn on_state_fused(
        &mut self,
        state: StateMsg,
        frame: &impl FrameInput,
    ) -> Result<StateMsg, StageError> {
        self.check_state(&state)?;
        let view = frame.view_for(state.seq, || format!("state {}", state.seq))?;
        let mut b = state.b;
        self.tracker.refine_sfi(0, &view, &mut b)?;
        Ok(self.finish(state, b))
    }

    /// Unfused kind: corrects `state` with patches from patch-warp. For each iteration
    /// `request(msg)` is called with the request (the current state, `stage_iter` = the
    /// iteration) and must return patch-warp's answer.
    pub fn on_state_with<R, P>(
        &mut self,
        state: StateMsg,
        mut request: R,
    ) -> Result<StateMsg, StageError>
    where
        R: FnMut(StateMsg) -> Result<P, StageError>,
        P: PatchInput,
    {
        self.check_state(&state)?;
        let sfi = self.sfi;
        let mut iter = 0u32;
        let mut b = state.b;
        self.tracker
            .refine_sfi_with(0, &mut b, |trained, _pts, b, out: &mut [f32]| {
                let mut req = state;
                req.b = *b;
                req.stage_iter = iter;
                let p = request(req)?;
                let (h, data) = (p.patch_header(), p.patch_values()?);
                validate_patch(h, data.len(), out.len())?;
                if h.run_id != state.run_id
                    || h.sfi as usize != sfi
                    || h.seq != state.seq
                    || h.stage_iter != iter
                {
                    return Err(StageError::Protocol(format!(
                        "asked SFI {sfi} frame {} iteration {iter}, got SFI {} frame {} iteration {}",
                        state.seq, h.sfi, h.seq, h.stage_iter
                    )));
                }
                for ((o, x), r) in out.iter_mut().zip(data.iter()).zip(&trained.x_ref) {
                    *o = x - r;
                }
                iter += 1;
                Ok(())
            })?;
        Ok(self.finish(state, b))
    }
}

/// The patch-warp stage: warps the patch a CCA stage asks for, at the state of its
/// request, from the frame of that request.
pub struct PatchWarp {
    /// The geometry of the person of `epoch` (none before the first face).
    projector: Option<Tracker>,
    epoch: u32,
    model: FaceModel,
    config: TrackerConfig,
    templates: Vec<Template>,
    run_id: u64,
    acquisitions: Option<std::sync::Arc<dyn Acquisitions>>,
}

impl std::fmt::Debug for PatchWarp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PatchWarp")
            .field("epoch", &self.epoch)
            .field("templates", &self.templates.len())
            .finish_non_exhaustive()
    }
}

impl PatchWarp {
    /// A warper for the SFIs of `config`, projecting with the person's geometry (`None`:
    /// no face on frame 0; the geometry comes with the first acquired tracker).
    pub fn new(
        model: &FaceModel,
        person: Option<&Person>,
        config: TrackerConfig,
        run_id: u64,
    ) -> Result<Self, StageError> {
        let templates = config
            .sfis
            .iter()
            .map(|s| Template::new(model, &s.spec))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            projector: person
                .map(|p| p.tracker(config.clone(), Vec::new()))
                .transpose()?,
            epoch: 0,
            model: model.clone(),
            config,
            templates,
            run_id,
            acquisitions: None,
        })
    }

    /// Fetches the trackers of later epochs (re-acquired faces) from `acquisitions`.
    pub fn with_acquisitions(mut self, acquisitions: std::sync::Arc<dyn Acquisitions>) -> Self {
        self.acquisitions = Some(acquisitions);
        self
    }

    /// The projector for a request of `epoch`.
    fn projector_for(&mut self, epoch: u32) -> Result<&mut Tracker, StageError> {
        if epoch != self.epoch || self.projector.is_none() {
            let t = fetch_epoch(self.acquisitions.as_deref(), &self.model, epoch)?;
            self.projector = Some(Person::of_tracker(&t).tracker(self.config.clone(), Vec::new())?);
            self.epoch = epoch;
        }
        Ok(self.projector.as_mut().expect("set above"))
    }

    /// The patch of SFI `sfi` at `req.b` from `frame`.
    pub fn on_request(
        &mut self,
        sfi: usize,
        req: &StateMsg,
        frame: &impl FrameInput,
    ) -> Result<Patch, StageError> {
        let len = self.patch_len(sfi)?;
        let mut out = vec![0.0f32; len];
        let header = self.warp_into(sfi, req, frame, &mut out)?;
        Ok(Patch {
            header,
            data: out.into(),
        })
    }

    /// The number of values of SFI `sfi`'s patch.
    pub fn patch_len(&self, sfi: usize) -> Result<usize, StageError> {
        self.templates.get(sfi).map(Template::len).ok_or_else(|| {
            StageError::Protocol(format!("request for SFI {sfi}: there are {N_SFI}"))
        })
    }

    /// Warps the patch of SFI `sfi` at `req.b` from `frame` into `out` (at least
    /// [`PatchWarp::patch_len`] long; the first that many values are written) and returns
    /// its header.
    pub fn warp_into(
        &mut self,
        sfi: usize,
        req: &StateMsg,
        frame: &impl FrameInput,
        out: &mut [f32],
    ) -> Result<PatchHeader, StageError> {
        req.validate(self.run_id)?;
        let view = frame.view_for(req.seq, || format!("request for frame {}", req.seq))?;
        let len = self.patch_len(sfi)?;
        let out = out.get_mut(..len).ok_or_else(|| {
            StageError::Protocol(format!("SFI {sfi} has {len} values, the buffer is shorter"))
        })?;
        let norm = self.config.normalisation;
        let pts = self.projector_for(req.epoch)?.project_vertices(&req.b);
        let stats = self.templates[sfi].warp(&view, &pts, norm, out)?;
        Ok(PatchHeader {
            run_id: self.run_id,
            seq: req.seq,
            sfi: sfi as u32,
            stage_iter: req.stage_iter,
            len: len as u32,
            outside: stats.outside as u32,
        })
    }
}

mod reference_update;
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
