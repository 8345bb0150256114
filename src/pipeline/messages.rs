//! Every message that travels on a pipeline link, in one place.
//!
//! All headers are `#[repr(C)]`, `Copy`, of fixed size, hold no pointers and have no
//! implicit padding (explicit `_pad` fields are zero), so that the multi-process
//! transport can send them as iceoryx2 `ZeroCopySend` payloads unchanged. Variable-size
//! data (frame pixels, patches) follows a header as a slice: in process it is shared
//! (`Arc<Frame>`, `Arc<[f32]>`), over shared memory it is the sample's slice. A receiver
//! never trusts a size written in a header: [`validate_frame`], [`frame_view`],
//! [`validate_patch`], [`validate_ref_update`], [`StateMsg::validate`] and
//! [`FinalStateMsg::validate`] check every header against the bytes that actually arrived
//! and against the tracker's geometry before anything is read.
//!
//! | message | graph type | header | slice | sent by → to |
//! | --- | --- | --- | --- | --- |
//! | [`FrameHeader`] | `Frame` | run, seq, capture time, geometry, format, payload length | pixels (`u8`) | capture → patch-warp / fused CCA, reference-update |
//! | [`StateMsg`] | `State` | run, seq, `b[15]`, status, residuals, lineage, iteration | – | reference-update → pose → upper → mouth → reference-update; CCA → patch-warp (`requests`) |
//! | [`PatchHeader`] | `Patch` | run, seq, SFI, iteration, length, outside samples | patch (`f32`) | patch-warp → the requesting CCA stage |
//! | [`RefUpdateHeader`] | `RefUpdate` | run, seq, SFI, length, α | new `x_ref` (`f32`) | reference-update → the CCA stage of that SFI |
//! | [`FinalStateMsg`] | `FinalState` | a [`StateMsg`] + the 113 projected vertices + the 14 shape units they were projected with | – | reference-update → sink → custom subscribers |
//! | [`CheckMsg`] | `Check` | run, frame, track, whether the track learns its shape, `b[15]`, the person's 14 shape units and camera | – | reference-update → landmarks (a frame the drift correction checks) |
//! | [`ObservationMsg`] | `Observation` | run, frame, track, outcome, tracked and fitted `b[15]`, disagreement, fit error, the shape units fitted too | – | landmarks → reference-update (the check's answer) |
//!
//! # Sequence numbers and frame 0
//!
//! `seq` is the frame number of the video, from 0. Frame 0 is the training frame: it is
//! not tracked, and its final state is the init state `b0` with status `Init`. Every
//! tracked frame `seq ≥ 1` produces exactly one state on every state link and one final
//! state, so the sink writes one states.csv line per input frame.
//!
//! # Lineage
//!
//! [`StateMsg::lineage`] holds `CLOCK_MONOTONIC` nanosecond stamps ([`monotonic_ns`]),
//! one slot per hop, 0 while unset: [`LINEAGE_CAPTURE`] (frame captured),
//! [`LINEAGE_SEED`] (reference-update sent the seed), [`LINEAGE_SFI`]` + k` (the CCA
//! stage of SFI k sent its result), [`LINEAGE_FINAL`] (reference-update sent the final
//! state), [`LINEAGE_SINK`] (the sink wrote it). The clock is shared by every process of
//! the machine, so stamps from different stage processes compare directly.
//!
//! # Reference updates
//!
//! After frame `t` the reference-update stage performs the tracker's own reference
//! update ([`crate::track::Tracker::reference_update`]: `x_ref ← α·x_ref + (1 − α)·x̂`
//! with `x̂ = W(g(b_t), Y_t)`, on the triangles visible at `b_t`) on its copy of every
//! reference, and sends each SFI's updated `x_ref` (with `α`, for information) to the
//! CCA stage of that SFI, which replaces its reference with it before it corrects frame
//! `t + 1` (a stage about to process state `seq = n` first waits for the update of
//! `seq = n − 1`, for `n ≥ 2`). Sending the result rather than `x̂` keeps the visibility
//! mask in one place and the references bit-identical to the library's. A `lost` frame
//! has no reference update (no face is followed after it).
//!
//! # Re-acquisition
//!
//! Reference-update runs the clip's [`crate::app::session::Session`], as `facetrack
//! track` does: it compares each frame with the previous one (a shot cut ends the
//! track), judges each tracked frame (a loss ends it), and while no face is followed it
//! does not seed the frame but searches it for a face and closes it itself (`lost`, or,
//! with a face, trained on at the detected b0: `init` or `reacquired`). Each tracker it
//! trains is an *epoch* ([`StateMsg::epoch`], 1, 2, …; 0 is the tracker the CCA stages
//! trained on frame 0 from the initialisation): it is published before the first state
//! of the epoch is sent ([`crate::pipeline::stages::Acquisitions`]: a trained-model file
//! in the run folder between processes), and every stage that meets a state of a new
//! epoch (a CCA stage, patch-warp for a request, the sink in process) fetches it first. A
//! CCA stage then takes its SFI's G and x_ref from it and needs the reference update of
//! the acquisition frame next (reference-update sends one after it, the trained x_ref).
//! When frame 0 has no face, the CCA stages and patch-warp start without a person and
//! wait for the first epoch.

use iceoryx2::prelude::ZeroCopySend;
use thiserror::Error;

use crate::frame::{required_len, FrameView, PixelFormat};
use crate::io::states_csv::Status;
use crate::model::{N_STATE, N_VERTICES};

/// Number of lineage slots in a [`StateMsg`].
pub const N_LINEAGE: usize = 8;
/// Number of SFIs the messages carry residuals for (pose, upper face, mouth).
pub const N_SFI: usize = 3;
/// Lineage slot: the capture time of the frame.
pub const LINEAGE_CAPTURE: usize = 0;
/// Lineage slot: reference-update sent the seed state of the frame.
pub const LINEAGE_SEED: usize = 1;
/// Lineage slot of SFI 0 (pose); SFI `k` uses `LINEAGE_SFI + k`.
pub const LINEAGE_SFI: usize = 2;
/// Lineage slot: reference-update sent the final state.
pub const LINEAGE_FINAL: usize = 5;
/// Lineage slot: the sink wrote the final state.
pub const LINEAGE_SINK: usize = 6;
/// Lineage slot of a request to patch-warp: when the CCA stage sent it (unused on
/// state links).
pub const LINEAGE_REQUEST: usize = 7;

/// Largest frame side accepted from a header, pixels.
pub const MAX_FRAME_SIDE: u32 = 16384;
/// Largest patch or reference slice accepted from a header, values.
pub const MAX_PATCH_LEN: u32 = 1 << 20;

/// [`FrameHeader::format`] code of 8-bit gray frames.
pub const FORMAT_GRAY8: u32 = 1;
/// [`FrameHeader::format`] code of 8-bit BGR frames.
pub const FORMAT_BGR8: u32 = 3;

/// A message whose header does not match what arrived, or the tracker's geometry.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum MessageError {
    /// A frame header is inconsistent or does not match its payload.
    #[error("frame {seq}: {reason}")]
    Frame {
        /// The header's sequence number.
        seq: u64,
        /// What is wrong.
        reason: String,
    },
    /// A state message is malformed.
    #[error("state {seq}: {reason}")]
    State {
        /// The header's sequence number.
        seq: u64,
        /// What is wrong.
        reason: String,
    },
    /// A patch header is inconsistent with its payload or template.
    #[error("patch {seq} (SFI {sfi}): {reason}")]
    Patch {
        /// The header's sequence number.
        seq: u64,
        /// The header's SFI index.
        sfi: u32,
        /// What is wrong.
        reason: String,
    },
    /// A check request is malformed.
    #[error("check of frame {seq}: {reason}")]
    Check {
        /// The frame.
        seq: u64,
        /// What is wrong.
        reason: String,
    },
    /// A check's answer is malformed.
    #[error("observation of frame {seq}: {reason}")]
    Observation {
        /// The frame.
        seq: u64,
        /// What is wrong.
        reason: String,
    },
    /// An end-of-stream message is malformed.
    #[error("end of the stream after {frames} frames: {reason}")]
    End {
        /// The frame count it carries.
        frames: u64,
        /// What is wrong.
        reason: String,
    },
    /// A reference update is inconsistent with its payload or template.
    #[error("reference update {seq} (SFI {sfi}): {reason}")]
    RefUpdate {
        /// The header's sequence number.
        seq: u64,
        /// The header's SFI index.
        sfi: u32,
        /// What is wrong.
        reason: String,
    },
}

/// Nanoseconds of `CLOCK_MONOTONIC`, the clock of every lineage stamp.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC is always available on
    // Linux, and on failure `ts` stays zero.
    unsafe {
        libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts);
    }
    (ts.tv_sec as u64)
        .saturating_mul(1_000_000_000)
        .saturating_add(ts.tv_nsec as u64)
}

/// The wire code of a status: `Init` 0, `Tracked` 1, `Lost` 2, `Reacquired` 3, `Gt` 4,
/// `Corrected` 5.
pub fn status_code(s: Status) -> u32 {
    match s {
        Status::Init => 0,
        Status::Tracked => 1,
        Status::Lost => 2,
        Status::Reacquired => 3,
        Status::Gt => 4,
        Status::Corrected => 5,
    }
}

/// The status of a wire code, `None` for an unknown code.
pub fn status_from_code(c: u32) -> Option<Status> {
    Status::ALL.into_iter().find(|s| status_code(*s) == c)
}

/// The wire code of a pixel format ([`FORMAT_GRAY8`], [`FORMAT_BGR8`]).
pub fn format_code(f: PixelFormat) -> u32 {
    match f {
        PixelFormat::Gray8 => FORMAT_GRAY8,
        PixelFormat::Bgr8 => FORMAT_BGR8,
    }
}

/// The pixel format of a wire code, `None` for an unknown code.
pub fn format_from_code(c: u32) -> Option<PixelFormat> {
    match c {
        FORMAT_GRAY8 => Some(PixelFormat::Gray8),
        FORMAT_BGR8 => Some(PixelFormat::Bgr8),
        _ => None,
    }
}

/// Header of one frame (graph type `Frame`): the iceoryx2 user header of a frame sample
/// (written by [`crate::pipeline::ipc::FramePublisher`], checked by every receiver with
/// [`crate::pipeline::ipc::validate_frame`]: never trusted), shared with the in-process
/// transport. The type name stays the one it had in `ipc`, so that the services' type
/// check is unchanged.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("facetrack::pipeline::ipc::FrameHeader")]
pub struct FrameHeader {
    /// The run that produced the frame.
    pub run_id: u64,
    /// Sequence number per publisher, from 0.
    pub seq: u64,
    /// Capture time, `CLOCK_MONOTONIC` nanoseconds ([`monotonic_ns`]).
    pub t_capture_ns: u64,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Bytes from one row to the next.
    pub stride: u32,
    /// Pixel format code ([`FORMAT_GRAY8`], [`FORMAT_BGR8`]).
    pub format: u32,
    /// Payload bytes (must equal the sample's slice length).
    pub payload_len: u64,
}

/// Checks a frame header against the `payload_len` bytes that actually arrived: known
/// format, sides in `1..=MAX_FRAME_SIDE`, stride at least one row, the header's
/// `payload_len` equal to what arrived, and enough bytes for the geometry. Returns the
/// pixel format.
pub fn validate_frame(h: &FrameHeader, payload_len: usize) -> Result<PixelFormat, MessageError> {
    let bad = |reason: String| MessageError::Frame { seq: h.seq, reason };
    let format = format_from_code(h.format)
        .ok_or_else(|| bad(format!("unknown pixel format code {}", h.format)))?;
    if h.width == 0 || h.height == 0 || h.width > MAX_FRAME_SIDE || h.height > MAX_FRAME_SIDE {
        return Err(bad(format!(
            "size {}x{} outside 1..={MAX_FRAME_SIDE}",
            h.width, h.height
        )));
    }
    if h.payload_len != payload_len as u64 {
        return Err(bad(format!(
            "header says {} payload bytes, {payload_len} arrived",
            h.payload_len
        )));
    }
    let needed = required_len(
        h.width as usize,
        h.height as usize,
        h.stride as usize,
        format,
    )
    .map_err(|e| bad(e.to_string()))?;
    if payload_len < needed {
        return Err(bad(format!(
            "{}x{} with stride {} needs {needed} bytes, {payload_len} arrived",
            h.width, h.height, h.stride
        )));
    }
    Ok(format)
}

/// A checked view of a frame that arrived as `header` + `payload`.
pub fn frame_view<'a>(h: &FrameHeader, payload: &'a [u8]) -> Result<FrameView<'a>, MessageError> {
    let format = validate_frame(h, payload.len())?;
    FrameView::new(
        h.width as usize,
        h.height as usize,
        h.stride as usize,
        format,
        payload,
    )
    .map_err(|e| MessageError::Frame {
        seq: h.seq,
        reason: e.to_string(),
    })
}

/// A tracker state on a `State` link (graph type `State`), also the request a CCA stage
/// sends to patch-warp.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("facetrack::StateMsg")]
pub struct StateMsg {
    /// Run identifier.
    pub run_id: u64,
    /// Frame number.
    pub seq: u64,
    /// The state: rx, ry, rz (radians), tx, ty, tz, then the 9 animation parameters.
    pub b: [f64; N_STATE],
    /// Status code ([`status_code`]).
    pub status: u32,
    /// The tracker the state belongs to: 0 for the one trained on frame 0 from the
    /// initialisation, `n` for the n-th one reference-update trained on a face it found
    /// (see "Re-acquisition" in the module documentation).
    pub epoch: u32,
    /// Per-SFI RMS residuals at the final state (0 until reference-update).
    pub residuals: [f64; N_SFI],
    /// `CLOCK_MONOTONIC` ns stamps, see the module documentation.
    pub lineage: [u64; N_LINEAGE],
    /// On a request: the iteration (0-based) of the requesting stage. On a state link:
    /// the iterations the sending CCA stage ran.
    pub stage_iter: u32,
    /// Explicit padding, zero.
    pub _pad1: u32,
}

impl StateMsg {
    /// A message for frame `seq` at state `b`, status `Tracked`, everything else zero.
    pub fn new(run_id: u64, seq: u64, b: [f64; N_STATE]) -> Self {
        Self {
            run_id,
            seq,
            b,
            status: status_code(Status::Tracked),
            epoch: 0,
            residuals: [0.0; N_SFI],
            lineage: [0; N_LINEAGE],
            stage_iter: 0,
            _pad1: 0,
        }
    }

    /// The status, checked.
    pub fn status(&self) -> Result<Status, MessageError> {
        status_from_code(self.status).ok_or_else(|| MessageError::State {
            seq: self.seq,
            reason: format!("unknown status code {}", self.status),
        })
    }

    /// Checks the message of run `run_id`: same run, known status. (A non-finite state
    /// is legal: the reference-update stage turns it into a `Lost` frame.)
    pub fn validate(&self, run_id: u64) -> Result<Status, MessageError> {
        if self.run_id != run_id {
            return Err(MessageError::State {
                seq: self.seq,
                reason: format!("run {:#x}, expected {run_id:#x}", self.run_id),
            });
        }
        self.status()
    }
}

/// Header of a patch (graph type `Patch`), patch-warp's answer to one request; the
/// normalised patch follows as `len` `f32` values.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("facetrack::PatchHeader")]
pub struct PatchHeader {
    /// Run identifier.
    pub run_id: u64,
    /// Frame number of the request.
    pub seq: u64,
    /// SFI index (0 pose, 1 upper face, 2 mouth).
    pub sfi: u32,
    /// Iteration of the request.
    pub stage_iter: u32,
    /// Values that follow.
    pub len: u32,
    /// Samples that fell outside the frame.
    pub outside: u32,
}

/// Checks a patch header against the `payload_len` values that arrived and the
/// receiving stage's template length `expected_len`.
pub fn validate_patch(
    h: &PatchHeader,
    payload_len: usize,
    expected_len: usize,
) -> Result<(), MessageError> {
    let bad = |reason: String| MessageError::Patch {
        seq: h.seq,
        sfi: h.sfi,
        reason,
    };
    if h.sfi as usize >= N_SFI {
        return Err(bad(format!("SFI index must be < {N_SFI}")));
    }
    if h.len > MAX_PATCH_LEN || h.len as usize != payload_len {
        return Err(bad(format!(
            "header says {} values, {payload_len} arrived",
            h.len
        )));
    }
    if payload_len != expected_len {
        return Err(bad(format!(
            "{payload_len} values, the template has {expected_len}"
        )));
    }
    Ok(())
}

/// Header of a reference update (graph type `RefUpdate`); the updated `x_ref` follows as
/// `len` `f32` values (`len = 0`: the frame was lost, keep the reference).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("facetrack::RefUpdateHeader")]
pub struct RefUpdateHeader {
    /// Run identifier.
    pub run_id: u64,
    /// Frame whose final state the reference was updated at.
    pub seq: u64,
    /// SFI index (0 pose, 1 upper face, 2 mouth).
    pub sfi: u32,
    /// Values that follow (0 or the template length).
    pub len: u32,
    /// The forgetting factor α that was applied (`x_ref ← α·x_ref + (1 − α)·x̂`).
    pub alpha: f32,
    /// Explicit padding, zero.
    pub _pad: u32,
}

/// Checks a reference update against the `payload_len` values that arrived and the
/// receiving stage's SFI and template length.
pub fn validate_ref_update(
    h: &RefUpdateHeader,
    payload_len: usize,
    sfi: usize,
    expected_len: usize,
) -> Result<(), MessageError> {
    let bad = |reason: String| MessageError::RefUpdate {
        seq: h.seq,
        sfi: h.sfi,
        reason,
    };
    if h.sfi as usize != sfi {
        return Err(bad(format!("sent to the stage of SFI {sfi}")));
    }
    if h.len > MAX_PATCH_LEN || h.len as usize != payload_len {
        return Err(bad(format!(
            "header says {} values, {payload_len} arrived",
            h.len
        )));
    }
    if payload_len != 0 && payload_len != expected_len {
        return Err(bad(format!(
            "{payload_len} values, the template has {expected_len}"
        )));
    }
    if !(0.0..=1.0).contains(&h.alpha) {
        return Err(bad(format!("alpha {} outside [0, 1]", h.alpha)));
    }
    Ok(())
}

/// The final state of a frame (graph type `FinalState`): the state and the image
/// position of every Candide-3 vertex at it.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("facetrack::FinalStateMsg")]
pub struct FinalStateMsg {
    /// The state, residuals, status and lineage.
    pub state: StateMsg,
    /// Projected vertices, pixels (NaN where a vertex is behind the camera).
    pub vertices: [[f32; 2]; N_VERTICES],
    /// The person's shape units the vertices were projected with (the drift
    /// correction's learned shape, else the tracker's; NaN when lost).
    pub shape_units: [f64; N_SHAPE_UNITS],
}

impl FinalStateMsg {
    /// Checks the message of run `run_id` (see [`StateMsg::validate`]).
    pub fn validate(&self, run_id: u64) -> Result<Status, MessageError> {
        self.state.validate(run_id)
    }
}

/// The end of the stream (graph type `End`): the capture sends it once, after its last
/// frame, with how many frames the run has. A stage that holds messages back (reference-
/// update with a report lag, [`crate::track::correct::CorrectionConfig::report_lag`])
/// sends them when it has closed that many frames.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("facetrack::EndMsg")]
pub struct EndMsg {
    /// Run identifier.
    pub run_id: u64,
    /// The number of frames of the run: the last one is `frames − 1`.
    pub frames: u64,
}

impl EndMsg {
    /// Checks the message of run `run_id`: same run, at least one frame.
    pub fn validate(&self, run_id: u64) -> Result<(), MessageError> {
        let bad = |reason: String| {
            Err(MessageError::End {
                frames: self.frames,
                reason,
            })
        };
        if self.run_id != run_id {
            return bad(format!("run {:#x}, expected {run_id:#x}", self.run_id));
        }
        if self.frames == 0 {
            return bad("a stream of no frame: the capture sends frame 0 first".into());
        }
        Ok(())
    }
}

/// Shape units of the Candide-3 person a [`CheckMsg`] carries.
pub const N_SHAPE_UNITS: usize = 14;

/// A frame the drift correction checks (graph type `Check`): reference-update asks the
/// `landmarks` stage to fit 68 landmarks of frame `seq` from the tracked state `b`, for
/// the person of `shape_units` seen by the camera `camera` (focal, cx, cy, pixels).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("facetrack::CheckMsg")]
pub struct CheckMsg {
    /// Run identifier.
    pub run_id: u64,
    /// The frame checked.
    pub seq: u64,
    /// The session's track the check belongs to (answers of an ended track are void).
    pub track: u64,
    /// 1 when the track learns the person's shape (the check fits the shape units too,
    /// [`crate::app::session::Session::learns_shape`]), 0 when it holds a given one.
    pub learn_shape: u32,
    /// Explicit padding, zero.
    pub _pad: u32,
    /// The tracked state of frame `seq`.
    pub b: [f64; N_STATE],
    /// The person's shape units.
    pub shape_units: [f64; N_SHAPE_UNITS],
    /// The camera: focal length, principal point x, y (pixels).
    pub camera: [f64; 3],
    /// `CLOCK_MONOTONIC` ns when it was sent.
    pub sent_ns: u64,
}

impl CheckMsg {
    /// Checks the message of run `run_id`: same run, finite state, shape and camera, a
    /// `learn_shape` of 0 or 1.
    pub fn validate(&self, run_id: u64) -> Result<(), MessageError> {
        let bad = |reason: String| {
            Err(MessageError::Check {
                seq: self.seq,
                reason,
            })
        };
        if self.run_id != run_id {
            return bad(format!("run {:#x}, expected {run_id:#x}", self.run_id));
        }
        let finite = self
            .b
            .iter()
            .chain(&self.shape_units)
            .chain(&self.camera)
            .all(|v| v.is_finite());
        if !finite || self.camera[0] <= 0.0 {
            return bad("a non-finite state, shape or camera, or a focal length ≤ 0".into());
        }
        if self.learn_shape > 1 {
            return bad(format!("learn_shape {}, expected 0 or 1", self.learn_shape));
        }
        Ok(())
    }
}

/// The wire code of a check's outcome in an [`ObservationMsg`].
pub const OUTCOME_NO_FACE: u32 = 0;
/// The landmarks were found but the model does not fit them.
pub const OUTCOME_UNTRUSTED: u32 = 1;
/// The landmarks were found and fitted.
pub const OUTCOME_FITTED: u32 = 2;

/// The answer of a check (graph type `Observation`): what
/// [`crate::track::correct::observe`] found on the frame.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("facetrack::ObservationMsg")]
pub struct ObservationMsg {
    /// Run identifier.
    pub run_id: u64,
    /// The frame checked.
    pub seq: u64,
    /// The track of the check ([`CheckMsg::track`]).
    pub track: u64,
    /// [`OUTCOME_NO_FACE`], [`OUTCOME_UNTRUSTED`] or [`OUTCOME_FITTED`].
    pub outcome: u32,
    /// Explicit padding, zero.
    pub _pad: u32,
    /// The tracked state the fit started from.
    pub tracked: [f64; N_STATE],
    /// The fitted state (NaN unless fitted).
    pub fitted: [f64; N_STATE],
    /// The disagreement (NaN unless fitted).
    pub disagreement: f64,
    /// The fit's normalised mean point error (NaN when no face was found).
    pub fit_nme: f64,
    /// The shape units fitted too (all NaN when the check did not fit them).
    pub shape_units: [f64; N_SHAPE_UNITS],
    /// `CLOCK_MONOTONIC` ns when it was sent.
    pub sent_ns: u64,
}

impl ObservationMsg {
    /// The message of `obs`, for the check `check`.
    pub fn of(obs: &crate::track::correct::Observation, check: &CheckMsg) -> Self {
        use crate::track::correct::Outcome;
        let mut shape_units = [f64::NAN; N_SHAPE_UNITS];
        let (outcome, fitted, disagreement, fit_nme) = match &obs.outcome {
            Outcome::NoFace => (OUTCOME_NO_FACE, [f64::NAN; N_STATE], f64::NAN, f64::NAN),
            Outcome::Untrusted { fit_nme } => {
                (OUTCOME_UNTRUSTED, [f64::NAN; N_STATE], f64::NAN, *fit_nme)
            }
            Outcome::Fitted {
                fitted,
                disagreement,
                fit_nme,
                shape_units: su,
            } => {
                // A shape of another length than the message's is not sent (the
                // pipeline's person has 14 shape units: `CheckMsg`).
                if su.len() == N_SHAPE_UNITS {
                    shape_units.copy_from_slice(su);
                }
                (OUTCOME_FITTED, *fitted, *disagreement, *fit_nme)
            }
        };
        Self {
            run_id: check.run_id,
            seq: obs.frame,
            track: check.track,
            outcome,
            _pad: 0,
            tracked: obs.tracked,
            fitted,
            disagreement,
            fit_nme,
            shape_units,
            sent_ns: monotonic_ns(),
        }
    }

    /// The observation, checked: same run, a known outcome, finite values where the
    /// outcome has them (the shape units all finite, or all NaN for none).
    pub fn observation(
        &self,
        run_id: u64,
    ) -> Result<crate::track::correct::Observation, MessageError> {
        use crate::track::correct::{Observation, Outcome};
        let bad = |reason: String| MessageError::Observation {
            seq: self.seq,
            reason,
        };
        if self.run_id != run_id {
            return Err(bad(format!("run {:#x}, expected {run_id:#x}", self.run_id)));
        }
        if !self.tracked.iter().all(|v| v.is_finite()) {
            return Err(bad("a non-finite tracked state".into()));
        }
        let outcome = match self.outcome {
            OUTCOME_NO_FACE => Outcome::NoFace,
            OUTCOME_UNTRUSTED => Outcome::Untrusted {
                fit_nme: self.fit_nme,
            },
            OUTCOME_FITTED => {
                if !(self.fitted.iter().all(|v| v.is_finite())
                    && self.disagreement.is_finite()
                    && self.disagreement >= 0.0)
                {
                    return Err(bad("a fitted outcome with non-finite values".into()));
                }
                let shape_units = if self.shape_units.iter().all(|v| v.is_nan()) {
                    Vec::new()
                } else if self.shape_units.iter().all(|v| v.is_finite()) {
                    self.shape_units.to_vec()
                } else {
                    return Err(bad(
                        "shape units that are neither all finite nor all NaN".into()
                    ));
                };
                Outcome::Fitted {
                    fitted: self.fitted,
                    disagreement: self.disagreement,
                    fit_nme: self.fit_nme,
                    shape_units,
                }
            }
            c => return Err(bad(format!("unknown outcome code {c}"))),
        };
        Ok(Observation {
            frame: self.seq,
            tracked: self.tracked,
            outcome,
        })
    }
}

/// Capacity, in `f32` values, of the shared-memory patch and reference messages: the
/// largest template that fits the pose SFI's 96x72 grid.
pub const MAX_SFI_VALUES: usize = 96 * 72;

/// A patch as one fixed-size shared-memory sample (`Patch` links between processes): the
/// header and room for [`MAX_SFI_VALUES`] values, of which `header.len` are used.
#[repr(C)]
#[derive(Clone, Copy, ZeroCopySend)]
#[type_name("facetrack::PatchMsg")]
pub struct PatchMsg {
    /// The header.
    pub header: PatchHeader,
    /// The values; only the first `header.len` are meaningful.
    pub values: [f32; MAX_SFI_VALUES],
}

/// A reference update as one fixed-size shared-memory sample (`RefUpdate` links between
/// processes), laid out like [`PatchMsg`].
#[repr(C)]
#[derive(Clone, Copy, ZeroCopySend)]
#[type_name("facetrack::RefUpdateMsg")]
pub struct RefUpdateMsg {
    /// The header.
    pub header: RefUpdateHeader,
    /// The values; only the first `header.len` are meaningful.
    pub values: [f32; MAX_SFI_VALUES],
}

impl std::fmt::Debug for PatchMsg {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PatchMsg")
            .field("header", &self.header)
            .finish_non_exhaustive()
    }
}

impl std::fmt::Debug for RefUpdateMsg {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RefUpdateMsg")
            .field("header", &self.header)
            .finish_non_exhaustive()
    }
}

impl PatchMsg {
    /// An empty message (all zero), to fill in place.
    pub fn zeroed() -> Box<Self> {
        Box::new(Self {
            header: PatchHeader::default(),
            values: [0.0; MAX_SFI_VALUES],
        })
    }

    /// The used values, after checking `header.len` against the capacity (never trusted:
    /// a length past the capacity is an error, not a read out of bounds).
    pub fn values(&self) -> Result<&[f32], MessageError> {
        self.values
            .get(..self.header.len as usize)
            .ok_or_else(|| MessageError::Patch {
                seq: self.header.seq,
                sfi: self.header.sfi,
                reason: format!(
                    "header says {} values, a message holds at most {MAX_SFI_VALUES}",
                    self.header.len
                ),
            })
    }
}

impl RefUpdateMsg {
    /// An empty message (all zero), to fill in place.
    pub fn zeroed() -> Box<Self> {
        Box::new(Self {
            header: RefUpdateHeader::default(),
            values: [0.0; MAX_SFI_VALUES],
        })
    }

    /// The used values, after checking `header.len` against the capacity.
    pub fn values(&self) -> Result<&[f32], MessageError> {
        self.values
            .get(..self.header.len as usize)
            .ok_or_else(|| MessageError::RefUpdate {
                seq: self.header.seq,
                sfi: self.header.sfi,
                reason: format!(
                    "header says {} values, a message holds at most {MAX_SFI_VALUES}",
                    self.header.len
                ),
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_end_of_another_run_or_of_no_frame_is_refused() {
        let end = |run_id, frames| EndMsg { run_id, frames };
        assert_eq!(end(7, 72).validate(7), Ok(()));
        let e = end(8, 72).validate(7).unwrap_err().to_string();
        assert!(
            e.contains("after 72 frames") && e.contains("run 0x8, expected 0x7"),
            "{e}"
        );
        let e = end(7, 0).validate(7).unwrap_err().to_string();
        assert!(e.contains("no frame"), "{e}");
    }

    #[test]
    fn an_observation_carries_its_shape_units_and_refuses_a_partial_shape() {
        use crate::track::correct::{Observation, Outcome};
        let check = CheckMsg {
            run_id: 3,
            seq: 12,
            track: 1,
            learn_shape: 1,
            _pad: 0,
            b: [0.1; N_STATE],
            shape_units: [0.0; N_SHAPE_UNITS],
            camera: [500.0, 320.0, 240.0],
            sent_ns: 0,
        };
        let fitted = |shape_units: Vec<f64>| Observation {
            frame: 12,
            tracked: [0.1; N_STATE],
            outcome: Outcome::Fitted {
                fitted: [0.2; N_STATE],
                disagreement: 0.05,
                fit_nme: 0.03,
                shape_units,
            },
        };
        // A shape and no shape both come back as they went.
        let su: Vec<f64> = (0..N_SHAPE_UNITS).map(|i| 0.01 * i as f64).collect();
        for obs in [fitted(su), fitted(Vec::new())] {
            assert_eq!(ObservationMsg::of(&obs, &check).observation(3), Ok(obs));
        }
        // A check's learn_shape is 0 or 1.
        assert!(check.validate(3).is_ok());
        let odd = CheckMsg {
            learn_shape: 2,
            ..check
        };
        let e = odd.validate(3).unwrap_err().to_string();
        assert!(e.contains("learn_shape 2, expected 0 or 1"), "{e}");
        // A shape neither all finite nor all NaN is refused, naming the frame.
        let mut m = ObservationMsg::of(&fitted(vec![0.5; N_SHAPE_UNITS]), &check);
        m.shape_units[4] = f64::NAN;
        let e = m.observation(3).unwrap_err().to_string();
        assert!(
            e.contains("frame 12") && e.contains("neither all finite nor all NaN"),
            "{e}"
        );
    }

    #[test]
    fn shared_memory_messages_never_trust_their_length() {
        let mut p = PatchMsg::zeroed();
        p.header.len = 10;
        assert_eq!(p.values().unwrap().len(), 10);
        p.header.len = MAX_SFI_VALUES as u32 + 1;
        assert!(p.values().is_err());
        let mut r = RefUpdateMsg::zeroed();
        r.header.len = u32::MAX;
        assert!(r.values().is_err());
        assert_eq!(std::mem::size_of::<FinalStateMsg>(), 1256);
        assert_eq!(std::mem::size_of::<StateMsg>(), 240);
        assert_eq!(std::mem::size_of::<CheckMsg>(), 296);
    }

    fn gray(seq: u64, w: u32, h: u32, stride: u32, len: u64) -> FrameHeader {
        FrameHeader {
            run_id: 1,
            seq,
            t_capture_ns: 0,
            width: w,
            height: h,
            stride,
            format: FORMAT_GRAY8,
            payload_len: len,
        }
    }

    #[test]
    fn layouts_are_fixed_and_unpadded() {
        use std::mem::size_of;
        assert_eq!(size_of::<FrameHeader>(), 48);
        assert_eq!(
            size_of::<StateMsg>(),
            8 + 8 + 15 * 8 + 4 + 4 + 3 * 8 + 8 * 8 + 4 + 4
        );
        assert_eq!(size_of::<PatchHeader>(), 32);
        assert_eq!(size_of::<RefUpdateHeader>(), 32);
        assert_eq!(
            size_of::<FinalStateMsg>(),
            size_of::<StateMsg>() + 113 * 2 * 4 + 14 * 8
        );
    }

    #[test]
    fn frame_validation_never_trusts_the_header() {
        let data = vec![0u8; 12];
        assert!(frame_view(&gray(0, 4, 3, 4, 12), &data).is_ok());
        // The header claims more bytes than arrived.
        let e = frame_view(&gray(5, 4, 3, 4, 100), &data).unwrap_err();
        assert!(e.to_string().contains("frame 5"), "{e}");
        assert!(e.to_string().contains("100"), "{e}");
        // Geometry larger than the payload, with a matching length field.
        assert!(validate_frame(&gray(0, 4, 4, 4, 12), 12).is_err());
        // Stride shorter than a row; zero and huge sides; unknown format.
        assert!(validate_frame(&gray(0, 4, 3, 3, 12), 12).is_err());
        assert!(validate_frame(&gray(0, 0, 3, 4, 12), 12).is_err());
        assert!(validate_frame(&gray(0, u32::MAX, u32::MAX, u32::MAX, 12), 12).is_err());
        let mut h = gray(0, 4, 3, 4, 12);
        h.format = 7;
        assert!(validate_frame(&h, 12).is_err());
        // BGR needs three bytes per pixel.
        h.format = FORMAT_BGR8;
        assert!(validate_frame(&h, 12).is_err());
        h.stride = 12;
        h.payload_len = 36;
        assert_eq!(validate_frame(&h, 36), Ok(PixelFormat::Bgr8));
    }

    #[test]
    fn patch_and_reference_validation() {
        let p = PatchHeader {
            run_id: 1,
            seq: 3,
            sfi: 1,
            stage_iter: 0,
            len: 10,
            outside: 0,
        };
        assert!(validate_patch(&p, 10, 10).is_ok());
        assert!(validate_patch(&p, 9, 10).is_err());
        assert!(validate_patch(&p, 10, 11).is_err());
        assert!(validate_patch(&PatchHeader { sfi: 3, ..p }, 10, 10).is_err());
        let r = RefUpdateHeader {
            run_id: 1,
            seq: 3,
            sfi: 2,
            len: 10,
            alpha: 0.99,
            _pad: 0,
        };
        assert!(validate_ref_update(&r, 10, 2, 10).is_ok());
        assert!(validate_ref_update(&RefUpdateHeader { len: 0, ..r }, 0, 2, 10).is_ok());
        assert!(validate_ref_update(&r, 10, 1, 10).is_err(), "wrong SFI");
        assert!(
            validate_ref_update(&r, 11, 2, 10).is_err(),
            "length mismatch"
        );
        assert!(validate_ref_update(&RefUpdateHeader { len: 11, ..r }, 11, 2, 10).is_err());
        assert!(validate_ref_update(&RefUpdateHeader { alpha: 1.5, ..r }, 10, 2, 10).is_err());
    }

    #[test]
    fn state_status_codes_round_trip_and_unknown_codes_fail() {
        for s in Status::ALL {
            assert_eq!(status_from_code(status_code(s)), Some(s));
        }
        let mut m = StateMsg::new(7, 1, [0.0; N_STATE]);
        assert_eq!(m.validate(7), Ok(Status::Tracked));
        assert!(m.validate(8).is_err(), "other run");
        m.status = 99;
        assert!(m.validate(7).is_err());
        let f = FinalStateMsg {
            state: StateMsg::new(7, 1, [0.0; N_STATE]),
            vertices: [[0.0; 2]; N_VERTICES],
            shape_units: [0.0; N_SHAPE_UNITS],
        };
        assert_eq!(f.validate(7), Ok(Status::Tracked));
    }

    #[test]
    fn monotonic_clock_advances() {
        let a = monotonic_ns();
        let b = monotonic_ns();
        assert!(a > 0 && b >= a);
    }
}
