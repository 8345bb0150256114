//! Pipeline graph files (`pipeline.ron`): schema, catalogue of built-in stage kinds,
//! validation, `--set` overrides, derived iceoryx2 limits and a DOT view.
//!
//! The tracker runs as independent stages that exchange frames and states over iceoryx2
//! shared memory (`transport: Ipc`) or crossbeam channels inside one process
//! (`transport: InProcess`). A graph file says which stages run, with what parameters,
//! how they restart, and which output port feeds which input port.
//!
//! # Example
//!
//! The default graph (`pipeline.ron` at the repository root), one stage per process:
//!
//! ```text
//! // GRAPH-EXAMPLE-BEGIN
//! (
//!     transport: Ipc,
//!     stages: [
//!         (name: "capture", kind: "capture",
//!          params: { "input": "samples/single_face.mp4", "pacing": "as-fast-as-possible" }),
//!         (name: "patch-warp", kind: "patch-warp"),
//!         (name: "pose-cca", kind: "pose-cca",
//!          params: { "init": "auto", "iterations": 5 },
//!          restart: (policy: OnFailure, max_restarts: 3, backoff_ms: 200, window_s: 60)),
//!         (name: "upper-face-cca", kind: "upper-face-cca",
//!          params: { "init": "auto" }),
//!         (name: "mouth-cca", kind: "mouth-cca",
//!          params: { "init": "auto" }),
//!         (name: "reference-update", kind: "reference-update", params: { "alpha": 0.99 }),
//!         (name: "sink", kind: "sink", params: { "out": "out/run", "jsonl": true }),
//!         (name: "udp", exec: "tools/udp-sink",
//!          params: { "port": 9000 },
//!          ports: [(name: "final", direction: In, message: FinalState)]),
//!     ],
//!     links: [
//!         ("capture.frames", "patch-warp.frames"),
//!         ("capture.frames", "reference-update.frames"),
//!         ("reference-update.state", "pose-cca.state"),
//!         ("pose-cca.requests", "patch-warp.requests"),
//!         ("upper-face-cca.requests", "patch-warp.requests"),
//!         ("mouth-cca.requests", "patch-warp.requests"),
//!         ("patch-warp.patches", "pose-cca.patches"),
//!         ("patch-warp.patches", "upper-face-cca.patches"),
//!         ("patch-warp.patches", "mouth-cca.patches"),
//!         ("pose-cca.state", "upper-face-cca.state"),
//!         ("upper-face-cca.state", "mouth-cca.state"),
//!         ("mouth-cca.state", "reference-update.state"),
//!         ("reference-update.reference", "pose-cca.reference"),
//!         ("reference-update.reference", "upper-face-cca.reference"),
//!         ("reference-update.reference", "mouth-cca.reference"),
//!         ("reference-update.final", "sink.final"),
//!         ("sink.final", "udp.final"),
//!         ("sink.final", "capture.done"),
//!     ],
//!     profiling: (enabled: true, histogram_precision: 3, trace_file: "out/run/trace.json"),
//!     limits: (external_subscribers: 2),
//! )
//! // GRAPH-EXAMPLE-END
//! ```
//!
//! # Fields
//!
//! The file is one RON struct ([`Graph`]); unknown fields are errors everywhere.
//! `Option` fields are written bare (`kind: "capture"`, not `Some("capture")`).
//!
//! - `transport` (required): `Ipc` (one process per stage, iceoryx2 services named
//!   `facetrack/<stage>/<port>`) or `InProcess` (one thread per stage, bounded crossbeam
//!   channels sized like the iceoryx2 buffers).
//! - `stages` (required): the stages, in file order ([`Stage`]):
//!   - `name` (required): unique; no dots, whitespace or quotes.
//!   - `kind`: a built-in kind from [`catalogue::KINDS`] (`capture`, `patch-warp`,
//!     `pose-cca`, `upper-face-cca`, `mouth-cca`, their `-fused` variants,
//!     `reference-update`, `sink`); or
//!   - `exec`: a program that speaks the port protocol. A relative path is relative to
//!     the graph file's folder; it must exist and be executable. Exactly one of `kind`
//!     and `exec`.
//!   - `params` (default `{}`): a map from quoted parameter name to a bool, integer,
//!     real or string (paths and enum values are strings; relative paths are relative
//!     to the working directory the pipeline is started from). For built-in kinds they
//!     are checked against the catalogue (unknown, missing, wrong type, out of range)
//!     and defaults are filled in; for `exec` stages they are passed through unchecked.
//!   - `restart` (default `(policy: Never)`): [`Restart`]: `policy` `Never` |
//!     `OnFailure`; `max_restarts` (default 3) within `window_s` seconds (default 60),
//!     waiting `backoff_ms` (default 500) before each. Between processes a stage that
//!     exits non-zero or is killed is then started again and takes over where the dead
//!     one was (`crate::pipeline::recovery`: no frame lost or written twice, the same
//!     states as an uninterrupted run); one failure more than `max_restarts` within the
//!     window ends the run, naming the stage and its last error. With `Never` the run
//!     ends at the first failure. `stall_ms` (default 10000, 0: off): a stage busy on
//!     one message, or stopped (SIGSTOP), for longer has stalled: it is killed and
//!     handled as a failure.
//!   - `ports`: `exec` stages only, required there: `(name, direction: In | Out,
//!     message: Frame | State | Patch | RefUpdate | FinalState | Check | Observation |
//!     End, required: true, many: false)` ([`PortDecl`]). Built-in kinds have fixed ports.
//! - `links` (default `[]`): `("stage.port", "stage.port")`, from an output to an input
//!   of the same message type ([`Link`]). An output may feed any number of inputs; an
//!   input takes one link unless its port is `many` (`patch-warp.requests`). Every
//!   required input must be fed, and every stage must be reachable from a source (a
//!   stage with no connected input): a cycle is fine when a source feeds it.
//! - `profiling` (default off): [`Profiling`]: `enabled`, `histogram_precision`
//!   (significant digits of the latency histograms, 1..=5, default 3), `trace_file`
//!   (optional Chrome trace output).
//! - `limits` (optional): [`LimitOverrides`], explicit overrides of the iceoryx2 limits
//!   that are otherwise derived from the graph ([`Limits`]).
//! - `permissions` (default `User`): [`Permissions`], who may read the files, folders and
//!   shared memory the run creates: `User` (0600/0700), `Group` or `All`.
//! - `waiting` (optional): [`Waiting`], `(spin_us: 100)`: how long a stage polls for a
//!   patch or patch request before it parks (0..=10000 µs; 0 parks at once), in both
//!   runners.
//!
//! # Use
//!
//! [`load`] (or [`load_with_overrides`] for `--set stage.param=value`) reads and
//! validates a file into a [`ValidGraph`]: resolved stages with their ports and full
//! parameters, typed links and the derived [`Limits`]. [`to_dot`] draws it. Every
//! mistake is one [`GraphError`] with `file:line:col` and a hint.

pub mod catalogue;
pub mod dot;
pub mod error;
pub mod limits;
mod locate;
pub mod validate;

#[cfg(test)]
mod tests;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use catalogue::{Direction, KindSpec, MessageType, ParamSpec, ParamType, PortSpec, KINDS};
pub use dot::to_dot;
pub use error::{GraphError, Location, Problem};
pub use limits::{Limits, ServiceLimits};
pub use validate::{
    resolve_exec, stage_dir, Endpoint, Port, ResolvedLink, StageSource, ValidGraph, ValidStage,
};

/// A whole graph file, as written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Graph {
    /// How stages exchange messages.
    pub transport: Transport,
    /// The stages, in file order.
    pub stages: Vec<Stage>,
    /// Output-to-input links.
    #[serde(default)]
    pub links: Vec<Link>,
    /// Latency profiling (off by default).
    #[serde(default)]
    pub profiling: Profiling,
    /// Explicit overrides of the derived iceoryx2 limits.
    #[serde(default)]
    pub limits: Option<LimitOverrides>,
    /// Who may read the files and shared memory the run creates (default `User`).
    #[serde(default)]
    pub permissions: Permissions,
    /// How a stage process waits for its next message (spin, then park).
    #[serde(default)]
    pub waiting: Waiting,
}

/// How a stage waits for a message due within microseconds (a patch after its request,
/// in a CCA stage; the next request, in patch-warp): it polls the input for at most
/// `spin_us` microseconds (yielding the core between polls), then parks until woken (on
/// the iceoryx2 WaitSet between processes, in the crossbeam channel in one process). A
/// wake-up costs 10–75 µs on a 2-core machine, a polled hop a few µs; 15 patch round
/// trips make a frame. Waits that last about a frame period (the next state, a final
/// state) park at once. `spin_us: 0` parks at once everywhere.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Waiting {
    /// The longest a stage polls before it parks, µs (0..=10000, default
    /// [`Waiting::DEFAULT_SPIN_US`]).
    pub spin_us: u32,
}

impl Waiting {
    /// The default spin, µs (measured with `facetrack bench-pipeline`, docs/pipeline.md).
    pub const DEFAULT_SPIN_US: u32 = 100;
    /// The longest spin allowed, µs.
    pub const MAX_SPIN_US: u32 = 10_000;

    /// The spin as a duration.
    pub fn spin(&self) -> std::time::Duration {
        std::time::Duration::from_micros(self.spin_us as u64)
    }
}

impl Default for Waiting {
    fn default() -> Self {
        Waiting {
            spin_us: Self::DEFAULT_SPIN_US,
        }
    }
}

/// Who may read what a run creates: output files, folders and shared memory (applied as
/// the processes' umask, [`Permissions::apply`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Permissions {
    /// Only the user running facetrack (umask 077: files 0600, folders 0700).
    #[default]
    User,
    /// The user and their group may read (umask 027).
    Group,
    /// Everyone may read (umask 022).
    All,
}

impl Permissions {
    /// The umask of this setting.
    pub fn umask(self) -> u32 {
        match self {
            Permissions::User => 0o077,
            Permissions::Group => 0o027,
            Permissions::All => 0o022,
        }
    }

    /// Makes this process (and the processes it starts) create files, folders and shared
    /// memory with these permissions at most.
    pub fn apply(self) {
        // SAFETY: umask(2) only changes this process's file-creation mask.
        unsafe {
            libc::umask(self.umask() as libc::mode_t);
        }
    }
}

/// The message transport.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Transport {
    /// iceoryx2 shared memory between one process per stage.
    Ipc,
    /// Crossbeam channels between threads of one process.
    InProcess,
}

/// One stage: a built-in kind or an executable.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage {
    /// Unique name, used in links as `"name.port"`.
    pub name: String,
    /// A built-in kind (see [`catalogue::KINDS`]).
    #[serde(default)]
    pub kind: Option<String>,
    /// An executable speaking the port protocol; relative to the graph file's folder.
    #[serde(default)]
    pub exec: Option<PathBuf>,
    /// Parameters by name.
    #[serde(default)]
    pub params: BTreeMap<String, Value>,
    /// What to do when the stage fails.
    #[serde(default)]
    pub restart: Restart,
    /// The ports of an `exec` stage (built-in kinds have fixed ports).
    #[serde(default)]
    pub ports: Option<Vec<PortDecl>>,
}

/// A parameter value.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum Value {
    /// `true` / `false`.
    Bool(bool),
    /// A whole number.
    Int(i64),
    /// A real number.
    Float(f64),
    /// A string (also paths and enum values).
    String(String),
}

impl Value {
    /// The value as written in a graph file, with its type (for error messages).
    pub fn describe(&self) -> String {
        match self {
            Value::Bool(b) => format!("the bool {b}"),
            Value::Int(i) => format!("the integer {i}"),
            Value::Float(x) => format!("the number {x:?}"),
            Value::String(s) => format!("the string {s:?}"),
        }
    }

    /// The string, for `String` values.
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::String(s) => Some(s),
            _ => None,
        }
    }

    /// The integer, for `Int` values.
    pub fn as_int(&self) -> Option<i64> {
        match self {
            Value::Int(i) => Some(*i),
            _ => None,
        }
    }

    /// The number, for `Float` and `Int` values.
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Value::Float(x) => Some(*x),
            Value::Int(i) => Some(*i as f64),
            _ => None,
        }
    }

    /// The bool, for `Bool` values.
    pub fn as_bool(&self) -> Option<bool> {
        match self {
            Value::Bool(b) => Some(*b),
            _ => None,
        }
    }
}

impl<'de> Deserialize<'de> for Value {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl serde::de::Visitor<'_> for V {
            type Value = Value;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a parameter value: a bool, an integer, a number or a string")
            }
            fn visit_bool<E>(self, v: bool) -> Result<Value, E> {
                Ok(Value::Bool(v))
            }
            fn visit_i64<E>(self, v: i64) -> Result<Value, E> {
                Ok(Value::Int(v))
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<Value, E> {
                i64::try_from(v)
                    .map(Value::Int)
                    .map_err(|_| E::custom(format!("integer {v} is too large")))
            }
            fn visit_f64<E>(self, v: f64) -> Result<Value, E> {
                Ok(Value::Float(v))
            }
            fn visit_str<E>(self, v: &str) -> Result<Value, E> {
                Ok(Value::String(v.to_string()))
            }
        }
        d.deserialize_any(V)
    }
}

/// The restart policy of a stage.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Restart {
    /// Whether to restart a failed stage.
    pub policy: RestartPolicy,
    /// At most this many restarts within `window_s`; one more failure stops the pipeline.
    pub max_restarts: u32,
    /// Wait before each restart, milliseconds.
    pub backoff_ms: u64,
    /// The window `max_restarts` counts in, seconds.
    pub window_s: u64,
    /// Between processes: a stage busy on one message, or stopped, for longer than this
    /// has stalled; it is killed and handled as a failure (restarted, or the run ends).
    /// Milliseconds; 0: never.
    pub stall_ms: u64,
}

impl Default for Restart {
    fn default() -> Self {
        Restart {
            policy: RestartPolicy::Never,
            max_restarts: 3,
            backoff_ms: 500,
            window_s: 60,
            stall_ms: 10_000,
        }
    }
}

/// When a stage is restarted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum RestartPolicy {
    /// A failed stage stops the pipeline.
    Never,
    /// A stage that exits non-zero or crashes is restarted (within the limits).
    OnFailure,
}

/// A port of an `exec` stage.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PortDecl {
    /// Port name.
    pub name: String,
    /// `In` or `Out`.
    pub direction: Direction,
    /// Message type.
    pub message: MessageType,
    /// Inputs: must be connected (default true).
    #[serde(default = "yes")]
    pub required: bool,
    /// Inputs: may take several links (default false).
    #[serde(default)]
    pub many: bool,
}

fn yes() -> bool {
    true
}

/// A link `("from_stage.out_port", "to_stage.in_port")`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Link(pub String, pub String);

impl Link {
    /// The source endpoint, `"stage.port"`.
    pub fn from(&self) -> &str {
        &self.0
    }

    /// The target endpoint, `"stage.port"`.
    pub fn to(&self) -> &str {
        &self.1
    }
}

/// Latency profiling options.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Profiling {
    /// Record per-stage latency histograms.
    pub enabled: bool,
    /// Significant decimal digits of the histograms, 1..=5.
    pub histogram_precision: u8,
    /// Write a Chrome trace (`chrome://tracing`) here.
    pub trace_file: Option<PathBuf>,
}

impl Default for Profiling {
    fn default() -> Self {
        Profiling {
            enabled: false,
            histogram_precision: 3,
            trace_file: None,
        }
    }
}

/// Explicit iceoryx2 limits; each replaces the derived value on every service. Counts
/// below what the graph needs are errors.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LimitOverrides {
    /// Subscribers per service.
    pub max_subscribers: Option<usize>,
    /// Publishers per service.
    pub max_publishers: Option<usize>,
    /// Samples a publisher may hold loaned at once.
    pub max_loans: Option<usize>,
    /// Samples a late subscriber receives on connecting.
    pub history_size: Option<usize>,
    /// Subscriber queue depth.
    pub buffer_size: Option<usize>,
    /// Largest `Frame` pixel slice, bytes.
    pub max_frame_bytes: Option<usize>,
    /// External (non-graph) subscribers allowed on every `FinalState` output (default 2:
    /// the launcher's progress display and one standalone subscriber).
    pub external_subscribers: Option<usize>,
}

/// Options the parser uses: RON with `implicit_some`.
fn ron_options() -> ron::Options {
    ron::Options::default().with_default_extension(ron::extensions::Extensions::IMPLICIT_SOME)
}

/// Parses graph text without validating it beyond the schema. `file` names it in errors.
pub fn parse_syntax(text: &str, file: &str) -> Result<Graph, GraphError> {
    ron_options().from_str::<Graph>(text).map_err(|e| {
        let message = e.code.to_string();
        let hint = syntax_hint(&message);
        GraphError::Invalid {
            location: Location {
                file: file.to_string(),
                line: e.span.start.line.max(1),
                col: e.span.start.col.max(1),
            },
            problem: Box::new(Problem::Syntax { message }),
            hint,
        }
    })
}

fn syntax_hint(message: &str) -> String {
    let general = "a graph is `(transport: Ipc, stages: [(name: \"capture\", kind: \"capture\", \
                   params: {\"input\": \"in.mp4\"}), ...], links: [(\"a.out\", \"b.in\"), ...])`; \
                   see the example in the graph module documentation";
    if message.contains("field") {
        format!(
            "graph fields: transport, stages, links, profiling, limits; stage fields: name, \
             kind, exec, params, restart, ports; {general}"
        )
    } else {
        general.to_string()
    }
}

/// Parses and validates graph text. `file` names it in errors, and its folder is where
/// relative `exec` paths are looked for.
pub fn parse(text: &str, file: &str) -> Result<ValidGraph, GraphError> {
    let graph = parse_syntax(text, file)?;
    validate::validate(graph, text, file)
}

/// Reads and validates a graph file.
pub fn load(path: &Path) -> Result<ValidGraph, GraphError> {
    load_with_overrides::<&str>(path, &[])
}

/// Reads a graph file, applies `--set stage.param=value` overrides in order, and
/// validates the result.
pub fn load_with_overrides<S: AsRef<str>>(
    path: &Path,
    overrides: &[S],
) -> Result<ValidGraph, GraphError> {
    let file = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| GraphError::Read {
        path: file.clone(),
        message: e.to_string(),
    })?;
    parse_with_overrides(&text, &file, overrides)
}

/// Parses graph text, applies overrides in order, and validates the result.
pub fn parse_with_overrides<S: AsRef<str>>(
    text: &str,
    file: &str,
    overrides: &[S],
) -> Result<ValidGraph, GraphError> {
    let mut graph = parse_syntax(text, file)?;
    for spec in overrides {
        apply_override(&mut graph, spec.as_ref())?;
    }
    validate::validate(graph, text, file)
}

/// Applies one `--set stage.param=value` override to `graph`, checking it like the
/// file: the stage must exist, the parameter must belong to its kind, and the value is
/// read as the parameter's type (`true`/`false`, an integer, a number, or the text as a
/// string; surrounding double quotes are removed). For `exec` stages the type is
/// inferred in that order.
pub fn apply_override(graph: &mut Graph, spec: &str) -> Result<(), GraphError> {
    validate::apply_override(graph, spec)
}
