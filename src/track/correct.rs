//! Drift correction from 68 landmarks: what the paper's tracker lacks on real video.
//!
//! The paper's tracker has no anchor to the face's real geometry: once the state is off,
//! the reference update absorbs the misalignment and nothing pulls it back. Every
//! [`CorrectionConfig::every`] tracked frames (and on a frame whose pose residual is above
//! [`CorrectionConfig::on_residual`]), a **check** runs a 68-point [`Landmarker`] in the box
//! of the tracked state and fits the model's pose and the animation parameters the
//! landmarks show ([`crate::fit::LANDMARK_ANIMATION`]) to its points, with the person's
//! shape held (the tracker's shape units; [`crate::fit::fit_to_state`]), starting from the
//! tracked state ([`observe`]). The answer is an [`Observation`].
//!
//! The check of frame `n` is applied at the start of frame `n + delay`
//! ([`CorrectionConfig::delay`], at least 1), never earlier and never later: the landmark
//! check can run beside the tracking (a worker thread of `facetrack track`, the pipeline's
//! `landmarks` stage) without holding the chain up, and every runner gives the same
//! states. What it changes ([`decide`], [`apply`]), by the disagreement `D` (the mean
//! distance between the model's 46 scored vertices at the tracked state and at the fitted
//! state of frame `n`, over the landmarks' outer-eye-corner distance; 0 when they agree;
//! the model's own misfit to the points does not count):
//!
//! - **gate**: no face found, or landmarks the model cannot fit (the fit's mean point
//!   error over the eye distance above [`CorrectionConfig::max_fit_nme`]): nothing;
//! - **agreed** (`D ≤ dead_band`): within the landmarks' own noise: nothing;
//! - **blend** (`dead_band < D ≤ reset_above`): the start state of frame `n + delay` moves
//!   by `w · (b_fit(n) − b(n))` on the pose and the shown animation parameters, with
//!   `w = gain · (1 − dead_band / D)` (the part of the difference beyond the dead band) —
//!   the difference measured at frame `n`, added to the newest state, so the motion since
//!   `n` is kept;
//! - **reset** (`reset_above < D ≤ lost_above`): the whole difference is applied and each
//!   SFI's reference is reset to its anchor (the reference trained on the acquisition
//!   frame), which the drift had absorbed;
//! - **lost** (`D > lost_above`): the tracked state cannot be trusted: the track is judged
//!   lost at frame `n + delay` (`app::session` then searches the frame and re-acquires).
//!
//! The **output offset** ([`Offset`], [`CorrectionConfig::offset_gain`]) corrects what a
//! blend cannot: a bias the SFIs come back to whatever their start. On a smile the mouth
//! SFI's linear map, learned from the neutral frame 0, converges to the same wrong mouth
//! from any start state, so a blended start is pulled straight back. A blend measures the
//! tracker's bias `b_fit(n) − b(n)` on the pose and the shown animation parameters, and
//! the offset `o` follows it: `o ← o + offset_gain · (b_fit(n) − b(n) − o)`, applied with
//! the check (at frame `n + delay`). A check that agreed moves `o` toward 0 the same way
//! (the tracker is within the landmarks' noise, and their own bias against the model must
//! not be imported: on the synthetic sequences every check agrees), and so does a reset
//! (the tracker itself was moved all the way; an offset on top would count it twice, and
//! landmarks that disagree that much are often those of an occluded face). The frame's
//! reported state is the tracker's plus `o`; the tracker itself (the start of the next
//! frame, the SFIs' warps, the reference update) keeps its own state, so the offset cannot
//! feed back into the tracking. A new track starts at `o = 0`.
//!
//! The **learned shape** ([`LearnedShape`], [`CorrectionConfig::learn_shape`]) corrects
//! what the offset cannot: the person's shape. The tracker holds the shape units of its
//! acquisition, fitted to one frame's landmarks, and its SFIs were trained with them. With
//! [`CorrectionConfig::learn_shape`] (the default; a track whose shape was given, an init
//! file's, holds it) a check also fits the shape units afresh to its landmarks
//! ([`crate::fit::fit_shape_to_state`], the `shape_units` of [`Outcome::Fitted`]), and each check
//! that agreed or blended adds them to a running mean that starts from the acquisition's.
//! The reported vertices, and the next checks, use the mean; the tracker keeps its own
//! shape (its SFIs and warps are unchanged), so, like the offset, the learned shape cannot
//! feed back into the tracking. Resets and losses do not add to it (landmarks that far off
//! are often those of an occluded face). A new track starts from its acquisition's shape.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use nalgebra::Vector3;

use super::{TrackError, Tracker};
use crate::fit::{
    fit_shape_to_state, fit_to_state, FitError, FitOptions, CORRESPONDENCES, LANDMARK_ANIMATION,
};
use crate::frame::FrameView;
use crate::model::{Camera, FaceModel, State, N_POSE};

/// Errors of the drift correction.
#[derive(Debug, Error)]
pub enum CorrectError {
    /// The landmarker failed (not: found no face, which is [`Outcome::NoFace`]).
    #[error("landmarks: {0}")]
    Landmarker(String),
    /// The configuration is unusable.
    #[error("correction configuration: {0}")]
    Config(String),
    /// Applying the correction to the tracker failed.
    #[error(transparent)]
    Track(#[from] TrackError),
}

/// A 68-point (iBUG order) facial landmark detector, run where the tracked state puts the
/// face.
pub trait Landmarker: Send + Sync {
    /// The 68 points of the face in `frame` near `expected` (68 points in iBUG order: the
    /// model's vertices at the tracked state for the 46 iBUG points with a Candide vertex,
    /// NaN for the others; [`expected_landmarks`]), or `None` when it finds no face there.
    fn locate(
        &self,
        frame: &FrameView<'_>,
        expected: &[[f64; 2]],
    ) -> Result<Option<Vec<[f64; 2]>>, CorrectError>;
}

/// dlib's 68-point shape predictor as the correction's landmarker: predicted once, in the
/// box in which its mean shape best fits the tracked mesh's 46 points
/// ([`crate::landmarks::ShapePredictor::box_around`]; a second prediction in the box of
/// the first answer was measured to change nothing but the cost, docs/correction.md). It
/// always answers (a shape predictor has no "no face"); the fit's gate
/// ([`CorrectionConfig::max_fit_nme`]) and the disagreement judge its answer.
impl Landmarker for crate::landmarks::ShapePredictor {
    fn locate(
        &self,
        frame: &FrameView<'_>,
        expected: &[[f64; 2]],
    ) -> Result<Option<Vec<[f64; 2]>>, CorrectError> {
        let bx = self.box_around(expected);
        if !(bx.width().is_finite() && bx.width() > 8.0) {
            return Ok(None);
        }
        match self.predict(frame, &bx) {
            Ok(pts) => Ok(Some(pts)),
            Err(crate::landmarks::LandmarkError::BadBox(_)) => Ok(None),
            Err(e) => Err(CorrectError::Landmarker(e.to_string())),
        }
    }
}

/// When the landmark check runs and what its answer changes (see the module
/// documentation). The defaults were measured on the sample clips and the synthetic
/// scenarios (docs/correction.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CorrectionConfig {
    /// Check every this many tracked frames, counted from the acquisition (the
    /// acquisition frame itself is not checked: the landmarks started it). 0: only on the
    /// residual trigger. Default 5.
    pub every: u32,
    /// Apply the check of frame `n` at the start of frame `n + delay` (≥ 1). Default 3,
    /// the pipeline's (whose landmarks stage then has two frame periods to answer).
    pub delay: u32,
    /// Also check a tracked frame whose pose residual is above this. Default none.
    pub on_residual: Option<f64>,
    /// The fraction of the disagreement beyond the dead band a blend removes, in (0, 1].
    /// Default 0.5.
    pub gain: f64,
    /// Disagreement at or below which the state is left alone: the landmarks' own noise.
    /// Default 0.03.
    pub dead_band: f64,
    /// Disagreement above which the whole difference is applied and the references are
    /// reset to their anchors. Default 0.08.
    pub reset_above: f64,
    /// Disagreement above which the track is judged lost. Default 0.25.
    pub lost_above: f64,
    /// The landmark fit's mean point error over the eye distance above which the
    /// landmarks are not trusted (no correction). Default 0.12.
    pub max_fit_nme: f64,
    /// How far each check moves the output offset (module documentation): toward the bias
    /// a blend measured, toward 0 after an agreed check or a reset; in [0, 1]; 0: no
    /// offset (the reported state is the tracker's). Default 1: the last blend's bias.
    pub offset_gain: f64,
    /// Whether the checks learn the person's shape ([`LearnedShape`], module
    /// documentation): each check also fits the shape units, and the reported vertices
    /// use their running mean. `false`: the acquisition's shape throughout. Default true.
    /// A shape that was given (an init file's: `SessionOptions::given_start_shape`) is
    /// held all the same: learning helps a shape fitted to one frame's landmarks and
    /// harms a given one (docs/correction.md, "The learned shape").
    pub learn_shape: bool,
    /// Report each frame this many frames late, with the checks applied by then
    /// (`Session::report_again`; docs/correction.md, "Reporting a frame later"): its
    /// tracker state plus their output offset, its vertices with the shape learned by
    /// then. The tracking does not change. Default 2, `delay − 1`: every frame gets the
    /// checks of the frames up to its own. 0: each frame as it is tracked. At most
    /// [`MAX_REPORT_LAG`].
    pub report_lag: u32,
}

/// The largest [`CorrectionConfig::report_lag`].
pub const MAX_REPORT_LAG: u32 = 16;

impl Default for CorrectionConfig {
    fn default() -> Self {
        Self {
            every: 5,
            delay: 3,
            on_residual: None,
            gain: 0.5,
            dead_band: 0.03,
            reset_above: 0.08,
            lost_above: 0.25,
            max_fit_nme: 0.12,
            offset_gain: 1.0,
            learn_shape: true,
            report_lag: 2,
        }
    }
}

impl CorrectionConfig {
    /// Checks the values (the RON parameters of the `landmarks` stage, `track` flags).
    pub fn validate(&self) -> Result<(), CorrectError> {
        let bad = |m: String| Err(CorrectError::Config(m));
        if self.delay == 0 {
            return bad("delay must be at least 1 frame (the check of frame n is applied at frame n + delay)".into());
        }
        if !(self.gain > 0.0 && self.gain <= 1.0) {
            return bad(format!("gain must lie in (0, 1], got {}", self.gain));
        }
        if !(self.dead_band.is_finite()
            && self.dead_band >= 0.0
            && self.reset_above.is_finite()
            && self.reset_above > self.dead_band
            && self.lost_above.is_finite()
            && self.lost_above >= self.reset_above)
        {
            return bad(format!(
                "need 0 ≤ dead_band < reset_above ≤ lost_above (finite), got {}, {} and {}",
                self.dead_band, self.reset_above, self.lost_above
            ));
        }
        if !(self.max_fit_nme.is_finite() && self.max_fit_nme > 0.0) {
            return bad(format!(
                "max_fit_nme must be a positive number, got {}",
                self.max_fit_nme
            ));
        }
        if !(0.0..=1.0).contains(&self.offset_gain) {
            return bad(format!(
                "offset_gain must lie in [0, 1], got {}",
                self.offset_gain
            ));
        }
        if self
            .on_residual
            .is_some_and(|r| !(r.is_finite() && r > 0.0))
        {
            return bad("on_residual must be a positive number".into());
        }
        if self.report_lag > MAX_REPORT_LAG {
            return bad(format!(
                "report_lag must be at most {MAX_REPORT_LAG} frames, got {}",
                self.report_lag
            ));
        }
        Ok(())
    }

    /// Whether the tracked frame `since` frames after the acquisition, with pose residual
    /// `pose_residual`, is checked. One function for every runner, so that the library
    /// and the pipeline check the same frames.
    pub fn wants(&self, since: u64, pose_residual: f64) -> bool {
        (self.every > 0 && since > 0 && since.is_multiple_of(self.every as u64))
            || self.on_residual.is_some_and(|r| pose_residual > r)
    }
}

/// What a check found on its frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "outcome", rename_all = "snake_case")]
pub enum Outcome {
    /// The landmarker found no face in the box.
    NoFace,
    /// The model does not fit the landmarks (mean point error over eye distance).
    Untrusted {
        /// The fit's normalised mean point error.
        fit_nme: f64,
    },
    /// The landmarks, fitted.
    Fitted {
        /// The fitted state.
        fitted: State,
        /// The disagreement of the tracked and the fitted state (module documentation).
        disagreement: f64,
        /// The fit's normalised mean point error (the model's misfit to the points).
        fit_nme: f64,
        /// The person's shape units fitted to these landmarks too
        /// ([`crate::fit::fit_shape_to_state`], from the fitted state and the subject's
        /// shape), what [`LearnedShape`] averages; empty when the check does not learn
        /// the shape or that fit failed.
        shape_units: Vec<f64>,
    },
}

/// The answer of the check of one frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    /// The frame checked.
    pub frame: u64,
    /// The tracked state of that frame (what the fit started from).
    pub tracked: State,
    /// What was found.
    pub outcome: Outcome,
}

/// What applying an [`Observation`] did.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Action {
    /// Nothing: no face, or landmarks not trusted.
    Gated,
    /// Nothing: the state agrees with the landmarks within the dead band.
    Agreed,
    /// Part of the difference applied.
    Blend,
    /// The whole difference applied, references reset to their anchors.
    Reset,
    /// The track is lost.
    Lost,
}

impl Action {
    /// `gated`, `blend`, `reset` or `lost`.
    pub fn as_str(self) -> &'static str {
        match self {
            Action::Gated => "gated",
            Action::Agreed => "agreed",
            Action::Blend => "blend",
            Action::Reset => "reset",
            Action::Lost => "lost",
        }
    }
}

/// The 68 iBUG points the model puts at `pts` (the tracker's 113 projected vertices):
/// the vertex of each of the 46 [`CORRESPONDENCES`], NaN for the 22 points without one.
/// What a [`Landmarker`] is run near.
pub fn expected_landmarks(pts: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let mut out = vec![[f64::NAN; 2]; crate::io::pts::N_PTS];
    for &(i, v) in &CORRESPONDENCES {
        out[i] = pts[v];
    }
    out
}

/// The landmarks' outer-eye-corner distance (iBUG 36 and 45), pixels: the NME's unit.
pub fn eye_distance(landmarks: &[[f64; 2]]) -> f64 {
    let (a, b) = (landmarks[36], landmarks[45]);
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Mean distance between the 46 scored vertices of `a` and `b` (projected vertices),
/// pixels.
pub fn mean_vertex_distance(a: &[[f64; 2]], b: &[[f64; 2]]) -> f64 {
    let sum: f64 = CORRESPONDENCES
        .iter()
        .map(|&(_, v)| (a[v][0] - b[v][0]).hypot(a[v][1] - b[v][1]))
        .sum();
    sum / CORRESPONDENCES.len() as f64
}

/// The fit of the checks: landmark residuals in percent of the face width, the shape held;
/// the animation prior as the initialisation's.
fn fit_options() -> FitOptions {
    FitOptions {
        max_iter: 30,
        ..FitOptions::default()
    }
}

/// Levenberg–Marquardt iterations of a check's shape fit, from where its pose fit ended.
/// Measured on the four public clips (docs/correction.md): 2, 5 and 30 give the same
/// NME within 0.04 points (single_face.mp4: 4.60 % each, with the fits' Jacobian in
/// closed form); more only costs time.
const SHAPE_FIT_ITERATIONS: usize = 2;

/// What a check needs of the person tracked: the model, the person's shape units and
/// shape, the camera. Cheap to share between threads ([`Subject::of`] a tracker).
#[derive(Debug, Clone)]
pub struct Subject {
    model: FaceModel,
    shape_units: Vec<f64>,
    gs: Vec<Vector3<f64>>,
    camera: Camera,
}

impl Subject {
    /// The person `tracker` follows.
    pub fn of(tracker: &Tracker) -> Self {
        let model = tracker.model().clone();
        let shape_units = tracker.shape_units().to_vec();
        let gs = model.shape(&shape_units);
        Self {
            model,
            shape_units,
            gs,
            camera: *tracker.camera(),
        }
    }

    /// The person of `shape_units` of `model`, seen by `camera` (what a check sent to
    /// another process carries).
    pub fn new(model: &FaceModel, shape_units: &[f64], camera: Camera) -> Self {
        Self {
            model: model.clone(),
            shape_units: shape_units.to_vec(),
            gs: model.shape(shape_units),
            camera,
        }
    }

    /// The person's shape units.
    pub fn shape_units(&self) -> &[f64] {
        &self.shape_units
    }

    /// The camera.
    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    /// The 113 projected vertices at `b`.
    pub fn project(&self, b: &State) -> Vec<[f64; 2]> {
        let mut out = vec![[0.0; 2]; self.gs.len()];
        self.model.project(&self.gs, b, &self.camera, &mut out);
        out
    }
}

/// The check of a tracked frame `seq` at `state`: the landmarks in the box of `state`,
/// fitted from it (module documentation); with `learn_shape`
/// ([`CorrectionConfig::learn_shape`]) the shape units are fitted too.
pub fn observe(
    landmarker: &dyn Landmarker,
    subject: &Subject,
    frame: &FrameView<'_>,
    seq: u64,
    state: &State,
    learn_shape: bool,
) -> Result<Observation, CorrectError> {
    let tracked_pts = subject.project(state);
    let outcome = match landmarker.locate(frame, &expected_landmarks(&tracked_pts))? {
        None => Outcome::NoFace,
        Some(lm) => fitted_outcome(subject, state, &tracked_pts, &lm, learn_shape)?,
    };
    Ok(Observation {
        frame: seq,
        tracked: *state,
        outcome,
    })
}

fn fitted_outcome(
    subject: &Subject,
    state: &State,
    tracked_pts: &[[f64; 2]],
    lm: &[[f64; 2]],
    learn_shape: bool,
) -> Result<Outcome, CorrectError> {
    if lm.len() != crate::io::pts::N_PTS {
        return Err(CorrectError::Landmarker(format!(
            "{} points, expected {} (iBUG order)",
            lm.len(),
            crate::io::pts::N_PTS
        )));
    }
    let eye = eye_distance(lm);
    if !(eye.is_finite() && eye > 1.0) {
        return Ok(Outcome::Untrusted {
            fit_nme: f64::INFINITY,
        });
    }
    let fit = match fit_to_state(
        &subject.model,
        &subject.shape_units,
        state,
        &LANDMARK_ANIMATION,
        lm,
        &subject.camera,
        &fit_options(),
    ) {
        Ok(f) => f,
        Err(FitError::Diverged) | Err(FitError::Degenerate(_)) | Err(FitError::NonFinite(_)) => {
            return Ok(Outcome::Untrusted {
                fit_nme: f64::INFINITY,
            })
        }
        Err(e) => return Err(CorrectError::Landmarker(e.to_string())),
    };
    let fit_nme = fit.per_point_px.iter().sum::<f64>() / fit.per_point_px.len() as f64 / eye;
    let fitted_pts = subject.project(&fit.state);
    let disagreement = mean_vertex_distance(tracked_pts, &fitted_pts) / eye;
    // The shape, from where the pose fit ended: a few iterations. A failed shape fit
    // leaves the check's answer as it is, without a shape.
    let shape_units = if learn_shape {
        fit_shape_to_state(
            &subject.model,
            &subject.shape_units,
            &fit.state,
            &LANDMARK_ANIMATION,
            lm,
            &subject.camera,
            &FitOptions {
                max_iter: SHAPE_FIT_ITERATIONS,
                ..fit_options()
            },
        )
        .map(|f| f.shape_units)
        .unwrap_or_default()
    } else {
        Vec::new()
    };
    Ok(Outcome::Fitted {
        fitted: fit.state,
        disagreement,
        fit_nme,
        shape_units,
    })
}

/// Checks made on a thread of their own, beside the tracking: [`CheckWorker::request`]
/// returns at once, [`CheckWorker::take`] waits for a check's answer. The answers are those
/// of [`observe`] on the same input (the worker calls it), so a session that takes each
/// answer at its fixed frame gives the same states as one that checks inline.
pub struct CheckWorker {
    tx: Option<crossbeam_channel::Sender<CheckJob>>,
    rx: crossbeam_channel::Receiver<(u64, Result<Observation, CorrectError>)>,
    handle: Option<std::thread::JoinHandle<()>>,
}

struct CheckJob {
    tag: u64,
    learn_shape: bool,
    subject: std::sync::Arc<Subject>,
    frame: crate::frame::Frame,
    seq: u64,
    state: State,
}

impl std::fmt::Debug for CheckWorker {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CheckWorker").finish_non_exhaustive()
    }
}

impl CheckWorker {
    /// A worker thread checking with `landmarker`.
    pub fn spawn(landmarker: std::sync::Arc<dyn Landmarker>) -> Result<Self, CorrectError> {
        let (tx, jobs) = crossbeam_channel::unbounded::<CheckJob>();
        let (done, rx) = crossbeam_channel::unbounded();
        let handle = std::thread::Builder::new()
            .name("landmark-checks".into())
            .spawn(move || {
                for j in jobs {
                    let answer = j
                        .frame
                        .view()
                        .map_err(|e| CorrectError::Landmarker(e.to_string()))
                        .and_then(|v| {
                            let lm = landmarker.as_ref();
                            observe(lm, &j.subject, &v, j.seq, &j.state, j.learn_shape)
                        });
                    if done.send((j.tag, answer)).is_err() {
                        break;
                    }
                }
            })
            .map_err(|e| CorrectError::Landmarker(format!("cannot start the check thread: {e}")))?;
        Ok(Self {
            tx: Some(tx),
            rx,
            handle: Some(handle),
        })
    }

    /// Queues the check of frame `seq` at `state` (a copy of the frame is taken), tagged
    /// `tag` (answers come back with it, in the order asked); `learn_shape` as in
    /// [`observe`].
    pub fn request(
        &self,
        tag: u64,
        learn_shape: bool,
        subject: std::sync::Arc<Subject>,
        frame: &FrameView<'_>,
        seq: u64,
        state: &State,
    ) -> Result<(), CorrectError> {
        let job = CheckJob {
            tag,
            learn_shape,
            subject,
            frame: frame.to_owned_frame(),
            seq,
            state: *state,
        };
        self.tx
            .as_ref()
            .and_then(|tx| tx.send(job).ok())
            .ok_or_else(|| CorrectError::Landmarker("the check thread has stopped".into()))
    }

    /// The next answer, in the order asked (waits for it).
    pub fn take(&self) -> Result<(u64, Result<Observation, CorrectError>), CorrectError> {
        self.rx
            .recv()
            .map_err(|_| CorrectError::Landmarker("the check thread has stopped".into()))
    }
}

impl Drop for CheckWorker {
    fn drop(&mut self) {
        self.tx = None;
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// What an observation calls for (module documentation).
pub fn decide(config: &CorrectionConfig, obs: &Observation) -> Action {
    match &obs.outcome {
        Outcome::NoFace => Action::Gated,
        Outcome::Untrusted { .. } => Action::Gated,
        Outcome::Fitted { fit_nme, .. }
            if !fit_nme.is_finite() || *fit_nme > config.max_fit_nme =>
        {
            Action::Gated
        }
        Outcome::Fitted { disagreement, .. } if *disagreement > config.lost_above => Action::Lost,
        Outcome::Fitted { disagreement, .. } if *disagreement > config.reset_above => Action::Reset,
        Outcome::Fitted { disagreement, .. } if *disagreement > config.dead_band => Action::Blend,
        Outcome::Fitted { .. } => Action::Agreed,
    }
}

/// The state entries a correction moves: the pose and the shown animation parameters.
fn corrected_entries() -> impl Iterator<Item = usize> {
    (0..N_POSE).chain(LANDMARK_ANIMATION.iter().map(|a| N_POSE + a))
}

/// Applies `obs` to `tracker` before the frame `obs.frame + delay` is tracked: moves its
/// state by the difference measured at `obs.frame` (the blend's share of it, or all of it
/// for a reset) and, for a reset, sets each SFI's reference to its anchor. Returns what it
/// did; on every other action the tracker is unchanged.
pub fn apply(
    config: &CorrectionConfig,
    tracker: &mut Tracker,
    obs: &Observation,
) -> Result<Action, CorrectError> {
    let action = decide(config, obs);
    let Outcome::Fitted {
        fitted,
        disagreement,
        ..
    } = &obs.outcome
    else {
        return Ok(action);
    };
    let w = match action {
        Action::Blend => config.gain * (1.0 - config.dead_band / disagreement),
        Action::Reset => 1.0,
        Action::Gated | Action::Agreed | Action::Lost => return Ok(action),
    };
    let mut b = *tracker.state();
    for i in corrected_entries() {
        b[i] += w * (fitted[i] - obs.tracked[i]);
    }
    tracker.set_state(b);
    if action == Action::Reset {
        let anchors: Vec<Vec<f32>> = tracker.anchors().to_vec();
        for (k, a) in anchors.iter().enumerate() {
            tracker.set_reference(k, a)?;
        }
    }
    Ok(action)
}

/// The output offset of a track (module documentation): added to the tracker's state to
/// give the frame's reported state. Zero at the start of every track.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Offset(pub State);

impl Default for Offset {
    fn default() -> Self {
        Self([0.0; crate::model::N_STATE])
    }
}

impl Offset {
    /// Moves the offset by `config.offset_gain` toward the bias `obs` measured,
    /// `b_fit(n) − b(n)`, after a blend, and toward 0 after a check that agreed or a reset
    /// (module documentation). Gated and lost checks leave it unchanged. Only the pose and
    /// the shown animation parameters move.
    pub fn update(&mut self, config: &CorrectionConfig, obs: &Observation, action: Action) {
        let Outcome::Fitted { fitted, .. } = &obs.outcome else {
            return;
        };
        let share = match action {
            Action::Agreed | Action::Reset => 0.0,
            Action::Blend => 1.0,
            Action::Gated | Action::Lost => return,
        };
        let g = config.offset_gain;
        for i in corrected_entries() {
            let target = share * (fitted[i] - obs.tracked[i]);
            self.0[i] += g * (target - self.0[i]);
        }
    }

    /// The state reported for the tracker's state `b`: `b + offset`.
    pub fn applied_to(&self, b: &State) -> State {
        let mut out = *b;
        for (o, d) in out.iter_mut().zip(&self.0) {
            *o += d;
        }
        out
    }

    /// Whether the offset is zero (the reported state is the tracker's).
    pub fn is_zero(&self) -> bool {
        self.0.iter().all(|v| *v == 0.0)
    }
}

/// The person's shape as a track's checks learn it (module documentation): the running
/// mean of the shape units of the acquisition and of every check that agreed or blended.
/// Empty at the start of every track (the tracker's own shape is the one reported).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LearnedShape {
    /// The mean shape units (empty: nothing learned yet).
    pub units: Vec<f64>,
    /// How many shapes the mean holds, the acquisition's included (0: nothing learned).
    pub samples: u32,
}

impl LearnedShape {
    /// Adds the shape units `obs` fitted, when `action` is a check that agreed or
    /// blended and `config.learn_shape`; `acquired` (the tracker's shape units) is the
    /// mean's first sample. Returns whether the mean changed.
    pub fn update(
        &mut self,
        config: &CorrectionConfig,
        acquired: &[f64],
        obs: &Observation,
        action: Action,
    ) -> bool {
        let Outcome::Fitted { shape_units, .. } = &obs.outcome else {
            return false;
        };
        if !(config.learn_shape && matches!(action, Action::Agreed | Action::Blend))
            || shape_units.len() != acquired.len()
            || !shape_units.iter().all(|v| v.is_finite())
        {
            return false;
        }
        if self.samples == 0 {
            self.units = acquired.to_vec();
            self.samples = 1;
        }
        self.samples += 1;
        let n = f64::from(self.samples);
        for (m, v) in self.units.iter_mut().zip(shape_units) {
            *m += (v - *m) / n;
        }
        true
    }

    /// The learned shape units, or `None` while no check added one (the tracker's shape
    /// is the person's).
    pub fn units(&self) -> Option<&[f64]> {
        (self.samples > 1).then_some(self.units.as_slice())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fitted(disagreement: f64, fit_nme: f64) -> Observation {
        Observation {
            frame: 10,
            tracked: [0.0; crate::model::N_STATE],
            outcome: Outcome::Fitted {
                fitted: [0.0; crate::model::N_STATE],
                disagreement,
                fit_nme,
                shape_units: Vec::new(),
            },
        }
    }

    #[test]
    fn decisions_follow_the_thresholds() {
        let c = CorrectionConfig::default();
        assert_eq!(decide(&c, &fitted(0.01, 0.03)), Action::Agreed);
        assert_eq!(decide(&c, &fitted(0.03, 0.03)), Action::Agreed);
        assert_eq!(decide(&c, &fitted(0.031, 0.03)), Action::Blend);
        assert_eq!(decide(&c, &fitted(0.08, 0.03)), Action::Blend);
        assert_eq!(decide(&c, &fitted(0.0801, 0.03)), Action::Reset);
        assert_eq!(decide(&c, &fitted(0.25, 0.03)), Action::Reset);
        assert_eq!(decide(&c, &fitted(0.26, 0.03)), Action::Lost);
        assert_eq!(decide(&c, &fitted(0.01, 0.2)), Action::Gated);
        assert_eq!(decide(&c, &fitted(0.01, f64::NAN)), Action::Gated);
        let none = Observation {
            outcome: Outcome::NoFace,
            ..fitted(0.0, 0.0)
        };
        assert_eq!(decide(&c, &none), Action::Gated);
    }

    #[test]
    fn the_offset_follows_the_bias_blends_measure() {
        let n = crate::model::N_STATE;
        let mut obs = fitted(0.05, 0.03);
        let mut b_fit = [0.0; crate::model::N_STATE];
        for (i, v) in b_fit.iter_mut().enumerate() {
            *v = i as f64 + 1.0;
        }
        obs.tracked[0] = 0.5;
        obs.outcome = Outcome::Fitted {
            fitted: b_fit,
            disagreement: 0.05,
            fit_nme: 0.03,
            shape_units: Vec::new(),
        };
        let half = CorrectionConfig {
            offset_gain: 0.5,
            ..CorrectionConfig::default()
        };
        let mut o = Offset::default();
        assert!(o.is_zero());
        o.update(&half, &obs, Action::Blend);
        // Half of the bias b_fit − b: (1 − 0.5) / 2 for rx, (i + 1) / 2 for the others
        // moved; the eyeball yaws (not shown by the landmarks) stay 0.
        assert_eq!(o.0[0], 0.25);
        assert_eq!(o.0[1], 1.0);
        assert_eq!(o.0[N_POSE + 6], (N_POSE + 7) as f64 / 2.0);
        assert_eq!(o.0[N_POSE + 7], 0.0);
        assert_eq!(o.0[n - 1], 0.0);
        // Again with the same bias: halfway from 0.5·bias to the bias.
        o.update(&half, &obs, Action::Blend);
        assert_eq!(o.0[1], 1.5);
        // A check that agreed: halfway back to 0.
        o.update(&half, &obs, Action::Agreed);
        assert_eq!(o.0[1], 0.75);
        // Gated and lost checks leave it alone.
        let before = o;
        o.update(&half, &obs, Action::Gated);
        o.update(&half, &obs, Action::Lost);
        assert_eq!(o, before);
        // Gain 1 (the default): the last bias.
        o.update(&CorrectionConfig::default(), &obs, Action::Blend);
        assert_eq!(o.0[1], 2.0);
        assert_eq!(o.0[0], 0.5);
        let b = [1.0; crate::model::N_STATE];
        let out = o.applied_to(&b);
        assert_eq!(out[0], 1.5);
        assert_eq!(out[n - 1], 1.0);
        // A reset moved the tracker itself: the offset goes back to 0.
        o.update(&CorrectionConfig::default(), &obs, Action::Reset);
        assert!(o.is_zero());
    }

    #[test]
    fn the_learned_shape_is_the_mean_of_the_acquisition_and_the_checks_that_agree() {
        let c = CorrectionConfig {
            learn_shape: true,
            ..CorrectionConfig::default()
        };
        let with = |su: Vec<f64>| Observation {
            outcome: Outcome::Fitted {
                fitted: [0.0; crate::model::N_STATE],
                disagreement: 0.05,
                fit_nme: 0.03,
                shape_units: su,
            },
            ..fitted(0.05, 0.03)
        };
        let acquired = [1.0, -2.0];
        let mut l = LearnedShape::default();
        assert_eq!(l.units(), None);
        // Resets, losses and gated checks add nothing, nor a check without a shape.
        for a in [Action::Reset, Action::Lost, Action::Gated] {
            assert!(!l.update(&c, &acquired, &with(vec![3.0, 0.0]), a));
        }
        assert!(!l.update(&c, &acquired, &with(Vec::new()), Action::Blend));
        assert!(!l.update(&c, &acquired, &with(vec![f64::NAN, 0.0]), Action::Blend));
        assert_eq!(l.units(), None);
        // A blend: the mean of the acquisition's and the check's.
        assert!(l.update(&c, &acquired, &with(vec![3.0, 0.0]), Action::Blend));
        assert_eq!(l.units(), Some(&[2.0, -1.0][..]));
        // A check that agreed: the mean of the three.
        assert!(l.update(&c, &acquired, &with(vec![5.0, 2.0]), Action::Agreed));
        assert_eq!(l.units(), Some(&[3.0, 0.0][..]));
        assert_eq!(l.samples, 3);
        // Not learning: nothing moves.
        let off = CorrectionConfig {
            learn_shape: false,
            ..c
        };
        assert!(!l.update(&off, &acquired, &with(vec![9.0, 9.0]), Action::Blend));
        assert_eq!(l.samples, 3);
    }

    #[test]
    fn the_schedule_counts_from_the_acquisition() {
        let c = CorrectionConfig::default();
        let checked: Vec<u64> = (0..16).filter(|&s| c.wants(s, 0.5)).collect();
        assert_eq!(checked, vec![5, 10, 15]);
        let every = CorrectionConfig {
            every: 1,
            ..c.clone()
        };
        assert_eq!((0..4).filter(|&s| every.wants(s, 0.5)).count(), 3);
        let trigger = CorrectionConfig {
            every: 0,
            on_residual: Some(0.8),
            ..c
        };
        assert!(!trigger.wants(5, 0.5));
        assert!(trigger.wants(3, 0.9));
    }

    #[test]
    fn bad_configurations_are_errors() {
        let ok = CorrectionConfig::default();
        assert!(ok.validate().is_ok());
        for bad in [
            CorrectionConfig {
                delay: 0,
                ..ok.clone()
            },
            CorrectionConfig {
                gain: 0.0,
                ..ok.clone()
            },
            CorrectionConfig {
                gain: 1.5,
                ..ok.clone()
            },
            CorrectionConfig {
                reset_above: 0.3,
                lost_above: 0.2,
                ..ok.clone()
            },
            CorrectionConfig {
                dead_band: 0.1,
                ..ok.clone()
            },
            CorrectionConfig {
                max_fit_nme: f64::NAN,
                ..ok.clone()
            },
            CorrectionConfig {
                offset_gain: 1.5,
                ..ok.clone()
            },
            CorrectionConfig {
                offset_gain: f64::NAN,
                ..ok.clone()
            },
            CorrectionConfig {
                on_residual: Some(-1.0),
                ..ok.clone()
            },
            CorrectionConfig {
                report_lag: MAX_REPORT_LAG + 1,
                ..ok.clone()
            },
        ] {
            let e = bad.validate().unwrap_err().to_string();
            assert!(e.starts_with("correction configuration:"), "{e}");
        }
    }
}
