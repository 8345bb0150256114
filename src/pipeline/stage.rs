//! The stage runtime's one abstraction: a [`Stage`] is a kind of graph node written once,
//! and hosted over either transport — a process over iceoryx2 shared memory
//! (`host::serve_ipc`, what `facetrack run` starts) or a thread over
//! crossbeam channels (`host::thread_body`, what `facetrack run --in-process`
//! starts). The runtime owns transport, waiting, profiling, de-duplication after a
//! peer's restart, and the stage's checkpoint; the stage owns its logic.
//!
//! A stage kind is one module and one registration:
//!
//! ```no_run
//! use facetrack::graph::catalogue::{self, KindSpec, MessageType, ParamDefault, ParamType};
//! use facetrack::pipeline::stage::{self, Inbound, Message, Outputs, Stage, StageContext};
//! use facetrack::pipeline::StageError;
//!
//! /// Counts the frames whose final state is `tracked`, and passes every final state on.
//! struct Counter {
//!     tracked: u64,
//! }
//!
//! #[derive(serde::Deserialize)]
//! struct Params {}
//!
//! static SPEC: KindSpec = KindSpec {
//!     name: "tracked-counter",
//!     doc: "counts tracked frames",
//!     ports: &[
//!         catalogue::input("final", MessageType::FinalState, "final states"),
//!         catalogue::output("final", MessageType::FinalState, "the same, passed on"),
//!     ],
//!     params: &[],
//! };
//!
//! impl Stage for Counter {
//!     type Params = Params;
//!     fn spec() -> &'static KindSpec {
//!         &SPEC
//!     }
//!     fn new(_: Params, _: &StageContext) -> Result<Self, StageError> {
//!         Ok(Counter { tracked: 0 })
//!     }
//!     fn on_message(&mut self, m: Inbound<'_>, out: &mut Outputs<'_>) -> Result<(), StageError> {
//!         if let Message::Final(f) = m.message {
//!             let status = facetrack::pipeline::messages::status_from_code(f.state.status);
//!             self.tracked += u64::from(status == Some(facetrack::io::states_csv::Status::Tracked));
//!             out.send_final("final", f)?;
//!         }
//!         Ok(())
//!     }
//! }
//!
//! fn main() -> std::process::ExitCode {
//!     stage::register::<Counter>().expect("a new kind name");
//!     // Started by a launcher as a stage: host it; else this program is the launcher.
//!     if let Some(code) = facetrack::pipeline::process::serve_registered() {
//!         return code;
//!     }
//!     // ... facetrack::pipeline::launcher::launch(...) or run_in_process(...)
//!     std::process::ExitCode::SUCCESS
//! }
//! ```
//!
//! `examples/custom_stage.rs` is a complete program of this shape, and
//! `tests/custom_stage.rs` runs it over both transports and checks its output against
//! known answers.
//!
//! # What the runtime guarantees a stage
//!
//! - [`Stage::new`] gets the graph's parameters, validated against [`Stage::spec`] with
//!   line:col errors before anything starts, defaults filled in, as typed `Params`.
//! - [`Stage::on_message`] is called once per message, in the order of arrival on each
//!   input link; messages of different inputs interleave as they arrive (a stage that
//!   needs a frame and its final state pairs them by `seq`). Frames are lent for the call
//!   (zero-copy between processes): keep what you compute from them, not the frame.
//! - A stage's ports may carry `Frame` (inputs only), `State`, `FinalState`, `Check` and
//!   `Observation` (the chain's `Patch` and `RefUpdate` links are internal to the
//!   built-in CCA stages).
//! - Between processes, a stage with [`Stage::snapshot_room`] > 0 and a restart policy
//!   gets its last [`Stage::snapshot`] back in [`Stage::restore`] after a crash, and the
//!   messages its peers send again on rejoining are dropped by frame number when its
//!   snapshot had them: nothing is handled twice. What a message makes the stage send
//!   goes out only after the checkpoint that follows it is written. Frames are not kept
//!   for a restart: a frame the killed process had taken is gone (the capture sends again
//!   only the frames still in flight), so a stage should not pass a frame's final state
//!   on before it is done with that frame.
//! - A message sent to a stage that has ended is dropped, in process as between
//!   processes (where nobody takes it): the answer to a check never due, at the end.
//! - [`Stage::finish`] is called once when every input has ended (threads) or the run's
//!   shutdown came (processes).

use std::collections::HashMap;
use std::sync::{Arc, RwLock};

use serde::de::DeserializeOwned;

use super::messages::{CheckMsg, FinalStateMsg, ObservationMsg, StateMsg};
use super::stages::{FrameInput, StageError};
use crate::graph::catalogue::{self, KindSpec, MessageType, RegisterError};
use crate::graph::{ValidStage, Value};

/// Where a stage runs: what [`Stage::new`] may want to know besides its parameters.
#[derive(Debug, Clone)]
pub struct StageContext {
    /// The stage's name in the graph.
    pub name: String,
    /// The run's id (in every message's `run_id`).
    pub run_id: u64,
    /// 0 for the first process of the stage, `n` for its n-th restart.
    pub restart: u32,
    /// The input ports a link feeds (an optional input may be left unlinked).
    pub linked: Vec<&'static str>,
    /// Whether a crash of this process starts another that takes over (between processes,
    /// with a restart policy): what the stage writes should then be durable at once.
    pub restartable: bool,
    /// The run's graph (after overrides), for what a stage needs of its peers (the
    /// capture's input, say).
    pub graph: Arc<crate::graph::ValidGraph>,
}

impl StageContext {
    /// The context of stage `stage` of `graph` (its `restart`-th process; `restartable`:
    /// [`StageContext::restartable`]).
    pub fn of(
        graph: &crate::graph::ValidGraph,
        stage: &ValidStage,
        run_id: u64,
        restart: u32,
        restartable: bool,
    ) -> Self {
        let linked = match &stage.source {
            crate::graph::StageSource::Kind(k) => k
                .ports
                .iter()
                .filter(|p| p.direction == catalogue::Direction::In)
                .filter(|p| graph.links_to(&stage.name, p.name).next().is_some())
                .map(|p| p.name)
                .collect(),
            crate::graph::StageSource::Exec(_) => Vec::new(),
        };
        Self {
            name: stage.name.clone(),
            run_id,
            restart,
            linked,
            restartable,
            graph: Arc::new(graph.clone()),
        }
    }

    /// Whether input `port` is linked.
    pub fn is_linked(&self, port: &str) -> bool {
        self.linked.contains(&port)
    }
}

/// One message on one input port, lent for the call.
#[derive(Clone, Copy)]
pub enum Message<'a> {
    /// A frame (pixels in shared memory between processes; check it with
    /// [`FrameInput::checked_view`]).
    Frame(&'a dyn FrameInput),
    /// A state, validated (same run, known status).
    State(&'a StateMsg),
    /// A final state, validated.
    Final(&'a FinalStateMsg),
    /// A frame to check, validated.
    Check(&'a CheckMsg),
    /// A check's answer (checked when it is read: [`ObservationMsg::observation`]).
    Observation(&'a ObservationMsg),
}

impl Message<'_> {
    /// The frame number the message is about.
    pub fn seq(&self) -> u64 {
        match self {
            Message::Frame(f) => f.frame_header().seq,
            Message::State(s) => s.seq,
            Message::Final(f) => f.state.seq,
            Message::Check(c) => c.seq,
            Message::Observation(o) => o.seq,
        }
    }

    /// The graph type of the message.
    pub fn message_type(&self) -> MessageType {
        match self {
            Message::Frame(_) => MessageType::Frame,
            Message::State(_) => MessageType::State,
            Message::Final(_) => MessageType::FinalState,
            Message::Check(_) => MessageType::Check,
            Message::Observation(_) => MessageType::Observation,
        }
    }
}

impl std::fmt::Debug for Message<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} {}", self.message_type(), self.seq())
    }
}

/// A message and the input port it came in on.
#[derive(Debug, Clone, Copy)]
pub struct Inbound<'a> {
    /// The input port's name (as in the kind's spec).
    pub port: &'static str,
    /// The message.
    pub message: Message<'a>,
}

/// A message a stage sends.
#[derive(Debug, Clone)]
#[allow(clippy::large_enum_variant)] // a state goes by value, as on the channels
pub enum Outbound {
    /// On a `State` output.
    State(StateMsg),
    /// On a `FinalState` output.
    Final(Box<FinalStateMsg>),
    /// On a `Check` output.
    Check(CheckMsg),
    /// On an `Observation` output.
    Observation(ObservationMsg),
}

impl Outbound {
    /// The graph type of the message.
    pub fn message_type(&self) -> MessageType {
        match self {
            Outbound::State(_) => MessageType::State,
            Outbound::Final(_) => MessageType::FinalState,
            Outbound::Check(_) => MessageType::Check,
            Outbound::Observation(_) => MessageType::Observation,
        }
    }
}

/// What a transport does with a stage's outputs (the hosts implement it).
pub trait Emit {
    /// Sends `msg` on output `port` (already checked to be an output of that type).
    fn emit(&mut self, port: &'static str, msg: Outbound) -> Result<(), StageError>;

    /// Records one capture-to-here latency, nanoseconds, in the stage's profile (the
    /// run's end-to-end figure; a transport without profiles ignores it).
    fn end_to_end(&mut self, _ns: u64) {}
}

/// A stage's outputs during one call: checks each port against the kind's spec, then
/// hands the message to the transport.
pub struct Outputs<'a> {
    spec: &'static KindSpec,
    emit: &'a mut dyn Emit,
    sent: u64,
}

impl<'a> Outputs<'a> {
    /// Outputs of a stage of `spec` over `emit`.
    pub fn new(spec: &'static KindSpec, emit: &'a mut dyn Emit) -> Self {
        Self {
            spec,
            emit,
            sent: 0,
        }
    }

    /// Sends `msg` on output `port`. An unknown port, or one of another type, is an error
    /// naming the kind's outputs.
    pub fn send(&mut self, port: &str, msg: Outbound) -> Result<(), StageError> {
        let Some(p) = self
            .spec
            .port(port, catalogue::Direction::Out)
            .filter(|p| p.message == msg.message_type())
        else {
            let outs: Vec<String> = self
                .spec
                .ports
                .iter()
                .filter(|p| p.direction == catalogue::Direction::Out)
                .map(|p| format!("{}: {}", p.name, p.message))
                .collect();
            return Err(StageError::Protocol(format!(
                "kind `{}` has no {} output `{port}` (outputs: {})",
                self.spec.name,
                msg.message_type(),
                outs.join(", ")
            )));
        };
        self.sent += 1;
        self.emit.emit(p.name, msg)
    }

    /// Sends a state on output `port`.
    pub fn send_state(&mut self, port: &str, msg: &StateMsg) -> Result<(), StageError> {
        self.send(port, Outbound::State(*msg))
    }

    /// Sends a final state on output `port`.
    pub fn send_final(&mut self, port: &str, msg: &FinalStateMsg) -> Result<(), StageError> {
        self.send(port, Outbound::Final(Box::new(*msg)))
    }

    /// Records the latency from a frame's capture to its end here, nanoseconds: the
    /// run's end-to-end latency in the profile (`facetrack run --profile`). The sink
    /// records it for each frame it writes.
    pub fn record_end_to_end(&mut self, ns: u64) {
        self.emit.end_to_end(ns);
    }

    /// Messages sent so far.
    pub fn sent(&self) -> u64 {
        self.sent
    }
}

/// A stage kind, written once for both transports (module documentation).
pub trait Stage: Send + 'static {
    /// Its parameters, deserialised from the graph's validated `params` (declare them in
    /// [`Stage::spec`] too, so that the validator checks them with line:col errors).
    type Params: DeserializeOwned;

    /// The kind: its name, ports and parameters.
    fn spec() -> &'static KindSpec
    where
        Self: Sized;

    /// A stage built from its parameters.
    fn new(params: Self::Params, ctx: &StageContext) -> Result<Self, StageError>
    where
        Self: Sized;

    /// Handles one message; sends what it produces on `out`.
    fn on_message(&mut self, msg: Inbound<'_>, out: &mut Outputs<'_>) -> Result<(), StageError>;

    /// The most bytes [`Stage::snapshot`] writes; 0 (the default): no snapshot, a
    /// restarted process starts afresh.
    fn snapshot_room(&self) -> usize {
        0
    }

    /// The state a restarted process needs, after the message just handled.
    fn snapshot(&self) -> Vec<u8> {
        Vec::new()
    }

    /// Takes the state of [`Stage::snapshot`] back (in a restarted process, before the
    /// first message).
    fn restore(&mut self, _snapshot: &[u8]) -> Result<(), StageError> {
        Ok(())
    }

    /// Whether a message on input `port` wakes this stage's process (default: every
    /// input does). An input that does not wake it is still read, in order, whenever
    /// another input has woken it, and at the end of the run. For an input whose
    /// messages the stage only drains (the sink's frames without an overlay) this saves
    /// one wake-up per message between processes (10–75 µs of CPU each on the project's
    /// 2-core machine). Never for an input the stage must act on: its messages wait for
    /// the next message of another input. Threads in one process ignore it.
    fn wakes_on(&self, _port: &str) -> bool {
        true
    }

    /// Whether the host takes the next message of input `port` now (default: yes). It
    /// asks before each message. Between processes a message not taken stays queued in
    /// the transport (a frame: in shared memory, uncopied) until the stage takes it, up
    /// to the link's buffer, past which the transport drops the oldest. Only for an input
    /// that does not wake the stage ([`Stage::wakes_on`]), and only when another input
    /// says when to take it: the `landmarks` stage takes frames while a check waits for
    /// its frame. Threads in one process take every message (their frames are shared,
    /// not copied: [`FrameInput::to_shared`](super::stages::FrameInput::to_shared)).
    fn takes(&self, _port: &str) -> bool {
        true
    }

    /// The frames this stage has finished, for the run's report (the sink: its rows);
    /// `None` (the default): the host counts the frames it delivered.
    fn frames_done(&self) -> Option<u64> {
        None
    }

    /// Every input ended: write what is left. Called once.
    fn finish(&mut self) -> Result<(), StageError> {
        Ok(())
    }

    /// How much lower than the chain's the CPU priority of the process (between
    /// processes) or the thread (in one process) that hosts this stage should be: a
    /// Linux nice increment, `0..=19`; 0 (the default): the same. The runtime applies
    /// it before the first message ([`lower_priority`]). For work off the chain's
    /// critical path that shares its cores (the `landmarks` stage's checks).
    fn nice(&self) -> i32 {
        0
    }
}

/// Lowers the calling thread's CPU priority by `nice` (a nice increment, at most to 19;
/// on Linux the nice value is a thread's, so a process's other threads keep theirs). A
/// priority that cannot be lowered is reported, not fatal: the stage runs as before.
pub fn lower_priority(nice: i32) -> Result<(), std::io::Error> {
    if nice <= 0 {
        return Ok(());
    }
    // SAFETY: gettid has no arguments and cannot fail.
    let tid = unsafe { libc::syscall(libc::SYS_gettid) } as libc::id_t;
    // getpriority may return -1 as a value: errno tells an error apart.
    // SAFETY: errno is this thread's; getpriority reads the thread's nice value.
    let current = unsafe {
        *libc::__errno_location() = 0;
        libc::getpriority(libc::PRIO_PROCESS, tid)
    };
    let err = std::io::Error::last_os_error();
    if current == -1 && err.raw_os_error().unwrap_or(0) != 0 {
        return Err(err);
    }
    let target = (current + nice).min(19);
    // SAFETY: setpriority changes the nice value of this thread only.
    if unsafe { libc::setpriority(libc::PRIO_PROCESS, tid, target) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(())
}

/// A built stage behind a pointer, as the hosts hold it.
pub type BoxedStage = Box<dyn DynStage>;

/// The object-safe part of [`Stage`], implemented for every `Stage`.
pub trait DynStage: Send {
    /// [`Stage::on_message`].
    fn on_message(&mut self, msg: Inbound<'_>, out: &mut Outputs<'_>) -> Result<(), StageError>;
    /// [`Stage::snapshot_room`].
    fn snapshot_room(&self) -> usize;
    /// [`Stage::snapshot`].
    fn snapshot(&self) -> Vec<u8>;
    /// [`Stage::restore`].
    fn restore(&mut self, snapshot: &[u8]) -> Result<(), StageError>;
    /// [`Stage::wakes_on`].
    fn wakes_on(&self, port: &str) -> bool;
    /// [`Stage::takes`].
    fn takes(&self, port: &str) -> bool;
    /// [`Stage::frames_done`].
    fn frames_done(&self) -> Option<u64>;
    /// [`Stage::finish`].
    fn finish(&mut self) -> Result<(), StageError>;
    /// [`Stage::nice`].
    fn nice(&self) -> i32;
}

impl<S: Stage> DynStage for S {
    fn on_message(&mut self, msg: Inbound<'_>, out: &mut Outputs<'_>) -> Result<(), StageError> {
        Stage::on_message(self, msg, out)
    }
    fn snapshot_room(&self) -> usize {
        Stage::snapshot_room(self)
    }
    fn snapshot(&self) -> Vec<u8> {
        Stage::snapshot(self)
    }
    fn restore(&mut self, snapshot: &[u8]) -> Result<(), StageError> {
        Stage::restore(self, snapshot)
    }
    fn wakes_on(&self, port: &str) -> bool {
        Stage::wakes_on(self, port)
    }
    fn takes(&self, port: &str) -> bool {
        Stage::takes(self, port)
    }
    fn frames_done(&self) -> Option<u64> {
        Stage::frames_done(self)
    }
    fn finish(&mut self) -> Result<(), StageError> {
        Stage::finish(self)
    }
    fn nice(&self) -> i32 {
        Stage::nice(self)
    }
}

type Build = fn(&ValidStage, &StageContext) -> Result<BoxedStage, StageError>;

/// How to build each registered kind.
static BUILDERS: RwLock<Vec<(&'static str, Build)>> = RwLock::new(Vec::new());

/// Registers stage kind `S`: graph files may then name it, the validator checks its
/// ports and parameters, `run_in_process` runs it as a thread, and this program, started
/// by the launcher as the stage's process ([`super::process::serve_registered`]), hosts
/// it over iceoryx2. Call it at the start of `main`, before loading a graph.
pub fn register<S: Stage>() -> Result<(), RegisterError> {
    let spec = S::spec();
    catalogue::register(spec)?;
    let mut b = BUILDERS.write().unwrap_or_else(|e| e.into_inner());
    if !b.iter().any(|(n, _)| *n == spec.name) {
        b.push((spec.name, build::<S>));
    }
    Ok(())
}

fn build<S: Stage>(stage: &ValidStage, ctx: &StageContext) -> Result<BoxedStage, StageError> {
    let params = params_of::<S::Params>(stage)?;
    Ok(Box::new(S::new(params, ctx)?))
}

/// The stage's validated parameters as `P` (through JSON: the validator already checked
/// every name and type against the kind's spec, so a failure here means the spec and
/// `P` disagree, a bug of the stage kind).
pub fn params_of<P: DeserializeOwned>(stage: &ValidStage) -> Result<P, StageError> {
    let map: serde_json::Map<String, serde_json::Value> = stage
        .params
        .iter()
        .map(|(k, v)| {
            let j = match v {
                Value::Bool(b) => serde_json::Value::Bool(*b),
                Value::Int(i) => serde_json::Value::from(*i),
                Value::Float(x) => serde_json::Value::from(*x),
                Value::String(s) => serde_json::Value::String(s.clone()),
            };
            (k.clone(), j)
        })
        .collect();
    serde_json::from_value(serde_json::Value::Object(map)).map_err(|e| {
        StageError::Protocol(format!(
            "stage `{}` (kind `{}`): its parameters do not fit the kind's Params type: {e} \
             (the kind's spec and its Params disagree)",
            stage.name,
            stage.kind_name()
        ))
    })
}

/// The built-in kinds written on the [`Stage`] trait (the others — capture, patch-warp,
/// the CCA stages, reference-update — have their loops in `process.rs` and
/// `inprocess.rs`).
fn builtin(kind: &str) -> Option<Build> {
    match kind {
        "landmarks" => Some(build::<super::landmarks::Landmarks>),
        "sink" => Some(build::<super::sink::SinkStage>),
        _ => None,
    }
}

/// Whether `kind` is hosted by the stage runtime: a built-in kind written on [`Stage`],
/// or one registered with [`register`].
pub fn is_registered(kind: &str) -> bool {
    builtin(kind).is_some()
        || BUILDERS
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .iter()
            .any(|(n, _)| *n == kind)
}

/// The names of the kinds registered with [`register`].
pub fn registered_kinds() -> Vec<&'static str> {
    BUILDERS
        .read()
        .unwrap_or_else(|e| e.into_inner())
        .iter()
        .map(|(n, _)| *n)
        .collect()
}

/// Builds stage `stage` of a kind the runtime hosts ([`is_registered`]); `None` for any
/// other kind.
pub fn build_registered(
    stage: &ValidStage,
    ctx: &StageContext,
) -> Option<Result<BoxedStage, StageError>> {
    if let Some(f) = builtin(stage.kind_name()) {
        return Some(f(stage, ctx));
    }
    let b: HashMap<&str, Build> = BUILDERS
        .read()
        .unwrap_or_else(|e| e.into_inner())
        .iter()
        .copied()
        .collect();
    b.get(stage.kind_name()).map(|f| f(stage, ctx))
}

/// The host-owned part of a checkpoint: the last frame handled on each input link (so
/// that what peers send again is dropped), then the stage's own bytes.
pub(crate) fn encode_checkpoint(last: &[Option<u64>], stage: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(8 + 8 * last.len() + stage.len());
    out.extend_from_slice(&(last.len() as u64).to_le_bytes());
    for l in last {
        out.extend_from_slice(&l.map_or(u64::MAX, |v| v).to_le_bytes());
    }
    out.extend_from_slice(stage);
    out
}

/// The inverse of [`encode_checkpoint`] for `n` input links; `None` when the bytes are
/// of another graph (a different number of links) or short.
pub(crate) fn decode_checkpoint(bytes: &[u8], n: usize) -> Option<(Vec<Option<u64>>, &[u8])> {
    let word = |i: usize| {
        bytes
            .get(8 * i..8 * i + 8)
            .map(|b| u64::from_le_bytes(b.try_into().unwrap_or([0; 8])))
    };
    if word(0)? != n as u64 {
        return None;
    }
    let last = (0..n)
        .map(|i| word(1 + i).map(|v| (v != u64::MAX).then_some(v)))
        .collect::<Option<Vec<_>>>()?;
    Some((last, bytes.get(8 * (n + 1)..)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The nice value of the calling thread.
    fn my_nice() -> i32 {
        let tid = unsafe { libc::syscall(libc::SYS_gettid) } as libc::id_t;
        unsafe { libc::getpriority(libc::PRIO_PROCESS, tid) }
    }

    #[test]
    fn lower_priority_lowers_this_thread_only_and_stops_at_19() {
        let outside = my_nice();
        let (before, after, capped) = std::thread::spawn(|| {
            let before = my_nice();
            lower_priority(3).unwrap();
            let after = my_nice();
            lower_priority(30).unwrap();
            (before, after, my_nice())
        })
        .join()
        .unwrap();
        assert_eq!(after, (before + 3).min(19));
        assert_eq!(capped, 19);
        // The other threads keep theirs.
        assert_eq!(my_nice(), outside);
        lower_priority(0).unwrap();
        assert_eq!(my_nice(), outside);
    }

    #[test]
    fn checkpoint_bytes_round_trip_and_reject_another_graph() {
        let last = [Some(7), None, Some(0)];
        let bytes = encode_checkpoint(&last, b"abc");
        let (l, s) = decode_checkpoint(&bytes, 3).expect("decodes");
        assert_eq!(l, last.to_vec());
        assert_eq!(s, b"abc");
        assert!(decode_checkpoint(&bytes, 2).is_none());
        assert!(decode_checkpoint(&bytes[..12], 3).is_none());
    }
}
