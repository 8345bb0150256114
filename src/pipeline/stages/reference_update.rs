//! The reference-update stage's logic ([`ReferenceUpdate`]): the session of the clip over
//! the tracker whose references it updates, independent of the transport.

use super::*;

/// What the reference-update stage sends after a frame.
#[derive(Debug, Clone)]
pub struct FrameOutputs {
    /// One update per SFI, in SFI order, each the whole new `x_ref`: after a frame
    /// that leaves a face followed (`tracked`, or the acquisition frame of a new
    /// tracker), except frame 0; none after a `lost` frame.
    pub references: Vec<RefUpdate>,
    /// The final states to send, in frame order: the frame's own, or with a report lag
    /// ([`crate::track::correct::CorrectionConfig::report_lag`]) that of the frame
    /// `report_lag` before, reported again with the checks applied by now (none for the
    /// first `report_lag` frames; the rest come from [`ReferenceUpdate::finish`]).
    pub finals: Vec<FinalStateMsg>,
    /// With a drift correction by a `landmarks` stage: the check of this frame, when the
    /// correction's schedule names it.
    pub check: Option<crate::pipeline::messages::CheckMsg>,
}

/// What reference-update does with a new frame ([`ReferenceUpdate::on_frame`]).
// Returned once per frame and matched at once: boxing either variant would only add an
// allocation per frame.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone)]
pub enum FrameStep {
    /// A face is followed: this seed (the state of the frame before) goes to the first
    /// CCA stage, and the frame closes with [`ReferenceUpdate::on_state`].
    Seed(StateMsg),
    /// No face is followed: the frame was searched for one, and is closed.
    Closed(FrameOutputs),
}

/// The reference-update stage: the [`Session`] of the clip (shot cuts, the loss
/// judgement, the face search and the training of a re-acquired tracker, as in
/// `facetrack track`), over the tracker whose references it updates. It closes each
/// frame (lost check, residuals, `x̂` per SFI), seeds the next, and publishes each tracker
/// it trains to the other stages ([`Acquisitions`]).
pub struct ReferenceUpdate {
    session: Session,
    run_id: u64,
    last_seq: u64,
    /// The newest epoch published (0: the initialisation's tracker, which the CCA stages
    /// trained themselves).
    published: u32,
    alpha: f32,
    acquisitions: Option<Arc<dyn Acquisitions>>,
    /// The correction's delay, when its checks are made by a `landmarks` stage.
    delay: Option<u64>,
    /// Answers of checks of frames this process has not closed yet: after a restart the
    /// `landmarks` stage sends its last answers again, possibly before this process has
    /// closed (and asked for) their frame again. Taken when it asks.
    early: std::collections::BTreeMap<u64, crate::track::correct::Observation>,
    /// The correction's report lag (0 without one).
    lag: usize,
    /// The final states closed and not yet sent, oldest first, each with its frame's
    /// tracker state: at most `lag` of them.
    held: std::collections::VecDeque<(FinalStateMsg, crate::model::State)>,
}

impl std::fmt::Debug for ReferenceUpdate {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ReferenceUpdate")
            .field("last_seq", &self.last_seq)
            .field("session", &self.session)
            .finish_non_exhaustive()
    }
}

impl ReferenceUpdate {
    /// A stage for frames of `camera` tracked with `config` (its α is the one sent),
    /// judged and re-acquired by `opts`.
    pub fn new(
        model: &FaceModel,
        camera: Camera,
        config: TrackerConfig,
        opts: SessionOptions,
        run_id: u64,
    ) -> Self {
        Self {
            alpha: config.alpha as f32,
            session: Session::new(model, camera, config, opts),
            run_id,
            last_seq: 0,
            published: 0,
            acquisitions: None,
            delay: None,
            early: Default::default(),
            lag: 0,
            held: Default::default(),
        }
    }

    /// A stage whose session corrects the drift with `correction`, its checks made by a
    /// `landmarks` stage ([`FrameOutputs::check`], [`ReferenceUpdate::due_check`],
    /// [`ReferenceUpdate::on_observation`]).
    #[allow(clippy::too_many_arguments)]
    pub fn with_checks(
        model: &FaceModel,
        camera: Camera,
        config: TrackerConfig,
        mut opts: SessionOptions,
        correction: crate::track::correct::CorrectionConfig,
        run_id: u64,
    ) -> Self {
        let delay = correction.delay as u64;
        let lag = correction.report_lag as usize;
        opts.correction = Some(correction);
        Self {
            delay: Some(delay),
            lag,
            held: std::collections::VecDeque::with_capacity(lag + 1),
            ..Self::new(model, camera, config, opts, run_id)
        }
    }

    /// The oldest check whose answer must be given ([`ReferenceUpdate::on_observation`])
    /// before frame `seq` is closed: its correction applies when frame `seq + 1` starts.
    pub fn due_check(&self, seq: u64) -> Option<u64> {
        let delay = self.delay?;
        self.session
            .requested_checks()
            .iter()
            .copied()
            .find(|n| n + delay <= seq + 1)
    }

    /// The answer of a check, from the `landmarks` stage. An answer for a frame the
    /// session no longer waits for (its track ended) is dropped.
    pub fn on_observation(
        &mut self,
        m: &crate::pipeline::messages::ObservationMsg,
    ) -> Result<(), StageError> {
        let obs = m.observation(self.run_id)?;
        if self.session.requested_checks().contains(&obs.frame) {
            self.session.submit_check(obs).map_err(session_err)?;
        } else if obs.frame > self.last_seq && self.early.len() < EARLY_KEPT {
            self.early.insert(obs.frame, obs);
        }
        Ok(())
    }

    /// Publishes re-acquired trackers to `acquisitions` (without, a re-acquisition
    /// fails: the other stages could not follow).
    pub fn with_acquisitions(mut self, acquisitions: Arc<dyn Acquisitions>) -> Self {
        self.acquisitions = Some(acquisitions);
        self
    }

    /// Frame 0 with the tracker of the initialisation (its SFIs hold the frame-0
    /// references; their G are not used), or `None` when the initialisation found no
    /// face: then frame 0 is searched like any frame without a face.
    pub fn start(
        &mut self,
        frame0: &impl FrameInput,
        tracker: Option<Tracker>,
    ) -> Result<FrameOutputs, StageError> {
        let h = frame0.frame_header();
        if h.seq != 0 {
            return Err(StageError::Protocol(format!(
                "started on frame {}, not frame 0",
                h.seq
            )));
        }
        let view = frame0.checked_view()?;
        let outcome = self.session.start(&view, tracker).map_err(session_err)?;
        let mut lineage = [0; N_LINEAGE];
        lineage[LINEAGE_CAPTURE] = h.t_capture_ns;
        self.close(0, outcome, lineage)
    }

    /// A new frame (the one after the last closed): its seed, or, with no face followed,
    /// the frame searched and closed.
    pub fn on_frame(&mut self, frame: &impl FrameInput) -> Result<FrameStep, StageError> {
        self.on_frame_prepared(frame, None)
    }

    /// The shot-cut signature of `frame` ([`Session::cut_signature`]), computed ahead:
    /// while the state of the frame before is awaited, `frame` (already here with two
    /// frames in flight) can be summarised, and [`ReferenceUpdate::on_frame_prepared`]
    /// then takes it, with the same answer, off the critical path.
    pub fn cut_signature(
        &self,
        frame: &impl FrameInput,
    ) -> Result<crate::track::health::CutSignature, StageError> {
        Ok(self.session.cut_signature(&frame.checked_view()?))
    }

    /// [`ReferenceUpdate::on_frame`] with `frame`'s signature from
    /// [`ReferenceUpdate::cut_signature`].
    pub fn on_frame_prepared(
        &mut self,
        frame: &impl FrameInput,
        cut: Option<crate::track::health::CutSignature>,
    ) -> Result<FrameStep, StageError> {
        let h = *frame.frame_header();
        if h.seq != self.last_seq + 1 {
            return Err(StageError::Protocol(format!(
                "frame {} after frame {}",
                h.seq, self.last_seq
            )));
        }
        let view = frame.checked_view()?;
        let epoch = self.session.epoch();
        let mut lineage = [0; N_LINEAGE];
        lineage[LINEAGE_CAPTURE] = h.t_capture_ns;
        match self.session.begin_prepared(&view, cut) {
            Some(t) => {
                let mut s = StateMsg::new(self.run_id, h.seq, *t.state());
                s.epoch = epoch;
                s.lineage = lineage;
                s.lineage[LINEAGE_SEED] = crate::pipeline::messages::monotonic_ns();
                Ok(FrameStep::Seed(s))
            }
            None => {
                let outcome = self.session.untracked(&view).map_err(session_err)?;
                Ok(FrameStep::Closed(self.close(h.seq, outcome, lineage)?))
            }
        }
    }

    /// Closes the seeded frame: `state` (after the last SFI) on `frame`.
    pub fn on_state(
        &mut self,
        state: StateMsg,
        frame: &impl FrameInput,
    ) -> Result<FrameOutputs, StageError> {
        state.validate(self.run_id)?;
        let frame_seq = frame.frame_header().seq;
        if state.seq != self.last_seq + 1 || frame_seq != state.seq {
            return Err(StageError::Protocol(format!(
                "state {} with frame {frame_seq} after frame {}",
                state.seq, self.last_seq
            )));
        }
        if state.epoch != self.session.epoch() {
            return Err(StageError::Protocol(format!(
                "state {} of tracker {}, the frame was seeded with tracker {}",
                state.seq,
                state.epoch,
                self.session.epoch()
            )));
        }
        let view = frame.checked_view()?;
        let t = self.session.tracker_mut().ok_or_else(|| {
            StageError::Protocol(format!("state {}: no face is followed", state.seq))
        })?;
        let prev = *t.state();
        let res = t.finish_frame(&view, &prev, state.b)?;
        let outcome = self.session.tracked(&view, res).map_err(session_err)?;
        self.close(state.seq, outcome, state.lineage)
    }

    /// The outputs of frame `seq` once the session decided it.
    fn close(
        &mut self,
        seq: u64,
        outcome: FrameOutcome,
        lineage: [u64; N_LINEAGE],
    ) -> Result<FrameOutputs, StageError> {
        let epoch = self.session.epoch();
        if epoch != self.published {
            let t = self.session.tracker().ok_or_else(|| {
                StageError::Protocol(format!("frame {seq}: tracker {epoch} is gone"))
            })?;
            self.acquisitions
                .as_deref()
                .ok_or_else(|| {
                    StageError::Protocol(format!(
                        "frame {seq}: a face was found again, but the other stages cannot \
                         follow it (no run folder to publish its tracker in): run the graph \
                         with `facetrack run`, or set `reacquire: false` on reference-update"
                    ))
                })?
                .publish(epoch, t)?;
            self.published = epoch;
        }
        let mut references = Vec::new();
        if let (true, Some(t)) = (
            seq > 0 && outcome.status != Status::Lost,
            self.session.tracker(),
        ) {
            for (k, sfi) in t.sfis().iter().enumerate() {
                let data: Arc<[f32]> = sfi.x_ref.as_slice().into();
                references.push(RefUpdate {
                    header: RefUpdateHeader {
                        run_id: self.run_id,
                        seq,
                        sfi: k as u32,
                        len: data.len() as u32,
                        alpha: self.alpha,
                        _pad: 0,
                    },
                    data,
                });
            }
        }
        let mut state = StateMsg::new(self.run_id, seq, outcome.state);
        state.status = status_code(outcome.status);
        state.epoch = epoch;
        for (o, r) in state.residuals.iter_mut().zip(&outcome.residuals) {
            *o = *r;
        }
        state.lineage = lineage;
        state.lineage[LINEAGE_FINAL] = crate::pipeline::messages::monotonic_ns();
        let mut vertices = [[f32::NAN; 2]; N_VERTICES];
        for (o, p) in vertices.iter_mut().zip(&outcome.pts) {
            *o = [p[0] as f32, p[1] as f32];
        }
        let mut shape_units = [f64::NAN; crate::pipeline::messages::N_SHAPE_UNITS];
        if outcome.shape_units.len() == shape_units.len() {
            shape_units.copy_from_slice(&outcome.shape_units);
        }
        self.last_seq = seq;
        // The check of this frame, when the session just asked for one.
        let check = match (self.delay, self.session.check_subject(seq)) {
            (Some(_), Some(subject)) if self.session.requested_checks().last() == Some(&seq) => {
                let mut shape_units = [0.0; crate::pipeline::messages::N_SHAPE_UNITS];
                for (o, v) in shape_units.iter_mut().zip(subject.shape_units()) {
                    *o = *v;
                }
                let c = subject.camera();
                Some(crate::pipeline::messages::CheckMsg {
                    run_id: self.run_id,
                    seq,
                    track: u64::from(epoch),
                    learn_shape: u32::from(self.session.learns_shape()),
                    _pad: 0,
                    b: outcome.tracker_state,
                    shape_units,
                    camera: [c.focal, c.cx, c.cy],
                    sent_ns: crate::pipeline::messages::monotonic_ns(),
                })
            }
            _ => None,
        };
        // Its answer may have come already (sent again after this process's restart): it
        // must be the answer for this very state, which a replay closes bit for bit.
        if let Some(obs) = self.early.remove(&seq).filter(|_| check.is_some()) {
            if obs.tracked != outcome.tracker_state {
                return Err(StageError::Protocol(format!(
                    "the landmarks' answer for frame {seq}, which came before its check was \
                     asked for again, was made for another tracked state"
                )));
            }
            self.session.submit_check(obs).map_err(session_err)?;
        }
        self.early.retain(|&f, _| f > seq);
        let own = FinalStateMsg {
            state,
            vertices,
            shape_units,
        };
        self.held.push_back((own, outcome.tracker_state));
        let mut finals = Vec::with_capacity(1);
        while self.held.len() > self.lag {
            if let Some(h) = self.held.pop_front() {
                finals.push(self.release(h));
            }
        }
        Ok(FrameOutputs {
            references,
            finals,
            check,
        })
    }

    /// A held final state, reported again with the checks applied by now
    /// ([`Session::report_again`], as `facetrack track` writes it); as it was without a
    /// lag, for a lost frame and for a frame of a track that has ended. Its lineage's
    /// final stamp is the time it is sent (the hop to the sink is the transport's, and
    /// the end-to-end latency includes the lag).
    fn release(
        &mut self,
        (mut m, tracker_state): (FinalStateMsg, crate::model::State),
    ) -> FinalStateMsg {
        if self.lag == 0 {
            return m;
        }
        m.state.lineage[LINEAGE_FINAL] = crate::pipeline::messages::monotonic_ns();
        let Some(status) = crate::pipeline::messages::status_from_code(m.state.status) else {
            return m;
        };
        let out = FrameOutcome {
            status,
            state: m.state.b,
            tracker_state,
            residuals: Vec::new(),
            pts: Vec::new(),
            shape_units: Vec::new(),
        };
        let again = self.session.report_again(out, m.state.epoch);
        if again.pts.is_empty() {
            return m;
        }
        m.state.b = again.state;
        for (o, p) in m.vertices.iter_mut().zip(&again.pts) {
            *o = [p[0] as f32, p[1] as f32];
        }
        if again.shape_units.len() == m.shape_units.len() {
            m.shape_units.copy_from_slice(&again.shape_units);
        }
        m
    }

    /// The final states still held at the end of the stream, reported with the checks
    /// applied by then, in frame order.
    pub fn finish(&mut self) -> Vec<FinalStateMsg> {
        let held: Vec<_> = self.held.drain(..).collect();
        held.into_iter().map(|h| self.release(h)).collect()
    }

    /// The last frame closed.
    pub fn last_seq(&self) -> u64 {
        self.last_seq
    }

    /// The session (its events: cuts, losses, acquisitions).
    pub fn session(&self) -> &Session {
        &self.session
    }

    /// What a restarted stage needs to take over after the last frame closed, with the
    /// last final states sent.
    pub fn checkpoint(
        &self,
        finals: Vec<FinalStateMsg>,
    ) -> crate::pipeline::recovery::ReferenceCheckpoint {
        let t = self.session.tracker();
        crate::pipeline::recovery::ReferenceCheckpoint {
            seq: self.last_seq,
            b: t.map(|t| *t.state())
                .unwrap_or([f64::NAN; crate::model::N_STATE]),
            references: t
                .map(|t| t.sfis().iter().map(|s| s.x_ref.clone()).collect())
                .unwrap_or_default(),
            anchors: t.map(|t| t.anchors().to_vec()).unwrap_or_default(),
            finals,
            held: self.held.iter().copied().collect(),
            session: self.session.snapshot(),
        }
    }

    /// The lengths of the references of the SFIs of `config` on `model` (for the
    /// checkpoint's size, also while no face is followed).
    pub fn reference_lens(
        model: &FaceModel,
        config: &TrackerConfig,
    ) -> Result<Vec<usize>, StageError> {
        config
            .sfis
            .iter()
            .map(|s| Ok(Template::new(model, &s.spec)?.len()))
            .collect()
    }

    /// A restarted stage: takes over from checkpoint `ckpt`, with the tracker it was
    /// following (`tracker`: the initialisation's, or the acquired one of the
    /// checkpoint's epoch, built over any references: the checkpoint's references and
    /// anchors replace them).
    pub fn rejoin(
        &mut self,
        ckpt: &crate::pipeline::recovery::ReferenceCheckpoint,
        tracker: Option<Tracker>,
    ) -> Result<(), StageError> {
        let tracker = match tracker {
            Some(mut t) if ckpt.session.tracking => {
                if ckpt.references.len() != t.sfis().len() {
                    return Err(StageError::Protocol(format!(
                        "the checkpoint has {} references, the tracker {} SFIs",
                        ckpt.references.len(),
                        t.sfis().len()
                    )));
                }
                for (k, r) in ckpt.references.iter().enumerate() {
                    t.set_reference(k, r)?;
                }
                // The anchored update pulls toward the epoch's frame-0 references, not
                // the checkpoint's (a tracker rebuilt from them starts with those).
                for (k, r) in ckpt.anchors.iter().enumerate() {
                    t.set_anchor(k, r)?;
                }
                t.set_state(ckpt.b);
                Some(t)
            }
            _ => None,
        };
        self.session
            .resume(ckpt.session.clone(), tracker)
            .map_err(session_err)?;
        self.last_seq = ckpt.seq;
        self.published = ckpt.session.epoch;
        self.held = ckpt.held.iter().copied().collect();
        Ok(())
    }
}

/// The most early answers kept ([`ReferenceUpdate::on_observation`]): what the
/// `landmarks` stage sends again (`host::CHECKS_KEPT`).
const EARLY_KEPT: usize = 16;

pub(super) fn session_err(e: crate::app::AppError) -> StageError {
    StageError::Session(Box::new(e))
}
