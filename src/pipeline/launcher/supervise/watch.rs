//! How the supervisor looks at its stage processes: stopped (SIGSTOP) or stalled past
//! their `stall_ms`, every stage waiting with nothing written (the run-wide quiet), and
//! their CPU while the run idles. The judgements only; [`super`] acts on them.

use super::*;

/// Whether process `pid` is stopped (state `T` or `t` in /proc).
pub(super) fn is_stopped(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .ok()
        .and_then(|s| {
            let rest = &s[s.rfind(')')? + 1..];
            rest.split_whitespace()
                .next()
                .map(|st| st == "T" || st == "t")
        })
        .unwrap_or(false)
}

/// Why stage `r` has stalled, if it has: busy on one message (its heartbeat in
/// `run_dir`) or stopped for longer than `limit`.
///
/// A stopped process is judged by how long it has been seen stopped only. Stopped in
/// the middle of a message, its heartbeat says "busy" from the message's start, which
/// is before the first look at /proc saw it stopped (by up to a poll interval, more on
/// a loaded machine): judged by the heartbeat too, it would be reported as busy.
pub(super) fn stalled(r: &mut Running, run_dir: Option<&Path>, limit: Duration) -> Option<String> {
    if is_stopped(r.child.id()) {
        let since = *r.stopped_since.get_or_insert_with(Instant::now);
        return (since.elapsed() > limit).then(|| {
            format!(
                "stalled: stopped for {:.1} s (stall_ms {})",
                since.elapsed().as_secs_f64(),
                limit.as_millis()
            )
        });
    }
    r.stopped_since = None;
    let busy = run_dir.and_then(|d| recovery::Beat::busy_for(&recovery::beat_path(d, &r.name)))?;
    (busy > limit).then(|| {
        format!(
            "stalled: busy on one message for {:.1} s (stall_ms {})",
            busy.as_secs_f64(),
            limit.as_millis()
        )
    })
}

/// The run-wide watch for a run whose stages all wait with nothing moving (a message
/// lost): since when, at which frame, and whether the stages were asked to send their
/// last messages again meanwhile.
#[derive(Debug)]
pub(super) struct Quiet {
    /// When the quiet began (the last frame written, or the last work before a nudge).
    began: Instant,
    /// When a stage was last at work, or the stages were last asked to send again.
    since: Instant,
    frames: u64,
    nudged: bool,
}

/// What [`Quiet::judge`] found.
#[derive(Debug, PartialEq)]
pub(super) enum Verdict {
    /// Something moves, or not for long enough yet.
    Fine,
    /// Quiet past the limit: ask every stage to send its last messages again.
    Nudge { seconds: f64 },
    /// Quiet past the limit again after the stages were asked: the run cannot go on.
    Stop { seconds: f64 },
}

impl Quiet {
    pub(super) fn new(now: Instant) -> Self {
        Self {
            began: now,
            since: now,
            frames: 0,
            nudged: false,
        }
    }

    /// One look at the run at `now`: `all_waiting` when every stage waits (else
    /// something is at work), `frames` written so far, `limit` the quiet allowed.
    pub(super) fn judge(
        &mut self,
        all_waiting: bool,
        frames: u64,
        limit: Duration,
        now: Instant,
    ) -> Verdict {
        if frames != self.frames {
            *self = Self {
                frames,
                ..Self::new(now)
            };
            return Verdict::Fine;
        }
        // A stage at work (those asked to send again are, for a moment) restarts the
        // clock; a nudge stays counted, and the quiet is timed from before it.
        if !all_waiting {
            self.since = now;
            if !self.nudged {
                self.began = now;
            }
            return Verdict::Fine;
        }
        if now.duration_since(self.since) <= limit {
            return Verdict::Fine;
        }
        let seconds = now.duration_since(self.began).as_secs_f64();
        if self.nudged {
            return Verdict::Stop { seconds };
        }
        self.nudged = true;
        self.since = now;
        Verdict::Nudge { seconds }
    }
}

/// When every stage runs and waits (its heartbeat in `run_dir` says so; none busy,
/// starting or stopped, none without a heartbeat): what each waits for, as `stage:
/// what; ...`.
pub(super) fn all_waiting(running: &[Option<Running>], run_dir: &Path) -> Option<String> {
    let mut waits = Vec::new();
    for r in running {
        let r = r.as_ref().filter(|r| r.status.is_none())?;
        if is_stopped(r.child.id()) {
            return None;
        }
        match recovery::Beat::read(&recovery::beat_path(run_dir, &r.name))? {
            recovery::BeatView::Waiting(what) => waits.push(format!("{}: {what}", r.name)),
            recovery::BeatView::Busy(_) | recovery::BeatView::Untimed(_) => return None,
        }
    }
    (!waits.is_empty()).then(|| waits.join("; "))
}

/// Kills the first running stage found stalled past its `stall_ms` ([`stalled`]) and
/// says which and why.
pub(super) fn kill_stalled(
    running: &mut [Option<Running>],
    graph: &ValidGraph,
    run_dir: Option<&Path>,
) -> Option<(usize, String)> {
    for (i, r) in running.iter_mut().enumerate() {
        let Some(r) = r.as_mut().filter(|r| r.status.is_none()) else {
            continue;
        };
        let limit = graph.stages[i].restart.stall_ms;
        if limit == 0 {
            continue;
        }
        if let Some(why) = stalled(r, run_dir, Duration::from_millis(limit)) {
            let _ = r.child.kill();
            r.status = r.child.wait().ok();
            return Some((i, why));
        }
    }
    None
}

/// Each running stage's share of one core while the run idles for `d` before the
/// capture starts (`LaunchOptions::idle_probe`), in percent.
pub(super) fn idle_probe(running: &[Option<Running>], d: Duration) -> Vec<(String, f64)> {
    let before: Vec<Option<Duration>> = running
        .iter()
        .map(|r| r.as_ref().and_then(|r| cpu_of(r.child.id())))
        .collect();
    std::thread::sleep(d);
    let mut idle_cpu = Vec::new();
    for (r, b) in running.iter().zip(before) {
        if let (Some(r), Some(b)) = (r, b) {
            if let Some(a) = cpu_of(r.child.id()) {
                let pct = 100.0 * (a.saturating_sub(b)).as_secs_f64() / d.as_secs_f64();
                idle_cpu.push((r.name.clone(), pct));
            }
        }
    }
    idle_cpu
}
