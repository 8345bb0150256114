//! What a stage keeps so that a restarted process can take its place
//! ([`super::launcher`] restarts stages whose graph entry says `restart: (policy:
//! OnFailure, ..)`).
//!
//! Every run of `facetrack run` has a run folder (`/dev/shm/facetrack-<run>`, or the
//! temporary folder when there is no `/dev/shm`; mode 0700 under the run's umask) named
//! by `FACETRACK_RUN_DIR` in every stage's environment. In it:
//!
//! | file | written by | read by the restarted process |
//! |---|---|---|
//! | `<stage>.person.ron` | every model-side stage, once it resolved the person on frame 0 | the init and the frame size: no frame 0 needed again |
//! | `<stage>.trained` | a CCA stage, after training ([`crate::track::store`] format) | G and the frame-0 reference: no training again |
//! | `<stage>.ckpt` | reference-update, after each frame and before sending its outputs ([`Checkpoint`]) | the last frame closed, b, the three references, the last final states sent and those a report lag holds, and the session (epoch, whether a face is followed, the cut detector's last frame, the drift correction's checks in flight) ([`ReferenceCheckpoint`], `recovery/reference.rs`) |
//! | `acquired-<epoch>.trained` | reference-update, for each tracker it trains on a face it found ([`super::stages::DirAcquisitions`]) | (also read by the running stages) the tracker of that epoch |
//!
//! The capture needs nothing: the launcher tells a restarted capture the first frame
//! the sink has not written (`FACETRACK_RESUME_FRAME`), and the sink finds its rows in
//! states.csv. A restarted stage gets `FACETRACK_RESTART=n` (its n-th restart).
//!
//! When the restarted stage is ready the launcher raises the run's recovery event
//! ([`super::ipc::IpcNode::request_recovery`]): every stage sends its last messages
//! again (frames in flight, the last seed, state, request, references and final
//! states) and every receiver drops what it already had, by frame number. So nothing the
//! dead process took and did not answer is lost, and nothing is written twice.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::ipc::RunId;
use crate::io::init::Init;

mod reference;
pub use reference::ReferenceCheckpoint;

/// The run folder of a run with restartable stages (set by the launcher).
pub const RUN_DIR_ENV: &str = "FACETRACK_RUN_DIR";
/// The restart count of a restarted stage (unset or 0 for the first process).
pub const RESTART_ENV: &str = "FACETRACK_RESTART";
/// For a restarted capture: the first frame the sink has not written.
pub const RESUME_ENV: &str = "FACETRACK_RESUME_FRAME";

/// Errors of the restart files.
#[derive(Debug, Error)]
pub enum RecoveryError {
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// A file is damaged or of another run.
    #[error("{}: {reason}; the run folder is damaged: stop the run and start it again", path.display())]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> RecoveryError + '_ {
    move |source| RecoveryError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Where the run folder of `run` goes: under `/dev/shm` (memory) when it exists, else
/// the temporary folder.
pub fn run_dir_for(run: RunId) -> PathBuf {
    let shm = Path::new("/dev/shm");
    let base = if shm.is_dir() {
        shm.to_path_buf()
    } else {
        std::env::temp_dir()
    };
    base.join(format!("facetrack-{run}"))
}

/// Removes the run folders of runs that `alive` says are over (killed runs leave them);
/// returns the folders removed.
pub fn remove_stale_run_dirs(alive: impl Fn(RunId) -> bool) -> Vec<PathBuf> {
    let mut removed = Vec::new();
    let parent = run_dir_for(RunId(0))
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_default();
    let Ok(entries) = std::fs::read_dir(&parent) else {
        return removed;
    };
    for e in entries.flatten() {
        let name = e.file_name();
        let Some(id) = name.to_str().and_then(|n| n.strip_prefix("facetrack-")) else {
            continue;
        };
        let Ok(run) = id.parse::<RunId>() else {
            continue;
        };
        if !alive(run) && std::fs::remove_dir_all(e.path()).is_ok() {
            removed.push(e.path());
        }
    }
    removed
}

/// The run folder this stage process was given, if any.
pub fn run_dir_from_env() -> Option<PathBuf> {
    std::env::var_os(RUN_DIR_ENV)
        .filter(|v| !v.is_empty())
        .map(PathBuf::from)
}

/// This process's restart count (0: the first process of its stage).
pub fn restart_from_env() -> u32 {
    std::env::var(RESTART_ENV)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}

/// The frame a restarted capture resumes at (0 when not given).
pub fn resume_from_env() -> u64 {
    std::env::var(RESUME_ENV)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}

/// The person a stage resolved on frame 0, as kept for its restart.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PersonFile {
    /// The init (as resolved: its values round-trip exactly); `None` when frame 0 had
    /// no face (the first face then comes from reference-update).
    pub init: Option<Init>,
    /// Frame width, pixels.
    pub width: usize,
    /// Frame height, pixels.
    pub height: usize,
}

fn person_path(dir: &Path, stage: &str) -> PathBuf {
    dir.join(format!("{stage}.person.ron"))
}

/// Keeps `person` for stage `stage` (atomically: a restart reads all of it or nothing).
pub fn save_person(dir: &Path, stage: &str, person: &PersonFile) -> Result<(), RecoveryError> {
    let path = person_path(dir, stage);
    let text = ron::ser::to_string(person).map_err(|e| RecoveryError::Corrupt {
        path: path.clone(),
        reason: e.to_string(),
    })?;
    crate::io::write_atomic(&path, text.as_bytes()).map_err(io(&path))
}

/// The person kept for stage `stage`, if it was saved.
pub fn load_person(dir: &Path, stage: &str) -> Result<Option<PersonFile>, RecoveryError> {
    let path = person_path(dir, stage);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(io(&path)(e)),
    };
    ron::from_str(&text)
        .map(Some)
        .map_err(|e| RecoveryError::Corrupt {
            path,
            reason: e.to_string(),
        })
}

/// The heartbeat file of stage `stage` ([`Beat`]).
pub fn beat_path(dir: &Path, stage: &str) -> PathBuf {
    dir.join(format!("{stage}.beat"))
}

/// A stage's heartbeat: the `CLOCK_MONOTONIC` ns since which it has been busy (working
/// on a message), 0 while it is not; then what it is doing when not busy (`[kind: u8,
/// len: u16 LE, text]`): waiting (for what), or working on something the stall check does
/// not time (starting up, the initialisation). The launcher reads it to find a stage
/// stalled on one message ([`crate::graph::Restart::stall_ms`]) and a run whose stages
/// all wait with nothing moving ([`BeatView`]).
#[derive(Debug)]
pub struct Beat {
    path: PathBuf,
    file: File,
    busy: std::cell::Cell<bool>,
}

/// What a stage's heartbeat says ([`Beat::read`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BeatView {
    /// Working on one message for this long.
    Busy(std::time::Duration),
    /// Waiting for what is said (e.g. "the state of frame 52").
    Waiting(String),
    /// Working on something not timed (starting, the initialisation).
    Untimed(String),
}

/// The longest description a heartbeat keeps (bytes; a longer one is cut at a char).
const BEAT_TEXT: usize = 200;
const BEAT_WAITING: u8 = 0;
const BEAT_UNTIMED: u8 = 1;

impl Beat {
    /// Creates the heartbeat at `path`: starting up (untimed).
    pub fn create(path: &Path) -> Result<Self, RecoveryError> {
        let file = OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .open(path)
            .map_err(io(path))?;
        let b = Self {
            path: path.to_path_buf(),
            file,
            busy: std::cell::Cell::new(true),
        };
        b.untimed("starting")?;
        Ok(b)
    }

    fn put(&self, v: u64) -> Result<(), RecoveryError> {
        use std::os::unix::fs::FileExt;
        self.file
            .write_all_at(&v.to_le_bytes(), 0)
            .map_err(io(&self.path))
    }

    /// Not busy, doing `what` (of `kind`): the 0 and the description in one write.
    fn put_idle(&self, kind: u8, what: &str) -> Result<(), RecoveryError> {
        use std::os::unix::fs::FileExt;
        let mut end = what.len().min(BEAT_TEXT);
        while !what.is_char_boundary(end) {
            end -= 1;
        }
        let mut b = Vec::with_capacity(11 + end);
        b.extend_from_slice(&0u64.to_le_bytes());
        b.push(kind);
        b.extend_from_slice(&(end as u16).to_le_bytes());
        b.extend_from_slice(&what.as_bytes()[..end]);
        self.file.write_all_at(&b, 0).map_err(io(&self.path))
    }

    /// The stage starts waiting for `what`.
    pub fn waiting(&self, what: &str) -> Result<(), RecoveryError> {
        if self.busy.replace(false) {
            self.put_idle(BEAT_WAITING, what)?;
        }
        Ok(())
    }

    /// The stage starts work the stall check does not time (`what`: the initialisation).
    pub fn untimed(&self, what: &str) -> Result<(), RecoveryError> {
        if self.busy.replace(false) {
            self.put_idle(BEAT_UNTIMED, what)?;
        }
        Ok(())
    }

    /// The stage starts working.
    pub fn busy(&self) -> Result<(), RecoveryError> {
        if !self.busy.replace(true) {
            self.put(super::messages::monotonic_ns().max(1))?;
        }
        Ok(())
    }

    /// The stage starts on its next message without waiting in between (the capture
    /// decoding frame after frame): busy from now.
    pub fn next_message(&self) -> Result<(), RecoveryError> {
        self.busy.set(true);
        self.put(super::messages::monotonic_ns().max(1))
    }

    /// What the heartbeat at `path` says; `None` when there is none (or it cannot be
    /// read).
    pub fn read(path: &Path) -> Option<BeatView> {
        let b = std::fs::read(path).ok()?;
        let since = u64::from_le_bytes(b.get(..8)?.try_into().ok()?);
        if since > 0 {
            return Some(BeatView::Busy(std::time::Duration::from_nanos(
                super::messages::monotonic_ns().saturating_sub(since),
            )));
        }
        let kind = *b.get(8)?;
        let len = u16::from_le_bytes(b.get(9..11)?.try_into().ok()?) as usize;
        let text = String::from_utf8_lossy(b.get(11..11 + len)?).into_owned();
        Some(match kind {
            BEAT_UNTIMED => BeatView::Untimed(text),
            _ => BeatView::Waiting(text),
        })
    }

    /// How long the stage of the heartbeat at `path` has been busy, if it is.
    pub fn busy_for(path: &Path) -> Option<std::time::Duration> {
        match Self::read(path)? {
            BeatView::Busy(d) => Some(d),
            _ => None,
        }
    }
}

/// The trained-model file of CCA stage `stage`.
pub fn trained_path(dir: &Path, stage: &str) -> PathBuf {
    dir.join(format!("{stage}.trained"))
}

/// The checkpoint file of stage `stage`.
pub fn checkpoint_path(dir: &Path, stage: &str) -> PathBuf {
    dir.join(format!("{stage}.ckpt"))
}

const SLOT_MAGIC: u64 = 0x3154_5043_4b43_5446; // "FTCKPT1" little-endian
const SLOT_HEADER: usize = 32;

/// A checkpoint file of two slots of the same room written in turn, each `[magic, seq,
/// len, hash]` then the payload, so that a process killed in the middle of a write
/// leaves the other slot whole; [`Checkpoint::read`] takes the whole slot of the higher
/// `seq`.
#[derive(Debug)]
pub struct Checkpoint {
    path: PathBuf,
    file: File,
    slot_len: u64,
    next: u64,
    buf: Vec<u8>,
}

/// A 64-bit hash of `bytes` (word-wise multiply-xor; it tells a torn write, it is not
/// cryptographic).
fn hash(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0x9E37_79B9_7F4A_7C15 ^ bytes.len() as u64;
    let mut chunks = bytes.chunks_exact(8);
    for c in &mut chunks {
        let w = u64::from_le_bytes(c.try_into().unwrap_or([0; 8]));
        h = (h ^ w).wrapping_mul(0x0100_0000_01B3_u64.wrapping_add(0xFF51_AFD7_ED55_8CCD));
        h ^= h >> 29;
    }
    for &b in chunks.remainder() {
        h = (h ^ b as u64).wrapping_mul(0x0100_0000_01B3);
    }
    h
}

impl Checkpoint {
    /// Opens (or creates) the checkpoint at `path` for payloads of at most `max_len`
    /// bytes.
    pub fn create(path: &Path, max_len: usize) -> Result<Self, RecoveryError> {
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(path)
            .map_err(io(path))?;
        Ok(Self {
            path: path.to_path_buf(),
            file,
            slot_len: (SLOT_HEADER + max_len) as u64,
            next: 0,
            buf: Vec::new(),
        })
    }

    /// Writes `payload` as the state after frame `seq`.
    pub fn write(&mut self, seq: u64, payload: &[u8]) -> Result<(), RecoveryError> {
        if (SLOT_HEADER + payload.len()) as u64 > self.slot_len {
            return Err(RecoveryError::Corrupt {
                path: self.path.clone(),
                reason: format!(
                    "a checkpoint of {} bytes, the slots hold {}",
                    payload.len(),
                    self.slot_len as usize - SLOT_HEADER
                ),
            });
        }
        self.buf.clear();
        for w in [SLOT_MAGIC, seq, payload.len() as u64, hash(payload)] {
            self.buf.extend_from_slice(&w.to_le_bytes());
        }
        self.buf.extend_from_slice(payload);
        let at = (self.next % 2) * self.slot_len;
        self.file
            .seek(SeekFrom::Start(at))
            .and_then(|_| self.file.write_all(&self.buf))
            .map_err(io(&self.path))?;
        self.next += 1;
        Ok(())
    }

    /// The newest whole slot of the checkpoint at `path`: `(seq, payload)`; `None` when
    /// there is no file or no whole slot.
    pub fn read(path: &Path) -> Result<Option<(u64, Vec<u8>)>, RecoveryError> {
        let mut bytes = Vec::new();
        match File::open(path) {
            Ok(mut f) => f.read_to_end(&mut bytes).map_err(io(path))?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(io(path)(e)),
        };
        let slot = |at: usize| -> Option<(u64, Vec<u8>)> {
            let word = |i: usize| {
                bytes
                    .get(at + 8 * i..at + 8 * i + 8)
                    .map(|b| u64::from_le_bytes(b.try_into().unwrap_or([0; 8])))
            };
            if word(0)? != SLOT_MAGIC {
                return None;
            }
            let (seq, len, h) = (word(1)?, usize::try_from(word(2)?).ok()?, word(3)?);
            let start = at + SLOT_HEADER;
            let payload = bytes.get(start..start.checked_add(len)?)?;
            (hash(payload) == h).then(|| (seq, payload.to_vec()))
        };
        // The second slot starts after the first's room, which the file does not record:
        // find its header (a torn first slot cannot be trusted for lengths either).
        let first = slot(0);
        let from = first.as_ref().map_or(1, |(_, p)| SLOT_HEADER + p.len());
        let second = (from..bytes.len().saturating_sub(SLOT_HEADER - 1)).find_map(|at| {
            (bytes.get(at..at + 8) == Some(&SLOT_MAGIC.to_le_bytes()[..]))
                .then(|| slot(at))
                .flatten()
        });
        Ok(match (first, second) {
            (Some(a), Some(b)) => Some(if b.0 > a.0 { b } else { a }),
            (a, b) => a.or(b),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::app::session::{CorrectionCounts, CorrectionSnapshot, SessionSnapshot};
    use crate::model::{N_STATE, N_VERTICES};
    use crate::pipeline::messages::{FinalStateMsg, StateMsg, N_SHAPE_UNITS};
    use crate::track::correct::{LearnedShape, Observation, Offset, Outcome};
    use crate::track::health::CutSnapshot;

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("ft-ckpt-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn checkpoint_keeps_the_newest_whole_slot() {
        let dir = tmp("slots");
        let path = dir.join("x.ckpt");
        let _ = std::fs::remove_file(&path);
        assert_eq!(Checkpoint::read(&path).unwrap(), None);
        let mut c = Checkpoint::create(&path, 12).unwrap();
        c.write(1, b"aaaaaaaa").unwrap();
        assert_eq!(
            Checkpoint::read(&path).unwrap(),
            Some((1, b"aaaaaaaa".to_vec()))
        );
        c.write(2, b"bbbbbbbbbbbb").unwrap();
        c.write(3, b"cccccccc").unwrap();
        assert_eq!(
            Checkpoint::read(&path).unwrap(),
            Some((3, b"cccccccc".to_vec()))
        );
        // A write torn in slot 0 (frame 3's): frame 2's slot 1 is what remains.
        let mut bytes = std::fs::read(&path).unwrap();
        bytes[SLOT_HEADER + 2] ^= 0xff;
        std::fs::write(&path, &bytes).unwrap();
        assert_eq!(
            Checkpoint::read(&path).unwrap(),
            Some((2, b"bbbbbbbbbbbb".to_vec()))
        );
        // Payloads larger than the slots are refused.
        assert!(c.write(4, b"thirteen byte").is_err());
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn reference_checkpoint_round_trips_and_refuses_damage() {
        let mut f = FinalStateMsg {
            state: StateMsg::new(7, 41, [0.25; N_STATE]),
            vertices: [[1.5, -2.0]; N_VERTICES],
            shape_units: std::array::from_fn(|i| 0.05 * i as f64 - 0.3),
        };
        f.state.residuals = [0.1, 0.2, f64::NAN];
        f.state.lineage[3] = 99;
        f.state.epoch = 2;
        let c = ReferenceCheckpoint {
            seq: 41,
            b: [0.5; N_STATE],
            references: vec![vec![1.0, 2.0], vec![3.0], vec![]],
            anchors: vec![vec![4.0, 5.0], vec![6.0], vec![]],
            finals: vec![f],
            held: vec![(f, [0.125; N_STATE])],
            session: SessionSnapshot {
                frames: 42,
                epoch: 3,
                acquired: true,
                tracking: true,
                search_from: 17,
                cut: Some(CutSnapshot {
                    size: (4, 2),
                    thumb: vec![1, 2, 3, 4, 5, 6, 7, 8],
                    hist: [1.0 / 32.0; 32],
                }),
                correction: None,
            },
        };
        let bytes = c.encode();
        assert_eq!(
            bytes.len(),
            ReferenceCheckpoint::max_len(&[2, 1, 0], (1, 1), 8, None)
        );
        let back = ReferenceCheckpoint::decode(&bytes, Path::new("x")).unwrap();
        assert_eq!(back.seq, 41);
        assert_eq!(back.held.len(), 1);
        assert_eq!(back.held[0].1, [0.125; N_STATE]);
        assert_eq!(back.held[0].0.vertices, f.vertices);
        assert_eq!(back.held[0].0.shape_units, f.shape_units);
        // More held final states than any report lag holds: refused, naming the file.
        let mut many = c.clone();
        many.held = vec![(f, [0.0; N_STATE]); crate::track::correct::MAX_REPORT_LAG as usize + 1];
        let err = ReferenceCheckpoint::decode(&many.encode(), Path::new("x.ckpt"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("x.ckpt") && err.contains("17 final states held, at most 16"),
            "{err}"
        );
        assert_eq!(back.references, c.references);
        assert_eq!(back.anchors, c.anchors);
        assert_eq!(back.finals[0].state.lineage, f.state.lineage);
        assert!(back.finals[0].state.residuals[2].is_nan());
        assert_eq!(back.finals[0].vertices, f.vertices);
        let err = ReferenceCheckpoint::decode(&bytes[..bytes.len() - 1], Path::new("x.ckpt"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("x.ckpt") && err.contains("truncated"), "{err}");
        let mut bad = bytes.clone();
        bad[8 + 8 * N_STATE] = 9; // 9 references
        let err = ReferenceCheckpoint::decode(&bad, Path::new("x")).unwrap_err();
        assert!(err.to_string().contains("9 references"), "{err}");
    }

    #[test]
    fn the_checks_in_flight_round_trip_within_their_room() {
        let obs = |frame: u64, outcome| Observation {
            frame,
            tracked: [0.1 * frame as f64; N_STATE],
            outcome,
        };
        let delay = 3;
        let n = ReferenceCheckpoint::checks_in_flight(delay);
        let correction = CorrectionSnapshot {
            track: 2,
            acquired_at: 4,
            // The fullest it gets: every frame checked, `n` of them in flight.
            requested: (0..n as u64).map(|i| 20 + i).collect(),
            pending: (0..n as u64 - 2)
                .map(|i| {
                    let o = obs(
                        10 + i,
                        Outcome::Fitted {
                            fitted: [0.5; N_STATE],
                            disagreement: 0.04,
                            fit_nme: 0.03,
                            shape_units: vec![0.1 * i as f64 - 0.3; N_SHAPE_UNITS],
                        },
                    );
                    (13 + i, o)
                })
                .chain([(21, obs(18, Outcome::NoFace))])
                .chain([(22, obs(19, Outcome::Untrusted { fit_nme: 0.2 }))])
                .collect(),
            lose_at: Some((23, 20, 0.3, 0.25)),
            corrected_at: Some(23),
            counts: CorrectionCounts {
                checked: 6,
                gated: 1,
                agreed: 2,
                blend: 1,
                reset: 1,
                lost: 1,
            },
            offset: Offset(std::array::from_fn(|i| 0.01 * i as f64 - 0.02)),
            learning: true,
            shape: LearnedShape {
                units: (0..N_SHAPE_UNITS).map(|i| 0.02 * i as f64 - 0.1).collect(),
                samples: 4,
            },
        };
        let mut c = ReferenceCheckpoint {
            seq: 22,
            b: [0.5; N_STATE],
            references: vec![vec![1.0], vec![2.0], vec![3.0]],
            anchors: vec![],
            finals: vec![],
            held: vec![],
            session: SessionSnapshot {
                frames: 23,
                epoch: 1,
                acquired: true,
                tracking: true,
                search_from: 0,
                cut: None,
                correction: None,
            },
        };
        // Where the correction starts: after what a checkpoint without one holds.
        let at = c.encode().len() - 1;
        c.session.correction = Some(correction.clone());
        let bytes = c.encode();
        let room = ReferenceCheckpoint::max_len(&[1, 1, 1], (0, 0), 0, Some(n));
        assert!(
            bytes.len() <= room,
            "{} bytes in a room of {room}",
            bytes.len()
        );
        let back = ReferenceCheckpoint::decode(&bytes, Path::new("x")).unwrap();
        assert_eq!(back.session.correction, Some(correction));
        // The outcomes' tags are checked, never trusted.
        let mut bad = bytes.clone();
        let tag = at + 1 + 16 + 4 + 8 * n + 4 + 8 + 8 + 8 * N_STATE;
        assert_eq!(bad[tag], 2, "the first answer is fitted");
        bad[tag] = 7;
        let err = ReferenceCheckpoint::decode(&bad, Path::new("x.ckpt")).unwrap_err();
        assert!(err.to_string().contains("outcome of tag 7"), "{err}");
        // So is the count of an answer's shape units.
        let mut bad = bytes.clone();
        let count = tag + 1 + 8 * N_STATE + 16;
        assert_eq!(bad[count..count + 4], (N_SHAPE_UNITS as u32).to_le_bytes());
        bad[count..count + 4].copy_from_slice(&5000u32.to_le_bytes());
        let err = ReferenceCheckpoint::decode(&bad, Path::new("x.ckpt")).unwrap_err();
        assert!(
            err.to_string().contains("5000 shape units, at most 64"),
            "{err}"
        );
        // A count beyond what a checkpoint may hold is refused before anything is read.
        let mut bad = bytes.clone();
        bad[at + 1 + 16..at + 1 + 16 + 4].copy_from_slice(&5000u32.to_le_bytes());
        let err = ReferenceCheckpoint::decode(&bad, Path::new("x.ckpt")).unwrap_err();
        assert!(
            err.to_string()
                .contains("5000 landmark checks asked for, at most 1024"),
            "{err}"
        );
    }

    #[test]
    fn beat_tells_busy_from_waiting() {
        let dir = tmp("beat");
        let path = beat_path(&dir, "sink");
        let b = Beat::create(&path).unwrap();
        assert_eq!(Beat::busy_for(&path), None);
        assert_eq!(
            Beat::read(&path),
            Some(BeatView::Untimed("starting".into()))
        );
        b.busy().unwrap();
        std::thread::sleep(std::time::Duration::from_millis(20));
        let d = Beat::busy_for(&path).unwrap();
        assert!(d >= std::time::Duration::from_millis(20), "{d:?}");
        // Busy again while busy keeps the start.
        b.busy().unwrap();
        assert!(Beat::busy_for(&path).unwrap() >= d);
        b.waiting("the state of frame 52").unwrap();
        assert_eq!(Beat::busy_for(&path), None);
        assert_eq!(
            Beat::read(&path),
            Some(BeatView::Waiting("the state of frame 52".into()))
        );
        b.busy().unwrap();
        b.untimed("the initialisation").unwrap();
        assert_eq!(
            Beat::read(&path),
            Some(BeatView::Untimed("the initialisation".into()))
        );
        // A long description is cut at a character boundary.
        b.busy().unwrap();
        b.waiting(&"é".repeat(150)).unwrap();
        assert_eq!(Beat::read(&path), Some(BeatView::Waiting("é".repeat(100))));
        assert_eq!(Beat::busy_for(&dir.join("missing.beat")), None);
        assert_eq!(Beat::read(&dir.join("missing.beat")), None);
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn person_round_trips_exactly() {
        let dir = tmp("person");
        let init = Init {
            rotation_deg: (1.0 / 3.0, -7.123456789012345, 0.1),
            translation: (0.01, -0.02, 2.5),
            animation: vec![0.1; 9],
            shape_units: vec![0.3; 14],
            camera: None,
        };
        let p = PersonFile {
            init: Some(init),
            width: 640,
            height: 480,
        };
        assert_eq!(load_person(&dir, "pose-cca").unwrap(), None);
        save_person(&dir, "pose-cca", &p).unwrap();
        let back = load_person(&dir, "pose-cca").unwrap().unwrap();
        assert_eq!(back, p);
        assert_eq!(
            back.init.as_ref().map(Init::state),
            p.init.as_ref().map(Init::state)
        );
        // No face on frame 0: kept as such.
        let none = PersonFile { init: None, ..p };
        save_person(&dir, "mouth-cca", &none).unwrap();
        assert_eq!(load_person(&dir, "mouth-cca").unwrap(), Some(none));
        std::fs::remove_dir_all(dir).unwrap();
    }
}
