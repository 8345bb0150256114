//! The in-process runner: one thread per stage, one bounded crossbeam channel per input
//! port (capacity: the graph's derived buffer size of the feeding output), blocking
//! receives only.
//!
//! Start-up: the runner opens the capture, reads frame 0, and each CCA stage trains its
//! own SFI on it ([`CcaStage::train`], the three in parallel); with `init: auto` and no
//! face on frame 0 none does, and the stages take the first tracker reference-update
//! trains on a face it finds ([`MemAcquisitions`]). The capture keeps at most
//! `max_in_flight` frames ahead of the final states coming back on its `done` input, as
//! between processes. Then every stage runs until its primary input closes: the capture
//! closes once the input has ended and every frame came back, the
//! reference-update stage finds no next frame and stops seeding, and the closing
//! cascades around the loop to the sink. Every frame is accounted for: the run fails
//! unless the sink wrote exactly as many rows as the capture produced frames.
//!
//! In process, SFI-tagged messages (patches, reference updates) are delivered only to
//! the stage of their SFI, where over shared memory every subscriber would see them and
//! filter; a request carries its SFI beside the state.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use crossbeam_channel::{bounded, Receiver, Sender};
use thiserror::Error;

use super::messages::{monotonic_ns, FinalStateMsg, StateMsg, LINEAGE_CAPTURE, LINEAGE_FINAL};
use super::process::spin_for;
use super::profile::{Recorder, RunProfile};
use super::sink::SinkStage;
use super::stages::{
    sfi_of_kind, Capture, CcaStage, FrameRef, FrameStep, MemAcquisitions, Pacing, Patch, PatchWarp,
    Person, RefUpdate, ReferenceUpdate, StageError,
};
use crate::app::initialise::{initialise, InitSource, InitialiseError};
use crate::app::session::SessionOptions;
use crate::graph::{StageSource, ValidGraph, Value};
use crate::io::init::{Init, InitError};
use crate::model::{FaceModel, ModelError};
use crate::track::TrackerConfig;

// The chain stages' thread loops.
mod bodies;
use bodies::{capture_body, cca_body, patch_warp_body, reference_update_body, Follow};
// The run: the graph checked, frame 0 read and trained on, the threads wired and run,
// the report gathered.
mod run;
pub use run::run_in_process;

/// Errors of an in-process run; each names the stage.
#[derive(Debug, Error)]
pub enum PipelineError {
    /// A stage's init file does not exist.
    #[error("stage `{stage}`: init file `{}` does not exist (parameter `init`)", path.display())]
    InitMissing {
        /// The stage.
        stage: String,
        /// The path given.
        path: PathBuf,
    },
    /// The state of frame 0 could not be found.
    #[error("stage `{stage}`: {source}")]
    Initialise {
        /// The stage.
        stage: String,
        /// Why (boxed: the error is large).
        #[source]
        source: Box<InitialiseError>,
    },
    /// A stage's init file could not be read.
    #[error("stage `{stage}`: {source}")]
    Init {
        /// The stage.
        stage: String,
        /// The init error (names the file).
        #[source]
        source: InitError,
    },
    /// A stage's model file could not be loaded.
    #[error("stage `{stage}`: {source}")]
    Model {
        /// The stage.
        stage: String,
        /// The model error.
        #[source]
        source: ModelError,
    },
    /// A stage failed.
    #[error("stage `{stage}`: {source}")]
    Stage {
        /// The stage.
        stage: String,
        /// What failed.
        #[source]
        source: StageError,
    },
    /// The graph has something the in-process runner cannot run.
    #[error("stage `{stage}`: {reason}")]
    Unsupported {
        /// The stage.
        stage: String,
        /// Why.
        reason: String,
    },
    /// A stage's peer went away while a message was still expected.
    #[error(
        "stage `{stage}`: `{port}` closed while a message was expected (another stage stopped)"
    )]
    Disconnected {
        /// The stage.
        stage: String,
        /// The port.
        port: String,
    },
    /// A stage thread panicked.
    #[error("stage `{stage}` panicked")]
    Panicked {
        /// The stage.
        stage: String,
    },
    /// Frames went missing between capture and sink.
    #[error("{frames_in} frames captured but {frames_out} written")]
    Unaccounted {
        /// Frames produced by the capture.
        frames_in: u64,
        /// Rows written by the sink.
        frames_out: u64,
    },
}

/// Options of [`run_in_process`].
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Also send every final state here (a custom subscriber of `sink.final`); a
    /// receiver that goes away is ignored.
    pub final_subscriber: Option<Sender<FinalStateMsg>>,
    /// Write the run's profile here: `report.json` and `trace.json`, the schema of a
    /// multi-process run's ([`RunProfile::write`]; `facetrack run --in-process --profile
    /// DIR`). In process the waits, the links' hop times, the messages received and the
    /// CPU time are not measured (zero, none, `null`).
    pub profile_dir: Option<PathBuf>,
}

/// Counts and service times of one stage.
#[derive(Debug, Clone, PartialEq)]
pub struct StageReport {
    /// Stage name.
    pub name: String,
    /// Kind.
    pub kind: String,
    /// Messages handled (capture: frames produced, frame 0 included; CCA stages: states;
    /// reference-update: frames; patch-warp: requests; sink: rows; other hosted stages:
    /// every message).
    pub messages: u64,
    /// Median service time per message, microseconds (from all inputs ready to all
    /// outputs sent; an unfused CCA stage includes its patch round trips).
    pub p50_us: f64,
    /// 99th percentile service time, microseconds.
    pub p99_us: f64,
}

/// What a run did.
#[derive(Debug, Clone, PartialEq)]
pub struct RunReport {
    /// Frames produced by the capture (frame 0 included).
    pub frames_in: u64,
    /// Rows written by the sink.
    pub frames_out: u64,
    /// Frames tracked as lost.
    pub lost: u64,
    /// Where states.csv was written.
    pub states_csv: PathBuf,
    /// Training time, seconds (the three SFIs in parallel).
    pub train_s: f64,
    /// Tracking wall time, seconds (threads started to all joined).
    pub track_s: f64,
    /// Median capture-to-final latency of the tracked frames, microseconds.
    pub latency_p50_us: f64,
    /// 99th percentile capture-to-final latency of the tracked frames, microseconds.
    pub latency_p99_us: f64,
    /// Per stage, in graph order.
    pub stages: Vec<StageReport>,
    /// The run's profile (every stage's [`Recorder`], as between processes).
    pub profile: RunProfile,
}

impl RunReport {
    /// A plain-text table of the per-stage counts and service times.
    pub fn format_table(&self) -> String {
        let mut s = format!(
            "{:<20} {:<22} {:>8} {:>10} {:>10}\n",
            "stage", "kind", "messages", "p50 µs", "p99 µs"
        );
        for r in &self.stages {
            s += &format!(
                "{:<20} {:<22} {:>8} {:>10.1} {:>10.1}\n",
                r.name, r.kind, r.messages, r.p50_us, r.p99_us
            );
        }
        s += &format!(
            "frames in {}, out {} ({} lost); training {:.3} s, tracking {:.3} s \
             ({:.2} ms/frame), capture-to-final p50 {:.0} µs\n",
            self.frames_in,
            self.frames_out,
            self.lost,
            self.train_s,
            self.track_s,
            1e3 * self.track_s / (self.frames_in.saturating_sub(1).max(1)) as f64,
            self.latency_p50_us
        );
        s
    }
}

/// What travels on an in-process channel.
#[derive(Debug, Clone)]
pub(super) enum Msg {
    Frame(FrameRef),
    State(StateMsg),
    Request { sfi: usize, state: StateMsg },
    Patch(Patch),
    Ref(RefUpdate),
    Final(Box<FinalStateMsg>),
    Check(super::messages::CheckMsg),
    Observation(super::messages::ObservationMsg),
    End(super::messages::EndMsg),
}

impl Msg {
    /// The lineage stamps of a state or final state (their last one is the send's).
    fn lineage(&self) -> Option<&[u64; super::messages::N_LINEAGE]> {
        match self {
            Msg::State(s) => Some(&s.lineage),
            Msg::Final(f) => Some(&f.state.lineage),
            _ => None,
        }
    }

    fn sfi(&self) -> Option<usize> {
        match self {
            Msg::Patch(p) => Some(p.header.sfi as usize),
            Msg::Ref(r) => Some(r.header.sfi as usize),
            _ => None,
        }
    }
}

/// One link's sending end, with the SFI of the stage it feeds.
#[derive(Debug, Clone)]
struct Out {
    target_sfi: Option<usize>,
    tx: Sender<Msg>,
}

/// The ports of one stage thread.
#[derive(Debug, Default)]
pub(super) struct Ports {
    pub(super) stage: String,
    inputs: HashMap<String, Receiver<Msg>>,
    outputs: HashMap<String, Vec<Out>>,
    /// The name of the link(s) into each input port, for the profile's hop latencies
    /// (`from.port -> to.port`, as between processes).
    links: HashMap<String, Arc<str>>,
}

impl Ports {
    /// The receiving end of input `port`, if linked (taken: once).
    pub(super) fn take_receiver(&mut self, port: &str) -> Option<Receiver<Msg>> {
        self.inputs.remove(port)
    }

    /// The name of the link(s) into input `port`.
    pub(super) fn link_name(&self, port: &str) -> Arc<str> {
        self.links
            .get(port)
            .cloned()
            .unwrap_or_else(|| format!("? -> {}.{port}", self.stage).into())
    }

    fn input(&mut self, port: &str) -> Option<Inbox> {
        let link = self.link_name(port);
        self.inputs.remove(port).map(|rx| Inbox {
            stage: self.stage.clone(),
            port: port.to_string(),
            link,
            rx,
            held: std::collections::VecDeque::new(),
            keep: 1,
            ended: false,
        })
    }

    /// The links `msg` goes to from output `port` (SFI-tagged messages only to their
    /// SFI's stage).
    fn links_for<'a>(&'a self, port: &str, msg: &Msg) -> impl Iterator<Item = &'a Out> + 'a {
        let sfi = msg.sfi();
        self.outputs
            .get(port)
            .map(Vec::as_slice)
            .unwrap_or(&[])
            .iter()
            .filter(move |o| sfi.is_none() || o.target_sfi.is_none() || sfi == o.target_sfi)
    }

    /// Sends to every link of `port` (SFI-tagged messages only to their SFI's stage).
    pub(super) fn send(&self, port: &str, msg: Msg) -> Result<(), PipelineError> {
        for o in self.links_for(port, &msg) {
            o.tx.send(msg.clone())
                .map_err(|_| PipelineError::Disconnected {
                    stage: self.stage.clone(),
                    port: port.to_string(),
                })?;
        }
        Ok(())
    }

    /// [`Ports::send`] to every link whose receiving stage has not ended (the hosted
    /// stages' outputs: between processes a message no subscriber takes is not an error
    /// either).
    pub(super) fn send_to_live(&self, port: &str, msg: Msg) {
        for o in self.links_for(port, &msg) {
            let _ = o.tx.send(msg.clone());
        }
    }
}

/// A receiving end; for frames it keeps the last `keep` received.
struct Inbox {
    stage: String,
    port: String,
    /// The link(s) into it, for hop latencies.
    link: Arc<str>,
    rx: Receiver<Msg>,
    held: std::collections::VecDeque<FrameRef>,
    keep: usize,
    /// Every sender is gone (frames taken by [`recv_keeping_frames`]).
    ended: bool,
}

impl Inbox {
    fn protocol(&self, what: String) -> PipelineError {
        PipelineError::Stage {
            stage: self.stage.clone(),
            source: StageError::Protocol(format!("`{}`: {what}", self.port)),
        }
    }

    fn closed(&self) -> PipelineError {
        PipelineError::Disconnected {
            stage: self.stage.clone(),
            port: self.port.clone(),
        }
    }

    /// The next message; `None` when every sender is gone.
    fn recv(&self) -> Option<Msg> {
        let m = metered_wait(|| self.rx.recv().ok());
        meter_message(m.as_ref(), &self.link);
        m
    }

    /// [`Inbox::recv`] for a message due within microseconds (a patch after its
    /// request): polls the channel for at most `spin`, yielding the core between polls,
    /// before it blocks (the in-process half of [`crate::graph::Waiting`]).
    fn recv_soon(&self, spin: std::time::Duration) -> Option<Msg> {
        let m = metered_wait(|| {
            spin_for(spin, || match self.rx.try_recv() {
                Ok(m) => Some(Some(m)),
                Err(crossbeam_channel::TryRecvError::Empty) => None,
                Err(crossbeam_channel::TryRecvError::Disconnected) => Some(None),
            })
            .unwrap_or_else(|| self.rx.recv().ok())
        });
        meter_message(m.as_ref(), &self.link);
        m
    }

    /// The next message if one is queued.
    fn try_recv(&self) -> Option<Msg> {
        let m = self.rx.try_recv().ok();
        meter_message(m.as_ref(), &self.link);
        m
    }

    /// Takes a message received on this frames input (`None`: every sender is gone):
    /// meters it and holds its frame; anything else than a frame is an error.
    fn take_frame(&mut self, m: Option<Msg>) -> Result<(), PipelineError> {
        meter_message(m.as_ref(), &self.link);
        match m {
            Some(Msg::Frame(f)) => self.hold(f),
            Some(other) => return Err(self.protocol(format!("unexpected {other:?}"))),
            None => self.ended = true,
        }
        Ok(())
    }

    /// Keeps frame `f`, dropping the oldest beyond `keep`.
    fn hold(&mut self, f: FrameRef) {
        self.held.push_back(f);
        while self.held.len() > self.keep.max(1) {
            self.held.pop_front();
        }
    }

    /// Frame `seq`, skipping older frames; `None` when the input ended first.
    fn frame(&mut self, seq: u64) -> Result<Option<FrameRef>, PipelineError> {
        loop {
            if let Some(f) = self.held.iter().find(|f| f.header.seq == seq) {
                return Ok(Some(f.clone()));
            }
            if let Some(f) = self.held.back().filter(|f| f.header.seq > seq) {
                return Err(self.protocol(format!(
                    "frame {seq} wanted, frame {} already received",
                    f.header.seq
                )));
            }
            match self.recv() {
                Some(Msg::Frame(f)) => self.hold(f),
                Some(other) => return Err(self.protocol(format!("unexpected {other:?}"))),
                None => return Ok(None),
            }
        }
    }

    /// The next frame after the held ones; `None` at the end of the input.
    fn next_frame(&mut self) -> Result<Option<FrameRef>, PipelineError> {
        match self.recv() {
            Some(Msg::Frame(f)) => {
                self.hold(f.clone());
                Ok(Some(f))
            }
            Some(other) => Err(self.protocol(format!("unexpected {other:?}"))),
            None => Ok(None),
        }
    }
}

/// What [`recv_or_frame`] got.
#[allow(clippy::large_enum_variant)] // a message goes by value, as on the channels
enum Came {
    /// The next message of the primary input (`None`: it is closed).
    Primary(Option<Msg>),
    /// The next frame, which came first (held by the frames input).
    Frame(FrameRef),
}

/// The next message of `primary`, or the next frame of `frames` if it comes first (the
/// primary's is taken first when both are there): reference-update waiting for a state
/// summarises the next frame meanwhile.
fn recv_or_frame(primary: &Inbox, frames: &mut Inbox) -> Result<Came, PipelineError> {
    loop {
        if frames.ended {
            return Ok(Came::Primary(primary.recv()));
        }
        match primary.rx.try_recv() {
            Ok(m) => {
                meter_message(Some(&m), &primary.link);
                return Ok(Came::Primary(Some(m)));
            }
            Err(crossbeam_channel::TryRecvError::Disconnected) => return Ok(Came::Primary(None)),
            Err(crossbeam_channel::TryRecvError::Empty) => {}
        }
        let mut sel = crossbeam_channel::Select::new();
        let on_primary = sel.recv(&primary.rx);
        sel.recv(&frames.rx);
        let op = metered_wait(|| sel.select());
        if op.index() == on_primary {
            let m = op.recv(&primary.rx).ok();
            meter_message(m.as_ref(), &primary.link);
            return Ok(Came::Primary(m));
        }
        match op.recv(&frames.rx).ok() {
            Some(Msg::Frame(f)) => {
                frames.take_frame(Some(Msg::Frame(f.clone())))?;
                return Ok(Came::Frame(f));
            }
            // The end of the frames (then only the primary is waited for), or an error.
            other => frames.take_frame(other)?,
        }
    }
}

/// The next message of `primary` (`None` once it is closed). Meanwhile the frames that
/// arrive on `frames` are taken and held (the newest `keep`): a stage that needs only
/// some frames (patch-warp and the fused CCA stages skip those reference-update
/// searches without tracking) never leaves the capture blocked on a full channel.
/// `spin`: how long to poll both before blocking ([`Inbox::recv_soon`]), for a stage
/// whose next message is due within microseconds (patch-warp's next request).
fn recv_keeping_frames(
    primary: &Inbox,
    frames: Option<&mut Inbox>,
    spin: std::time::Duration,
) -> Result<Option<Msg>, PipelineError> {
    let Some(frames) = frames else {
        return Ok(primary.recv_soon(spin));
    };
    let polled = metered_wait(|| {
        spin_for(spin, || {
            match primary.rx.try_recv() {
                Ok(m) => {
                    meter_message(Some(&m), &primary.link);
                    return Some(Ok(Some(m)));
                }
                Err(crossbeam_channel::TryRecvError::Disconnected) => return Some(Ok(None)),
                Err(crossbeam_channel::TryRecvError::Empty) => {}
            }
            if !frames.ended {
                match frames.rx.try_recv() {
                    Ok(m) => {
                        if let Err(e) = frames.take_frame(Some(m)) {
                            return Some(Err(e));
                        }
                    }
                    Err(crossbeam_channel::TryRecvError::Disconnected) => frames.ended = true,
                    Err(crossbeam_channel::TryRecvError::Empty) => {}
                }
            }
            None
        })
    });
    if let Some(got) = polled {
        return got;
    }
    loop {
        if frames.ended {
            return Ok(primary.recv());
        }
        let mut sel = crossbeam_channel::Select::new();
        let a = sel.recv(&primary.rx);
        let _b = sel.recv(&frames.rx);
        let op = metered_wait(|| sel.select());
        if op.index() == a {
            let m = op.recv(&primary.rx).ok();
            meter_message(m.as_ref(), &primary.link);
            return Ok(m);
        }
        frames.take_frame(op.recv(&frames.rx).ok())?;
    }
}

/// What a stage thread has waited for and received on its inputs since its last
/// recorded message ([`Stats::record`] takes it): the in-process counterpart of a stage
/// process's waits on its WaitSet and its received messages. Each stage is one thread,
/// so a thread-local is the stage's own.
#[derive(Debug, Default)]
struct InputMeter {
    waited_ns: u64,
    received: u64,
    /// The hop latencies of the states and final states received: the receive time
    /// minus the sender's last lineage stamp, per link (as between processes).
    hops: Vec<(Arc<str>, u64)>,
}

thread_local! {
    static INPUT_METER: std::cell::RefCell<InputMeter> = std::cell::RefCell::default();
}

/// Runs the blocking `wait`, adding the time it took to this thread's waits.
pub(super) fn metered_wait<T>(wait: impl FnOnce() -> T) -> T {
    let t = monotonic_ns();
    let r = wait();
    let dt = monotonic_ns().saturating_sub(t);
    INPUT_METER.with(|m| {
        let mut v = m.borrow_mut();
        v.waited_ns = v.waited_ns.saturating_add(dt);
    });
    r
}

/// Counts message `m` received by this thread on `link` (if there is one), with its
/// hop latency when it carries lineage stamps.
pub(super) fn meter_message(m: Option<&Msg>, link: &Arc<str>) {
    let Some(m) = m else { return };
    let hop = m.lineage().and_then(super::process::hop_ns);
    INPUT_METER.with(|meter| {
        let mut v = meter.borrow_mut();
        v.received += 1;
        if let Some(h) = hop {
            v.hops.push((link.clone(), h));
        }
    });
}

/// What this thread's meter gathered since the last call, which clears it.
fn take_meter() -> InputMeter {
    INPUT_METER.with(|m| std::mem::take(&mut *m.borrow_mut()))
}

/// This thread's CPU time, ns (`CLOCK_THREAD_CPUTIME_ID`).
fn thread_cpu_ns() -> Option<u64> {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes the timespec it is given and nothing else.
    let r = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    (r == 0).then(|| ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64)
}

/// What a stage thread measures: its [`Recorder`] (the metrics of a stage process, from
/// which `--profile` writes the same report), and reference-update's latencies and losses
/// for the [`RunReport`].
#[derive(Debug)]
pub(super) struct Stats {
    pub(super) rec: Recorder,
    latencies: Vec<u64>,
    lost: u64,
    /// The thread's CPU time when it ended.
    cpu_ns: Option<u64>,
}

impl Stats {
    fn new(stage: &str, kind: &str, precision: u8, trace: bool) -> Result<Self, PipelineError> {
        Ok(Self {
            rec: Recorder::new(stage, kind, precision, trace).map_err(|e| {
                PipelineError::Stage {
                    stage: stage.to_string(),
                    source: StageError::Protocol(format!("its profile: {e}")),
                }
            })?,
            latencies: Vec::new(),
            lost: 0,
            cpu_ns: None,
        })
    }

    /// One message handled, `label` (as between processes: `"frame"`, `"state"`, …) of
    /// frame `seq`, from `start_ns` ([`monotonic_ns`]) to now; with it, the thread's
    /// waits and received messages since the last one.
    pub(super) fn record(&mut self, label: &'static str, seq: u64, start_ns: u64) {
        self.record_span(label, seq, start_ns, monotonic_ns());
    }

    /// [`Stats::record`] of a service that ended at `end_ns`.
    pub(super) fn record_span(
        &mut self,
        label: &'static str,
        seq: u64,
        start_ns: u64,
        end_ns: u64,
    ) {
        let m = take_meter();
        self.rec.count_received(m.received);
        for (link, ns) in &m.hops {
            self.rec.record_hop(link, *ns);
        }
        self.rec.record(label, seq, m.waited_ns, start_ns, end_ns);
    }
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn stage_err(stage: &str) -> impl FnOnce(StageError) -> PipelineError + '_ {
    move |source| PipelineError::Stage {
        stage: stage.to_string(),
        source,
    }
}

fn required_input(ports: &mut Ports, port: &str) -> Result<Inbox, PipelineError> {
    ports.input(port).ok_or_else(|| PipelineError::Unsupported {
        stage: ports.stage.clone(),
        reason: format!("input `{port}` must be linked to run in process"),
    })
}

pub(crate) fn str_param<'a>(params: &'a BTreeMap<String, Value>, name: &str) -> Option<&'a str> {
    params.get(name).and_then(Value::as_str)
}

/// The body of one stage thread: it measures into the [`Stats`] it is given and returns
/// them.
pub(super) type Body = Box<dyn FnOnce(Ports, Stats) -> Result<Stats, PipelineError> + Send>;

/// Loads the model of a stage (`model` parameter, or the default search).
pub(crate) fn stage_model(
    stage: &str,
    params: &BTreeMap<String, Value>,
    cache: &mut HashMap<Option<String>, FaceModel>,
) -> Result<FaceModel, PipelineError> {
    let key = str_param(params, "model").map(str::to_string);
    if let Some(m) = cache.get(&key) {
        return Ok(m.clone());
    }
    let m = FaceModel::load_default(key.as_deref().map(Path::new)).map_err(|source| {
        PipelineError::Model {
            stage: stage.to_string(),
            source,
        }
    })?;
    cache.insert(key, m.clone());
    Ok(m)
}

/// The `init` of a CCA stage (`auto` when not given); a file it names must exist.
pub(crate) fn init_source(
    stage: &str,
    params: &BTreeMap<String, Value>,
) -> Result<InitSource, PipelineError> {
    let source = InitSource::parse(str_param(params, "init").unwrap_or("auto"));
    if let Some(path) = source.path() {
        if !path.is_file() {
            return Err(PipelineError::InitMissing {
                stage: stage.to_string(),
                path: path.to_path_buf(),
            });
        }
    }
    Ok(source)
}

/// The state of frame 0 from `source` (see [`crate::app::initialise`]).
pub(crate) fn resolve_init(
    stage: &str,
    source: &InitSource,
    model: &FaceModel,
    frame0: &crate::frame::FrameView<'_>,
    input: &str,
) -> Result<Init, PipelineError> {
    initialise(source, model, frame0, input)
        .map(|i| i.init)
        .map_err(|source| PipelineError::Initialise {
            stage: stage.to_string(),
            source: Box::new(source),
        })
}

/// Whether reference-update looks for a face again after a loss or a cut, and on the
/// next frames when frame 0 has none (`reacquire`, default true).
pub(crate) fn reacquire_param(stage: &crate::graph::ValidStage) -> bool {
    stage
        .params
        .get("reacquire")
        .and_then(Value::as_bool)
        .unwrap_or(true)
}

/// The tracker configuration of a CCA stage (its `iterations`).
pub(crate) fn cca_config(stage: &crate::graph::ValidStage) -> TrackerConfig {
    let mut c = TrackerConfig::default();
    if let Some(n) = stage.params.get("iterations").and_then(Value::as_int) {
        c.iterations = n.max(1) as usize;
    }
    c
}

/// The tracker configuration of reference-update (its `alpha`).
pub(crate) fn reference_config(stage: &crate::graph::ValidStage) -> TrackerConfig {
    let mut c = TrackerConfig::default();
    if let Some(a) = stage.params.get("alpha").and_then(Value::as_f64) {
        c.alpha = a;
    }
    c
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::{Duration, Instant};

    fn inbox(rx: Receiver<Msg>) -> Inbox {
        Inbox {
            stage: "s".into(),
            port: "p".into(),
            link: Arc::from("t.o -> s.p"),
            rx,
            held: std::collections::VecDeque::new(),
            keep: 1,
            ended: false,
        }
    }

    #[test]
    fn a_spin_returns_what_comes_within_its_budget_and_gives_up_after_it() {
        let mut polls = 0;
        let none = spin_for(Duration::ZERO, || {
            polls += 1;
            Some(1)
        });
        assert_eq!((none, polls), (None, 0), "a zero budget polls nothing");
        let mut n = 0;
        let got = spin_for(Duration::from_secs(10), || {
            n += 1;
            (n == 3).then_some(7)
        });
        assert_eq!((got, n), (Some(7), 3));
        let t = Instant::now();
        assert_eq!(spin_for(Duration::from_millis(5), || None::<u8>), None);
        assert!(t.elapsed() >= Duration::from_millis(5));
    }

    #[test]
    fn recv_soon_takes_a_message_sent_while_it_spins_and_ends_with_its_senders() {
        let (tx, rx) = crossbeam_channel::bounded(1);
        let ib = inbox(rx);
        let sender = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(2));
            tx.send(Msg::State(StateMsg::new(
                1,
                5,
                [0.0; crate::model::N_STATE],
            )))
            .expect("receiver alive");
            tx
        });
        match ib.recv_soon(Duration::from_secs(10)) {
            Some(Msg::State(s)) => assert_eq!(s.seq, 5),
            other => panic!("expected the state, got {other:?}"),
        }
        let tx = sender.join().expect("sender thread");
        let late = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(20));
            tx.send(Msg::State(StateMsg::new(
                1,
                6,
                [0.0; crate::model::N_STATE],
            )))
            .expect("receiver alive");
        });
        // A spin shorter than the wait: the blocking receive takes over.
        match ib.recv_soon(Duration::from_micros(50)) {
            Some(Msg::State(s)) => assert_eq!(s.seq, 6),
            other => panic!("expected the late state, got {other:?}"),
        }
        late.join().expect("late sender");
        assert!(
            ib.recv_soon(Duration::from_millis(1)).is_none(),
            "senders gone"
        );
    }
}
