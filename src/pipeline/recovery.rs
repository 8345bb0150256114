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
//! | `<stage>.ckpt` | reference-update, after each frame and before sending its outputs ([`Checkpoint`]) | the last frame closed, b, the three references, the last final states and the session (epoch, whether a face is followed, the cut detector's last frame) |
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
use super::messages::{FinalStateMsg, StateMsg, N_LINEAGE, N_SFI, N_SHAPE_UNITS};
use crate::app::session::{CorrectionCounts, CorrectionSnapshot, SessionSnapshot};
use crate::io::init::Init;
use crate::model::{N_STATE, N_VERTICES};
use crate::track::correct::{LearnedShape, Observation, Offset, Outcome};
use crate::track::health::CutSnapshot;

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

/// What reference-update keeps after each frame ([`Checkpoint`] payload).
#[derive(Debug, Clone, PartialEq)]
pub struct ReferenceCheckpoint {
    /// The last frame closed.
    pub seq: u64,
    /// The tracker's state after it.
    pub b: [f64; N_STATE],
    /// The references x_ref of the SFIs after it.
    pub references: Vec<Vec<f32>>,
    /// The references the anchored update pulls toward (`Tracker::anchors`; empty when
    /// the update is not anchored).
    pub anchors: Vec<Vec<f32>>,
    /// The last final states sent, oldest first (sent again after a restart).
    pub finals: Vec<FinalStateMsg>,
    /// The final states closed and not yet sent (a report lag), oldest first, each with
    /// its frame's tracker state.
    pub held: Vec<(FinalStateMsg, [f64; N_STATE])>,
    /// The session's state: frames seen, the tracker's epoch, whether a face was ever
    /// acquired or is followed, the cut detector's last frame.
    pub session: SessionSnapshot,
}

struct Enc(Vec<u8>);

impl Enc {
    fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f32(&mut self, v: f32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u8(&mut self, v: u8) {
        self.0.push(v);
    }
    fn patches(&mut self, list: &[Vec<f32>]) {
        self.u32(list.len() as u32);
        for r in list {
            self.u32(r.len() as u32);
            r.iter().for_each(|v| self.f32(*v));
        }
    }
    fn observation(&mut self, o: &Observation) {
        self.u64(o.frame);
        o.tracked.iter().for_each(|v| self.f64(*v));
        match &o.outcome {
            Outcome::NoFace => self.u8(0),
            Outcome::Untrusted { fit_nme } => {
                self.u8(1);
                self.f64(*fit_nme);
            }
            Outcome::Fitted {
                fitted,
                disagreement,
                fit_nme,
                shape_units,
            } => {
                self.u8(2);
                fitted.iter().for_each(|v| self.f64(*v));
                self.f64(*disagreement);
                self.f64(*fit_nme);
                self.f64s(shape_units);
            }
        }
    }
    fn f64s(&mut self, list: &[f64]) {
        self.u32(list.len() as u32);
        list.iter().for_each(|v| self.f64(*v));
    }
    fn correction(&mut self, c: &Option<CorrectionSnapshot>) {
        let Some(c) = c else {
            self.u8(0);
            return;
        };
        self.u8(1);
        self.u64(c.track);
        self.u64(c.acquired_at);
        self.u32(c.requested.len() as u32);
        c.requested.iter().for_each(|v| self.u64(*v));
        self.u32(c.pending.len() as u32);
        for (at, o) in &c.pending {
            self.u64(*at);
            self.observation(o);
        }
        match c.lose_at {
            None => self.u8(0),
            Some((at, frame, disagreement, limit)) => {
                self.u8(1);
                self.u64(at);
                self.u64(frame);
                self.f64(disagreement);
                self.f64(limit);
            }
        }
        match c.corrected_at {
            None => self.u8(0),
            Some(at) => {
                self.u8(1);
                self.u64(at);
            }
        }
        let n = &c.counts;
        for v in [n.checked, n.gated, n.agreed, n.blend, n.reset, n.lost] {
            self.u64(v);
        }
        c.offset.0.iter().for_each(|v| self.f64(*v));
        self.u8(u8::from(c.learning));
        self.f64s(&c.shape.units);
        self.u32(c.shape.samples);
    }
    fn state(&mut self, s: &StateMsg) {
        self.u64(s.run_id);
        self.u64(s.seq);
        s.b.iter().for_each(|v| self.f64(*v));
        self.u32(s.status);
        self.u32(s.epoch);
        s.residuals.iter().for_each(|v| self.f64(*v));
        s.lineage.iter().for_each(|v| self.u64(*v));
        self.u32(s.stage_iter);
    }
    fn final_state(&mut self, f: &FinalStateMsg) {
        self.state(&f.state);
        for v in &f.vertices {
            self.f32(v[0]);
            self.f32(v[1]);
        }
        f.shape_units.iter().for_each(|v| self.f64(*v));
    }
}

struct Dec<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl Dec<'_> {
    fn take<const N: usize>(&mut self) -> Option<[u8; N]> {
        let b = self.bytes.get(self.at..self.at + N)?;
        self.at += N;
        b.try_into().ok()
    }
    fn u64(&mut self) -> Option<u64> {
        self.take::<8>().map(u64::from_le_bytes)
    }
    fn u32(&mut self) -> Option<u32> {
        self.take::<4>().map(u32::from_le_bytes)
    }
    fn f64(&mut self) -> Option<f64> {
        self.take::<8>().map(f64::from_le_bytes)
    }
    fn f32(&mut self) -> Option<f32> {
        self.take::<4>().map(f32::from_le_bytes)
    }
    fn u8(&mut self) -> Option<u8> {
        self.take::<1>().map(|b| b[0])
    }
    fn array(&mut self) -> Option<[f64; N_STATE]> {
        let mut b = [0.0; N_STATE];
        for v in &mut b {
            *v = self.f64()?;
        }
        Some(b)
    }
    /// At most `MAX_SHAPE_UNITS` values, after their count; `Err` for more.
    fn f64s(&mut self) -> Option<Result<Vec<f64>, String>> {
        let n = self.u32()? as usize;
        if n > MAX_SHAPE_UNITS {
            return Some(Err(format!("{n} shape units, at most {MAX_SHAPE_UNITS}")));
        }
        (0..n)
            .map(|_| self.f64())
            .collect::<Option<Vec<_>>>()
            .map(Ok)
    }
    /// An observation; `Err` names what is wrong with a well-formed but bad one.
    fn observation(&mut self) -> Option<Result<Observation, String>> {
        let frame = self.u64()?;
        let tracked = self.array()?;
        let outcome = match self.u8()? {
            0 => Outcome::NoFace,
            1 => Outcome::Untrusted {
                fit_nme: self.f64()?,
            },
            2 => {
                let (fitted, disagreement, fit_nme) = (self.array()?, self.f64()?, self.f64()?);
                match self.f64s()? {
                    Ok(shape_units) => Outcome::Fitted {
                        fitted,
                        disagreement,
                        fit_nme,
                        shape_units,
                    },
                    Err(e) => return Some(Err(e)),
                }
            }
            t => return Some(Err(format!("a landmark check's outcome of tag {t}"))),
        };
        Some(Ok(Observation {
            frame,
            tracked,
            outcome,
        }))
    }
    fn state(&mut self) -> Option<StateMsg> {
        let run_id = self.u64()?;
        let seq = self.u64()?;
        let mut b = [0.0; N_STATE];
        for v in &mut b {
            *v = self.f64()?;
        }
        let mut s = StateMsg::new(run_id, seq, b);
        s.status = self.u32()?;
        s.epoch = self.u32()?;
        for v in &mut s.residuals {
            *v = self.f64()?;
        }
        let mut lineage = [0u64; N_LINEAGE];
        for v in &mut lineage {
            *v = self.u64()?;
        }
        s.lineage = lineage;
        s.stage_iter = self.u32()?;
        Some(s)
    }
    fn final_state(&mut self) -> Option<FinalStateMsg> {
        let state = self.state()?;
        let mut vertices = [[0f32; 2]; N_VERTICES];
        for v in &mut vertices {
            *v = [self.f32()?, self.f32()?];
        }
        let mut shape_units = [0.0; N_SHAPE_UNITS];
        for v in &mut shape_units {
            *v = self.f64()?;
        }
        Some(FinalStateMsg {
            state,
            vertices,
            shape_units,
        })
    }
}

impl ReferenceCheckpoint {
    /// The largest payload of a checkpoint with references (and anchors) of `lens`
    /// values, at most `finals` final states sent and `held` not yet sent, a
    /// cut-detector frame of `thumb` samples and, with a drift correction, at most
    /// `checks` checks in flight ([`ReferenceCheckpoint::checks_in_flight`]; `None`: no
    /// correction).
    pub fn max_len(
        lens: &[usize],
        (finals, held): (usize, usize),
        thumb: usize,
        checks: Option<usize>,
    ) -> usize {
        // A shape: its count and the pipeline's 14 shape units.
        let shape = 4 + 8 * N_SHAPE_UNITS;
        let observation = 8 + 8 * N_STATE + 1 + 8 * N_STATE + 16 + shape;
        let correction = checks.map_or(0, |n| {
            let (lose_at, corrected_at, learned) = (1 + 32, 1 + 8, 1 + shape + 4);
            8 + 8
                + 4
                + 8 * n
                + 4
                + n * (8 + observation)
                + lose_at
                + corrected_at
                + 8 * 6
                + 8 * N_STATE
                + learned
        });
        let state = 8 + 8 + 8 * N_STATE + 4 + 4 + 8 * N_SFI + 8 * N_LINEAGE + 4;
        let patches = 4 + lens.iter().map(|n| 4 + 4 * n).sum::<usize>();
        8 + 8 * N_STATE
            + 2 * patches
            + 4
            + finals * (state + 8 * N_VERTICES + 8 * N_SHAPE_UNITS)
            + 4
            + held * (state + 8 * N_VERTICES + 8 * N_SHAPE_UNITS + 8 * N_STATE)
            + (8 + 4 + 3 + 8)
            + (4 + 4 + 4 + thumb + 8 * 32)
            + 1
            + correction
    }

    /// The most checks a correction with `delay` can have in flight (asked for and not
    /// yet answered, or answered and not yet applied): one per frame of the last `delay`
    /// (a check of frame `n` is in flight from the close of `n` to the start of
    /// `n + delay`), and one to spare.
    pub fn checks_in_flight(delay: u32) -> usize {
        delay as usize + 2
    }

    /// The payload bytes.
    pub fn encode(&self) -> Vec<u8> {
        let mut e = Enc(Vec::new());
        e.u64(self.seq);
        self.b.iter().for_each(|v| e.f64(*v));
        e.patches(&self.references);
        e.patches(&self.anchors);
        e.u32(self.finals.len() as u32);
        for f in &self.finals {
            e.final_state(f);
        }
        e.u32(self.held.len() as u32);
        for (f, b) in &self.held {
            e.final_state(f);
            b.iter().for_each(|v| e.f64(*v));
        }
        let s = &self.session;
        e.u64(s.frames);
        e.u32(s.epoch);
        e.u8(s.acquired as u8);
        e.u8(s.tracking as u8);
        e.u64(s.search_from);
        e.u8(s.cut.is_some() as u8);
        if let Some(c) = &s.cut {
            e.u32(c.size.0 as u32);
            e.u32(c.size.1 as u32);
            e.u32(c.thumb.len() as u32);
            e.0.extend_from_slice(&c.thumb);
            c.hist.iter().for_each(|v| e.f64(*v));
        }
        e.correction(&s.correction);
        e.0
    }

    /// Decodes a payload of [`ReferenceCheckpoint::encode`]; `path` names it in errors.
    /// Counts are checked against what this build has (never trusted).
    pub fn decode(bytes: &[u8], path: &Path) -> Result<Self, RecoveryError> {
        let corrupt = |reason: &str| RecoveryError::Corrupt {
            path: path.to_path_buf(),
            reason: reason.to_string(),
        };
        let mut d = Dec { bytes, at: 0 };
        let short = || corrupt("truncated reference-update checkpoint");
        let seq = d.u64().ok_or_else(short)?;
        let mut b = [0.0; N_STATE];
        for v in &mut b {
            *v = d.f64().ok_or_else(short)?;
        }
        let mut patches = |what: &str| -> Result<Vec<Vec<f32>>, RecoveryError> {
            let n = d.u32().ok_or_else(short)? as usize;
            if n > N_SFI {
                return Err(corrupt(&format!("{n} {what}, at most {N_SFI}")));
            }
            let mut list = Vec::with_capacity(n);
            for _ in 0..n {
                let len = d.u32().ok_or_else(short)? as usize;
                if len > super::messages::MAX_SFI_VALUES {
                    return Err(corrupt(&format!("one of the {what} has {len} values")));
                }
                let mut r = Vec::with_capacity(len);
                for _ in 0..len {
                    r.push(d.f32().ok_or_else(short)?);
                }
                list.push(r);
            }
            Ok(list)
        };
        let references = patches("references")?;
        let anchors = patches("anchors")?;
        let nf = d.u32().ok_or_else(short)? as usize;
        if nf > 64 {
            return Err(corrupt(&format!("{nf} final states kept, at most 64")));
        }
        let mut finals = Vec::with_capacity(nf);
        for _ in 0..nf {
            finals.push(d.final_state().ok_or_else(short)?);
        }
        let nh = d.u32().ok_or_else(short)? as usize;
        let most = crate::track::correct::MAX_REPORT_LAG as usize;
        if nh > most {
            return Err(corrupt(&format!("{nh} final states held, at most {most}")));
        }
        let mut held = Vec::with_capacity(nh);
        for _ in 0..nh {
            let f = d.final_state().ok_or_else(short)?;
            let mut b = [0.0; N_STATE];
            for v in &mut b {
                *v = d.f64().ok_or_else(short)?;
            }
            held.push((f, b));
        }
        let frames = d.u64().ok_or_else(short)?;
        let epoch = d.u32().ok_or_else(short)?;
        let flag = |v: Option<u8>| match v {
            Some(0) => Ok(false),
            Some(1) => Ok(true),
            Some(v) => Err(corrupt(&format!("a flag of value {v}"))),
            None => Err(short()),
        };
        let acquired = flag(d.u8())?;
        let tracking = flag(d.u8())?;
        let search_from = d.u64().ok_or_else(short)?;
        let cut = if flag(d.u8())? {
            let w = d.u32().ok_or_else(short)? as usize;
            let h = d.u32().ok_or_else(short)? as usize;
            let n = d.u32().ok_or_else(short)? as usize;
            if n > w.saturating_mul(h) || n > 1 << 26 {
                return Err(corrupt(&format!(
                    "a cut-detector frame of {n} samples for {w}x{h}"
                )));
            }
            let thumb = d.bytes.get(d.at..d.at + n).ok_or_else(short)?.to_vec();
            d.at += n;
            let mut hist = [0.0; 32];
            for v in &mut hist {
                *v = d.f64().ok_or_else(short)?;
            }
            Some(CutSnapshot {
                size: (w, h),
                thumb,
                hist,
            })
        } else {
            None
        };
        let correction = if flag(d.u8())? {
            let track = d.u64().ok_or_else(short)?;
            let acquired_at = d.u64().ok_or_else(short)?;
            let count = |d: &mut Dec<'_>, what: &str| -> Result<usize, RecoveryError> {
                let n = d.u32().ok_or_else(short)? as usize;
                if n > MAX_CHECKS {
                    return Err(corrupt(&format!("{n} {what}, at most {MAX_CHECKS}")));
                }
                Ok(n)
            };
            let n = count(&mut d, "landmark checks asked for")?;
            let requested = (0..n)
                .map(|_| d.u64().ok_or_else(short))
                .collect::<Result<Vec<_>, _>>()?;
            let n = count(&mut d, "landmark answers kept")?;
            let mut pending = Vec::with_capacity(n);
            for _ in 0..n {
                let at = d.u64().ok_or_else(short)?;
                let o = d
                    .observation()
                    .ok_or_else(short)?
                    .map_err(|e| corrupt(&e))?;
                pending.push((at, o));
            }
            let lose_at = if flag(d.u8())? {
                Some((
                    d.u64().ok_or_else(short)?,
                    d.u64().ok_or_else(short)?,
                    d.f64().ok_or_else(short)?,
                    d.f64().ok_or_else(short)?,
                ))
            } else {
                None
            };
            let corrected_at = if flag(d.u8())? {
                Some(d.u64().ok_or_else(short)?)
            } else {
                None
            };
            let mut n = [0u64; 6];
            for v in &mut n {
                *v = d.u64().ok_or_else(short)?;
            }
            let mut offset = Offset::default();
            for v in &mut offset.0 {
                *v = d.f64().ok_or_else(short)?;
            }
            let learning = flag(d.u8())?;
            let units = d.f64s().ok_or_else(short)?.map_err(|e| corrupt(&e))?;
            let shape = LearnedShape {
                units,
                samples: d.u32().ok_or_else(short)?,
            };
            Some(CorrectionSnapshot {
                track,
                acquired_at,
                requested,
                pending,
                lose_at,
                corrected_at,
                counts: CorrectionCounts {
                    checked: n[0],
                    gated: n[1],
                    agreed: n[2],
                    blend: n[3],
                    reset: n[4],
                    lost: n[5],
                },
                offset,
                learning,
                shape,
            })
        } else {
            None
        };
        if d.at != bytes.len() {
            return Err(corrupt("trailing bytes after the checkpoint"));
        }
        Ok(Self {
            seq,
            b,
            references,
            anchors,
            finals,
            held,
            session: SessionSnapshot {
                frames,
                epoch,
                acquired,
                tracking,
                search_from,
                cut,
                correction,
            },
        })
    }
}

/// The most checks in flight a checkpoint may hold (a corrupt count beyond it is refused).
const MAX_CHECKS: usize = 1024;

/// The most shape units a checkpoint's shape may have (a corrupt count beyond it is
/// refused; Candide-3 has 14).
const MAX_SHAPE_UNITS: usize = 64;

#[cfg(test)]
mod tests {
    use super::*;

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
