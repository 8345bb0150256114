//! `facetrack bench-pipeline`: the transport and the three ways to run the graph, from one
//! run on this machine.
//!
//! 1. **Baseline**: raw iceoryx2 event-driven ping-pong (and the same through our
//!    wrappers) between two processes, for a 256-byte state and two frame sizes
//!    ([`crate::pipeline::bench_ipc`], through the `ipc-bench` program built beside
//!    `facetrack`). Per-hop = round trip / 2.
//! 2. **Graphs** on one synthetic 720x576 sequence (rendered losslessly, then stored as
//!    Motion JPEG, which each run decodes in a fraction of FFV1's time), decoded before
//!    the run (capture `preload`, so decode is excluded; the sink's overlay off): the
//!    seven-process `pipelines/paper.ron`, the fused `pipelines/fused.ron` between
//!    processes, and both in process. For each: end-to-end latency (capture → sink,
//!    p50/p99), throughput at steady state (frames per second from frame 2's row to the
//!    last, [`RunProfile::steady_fps`], as the library row times its loop over frames
//!    1..), the start-up before it (the capture's first frame to frame 2's row: mostly frame 0's
//!    training, in its own column), hops per frame. Every graph and the library (6) run
//!    once per round, [`ROUNDS`] rounds: each row is the median of its runs, and each
//!    ratio one of medians, so that the machine's drift between runs falls on all alike.
//! 3. **Our per-hop overhead** as a ratio to the baseline: the median over the graph's
//!    `State` links of their hop latency p50 (sender's stamp → receiver has it), against
//!    the raw 256-byte per-hop p50.
//! 4. **Profiling overhead**: the seven-process graph with per-message trace events
//!    (`--profile`) against without (histograms only), as a ratio of the median
//!    throughputs of [`ROUNDS`] alternating runs each. The table shows the median traced run.
//! 5. **Idle CPU**: every stage but the capture, ready and waiting for frame 0 for one
//!    second (percent of one core).
//! 6. **The library**: the tracker alone ([`Session`], what `facetrack track` runs) in a
//!    loop over the same frames, decoded into memory first; every graph's throughput is
//!    printed as a ratio to it (`"transport": "library"` in the JSON `graphs`).
//! 7. **Waiting**: the seven-process graph once more with `waiting: (spin_us: 0)` (park
//!    at once on the WaitSet), against the graph's own bounded spin-then-park.
//! 8. **The drift correction's cost**: the default `pipeline.ron` (the seven and its
//!    `landmarks` stage) with trace events, [`ROUNDS`] runs, each after a seven-process round;
//!    its time per frame as a ratio to the seven-process graph's (medians), and the
//!    landmarks stage's time per message.

use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::Serialize;

use super::initialise::{initialise, InitSource};
use super::session::{Session, SessionOptions};
use super::{synth_scenario, AppError, SynthArgs};
use crate::model::FaceModel;
use crate::pipeline::bench_ipc::{run_bench, run_bench_cases, BenchCase, BenchRow};
use crate::pipeline::launcher::{launch, LaunchOptions, LaunchReport};
use crate::pipeline::profile::{Recorder, RunProfile};
use crate::pipeline::{run_in_process, RunOptions};
use crate::track::{Tracker, TrackerConfig};
use crate::video::VideoReader;

/// Options of [`run`].
#[derive(Debug, Clone)]
pub struct BenchPipelineArgs {
    /// Frames of the synthetic sequence.
    pub frames: usize,
    /// Round trips per baseline case.
    pub iterations: usize,
    /// Working folder (sequence, outputs, profiles).
    pub work: PathBuf,
    /// The repository root (where `pipeline.ron` and `pipelines/` are).
    pub root: PathBuf,
}

/// One graph's numbers (`Default`: nothing measured; each row fills what its kind has).
#[derive(Debug, Clone, Default, Serialize)]
pub struct GraphRow {
    /// Graph file.
    pub graph: String,
    /// `ipc` or `in-process`.
    pub transport: String,
    /// Stage processes (1 in process).
    pub processes: usize,
    /// Frames through the graph.
    pub frames: u64,
    /// Messages received per frame, over all stages.
    pub hops_per_frame: f64,
    /// End-to-end latency (capture → sink) p50, µs, over the frames captured after the
    /// first row ([`RunProfile::e2e_steady`]); the library: one step.
    pub e2e_p50_us: f64,
    /// End-to-end latency p99, µs, the same frames.
    pub e2e_p99_us: f64,
    /// Frames per second at steady state: the sink's rows from frame 2's to the last
    /// ([`RunProfile::steady_fps`]); the library: its loop over frames 1.., timed alone.
    pub fps: f64,
    /// The start-up, ms: the capture's first frame to frame 2's row
    /// ([`RunProfile::startup_ms`]; in one process the training before the threads start
    /// is left out); the library: the initialisation and the training on frame 0.
    pub startup_ms: Option<f64>,
    /// Median over the State links of their hop latency p50, µs (between processes).
    pub state_hop_p50_us: Option<f64>,
    /// Throughput as a ratio to the library row's (`None` for the library row).
    pub vs_library: Option<f64>,
    /// With a `landmarks` stage: its time per message, p50 µs (a check, or frames taken).
    pub landmarks_p50_us: Option<f64>,
    /// With a `landmarks` stage: its time per message, max µs (a check).
    pub landmarks_max_us: Option<f64>,
    /// With a `landmarks` stage: the graph's time per frame (1 / fps, the median of its
    /// [`ROUNDS`] runs) as a ratio to the paper graph's between processes with trace events
    /// (the median of its [`ROUNDS`] runs, alternated with these in the same bench): what the
    /// drift correction costs the tracking chain.
    pub per_frame_vs_paper: Option<f64>,
    /// Profiler calls per frame (between processes).
    #[serde(skip)]
    pub profile_calls_per_frame: f64,
}

/// The cost of one [`Recorder::record`] with trace events on, ns (median of 5 rounds of
/// 200 000 calls).
fn record_cost_ns() -> f64 {
    let mut rounds = Vec::new();
    for _ in 0..5 {
        let Ok(mut r) = Recorder::new("bench", "bench", 3, true) else {
            return 0.0;
        };
        let n = 200_000u64;
        let t = std::time::Instant::now();
        for i in 0..n {
            r.record(
                "state",
                i,
                i % 5000,
                1_000_000 + i,
                1_000_000 + i + (i % 9000),
            );
            r.record_hop("a.state -> b.state", 1000 + i % 7000);
        }
        rounds.push(t.elapsed().as_secs_f64() * 1e9 / (2 * n) as f64);
        std::hint::black_box(&r);
    }
    rounds.sort_by(f64::total_cmp);
    rounds[rounds.len() / 2]
}

/// The whole report.
#[derive(Debug, Clone, Serialize)]
pub struct BenchPipelineReport {
    /// Baseline rows: case, raw and wrapped round trip p50/p99 µs, memcpy µs.
    pub baseline: Vec<serde_json::Value>,
    /// Raw iceoryx2 per-hop p50 of the 256-byte state, µs.
    pub raw_state_hop_us: f64,
    /// The graphs.
    pub graphs: Vec<GraphRow>,
    /// Our per-hop overhead: seven-process State-link hop p50 / raw state per-hop p50.
    pub hop_ratio: Option<f64>,
    /// The raw state ping-pong again, each round trip after sleeping one frame period of
    /// the seven-process graph (as long as its stages sleep): per-hop p50 µs, and the
    /// wrapped one.
    pub raw_state_hop_at_frame_period_us: Option<(f64, f64)>,
    /// Seven-process State-link hop p50 / that raw per-hop p50.
    pub hop_ratio_at_frame_period: Option<f64>,
    /// Seven-process throughput with trace events / without (medians of [`ROUNDS`] runs each).
    pub profiling_throughput_ratio: Option<f64>,
    /// Cost of one profiler call (`Recorder::record`, trace events on), ns, measured here.
    pub record_ns: f64,
    /// Profiler calls per frame in the seven-process graph (messages handled, received
    /// and hop samples over all stages).
    pub record_calls_per_frame: f64,
    /// Their share of the seven-process frame period, percent.
    pub profiling_cost_pct: f64,
    /// The seven-process runs' throughputs, fps, in run order: without trace events.
    pub seven_fps_plain: Vec<f64>,
    /// ... and with them.
    pub seven_fps_traced: Vec<f64>,
    /// The default graph's runs (with its `landmarks` stage, trace events on), fps, in
    /// run order: each after a seven-process run of its round.
    pub landmarks_fps_traced: Vec<f64>,
    /// The library row's runs, fps, one per round.
    pub library_fps: Vec<f64>,
    /// The in-process graphs' runs, fps, one per round: (graph, runs).
    pub in_process_fps: Vec<(String, Vec<f64>)>,
    /// Idle CPU per stage (percent of one core), seven-process graph.
    pub idle_cpu_pct: Vec<(String, f64)>,
}

fn app_err(what: &str, e: impl std::fmt::Display) -> AppError {
    AppError::Other(format!("{what}: {e}"))
}

/// The sink's end-to-end latency over the frames captured after its first row (the
/// start-up's backlog left out: [`RunProfile::e2e_steady`]), else over every row.
fn steady_e2e(p: &RunProfile) -> crate::pipeline::profile::Summary {
    p.e2e_steady().or(p.e2e()).copied().unwrap_or_default()
}

fn state_hop_p50(p: &RunProfile) -> Option<f64> {
    let mut v: Vec<f64> = p
        .stages
        .iter()
        .flat_map(|s| s.hops.iter())
        .filter(|h| h.link.contains(".state -> "))
        .map(|h| h.latency_us.p50)
        .collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    Some(v[v.len() / 2])
}

fn landmarks_stage(r: &LaunchReport) -> Option<&crate::pipeline::profile::StageProfile> {
    r.profile.stages.iter().find(|s| s.kind == "landmarks")
}

fn ipc_row(graph: &str, r: &LaunchReport) -> GraphRow {
    let e2e = steady_e2e(&r.profile);
    GraphRow {
        graph: graph.to_string(),
        transport: "ipc".into(),
        processes: r.profile.stages.len(),
        frames: r.frames_out,
        hops_per_frame: r.profile.hops_per_frame(),
        e2e_p50_us: e2e.p50,
        e2e_p99_us: e2e.p99,
        fps: r.profile.steady_fps(),
        startup_ms: r.profile.startup_ms(),
        state_hop_p50_us: state_hop_p50(&r.profile),
        vs_library: None,
        landmarks_p50_us: landmarks_stage(r).map(|s| s.service_us.p50),
        landmarks_max_us: landmarks_stage(r).map(|s| s.service_us.max),
        per_frame_vs_paper: None,
        profile_calls_per_frame: r
            .profile
            .stages
            .iter()
            .map(|s| {
                (s.count + s.received + s.hops.iter().map(|h| h.latency_us.count).sum::<u64>())
                    as f64
            })
            .sum::<f64>()
            / r.frames_out.max(1) as f64,
    }
}

/// The library row: the frames of `video` decoded into memory, the tracker trained on
/// frame 0 from `init`, then [`Session::step`] on frames 1.. in a loop (what the graphs'
/// stages do between them). Throughput: frames after the first over the loop's time;
/// start-up: the initialisation and the training.
fn library_row(video: &Path, init: &Path) -> Result<GraphRow, AppError> {
    let model = FaceModel::load_default(None)?;
    let mut reader = VideoReader::open(video)?;
    let mut frames = Vec::new();
    while let Some(f) = reader.read_gray()? {
        frames.push(f);
    }
    let t_start = std::time::Instant::now();
    let first = frames
        .first()
        .ok_or_else(|| app_err(&video.display().to_string(), "the video has no frames"))?;
    let view0 = first.view().map_err(|e| app_err("frame 0", e))?;
    let started = initialise(
        &InitSource::File(init.to_path_buf()),
        &model,
        &view0,
        &video.display().to_string(),
    )?;
    let camera = started
        .init
        .camera
        .unwrap_or_else(|| crate::model::Camera::for_image(first.width, first.height));
    let config = TrackerConfig::default();
    let tracker = Tracker::train(
        &model,
        &view0,
        &started.init.state(),
        &started.init.shape_units,
        camera,
        config.clone(),
    )?;
    let mut session = Session::new(&model, camera, config, SessionOptions::default());
    session.start(&view0, Some(tracker))?;
    let startup_ms = t_start.elapsed().as_secs_f64() * 1e3;
    let mut latencies = Vec::with_capacity(frames.len());
    let t0 = std::time::Instant::now();
    for f in &frames[1..] {
        let t = std::time::Instant::now();
        let view = f.view().map_err(|e| app_err("frame", e))?;
        std::hint::black_box(session.step(&view, None)?);
        latencies.push(t.elapsed().as_secs_f64() * 1e6);
    }
    let elapsed = t0.elapsed().as_secs_f64();
    latencies.sort_by(f64::total_cmp);
    let pct = |q: f64| {
        latencies
            .get(((latencies.len() as f64 - 1.0) * q).round() as usize)
            .copied()
            .unwrap_or(0.0)
    };
    Ok(GraphRow {
        graph: "(library: Session::step)".into(),
        transport: "library".into(),
        processes: 1,
        frames: frames.len() as u64,
        hops_per_frame: 0.0,
        e2e_p50_us: pct(0.5),
        e2e_p99_us: pct(0.99),
        fps: latencies.len() as f64 / elapsed.max(1e-9),
        startup_ms: Some(startup_ms),
        ..GraphRow::default()
    })
}

/// One in-process run of the graph at `path` (named `graph`) on the sequence, writing
/// under `out`.
fn threads_row(
    path: &Path,
    graph: &str,
    video: &Path,
    init: &Path,
    out: &Path,
) -> Result<GraphRow, AppError> {
    let g = crate::graph::load_with_overrides(path, &sets_of(path, video, init, out)?)
        .map_err(|e| app_err(graph, e))?;
    let r = run_in_process(&g, RunOptions::default()).map_err(|e| app_err(graph, e))?;
    let hops: u64 = r.stages.iter().map(|s| s.messages).sum();
    let e2e = steady_e2e(&r.profile);
    Ok(GraphRow {
        graph: graph.to_string(),
        transport: "in-process".into(),
        processes: 1,
        frames: r.frames_out,
        hops_per_frame: hops as f64 / r.frames_out.max(1) as f64,
        e2e_p50_us: e2e.p50,
        e2e_p99_us: e2e.p99,
        fps: r.profile.steady_fps(),
        startup_ms: r.profile.startup_ms(),
        ..GraphRow::default()
    })
}

/// The video `from` written again to `to` as Motion JPEG, which every run then decodes
/// before it starts (`preload`). Lossy, but the rates do not depend on the pixels'
/// last bits, and FFV1 (lossless) decoded 23–32 ms per 720x576 frame on the project's
/// 2-core machine (MJPG 1.7 ms): 7–10 s of each of the bench's runs. Prints both
/// decode times.
fn as_mjpg(from: &Path, to: &Path) -> Result<PathBuf, AppError> {
    use crate::video::{Codec, VideoWriter};
    let mut reader = VideoReader::open(from)?;
    let info = reader.info().clone();
    let mut writer =
        VideoWriter::create(to, info.fps.max(1.0), info.width, info.height, Codec::Mjpg)?;
    let mut decode = Duration::ZERO;
    let mut n = 0u32;
    loop {
        let t = std::time::Instant::now();
        let Some(f) = reader.read_gray()? else { break };
        decode += t.elapsed();
        n += 1;
        writer.write(f.view().map_err(|e| app_err("a frame", e))?)?;
    }
    writer.finish()?;
    let mut again = VideoReader::open(to)?;
    let t = std::time::Instant::now();
    let mut m = 0u32;
    while again.read_gray()?.is_some() {
        m += 1;
    }
    let mjpg = t.elapsed();
    if m != n {
        return Err(app_err(
            &to.display().to_string(),
            format!("{m} frames read back of the {n} written"),
        ));
    }
    eprintln!(
        "bench-pipeline: {n} frames decode in {:.1} ms each as FFV1, {:.1} ms as MJPG",
        decode.as_secs_f64() * 1e3 / f64::from(n.max(1)),
        mjpg.as_secs_f64() * 1e3 / f64::from(m.max(1))
    );
    Ok(to.to_path_buf())
}

/// A copy of the graph `path` in `work` with `waiting: (spin_us: 0)`: every stage parks
/// on the WaitSet at once.
fn spin_zero_copy(path: &Path, work: &Path) -> Result<PathBuf, AppError> {
    let what = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| app_err(&what, e))?;
    if text.contains("waiting:") {
        return Err(app_err(
            &what,
            "the graph sets `waiting` itself; the benchmark compares it with spin_us 0 and \
             needs the default there",
        ));
    }
    let edited = text.replacen(
        "transport: Ipc,",
        "transport: Ipc,\n    waiting: (spin_us: 0),",
        1,
    );
    if edited == text {
        return Err(app_err(
            &what,
            "no `transport: Ipc,` line to add `waiting` after",
        ));
    }
    std::fs::create_dir_all(work).map_err(|e| app_err(&work.display().to_string(), e))?;
    let out = work.join("pipeline-spin0.ron");
    std::fs::write(&out, edited).map_err(|e| app_err(&out.display().to_string(), e))?;
    Ok(out)
}

/// The overrides that point the graph `path` at the sequence, preloaded, writing under
/// `out`.
fn sets_of(path: &Path, video: &Path, init: &Path, out: &Path) -> Result<Vec<String>, AppError> {
    let graph = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| app_err(&graph, e))?;
    let parsed = crate::graph::parse_syntax(&text, &graph).map_err(|e| app_err(&graph, e))?;
    let mut v = Vec::new();
    for s in &parsed.stages {
        match s.kind.as_deref() {
            Some("capture") => {
                v.push(format!("{}.input={}", s.name, video.display()));
                v.push(format!("{}.preload=true", s.name));
            }
            Some("sink") => {
                v.push(format!("{}.out={}", s.name, out.display()));
                // The overlay's drawing and encoding are not the pipeline's cost.
                v.push(format!("{}.overlay=false", s.name));
            }
            Some(k) if crate::pipeline::stages::sfi_of_kind(k).is_some() => {
                v.push(format!("{}.init={}", s.name, init.display()))
            }
            _ => {}
        }
    }
    Ok(v)
}

/// Rounds of the alternated runs (every graph, between processes and in process, and the
/// library, once per round): each row is the median of this many runs. On the project's
/// 2-core machine one graph's throughput moved by up to 1.5x from run to run, and the
/// library's by 2x between two benches; with three runs the ratio of medians still moved
/// by 0.2 between benches (docs/speed.md).
pub const ROUNDS: usize = 5;

/// Runs the benchmark (see the module documentation).
pub fn run(args: &BenchPipelineArgs) -> Result<BenchPipelineReport, AppError> {
    crate::pipeline::process::quiet_iceoryx2();
    let seq = args.work.join("sequence");
    let samples = super::samples_dir();
    eprintln!(
        "bench-pipeline: rendering {} frames at 720x576",
        args.frames
    );
    synth_scenario(&SynthArgs {
        scenario: "talk".into(),
        out: seq.clone(),
        frames: Some(args.frames),
        texture: samples.join("takeo.ppm"),
        background: None,
        model: None,
        seed: 1,
        size: Some((720, 576)),
    })?;
    let init = seq.join("init.ron");
    let video = as_mjpg(&seq.join("video.avi"), &seq.join("video-mjpg.avi"))?;

    eprintln!("bench-pipeline: iceoryx2 ping-pong baseline");
    let peer = crate::graph::stage_dir().join("ipc-bench");
    let rows: Vec<BenchRow> =
        run_bench(&peer, args.iterations).map_err(|e| app_err("baseline (ipc-bench)", e))?;
    let raw_state_hop_us = rows
        .iter()
        .find(|r| r.case.bytes() < 1024)
        .map(|r| r.raw.p50_us / 2.0)
        .unwrap_or(0.0);
    let baseline = rows
        .iter()
        .map(|r| {
            serde_json::json!({
                "case": r.case.label(),
                "bytes": r.case.bytes(),
                "raw_rtt_p50_us": r.raw.p50_us,
                "raw_rtt_p99_us": r.raw.p99_us,
                "wrapped_rtt_p50_us": r.wrapped.p50_us,
                "wrapped_rtt_p99_us": r.wrapped.p99_us,
                "memcpy_us": r.memcpy_us,
            })
        })
        .collect();

    let mut idle_cpu_pct = Vec::new();
    // The seven-process graph without and with trace events (run-to-run noise on 2 cores
    // is larger than the profiling cost), with spin_us 0, the default graph (the drift
    // correction's landmarks stage beside the seven: its checks' cost, a ratio to the
    // seven's time per frame), the fused graph, both in process, and the library.
    let mut plain = Vec::new();
    let mut traced = Vec::new();
    let mut parked = Vec::new();
    let spin0 = spin_zero_copy(&args.root.join("pipelines/paper.ron"), &args.work)?;
    let spin0_name = "pipelines/paper.ron, spin_us 0";
    // Every graph and the library once per round, in this order, so that the machine's
    // drift (its speed moved by 2x within minutes) falls on all of them alike: every row
    // is the median of its ROUNDS runs, and every ratio one of medians.
    #[derive(Clone, Copy)]
    enum Run<'a> {
        Ipc(&'a str, bool),
        Threads(&'a str),
        Library,
    }
    let round = [
        Run::Ipc("pipelines/paper.ron", false),
        Run::Ipc("pipelines/paper.ron", true),
        Run::Ipc(spin0_name, true),
        Run::Ipc("pipeline.ron", true),
        Run::Ipc("pipelines/fused.ron", true),
        Run::Threads("pipelines/in-process.ron"),
        Run::Threads("pipelines/fused.ron"),
        Run::Library,
    ];
    let mut corrected = Vec::new();
    let mut fused = Vec::new();
    let mut threads: Vec<(&str, Vec<GraphRow>)> = Vec::new();
    let mut library = Vec::new();
    let mut i = 0;
    for r in 0..ROUNDS {
        for run in round {
            i += 1;
            let (graph, trace) = match run {
                Run::Ipc(g, t) => (g, t),
                Run::Threads(g) => {
                    eprintln!("bench-pipeline: {g} in process (round {})", r + 1);
                    let tag = g.trim_end_matches(".ron").replace('/', "-");
                    let out = args.work.join(format!("{tag}-threads-{i}"));
                    let row = threads_row(&args.root.join(g), g, &video, &init, &out)?;
                    match threads.iter_mut().find(|(n, _)| *n == g) {
                        Some((_, rows)) => rows.push(row),
                        None => threads.push((g, vec![row])),
                    }
                    continue;
                }
                Run::Library => {
                    eprintln!(
                        "bench-pipeline: the library (Session::step in a loop, round {})",
                        r + 1
                    );
                    library.push(library_row(&video, &init)?);
                    continue;
                }
            };
            let tag = graph.trim_end_matches(".ron").replace(['/', ',', ' '], "-");
            let out = args.work.join(format!("{tag}-{i}"));
            eprintln!(
                "bench-pipeline: {graph} between processes{} (round {})",
                if trace { ", with trace events" } else { "" },
                r + 1
            );
            let path = if graph == spin0_name {
                spin0.clone()
            } else {
                args.root.join(graph)
            };
            let opts = LaunchOptions {
                sets: sets_of(&path, &video, &init, &out)?,
                profile_dir: trace.then(|| out.join("profile")),
                stage_dir: None,
                verbose: false,
                idle_probe: (i == 1).then(|| Duration::from_secs(1)),
                ready_timeout: None,
            };
            let rep = launch(&path, &opts).map_err(|e| app_err(graph, e))?;
            if !rep.idle_cpu.is_empty() {
                idle_cpu_pct = rep.idle_cpu.clone();
            }
            let row = ipc_row(graph, &rep);
            match (graph, trace) {
                ("pipelines/paper.ron", false) => plain.push(row),
                ("pipelines/paper.ron", true) => traced.push(row),
                (g, _) if g == spin0_name => parked.push(row),
                ("pipeline.ron", _) => corrected.push(row),
                _ => fused.push(row),
            }
        }
    }
    let record_ns = record_cost_ns();
    let record_calls_per_frame = plain
        .first()
        .map(|r| r.profile_calls_per_frame)
        .unwrap_or(0.0);
    let fps_of = |rows: &[GraphRow]| -> Vec<f64> { rows.iter().map(|r| r.fps).collect() };
    let seven_fps_plain = fps_of(&plain);
    let seven_fps_traced = fps_of(&traced);
    let landmarks_fps_traced = fps_of(&corrected);
    let library_fps = fps_of(&library);
    let median = |rows: &mut Vec<GraphRow>| -> Option<GraphRow> {
        rows.sort_by(|a, b| a.fps.total_cmp(&b.fps));
        rows.get(rows.len() / 2).cloned()
    };
    let seven = median(&mut traced);
    let seven_untraced = median(&mut plain);
    let mut graphs: Vec<GraphRow> = [seven.clone(), median(&mut parked), median(&mut fused)]
        .into_iter()
        .flatten()
        .collect();
    if let Some(mut g) = median(&mut corrected) {
        g.per_frame_vs_paper = seven
            .as_ref()
            .filter(|p| p.fps > 0.0 && g.fps > 0.0)
            .map(|p| p.fps / g.fps);
        graphs.push(g);
    }
    let mut in_process_fps = Vec::new();
    for (g, mut rows) in threads {
        in_process_fps.push((g.to_string(), fps_of(&rows)));
        graphs.extend(median(&mut rows));
    }
    let library =
        median(&mut library).ok_or_else(|| app_err("the library row", "no run (ROUNDS is 0)"))?;
    for g in &mut graphs {
        g.vs_library = (library.fps > 0.0).then(|| g.fps / library.fps);
    }
    graphs.insert(0, library);
    let hop_ratio = seven
        .as_ref()
        .and_then(|s| s.state_hop_p50_us)
        .filter(|_| raw_state_hop_us > 0.0)
        .map(|h| h / raw_state_hop_us);
    let mut raw_state_hop_at_frame_period_us = None;
    if let Some(fps) = seven.as_ref().map(|s| s.fps).filter(|f| *f > 0.0) {
        let gap = Duration::from_secs_f64(1.0 / fps);
        eprintln!(
            "bench-pipeline: state ping-pong after {} µs of sleep",
            gap.as_micros()
        );
        let rows = run_bench_cases(&peer, args.iterations / 2, &[BenchCase::State], gap)
            .map_err(|e| app_err("baseline at the frame period", e))?;
        raw_state_hop_at_frame_period_us = rows
            .first()
            .map(|r| (r.raw.p50_us / 2.0, r.wrapped.p50_us / 2.0));
    }
    let hop_ratio_at_frame_period = seven
        .as_ref()
        .and_then(|s| s.state_hop_p50_us)
        .zip(raw_state_hop_at_frame_period_us)
        .filter(|(_, (raw, _))| *raw > 0.0)
        .map(|(h, (raw, _))| h / raw);
    let profiling_throughput_ratio = match (&seven, &seven_untraced) {
        (Some(t), Some(u)) if u.fps > 0.0 => Some(t.fps / u.fps),
        _ => None,
    };
    Ok(BenchPipelineReport {
        baseline,
        raw_state_hop_us,
        graphs,
        hop_ratio,
        raw_state_hop_at_frame_period_us,
        hop_ratio_at_frame_period,
        profiling_throughput_ratio,
        record_ns,
        record_calls_per_frame,
        profiling_cost_pct: seven
            .as_ref()
            .map(|s| 100.0 * record_calls_per_frame * record_ns * 1e-9 * s.fps)
            .unwrap_or(0.0),
        seven_fps_plain,
        seven_fps_traced,
        landmarks_fps_traced,
        library_fps,
        in_process_fps,
        idle_cpu_pct,
    })
}

/// The printed tables.
pub fn format_table(r: &BenchPipelineReport) -> String {
    let mut s =
        String::from("baseline: event-driven ping-pong between two processes (round trip µs)\n");
    s += &format!(
        "{:<28} {:>12} {:>12} {:>12} {:>12} {:>10}\n",
        "message", "raw p50", "raw p99", "ours p50", "ours p99", "memcpy µs"
    );
    for b in &r.baseline {
        let f = |k: &str| b[k].as_f64().unwrap_or(0.0);
        s += &format!(
            "{:<28} {:>12.1} {:>12.1} {:>12.1} {:>12.1} {:>10.1}\n",
            b["case"].as_str().unwrap_or(""),
            f("raw_rtt_p50_us"),
            f("raw_rtt_p99_us"),
            f("wrapped_rtt_p50_us"),
            f("wrapped_rtt_p99_us"),
            f("memcpy_us")
        );
    }
    s += "\ngraphs on a preloaded 720x576 synthetic stream (decode excluded; fps at steady \
          state, from frame 2's row; start: before it, frame 0's training; e2e: the frames captured \
          after the first row)\n";
    s += &format!(
        "{:<31} {:<11} {:>5} {:>7} {:>9} {:>11} {:>11} {:>8} {:>9} {:>9} {:>12}\n",
        "graph",
        "transport",
        "procs",
        "frames",
        "hops/frm",
        "e2e p50 µs",
        "e2e p99 µs",
        "fps",
        "x library",
        "start ms",
        "State hop µs"
    );
    for g in &r.graphs {
        s += &format!(
            "{:<31} {:<11} {:>5} {:>7} {:>9.1} {:>11.0} {:>11.0} {:>8.0} {:>9} {:>9} {:>12}\n",
            g.graph,
            g.transport,
            g.processes,
            g.frames,
            g.hops_per_frame,
            g.e2e_p50_us,
            g.e2e_p99_us,
            g.fps,
            g.vs_library
                .map(|v| format!("{v:.2}x"))
                .unwrap_or_else(|| "1.00x".into()),
            g.startup_ms
                .map(|v| format!("{v:.0}"))
                .unwrap_or_else(|| "-".into()),
            g.state_hop_p50_us
                .map(|v| format!("{v:.1}"))
                .unwrap_or_else(|| "-".into())
        );
    }
    for g in r.graphs.iter().filter(|g| g.landmarks_p50_us.is_some()) {
        s += &format!(
            "{}: the landmarks stage's time per message p50 {:.1} µs, max {:.0} µs (a check)\n",
            g.graph,
            g.landmarks_p50_us.unwrap_or(f64::NAN),
            g.landmarks_max_us.unwrap_or(f64::NAN)
        );
        if let Some(x) = g.per_frame_vs_paper {
            s += &format!(
                "{}: time per frame {:.0} µs = {x:.2}x the paper graph's between processes \
                 (trace events on, steady rates, medians of {ROUNDS} alternated runs each: \
                 {:.0?} against {:.0?} fps; target ≤ 1.2x)\n",
                g.graph,
                1e6 / g.fps.max(1e-9),
                r.landmarks_fps_traced,
                r.seven_fps_traced
            );
        }
    }
    s += &format!(
        "every row is the median of {ROUNDS} runs, one per round (the library {:.0?} fps",
        r.library_fps
    );
    for (g, runs) in &r.in_process_fps {
        s += &format!("; {g} in process {runs:.0?}");
    }
    s += ")\n";
    s += &format!(
        "\nper-hop: raw iceoryx2 256 B {:.1} µs; ours (seven-process State links, p50) {}\n",
        r.raw_state_hop_us,
        r.hop_ratio
            .map(|x| format!(
                "{:.1} µs = {x:.2}x the raw baseline",
                x * r.raw_state_hop_us
            ))
            .unwrap_or_else(|| "-".into())
    );
    if let (Some((raw, ours)), Some(x)) = (
        r.raw_state_hop_at_frame_period_us,
        r.hop_ratio_at_frame_period,
    ) {
        s += &format!(
            "per-hop after sleeping one seven-process frame period: raw {raw:.1} µs, our \
             wrappers {ours:.1} µs ({:.2}x); seven-process State links = {x:.2}x raw\n",
            ours / raw
        );
    }
    s += &format!(
        "profiling cost: {:.1} profiler calls per frame x {:.1} ns = {:.3}% of the \
         seven-process frame period\n",
        r.record_calls_per_frame, r.record_ns, r.profiling_cost_pct
    );
    if let Some(p) = r.profiling_throughput_ratio {
        s += &format!(
            "profiling: seven-process throughput with trace events / without (median of \
             {ROUNDS} each) = {p:.3} ({:+.1}%); runs without {:.0?} fps, with {:.0?} fps\n",
            (p - 1.0) * 100.0,
            r.seven_fps_plain,
            r.seven_fps_traced
        );
    }
    if !r.idle_cpu_pct.is_empty() {
        s += "idle CPU while waiting for frame 0 (1 s, % of one core):";
        for (n, p) in &r.idle_cpu_pct {
            s += &format!(" {n} {p:.1}");
        }
        s += "\n";
    }
    s
}
