//! The CCA stages' logic ([`CcaStage`]): one trained SFI and its iterations on
//! (frame, state), independent of the transport.

use super::*;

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
        state.lineage[LINEAGE_SFI + self.sfi] = crate::pipeline::messages::monotonic_ns();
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
