//! The launcher's live progress line (`facetrack run`, on a terminal): frames, frames
//! per second and each stage's recent median, from the final states the sink
//! republishes.

use std::collections::VecDeque;
use std::time::Instant;

use crate::pipeline::messages::FinalStateMsg;

/// The live progress line, from the sink's final states: frames, frames per second, and
/// per stage the p50 over the last [`Progress::WINDOW`] frames of the time from the
/// previous stage's send stamp to its own (lineage), i.e. its service plus the hop in.
#[derive(Debug, Default)]
pub(super) struct Progress {
    /// Frames seen: the next frame's number.
    pub(super) frames: u64,
    first: Option<Instant>,
    last: Option<Instant>,
    recent: VecDeque<[u64; 5]>,
}

impl Progress {
    const WINDOW: usize = 128;
    const STAGES: [&'static str; 5] = ["pose", "upper", "mouth", "ref", "sink"];

    /// Counts final state `m`, received at `now`.
    pub(super) fn add(&mut self, m: &FinalStateMsg, now: Instant) {
        use crate::pipeline::messages::{LINEAGE_FINAL, LINEAGE_SEED, LINEAGE_SFI, LINEAGE_SINK};
        // Frames come in order; one sent again after a restart is counted once. (The
        // count is the next frame's number: a queue overflow cannot make it lag.)
        if m.state.seq < self.frames {
            return;
        }
        self.frames = m.state.seq + 1;
        self.first.get_or_insert(now);
        self.last = Some(now);
        let l = &m.state.lineage;
        let marks = [
            l[LINEAGE_SEED],
            l[LINEAGE_SFI],
            l[LINEAGE_SFI + 1],
            l[LINEAGE_SFI + 2],
            l[LINEAGE_FINAL],
            l[LINEAGE_SINK],
        ];
        if marks.iter().all(|&t| t > 0) {
            let mut d = [0u64; 5];
            for (i, v) in d.iter_mut().enumerate() {
                *v = marks[i + 1].saturating_sub(marks[i]);
            }
            if self.recent.len() == Self::WINDOW {
                self.recent.pop_front();
            }
            self.recent.push_back(d);
        }
    }

    /// The line: frames, fps and the per-stage medians.
    pub(super) fn line(&self) -> String {
        let fps = match (self.first, self.last) {
            (Some(a), Some(b)) if b > a && self.frames > 1 => {
                (self.frames - 1) as f64 / (b - a).as_secs_f64()
            }
            _ => 0.0,
        };
        let mut s = format!("frames {:>6}  {fps:>7.1} fps", self.frames);
        if !self.recent.is_empty() {
            s += "  p50 µs:";
            for (i, name) in Self::STAGES.iter().enumerate() {
                let mut v: Vec<u64> = self.recent.iter().map(|d| d[i]).collect();
                v.sort_unstable();
                s += &format!(" {name} {:.0}", v[v.len() / 2] as f64 / 1e3);
            }
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::messages::{StateMsg, N_LINEAGE};
    use std::time::Duration;

    fn final_with(seq: u64, lineage: [u64; N_LINEAGE]) -> FinalStateMsg {
        let mut state = StateMsg::new(1, seq, [0.0; crate::model::N_STATE]);
        state.lineage = lineage;
        FinalStateMsg {
            state,
            vertices: [[0.0; 2]; crate::model::N_VERTICES],
            shape_units: [0.0; crate::pipeline::messages::N_SHAPE_UNITS],
        }
    }

    #[test]
    fn progress_line_has_frames_fps_and_per_stage_medians() {
        let mut p = Progress::default();
        let t0 = Instant::now();
        // Frame 0 (no lineage) counts as a frame but not in the medians.
        p.add(&final_with(0, [0; N_LINEAGE]), t0);
        for (k, extra) in [0u64, 1000, 2000].into_iter().enumerate() {
            // seed 1 ms, then +400 µs (pose), +200 (upper), +300 (mouth), +100 (ref),
            // +50 + extra (sink).
            let base = 1_000_000 * (k as u64 + 1);
            let l = [
                base - 10_000,
                base,
                base + 400_000,
                base + 600_000,
                base + 900_000,
                base + 1_000_000,
                base + 1_050_000 + extra * 1000,
                0,
            ];
            p.add(
                &final_with(k as u64 + 1, l),
                t0 + Duration::from_millis(10 * (k as u64 + 1)),
            );
        }
        // A frame sent again after a restart is counted once.
        p.add(
            &final_with(3, [0; N_LINEAGE]),
            t0 + Duration::from_millis(40),
        );
        let line = p.line();
        // 3 frames after the first in 30 ms: 100 fps.
        assert!(line.starts_with("frames      4    100.0 fps"), "{line}");
        assert!(
            line.ends_with("p50 µs: pose 400 upper 200 mouth 300 ref 100 sink 1050"),
            "{line}"
        );
    }
}
