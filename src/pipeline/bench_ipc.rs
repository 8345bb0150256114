//! Baseline benchmark of the transport: event-driven ping-pong between two processes,
//! raw iceoryx2 against the [`crate::pipeline::ipc`] wrappers.
//!
//! The `ipc-bench` binary calls [`run_bench`] and re-executes itself as the peer
//! ([`PEER_ARG`], handled by [`run_peer`]). Each side fills its next sample *before* the
//! clock starts (as a decoder writes into the loan), so a round trip measures only the
//! transport: send, notify, wake-up, receive, and the same back. Per-hop = RTT / 2. With
//! zero copy the per-hop cost does not grow with the message size.

use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::{ipc, AllocationStrategy, ServiceName, ZeroCopySend};

use crate::pipeline::ipc::{
    service_name, FrameMeta, FrameSampleMut, IpcError, IpcNode, PixelFormat, RunId, ServiceConfig,
    Waiter, Wake,
};

/// First argument that makes the benchmark binary run as the peer.
pub const PEER_ARG: &str = "--peer";

/// How long either side waits for the other before giving up.
const PEER_TIMEOUT: Duration = Duration::from_secs(10);

/// A 256-byte state message (the size of the pipeline's state messages).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("facetrack::pipeline::bench_ipc::State256")]
pub struct State256 {
    /// Round-trip number.
    pub seq: u64,
    /// Filler up to 256 bytes.
    pub data: [u8; 248],
}

/// One message size of the benchmark.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BenchCase {
    /// A frame of `width x height` pixels.
    Frame {
        /// Width.
        width: u32,
        /// Height.
        height: u32,
        /// Pixel format.
        format: PixelFormat,
    },
    /// A 256-byte fixed-size message ([`State256`]).
    State,
}

impl BenchCase {
    /// The three sizes of the baseline: 320x240 gray, 1280x720 BGR, a 256-byte state.
    pub fn baseline() -> [BenchCase; 3] {
        [
            BenchCase::Frame {
                width: 320,
                height: 240,
                format: PixelFormat::Gray8,
            },
            BenchCase::Frame {
                width: 1280,
                height: 720,
                format: PixelFormat::Bgr8,
            },
            BenchCase::State,
        ]
    }

    /// Payload bytes.
    pub fn bytes(self) -> usize {
        match self {
            BenchCase::Frame {
                width,
                height,
                format,
            } => FrameMeta::packed(width, height, format).len(),
            BenchCase::State => std::mem::size_of::<State256>(),
        }
    }

    /// A short label.
    pub fn label(self) -> String {
        match self {
            BenchCase::Frame {
                width,
                height,
                format,
            } => {
                format!(
                    "{width}x{height} {format:?} ({:.1} KB)",
                    self.bytes() as f64 / 1000.0
                )
            }
            BenchCase::State => "state (256 B)".to_string(),
        }
    }

    fn to_arg(self) -> String {
        match self {
            BenchCase::Frame {
                width,
                height,
                format,
            } => {
                format!("{width}x{height}x{}", format.code())
            }
            BenchCase::State => "state".to_string(),
        }
    }

    fn from_arg(s: &str) -> Option<Self> {
        if s == "state" {
            return Some(BenchCase::State);
        }
        let mut it = s.split('x');
        let width = it.next()?.parse().ok()?;
        let height = it.next()?.parse().ok()?;
        let format = PixelFormat::from_code(it.next()?.parse().ok()?)?;
        Some(BenchCase::Frame {
            width,
            height,
            format,
        })
    }
}

/// Which side of the transport is measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// iceoryx2 directly: slice pub/sub + event, `Listener::timed_wait`.
    Raw,
    /// [`crate::pipeline::ipc`]: `FramePublisher`/`FrameSubscriber` (or typed
    /// `Publisher`/`Subscriber`) + `Waiter`.
    Wrapped,
}

/// Round-trip statistics of one case and mode, in microseconds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RttStats {
    /// Median round trip.
    pub p50_us: f64,
    /// 99th percentile round trip.
    pub p99_us: f64,
    /// Round trips measured.
    pub count: u64,
}

impl RttStats {
    fn from_hist(h: &Histogram<u64>) -> Self {
        RttStats {
            p50_us: h.value_at_quantile(0.5) as f64 / 1000.0,
            p99_us: h.value_at_quantile(0.99) as f64 / 1000.0,
            count: h.len(),
        }
    }
}

/// One row of the result table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BenchRow {
    /// The message size.
    pub case: BenchCase,
    /// Raw iceoryx2.
    pub raw: RttStats,
    /// Through the wrappers.
    pub wrapped: RttStats,
    /// Median time of one plain memcpy of the payload, for reference: what each hop
    /// would add if the transport copied.
    pub memcpy_us: f64,
}

fn bench_err(reason: impl Into<String>) -> IpcError {
    IpcError::Wait {
        reason: reason.into(),
    }
}

fn ping_pong_names(run: RunId, mode: Mode) -> Result<(String, String), IpcError> {
    let stage = match mode {
        Mode::Raw => "bench-raw",
        Mode::Wrapped => "bench",
    };
    Ok((
        service_name(run, stage, "ping")?,
        service_name(run, stage, "pong")?,
    ))
}

fn bench_config() -> ServiceConfig {
    ServiceConfig {
        max_publishers: 1,
        max_subscribers: 1,
        max_loans: 2,
        buffer_size: 2,
        history: 0,
        max_nodes: 2,
    }
}

/// Runs every case of [`BenchCase::baseline`] in both modes with `iterations` round trips
/// each (after a warm-up), spawning `exe` (this binary) as the peer.
pub fn run_bench(exe: &Path, iterations: usize) -> Result<Vec<BenchRow>, IpcError> {
    run_bench_cases(exe, iterations, &BenchCase::baseline(), GAP)
}

/// [`run_bench`] for `cases`, the ping side sleeping `gap` before each round trip (the
/// wake-up cost grows with the time a process has slept: compare at the idle time of a
/// pipeline stage).
pub fn run_bench_cases(
    exe: &Path,
    iterations: usize,
    cases: &[BenchCase],
    gap: Duration,
) -> Result<Vec<BenchRow>, IpcError> {
    let mut rows = Vec::new();
    for &case in cases {
        let raw = run_side(exe, case, Mode::Raw, iterations, gap)?;
        let wrapped = run_side(exe, case, Mode::Wrapped, iterations, gap)?;
        rows.push(BenchRow {
            case,
            raw,
            wrapped,
            memcpy_us: memcpy_cost(case.bytes()).as_secs_f64() * 1e6,
        });
    }
    Ok(rows)
}

const WARMUP: usize = 100;

/// Pause of the ping side between writing its next payload and starting the clock, so
/// that the peer has finished writing its own and sleeps in its wait: every round trip
/// then measures the full event-driven wake-up on both sides, and the two producers'
/// memcpys never overlap the timed region (on 2 shared cores they otherwise do).
const GAP: Duration = Duration::from_micros(1000);

fn run_side(
    exe: &Path,
    case: BenchCase,
    mode: Mode,
    iterations: usize,
    gap: Duration,
) -> Result<RttStats, IpcError> {
    let run = RunId::generate();
    let node = IpcNode::new(run, "bench-ping", 4)?;
    let total = WARMUP + iterations;
    let mode_arg = match mode {
        Mode::Raw => "raw",
        Mode::Wrapped => "wrapped",
    };
    // The ping side's ports exist before the peer starts; the peer reports READY once its
    // own ports exist, so no message is lost.
    let ports = Ports::new(&node, run, case, mode, true)?;
    let mut child = Command::new(exe)
        .args([
            PEER_ARG,
            mode_arg,
            &run.to_string(),
            &case.to_arg(),
            &total.to_string(),
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .map_err(|e| bench_err(format!("cannot spawn the peer {}: {e}", exe.display())))?;
    let stdout = child
        .stdout
        .take()
        .ok_or_else(|| bench_err("no peer stdout"))?;
    let ready = BufReader::new(stdout)
        .lines()
        .any(|l| l.map(|l| l.trim() == "READY").unwrap_or(false));
    if !ready {
        let _ = child.kill();
        return Err(bench_err("the peer exited before it was ready"));
    }
    let mut hist = Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3)
        .map_err(|e| bench_err(format!("histogram: {e}")))?;
    let result = ports.exchange(case, total, Some(&mut hist), gap);
    if result.is_err() {
        let _ = child.kill();
    }
    let status = child.wait().map_err(|e| bench_err(format!("peer: {e}")))?;
    result?;
    if !status.success() {
        return Err(bench_err(format!("the peer failed: {status}")));
    }
    Ok(RttStats::from_hist(&hist))
}

type RawSample = iceoryx2::sample_mut::SampleMut<ipc::Service, [u8], ()>;
type RawSlicePub = iceoryx2::port::publisher::Publisher<ipc::Service, [u8], ()>;
type RawSliceSub = iceoryx2::port::subscriber::Subscriber<ipc::Service, [u8], ()>;
type RawStatePub = iceoryx2::port::publisher::Publisher<ipc::Service, State256, ()>;
type RawStateSub = iceoryx2::port::subscriber::Subscriber<ipc::Service, State256, ()>;

/// Raw iceoryx2 ports of one direction pair.
struct RawPorts {
    slice: Option<(RawSlicePub, RawSliceSub)>,
    state: Option<(RawStatePub, RawStateSub)>,
    notifier: Notifier<ipc::Service>,
    listener: Listener<ipc::Service>,
}

fn svc(name: &str) -> Result<ServiceName, IpcError> {
    ServiceName::new(name).map_err(|e| bench_err(format!("service name {name}: {e:?}")))
}

fn raw_err(what: &str, e: impl std::fmt::Debug) -> IpcError {
    bench_err(format!("raw iceoryx2 {what}: {e:?}"))
}

impl RawPorts {
    fn new(node: &IpcNode, out: &str, inp: &str, case: BenchCase) -> Result<Self, IpcError> {
        let n = node.raw();
        let (slice, state) = match case {
            BenchCase::Frame { .. } => {
                let make = |name: &str| {
                    n.service_builder(&svc(name)?)
                        .publish_subscribe::<[u8]>()
                        .max_publishers(1)
                        .max_subscribers(1)
                        .open_or_create()
                        .map_err(|e| raw_err("service", e))
                };
                let p = make(out)?
                    .publisher_builder()
                    .initial_max_slice_len(case.bytes())
                    .allocation_strategy(AllocationStrategy::PowerOfTwo)
                    .create()
                    .map_err(|e| raw_err("publisher", e))?;
                let s = make(inp)?
                    .subscriber_builder()
                    .create()
                    .map_err(|e| raw_err("subscriber", e))?;
                (Some((p, s)), None)
            }
            BenchCase::State => {
                let make = |name: &str| {
                    n.service_builder(&svc(name)?)
                        .publish_subscribe::<State256>()
                        .max_publishers(1)
                        .max_subscribers(1)
                        .open_or_create()
                        .map_err(|e| raw_err("service", e))
                };
                let p = make(out)?
                    .publisher_builder()
                    .create()
                    .map_err(|e| raw_err("publisher", e))?;
                let s = make(inp)?
                    .subscriber_builder()
                    .create()
                    .map_err(|e| raw_err("subscriber", e))?;
                (None, Some((p, s)))
            }
        };
        let event = |name: &str| {
            n.service_builder(&svc(name)?)
                .event()
                .open_or_create()
                .map_err(|e| raw_err("event", e))
        };
        let notifier = event(out)?
            .notifier_builder()
            .create()
            .map_err(|e| raw_err("notifier", e))?;
        let listener = event(inp)?
            .listener_builder()
            .create()
            .map_err(|e| raw_err("listener", e))?;
        Ok(RawPorts {
            slice,
            state,
            notifier,
            listener,
        })
    }

    /// Loans and writes the next frame ahead of time (the decoder's work, untimed).
    fn prefill(&self, payload: &[u8]) -> Result<Option<RawSample>, IpcError> {
        match &self.slice {
            Some((p, _)) => Ok(Some(
                p.loan_slice_uninit(payload.len())
                    .map_err(|e| raw_err("loan", e))?
                    .write_from_slice(payload),
            )),
            None => Ok(None),
        }
    }

    /// Sends the prefilled frame (or a state message), then notifies.
    fn send(&self, seq: u64, sample: Option<RawSample>) -> Result<(), IpcError> {
        if let Some(sample) = sample {
            sample.send().map_err(|e| raw_err("send", e))?;
        }
        if let Some((p, _)) = &self.state {
            let mut data = [0u8; 248];
            data[0] = seq as u8;
            p.send_copy(State256 { seq, data })
                .map_err(|e| raw_err("send", e))?;
        }
        self.notifier.notify().map_err(|e| raw_err("notify", e))?;
        Ok(())
    }

    /// Waits for one message; returns its first byte / sequence low byte.
    fn receive(&self) -> Result<(), IpcError> {
        let deadline = Instant::now() + PEER_TIMEOUT;
        loop {
            if let Some((_, s)) = &self.slice {
                if s.receive().map_err(|e| raw_err("receive", e))?.is_some() {
                    return Ok(());
                }
            }
            if let Some((_, s)) = &self.state {
                if s.receive().map_err(|e| raw_err("receive", e))?.is_some() {
                    return Ok(());
                }
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(bench_err("raw peer timed out"));
            }
            self.listener
                .timed_wait(|_| {}, left)
                .map_err(|e| raw_err("wait", e))?;
        }
    }
}

/// Wrapped ports of one direction pair.
struct WrappedPorts {
    frames: Option<(
        crate::pipeline::ipc::FramePublisher,
        crate::pipeline::ipc::FrameSubscriber,
    )>,
    state: Option<(
        crate::pipeline::ipc::Publisher<State256>,
        crate::pipeline::ipc::Subscriber<State256>,
    )>,
    waiter: Waiter,
}

impl WrappedPorts {
    fn new(
        node: &IpcNode,
        _out_stage: &str,
        in_stage: &str,
        case: BenchCase,
    ) -> Result<Self, IpcError> {
        let cfg = bench_config();
        let (frames, state) = match case {
            BenchCase::Frame { .. } => (
                Some((
                    node.frame_publisher("frames", &cfg, case.bytes())?,
                    node.frame_subscriber(in_stage, "frames", &cfg)?,
                )),
                None,
            ),
            BenchCase::State => (
                None,
                Some((
                    node.publisher::<State256>("state", &cfg)?,
                    node.subscriber::<State256>(in_stage, "state", &cfg)?,
                )),
            ),
        };
        Ok(WrappedPorts {
            frames,
            state,
            waiter: Waiter::new()?,
        })
    }
}

/// Loans and writes the next frame ahead of time through the wrappers (untimed).
fn wrapped_prefill<'p>(
    ports: &'p WrappedPorts,
    payload: &[u8],
) -> Result<Option<FrameSampleMut<'p>>, IpcError> {
    match &ports.frames {
        Some((p, _)) => Ok(Some(p.loan(payload.len())?.write_from_slice(payload)?)),
        None => Ok(None),
    }
}

/// Sends the prefilled frame (or a state message) through the wrappers.
fn wrapped_send(
    ports: &WrappedPorts,
    case: BenchCase,
    seq: u64,
    sample: Option<FrameSampleMut<'_>>,
) -> Result<(), IpcError> {
    if let (
        Some(sample),
        BenchCase::Frame {
            width,
            height,
            format,
        },
    ) = (sample, case)
    {
        sample.send(FrameMeta::packed(width, height, format))?;
    }
    if let Some((p, _)) = &ports.state {
        let mut data = [0u8; 248];
        data[0] = seq as u8;
        p.send(State256 { seq, data })?;
    }
    Ok(())
}

/// Waits through the [`Waiter`] (its input watched by the caller) until one message
/// arrived.
fn wrapped_receive(ports: &WrappedPorts) -> Result<(), IpcError> {
    let deadline = Instant::now() + PEER_TIMEOUT;
    loop {
        if let Some((_, s)) = &ports.frames {
            if s.receive()?.is_some() {
                return Ok(());
            }
        }
        if let Some((_, s)) = &ports.state {
            if s.receive()?.is_some() {
                return Ok(());
            }
        }
        match ports.waiter.wait_until(Some(deadline))? {
            Wake::Ready(_) | Wake::Recovery => {}
            Wake::Deadline => return Err(bench_err("wrapped peer timed out")),
            Wake::Shutdown(r) => return Err(bench_err(format!("shutdown: {r:?}"))),
        }
    }
}

enum Ports {
    Raw(Box<RawPorts>),
    Wrapped(Box<WrappedPorts>),
}

impl Ports {
    fn new(
        node: &IpcNode,
        run: RunId,
        case: BenchCase,
        mode: Mode,
        ping_side: bool,
    ) -> Result<Self, IpcError> {
        let (ping, pong) = ping_pong_names(run, mode)?;
        let (out, inp) = if ping_side {
            (&ping, &pong)
        } else {
            (&pong, &ping)
        };
        let (out_stage, in_stage) = if ping_side {
            ("bench-ping", "bench-pong")
        } else {
            ("bench-pong", "bench-ping")
        };
        Ok(match mode {
            Mode::Raw => Ports::Raw(Box::new(RawPorts::new(node, out, inp, case)?)),
            Mode::Wrapped => Ports::Wrapped(Box::new(WrappedPorts::new(
                node, out_stage, in_stage, case,
            )?)),
        })
    }

    /// `count` exchanges. The ping side (`timed`) sends first and records each round trip
    /// (send + peer wake/receive/send + own wake/receive) into `hist` after the warm-up;
    /// the peer receives first. Each side writes its next payload before the clock starts.
    fn exchange(
        &self,
        case: BenchCase,
        count: usize,
        mut hist: Option<&mut Histogram<u64>>,
        gap: Duration,
    ) -> Result<(), IpcError> {
        let payload = vec![0x5au8; case.bytes()];
        let ping = hist.is_some();
        match self {
            Ports::Raw(p) => {
                let mut next = p.prefill(&payload)?;
                for seq in 0..count as u64 {
                    if ping {
                        std::thread::sleep(gap);
                    } else {
                        p.receive()?;
                    }
                    let t0 = Instant::now();
                    p.send(seq, next.take())?;
                    if ping {
                        p.receive()?;
                        record(&mut hist, seq, t0.elapsed());
                    }
                    next = p.prefill(&payload)?;
                }
            }
            Ports::Wrapped(p) => {
                // Attached once for the whole exchange, as a stage does.
                let _watch = match (&p.frames, &p.state) {
                    (Some((_, s)), _) => p.waiter.watch(s)?,
                    (None, Some((_, s))) => p.waiter.watch(s)?,
                    (None, None) => return Err(bench_err("no input")),
                };
                let mut next = wrapped_prefill(p, &payload)?;
                for seq in 0..count as u64 {
                    if ping {
                        std::thread::sleep(gap);
                    } else {
                        wrapped_receive(p)?;
                    }
                    let t0 = Instant::now();
                    wrapped_send(p, case, seq, next.take())?;
                    if ping {
                        wrapped_receive(p)?;
                        record(&mut hist, seq, t0.elapsed());
                    }
                    next = wrapped_prefill(p, &payload)?;
                }
            }
        }
        Ok(())
    }
}

fn record(hist: &mut Option<&mut Histogram<u64>>, seq: u64, rtt: Duration) {
    if let Some(h) = hist {
        if seq >= WARMUP as u64 {
            h.saturating_record(rtt.as_nanos() as u64);
        }
    }
}

/// The peer: `--peer <raw|wrapped> <run_id> <case> <round trips>`. Answers every ping
/// with a message of the same size, then exits.
pub fn run_peer(args: &[String]) -> Result<(), IpcError> {
    let usage = || bench_err("usage: ipc-bench --peer <raw|wrapped> <run_id> <case> <count>");
    let mode = match args.first().map(String::as_str) {
        Some("raw") => Mode::Raw,
        Some("wrapped") => Mode::Wrapped,
        _ => return Err(usage()),
    };
    let run: RunId = args.get(1).ok_or_else(usage)?.parse()?;
    let case = args
        .get(2)
        .and_then(|s| BenchCase::from_arg(s))
        .ok_or_else(usage)?;
    let count: usize = args.get(3).and_then(|s| s.parse().ok()).ok_or_else(usage)?;
    let node = IpcNode::new(run, "bench-pong", 4)?;
    let ports = Ports::new(&node, run, case, mode, false)?;
    println!("READY");
    let _ = std::io::stdout().flush();
    ports.exchange(case, count, None, GAP)
}

/// CPU time (user + system) of this process so far, from `/proc/self/stat`.
pub fn process_cpu() -> Duration {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return Duration::ZERO;
    };
    let Some(close) = stat.rfind(')') else {
        return Duration::ZERO;
    };
    let f: Vec<&str> = stat[close + 1..].split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<u64>().ok()).unwrap_or(0);
    // fields 14 and 15 of stat; USER_HZ is 100 on Linux
    Duration::from_millis((ticks(11) + ticks(12)) * 10)
}

/// Waits `duration` on an idle [`Waiter`] (one frame input and the shutdown event) and
/// returns the CPU time the whole process used meanwhile.
pub fn measure_idle_cpu(duration: Duration) -> Result<Duration, IpcError> {
    let run = RunId::generate();
    let node = IpcNode::new(run, "idle", 2)?;
    let sub = node.frame_subscriber("nobody", "frames", &ServiceConfig::default())?;
    let waiter = Waiter::new()?;
    let _w = waiter.watch(&sub)?;
    let _s = waiter.watch_shutdown(&node)?;
    let _ = waiter.wait(Some(Duration::ZERO))?;
    let cpu0 = process_cpu();
    let deadline = Instant::now() + duration;
    while waiter.wait_until(Some(deadline))? != Wake::Deadline {
        while sub.receive()?.is_some() {}
    }
    Ok(process_cpu().saturating_sub(cpu0))
}

/// Median of 21 memcpys of `len` bytes between two fresh buffers.
pub fn memcpy_cost(len: usize) -> Duration {
    let src = vec![0x5au8; len];
    let mut dst = vec![0u8; len];
    let mut times: Vec<Duration> = (0..21)
        .map(|_| {
            let t = Instant::now();
            dst.copy_from_slice(std::hint::black_box(&src));
            std::hint::black_box(&mut dst);
            t.elapsed()
        })
        .collect();
    times.sort();
    times[times.len() / 2]
}

/// Renders the result table.
pub fn format_table(rows: &[BenchRow]) -> String {
    let mut out = String::new();
    out.push_str(&format!(
        "{:<28} | {:>9} {:>9} {:>8} | {:>9} {:>9} {:>8} | {:>9} | {:>7}\n",
        "message",
        "raw p50",
        "raw p99",
        "raw hop",
        "wrap p50",
        "wrap p99",
        "wrap hop",
        "wrap/raw",
        "memcpy"
    ));
    out.push_str(&format!("{}\n", "-".repeat(122)));
    for r in rows {
        out.push_str(&format!(
            "{:<28} | {:>9.1} {:>9.1} {:>8.1} | {:>9.1} {:>9.1} {:>8.1} | {:>8.2}x | {:>7.1}\n",
            r.case.label(),
            r.raw.p50_us,
            r.raw.p99_us,
            r.raw.p50_us / 2.0,
            r.wrapped.p50_us,
            r.wrapped.p99_us,
            r.wrapped.p50_us / 2.0,
            r.wrapped.p50_us / r.raw.p50_us.max(1e-9),
            r.memcpy_us,
        ));
    }
    out.push_str("(round trips in µs, p50/p99; hop = p50 RTT / 2; payloads written before the clock starts,\n then 1 ms idle so that the peer sleeps: each hop includes a full event wake-up;\n memcpy = one plain copy of the payload, what a copying transport would add per hop)\n");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cases_round_trip_through_arguments() {
        for case in BenchCase::baseline() {
            assert_eq!(BenchCase::from_arg(&case.to_arg()), Some(case));
        }
        assert_eq!(BenchCase::baseline()[0].bytes(), 76_800);
        assert_eq!(BenchCase::baseline()[1].bytes(), 2_764_800);
        assert_eq!(BenchCase::State.bytes(), 256);
        assert!(BenchCase::from_arg("1x2x99").is_none());
    }
}
