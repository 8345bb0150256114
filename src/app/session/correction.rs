//! The drift correction's part of a [`Session`]: the checks it schedules, their
//! answers applied `delay` frames later (a blend, a reset, a loss), and what a frame
//! reports with them: the output offset and the learned shape
//! ([`crate::track::correct`]; docs/correction.md).

use super::{AppError, Event, FrameOutcome, Session};
use crate::frame::FrameView;
use crate::io::states_csv::Status;
use crate::model::State;
use crate::track::correct::{
    self, Action, CheckWorker, CorrectionConfig, Landmarker, LearnedShape, Observation, Offset,
    Outcome, Subject,
};
use crate::track::health::LossReason;
use crate::track::Tracker;
use serde::Serialize;

/// How many landmark checks a session made and what they did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct CorrectionCounts {
    /// Checks applied (each on its frame `n + delay`).
    pub checked: u64,
    /// Gated: no face found, or landmarks the model does not fit.
    pub gated: u64,
    /// Within the dead band: nothing to correct.
    pub agreed: u64,
    /// Blends.
    pub blend: u64,
    /// Resets.
    pub reset: u64,
    /// Tracks judged lost.
    pub lost: u64,
}

/// The drift correction's part of a session.
pub(super) struct Correction {
    pub(super) config: CorrectionConfig,
    /// The session's own landmarker (else checks come from outside).
    pub(super) landmarker: Option<std::sync::Arc<dyn Landmarker>>,
    /// The thread that runs the session's checks (started at the first).
    pub(super) worker: Option<CheckWorker>,
    /// The person of the current track, as the checks need it: with the learned shape
    /// (built again when it changes).
    pub(super) subject: Option<std::sync::Arc<Subject>>,
    /// The current track's number: answers of an earlier track's checks are void.
    pub(super) track: u64,
    /// Frame of the current track's acquisition (the schedule counts from it).
    pub(super) acquired_at: u64,
    /// Checks answered, waiting for their frame, by the frame they apply at.
    pub(super) pending: std::collections::BTreeMap<u64, Observation>,
    /// Frames checked (by the worker or outside) whose answer has not come yet.
    pub(super) requested: Vec<u64>,
    /// A check judged the track lost from this frame on.
    pub(super) lose_at: Option<(u64, LossReason)>,
    /// The frame whose status is `corrected`: a check reset the state it starts from, or
    /// judged the track lost when it begins (`Status::Corrected`).
    pub(super) corrected_at: Option<u64>,
    pub(super) counts: CorrectionCounts,
    /// The output offset of the current track.
    pub(super) offset: Offset,
    /// Whether the current track learns its shape (`learn_shape`, and not a given start
    /// shape).
    pub(super) learning: bool,
    /// The current track's learned shape.
    pub(super) shape: LearnedShape,
    /// The last check asked for, with the person it is of.
    pub(super) last_request: Option<(u64, std::sync::Arc<Subject>)>,
}

impl Correction {
    /// The person of the current track followed by `t`, with the shape learned so far.
    pub(super) fn subject(&mut self, t: &Tracker) -> std::sync::Arc<Subject> {
        let shape = &self.shape;
        self.subject
            .get_or_insert_with(|| {
                std::sync::Arc::new(match shape.units() {
                    Some(su) => Subject::new(t.model(), su, *t.camera()),
                    None => Subject::of(t),
                })
            })
            .clone()
    }
}

impl Session {
    /// Applies the landmark check due at frame `seq`, if any: when frame `seq − 1` is
    /// closed, so that the state frame `seq` starts from and the references sent with
    /// frame `seq − 1` (the pipeline's reference-update) carry it. A loss takes effect
    /// when frame `seq` begins.
    pub(super) fn correct(&mut self, seq: u64) -> Result<(), AppError> {
        let (Some(c), Some(t)) = (self.correction.as_mut(), self.tracker.as_mut()) else {
            return Ok(());
        };
        let delay = c.config.delay as u64;
        if let Some(n) = seq.checked_sub(delay).filter(|n| c.requested.contains(n)) {
            // The answer is due now: wait for the worker (or complain that the outside's
            // answer is late).
            let Some(w) = c.worker.as_ref() else {
                return Err(AppError::Other(format!(
                    "frame {seq}: the landmark check of frame {n} was not given before it was \
                     due (Session::submit_check)"
                )));
            };
            while c.requested.contains(&n) {
                let (track, answer) = w.take().map_err(|e| AppError::Other(e.to_string()))?;
                if track != c.track {
                    continue;
                }
                let obs = answer.map_err(|e| AppError::Other(format!("frame {n}: {e}")))?;
                c.requested.retain(|&f| f != obs.frame);
                c.pending.insert(obs.frame + delay, obs);
            }
        }
        // Checks overtaken by a loss or a new track are void.
        c.pending.retain(|&at, _| at >= seq);
        let Some(obs) = c.pending.remove(&seq) else {
            return Ok(());
        };
        let action = correct::apply(&c.config, t, &obs).unwrap_or_else(|e| {
            tracing::warn!(frame = seq, error = %e, "drift correction not applied");
            Action::Gated
        });
        c.offset.update(&c.config, &obs, action);
        if c.learning && c.shape.update(&c.config, t.shape_units(), &obs, action) {
            c.subject = None;
        }
        let disagreement = match obs.outcome {
            Outcome::Fitted { disagreement, .. } => disagreement,
            _ => f64::NAN,
        };
        tracing::debug!(
            frame = seq,
            checked = obs.frame,
            action = action.as_str(),
            disagreement,
            "landmark check"
        );
        c.counts.checked += 1;
        match action {
            Action::Gated => c.counts.gated += 1,
            Action::Agreed => c.counts.agreed += 1,
            Action::Blend => c.counts.blend += 1,
            Action::Reset => c.counts.reset += 1,
            Action::Lost => c.counts.lost += 1,
        }
        let limit = c.config.lost_above;
        if matches!(action, Action::Reset | Action::Lost) {
            c.corrected_at = Some(seq);
            self.events.push(Event::Corrected {
                frame: seq,
                checked: obs.frame,
                action: action.as_str(),
                disagreement,
            });
        }
        if action == Action::Lost {
            c.lose_at = Some((
                seq,
                LossReason::Landmarks {
                    frame: obs.frame,
                    disagreement,
                    limit,
                },
            ));
        }
        Ok(())
    }

    /// A new track starts at frame `seq`: its checks count from there.
    pub(super) fn restart_correction(&mut self, seq: u64) {
        if let Some(c) = self.correction.as_mut() {
            c.acquired_at = seq;
            c.track += 1;
            c.subject = None;
            c.pending.clear();
            c.requested.clear();
            c.lose_at = None;
            c.offset = Offset::default();
            c.shape = LearnedShape::default();
            c.learning = c.config.learn_shape;
            c.last_request = None;
        }
    }

    /// After a tracked frame `seq` at `state`: checks it when the schedule says so, with
    /// the session's landmarker (or notes it as requested from outside).
    pub(super) fn schedule_check(
        &mut self,
        frame: &FrameView<'_>,
        seq: u64,
        state: &State,
        pose_residual: f64,
    ) -> Result<(), AppError> {
        let (Some(c), Some(t)) = (self.correction.as_mut(), self.tracker.as_mut()) else {
            return Ok(());
        };
        if !c.config.wants(seq - c.acquired_at, pose_residual) {
            return Ok(());
        }
        let subject = c.subject(t);
        if let Some(lm) = &c.landmarker {
            let err = |e: correct::CorrectError| AppError::Other(format!("frame {seq}: {e}"));
            if c.worker.is_none() {
                c.worker = Some(CheckWorker::spawn(lm.clone()).map_err(err)?);
            }
            let learn = c.learning;
            c.worker
                .as_ref()
                .expect("started above")
                .request(c.track, learn, subject.clone(), frame, seq, state)
                .map_err(err)?;
        }
        c.requested.push(seq);
        c.last_request = Some((seq, subject));
        Ok(())
    }

    /// The frames checked so far whose [`Observation`] the session still waits for from
    /// outside (a pipeline's `landmarks` stage; empty with the session's own landmarker),
    /// oldest first. Each must be given with [`Session::submit_check`] before frame
    /// `n + delay − 1` is closed (so `delay` must be at least 2 for checks from outside).
    pub fn requested_checks(&self) -> &[u64] {
        match &self.correction {
            Some(c) if c.landmarker.is_none() => &c.requested,
            _ => &[],
        }
    }

    /// Whether the current track learns the person's shape (`learn_shape`, and a start
    /// shape fitted, not given: [`super::SessionOptions::given_start_shape`]); a check made
    /// outside the session fits the shape units only then.
    pub fn learns_shape(&self) -> bool {
        self.correction.as_ref().is_some_and(|c| c.learning)
    }

    /// The person the check of frame `seq` is of, when the last frame closed asked for
    /// that check ([`Session::requested_checks`]): the tracker's model and camera, and the
    /// shape the checks learned until then (else the tracker's).
    pub fn check_subject(&self, seq: u64) -> Option<&Subject> {
        match self.correction.as_ref()?.last_request.as_ref()? {
            (n, s) if *n == seq => Some(s),
            _ => None,
        }
    }

    /// The answer of a check made outside the session ([`correct::observe`] on the frame
    /// and state of a requested check).
    pub fn submit_check(&mut self, obs: Observation) -> Result<(), AppError> {
        let Some(c) = self.correction.as_mut() else {
            return Err(AppError::Other(format!(
                "a landmark check of frame {} while the session has no drift correction",
                obs.frame
            )));
        };
        let Some(i) = c
            .requested
            .iter()
            .position(|&f| f == obs.frame)
            .filter(|_| c.landmarker.is_none())
        else {
            return Err(AppError::Other(format!(
                "a landmark check of frame {}, which was not requested (requested: {:?})",
                obs.frame, c.requested
            )));
        };
        c.requested.remove(i);
        c.pending.insert(obs.frame + c.config.delay as u64, obs);
        Ok(())
    }

    /// What the drift correction did so far.
    pub fn correction_counts(&self) -> CorrectionCounts {
        self.correction
            .as_ref()
            .map(|c| c.counts)
            .unwrap_or_default()
    }

    /// What is reported of the tracker state `tracker_state` (`own_pts`: its vertices
    /// as the tracker projects them, when the caller has them): the state with the output
    /// offset of the checks applied so far (the one applied at the current frame's start
    /// included), its vertices with the shape learned so far, and that shape's units.
    /// Needs a tracker.
    pub(super) fn reported(
        &mut self,
        tracker_state: &State,
        own_pts: Option<Vec<[f64; 2]>>,
    ) -> (State, Vec<[f64; 2]>, Vec<f64>) {
        let Some(t) = self.tracker.as_mut() else {
            return (*tracker_state, own_pts.unwrap_or_default(), Vec::new());
        };
        let offset = self
            .correction
            .as_ref()
            .map(|c| c.offset)
            .unwrap_or_default();
        let state = if offset.is_zero() {
            *tracker_state
        } else {
            offset.applied_to(tracker_state)
        };
        if let Some(c) = self
            .correction
            .as_mut()
            .filter(|c| c.shape.units().is_some())
        {
            let subject = c.subject(t);
            return (
                state,
                subject.project(&state),
                subject.shape_units().to_vec(),
            );
        }
        let pts = match own_pts.filter(|_| offset.is_zero()) {
            Some(pts) => pts,
            None => t.project_vertices(&state),
        };
        (state, pts, t.shape_units().to_vec())
    }

    /// `out`, the answer of an earlier frame of the track [`Session::epoch`] `epoch`,
    /// reported again with the drift correction known now: its tracker state plus the
    /// output offset of the checks applied so far, its vertices with the shape learned so
    /// far. What `facetrack track --report-lag N` writes (docs/correction.md, "Reporting
    /// a frame later"). `out` is returned as it was when that track has ended (another
    /// epoch, or no face followed), when the frame has no tracker state (lost) and
    /// without a drift correction.
    pub fn report_again(&mut self, mut out: FrameOutcome, epoch: u32) -> FrameOutcome {
        if epoch != self.epoch
            || out.status == Status::Lost
            || self.correction.is_none()
            || self.tracker.is_none()
        {
            return out;
        }
        (out.state, out.pts, out.shape_units) = self.reported(&out.tracker_state, None);
        out
    }

    /// Whether a landmark check corrected frame `seq` (its status is then `corrected`);
    /// forgets the mark.
    pub(super) fn corrected(&mut self, seq: u64) -> bool {
        self.correction.as_mut().and_then(|c| c.corrected_at.take()) == Some(seq)
    }
}
