//! One stage as its own process, over the iceoryx2 transport ([`super::ipc`]): what every
//! executable in `stages/` runs ([`stage_main`]), with the stage logic of
//! [`super::stages`] — the same methods the in-process runner calls. The loops of the
//! chain stages not yet written on the [`super::stage::Stage`] trait are in the submodules
//! `capture`, `patch_warp`, `cca` and `reference_update` (`src/pipeline/process/`),
//! over what they share (`ctx`: the stage's context, ports, waits and frame 0); the
//! stages written on it (the sink, `landmarks`, registered kinds) are hosted by
//! `host.rs`.
//!
//! # The stage protocol (also for `exec` stages)
//!
//! The launcher ([`super::launcher`]) starts a stage as
//!
//! ```text
//! PROGRAM --graph FILE --stage NAME --run RUN_ID [--set stage.param=value]... [--trace]
//!         [--param key=value]... [--input PORT=SERVICE]...
//! ```
//!
//! with the environment `FACETRACK_RUN_ID`, `FACETRACK_STAGE` and `FACETRACK_GRAPH`.
//! `--set` are the run's overrides (every process validates the same graph); `--param`
//! and `--input` spell out the stage's parameters and the iceoryx2 service of each linked
//! input, so that an `exec` stage never has to read RON. A stage creates all its ports,
//! then writes the line `ready` on its control channel (file descriptor 3,
//! `FACETRACK_CONTROL_FD`: [`super::control`]); at exit a built-in stage writes one line
//! `profile {json}` ([`StageProfile`]) there. Every stdout or stderr line is shown to the
//! user prefixed with the stage's name; the last stderr line not starting with `info: `
//! is the error the launcher reports if the stage fails. The run ends when the capture
//! has seen every frame come back on its `done` input and requests the run's shutdown
//! ([`IpcNode::request_shutdown`]); a stage woken by it between frames exits 0.
//!
//! # Waiting
//!
//! Each input that a stage waits on has its own [`Waiter`] (the input and the shutdown
//! event), so a stage blocked on one input is never woken by traffic on another — an
//! idle CCA stage does not wake for the other stages' patches. No polling anywhere.
//!
//! # Frame 0
//!
//! Every model-side stage builds its person from the init file of the graph's CCA stages
//! (the `init` parameter, identical for all of them) and the size of frame 0: the CCA
//! stages train their SFI on frame 0 (an unfused one reads it from the frame service that
//! feeds its patch-warp, then stops reading frames), reference-update takes the frame-0
//! references ([`Tracker::reference_sfi`], bit-identical to the trained ones), patch-warp
//! its camera.

use std::cell::RefCell;
use std::collections::{BTreeMap, VecDeque};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::rc::Rc;
use std::str::FromStr;

use thiserror::Error;

use super::inprocess::{
    init_source, reacquire_param, resolve_init, stage_model, str_param, PipelineError,
};
use super::ipc::{
    FrameMeta, FrameSubscriber, IpcError, IpcNode, Message, PixelFormat as WirePixelFormat,
    Publisher, RunId, ServiceConfig, ShutdownReason, Subscriber, Waiter, Wake,
};
use super::messages::{
    format_code, monotonic_ns, EndMsg, FinalStateMsg, PatchMsg, RefUpdateMsg, StateMsg,
    LINEAGE_REQUEST, N_LINEAGE,
};
use super::profile::{ProfileError, Recorder, StageProfile};
use super::recovery::{self, Checkpoint, PersonFile, RecoveryError};
use super::stages::{
    sfi_of_kind, Acquisitions, Capture, CcaStage, DirAcquisitions, FrameInput, FrameStep, Pacing,
    PatchWarp, Person, ReferenceUpdate, StageError,
};
use crate::app::initialise::{InitSource, InitialiseError};
use crate::app::session::SessionOptions;
use crate::graph::{GraphError, StageSource, ValidGraph, ValidStage, Value};
use crate::model::FaceModel;
use crate::track::{Tracker, TrackerConfig};

// The built-in stages' loops, one module each, over what they share (`Ctx`).
mod ctx;
pub(super) use ctx::Ctx;
use ctx::{Frame0Person, Resend};
mod capture;
mod cca;
mod patch_warp;
mod reference_update;

/// Errors of a stage process.
#[derive(Debug, Error)]
pub enum ProcessError {
    /// The command line is wrong.
    #[error("{0}")]
    Args(String),
    /// The graph is invalid.
    #[error(transparent)]
    Graph(#[from] GraphError),
    /// The transport failed.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// The stage logic failed.
    #[error(transparent)]
    Stage(#[from] StageError),
    /// An init or model file could not be read.
    #[error(transparent)]
    Setup(#[from] PipelineError),
    /// Profiling failed.
    #[error(transparent)]
    Profile(#[from] ProfileError),
    /// A restart file could not be read or written.
    #[error(transparent)]
    Recovery(#[from] RecoveryError),
    /// The control channel to the launcher failed.
    #[error(transparent)]
    Control(#[from] super::control::ControlError),
    /// The run was interrupted (SIGINT / SIGTERM, or another stage failed) while this
    /// stage was waiting for `what`.
    #[error("interrupted ({reason:?}) while waiting for {what}")]
    Interrupted {
        /// Why.
        reason: ShutdownReason,
        /// What the stage was waiting for.
        what: String,
    },
}

/// The command line of a stage process (see the module documentation).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StageArgs {
    /// The graph file.
    pub graph: PathBuf,
    /// The run's overrides, `stage.param=value`.
    pub sets: Vec<String>,
    /// This stage's name in the graph.
    pub stage: String,
    /// The run.
    pub run: RunId,
    /// Keep per-message events for the Chrome trace.
    pub trace: bool,
}

impl StageArgs {
    /// Parses the arguments after the program name. `--param` and `--input` (meant for
    /// `exec` stages) are accepted and ignored: a built-in stage reads the graph.
    pub fn parse<I: IntoIterator<Item = String>>(args: I) -> Result<Self, ProcessError> {
        let usage =
            "usage: --graph FILE --stage NAME --run RUN_ID [--set stage.param=value]... [--trace]";
        let mut graph = None;
        let mut stage = None;
        let mut run = None;
        let mut sets = Vec::new();
        let mut trace = false;
        let mut it = args.into_iter();
        while let Some(a) = it.next() {
            let mut value = |name: &str| {
                it.next()
                    .ok_or_else(|| ProcessError::Args(format!("{name} needs a value; {usage}")))
            };
            match a.as_str() {
                "--graph" => graph = Some(PathBuf::from(value("--graph")?)),
                "--stage" => stage = Some(value("--stage")?),
                "--run" => {
                    let v = value("--run")?;
                    run = Some(
                        RunId::from_str(&v)
                            .map_err(|e| ProcessError::Args(format!("--run {v}: {e}; {usage}")))?,
                    )
                }
                "--set" => sets.push(value("--set")?),
                "--param" | "--input" => {
                    value(&a)?;
                }
                "--trace" => trace = true,
                other => {
                    return Err(ProcessError::Args(format!(
                        "unknown argument `{other}`; {usage}"
                    )))
                }
            }
        }
        let missing = |n: &str| ProcessError::Args(format!("missing {n}; {usage}"));
        Ok(Self {
            graph: graph.ok_or_else(|| missing("--graph"))?,
            sets,
            stage: stage.ok_or_else(|| missing("--stage"))?,
            run: run.ok_or_else(|| missing("--run"))?,
            trace,
        })
    }
}

/// The `main` of a stage executable whose built-in kinds are `kinds` (e.g. `pose-cca`
/// and `pose-cca-fused`): parses the arguments, runs the stage, prints its profile, and
/// exits 0 on a clean end, 130 when interrupted, 1 on an error (printed on stderr).
pub fn stage_main(kinds: &[&str]) -> ExitCode {
    quiet_iceoryx2();
    let args = match StageArgs::parse(std::env::args().skip(1)) {
        Ok(a) => a,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(2);
        }
    };
    match run_stage(&args, kinds) {
        Ok(profile) => match super::control::send_profile(&profile) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("error: {e}");
                ExitCode::FAILURE
            }
        },
        Err(ProcessError::Interrupted { reason, what }) => {
            eprintln!("stopped: interrupted ({reason:?}) while waiting for {what}");
            ExitCode::from(130)
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

/// The main of a program that registered its own stage kinds
/// ([`super::stage::register`]): when the launcher started this program as one of its
/// stages (`FACETRACK_STAGE` is set), runs that stage ([`stage_main`] over the registered
/// kinds) and returns its exit code; otherwise `None`, and the program goes on as itself
/// (typically launching a graph with [`super::launcher::launch`], which starts this same
/// program for every stage of a registered kind).
pub fn serve_registered() -> Option<ExitCode> {
    std::env::var_os("FACETRACK_STAGE")?;
    let kinds = super::stage::registered_kinds();
    Some(stage_main(&kinds))
}

/// iceoryx2 logs errors only (its warning that no config file was loaded is expected),
/// unless `IOX2_LOG_LEVEL` says otherwise.
pub fn quiet_iceoryx2() {
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
}

/// The iceoryx2 limits of output `stage.port`, as derived from the graph.
pub fn service_config(graph: &ValidGraph, stage: &str, port: &str) -> ServiceConfig {
    let max_nodes = graph.limits.max_nodes;
    match graph.limits.service(stage, port) {
        Some(l) => ServiceConfig {
            max_publishers: l.publishers.max(1),
            max_subscribers: l.subscribers.max(1),
            max_loans: l.loans.max(1),
            buffer_size: l.buffer.max(1),
            history: l.history.min(l.buffer.max(1)),
            max_nodes,
        },
        None => ServiceConfig {
            max_nodes,
            ..ServiceConfig::default()
        },
    }
}

/// Runs stage `args.stage` of the graph until the run ends; returns its profile.
pub fn run_stage(args: &StageArgs, kinds: &[&str]) -> Result<StageProfile, ProcessError> {
    crate::graph::catalogue::register_from_env().map_err(ProcessError::Args)?;
    let graph = crate::graph::load_with_overrides(&args.graph, &args.sets)?;
    graph.graph.permissions.apply();
    let stage = graph
        .stage(&args.stage)
        .ok_or_else(|| {
            ProcessError::Args(format!(
                "{}: no stage called `{}` (stages: {})",
                graph.file,
                args.stage,
                graph
                    .stages
                    .iter()
                    .map(|s| s.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            ))
        })?
        .clone();
    let kind = stage.kind_name().to_string();
    if !kinds.contains(&kind.as_str()) {
        return Err(ProcessError::Args(format!(
            "stage `{}` is of kind `{kind}`; this program runs {}",
            stage.name,
            kinds.join(", ")
        )));
    }
    let node = IpcNode::new(args.run, &stage.name, graph.limits.max_nodes)?;
    let removed = node.startup_cleanup();
    if removed.removed > 0 {
        eprintln!(
            "info: removed the resources of {} dead node(s): {}",
            removed.removed,
            removed.removed_names.join(", ")
        );
    }
    let precision = graph.graph.profiling.histogram_precision;
    let rec = Recorder::new(&stage.name, &kind, precision, args.trace)?;
    let ctx = Ctx {
        graph: &graph,
        stage: &stage,
        node: &node,
        run: args.run,
        run_dir: recovery::run_dir_from_env(),
        restart: recovery::restart_from_env(),
        resend: RefCell::new(Vec::new()),
        beat: match recovery::run_dir_from_env() {
            Some(dir) if stage.restart.stall_ms > 0 => Some(recovery::Beat::create(
                &recovery::beat_path(&dir, &stage.name),
            )?),
            _ => None,
        },
        spin: graph.graph.waiting.spin(),
    };
    let t0 = monotonic_ns();
    let rec = match kind.as_str() {
        "capture" => capture::capture(&ctx, rec)?,
        "patch-warp" => patch_warp::patch_warp(&ctx, rec)?,
        "reference-update" => reference_update::reference_update(&ctx, rec)?,
        k if sfi_of_kind(k).is_some() => cca::cca(&ctx, rec, k.ends_with("-fused"))?,
        k if super::stage::is_registered(k) => {
            let sctx = super::stage::StageContext::of(
                &graph,
                &stage,
                args.run.0,
                ctx.restart,
                ctx.restartable(),
            );
            let built = super::stage::build_registered(&stage, &sctx)
                .ok_or_else(|| ProcessError::Args(format!("kind `{k}` is not registered")))??;
            super::host::serve_ipc(&ctx, rec, built)?
        }
        other => {
            return Err(ProcessError::Args(format!(
                "no built-in process for kind `{other}`"
            )))
        }
    };
    Ok(rec.finish(monotonic_ns().saturating_sub(t0)))
}

/// What a custom stage written in Rust needs (see `stages/udp_sink.rs`): its command
/// line, the graph, its node, and its linked inputs.
pub struct CustomStage {
    /// The command line.
    pub args: StageArgs,
    /// The run's graph (with the run's overrides).
    pub graph: ValidGraph,
    /// This stage's node.
    pub node: IpcNode,
}

impl CustomStage {
    /// Parses the process's arguments, loads the graph, checks that it names this stage,
    /// and creates the stage's node.
    pub fn start() -> Result<Self, ProcessError> {
        quiet_iceoryx2();
        let args = StageArgs::parse(std::env::args().skip(1))?;
        crate::graph::catalogue::register_from_env().map_err(ProcessError::Args)?;
        let graph = crate::graph::load_with_overrides(&args.graph, &args.sets)?;
        if graph.stage(&args.stage).is_none() {
            return Err(ProcessError::Args(format!(
                "{}: no stage called `{}`",
                graph.file, args.stage
            )));
        }
        let node = IpcNode::new(args.run, &args.stage, graph.limits.max_nodes)?;
        Ok(Self { args, graph, node })
    }

    /// This stage's parameter `name` (as written in the graph, after overrides).
    pub fn param(&self, name: &str) -> Option<&Value> {
        self.graph.stage(&self.args.stage)?.params.get(name)
    }

    /// A subscriber to the output linked into this stage's input `port`.
    pub fn subscriber<T: Message>(&self, port: &str) -> Result<Subscriber<T>, ProcessError> {
        let l = self
            .graph
            .links_to(&self.args.stage, port)
            .next()
            .ok_or_else(|| StageError::Protocol(format!("input `{port}` is not linked")))?;
        let cfg = service_config(&self.graph, &l.from.stage, &l.from.port);
        let port = self
            .graph
            .service_port(&l.from.stage, &l.from.port, &self.args.stage);
        Ok(self.node.subscriber::<T>(&l.from.stage, &port, &cfg)?)
    }

    /// Tells the launcher that every port exists (on the control channel,
    /// [`super::control`]).
    pub fn ready(&self) -> Result<(), ProcessError> {
        Ok(super::control::send_ready()?)
    }
}

/// An input that can be read without blocking: typed messages and frames.
pub trait Inbound {
    /// What it delivers.
    type Item;
    /// The next queued item, or `None`.
    fn take(&self) -> Result<Option<Self::Item>, IpcError>;
    /// Whether an item is queued (a look at the shared memory: no system call, the
    /// pending notification is left for [`Inbound::take`] to consume).
    fn pending(&self) -> Result<bool, IpcError>;
}

impl<T: Message> Inbound for Subscriber<T> {
    type Item = T;
    fn take(&self) -> Result<Option<T>, IpcError> {
        self.receive()
    }
    fn pending(&self) -> Result<bool, IpcError> {
        self.has_samples()
    }
}

impl Inbound for FrameSubscriber {
    type Item = super::ipc::Frame;
    fn take(&self) -> Result<Option<super::ipc::Frame>, IpcError> {
        self.receive()
    }
    fn pending(&self) -> Result<bool, IpcError> {
        self.has_samples()
    }
}

/// The bounded spin of spin-then-park ([`crate::graph::Waiting`]): polls `ready` for at
/// most `budget`, yielding the core between polls (never an unbounded busy-poll: on two
/// cores the stage that will answer may need this one). `true`: something came.
pub fn spin(
    budget: std::time::Duration,
    ready: impl Fn() -> Result<bool, IpcError>,
) -> Result<bool, IpcError> {
    spin_for(budget, || match ready() {
        Ok(false) => None,
        got => Some(got),
    })
    .unwrap_or(Ok(false))
}

/// The loop of every spin, between processes ([`spin`]) and in one process: polls
/// `poll` until it gives something or `budget` has passed, yielding the core between
/// polls (bounded: on two cores the stage that will answer may need this one). A zero
/// budget polls nothing.
pub(crate) fn spin_for<T>(
    budget: std::time::Duration,
    mut poll: impl FnMut() -> Option<T>,
) -> Option<T> {
    if budget.is_zero() {
        return None;
    }
    let t = std::time::Instant::now();
    loop {
        if let Some(v) = poll() {
            return Some(v);
        }
        if t.elapsed() >= budget {
            return None;
        }
        std::thread::yield_now();
    }
}

/// Blocks until `input` has an item (`waiter` must watch it and the run's shutdown);
/// returns it with the time waited (ns). `Ok(None)`: the run's shutdown was requested
/// and nothing is queued any more (a clean end when the caller is between frames).
/// Interrupts are errors.
pub fn next<I: Inbound>(
    input: &I,
    waiter: &Waiter,
    what: &str,
) -> Result<Option<(I::Item, u64)>, ProcessError> {
    next_with(
        input,
        waiter,
        what,
        None,
        std::time::Duration::ZERO,
        &|| Ok(()),
    )
}

/// [`next`], calling `on_recovery` when the waiter reports the run's recovery event.
/// While it waits, `beat` says so. Before it parks it polls the input for `spin`
/// ([`spin`]).
fn next_with<I: Inbound>(
    input: &I,
    waiter: &Waiter,
    what: &str,
    beat: Option<&recovery::Beat>,
    spin_for: std::time::Duration,
    on_recovery: &dyn Fn() -> Result<(), ProcessError>,
) -> Result<Option<(I::Item, u64)>, ProcessError> {
    let t = monotonic_ns();
    let mut spun = false;
    loop {
        if let Some(v) = input.take()? {
            return Ok(Some((v, monotonic_ns().saturating_sub(t))));
        }
        // Spin once per call: after a wake-up that brought nothing, park again at once.
        if !spun {
            spun = true;
            if spin(spin_for, || input.pending())? {
                continue;
            }
        }
        if let Some(b) = beat {
            b.waiting(what)?;
        }
        let wake = waiter.wait_until(None);
        if let Some(b) = beat {
            b.busy()?;
        }
        match wake? {
            Wake::Ready(_) | Wake::Deadline => {}
            Wake::Recovery => on_recovery()?,
            // The shutdown and the last messages can wake us together: whatever is
            // queued is still delivered (the next call finds the shutdown again).
            Wake::Shutdown(ShutdownReason::Requested) => {
                return Ok(input.take()?.map(|v| (v, monotonic_ns().saturating_sub(t))))
            }
            Wake::Shutdown(reason) => {
                return Err(ProcessError::Interrupted {
                    reason,
                    what: what.to_string(),
                })
            }
        }
    }
}

/// A message that must arrive: shutdown while waiting for it is an error.
fn must<T>(v: Option<T>, what: &str) -> Result<T, ProcessError> {
    v.ok_or_else(|| ProcessError::Interrupted {
        reason: ShutdownReason::Requested,
        what: what.to_string(),
    })
}

/// The transport latency of a state-like message: now minus its latest lineage stamp.
pub(super) fn hop_ns(lineage: &[u64; N_LINEAGE]) -> Option<u64> {
    let last = lineage.iter().copied().max().unwrap_or(0);
    (last > 0).then(|| monotonic_ns().saturating_sub(last))
}

fn str_of<'a>(params: &'a BTreeMap<String, Value>, name: &str) -> Option<&'a str> {
    str_param(params, name)
}
