//! One stage as its own process, over the iceoryx2 transport ([`super::ipc`]): what every
//! executable in `stages/` runs ([`stage_main`]), with the stage logic of
//! [`super::stages`] — the same methods the in-process runner calls.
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
//! then prints the line `ready` on stdout; at exit a built-in stage prints one line
//! `profile {json}` ([`StageProfile`]). Every other stdout or stderr line is shown to the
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
    format_code, monotonic_ns, FinalStateMsg, PatchMsg, RefUpdateMsg, StateMsg, LINEAGE_REQUEST,
    N_LINEAGE,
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

/// The line a stage prints on stdout once all its ports exist.
pub const READY_LINE: &str = "ready";
/// The prefix of the line with the stage's [`StageProfile`] (JSON), printed at exit.
pub const PROFILE_PREFIX: &str = "profile ";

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
        Ok(profile) => {
            let line = serde_json::to_string(&profile).unwrap_or_default();
            let mut out = std::io::stdout().lock();
            let _ = writeln!(out, "{PROFILE_PREFIX}{line}");
            let _ = out.flush();
            ExitCode::SUCCESS
        }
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
        "capture" => capture(&ctx, rec)?,
        "patch-warp" => patch_warp(&ctx, rec)?,
        "reference-update" => reference_update(&ctx, rec)?,
        k if sfi_of_kind(k).is_some() => cca(&ctx, rec, k.ends_with("-fused"))?,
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
        Ok(self
            .node
            .subscriber::<T>(&l.from.stage, &l.from.port, &cfg)?)
    }

    /// Tells the launcher that every port exists.
    pub fn ready(&self) {
        let mut out = std::io::stdout().lock();
        let _ = writeln!(out, "{READY_LINE}");
        let _ = out.flush();
    }
}

/// What frame 0 gave a model-side stage: the person, or none when frame 0 had no face
/// (the first face then comes from reference-update, [`Acquisitions`]), with this stage's
/// model and the frame size.
struct Frame0Person {
    person: Option<Person>,
    model: FaceModel,
    width: usize,
    height: usize,
}

impl Frame0Person {
    /// The camera: the person's, or the default for the frame size.
    fn camera(&self) -> crate::model::Camera {
        self.person
            .as_ref()
            .map(|p| p.camera)
            .unwrap_or_else(|| crate::model::Camera::for_image(self.width, self.height))
    }
}

/// What every stage body needs.
pub(super) struct Ctx<'a> {
    pub(super) graph: &'a ValidGraph,
    pub(super) stage: &'a ValidStage,
    pub(super) node: &'a IpcNode,
    pub(super) run: RunId,
    /// The run folder ([`recovery`]), when the run has restartable stages.
    pub(super) run_dir: Option<PathBuf>,
    /// This process's restart count (0: the first process of the stage).
    pub(super) restart: u32,
    /// What goes out again when a restarted peer rejoins ([`Wake::Recovery`]).
    resend: RefCell<Vec<Rc<dyn Resend>>>,
    /// Busy or waiting, for the launcher's stall check.
    beat: Option<recovery::Beat>,
    /// How long a wait polls before it parks (the graph's `waiting`).
    spin: std::time::Duration,
}

/// An output whose last messages can be sent again after a peer restarted.
trait Resend {
    /// Sends them again; returns how many.
    fn send_again(&self) -> Result<usize, IpcError>;
}

impl<T: Message> Resend for Publisher<T> {
    fn send_again(&self) -> Result<usize, IpcError> {
        self.resend()
    }
}

impl Ctx<'_> {
    pub(super) fn name(&self) -> &str {
        &self.stage.name
    }

    /// Whether this stage may be restarted: it then keeps what its next process needs
    /// in the run folder.
    pub(super) fn restartable(&self) -> bool {
        self.run_dir.is_some() && self.stage.restart.restarts()
    }

    /// Whether any stage of the run may be restarted: every stage then keeps its last
    /// messages, to send them again when the restarted one rejoins.
    pub(super) fn recovering_run(&self) -> bool {
        self.run_dir.is_some() && self.graph.stages.iter().any(|s| s.restart.restarts())
    }

    /// How many final states to keep for sending again: the capture's frames in flight,
    /// plus one.
    pub(super) fn keep_finals(&self) -> usize {
        let window = self
            .graph
            .stages
            .iter()
            .find(|s| s.kind_name() == "capture")
            .and_then(|s| s.params.get("max_in_flight"))
            .and_then(Value::as_int)
            .unwrap_or(2)
            .max(1) as usize;
        window + 1
    }

    /// The publisher of output `port`, keeping its last `keep` messages for a restart
    /// of a peer (in a run with restartable stages).
    pub(super) fn publisher_keeping<T: Message>(
        &self,
        port: &str,
        keep: usize,
    ) -> Result<Rc<Publisher<T>>, ProcessError> {
        let p = Rc::new(self.publisher::<T>(port)?);
        if self.recovering_run() && keep > 0 {
            p.keep_last(keep);
            self.resend.borrow_mut().push(p.clone());
        }
        Ok(p)
    }

    /// Handles the run's recovery event: sends the kept messages again.
    pub(super) fn on_recovery(&self) -> Result<(), ProcessError> {
        if !self.node.take_recovery()? {
            return Ok(());
        }
        let mut n = 0;
        for r in self.resend.borrow().iter() {
            n += r.send_again()?;
        }
        let mut out = std::io::stdout().lock();
        let _ = writeln!(out, "a restarted stage rejoined: sent {n} message(s) again");
        let _ = out.flush();
        Ok(())
    }

    /// Parks on `waiter` until it wakes, telling the stall check that the stage waits
    /// meanwhile.
    pub(super) fn park(&self, waiter: &Waiter) -> Result<Wake, ProcessError> {
        if let Some(b) = &self.beat {
            b.idle()?;
        }
        let wake = waiter.wait_until(None);
        if let Some(b) = &self.beat {
            b.busy()?;
        }
        Ok(wake?)
    }

    /// [`next`], handling the run's recovery event while waiting.
    fn next<I: Inbound>(
        &self,
        input: &I,
        waiter: &Waiter,
        what: &str,
    ) -> Result<Option<(I::Item, u64)>, ProcessError> {
        next_with(
            input,
            waiter,
            what,
            self.beat.as_ref(),
            std::time::Duration::ZERO,
            &|| self.on_recovery(),
        )
    }

    /// [`Ctx::next`] for an answer due within microseconds (a patch after its request):
    /// polls for the graph's `waiting.spin_us` before it parks. The other waits (the next
    /// frame's state, a final state) last about a frame period and park at once: a spin
    /// there would only burn the core the working stage needs.
    fn next_soon<I: Inbound>(
        &self,
        input: &I,
        waiter: &Waiter,
        what: &str,
    ) -> Result<Option<(I::Item, u64)>, ProcessError> {
        next_with(input, waiter, what, self.beat.as_ref(), self.spin, &|| {
            self.on_recovery()
        })
    }

    /// Frame 0 from `frames` (a restarted process skips the frames in flight before it:
    /// the capture keeps frame 0 in flight until frame 1 is finished). `None`: the run
    /// ended first.
    fn frame0(
        &self,
        frames: &FrameSubscriber,
        waiter: &Waiter,
        rec: &mut Recorder,
    ) -> Result<Option<super::ipc::Frame>, ProcessError> {
        loop {
            let Some((f, _)) = self.next(frames, waiter, "frame 0")? else {
                return Ok(None);
            };
            rec.count_received(1);
            if f.seq() == 0 {
                return Ok(Some(f));
            }
        }
    }

    /// The person kept in the run folder by this stage's earlier process, if any.
    fn kept_person(&self) -> Result<Option<Frame0Person>, ProcessError> {
        let Some(dir) = self.run_dir.as_ref().filter(|_| self.restart > 0) else {
            return Ok(None);
        };
        let Some(p) = recovery::load_person(dir, self.name())? else {
            return Ok(None);
        };
        let mut models = std::collections::HashMap::new();
        let model = stage_model(&self.stage.name, &self.stage.params, &mut models)?;
        Ok(Some(Frame0Person {
            person: p
                .init
                .map(|init| Person::new(model.clone(), init, p.width, p.height)),
            model,
            width: p.width,
            height: p.height,
        }))
    }

    /// The acquisitions of the run (the trackers reference-update trains on faces it
    /// finds), in the run folder.
    fn acquisitions(&self) -> Option<std::sync::Arc<dyn Acquisitions>> {
        self.run_dir.as_ref().map(|d| {
            std::sync::Arc::new(DirAcquisitions::new(d)) as std::sync::Arc<dyn Acquisitions>
        })
    }

    /// Whether reference-update looks for a face again (its `reacquire`).
    fn reacquires(&self) -> bool {
        self.graph
            .stages
            .iter()
            .filter(|s| s.kind_name() == "reference-update")
            .all(reacquire_param)
    }

    fn publisher<T: Message>(&self, port: &str) -> Result<Publisher<T>, ProcessError> {
        let cfg = service_config(self.graph, &self.stage.name, port);
        Ok(self.node.publisher::<T>(port, &cfg)?)
    }

    /// Subscribers to every link into input `port`, with each link's source stage.
    fn subscribers<T: Message>(
        &self,
        port: &str,
    ) -> Result<Vec<(String, Subscriber<T>)>, ProcessError> {
        let mut subs = Vec::new();
        for l in self.graph.links_to(&self.stage.name, port) {
            let cfg = service_config(self.graph, &l.from.stage, &l.from.port);
            subs.push((
                l.from.stage.clone(),
                self.node
                    .subscriber::<T>(&l.from.stage, &l.from.port, &cfg)?,
            ));
        }
        Ok(subs)
    }

    /// The one subscriber of input `port` (the validator allows one link unless `many`).
    fn subscriber<T: Message>(&self, port: &str) -> Result<Option<Subscriber<T>>, ProcessError> {
        Ok(self
            .subscribers::<T>(port)?
            .into_iter()
            .next()
            .map(|(_, s)| s))
    }

    /// The one subscriber of the required input `port`, with the name of its link (for
    /// hop latencies).
    fn linked<T: Message>(&self, port: &str) -> Result<(Subscriber<T>, String), ProcessError> {
        let (from, sub) = self
            .subscribers::<T>(port)?
            .into_iter()
            .next()
            .ok_or_else(|| StageError::Protocol(format!("input `{port}` is not linked")))?;
        Ok((sub, self.link_name(&from, port)))
    }

    pub(super) fn frame_subscriber_of(
        &self,
        stage: &str,
        port: &str,
    ) -> Result<FrameSubscriber, ProcessError> {
        let cfg = service_config(self.graph, stage, port);
        Ok(self.node.frame_subscriber(stage, port, &cfg)?)
    }

    fn frames(&self, port: &str) -> Result<FrameSubscriber, ProcessError> {
        let l = self
            .graph
            .links_to(&self.stage.name, port)
            .next()
            .ok_or_else(|| StageError::Protocol(format!("input `{port}` is not linked")))?;
        self.frame_subscriber_of(&l.from.stage, &l.from.port)
    }

    /// The name of link `from -> this.port`, for hop latencies.
    pub(super) fn link_name(&self, from: &str, port: &str) -> String {
        self.graph
            .links_to(&self.stage.name, port)
            .find(|l| l.from.stage == from)
            .map(|l| {
                format!(
                    "{}.{} -> {}.{}",
                    l.from.stage, l.from.port, l.to.stage, l.to.port
                )
            })
            .unwrap_or_else(|| format!("{from} -> {}.{port}", self.stage.name))
    }

    /// The person the graph tracks: the init file of its CCA stages (all the same) and
    /// the model of this stage, with the camera for frames of `width`×`height`. No
    /// person when the initialisation is `auto`, frame 0 has no face and reference-update
    /// looks for one on the next frames (as `facetrack track` does).
    ///
    /// The initialisation (loading the landmark model, detecting, fitting) is not work on
    /// a message: the stall check (`stall_ms`) does not time it (a stopped stage is still
    /// found stalled); it times the stage again from the end of it. Under load the first
    /// frame's initialisation of seven processes at once took over `stall_ms` (10 s), and a
    /// stage killed then could not take over: frame 0 had gone.
    fn person(&self, frame0: &super::ipc::Frame) -> Result<Frame0Person, ProcessError> {
        if let Some(b) = &self.beat {
            b.idle()?;
        }
        let person = self.initialise(frame0);
        if let Some(b) = &self.beat {
            b.busy()?;
        }
        person
    }

    fn initialise(&self, frame0: &super::ipc::Frame) -> Result<Frame0Person, ProcessError> {
        let mut models = std::collections::HashMap::new();
        let model = stage_model(&self.stage.name, &self.stage.params, &mut models)?;
        let view0 = frame0.checked_view().map_err(StageError::from)?;
        let source = self.graph_init()?;
        // Every stage process finds the same state: the same frame, the same code.
        let init = match resolve_init(
            &self.stage.name,
            &source,
            &model,
            &view0,
            &self.input_name(),
        ) {
            Ok(init) => Some(init),
            Err(PipelineError::Initialise { source, .. })
                if matches!(*source, InitialiseError::NoFace { .. })
                    && self.reacquires()
                    && self.trained_file().is_none() =>
            {
                None
            }
            Err(e) => return Err(e.into()),
        };
        let (width, height) = (frame0.width() as usize, frame0.height() as usize);
        if let Some(dir) = self.run_dir.as_ref().filter(|_| self.restartable()) {
            let kept = PersonFile {
                init: init.clone(),
                width,
                height,
            };
            recovery::save_person(dir, self.name(), &kept)?;
        }
        Ok(Frame0Person {
            person: init.map(|init| Person::new(model.clone(), init, width, height)),
            model,
            width,
            height,
        })
    }

    /// The capture's input, for messages.
    fn input_name(&self) -> String {
        self.graph
            .stages
            .iter()
            .find(|s| s.kind_name() == "capture")
            .and_then(|s| str_param(&s.params, "input"))
            .unwrap_or("the video")
            .to_string()
    }

    /// The `init` of the graph's CCA stages, which must all be the same.
    fn graph_init(&self) -> Result<InitSource, ProcessError> {
        let mut first: Option<(&ValidStage, InitSource)> = None;
        for s in &self.graph.stages {
            if !matches!(&s.source, StageSource::Kind(k) if sfi_of_kind(k.name).is_some()) {
                continue;
            }
            let init = init_source(&s.name, &s.params)?;
            match &first {
                None => first = Some((s, init)),
                Some((f, i)) if *i != init => {
                    return Err(StageError::Protocol(format!(
                        "the init of `{}` (`{init}`) differs from that of `{}` (`{i}`): the \
                         stages must track one person",
                        s.name, f.name
                    ))
                    .into())
                }
                Some(_) => {}
            }
        }
        first.map(|(_, i)| i).ok_or_else(|| {
            StageError::Protocol(
                "the graph has no CCA stage (whose `init` names the person)".into(),
            )
            .into()
        })
    }

    /// The trained-model file of the graph's CCA stages, if they load one.
    fn trained_file(&self) -> Option<PathBuf> {
        self.graph
            .stages
            .iter()
            .filter(|s| matches!(&s.source, StageSource::Kind(k) if sfi_of_kind(k.name).is_some()))
            .find_map(|s| str_param(&s.params, "trained").map(PathBuf::from))
    }

    fn config(&self) -> TrackerConfig {
        let mut c = TrackerConfig::default();
        if let Some(n) = self.stage.params.get("iterations").and_then(Value::as_int) {
            c.iterations = n.max(1) as usize;
        }
        if let Some(a) = self.stage.params.get("alpha").and_then(Value::as_f64) {
            c.alpha = a;
        }
        c
    }

    pub(super) fn ready(&self) {
        let mut out = std::io::stdout().lock();
        let _ = writeln!(out, "{READY_LINE}");
        let _ = out.flush();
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
    if budget.is_zero() {
        return Ok(false);
    }
    let t = std::time::Instant::now();
    loop {
        if ready()? {
            return Ok(true);
        }
        if t.elapsed() >= budget {
            return Ok(false);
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
            b.idle()?;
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

// ---------------------------------------------------------------------------------------
// capture
// ---------------------------------------------------------------------------------------

/// The wire description of a decoded frame.
fn meta_of(frame: &super::stages::FrameRef) -> Result<FrameMeta, ProcessError> {
    let f = &frame.frame;
    let format = WirePixelFormat::from_code(format_code(f.format))
        .ok_or_else(|| StageError::Protocol(format!("unsupported pixel format {:?}", f.format)))?;
    Ok(FrameMeta {
        t_capture_ns: frame.header.t_capture_ns,
        width: f.width as u32,
        height: f.height as u32,
        stride: f.stride as u32,
        format,
    })
}

/// The frames the capture sent that the run has not finished, kept to be sent again
/// when a restarted stage rejoins (it may have died holding one); frame 0 is kept until
/// frame 1 is finished, since a restarted CCA stage may need to train on it.
struct InFlight {
    publisher: Rc<super::ipc::FramePublisher>,
    frames: RefCell<VecDeque<super::stages::FrameRef>>,
}

impl InFlight {
    fn push(&self, f: super::stages::FrameRef) {
        self.frames.borrow_mut().push_back(f);
    }

    /// Frames before `finished` came back: drop them (but frame 0 while frame 1 is out).
    fn finished(&self, finished: u64) {
        self.frames
            .borrow_mut()
            .retain(|f| f.header.seq >= finished || (f.header.seq == 0 && finished < 2));
    }
}

impl Resend for InFlight {
    fn send_again(&self) -> Result<usize, IpcError> {
        self.publisher.update_connections()?;
        let next = self.publisher.next_seq();
        let frames = self.frames.borrow();
        let mut result = Ok(frames.len());
        for f in frames.iter() {
            self.publisher.set_next_seq(f.header.seq);
            let meta = match meta_of(f) {
                Ok(m) => m,
                Err(e) => {
                    result = Err(IpcError::Send {
                        service: self.publisher.service().to_string(),
                        reason: e.to_string(),
                    });
                    break;
                }
            };
            let sent = self
                .publisher
                .loan(f.frame.data.len())
                .and_then(|l| l.write_from_slice(&f.frame.data))
                .and_then(|s| s.send(meta));
            if let Err(e) = sent {
                result = Err(e);
                break;
            }
        }
        self.publisher.set_next_seq(next);
        result
    }
}

fn capture(ctx: &Ctx<'_>, mut rec: Recorder) -> Result<Recorder, ProcessError> {
    let p = &ctx.stage.params;
    let input = PathBuf::from(str_of(p, "input").unwrap_or_default());
    let pacing = match str_of(p, "pacing") {
        Some("realtime") => Pacing::Realtime,
        _ => Pacing::AsFastAsPossible,
    };
    let max_frames = p
        .get("max_frames")
        .and_then(Value::as_int)
        .map(|m| m.max(1) as u64);
    let window = p
        .get("max_in_flight")
        .and_then(Value::as_int)
        .unwrap_or(2)
        .max(1) as u64;
    let size = super::stages::camera_size(p);
    let mut cap = Capture::open_sized(&input, ctx.run.0, max_frames, pacing, size)?;
    // A restarted capture resumes at the first frame the sink has not written.
    let resume = if ctx.restart > 0 {
        recovery::resume_from_env()
    } else {
        0
    };
    if resume > 0 {
        let at = cap.skip(resume)?;
        println!("resuming at frame {at}");
    }
    if p.get("preload").and_then(Value::as_bool).unwrap_or(false) {
        cap.preload()?;
    }
    let cfg = service_config(ctx.graph, ctx.name(), "frames");
    let publisher = Rc::new(ctx.node.frame_publisher("frames", &cfg, 640 * 480)?);
    publisher.set_next_seq(cap.frames());
    let in_flight = Rc::new(InFlight {
        publisher: publisher.clone(),
        frames: RefCell::new(VecDeque::new()),
    });
    let keep_frames = ctx.recovering_run();
    if keep_frames {
        ctx.resend.borrow_mut().push(in_flight.clone());
    }
    let done = ctx.subscriber::<FinalStateMsg>("done")?.ok_or_else(|| {
        StageError::Protocol(
            "input `done` is not linked: between processes the capture must see the final \
             states come back to pace itself; add the link (\"sink.final\", \"capture.done\")"
                .into(),
        )
    })?;
    let waiter = Waiter::new()?;
    let _w1 = waiter.watch(&done)?;
    let _w2 = waiter.watch_shutdown(ctx.node)?;
    let _w3 = waiter.watch_recovery(ctx.node)?;
    ctx.ready();

    let mut sent = cap.frames(); // the next frame's number
    let mut finished = sent; // frames whose final state came back
    let mut dropped = 0u64;
    let ended = |what: &str| ProcessError::Interrupted {
        reason: ShutdownReason::Requested,
        what: what.to_string(),
    };
    let take = |m: &FinalStateMsg, finished: &mut u64, sent: u64, rec: &mut Recorder| {
        take_done(ctx, m, finished, sent, rec)?;
        in_flight.finished(*finished);
        Ok::<(), ProcessError>(())
    };
    // A decoded frame waits for room in the pipeline, so that decoding the next frame
    // overlaps the tracking of the last; a preloaded frame is taken (and stamped) only
    // once there is room.
    let preloaded = p.get("preload").and_then(Value::as_bool).unwrap_or(false);
    loop {
        // Each frame is one message for the stall check (the capture rarely waits).
        if let Some(b) = &ctx.beat {
            b.next_message()?;
        }
        let t_decode = monotonic_ns();
        let mut frame = if preloaded { None } else { cap.next_frame()? };
        if !preloaded && frame.is_none() {
            break;
        }
        let decode_ns = monotonic_ns().saturating_sub(t_decode);
        // Back-pressure: at most `window` frames in flight (realtime pacing drops instead).
        let t_wait = monotonic_ns();
        while pacing == Pacing::AsFastAsPossible && sent.saturating_sub(finished) >= window {
            let (m, _) = ctx
                .next(&done, &waiter, "a final state on `done`")?
                .ok_or_else(|| ended("a final state on `done`"))?;
            take(&m, &mut finished, sent, &mut rec)?;
        }
        while let Some(m) = done.receive()? {
            take(&m, &mut finished, sent, &mut rec)?;
        }
        let wait_ns = monotonic_ns().saturating_sub(t_wait);
        if preloaded {
            frame = cap.next_frame()?;
        }
        let Some(frame) = frame else {
            break;
        };
        if frame.header.seq < finished {
            // Finished by the process this one replaces (its copy was still in flight).
            sent = sent.max(frame.header.seq + 1);
            publisher.set_next_seq(sent);
            continue;
        }
        if sent.saturating_sub(finished) >= window {
            dropped += 1;
            continue;
        }
        let start = monotonic_ns();
        let meta = meta_of(&frame)?;
        let sample = publisher
            .loan(frame.frame.data.len())?
            .write_from_slice(&frame.frame.data)?;
        sample.send(meta)?;
        if keep_frames {
            in_flight.push(frame);
        }
        // Service time: decode + publish (the wait for room in between is not); the
        // trace slice starts at the decode.
        let publish_ns = monotonic_ns().saturating_sub(start);
        rec.record(
            "frame",
            sent,
            wait_ns,
            t_decode,
            t_decode + decode_ns + publish_ns,
        );
        sent += 1;
    }
    // The end of the input: wait for every frame to come back, then end the run.
    while finished < sent {
        let (m, _) = ctx
            .next(&done, &waiter, "the last final states")?
            .ok_or_else(|| ended("the last final states"))?;
        take(&m, &mut finished, sent, &mut rec)?;
    }
    if dropped > 0 {
        eprintln!(
            "warning: realtime pacing dropped {dropped} frame(s) the pipeline could not take"
        );
    }
    rec.set_frames(sent.max(finished));
    ctx.node.request_shutdown()?;
    Ok(rec)
}

/// One final state back on capture's `done`: they come in frame order; one sent again
/// after a restart (an older frame) is dropped.
fn take_done(
    ctx: &Ctx<'_>,
    msg: &FinalStateMsg,
    finished: &mut u64,
    sent: u64,
    rec: &mut Recorder,
) -> Result<(), ProcessError> {
    msg.validate(ctx.run.0).map_err(StageError::from)?;
    // No hop latency here: the capture reads `done` when it is about to decode, so the
    // age of a message says nothing about the transport.
    rec.count_received(1);
    let seq = msg.state.seq;
    if seq < *finished {
        return Ok(());
    }
    // A restarted capture may see frames its predecessor sent come back before it
    // reaches them itself.
    if seq != *finished || (seq >= sent && ctx.restart == 0) {
        return Err(StageError::Protocol(format!(
            "final state of frame {seq} came back when frame {finished} was expected \
             ({sent} frames sent)"
        ))
        .into());
    }
    *finished += 1;
    Ok(())
}

// ---------------------------------------------------------------------------------------
// patch-warp
// ---------------------------------------------------------------------------------------

fn patch_warp(ctx: &Ctx<'_>, mut rec: Recorder) -> Result<Recorder, ProcessError> {
    let frames = ctx.frames("frames")?;
    let requests = ctx.subscribers::<StateMsg>("requests")?;
    let patches = ctx.publisher::<PatchMsg>("patches")?;
    let sfis: Vec<usize> = requests
        .iter()
        .map(|(from, _)| {
            ctx.graph
                .stage(from)
                .and_then(|s| sfi_of_kind(s.kind_name()))
                .unwrap_or(0)
        })
        .collect();
    let links: Vec<String> = requests
        .iter()
        .map(|(from, _)| ctx.link_name(from, "requests"))
        .collect();
    let w_frames = Waiter::new()?;
    let _f1 = w_frames.watch(&frames)?;
    let _f2 = w_frames.watch_shutdown(ctx.node)?;
    let _f3 = w_frames.watch_recovery(ctx.node)?;
    let w_req = Waiter::new()?;
    let mut _watches = Vec::new();
    for (_, s) in &requests {
        _watches.push(w_req.watch(s)?);
    }
    _watches.push(w_req.watch_shutdown(ctx.node)?);
    _watches.push(w_req.watch_recovery(ctx.node)?);
    ctx.ready();

    let kept = ctx.kept_person()?;
    let Some((mut held, _)) = ctx.next(&frames, &w_frames, "frame 0")? else {
        return Ok(rec);
    };
    rec.count_received(1);
    let f0 = match kept {
        Some(p) => p,
        None => {
            // A restarted process that did not keep the person yet: frame 0 is still in
            // flight (the capture keeps it), wait for it.
            while held.seq() != 0 {
                drop(held);
                held = must(ctx.next(&frames, &w_frames, "frame 0")?, "frame 0")?.0;
                rec.count_received(1);
            }
            ctx.person(&held)?
        }
    };
    let mut pw = PatchWarp::new(
        &f0.model,
        f0.person.as_ref(),
        TrackerConfig::default(),
        ctx.run.0,
    )?;
    if let Some(a) = ctx.acquisitions() {
        pw = pw.with_acquisitions(a);
    }
    let mut out = PatchMsg::zeroed();
    let mut stale = 0u64;
    'serve: loop {
        let t_wait = monotonic_ns();
        let mut any = false;
        for (i, (_, sub)) in requests.iter().enumerate() {
            while let Some(req) = sub.receive()? {
                any = true;
                let start = monotonic_ns();
                rec.count_received(1);
                let sent = req.lineage[LINEAGE_REQUEST];
                if sent > 0 {
                    rec.record_hop(&links[i], start.saturating_sub(sent));
                }
                if req.seq < held.seq() {
                    // A request sent again after a restart, for a frame every stage is
                    // past: nobody waits for its answer.
                    stale += 1;
                    continue;
                }
                // Frames come in order and requests never go back in time: keep the
                // newest frame only.
                while held.seq() < req.seq {
                    drop(held);
                    let Some((f, _)) =
                        ctx.next(&frames, &w_frames, &format!("frame {}", req.seq))?
                    else {
                        break 'serve;
                    };
                    rec.count_received(1);
                    held = f;
                }
                let header = pw.warp_into(sfis[i], &req, &held, &mut out.values)?;
                out.header = header;
                patches.send(*out)?;
                rec.record(
                    "request",
                    req.seq,
                    start.saturating_sub(t_wait),
                    start,
                    monotonic_ns(),
                );
            }
        }
        if any {
            continue;
        }
        let pending = || {
            for (_, sub) in &requests {
                if sub.pending()? {
                    return Ok(true);
                }
            }
            Ok(false)
        };
        if spin(ctx.spin, pending)? {
            continue;
        }
        match ctx.park(&w_req)? {
            Wake::Ready(_) | Wake::Deadline => {}
            Wake::Recovery => ctx.on_recovery()?,
            Wake::Shutdown(ShutdownReason::Requested) => break,
            Wake::Shutdown(reason) => {
                return Err(ProcessError::Interrupted {
                    reason,
                    what: "a patch request".into(),
                })
            }
        }
    }
    if stale > 0 {
        println!(
            "dropped {stale} request(s) for frames already closed (sent again after a restart)"
        );
    }
    Ok(rec)
}

// ---------------------------------------------------------------------------------------
// CCA stages
// ---------------------------------------------------------------------------------------

/// The frame service an unfused CCA stage trains from: the one feeding the patch-warp
/// its requests go to.
fn training_frames(ctx: &Ctx<'_>) -> Result<FrameSubscriber, ProcessError> {
    for l in ctx.graph.links_from(ctx.name(), "requests") {
        if let Some(f) = ctx.graph.links_to(&l.to.stage, "frames").next() {
            return ctx.frame_subscriber_of(&f.from.stage, &f.from.port);
        }
    }
    Err(StageError::Protocol(
        "cannot find frame 0 to train on: link `requests` to a patch-warp stage whose `frames` is linked"
            .into(),
    )
    .into())
}

fn cca(ctx: &Ctx<'_>, mut rec: Recorder, fused: bool) -> Result<Recorder, ProcessError> {
    let k = sfi_of_kind(ctx.stage.kind_name()).unwrap_or(0);
    let (states, state_link) = ctx.linked::<StateMsg>("state")?;
    let references = ctx.subscriber::<RefUpdateMsg>("reference")?;
    let frames = if fused {
        Some(ctx.frames("frames")?)
    } else {
        None
    };
    // A restarted stage that kept its training (or that frame 0 had no face) needs no
    // frame 0.
    let trained_file = ctx
        .run_dir
        .as_ref()
        .map(|d| recovery::trained_path(d, ctx.name()));
    let kept = match (&trained_file, ctx.kept_person()?) {
        (Some(path), Some(f0)) if path.is_file() || f0.person.is_none() => Some((path.clone(), f0)),
        _ => None,
    };
    let training = if fused || kept.is_some() {
        None
    } else {
        Some(training_frames(ctx)?)
    };
    let patches = if fused {
        None
    } else {
        Some(ctx.linked::<PatchMsg>("patches")?.0)
    };
    let out = ctx.publisher_keeping::<StateMsg>("state", 1)?;
    let requests = if fused {
        None
    } else {
        Some(ctx.publisher_keeping::<StateMsg>("requests", 1)?)
    };
    let w_state = Waiter::new()?;
    let _s1 = w_state.watch(&states)?;
    let _s2 = w_state.watch_shutdown(ctx.node)?;
    let _s3 = w_state.watch_recovery(ctx.node)?;
    let w_ref = Waiter::new()?;
    let _r1 = references.as_ref().map(|r| w_ref.watch(r)).transpose()?;
    let _r2 = w_ref.watch_shutdown(ctx.node)?;
    let _r3 = w_ref.watch_recovery(ctx.node)?;
    let w_frames = Waiter::new()?;
    let _f1 = frames.as_ref().map(|f| w_frames.watch(f)).transpose()?;
    let _f2 = w_frames.watch_shutdown(ctx.node)?;
    let _f3 = w_frames.watch_recovery(ctx.node)?;
    let w_train = Waiter::new()?;
    let t1 = training.as_ref().map(|f| w_train.watch(f)).transpose()?;
    let t2 = w_train.watch_shutdown(ctx.node)?;
    let t3 = w_train.watch_recovery(ctx.node)?;
    let w_patch = Waiter::new()?;
    let _p1 = patches.as_ref().map(|p| w_patch.watch(p)).transpose()?;
    let _p2 = w_patch.watch_shutdown(ctx.node)?;
    let _p3 = w_patch.watch_recovery(ctx.node)?;
    ctx.ready();

    let mut held = None;
    let config = ctx.config();
    let acquisitions = ctx.acquisitions();
    let (mut stage, model) = match kept {
        Some((path, f0)) => match &f0.person {
            Some(person) => {
                println!("rejoining with the SFI trained by the earlier process");
                let s = CcaStage::rejoin(k, person, config.clone(), &path, ctx.run.0)?;
                (Some(s), f0.model)
            }
            None => {
                println!("rejoining: frame 0 had no face, the tracker comes with the states");
                (None, f0.model)
            }
        },
        None => {
            // Frame 0 (a restarted process waits for it: the capture keeps it in flight
            // until frame 1 is finished).
            let input = match (&frames, &training) {
                (Some(f), _) => Some((f, &w_frames)),
                (None, Some(t)) => Some((t, &w_train)),
                (None, None) => None,
            };
            let Some((input, waiter)) = input else {
                return Ok(rec);
            };
            let Some(frame0) = ctx.frame0(input, waiter, &mut rec)? else {
                return Ok(rec);
            };
            let f0 = ctx.person(&frame0)?;
            let stage = match &f0.person {
                Some(person) => {
                    let view0 = frame0.checked_view().map_err(StageError::from)?;
                    let mut stage = match str_of(&ctx.stage.params, "trained") {
                        Some(path) => {
                            CcaStage::load(k, person, config.clone(), Path::new(path), ctx.run.0)?
                        }
                        None => CcaStage::train(k, person, &view0, config.clone(), ctx.run.0)?,
                    };
                    if let Some(path) = trained_file.as_ref().filter(|_| ctx.restartable()) {
                        stage.save(path)?;
                    }
                    if ctx.restart > 0 {
                        stage.set_rejoining();
                    }
                    Some(stage)
                }
                None => None,
            };
            // An unfused stage needed frame 0 only: stop reading frames.
            if fused {
                held = Some(frame0);
            }
            (stage, f0.model)
        }
    };
    drop((t1, t2, t3));
    drop(training);
    while let Some((state, wait_ns)) = ctx.next(&states, &w_state, "a state")? {
        rec.count_received(1);
        // A state sent again after a restart, already handled.
        if stage.as_ref().is_some_and(|s| s.is_stale(state.seq)) {
            continue;
        }
        // The state's tracker: a face reference-update found again, or the first face.
        let was = stage.as_ref().map(CcaStage::epoch);
        let stage = CcaStage::follow(
            &mut stage,
            k,
            &state,
            acquisitions.as_deref(),
            &model,
            &config,
            ctx.run.0,
            ctx.restart > 0,
        )?;
        if was != Some(state.epoch) {
            println!(
                "frame {}: tracking with tracker {} (trained by reference-update on frame {})",
                state.seq,
                state.epoch,
                state.seq.saturating_sub(1)
            );
        }
        if let Some(h) = hop_ns(&state.lineage) {
            rec.record_hop(&state_link, h);
        }
        while let Some(seq) = stage.reference_needed(state.seq) {
            match &references {
                Some(r) => {
                    let (m, _) = must(
                        ctx.next(r, &w_ref, &format!("the reference update of frame {seq}"))?,
                        "a reference update",
                    )?;
                    rec.count_received(1);
                    // Every CCA stage sees every SFI's update: apply only its own, once.
                    if m.header.sfi as usize == k && !stage.has_reference(m.header.seq) {
                        stage
                            .on_reference_parts(&m.header, m.values().map_err(StageError::from)?)?;
                    }
                }
                None => {
                    // Without a reference link the frame-0 reference is kept.
                    let header = super::messages::RefUpdateHeader {
                        run_id: state.run_id,
                        seq,
                        sfi: k as u32,
                        len: 0,
                        alpha: 1.0,
                        _pad: 0,
                    };
                    stage.on_reference_parts(&header, &[])?;
                }
            }
        }
        // A rejoining stage may learn only now that the frame is closed.
        if stage.is_stale(state.seq) {
            continue;
        }
        let start = monotonic_ns();
        let result = if let Some(frames) = &frames {
            while held.as_ref().is_none_or(|f| f.seq() < state.seq) {
                // Return the old sample before taking the next.
                drop(held.take());
                let (f, _) = must(
                    ctx.next(frames, &w_frames, &format!("frame {}", state.seq))?,
                    "a frame",
                )?;
                rec.count_received(1);
                held = Some(f);
            }
            let frame = held.as_ref().ok_or_else(|| {
                StageError::Protocol(format!("frame {} did not arrive", state.seq))
            })?;
            stage.on_state_fused(state, frame)?
        } else {
            let (patches, requests) = match (&patches, &requests) {
                (Some(p), Some(r)) => (p, r),
                _ => unreachable!("unfused stages have both ports"),
            };
            let rec_ref = &mut rec;
            stage.on_state_with(state, |mut req| {
                req.lineage[LINEAGE_REQUEST] = monotonic_ns();
                let (seq, iter) = (req.seq, req.stage_iter);
                requests
                    .send(req)
                    .map_err(|e| StageError::Protocol(e.to_string()))?;
                loop {
                    let got = ctx
                        .next_soon(patches, &w_patch, "a patch")
                        .map_err(|e| StageError::Protocol(e.to_string()))?;
                    let (p, _) = got.ok_or_else(|| {
                        StageError::Protocol("the run ended while a patch was expected".into())
                    })?;
                    rec_ref.count_received(1);
                    // Every CCA stage sees every patch: skip the other SFIs', and answers
                    // to requests sent again after a restart.
                    if p.header.sfi as usize == k
                        && p.header.seq == seq
                        && p.header.stage_iter == iter
                    {
                        return Ok(Box::new(p));
                    }
                }
            })?
        };
        if state.b.iter().all(|v| v.is_finite()) && !result.b.iter().all(|v| v.is_finite()) {
            // This stage's correction broke the state: the frame will be lost.
            if rec.count_health("non-finite state") == 1 {
                eprintln!(
                    "warning: frame {}: this stage's correction is not finite; reference-update \
                     marks the frame lost and the next one starts from the last good state",
                    state.seq
                );
            }
        }
        out.send(result)?;
        rec.record("state", state.seq, wait_ns, start, monotonic_ns());
    }
    Ok(rec)
}

// ---------------------------------------------------------------------------------------
// reference-update
// ---------------------------------------------------------------------------------------

fn reference_update(ctx: &Ctx<'_>, mut rec: Recorder) -> Result<Recorder, ProcessError> {
    let frames = ctx.frames("frames")?;
    let (states, state_link) = ctx.linked::<StateMsg>("state")?;
    let keep = ctx.keep_finals();
    let seeds = ctx.publisher_keeping::<StateMsg>("state", 1)?;
    let finals = ctx.publisher_keeping::<FinalStateMsg>("final", keep)?;
    let refs = ctx.publisher_keeping::<RefUpdateMsg>("reference", super::messages::N_SFI)?;
    // The drift correction, its checks made by a `landmarks` stage.
    let correction = super::landmarks::correction_of(ctx.graph, ctx.name())?;
    let checks = match &correction {
        Some(_) => Some(
            ctx.publisher_keeping::<super::messages::CheckMsg>("checks", super::host::CHECKS_KEPT)?,
        ),
        None => None,
    };
    let observations = ctx.subscriber::<super::messages::ObservationMsg>("observations")?;
    let w_obs = Waiter::new()?;
    let _o1 = observations.as_ref().map(|o| w_obs.watch(o)).transpose()?;
    let _o2 = w_obs.watch_shutdown(ctx.node)?;
    let _o3 = w_obs.watch_recovery(ctx.node)?;
    let w_frames = Waiter::new()?;
    let _f1 = w_frames.watch(&frames)?;
    let _f2 = w_frames.watch_shutdown(ctx.node)?;
    let _f3 = w_frames.watch_recovery(ctx.node)?;
    let w_state = Waiter::new()?;
    let _s1 = w_state.watch(&states)?;
    let _s2 = w_state.watch_shutdown(ctx.node)?;
    let _s3 = w_state.watch_recovery(ctx.node)?;
    ctx.ready();

    let config = ctx.config();
    let ckpt_path = ctx
        .run_dir
        .as_ref()
        .filter(|_| ctx.restartable())
        .map(|d| recovery::checkpoint_path(d, ctx.name()));
    let kept = match (&ckpt_path, ctx.restart > 0) {
        (Some(path), true) => match (Checkpoint::read(path)?, ctx.kept_person()?) {
            (Some((_, bytes)), Some(f0)) => {
                Some((recovery::ReferenceCheckpoint::decode(&bytes, path)?, f0))
            }
            _ => None,
        },
        _ => None,
    };
    let acquisitions = ctx.acquisitions();
    let opts = SessionOptions {
        reacquire: reacquire_param(ctx.stage),
        ..SessionOptions::default()
    };
    let new_ru = |f0: &Frame0Person| {
        let mut ru = match &correction {
            None => ReferenceUpdate::new(
                &f0.model,
                f0.camera(),
                config.clone(),
                opts.clone(),
                ctx.run.0,
            ),
            Some(c) => ReferenceUpdate::with_checks(
                &f0.model,
                f0.camera(),
                config.clone(),
                opts.clone(),
                c.clone(),
                ctx.run.0,
            ),
        };
        if let Some(a) = &acquisitions {
            ru = ru.with_acquisitions(a.clone());
        }
        ru
    };
    // Opened once the frame size is known: room for the references, `keep` finals and
    // the cut detector's frame.
    let open_ckpt = |f0: &Frame0Person| -> Result<Option<Checkpoint>, ProcessError> {
        ckpt_path
            .as_deref()
            .map(|path| {
                let lens = ReferenceUpdate::reference_lens(&f0.model, &config)?;
                let thumb =
                    crate::track::health::CutDetector::new(SessionOptions::default().health.cut)
                        .thumb_len(f0.width, f0.height);
                let checks = correction
                    .as_ref()
                    .map(|c| recovery::ReferenceCheckpoint::checks_in_flight(c.delay));
                Ok(Checkpoint::create(
                    path,
                    recovery::ReferenceCheckpoint::max_len(&lens, keep, thumb, checks),
                )?)
            })
            .transpose()
    };
    let mut ckpt: Option<Checkpoint>;
    let mut recent: VecDeque<FinalStateMsg> = VecDeque::with_capacity(keep + 1);
    let mut msg = RefUpdateMsg::zeroed();
    let send_refs = |refs_out: &[super::stages::RefUpdate],
                     msg: &mut RefUpdateMsg|
     -> Result<(), ProcessError> {
        for r in refs_out {
            msg.header = r.header;
            let n = r.data.len().min(msg.values.len());
            msg.values[..n].copy_from_slice(&r.data[..n]);
            refs.send(*msg)?;
        }
        Ok(())
    };
    let mut events = 0;
    let mut ru = match kept {
        Some((c, f0)) => {
            let mut ru = new_ru(&f0);
            // The tracker it followed: the initialisation's (the checkpoint's references
            // replace the frame-0 ones) or the one of the checkpoint's epoch.
            let tracker = match (c.session.tracking, c.session.epoch, &f0.person) {
                (false, _, _) => None,
                (true, 0, Some(person)) => {
                    let sfis = c
                        .references
                        .iter()
                        .enumerate()
                        .map(|(k, r)| {
                            Tracker::reference_sfi_from(&person.model, &config, k, r.clone())
                        })
                        .collect::<Result<Vec<_>, _>>()
                        .map_err(StageError::from)?;
                    Some(
                        person
                            .tracker(config.clone(), sfis)
                            .map_err(StageError::from)?,
                    )
                }
                (true, epoch, _) => {
                    let a = acquisitions.as_deref().ok_or_else(|| {
                        StageError::Protocol("no run folder to take the tracker from".into())
                    })?;
                    Some(a.fetch(&f0.model, epoch)?)
                }
            };
            ru.rejoin(&c, tracker)?;
            println!("rejoining after frame {} (checkpoint)", c.seq);
            ckpt = open_ckpt(&f0)?;
            // What the earlier process sent last may have died with it: send it again.
            if c.seq > 0 && c.session.tracking {
                let t = ru.session().tracker().expect("tracking");
                let again: Vec<_> = t
                    .sfis()
                    .iter()
                    .enumerate()
                    .map(|(k, sfi)| super::stages::RefUpdate {
                        header: super::messages::RefUpdateHeader {
                            run_id: ctx.run.0,
                            seq: c.seq,
                            sfi: k as u32,
                            len: sfi.x_ref.len() as u32,
                            alpha: config.alpha as f32,
                            _pad: 0,
                        },
                        data: sfi.x_ref.as_slice().into(),
                    })
                    .collect();
                send_refs(&again, &mut msg)?;
            }
            for f in &c.finals {
                finals.send(*f)?;
                recent.push_back(*f);
            }
            events = ru.session().events().len();
            ru
        }
        None => {
            let Some(frame0) = ctx.frame0(&frames, &w_frames, &mut rec)? else {
                return Ok(rec);
            };
            let f0 = ctx.person(&frame0)?;
            let view0 = frame0.checked_view().map_err(StageError::from)?;
            // The frame-0 references: those of the trained-model file the CCA stages
            // load, or computed from frame 0 as their training does.
            let tracker = match &f0.person {
                None => None,
                Some(person) => {
                    let sfis = match ctx.trained_file() {
                        Some(path) => crate::track::store::load(&person.model, &path)
                            .map_err(StageError::from)?
                            .sfis()
                            .to_vec(),
                        None => (0..config.sfis.len())
                            .map(|k| {
                                Tracker::reference_sfi(
                                    &person.model,
                                    &view0,
                                    &person.b0(),
                                    &person.init.shape_units,
                                    person.camera,
                                    config.clone(),
                                    k,
                                )
                            })
                            .collect::<Result<Vec<_>, _>>()
                            .map_err(StageError::from)?,
                    };
                    Some(
                        person
                            .tracker(config.clone(), sfis)
                            .map_err(StageError::from)?,
                    )
                }
            };
            let mut ru = new_ru(&f0);
            let out = ru.start(&frame0, tracker)?;
            events = log_events(&ru, events, &mut rec);
            health(&mut rec, &out.final_state);
            let f = out.final_state;
            recent.push_back(f);
            ckpt = open_ckpt(&f0)?;
            // Kept before it is sent: whatever was sent, a restart can send again.
            if let Some(c) = ckpt.as_mut() {
                c.write(0, &ru.checkpoint(recent.iter().copied().collect()).encode())?;
            }
            send_refs(&out.references, &mut msg)?;
            finals.send(f)?;
            ru
        }
    };
    loop {
        let Some((frame, wait_ns)) = ctx.next(&frames, &w_frames, "the next frame")? else {
            break;
        };
        rec.count_received(1);
        if frame.seq() <= ru.last_seq() {
            // Sent again after a restart: closed already.
            continue;
        }
        let step_start = monotonic_ns();
        let (out, start, wait_ns) = match ru.on_frame(&frame)? {
            FrameStep::Seed(seed) => {
                seeds.send(seed)?;
                let (state, state_wait_ns) = loop {
                    let (s, w) = must(
                        ctx.next(
                            &states,
                            &w_state,
                            &format!("the state of frame {}", frame.seq()),
                        )?,
                        "a state",
                    )?;
                    rec.count_received(1);
                    // A state of an earlier frame, sent again after a restart.
                    if s.seq >= frame.seq() {
                        break (s, w);
                    }
                };
                // The landmark checks' answers that came (taken at once: the queue stays
                // short whatever the delay), then those whose correction applies to the
                // next frame, waited for.
                if let Some(obs) = &observations {
                    while let Some(m) = obs.receive()? {
                        rec.count_received(1);
                        ru.on_observation(&m)?;
                    }
                }
                let mut check_wait_ns = 0;
                while let (Some(n), Some(obs)) = (ru.due_check(frame.seq()), &observations) {
                    let (m, w) = must(
                        ctx.next(obs, &w_obs, &format!("the landmark check of frame {n}"))?,
                        "a landmark check",
                    )?;
                    rec.count_received(1);
                    check_wait_ns += w;
                    ru.on_observation(&m)?;
                }
                // Service time: closing the frame (the CCA stages' work before is waited
                // for).
                let start = monotonic_ns();
                if let Some(h) = hop_ns(&state.lineage) {
                    rec.record_hop(&state_link, h);
                }
                (
                    ru.on_state(state, &frame)?,
                    start,
                    wait_ns + state_wait_ns + check_wait_ns,
                )
            }
            // No face followed: the frame was searched here.
            FrameStep::Closed(out) => (out, step_start, wait_ns),
        };
        events = log_events(&ru, events, &mut rec);
        health(&mut rec, &out.final_state);
        // The check goes out before the checkpoint that says it was asked for: a process
        // killed in between leaves a successor that closes the frame again and asks again
        // (the landmarks stage drops the repeat; its answer, sent again, is taken early).
        // The other way round, a successor would wait for the answer to a check never sent.
        if let (Some(c), Some(p)) = (out.check, &checks) {
            p.send(c)?;
        }
        if let Some(c) = ckpt.as_mut() {
            if recent.len() == keep {
                recent.pop_front();
            }
            recent.push_back(out.final_state);
            c.write(
                ru.last_seq(),
                &ru.checkpoint(recent.iter().copied().collect()).encode(),
            )?;
        }
        send_refs(&out.references, &mut msg)?;
        finals.send(out.final_state)?;
        rec.record("frame", frame.seq(), wait_ns, start, monotonic_ns());
    }
    Ok(rec)
}

/// Prints the session's events after the first `seen` (shot cuts, losses,
/// acquisitions) and counts them as health events; returns how many there are now.
fn log_events(ru: &ReferenceUpdate, seen: usize, rec: &mut Recorder) -> usize {
    use crate::app::session::Event;
    let all = ru.session().events();
    for e in all.iter().skip(seen) {
        match e {
            Event::Cut {
                frame,
                mean_abs_diff,
                hist_distance,
            } => {
                rec.count_health("shot cut");
                println!(
                    "frame {frame}: shot cut (mean abs diff {mean_abs_diff:.1}, histogram \
                     distance {hist_distance:.2})"
                );
            }
            Event::Lost { frame, reason } => {
                rec.count_health("track lost");
                println!("frame {frame}: track lost: {reason}");
            }
            Event::Corrected {
                frame,
                checked,
                action,
                disagreement,
            } => {
                rec.count_health("landmark correction");
                println!(
                    "frame {frame}: landmark check of frame {checked}: {action} (disagreement \
                     {:.1} % of the eye distance)",
                    disagreement * 100.0
                );
            }
            Event::Acquired {
                frame,
                status,
                face,
            } => {
                if *status != "init" || face.is_some() {
                    rec.count_health("face acquired by search");
                }
                match face {
                    Some(f) => println!(
                        "frame {frame}: face found at ({:.0}, {:.0}) {:.0}x{:.0}, tracker {} \
                         trained ({status})",
                        f[0],
                        f[1],
                        f[2],
                        f[3],
                        ru.session().epoch()
                    ),
                    None => println!("frame {frame}: tracking the initialisation's face"),
                }
            }
        }
    }
    all.len()
}

/// Counts the frames closed without a face (`lost`) as a health event.
fn health(rec: &mut Recorder, f: &FinalStateMsg) {
    if f.state.status().ok() == Some(crate::io::states_csv::Status::Lost) {
        rec.count_health("frame lost");
    }
}
