//! Per-stage profiling of the pipeline: latency histograms, a bounded event trace, and the
//! run's reports (`report.json`, a Chrome trace `trace.json`, a plain-text table).
//!
//! Every stage process owns one [`Recorder`]. For each message it handles it calls
//! [`Recorder::record`] with the time it blocked waiting for the message and the service
//! interval, for each message received [`Recorder::record_hop`] with the transport latency
//! of its link (receive time minus the sender's lineage stamp), and the sink calls
//! [`Recorder::record_e2e`] with capture → sink latency. At exit
//! [`Recorder::finish`] makes a [`StageProfile`], which the stage sends to the launcher as
//! one JSON line ([`StageProfile::to_json_line`] / [`StageProfile::from_json_line`]); the
//! launcher gathers them into a [`RunProfile`] and writes the reports
//! ([`RunProfile::write`], [`RunProfile::format_table`]).
//!
//! All times are `CLOCK_MONOTONIC` nanoseconds taken by the caller (the module reads no
//! clock itself), so stamps from different processes of the machine compare directly and
//! the trace of every stage lands on one time axis.
//!
//! # Overhead
//!
//! - The recorder never reads a clock: the caller already has the stamps it needs for
//!   the pipeline's lineage, so profiling adds no `clock_gettime` call of its own.
//! - Histograms are [`hdrhistogram::Histogram<u64>`] over `1 ns ..= 60 s`
//!   ([`LOWEST_NS`], [`HIGHEST_NS`]) with the graph's significant digits. They are
//!   allocated once, in [`Recorder::new`] (service and wait), at the first message of a
//!   link ([`Recorder::record_hop`]) or at the first end-to-end sample, of all rows and
//!   of the steady ones ([`Recorder::record_e2e`]); a sample is then an index computation and one counter
//!   increment, with `saturating_record` (values out of range are clamped, never an error
//!   or a panic).
//! - With tracing off, [`Recorder::record`] is allocation-free: two histogram increments
//!   and two counters.
//! - With tracing on, each message also appends a 40-byte event (`&'static str` label, no
//!   string copy) to a vector preallocated to `min(max_events, 4096)` entries; it grows by
//!   doubling, amortised, but never beyond `max_events` (growth is `reserve_exact` capped
//!   at the limit). Past the limit events are only counted ([`StageProfile::events_dropped`]).
//!   The default limit, [`DEFAULT_MAX_EVENTS`], bounds a stage's trace to 8 MB.
//! - [`Recorder::record_hop`] finds its link by a linear scan over the few links of the
//!   stage (a string comparison each); only the first message of a link allocates.
//! - Histogram memory grows with the precision: per histogram about 0.2 MB at 3 digits,
//!   3 MB at 4 digits and 21 MB at 5 digits (`u64` counters over 1 ns ..= 60 s).
//!
//!   Histograms are zeroed allocations, so only the pages actually touched become
//!   resident.
//!
//! Measured on the project's 2-core machine (release build, the ignored test
//! `bench_record`, 3 digits, values spread over 1 ns ..= 65 µs, loop overhead included):
//! `record` costs 6–7 ns per call without trace, 7–7.5 ns with trace (keeping events,
//! growth and first-touch page faults included), 6–7 ns with trace past the limit;
//! `record_hop` 6–7 ns.
//!
//! # CPU time
//!
//! [`Recorder::finish`] reads the process CPU time (user + system) from `/proc/self/stat`
//! (fields 14 and 15, in clock ticks). `USER_HZ` would come from `sysconf(_SC_CLK_TCK)`,
//! which needs libc: the module assumes 100 ticks per second, the value of every Linux
//! architecture's user ABI ([`USER_HZ`]). Outside Linux, or if the file cannot be read, the
//! CPU time is `None`. It is the CPU time of the whole *process*: when several stages run
//! as threads of one process, each reports the same value, and the caller should replace
//! [`StageProfile::cpu_ns`] (a public field) with `None` or a per-thread figure.
//!
//! # Trace
//!
//! [`RunProfile::trace_json`] is the Chrome "Trace Event Format" (opens in Perfetto or
//! `chrome://tracing`): one process track per stage (`process_name` metadata, `pid` = the
//! stage's pid, `tid` 1) and one complete event (`ph: "X"`) per recorded message, with
//! `ts`/`dur` in microseconds relative to the earliest event of the run. If several stages
//! share a pid (an in-process run) they become threads `tid` 1, 2, … of that process, each
//! with its `thread_name`, and the process is named after all of them.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use thiserror::Error;

/// Smallest value a histogram tracks, ns; smaller samples (0) are recorded as this.
pub const LOWEST_NS: u64 = 1;
/// Largest value a histogram tracks, ns (60 s); larger samples are recorded as this.
pub const HIGHEST_NS: u64 = 60_000_000_000;
/// Histogram significant digits when the graph names none.
pub const DEFAULT_PRECISION: u8 = 3;
/// Events a stage keeps for the trace by default; later ones are counted as dropped.
pub const DEFAULT_MAX_EVENTS: usize = 200_000;
/// Events preallocated when tracing (at most `max_events`).
pub const INITIAL_EVENT_CAPACITY: usize = 4096;
/// Clock ticks per second assumed for `/proc/self/stat` (Linux's `USER_HZ`).
pub const USER_HZ: u64 = 100;

/// Errors of profiling.
#[derive(Debug, Error)]
pub enum ProfileError {
    /// The histogram precision is not in `1..=5` significant digits.
    #[error("histogram precision {0} is outside 1..=5 significant digits")]
    Precision(u8),
    /// A report file or directory could not be created or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A report could not be serialised to its file.
    #[error("{}: {source}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: serde_json::Error,
    },
    /// A stage profile line received from a stage is not valid JSON of a [`StageProfile`].
    #[error("stage profile line: {0}")]
    Line(serde_json::Error),
}

/// A latency distribution, in microseconds, read from a histogram.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Summary {
    /// Samples recorded.
    pub count: u64,
    /// Mean, µs.
    pub mean: f64,
    /// Median, µs.
    pub p50: f64,
    /// 90th percentile, µs.
    pub p90: f64,
    /// 99th percentile, µs.
    pub p99: f64,
    /// Largest sample, µs.
    pub max: f64,
}

impl Summary {
    /// The summary of a histogram of nanoseconds (all zero when it is empty).
    ///
    /// Percentiles and the maximum are the highest value equivalent to the bucket they fall
    /// in, so they are exact to the histogram's significant digits.
    pub fn from_histogram(h: &Histogram<u64>) -> Self {
        if h.is_empty() {
            return Summary::default();
        }
        let us = |ns: u64| ns as f64 / 1000.0;
        Summary {
            count: h.len(),
            mean: h.mean() / 1000.0,
            p50: us(h.value_at_quantile(0.50)),
            p90: us(h.value_at_quantile(0.90)),
            p99: us(h.value_at_quantile(0.99)),
            max: us(h.max()),
        }
    }
}

/// The transport latency of one input link of a stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HopSummary {
    /// The link, e.g. `"reference-update.state -> pose-cca.state"`.
    pub link: String,
    /// Receive time minus the sender's send stamp, µs.
    pub latency_us: Summary,
}

/// One handled message, for the trace.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Event {
    /// What the message was (`"state"`, `"request"`, `"frame"`, …).
    pub label: String,
    /// Its frame number.
    pub seq: u64,
    /// Start of its service, `CLOCK_MONOTONIC` ns.
    pub start_ns: u64,
    /// Length of its service, ns.
    pub dur_ns: u64,
}

/// What a stage reports at exit, sent to the launcher as one JSON line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageProfile {
    /// The stage's name in the graph.
    pub stage: String,
    /// The stage's kind (`capture`, `pose-cca`, …).
    pub kind: String,
    /// The process id of the stage.
    pub pid: u32,
    /// Messages handled ([`Recorder::record`] calls).
    pub count: u64,
    /// Messages received on all inputs ([`Recorder::count_received`]).
    pub received: u64,
    /// Frames the stage saw (the sink: rows written).
    pub frames: u64,
    /// Service time per handled message, µs.
    pub service_us: Summary,
    /// Time blocked waiting for each handled message, µs.
    pub wait_us: Summary,
    /// Transport latency per input link, in the order the links were first seen.
    pub hops: Vec<HopSummary>,
    /// End-to-end latency (capture → sink) per frame, µs; only the sink has it.
    pub e2e_us: Option<Summary>,
    /// The same over the frames captured after the first row was written: the start-up's
    /// backlog left out (the frames of the capture's window, published at once, wait for
    /// frame 0's training), so its tail is the steady run's.
    #[serde(default)]
    pub e2e_steady_us: Option<Summary>,
    /// The recorded messages, in order (empty when tracing was off).
    pub events: Vec<Event>,
    /// Messages not kept in `events` because the limit was reached.
    pub events_dropped: u64,
    /// Wall time of the stage, ns (given to [`Recorder::finish`]).
    pub wall_ns: u64,
    /// CPU time (user + system) of the process, ns, if `/proc/self/stat` was readable.
    pub cpu_ns: Option<u64>,
    /// Start of the first recorded message, ns (0: none).
    #[serde(default)]
    pub first_ns: u64,
    /// End of the last recorded message, ns (0: none).
    #[serde(default)]
    pub last_ns: u64,
    /// When the second end-to-end latency was recorded, ns (0: fewer than two). The
    /// sink records one per row after frame 0's, so this is frame 2's row: past frame
    /// 0's start-up (the CCA stages train on frame 0) and the first frame after it.
    #[serde(default)]
    pub e2e_second_ns: u64,
    /// When the last end-to-end latency was recorded, ns (0: none).
    #[serde(default)]
    pub e2e_last_ns: u64,
    /// Health events by kind (non-finite states, residuals past the loss threshold).
    #[serde(default)]
    pub health: std::collections::BTreeMap<String, u64>,
}

impl StageProfile {
    /// The profile as one JSON line, without the trailing newline.
    pub fn to_json_line(&self) -> String {
        // Serialising plain data with string keys cannot fail.
        serde_json::to_string(self).unwrap_or_default()
    }

    /// Parses a line made by [`StageProfile::to_json_line`].
    pub fn from_json_line(line: &str) -> Result<Self, ProfileError> {
        serde_json::from_str(line.trim_end()).map_err(ProfileError::Line)
    }

    /// CPU use of the process over the stage's wall time, percent (100 = one core busy).
    pub fn cpu_pct(&self) -> Option<f64> {
        match self.cpu_ns {
            Some(cpu) if self.wall_ns > 0 => Some(cpu as f64 / self.wall_ns as f64 * 100.0),
            _ => None,
        }
    }
}

/// An event as recorded: the label is not copied.
#[derive(Debug, Clone, Copy)]
struct RawEvent {
    label: &'static str,
    seq: u64,
    start_ns: u64,
    dur_ns: u64,
}

/// Records one stage's work inside its process.
#[derive(Debug)]
pub struct Recorder {
    stage: String,
    kind: String,
    precision: u8,
    service: Histogram<u64>,
    wait: Histogram<u64>,
    hops: Vec<(String, Histogram<u64>)>,
    e2e: Option<Histogram<u64>>,
    e2e_steady: Option<Histogram<u64>>,
    e2e_first_ns: u64,
    count: u64,
    received: u64,
    frames: u64,
    trace: bool,
    max_events: usize,
    events: Vec<RawEvent>,
    events_dropped: u64,
    first_ns: u64,
    last_ns: u64,
    e2e_count: u64,
    e2e_second_ns: u64,
    e2e_last_ns: u64,
    health: std::collections::BTreeMap<String, u64>,
}

fn histogram(precision: u8) -> Result<Histogram<u64>, ProfileError> {
    if !(1..=5).contains(&precision) {
        return Err(ProfileError::Precision(precision));
    }
    Histogram::new_with_bounds(LOWEST_NS, HIGHEST_NS, precision)
        .map_err(|_| ProfileError::Precision(precision))
}

/// Records `ns` clamped to `LOWEST_NS ..= HIGHEST_NS`.
#[inline]
fn put(h: &mut Histogram<u64>, ns: u64) {
    h.saturating_record(ns.clamp(LOWEST_NS, HIGHEST_NS));
}

impl Recorder {
    /// A recorder for stage `stage` of kind `kind`, with histograms of `precision`
    /// significant digits (`1..=5`, from the graph, default [`DEFAULT_PRECISION`]).
    ///
    /// With `trace`, every handled message is also kept as an [`Event`] for the Chrome
    /// trace, at most [`DEFAULT_MAX_EVENTS`] of them (see [`Recorder::with_max_events`]);
    /// beyond that they are counted as dropped.
    pub fn new(stage: &str, kind: &str, precision: u8, trace: bool) -> Result<Self, ProfileError> {
        let service = histogram(precision)?;
        let wait = service.clone();
        let mut r = Recorder {
            stage: stage.to_owned(),
            kind: kind.to_owned(),
            precision,
            service,
            wait,
            hops: Vec::with_capacity(4),
            e2e: None,
            e2e_steady: None,
            e2e_first_ns: 0,
            count: 0,
            received: 0,
            frames: 0,
            trace,
            max_events: DEFAULT_MAX_EVENTS,
            events: Vec::new(),
            events_dropped: 0,
            first_ns: 0,
            last_ns: 0,
            e2e_count: 0,
            e2e_second_ns: 0,
            e2e_last_ns: 0,
            health: Default::default(),
        };
        r.preallocate();
        Ok(r)
    }

    /// Sets the number of events kept for the trace (default [`DEFAULT_MAX_EVENTS`]).
    /// Events already kept beyond the new limit are discarded and counted as dropped.
    pub fn with_max_events(mut self, max_events: usize) -> Self {
        self.max_events = max_events;
        if self.events.len() > max_events {
            self.events_dropped += (self.events.len() - max_events) as u64;
            self.events.truncate(max_events);
        }
        self.events.shrink_to(max_events);
        self.preallocate();
        self
    }

    fn preallocate(&mut self) {
        if self.trace {
            let want = self.max_events.min(INITIAL_EVENT_CAPACITY);
            if self.events.capacity() < want {
                self.events.reserve_exact(want - self.events.len());
            }
        }
    }

    /// One handled message: `label` (e.g. `"state"`, `"request"`, `"frame"`), its frame
    /// `seq`, `wait_ns` the time blocked waiting for it, `start_ns`/`end_ns` its service
    /// interval (`CLOCK_MONOTONIC` ns). Values saturate into the histograms' range
    /// (1 ns ..= 60 s; an `end_ns` before `start_ns` counts as 1 ns); it never panics.
    #[inline]
    pub fn record(
        &mut self,
        label: &'static str,
        seq: u64,
        wait_ns: u64,
        start_ns: u64,
        end_ns: u64,
    ) {
        let dur_ns = end_ns.saturating_sub(start_ns);
        put(&mut self.service, dur_ns);
        put(&mut self.wait, wait_ns);
        self.count += 1;
        if self.first_ns == 0 {
            self.first_ns = start_ns;
        }
        self.last_ns = self.last_ns.max(end_ns);
        if self.trace {
            self.keep(RawEvent {
                label,
                seq,
                start_ns,
                dur_ns,
            });
        }
    }

    #[inline]
    fn keep(&mut self, e: RawEvent) {
        let len = self.events.len();
        if len >= self.max_events {
            self.events_dropped += 1;
            return;
        }
        if len == self.events.capacity() {
            // Double, but never past the limit.
            let grow = len.max(1).min(self.max_events - len);
            self.events.reserve_exact(grow);
        }
        self.events.push(e);
    }

    /// The transport latency of one message on input link `link` (e.g.
    /// `"reference-update.state -> pose-cca.state"`): receive time minus the sender's send
    /// stamp, ns. The first message of a link allocates its histogram.
    pub fn record_hop(&mut self, link: &str, ns: u64) {
        if let Some((_, h)) = self.hops.iter_mut().find(|(l, _)| l == link) {
            put(h, ns);
            return;
        }
        // The precision was checked in `new`, so this cannot fail.
        if let Ok(mut h) = histogram(self.precision) {
            put(&mut h, ns);
            self.hops.push((link.to_owned(), h));
        }
    }

    /// End-to-end latency (capture → sink) of one frame, ns, recorded at `at_ns` (only
    /// the sink calls it, once per row: the times of the second and the last give the
    /// run's steady rate, [`RunProfile::steady_fps`]; a frame captured, `at_ns - ns`,
    /// after the first row's time also counts in [`StageProfile::e2e_steady_us`]).
    pub fn record_e2e(&mut self, ns: u64, at_ns: u64) {
        self.e2e_count += 1;
        if self.e2e_count == 1 {
            self.e2e_first_ns = at_ns;
        } else if at_ns.saturating_sub(ns) >= self.e2e_first_ns {
            if self.e2e_steady.is_none() {
                self.e2e_steady = histogram(self.precision).ok();
            }
            if let Some(h) = self.e2e_steady.as_mut() {
                put(h, ns);
            }
        }
        if self.e2e_count == 2 {
            self.e2e_second_ns = at_ns;
        }
        self.e2e_last_ns = self.e2e_last_ns.max(at_ns);
        if self.e2e.is_none() {
            self.e2e = histogram(self.precision).ok();
        }
        if let Some(h) = self.e2e.as_mut() {
            put(h, ns);
        }
    }

    /// Counts `n` messages received on any input (for hops per frame).
    #[inline]
    pub fn count_received(&mut self, n: u64) {
        self.received = self.received.saturating_add(n);
    }

    /// Counts one health event `what` (e.g. "non-finite state"): returns how many there
    /// were, this one included, so that the caller can log the first.
    pub fn count_health(&mut self, what: &str) -> u64 {
        let n = self.health.entry(what.to_string()).or_insert(0);
        *n += 1;
        *n
    }

    /// Sets the number of frames this stage saw (the sink: rows written).
    pub fn set_frames(&mut self, frames: u64) {
        self.frames = frames;
    }

    /// The summary to send to the launcher; `wall_ns` is the stage's wall time. Reads the
    /// process CPU time from `/proc/self/stat` (see the module doc).
    pub fn finish(&self, wall_ns: u64) -> StageProfile {
        StageProfile {
            stage: self.stage.clone(),
            kind: self.kind.clone(),
            pid: std::process::id(),
            count: self.count,
            received: self.received,
            frames: self.frames,
            service_us: Summary::from_histogram(&self.service),
            wait_us: Summary::from_histogram(&self.wait),
            hops: self
                .hops
                .iter()
                .map(|(link, h)| HopSummary {
                    link: link.clone(),
                    latency_us: Summary::from_histogram(h),
                })
                .collect(),
            e2e_us: self.e2e.as_ref().map(Summary::from_histogram),
            e2e_steady_us: self.e2e_steady.as_ref().map(Summary::from_histogram),
            events: self
                .events
                .iter()
                .map(|e| Event {
                    label: e.label.to_owned(),
                    seq: e.seq,
                    start_ns: e.start_ns,
                    dur_ns: e.dur_ns,
                })
                .collect(),
            events_dropped: self.events_dropped,
            first_ns: self.first_ns,
            last_ns: self.last_ns,
            e2e_second_ns: self.e2e_second_ns,
            e2e_last_ns: self.e2e_last_ns,
            health: self.health.clone(),
            wall_ns,
            cpu_ns: process_cpu_ns(),
        }
    }
}

/// CPU time (user + system) of this process, ns, from `/proc/self/stat`.
pub fn process_cpu_ns() -> Option<u64> {
    std::fs::read_to_string("/proc/self/stat")
        .ok()
        .and_then(|s| parse_proc_stat_cpu_ns(&s))
}

/// User + system CPU time, ns, of a `/proc/PID/stat` line (fields 14 `utime` and 15
/// `stime`, in ticks of [`USER_HZ`]). The command name (field 2) may hold spaces and
/// parentheses: fields are counted after its last `)`.
pub fn parse_proc_stat_cpu_ns(stat: &str) -> Option<u64> {
    let rest = &stat[stat.rfind(')')? + 1..];
    // `rest` starts at field 3 (state): utime is field 14, stime field 15.
    let mut fields = rest.split_ascii_whitespace().skip(11);
    let utime: u64 = fields.next()?.parse().ok()?;
    let stime: u64 = fields.next()?.parse().ok()?;
    utime
        .checked_add(stime)?
        .checked_mul(1_000_000_000 / USER_HZ)
}

mod report;
pub use report::{RestartRecord, RunProfile};

#[cfg(test)]
mod tests {
    use super::*;

    const US: u64 = 1000;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    fn stage(name: &str, pid: u32, received: u64, events: Vec<Event>) -> StageProfile {
        StageProfile {
            stage: name.to_owned(),
            kind: name.to_owned(),
            pid,
            count: events.len() as u64,
            received,
            frames: 0,
            service_us: Summary::default(),
            wait_us: Summary::default(),
            hops: Vec::new(),
            e2e_us: None,
            e2e_steady_us: None,
            events,
            events_dropped: 0,
            first_ns: 0,
            last_ns: 0,
            e2e_second_ns: 0,
            e2e_last_ns: 0,
            health: Default::default(),
            wall_ns: 0,
            cpu_ns: None,
        }
    }

    #[test]
    fn first_and_last_times_span_the_recorded_messages() {
        let mut r = Recorder::new("s", "k", 3, false).expect("recorder");
        r.record("m", 0, 0, 1_000, 1_500);
        r.record("m", 1, 0, 2_000, 2_700);
        r.record("m", 2, 0, 1_800, 1_900);
        let p = r.finish(10_000);
        assert_eq!((p.first_ns, p.last_ns), (1_000, 2_700));
    }

    fn ev(label: &str, seq: u64, start_ns: u64, dur_ns: u64) -> Event {
        Event {
            label: label.to_owned(),
            seq,
            start_ns,
            dur_ns,
        }
    }

    #[test]
    fn precision_is_checked() {
        for p in [0u8, 6, 255] {
            assert!(matches!(
                Recorder::new("s", "k", p, false),
                Err(ProfileError::Precision(q)) if q == p
            ));
        }
        for p in 1..=5u8 {
            assert!(Recorder::new("s", "k", p, false).is_ok());
        }
    }

    #[test]
    fn summary_of_1_to_1000_us() {
        // Service times 1, 2, …, 1000 µs: median 500, p90 900, p99 990, max 1000, mean
        // 500.5 µs. At 3 significant digits a value is exact to 1/1024 of its magnitude
        // (0.1 %), and percentiles are the top of their bucket, so never below the answer.
        let mut r = Recorder::new("s", "k", 3, false).unwrap();
        for i in 1..=1000u64 {
            r.record("state", i, 0, 10_000, 10_000 + i * US);
        }
        let s = r.finish(1).service_us;
        assert_eq!(s.count, 1000);
        for (got, want) in [
            (s.p50, 500.0),
            (s.p90, 900.0),
            (s.p99, 990.0),
            (s.max, 1000.0),
        ] {
            assert!(got >= want && got <= want * 1.001, "{got} vs {want}");
        }
        assert!(close(s.mean, 500.5, 0.5), "{}", s.mean);
    }

    #[test]
    fn values_saturate() {
        let mut r = Recorder::new("s", "k", 3, true).unwrap();
        // end before start, zero wait, and a 2-minute wait: no panic, clamped.
        r.record("x", 0, 0, 100, 50);
        r.record("x", 1, 120_000_000_000, 0, u64::MAX);
        r.record_hop("a -> b", 0);
        r.record_hop("a -> b", u64::MAX);
        r.record_e2e(u64::MAX, 5);
        let p = r.finish(1);
        assert_eq!(p.service_us.count, 2);
        // The smallest bucket holds 1 ns = 0.001 µs; the clamp is 60 s = 6e7 µs.
        assert!(close(p.service_us.p50, 0.001, 1e-9), "{}", p.service_us.p50);
        assert!(close(p.service_us.max, 6e7, 6e7 * 1e-3));
        assert!(close(p.wait_us.max, 6e7, 6e7 * 1e-3));
        assert_eq!(p.hops[0].latency_us.count, 2);
        assert!(close(p.e2e_us.unwrap().max, 6e7, 6e7 * 1e-3));
        // The event keeps the real duration (saturated subtraction), not the clamp.
        assert_eq!(p.events[0].dur_ns, 0);
        assert_eq!(p.events[1].dur_ns, u64::MAX);
    }

    #[test]
    fn the_second_and_the_last_end_to_end_times_are_kept() {
        let mut r = Recorder::new("sink", "sink", 3, false).unwrap();
        let p = r.finish(1);
        assert_eq!((p.e2e_second_ns, p.e2e_last_ns), (0, 0));
        // 5 ns latencies (the times are ns too).
        r.record_e2e(5, 10);
        assert_eq!(r.finish(1).e2e_second_ns, 0);
        for at in [20, 35, 50] {
            r.record_e2e(5, at);
        }
        let p = r.finish(1);
        assert_eq!((p.e2e_second_ns, p.e2e_last_ns), (20, 50));
        assert_eq!(p.e2e_us.unwrap().count, 4);
        // Frames captured at 15, 30 and 45 ns, after the first row (10 ns): all steady.
        assert_eq!(p.e2e_steady_us.unwrap().count, 3);
    }

    #[test]
    fn the_steady_latency_leaves_out_the_frames_captured_before_the_first_row() {
        let mut r = Recorder::new("sink", "sink", 3, false).unwrap();
        // Frames 1-3 captured at 1 ms and written from 90 ms on (the start-up's backlog),
        // then frames captured after the first row, 2 ms each.
        for at in [90, 91, 92] {
            r.record_e2e((at - 1) * 1_000_000, at * 1_000_000);
        }
        for at in [95, 97, 99] {
            r.record_e2e(2_000_000, at * 1_000_000);
        }
        let p = r.finish(1);
        let all = p.e2e_us.unwrap();
        assert_eq!(all.count, 6);
        assert!(all.max > 90_000.0);
        let steady = p.e2e_steady_us.unwrap();
        assert_eq!(steady.count, 3);
        assert!(close(steady.max, 2000.0, 2.0), "{}", steady.max);
    }

    #[test]
    fn hops_and_e2e_per_link() {
        let mut r = Recorder::new("pose", "pose-cca", 3, false).unwrap();
        for _ in 0..3 {
            r.record_hop("ru.state -> pose.state", 10 * US);
        }
        r.record_hop("pw.patch -> pose.patch", 20 * US);
        r.count_received(4);
        r.count_received(2);
        r.set_frames(7);
        let p = r.finish(1);
        assert_eq!(p.hops.len(), 2);
        assert_eq!(p.hops[0].link, "ru.state -> pose.state");
        assert_eq!(p.hops[0].latency_us.count, 3);
        assert!(close(p.hops[0].latency_us.p50, 10.0, 0.01));
        assert_eq!(p.hops[1].latency_us.count, 1);
        assert!(close(p.hops[1].latency_us.p99, 20.0, 0.02));
        assert_eq!(p.received, 6);
        assert_eq!(p.frames, 7);
        assert!(p.e2e_us.is_none());
        assert!(p.events.is_empty());
        assert_eq!(p.pid, std::process::id());
    }

    #[test]
    fn stage_profile_json_round_trip() {
        let mut r = Recorder::new("sink", "sink", 2, true).unwrap();
        r.record("final", 1, 5 * US, 1_000, 3_000);
        r.record_hop("ru.final -> sink.final", 7 * US);
        r.record_e2e(900 * US, 4_000);
        r.count_received(1);
        r.set_frames(1);
        let mut p = r.finish(2_000_000);
        p.cpu_ns = Some(1_000_000);
        let line = p.to_json_line();
        assert!(!line.contains('\n'));
        let back = StageProfile::from_json_line(&format!("{line}\n")).unwrap();
        assert_eq!(back, p);
        assert_eq!(back.events, vec![ev("final", 1, 1_000, 2_000)]);
        assert_eq!(back.cpu_pct(), Some(50.0));
        assert!(matches!(
            StageProfile::from_json_line("{\"stage\":1}"),
            Err(ProfileError::Line(_))
        ));
    }

    #[test]
    fn events_are_bounded() {
        let mut r = Recorder::new("s", "k", 3, true).unwrap().with_max_events(3);
        for i in 0..5 {
            r.record("state", i, 0, i * 10, i * 10 + 5);
        }
        assert!(r.events.capacity() <= 4);
        let p = r.finish(1);
        assert_eq!(p.count, 5);
        assert_eq!(p.service_us.count, 5);
        assert_eq!(p.events.len(), 3);
        assert_eq!(p.events[2], ev("state", 2, 20, 5));
        assert_eq!(p.events_dropped, 2);

        // Growth past the initial capacity stops exactly at the limit.
        let max = INITIAL_EVENT_CAPACITY * 2 + 100;
        let mut r = Recorder::new("s", "k", 3, true)
            .unwrap()
            .with_max_events(max);
        assert_eq!(r.events.capacity(), INITIAL_EVENT_CAPACITY);
        for i in 0..(max as u64 + 50) {
            r.record("state", i, 0, 0, 1);
        }
        assert_eq!(r.events.len(), max);
        assert_eq!(r.events.capacity(), max);
        assert_eq!(r.events_dropped, 50);

        // Without trace nothing is kept or counted as dropped.
        let mut r = Recorder::new("s", "k", 3, false).unwrap();
        r.record("state", 0, 0, 0, 1);
        assert_eq!(r.events.capacity(), 0);
        assert_eq!(r.finish(1).events_dropped, 0);
    }

    #[test]
    fn proc_stat_parsing() {
        // pid (comm) state ppid pgrp session tty tpgid flags minflt cminflt majflt cmajflt
        // utime stime …: utime 250 + stime 50 ticks = 3 s at 100 Hz.
        let line = "1234 (a b) c)) S 1 2 3 4 5 6 7 8 9 10 250 50 0 0 20 0 1 0 99 0 0\n";
        assert_eq!(parse_proc_stat_cpu_ns(line), Some(3_000_000_000));
        assert_eq!(parse_proc_stat_cpu_ns("garbage"), None);
        assert_eq!(parse_proc_stat_cpu_ns("1 (x) S 1 2"), None);
        if cfg!(target_os = "linux") {
            assert!(process_cpu_ns().is_some());
        }
    }

    fn run() -> RunProfile {
        let mut a = stage(
            "capture",
            100,
            0,
            vec![
                ev("frame", 1, 1_000_000, 2_000),
                ev("frame", 2, 2_000_000, 3_000),
            ],
        );
        a.wall_ns = 2_000_000_000;
        a.cpu_ns = Some(500_000_000);
        a.first_ns = 1_000_000;
        let mut b = stage("sink", 200, 30, vec![ev("final", 1, 1_500_500, 1_500)]);
        b.frames = 10;
        // Ten timed rows: the second at 51 ms, the last 80 ms later.
        b.e2e_second_ns = 51_000_000;
        b.e2e_last_ns = 131_000_000;
        b.e2e_steady_us = Some(Summary {
            count: 8,
            mean: 1000.0,
            p50: 1000.0,
            p90: 1100.0,
            p99: 1200.0,
            max: 1250.0,
        });
        b.e2e_us = Some(Summary {
            count: 10,
            mean: 1200.0,
            p50: 1100.0,
            p90: 1500.0,
            p99: 2000.0,
            max: 2100.0,
        });
        b.hops.push(HopSummary {
            link: "ru.final -> sink.final".to_owned(),
            latency_us: Summary {
                count: 10,
                mean: 9.0,
                p50: 8.0,
                p90: 12.0,
                p99: 15.0,
                max: 16.0,
            },
        });
        let mut c = stage("pose", 300, 15, Vec::new());
        c.health.insert("non-finite state".to_owned(), 2);
        RunProfile {
            stages: vec![a, b, c],
            frames: 10,
            wall_s: 4.0,
            transport: "ipc".to_owned(),
            graph: "pipeline.ron".to_owned(),
            restarts: vec![RestartRecord {
                stage: "pose".to_owned(),
                restart: 1,
                status: "signal: 9 (SIGKILL)".to_owned(),
                last_error: String::new(),
                frame: 7,
                at_s: 1.5,
            }],
        }
    }

    #[test]
    fn report_arithmetic() {
        let r = run();
        // received 0 + 30 + 15 = 45 over 10 frames; 10 frames in 4 s.
        assert_eq!(r.hops_per_frame(), 4.5);
        assert_eq!(r.fps(), 2.5);
        // 8 frame periods in 80 ms; the capture's first frame at 1 ms.
        assert!(close(r.steady_fps(), 100.0, 1e-9), "{}", r.steady_fps());
        assert!(close(r.startup_ms().unwrap(), 50.0, 1e-9));
        let j = r.report_json();
        assert!(close(j["steady_fps"].as_f64().unwrap(), 100.0, 1e-9));
        assert!(close(j["startup_ms"].as_f64().unwrap(), 50.0, 1e-9));
        assert!(r
            .format_table()
            .contains("steady 100.0 fps (frame 2's row to the last), start-up 50.0 ms"));
        assert_eq!(j["hops_per_frame"], 4.5);
        assert_eq!(j["fps"], 2.5);
        assert_eq!(j["frames"], 10);
        assert_eq!(j["end_to_end_us"]["p50"], 1100.0);
        assert_eq!(j["end_to_end_us"]["p99"], 2000.0);
        assert_eq!(j["end_to_end_steady_us"]["count"], 8);
        assert_eq!(j["end_to_end_steady_us"]["p99"], 1200.0);
        // 0.5 s of CPU over 2 s of wall time.
        assert_eq!(j["stages"][0]["cpu_pct"], 25.0);
        assert!(j["stages"][1]["cpu_pct"].is_null());
        assert_eq!(j["stages"][0]["count"], 2);
        assert_eq!(j["links"][0]["link"], "ru.final -> sink.final");
        assert_eq!(j["links"][0]["stage"], "sink");
        assert_eq!(j["links"][0]["p50_us"], 8.0);
        assert_eq!(j["links"][0]["p99_us"], 15.0);
        assert_eq!(j["restarts"][0]["stage"], "pose");
        assert_eq!(j["stages"][2]["health"]["non-finite state"], 2);
        assert_eq!(j["restarts"][0]["frame"], 7);
        assert!(r
            .format_table()
            .contains("restart 1 of `pose` at 1.50 s, frame 7, after signal: 9 (SIGKILL)\n"));

        let empty = RunProfile {
            stages: Vec::new(),
            frames: 0,
            wall_s: 0.0,
            transport: String::new(),
            graph: String::new(),
            restarts: Vec::new(),
        };
        assert_eq!(empty.hops_per_frame(), 0.0);
        assert_eq!(empty.fps(), 0.0);
        assert_eq!(empty.steady_fps(), 0.0);
        assert!(empty.report_json()["end_to_end_us"].is_null());
        assert!(empty.report_json()["end_to_end_steady_us"].is_null());
        assert!(empty.report_json()["startup_ms"].is_null());
        assert!(empty.format_table().contains(
            "frames 0, fps 0.00 (over the run's wall time), steady 0.0 fps (frame 2's row to \
             the last), start-up -, end-to-end -"
        ));
    }

    #[test]
    fn trace_structure() {
        let t = run().trace_json();
        assert_eq!(t["displayTimeUnit"], "ms");
        let evs = t["traceEvents"].as_array().unwrap();
        let names: Vec<(&str, u64)> = evs
            .iter()
            .filter(|e| e["ph"] == "M" && e["name"] == "process_name")
            .map(|e| {
                (
                    e["args"]["name"].as_str().unwrap(),
                    e["pid"].as_u64().unwrap(),
                )
            })
            .collect();
        assert_eq!(names, vec![("capture", 100), ("sink", 200), ("pose", 300)]);
        assert!(evs.iter().filter(|e| e["ph"] == "M").all(|e| e["tid"] == 1));
        let x: Vec<&Value> = evs.iter().filter(|e| e["ph"] == "X").collect();
        assert_eq!(x.len(), 3);
        // The earliest event starts at 1_000_000 ns: ts 0; the others 1 ms and 0.5005 ms
        // later.
        let row = |e: &Value| {
            (
                e["name"].as_str().unwrap().to_owned(),
                e["pid"].as_u64().unwrap(),
                e["ts"].as_f64().unwrap(),
                e["dur"].as_f64().unwrap(),
                e["args"]["seq"].as_u64().unwrap(),
            )
        };
        assert_eq!(row(x[0]), ("frame".to_owned(), 100, 0.0, 2.0, 1));
        assert_eq!(row(x[1]), ("frame".to_owned(), 100, 1000.0, 3.0, 2));
        assert_eq!(row(x[2]), ("final".to_owned(), 200, 500.5, 1.5, 1));
        assert!(x.iter().all(|e| e["tid"] == 1));
    }

    #[test]
    fn trace_shared_pid_uses_threads() {
        let mut r = run();
        for s in &mut r.stages {
            s.pid = 7;
        }
        let t = r.trace_json();
        let evs = t["traceEvents"].as_array().unwrap();
        let procs: Vec<&Value> = evs.iter().filter(|e| e["name"] == "process_name").collect();
        assert_eq!(procs.len(), 1);
        assert_eq!(procs[0]["args"]["name"], "capture, sink, pose");
        let threads: Vec<(&str, u64)> = evs
            .iter()
            .filter(|e| e["name"] == "thread_name")
            .map(|e| {
                (
                    e["args"]["name"].as_str().unwrap(),
                    e["tid"].as_u64().unwrap(),
                )
            })
            .collect();
        assert_eq!(threads, vec![("capture", 1), ("sink", 2), ("pose", 3)]);
        let sink_x = evs.iter().find(|e| e["name"] == "final").unwrap();
        assert_eq!(sink_x["tid"], 2);
    }

    #[test]
    fn table_and_files() {
        let r = run();
        let t = r.format_table();
        let lines: Vec<&str> = t.lines().collect();
        // Header, 3 stages, header + 1 link, totals, health, restart.
        assert_eq!(lines.len(), 1 + 3 + 2 + 1 + 1 + 1);
        assert!(
            t.contains("\nhealth of `pose`: 2 non-finite state\n"),
            "{t}"
        );
        assert!(lines[0].starts_with("stage"));
        assert!(lines[1].starts_with("capture  capture"));
        assert!(lines[1].trim_end().ends_with("25.0"));
        assert!(lines[2].trim_end().ends_with('-'));
        assert!(lines[4].starts_with("link"));
        assert!(lines[5].contains("ru.final -> sink.final"));
        assert_eq!(
            lines[6],
            "frames 10, fps 2.50 (over the run's wall time), steady 100.0 fps (frame 2's row \
             to the last), start-up 50.0 ms, end-to-end p50 1100.0 µs p99 2000.0 µs, \
             hops/frame 4.50"
        );

        let dir = std::env::temp_dir().join(format!("profile-test-{}", std::process::id()));
        let out = dir.join("nested");
        r.write(&out).unwrap();
        let rep: Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap())
                .unwrap();
        assert_eq!(rep, r.report_json());
        let tr: Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("trace.json")).unwrap())
                .unwrap();
        assert_eq!(tr, r.trace_json());

        // A file where the directory should be: the error names it.
        let blocker = dir.join("blocker");
        std::fs::write(&blocker, b"x").unwrap();
        let err = r.write(&blocker).unwrap_err();
        assert!(matches!(&err, ProfileError::Io { path, .. } if *path == blocker));
        assert!(err.to_string().contains("blocker"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Nanoseconds per `record` call over `n` messages with a realistic spread of values
    /// (service 1 ns ..= 65 µs, wait up to 16 µs), best of `reps`.
    fn time_record(r: &mut Recorder, n: u64, reps: usize) -> f64 {
        let mut best = f64::MAX;
        for rep in 0..reps as u64 {
            let t = std::time::Instant::now();
            for i in rep * n..(rep + 1) * n {
                let start = i * 100_000;
                let dur = (i.wrapping_mul(2_654_435_761) >> 16) & 0xffff;
                r.record("state", i, (i * 7) & 0x3fff, start, start + dur);
            }
            best = best.min(t.elapsed().as_nanos() as f64 / n as f64);
        }
        std::hint::black_box(&r);
        best
    }

    /// `cargo test --release -- --ignored --nocapture bench_record`
    #[test]
    #[ignore]
    fn bench_record() {
        const N: u64 = 5_000_000;
        // Steady state: histograms warm, no trace / trace past its limit (dropped).
        for trace in [false, true] {
            let mut r = Recorder::new("s", "k", 3, trace).unwrap();
            time_record(&mut r, DEFAULT_MAX_EVENTS as u64, 1);
            let ns = time_record(&mut r, N, 5);
            println!("record, trace {trace}, warm: {ns:.2} ns/call");
        }
        // Trace keeping every event, from a fresh recorder: push, growth and page faults.
        let mut best = f64::MAX;
        for _ in 0..10 {
            let mut r = Recorder::new("s", "k", 3, true).unwrap();
            best = best.min(time_record(&mut r, DEFAULT_MAX_EVENTS as u64, 1));
            assert_eq!(r.events.len(), DEFAULT_MAX_EVENTS);
        }
        println!("record, trace true, {DEFAULT_MAX_EVENTS} kept from fresh: {best:.2} ns/call");
        let mut best = f64::MAX;
        for _ in 0..10 {
            let mut r = Recorder::new("s", "k", 3, false).unwrap();
            best = best.min(time_record(&mut r, DEFAULT_MAX_EVENTS as u64, 1));
        }
        println!("record, trace false, {DEFAULT_MAX_EVENTS} from fresh: {best:.2} ns/call");
        let mut r = Recorder::new("s", "k", 3, false).unwrap();
        for link in [
            "capture.frame -> pose-cca.frame",
            "patch-warp.patch -> pose-cca.patch",
        ] {
            r.record_hop(link, 1);
        }
        let t = std::time::Instant::now();
        for i in 0..N {
            r.record_hop("reference-update.state -> pose-cca.state", i & 0xffff);
        }
        println!(
            "record_hop (3rd of 3 links): {:.2} ns/call",
            t.elapsed().as_nanos() as f64 / N as f64
        );
    }
}
