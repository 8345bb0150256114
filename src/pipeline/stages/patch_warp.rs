//! The patch-warp stage's logic ([`PatchWarp`]): the patch a CCA stage asks for, warped
//! at the state of its request from the frame of that request.

use super::*;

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
