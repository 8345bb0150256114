//! A [`Session`]'s snapshot and its resumption ([`Session::snapshot`],
//! [`Session::resume`]): what a process taking a session over needs besides its tracker
//! (the pipeline's reference-update stage keeps it in its checkpoint,
//! `crate::pipeline::recovery`).

use super::{AppError, CorrectionCounts, Observation, Session};
use crate::track::correct::{LearnedShape, Offset};
use crate::track::health::{CutSnapshot, LossReason};
use crate::track::Tracker;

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
    /// The first frame of the stretch without a face
    /// ([`SearchSchedule`](super::SearchSchedule)).
    pub search_from: u64,
    /// The cut detector's last frame.
    pub cut: Option<CutSnapshot>,
    /// The drift correction's checks in flight (`None` without a correction).
    pub correction: Option<CorrectionSnapshot>,
}

/// The drift correction's part of a [`SessionSnapshot`]: the checks asked for and not yet
/// answered, and the answers not yet applied, so that a process taking the session over
/// applies them where the one before would have.
#[derive(Debug, Clone, PartialEq)]
pub struct CorrectionSnapshot {
    /// The current track's number (answers of an earlier track's checks are void).
    pub track: u64,
    /// Frame of the current track's acquisition (the schedule counts from it).
    pub acquired_at: u64,
    /// Frames checked whose answer has not come yet, oldest first.
    pub requested: Vec<u64>,
    /// Answers not yet applied, each with the frame it applies at.
    pub pending: Vec<(u64, Observation)>,
    /// A loss a check judged, taking effect when frame `.0` begins: the frame checked,
    /// the disagreement and its limit (`LossReason::Landmarks`).
    pub lose_at: Option<(u64, u64, f64, f64)>,
    /// The frame a check corrected, whose status will be `corrected`.
    pub corrected_at: Option<u64>,
    /// The counts so far.
    pub counts: CorrectionCounts,
    /// The output offset of the current track.
    pub offset: Offset,
    /// Whether the current track learns its shape.
    pub learning: bool,
    /// The shape the current track's checks learned.
    pub shape: LearnedShape,
}

impl Session {
    /// What a session that must be taken over by another process needs (with its
    /// tracker): see [`Session::resume`].
    pub fn snapshot(&self) -> SessionSnapshot {
        SessionSnapshot {
            frames: self.frames,
            epoch: self.epoch,
            acquired: self.acquired,
            tracking: self.tracker.is_some(),
            search_from: self.search_from,
            cut: self.cuts.snapshot(),
            correction: self.correction.as_ref().map(|c| CorrectionSnapshot {
                track: c.track,
                acquired_at: c.acquired_at,
                requested: c.requested.clone(),
                pending: c.pending.iter().map(|(at, o)| (*at, o.clone())).collect(),
                lose_at: match &c.lose_at {
                    Some((
                        at,
                        LossReason::Landmarks {
                            frame,
                            disagreement,
                            limit,
                        },
                    )) => Some((*at, *frame, *disagreement, *limit)),
                    _ => None,
                },
                corrected_at: c.corrected_at,
                counts: c.counts,
                offset: c.offset,
                learning: c.learning,
                shape: c.shape.clone(),
            }),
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
        self.search_from = snap.search_from;
        self.tracker = tracker;
        self.cuts.restore(snap.cut);
        match (self.correction.as_mut(), snap.correction) {
            (Some(c), Some(k)) => {
                c.track = k.track;
                c.acquired_at = k.acquired_at;
                c.requested = k.requested;
                c.pending = k.pending.into_iter().collect();
                c.lose_at = k.lose_at.map(|(at, frame, disagreement, limit)| {
                    (
                        at,
                        LossReason::Landmarks {
                            frame,
                            disagreement,
                            limit,
                        },
                    )
                });
                c.corrected_at = k.corrected_at;
                c.counts = k.counts;
                c.offset = k.offset;
                c.learning = k.learning;
                c.shape = k.shape;
                c.subject = None;
                c.last_request = None;
            }
            (None, None) => {}
            (mine, theirs) => {
                return Err(AppError::Other(format!(
                    "resuming after frame {}: the snapshot was taken {} a drift correction, \
                     this session runs {} one",
                    snap.frames.saturating_sub(1),
                    if theirs.is_some() { "with" } else { "without" },
                    if mine.is_some() { "with" } else { "without" },
                )))
            }
        }
        Ok(())
    }
}
