//! Tracking a whole clip, from the first frame to the last: initialisation, loss of
//! track, shot cuts and re-acquisition.
//!
//! A [`Session`] owns the tracker of the face it follows, or none while no face is
//! followed. For every frame ([`Session::step`]):
//!
//! 1. the [`CutDetector`] compares the frame with the previous one; at a shot cut the
//!    current track ends (the frame cannot continue the previous one);
//! 2. with a tracker, the frame is tracked and [`judge`]d: a trustworthy frame is
//!    `tracked`; otherwise the track ends;
//! 3. without a tracker (lost, after a cut, or never acquired), the face detector
//!    ([`DetectOptions::reacquire`]: both eyes required, so that a pattern without eyes is
//!    never taken for a face) searches the frame. A face gives the start of
//!    [`detection_start`] (its 68 landmarks fitted: pose, shape units, animation; the
//!    initialisation's `auto`), the tracker is trained on this
//!    frame at b0 (training takes a fraction of a second), and the frame is `init` (the
//!    first acquisition) or `reacquired`. No face: the frame is `lost`, with a non-finite
//!    state (no estimate).
//!
//! Detection runs on the frames without a tracker that the [`SearchSchedule`] names:
//! every frame for the first few of a stretch without a face (from the start, a loss or
//! a shot cut), then every few frames, so a face that appears is acquired on the first
//! searched frame the detector finds it in. Every frame gets exactly one
//! [`FrameOutcome`], and every change of track an [`Event`].
//!
//! With a drift correction ([`SessionOptions::correction`] and a landmarker,
//! [`Session::with_landmarker`]), the tracked frames the correction's schedule names are
//! checked against 68 landmarks, and the check of frame `n` is applied when frame
//! `n + delay` begins ([`crate::track::correct`]): a blend or a reset of the state, or the
//! track judged lost (then the frame is searched as above). The state a frame reports
//! ([`FrameOutcome::state`]) carries the correction's output offset, and its vertices
//! ([`FrameOutcome::pts`]) the shape the checks learned; the tracker keeps its own state
//! ([`FrameOutcome::tracker_state`]) and shape.

use serde::Serialize;

use super::initialise::detection_start;
use super::AppError;
use crate::frame::FrameView;
use crate::io::states_csv::Status;
use crate::model::{Camera, FaceModel, State, N_STATE, N_VERTICES};
use crate::track::correct::{CorrectionConfig, Landmarker, LearnedShape, Observation, Offset};
use crate::track::health::{judge, CutDetector, CutSignature, HealthConfig, LossReason};
use crate::track::{PoseNoise, SplitMix64, Tracker, TrackerConfig};
use crate::video::detect::{DetectOptions, FaceDetector};
use crate::warp::Normalisation;

mod correction;
mod snapshot;
use correction::Correction;
pub use correction::CorrectionCounts;
pub use snapshot::{CorrectionSnapshot, SessionSnapshot};

/// What happened at a frame when the track changed.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum Event {
    /// A face was found and the tracker trained on it.
    Acquired {
        /// The frame.
        frame: u64,
        /// `init` for the first acquisition, `reacquired` after (`corrected` where a
        /// landmark check ended the track on this frame: the row's status).
        status: &'static str,
        /// The face box found, pixels (x, y, width, height); none when the tracker came
        /// from the initialisation (an init file, landmarks, a saved model).
        face: Option<[f64; 4]>,
    },
    /// The track ended.
    Lost {
        /// The frame.
        frame: u64,
        /// Why, in words.
        reason: String,
    },
    /// A landmark check that changed the track (a reset or a loss; blends are counted
    /// in [`CorrectionCounts`]).
    Corrected {
        /// The frame it was applied at.
        frame: u64,
        /// The frame checked.
        checked: u64,
        /// `reset` or `lost`.
        action: &'static str,
        /// The disagreement of the tracked and the landmark-fitted state.
        disagreement: f64,
    },
    /// A shot cut.
    Cut {
        /// The frame (the first of the new shot).
        frame: u64,
        /// Mean absolute luminance difference to the previous frame.
        mean_abs_diff: f64,
        /// Hellinger distance of the luminance histograms.
        hist_distance: f64,
    },
}

/// One frame's answer.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameOutcome {
    /// `init`, `tracked`, `corrected`, `lost` or `reacquired`.
    pub status: Status,
    /// The state reported (non-finite when lost): the tracker's plus the drift
    /// correction's output offset ([`crate::track::correct::Offset`]).
    pub state: State,
    /// The tracker's own state: the start of the next frame (non-finite when lost). The
    /// same as `state` without a correction's offset.
    pub tracker_state: State,
    /// Per-SFI residuals (0 at an acquisition, NaN when lost).
    pub residuals: Vec<f64>,
    /// The projected vertices of `state` (NaN when lost), with the shape the drift
    /// correction learned ([`crate::track::correct::LearnedShape`]) when it learned one.
    pub pts: Vec<[f64; 2]>,
    /// The person's shape units `pts` were projected with: the learned shape's, else the
    /// tracker's (empty when lost).
    pub shape_units: Vec<f64>,
}

impl FrameOutcome {
    fn lost(n_sfi: usize) -> Self {
        Self {
            status: Status::Lost,
            state: [f64::NAN; N_STATE],
            tracker_state: [f64::NAN; N_STATE],
            residuals: vec![f64::NAN; n_sfi],
            pts: vec![[f64::NAN; 2]; N_VERTICES],
            shape_units: Vec::new(),
        }
    }
}

/// Settings of a [`Session`].
#[derive(Debug, Clone, PartialEq)]
pub struct SessionOptions {
    /// When the track is judged lost, and what a cut is.
    pub health: HealthConfig,
    /// Look for a face again after a loss or a cut (and until the first face when frame
    /// 0 has none). Off: the first loss ends tracking; every later frame is `lost`.
    pub reacquire: bool,
    /// The drift correction from landmarks (`None`: the paper's tracker). It runs only
    /// with a landmarker ([`Session::with_landmarker`]) or checks given from outside
    /// ([`Session::submit_check`]).
    pub correction: Option<CorrectionConfig>,
    /// Which frames without a face are searched.
    pub search: SearchSchedule,
    /// Whether the shape units of the tracker given to [`Session::start`] were given (an
    /// init file's, a trained model's) rather than fitted to one frame's landmarks: then
    /// the drift correction does not learn the shape on that first track
    /// ([`CorrectionConfig::learn_shape`]; later acquisitions fit theirs and learn).
    pub given_start_shape: bool,
}

impl Default for SessionOptions {
    fn default() -> Self {
        Self {
            health: HealthConfig::default(),
            reacquire: true,
            correction: None,
            search: SearchSchedule::default(),
            given_start_shape: false,
        }
    }
}

/// Which frames without a followed face are searched for one. A search (the Haar face
/// and eye cascades, upright and turned ±15°) costs 70–80 ms on a 640x360 frame here,
/// a hundred times a tracked frame. Every frame is searched for the first `dense` frames
/// of a stretch without a face — from the start, a loss or a shot cut; a cut starts a
/// new stretch, so a face that comes with a cut is still searched for on the cut's own
/// frame. After that, every `every`-th frame is: a face that comes into view without a
/// cut is then found at most `every − 1` frames later than with a search on every frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SearchSchedule {
    /// Frames searched one by one at the start of a stretch (≥ 1).
    pub dense: u64,
    /// Then every this many frames (1: every frame).
    pub every: u64,
}

impl Default for SearchSchedule {
    /// `dense` 5, `every` 3 (measured on the public clips, docs/speed.md).
    fn default() -> Self {
        Self { dense: 5, every: 3 }
    }
}

impl SearchSchedule {
    /// Searching every frame (the schedule before 2026-12-17).
    pub const EVERY_FRAME: Self = Self { dense: 1, every: 1 };

    /// Whether the frame `k` frames into a stretch without a face (0: its first) is
    /// searched.
    pub fn searches(&self, k: u64) -> bool {
        k < self.dense || (k - self.dense) % self.every.max(1) == self.every.max(1) - 1
    }
}

/// A clip being tracked (see the module documentation).
pub struct Session {
    model: FaceModel,
    camera: Camera,
    config: TrackerConfig,
    opts: SessionOptions,
    tracker: Option<Tracker>,
    detector: Option<FaceDetector>,
    cuts: CutDetector,
    acquired: bool,
    events: Vec<Event>,
    frames: u64,
    train_s: f64,
    epoch: u32,
    correction: Option<Correction>,
    /// The first frame of the current stretch without a face ([`SearchSchedule`]).
    search_from: u64,
}

impl std::fmt::Debug for Session {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Session")
            .field("frames", &self.frames)
            .field("tracking", &self.tracker.is_some())
            .field("events", &self.events)
            .finish_non_exhaustive()
    }
}

impl Session {
    /// A session for frames of `camera`'s size, tracking with `config`.
    pub fn new(
        model: &FaceModel,
        camera: Camera,
        config: TrackerConfig,
        mut opts: SessionOptions,
    ) -> Self {
        if config.normalisation == Normalisation::Raw {
            // Raw residuals are grey levels, not the normalised patches' unitless RMS.
            opts.health.max_pose_residual = f64::INFINITY;
        }
        let correction = opts.correction.clone().map(|config| Correction {
            config,
            landmarker: None,
            worker: None,
            subject: None,
            track: 0,
            acquired_at: 0,
            pending: Default::default(),
            requested: Vec::new(),
            lose_at: None,
            corrected_at: None,
            counts: CorrectionCounts::default(),
            offset: Offset::default(),
            learning: false,
            shape: LearnedShape::default(),
            last_request: None,
        });
        Self {
            correction,
            model: model.clone(),
            camera,
            cuts: CutDetector::new(opts.health.cut.clone()),
            config,
            opts,
            tracker: None,
            detector: None,
            acquired: false,
            events: Vec::new(),
            frames: 0,
            train_s: 0.0,
            epoch: 0,
            search_from: 0,
        }
    }

    /// The landmarker the drift correction checks frames with (when
    /// [`SessionOptions::correction`] is set; without one, checks come from
    /// [`Session::submit_check`]).
    pub fn with_landmarker(mut self, landmarker: std::sync::Arc<dyn Landmarker>) -> Self {
        if let Some(c) = self.correction.as_mut() {
            c.landmarker = Some(landmarker);
        }
        self
    }

    /// Frame 0 with the tracker the initialisation trained on it (`init`), or `None`
    /// when the initialisation found no face (then the frame is searched like any other
    /// frame without a tracker).
    pub fn start(
        &mut self,
        frame0: &FrameView<'_>,
        tracker: Option<Tracker>,
    ) -> Result<FrameOutcome, AppError> {
        self.cuts.observe(frame0);
        self.frames = 1;
        match tracker {
            Some(mut t) => {
                let b0 = *t.b0();
                t.set_state(b0);
                let pts = t.project_vertices(&b0);
                let n = t.sfis().len();
                let shape_units = t.shape_units().to_vec();
                self.tracker = Some(t);
                self.acquired = true;
                self.restart_correction(0);
                if let Some(c) = self
                    .correction
                    .as_mut()
                    .filter(|_| self.opts.given_start_shape)
                {
                    c.learning = false;
                }
                self.events.push(Event::Acquired {
                    frame: 0,
                    status: Status::Init.as_str(),
                    face: None,
                });
                Ok(FrameOutcome {
                    status: Status::Init,
                    state: b0,
                    tracker_state: b0,
                    residuals: vec![0.0; n],
                    pts,
                    shape_units,
                })
            }
            None => {
                self.events.push(Event::Lost {
                    frame: 0,
                    reason: "no face on the first frame".into(),
                });
                self.search(0, frame0)
            }
        }
    }

    /// The next frame (see the module documentation). `pose_noise` is the sensitivity
    /// experiment's ([`Tracker::track_with`]).
    pub fn step(
        &mut self,
        frame: &FrameView<'_>,
        pose_noise: Option<(&mut SplitMix64, PoseNoise)>,
    ) -> Result<FrameOutcome, AppError> {
        self.step_prepared(frame, None, pose_noise)
    }

    /// [`Session::step`] with the frame's shot-cut signature computed beforehand
    /// ([`Session::cut_signature`]); the same outcome.
    pub fn step_prepared(
        &mut self,
        frame: &FrameView<'_>,
        cut: Option<CutSignature>,
        pose_noise: Option<(&mut SplitMix64, PoseNoise)>,
    ) -> Result<FrameOutcome, AppError> {
        match self.begin_prepared(frame, cut) {
            Some(t) => {
                let res = t.track_with(frame, pose_noise)?;
                self.tracked(frame, res)
            }
            None => self.untracked(frame),
        }
    }

    /// The first half of [`Session::step`] for a tracker that runs elsewhere (the
    /// pipeline's stages): the frame is counted and compared with the previous one (a
    /// shot cut ends the track). `Some`: the tracker that must track this frame, its
    /// answer then goes to [`Session::tracked`]; `None`: no face is followed, the frame
    /// goes to [`Session::untracked`].
    pub fn begin(&mut self, frame: &FrameView<'_>) -> Option<&mut Tracker> {
        self.begin_prepared(frame, None)
    }

    /// The shot-cut signature of `frame` for this session's test: computed ahead (while
    /// waiting for something else, or on another thread) and given to
    /// [`Session::begin_prepared`] or [`Session::step_prepared`] with the same frame, it
    /// takes the test's main cost off the frame's own time.
    pub fn cut_signature(&self, frame: &FrameView<'_>) -> CutSignature {
        CutSignature::of(frame, &self.opts.health.cut)
    }

    /// [`Session::begin`] with the frame's shot-cut signature computed beforehand
    /// ([`Session::cut_signature`] of the same frame); the same answer, bit for bit.
    pub fn begin_prepared(
        &mut self,
        frame: &FrameView<'_>,
        cut: Option<CutSignature>,
    ) -> Option<&mut Tracker> {
        let seq = self.frames;
        self.frames += 1;
        if let Some(cut) = self.cuts.observe_prepared(frame, cut) {
            tracing::info!(
                frame = seq,
                mean_abs_diff = cut.mean_abs_diff,
                hist_distance = cut.hist_distance,
                "shot cut"
            );
            self.events.push(Event::Cut {
                frame: seq,
                mean_abs_diff: cut.mean_abs_diff,
                hist_distance: cut.hist_distance,
            });
            self.search_from = seq;
            if self.tracker.take().is_some() {
                self.lose(seq, LossReason::Cut(cut));
            }
            // The cut, not a check, ends the track here: the frame is not `corrected`.
            if let Some(c) = self.correction.as_mut() {
                c.corrected_at = None;
            }
        }
        if let Some(reason) = self.correction.as_mut().and_then(|c| c.lose_at.take()) {
            if reason.0 == seq && self.tracker.take().is_some() {
                self.lose(seq, reason.1);
            }
        }
        self.tracker.as_mut()
    }

    /// The second half of [`Session::step`] on a tracked frame: `res` is the tracker's
    /// answer ([`Tracker::track_with`], or [`Tracker::finish_frame`] after the
    /// pipeline's stages). A trustworthy frame is `tracked`; otherwise the track ends and
    /// the frame is searched ([`Session::untracked`]).
    pub fn tracked(
        &mut self,
        frame: &FrameView<'_>,
        res: crate::track::TrackResult,
    ) -> Result<FrameOutcome, AppError> {
        let seq = self.frames.saturating_sub(1);
        let Some(t) = self.tracker.as_mut() else {
            return Err(AppError::Other(format!(
                "frame {seq}: a tracked answer while no face is followed"
            )));
        };
        let pts = t.project_vertices(&res.state);
        let samples = t.sfis().iter().map(|s| s.x_ref.len()).sum();
        match judge(
            &self.opts.health,
            &res,
            &pts,
            samples,
            (frame.width(), frame.height()),
        ) {
            None => {
                let pose_residual = res.residuals.first().copied().unwrap_or(f64::NAN);
                // The check of this frame is of the tracker's own state.
                let (state, pts, shape_units) = self.reported(&res.state, Some(pts));
                let status = if self.corrected(seq) {
                    Status::Corrected
                } else {
                    Status::Tracked
                };
                self.schedule_check(frame, seq, &res.state, pose_residual)?;
                self.correct(seq + 1)?;
                Ok(FrameOutcome {
                    status,
                    state,
                    tracker_state: res.state,
                    residuals: res.residuals,
                    pts,
                    shape_units,
                })
            }
            Some(reason) => {
                self.tracker = None;
                self.lose(seq, reason);
                self.untracked(frame)
            }
        }
    }

    /// The second half of [`Session::step`] on a frame without a tracker: the face
    /// detector searches it (see the module documentation).
    pub fn untracked(&mut self, frame: &FrameView<'_>) -> Result<FrameOutcome, AppError> {
        let seq = self.frames.saturating_sub(1);
        let mut out = self.search(seq, frame)?;
        // A face found again where a check judged the track lost (or reset it): the row
        // and its acquisition event say `corrected`.
        if self.corrected(seq) && out.status == Status::Reacquired {
            out.status = Status::Corrected;
            if let Some(Event::Acquired { frame, status, .. }) = self.events.last_mut() {
                if *frame == seq {
                    *status = Status::Corrected.as_str();
                }
            }
        }
        Ok(out)
    }

    /// How many trackers the session trained on a face it found (0 while it follows the
    /// face of the initialisation, or none): a new number means a new tracker
    /// ([`Session::tracker`]) to install where the tracking runs.
    pub fn epoch(&self) -> u32 {
        self.epoch
    }

    /// The events so far, in frame order.
    pub fn events(&self) -> &[Event] {
        &self.events
    }

    /// The frames at which a shot cut was detected so far.
    pub fn cuts(&self) -> Vec<u64> {
        self.events
            .iter()
            .filter_map(|e| match e {
                Event::Cut { frame, .. } => Some(*frame),
                _ => None,
            })
            .collect()
    }

    /// Seconds spent training on the frames where a face was (re)acquired.
    pub fn train_s(&self) -> f64 {
        self.train_s
    }

    /// The tracker of the face followed now, if any.
    pub fn tracker(&self) -> Option<&Tracker> {
        self.tracker.as_ref()
    }

    /// [`Session::tracker`], mutable (to close a frame tracked elsewhere with
    /// [`Tracker::finish_frame`] before [`Session::tracked`]).
    pub fn tracker_mut(&mut self) -> Option<&mut Tracker> {
        self.tracker.as_mut()
    }

    fn lose(&mut self, frame: u64, reason: LossReason) {
        tracing::info!(frame, %reason, "track lost");
        self.search_from = frame;
        self.events.push(Event::Lost {
            frame,
            reason: reason.to_string(),
        });
    }

    /// A frame without a tracker: look for a face and start tracking it.
    fn search(&mut self, seq: u64, frame: &FrameView<'_>) -> Result<FrameOutcome, AppError> {
        let n_sfi = self.config.sfis.len();
        if !self.opts.reacquire {
            return Ok(FrameOutcome::lost(n_sfi));
        }
        if !self
            .opts
            .search
            .searches(seq.saturating_sub(self.search_from))
        {
            return Ok(FrameOutcome::lost(n_sfi));
        }
        if self.detector.is_none() {
            self.detector = Some(FaceDetector::new()?);
        }
        let searched = std::time::Instant::now();
        let det = self
            .detector
            .as_mut()
            .expect("created above")
            .detect_with(frame, &DetectOptions::reacquire())?;
        tracing::debug!(
            frame = seq,
            found = det.is_some(),
            ms = searched.elapsed().as_secs_f64() * 1e3,
            "face search"
        );
        let Some(det) = det else {
            return Ok(FrameOutcome::lost(n_sfi));
        };
        let start = detection_start(&self.model, frame, &det, &self.camera)
            .map_err(|e| AppError::Other(format!("frame {seq}: {e}")))?;
        let b0 = start.state;
        let started = std::time::Instant::now();
        let mut t = Tracker::train(
            &self.model,
            frame,
            &b0,
            &start.shape_units,
            self.camera,
            self.config.clone(),
        )?;
        self.train_s += started.elapsed().as_secs_f64();
        tracing::info!(
            frame = seq,
            face = ?det.face,
            eyes = det.eyes.is_some(),
            method = start.method,
            train_ms = started.elapsed().as_secs_f64() * 1e3,
            "face acquired, tracker trained"
        );
        let pts = t.project_vertices(&b0);
        let status = if self.acquired {
            Status::Reacquired
        } else {
            Status::Init
        };
        self.acquired = true;
        self.epoch += 1;
        self.events.push(Event::Acquired {
            frame: seq,
            status: status.as_str(),
            face: Some(det.face),
        });
        let shape_units = t.shape_units().to_vec();
        self.tracker = Some(t);
        self.restart_correction(seq);
        Ok(FrameOutcome {
            status,
            state: b0,
            tracker_state: b0,
            residuals: vec![0.0; n_sfi],
            pts,
            shape_units,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::SearchSchedule;

    #[test]
    fn the_search_schedule_is_dense_then_every_nth() {
        let searched = |s: SearchSchedule| (0..14).filter(|&k| s.searches(k)).collect::<Vec<_>>();
        assert_eq!(
            searched(SearchSchedule::default()),
            vec![0, 1, 2, 3, 4, 7, 10, 13]
        );
        assert_eq!(
            searched(SearchSchedule { dense: 2, every: 2 }),
            vec![0, 1, 3, 5, 7, 9, 11, 13]
        );
        assert_eq!(
            searched(SearchSchedule::EVERY_FRAME),
            (0..14).collect::<Vec<_>>()
        );
        // `every: 0` is read as 1, never a division by zero.
        assert_eq!(
            searched(SearchSchedule { dense: 1, every: 0 }),
            (0..14).collect::<Vec<_>>()
        );
    }

    #[test]
    fn a_snapshot_resumes_its_checks_and_only_into_a_session_of_the_same_kind() {
        use super::{Session, SessionOptions};
        let model = crate::model::FaceModel::load_default(None).unwrap();
        let camera = crate::model::Camera::for_image(64, 48);
        let config = crate::track::TrackerConfig::default();
        let with = SessionOptions {
            correction: Some(crate::track::correct::CorrectionConfig::default()),
            ..SessionOptions::default()
        };
        let corrected = Session::new(&model, camera, config.clone(), with.clone());
        let mut snap = corrected.snapshot();
        let c = snap.correction.as_mut().expect("a correction's part");
        c.requested = vec![5];
        c.lose_at = Some((9, 6, 0.3, 0.25));
        c.corrected_at = Some(9);
        c.counts.blend = 2;
        // Taken back by a session with a correction: the same part comes out again.
        let mut again = Session::new(&model, camera, config.clone(), with);
        again.resume(snap.clone(), None).unwrap();
        assert_eq!(again.snapshot().correction, snap.correction);
        assert_eq!(again.correction_counts().blend, 2);
        // A session without one refuses it, saying which has what.
        let mut plain = Session::new(&model, camera, config, SessionOptions::default());
        let e = plain.resume(snap, None).unwrap_err().to_string();
        assert!(
            e.contains("with a drift correction") && e.contains("without"),
            "{e}"
        );
    }
}
