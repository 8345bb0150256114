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
//! Detection runs on every frame without a tracker, so a face that appears is acquired
//! on its first frame the detector finds it in. Every frame gets exactly one
//! [`FrameOutcome`], and every change of track an [`Event`].

use serde::Serialize;

use super::initialise::detection_start;
use super::AppError;
use crate::frame::FrameView;
use crate::io::states_csv::Status;
use crate::model::{Camera, FaceModel, State, N_STATE, N_VERTICES};
use crate::track::health::{judge, CutDetector, CutSnapshot, HealthConfig, LossReason};
use crate::track::{PoseNoise, SplitMix, Tracker, TrackerConfig};
use crate::video::detect::{DetectOptions, FaceDetector};
use crate::warp::Normalisation;

/// What happened at a frame when the track changed.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum Event {
    /// A face was found and the tracker trained on it.
    Acquired {
        /// The frame.
        frame: u64,
        /// `init` for the first acquisition, `reacquired` after.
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
    /// `init`, `tracked`, `lost` or `reacquired`.
    pub status: Status,
    /// The state (non-finite when lost).
    pub state: State,
    /// Per-SFI residuals (0 at an acquisition, NaN when lost).
    pub residuals: Vec<f64>,
    /// The projected vertices (NaN when lost).
    pub pts: Vec<[f64; 2]>,
}

impl FrameOutcome {
    fn lost(n_sfi: usize) -> Self {
        Self {
            status: Status::Lost,
            state: [f64::NAN; N_STATE],
            residuals: vec![f64::NAN; n_sfi],
            pts: vec![[f64::NAN; 2]; N_VERTICES],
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
}

impl Default for SessionOptions {
    fn default() -> Self {
        Self {
            health: HealthConfig::default(),
            reacquire: true,
        }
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
}

/// The part of a [`Session`] that a process taking it over needs besides its tracker
/// (the pipeline's reference-update stage keeps it in its checkpoint).
#[derive(Debug, Clone, PartialEq)]
pub struct SessionSnapshot {
    /// Frames seen.
    pub frames: u64,
    /// [`Session::epoch`].
    pub epoch: u32,
    /// Whether a face was acquired once (the next acquisition is `reacquired`).
    pub acquired: bool,
    /// Whether a face is followed.
    pub tracking: bool,
    /// The cut detector's last frame.
    pub cut: Option<CutSnapshot>,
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
        Self {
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
        }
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
                self.tracker = Some(t);
                self.acquired = true;
                self.events.push(Event::Acquired {
                    frame: 0,
                    status: Status::Init.as_str(),
                    face: None,
                });
                Ok(FrameOutcome {
                    status: Status::Init,
                    state: b0,
                    residuals: vec![0.0; n],
                    pts,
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
        pose_noise: Option<(&mut SplitMix, PoseNoise)>,
    ) -> Result<FrameOutcome, AppError> {
        match self.begin(frame) {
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
        let seq = self.frames;
        self.frames += 1;
        if let Some(cut) = self.cuts.observe(frame) {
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
            if self.tracker.take().is_some() {
                self.lose(seq, LossReason::Cut(cut));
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
            None => Ok(FrameOutcome {
                status: Status::Tracked,
                state: res.state,
                residuals: res.residuals,
                pts,
            }),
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
        self.search(self.frames.saturating_sub(1), frame)
    }

    /// How many trackers the session trained on a face it found (0 while it follows the
    /// face of the initialisation, or none): a new number means a new tracker
    /// ([`Session::tracker`]) to install where the tracking runs.
    pub fn epoch(&self) -> u32 {
        self.epoch
    }

    /// What a session that must be taken over by another process needs (with its
    /// tracker): see [`Session::resume`].
    pub fn snapshot(&self) -> SessionSnapshot {
        SessionSnapshot {
            frames: self.frames,
            epoch: self.epoch,
            acquired: self.acquired,
            tracking: self.tracker.is_some(),
            cut: self.cuts.snapshot(),
        }
    }

    /// A session taken over from a [`Session::snapshot`], with the tracker it had
    /// (required when the snapshot says it was tracking).
    pub fn resume(
        &mut self,
        snap: SessionSnapshot,
        tracker: Option<Tracker>,
    ) -> Result<(), AppError> {
        if snap.tracking != tracker.is_some() {
            return Err(AppError::Other(format!(
                "resuming after frame {}: the snapshot says tracking {}, a tracker was {}given",
                snap.frames.saturating_sub(1),
                snap.tracking,
                if tracker.is_some() { "" } else { "not " }
            )));
        }
        self.frames = snap.frames;
        self.epoch = snap.epoch;
        self.acquired = snap.acquired;
        self.tracker = tracker;
        self.cuts.restore(snap.cut);
        Ok(())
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
        self.tracker = Some(t);
        Ok(FrameOutcome {
            status,
            state: b0,
            residuals: vec![0.0; n_sfi],
            pts,
        })
    }
}
