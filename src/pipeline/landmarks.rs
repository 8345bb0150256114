//! The `landmarks` stage: the drift correction's checks off the tracking chain, on the
//! stage runtime ([`super::stage::Stage`]: one implementation, a process over iceoryx2 or
//! a thread in process).
//!
//! Reference-update runs the clip's [`crate::app::session::Session`] with a
//! [`CorrectionConfig`] (this stage's parameters) and no landmarker of its own: after
//! closing a tracked frame `n` that the schedule names, it sends a [`CheckMsg`] (frame,
//! tracked state, the person's shape units and camera) on its `checks` output. This stage
//! runs [`crate::track::correct::observe`] — dlib's 68 points in the box of the tracked
//! state, the model fitted from it with the person's shape held — on frame `n`, and sends
//! the answer back ([`ObservationMsg`]). Reference-update gives it to the session
//! ([`Session::submit_check`](crate::app::session::Session::submit_check)), which applies
//! it when frame `n + delay` starts, exactly as `facetrack track --correct-every E
//! --correct-delay D` does with its worker thread: the states are the library's. The
//! chain does not wait for a check unless its answer is due and late (then
//! reference-update waits on `observations`).
//!
//! # The frames
//!
//! Frame `n` is published before its check, which comes once the chain has closed `n`.
//! Between processes the frames neither wake this stage nor are taken while no check
//! waits ([`Stage::wakes_on`], [`Stage::takes`]): they stay in the frame service's queue
//! in shared memory; a check wakes the stage, which then takes the queued frames up to its
//! own, releases the older ones and reads that one in place. No copy, and one wake-up per
//! check instead of one per frame (docs/speed.md, "The landmarks stage takes only the
//! frames it checks"). The queue keeps the newest frames, at least `delay` + the capture's
//! window + 1 ([`crate::graph::limits`], a delay over 8 counting as 8): as many
//! as the capture can send before the check's answer is due. A restarted process is woken
//! by frames too: the peers send their last checks and frames again as it rejoins, in
//! either order. In one process every frame comes, as shared pixels: the last
//! [`KEEP_FRAMES`] newer than the last check are kept (no copy either).

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::Arc;

use serde::Deserialize;

use super::messages::{CheckMsg, ObservationMsg};
use super::stage::{Inbound, Message, Outputs, Stage, StageContext};
use super::stages::StageError;
use crate::frame::{Frame, FrameView};
use crate::graph::catalogue::{self, KindSpec};
use crate::landmarks::ShapePredictor;
use crate::model::{Camera, FaceModel};
use crate::track::correct::{observe, CorrectionConfig, Subject};

/// Frames kept for the checks to come, in one process (module documentation): a check
/// of frame `n` comes once reference-update closed it, while the capture is at most
/// `max_in_flight` frames ahead.
pub const KEEP_FRAMES: usize = 8;

/// The stage's default nice increment (its `nice` parameter): measured in
/// docs/correction.md ("Cost").
pub const DEFAULT_NICE: i32 = 10;

/// The stage's parameters (the `landmarks` kind of [`catalogue::KINDS`]): the model files,
/// and the correction's [`CorrectionConfig`] (its fields, by the same names).
#[derive(Debug, Clone)]
pub struct LandmarksParams {
    /// The Candide-3 model file (default: the usual search).
    pub model: Option<PathBuf>,
    /// dlib's 68-point model file (default: [`crate::landmarks::model_path`]).
    pub landmarks: Option<PathBuf>,
    /// When to check and what an answer changes.
    pub correction: CorrectionConfig,
    /// The nice increment of the stage's process or thread ([`Stage::nice`]).
    pub nice: i32,
}

impl<'de> Deserialize<'de> for LandmarksParams {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        use serde::de::Error;
        let mut m = serde_json::Map::<String, serde_json::Value>::deserialize(d)?;
        let mut path = |k: &str| {
            m.remove(k)
                .map(serde_json::from_value::<PathBuf>)
                .transpose()
                .map_err(D::Error::custom)
        };
        let (model, landmarks) = (path("model")?, path("landmarks")?);
        let nice = m
            .remove("nice")
            .map(serde_json::from_value::<i32>)
            .transpose()
            .map_err(D::Error::custom)?
            .unwrap_or(DEFAULT_NICE);
        let correction =
            serde_json::from_value(serde_json::Value::Object(m)).map_err(D::Error::custom)?;
        Ok(Self {
            model,
            landmarks,
            correction,
            nice,
        })
    }
}

impl LandmarksParams {
    /// The correction, validated (an unusable combination is an error naming the stage).
    pub fn correction(&self, stage: &str) -> Result<CorrectionConfig, StageError> {
        self.correction
            .validate()
            .map_err(|e| StageError::Protocol(format!("the parameters of stage `{stage}`: {e}")))?;
        Ok(self.correction.clone())
    }
}

/// The correction of reference-update `ru` in `graph`: that of the `landmarks` stage
/// linked to its `observations` input, `None` without one. Both `checks` and
/// `observations` must be linked, or neither (with a report lag, its `end` too: the
/// graph's validator says so).
pub fn correction_of(
    graph: &crate::graph::ValidGraph,
    ru: &str,
) -> Result<Option<CorrectionConfig>, StageError> {
    let obs = graph.links_to(ru, "observations").next();
    let checks = graph.links_from(ru, "checks").next();
    let (obs, _) = match (obs, checks) {
        (None, None) => return Ok(None),
        (Some(o), Some(c)) => (o, c),
        _ => {
            return Err(StageError::Protocol(format!(
                "stage `{ru}`: link both its `checks` output and its `observations` input \
                 (to and from a `landmarks` stage), or neither"
            )))
        }
    };
    let stage = graph.stage(&obs.from.stage).ok_or_else(|| {
        StageError::Protocol(format!("stage `{}` is not in the graph", obs.from.stage))
    })?;
    let params: LandmarksParams = super::stage::params_of(stage)?;
    params.correction(&stage.name).map(Some)
}

/// The stage (module documentation).
pub struct Landmarks {
    model: FaceModel,
    landmarker: Arc<ShapePredictor>,
    /// The last frames newer than the newest check, oldest first (shared pixels in one
    /// process; between processes a frame is only taken while a check waits for it).
    frames: VecDeque<(u64, Arc<Frame>)>,
    /// The newest frame that came.
    newest_frame: Option<u64>,
    /// The newest check that came (checks come in frame order).
    newest_check: Option<u64>,
    /// Checks whose frame has not come yet.
    waiting: Vec<CheckMsg>,
    /// The person of the last check (the same until the track's learned shape changes).
    subject: Option<(Vec<f64>, [f64; 3], Arc<Subject>)>,
    /// Its `learn_shape` parameter: whether a check fits the shape units too.
    learn_shape: bool,
    /// Its `nice` parameter.
    nice: i32,
    /// A restarted process (its checks' frames may come after them).
    restarted: bool,
}

impl Landmarks {
    fn subject(&mut self, c: &CheckMsg) -> Arc<Subject> {
        if let Some((su, cam, s)) = &self.subject {
            if su.as_slice() == c.shape_units.as_slice() && *cam == c.camera {
                return s.clone();
            }
        }
        let camera = Camera {
            focal: c.camera[0],
            cx: c.camera[1],
            cy: c.camera[2],
        };
        let s = Arc::new(Subject::new(&self.model, &c.shape_units, camera));
        self.subject = Some((c.shape_units.to_vec(), c.camera, s.clone()));
        s
    }

    /// Answers check `c` without its frame, which went by untaken: only after a restart
    /// of this stage, or when the frame service's queue dropped it (module
    /// documentation). The check is answered "no face", so nothing is corrected, and
    /// said.
    fn answer_missed(&mut self, c: &CheckMsg, out: &mut Outputs<'_>) -> Result<(), StageError> {
        eprintln!(
            "warning: frame {} is no longer kept (a frame is kept until its check comes, \
             at most {KEEP_FRAMES} in one process): not checked, no correction",
            c.seq
        );
        let obs = crate::track::correct::Observation {
            frame: c.seq,
            tracked: c.b,
            outcome: crate::track::correct::Outcome::NoFace,
        };
        out.send(
            "observations",
            super::stage::Outbound::Observation(ObservationMsg::of(&obs, c)),
        )
    }

    /// Answers check `c` on its frame `view`.
    fn answer(
        &mut self,
        c: &CheckMsg,
        view: &FrameView<'_>,
        out: &mut Outputs<'_>,
    ) -> Result<(), StageError> {
        let subject = self.subject(c);
        let lm = self.landmarker.as_ref();
        // The shape is fitted only when this stage's `learn_shape` allows it and the
        // check's track learns it (not a shape given by an init file).
        let learn = self.learn_shape && c.learn_shape == 1;
        let obs = observe(lm, &subject, view, c.seq, &c.b, learn)?;
        out.send(
            "observations",
            super::stage::Outbound::Observation(ObservationMsg::of(&obs, c)),
        )
    }
}

impl Stage for Landmarks {
    type Params = LandmarksParams;

    fn spec() -> &'static KindSpec {
        catalogue::kind("landmarks").expect("a built-in kind")
    }

    fn new(p: LandmarksParams, ctx: &StageContext) -> Result<Self, StageError> {
        let correction = p.correction(&ctx.name)?;
        let model = FaceModel::load_default(p.model.as_deref())?;
        let landmarker = match &p.landmarks {
            Some(path) => ShapePredictor::load(path).map(Arc::new),
            None => crate::landmarks::shared(),
        }?;
        // The checks read the model all run long, from a cold cache: on huge pages they
        // take about a third less (ShapePredictor::on_huge_pages); the same points. They
        // give up the core between the cascade's levels, so that the chain's processes
        // beside them get it back quickly (ShapePredictor::yielding).
        let landmarker = Arc::new(
            match landmarker.on_huge_pages() {
                Ok(h) => h,
                Err(e) => {
                    tracing::debug!("landmark model on huge pages: {e}; read where it is");
                    (*landmarker).clone()
                }
            }
            .yielding(true),
        );
        Ok(Self {
            model,
            landmarker,
            frames: VecDeque::with_capacity(KEEP_FRAMES + 1),
            newest_frame: None,
            newest_check: None,
            waiting: Vec::new(),
            subject: None,
            learn_shape: correction.learn_shape,
            nice: p.nice,
            restarted: ctx.restart > 0,
        })
    }

    fn on_message(&mut self, m: Inbound<'_>, out: &mut Outputs<'_>) -> Result<(), StageError> {
        match m.message {
            Message::Frame(f) => {
                let seq = f.frame_header().seq;
                self.newest_frame = self.newest_frame.max(Some(seq));
                // Checks of this frame, read in place; and of older ones whose frame went
                // by (answered "not checked").
                let (due, rest): (Vec<CheckMsg>, Vec<CheckMsg>) =
                    self.waiting.drain(..).partition(|c| c.seq <= seq);
                self.waiting = rest;
                let mut view = None;
                for c in &due {
                    if c.seq < seq {
                        self.answer_missed(c, out)?;
                        continue;
                    }
                    if view.is_none() {
                        view = Some(f.checked_view()?);
                    }
                    self.answer(c, view.as_ref().expect("set above"), out)?;
                }
                // A frame no check has come for yet may still be checked: kept (shared,
                // in one process; between processes only taken while a check waits).
                if self.newest_check.is_none_or(|n| seq > n) {
                    self.frames.push_back((seq, f.to_shared()?));
                    while self.frames.len() > KEEP_FRAMES {
                        self.frames.pop_front();
                    }
                }
                Ok(())
            }
            Message::Check(c) => {
                self.newest_check = self.newest_check.max(Some(c.seq));
                let kept = self
                    .frames
                    .iter()
                    .find(|(s, _)| *s == c.seq)
                    .map(|(_, f)| f.clone());
                let seen = self.newest_frame.is_some_and(|n| n >= c.seq);
                let result = match kept {
                    Some(frame) => {
                        let view = frame
                            .view()
                            .map_err(|e| StageError::Protocol(format!("frame {}: {e}", c.seq)))?;
                        self.answer(c, &view, out)
                    }
                    None if seen => self.answer_missed(c, out),
                    None => {
                        self.waiting.push(*c);
                        Ok(())
                    }
                };
                // Checks come in frame order: older frames are not checked any more.
                while self.frames.front().is_some_and(|(s, _)| *s <= c.seq) {
                    self.frames.pop_front();
                }
                result
            }
            other => Err(StageError::Protocol(format!("{other:?} on `{}`", m.port))),
        }
    }

    /// Between processes the frames do not wake the stage: a check does, and its frame
    /// is then in the queue; except in a restarted process (module documentation).
    fn wakes_on(&self, port: &str) -> bool {
        port != "frames" || self.restarted
    }

    /// Frames are taken only while a check waits for its frame: the others stay in
    /// shared memory, uncopied.
    fn takes(&self, port: &str) -> bool {
        port != "frames" || !self.waiting.is_empty()
    }

    fn finish(&mut self) -> Result<(), StageError> {
        match self.waiting.first() {
            None => Ok(()),
            Some(c) => Err(StageError::Protocol(format!(
                "the run ended before frame {} came, which was to be checked",
                c.seq
            ))),
        }
    }

    fn nice(&self) -> i32 {
        self.nice
    }
}
