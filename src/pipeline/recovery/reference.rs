//! The checkpoint payload of reference-update ([`ReferenceCheckpoint`]): what it keeps
//! after each frame, encoded little-endian with its lengths, and decoded with one error
//! naming the file for anything truncated or out of range.

use std::path::Path;

use super::RecoveryError;
use crate::app::session::{CorrectionCounts, CorrectionSnapshot, SessionSnapshot};
use crate::model::{N_STATE, N_VERTICES};
use crate::pipeline::messages::{FinalStateMsg, StateMsg, N_LINEAGE, N_SFI, N_SHAPE_UNITS};
use crate::track::correct::{LearnedShape, Observation, Offset, Outcome};
use crate::track::health::CutSnapshot;

/// What reference-update keeps after each frame ([`super::Checkpoint`] payload).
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
                if len > crate::pipeline::messages::MAX_SFI_VALUES {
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
