//! The catalogue of stage kinds: the one table that the validator, the limit derivation
//! and the DOT writer read. The built-in kinds are [`KINDS`]; a program adds its own with
//! [`register`] (usually through [`crate::pipeline::stage::register`]), and the launcher
//! passes them to every stage process ([`KINDS_ENV`]). The built-in kinds, with a table
//! of their ports and parameters, are declared in `catalogue/builtin.rs`.

use serde::{Deserialize, Serialize};

mod builtin;
pub use builtin::{KINDS, MAX_IN_FLIGHT};

/// The message types that travel on links.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum MessageType {
    /// One video frame: header (seq, capture timestamp ns, width, height, stride, pixel
    /// format BGR8) followed by a pixel slice of `height·stride` bytes.
    Frame,
    /// A tracker state: seq (frame number), iteration, `b[15]` (rx, ry, rz, tx, ty, tz, 9
    /// animation parameters), status (Ok / Lost / Init), per-SFI residual norms and the
    /// lineage timestamps (capture, each stage's receive and send, ns).
    State,
    /// A shape-free image patch: seq, iteration, which SFI (pose / upper face / mouth),
    /// the state it was warped at, and the normalised patch values (f32 slice).
    Patch,
    /// Updated reference patches `x_ref` for every SFI after a frame (seq, α, the three
    /// f32 slices), sent by `reference-update` to the CCA stages.
    RefUpdate,
    /// The final state of a frame: a `State` plus the wall-clock latency breakdown,
    /// what sinks and external subscribers receive.
    FinalState,
    /// A frame the drift correction checks: its tracked state and the person (shape
    /// units, camera), sent by `reference-update` to `landmarks`.
    Check,
    /// The answer of a check: the landmarks fitted (or none found), sent by `landmarks`
    /// back to `reference-update`.
    Observation,
    /// The end of the stream: how many frames the run has, sent once by `capture` after
    /// its last frame (reference-update then sends the final states a report lag holds).
    End,
}

impl MessageType {
    /// Every message type, in declaration order.
    pub const ALL: [MessageType; 8] = [
        MessageType::Frame,
        MessageType::State,
        MessageType::Patch,
        MessageType::RefUpdate,
        MessageType::FinalState,
        MessageType::Check,
        MessageType::Observation,
        MessageType::End,
    ];

    /// The name as written in graph files (`Frame`, `State`, ...).
    pub fn name(self) -> &'static str {
        match self {
            MessageType::Frame => "Frame",
            MessageType::State => "State",
            MessageType::Patch => "Patch",
            MessageType::RefUpdate => "RefUpdate",
            MessageType::FinalState => "FinalState",
            MessageType::Check => "Check",
            MessageType::Observation => "Observation",
            MessageType::End => "End",
        }
    }
}

impl std::fmt::Display for MessageType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Whether a port receives (`In`) or sends (`Out`) messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Direction {
    /// The stage subscribes to this port.
    In,
    /// The stage publishes on this port.
    Out,
}

impl std::fmt::Display for Direction {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Direction::In => "input",
            Direction::Out => "output",
        })
    }
}

/// One port of a built-in kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PortSpec {
    /// Port name, the part after the dot in `"stage.port"`.
    pub name: &'static str,
    /// Input or output.
    pub direction: Direction,
    /// The message type carried.
    pub message: MessageType,
    /// Inputs only: the graph is invalid if no link feeds it.
    pub required: bool,
    /// Inputs only: more than one link may feed it (fan-in).
    pub many: bool,
    /// What the port carries and when.
    pub doc: &'static str,
    /// Outputs only: the input whose messages this output answers, one answer each
    /// (patch-warp's `patches` answer its `requests`). Between processes each linked
    /// stage that sends on that input then gets the answers to its own messages only,
    /// over a service of its own ([`crate::graph::ValidGraph::service_port`]); a linked
    /// stage that sends none gets every answer.
    pub answers: Option<&'static str>,
}

/// The type of a parameter value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ParamType {
    /// A whole number, optionally bounded (inclusive).
    Int {
        /// Smallest accepted value.
        min: Option<i64>,
        /// Largest accepted value.
        max: Option<i64>,
    },
    /// A real number (a whole number is accepted too), optionally bounded (inclusive).
    Float {
        /// Smallest accepted value.
        min: Option<f64>,
        /// Largest accepted value.
        max: Option<f64>,
    },
    /// `true` or `false`.
    Bool,
    /// Any string.
    String,
    /// A file or folder path, written as a string.
    Path,
    /// One of the listed strings.
    Enum(&'static [&'static str]),
}

impl std::fmt::Display for ParamType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ParamType::Int { min, max } => {
                f.write_str("an integer")?;
                bounds(f, min.map(|v| v.to_string()), max.map(|v| v.to_string()))
            }
            ParamType::Float { min, max } => {
                f.write_str("a number")?;
                bounds(f, min.map(|v| v.to_string()), max.map(|v| v.to_string()))
            }
            ParamType::Bool => f.write_str("a bool (true or false)"),
            ParamType::String => f.write_str("a string"),
            ParamType::Path => f.write_str("a path string"),
            ParamType::Enum(values) => {
                f.write_str("one of ")?;
                let quoted: Vec<String> = values.iter().map(|v| format!("\"{v}\"")).collect();
                f.write_str(&quoted.join(", "))
            }
        }
    }
}

fn bounds(
    f: &mut std::fmt::Formatter<'_>,
    min: Option<String>,
    max: Option<String>,
) -> std::fmt::Result {
    match (min, max) {
        (Some(a), Some(b)) => write!(f, " in {a}..={b}"),
        (Some(a), None) => write!(f, " >= {a}"),
        (None, Some(b)) => write!(f, " <= {b}"),
        (None, None) => Ok(()),
    }
}

/// Whether a parameter must be given, and its default otherwise.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ParamDefault {
    /// Must be given in the graph file or with `--set`.
    Required,
    /// May be left out; the stage then has no value for it (documented behaviour).
    Optional,
    /// Integer default.
    Int(i64),
    /// Real default.
    Float(f64),
    /// Bool default.
    Bool(bool),
    /// String, path or enum default.
    Str(&'static str),
}

/// One parameter of a built-in kind.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParamSpec {
    /// Key in the stage's `params` map.
    pub name: &'static str,
    /// Accepted value type.
    pub ty: ParamType,
    /// Required, optional or defaulted.
    pub default: ParamDefault,
    /// What it sets.
    pub doc: &'static str,
}

/// A built-in stage kind: its ports and parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KindSpec {
    /// The name written in `kind: "..."`.
    pub name: &'static str,
    /// What the stage does.
    pub doc: &'static str,
    /// Its ports, inputs first.
    pub ports: &'static [PortSpec],
    /// Its parameters.
    pub params: &'static [ParamSpec],
}

impl KindSpec {
    /// The port called `name` with that direction, if any (`sink` has an input and an
    /// output both called `final`: a link's source is looked up among the outputs, its
    /// target among the inputs).
    pub fn port(&self, name: &str, direction: Direction) -> Option<&'static PortSpec> {
        self.ports
            .iter()
            .find(|p| p.name == name && p.direction == direction)
    }

    /// The parameter called `name`, if any.
    pub fn param(&self, name: &str) -> Option<&'static ParamSpec> {
        self.params.iter().find(|p| p.name == name)
    }
}

/// A required, single-link input port (set `required: false` / `many: true` with struct
/// update syntax).
pub const fn input(name: &'static str, message: MessageType, doc: &'static str) -> PortSpec {
    PortSpec {
        name,
        direction: Direction::In,
        message,
        required: true,
        many: false,
        doc,
        answers: None,
    }
}

/// An output port.
pub const fn output(name: &'static str, message: MessageType, doc: &'static str) -> PortSpec {
    PortSpec {
        name,
        direction: Direction::Out,
        message,
        required: false,
        many: false,
        doc,
        answers: None,
    }
}

/// A parameter.
pub const fn param(
    name: &'static str,
    ty: ParamType,
    default: ParamDefault,
    doc: &'static str,
) -> ParamSpec {
    ParamSpec {
        name,
        ty,
        default,
        doc,
    }
}

/// The kinds registered by the running program besides the built-in ones
/// ([`register`]).
static REGISTERED: std::sync::RwLock<Vec<&'static KindSpec>> = std::sync::RwLock::new(Vec::new());

/// The error of [`register`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RegisterError {
    /// The name is a built-in kind's, or another registered kind's with other ports or
    /// parameters.
    #[error("stage kind `{0}` is already defined (built-in kinds: {1}); choose another name")]
    Taken(&'static str, String),
    /// The name cannot be a kind's (it must be non-empty lowercase ASCII letters, digits
    /// and `-`, as the built-in kinds').
    #[error("stage kind name `{0}`: use lowercase ASCII letters, digits and `-`")]
    BadName(&'static str),
}

/// Adds a stage kind of the running program to the catalogue, so that graph files may
/// name it (`kind: "..."`) and the validator checks its ports and parameters as a
/// built-in kind's. Registering the same spec again is a no-op. The stage runtime's
/// [`crate::pipeline::stage::register`] calls this for a [`crate::pipeline::stage::Stage`]
/// type; the graph module only knows the spec.
pub fn register(spec: &'static KindSpec) -> Result<(), RegisterError> {
    let name_ok = !spec.name.is_empty()
        && spec
            .name
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-');
    if !name_ok {
        return Err(RegisterError::BadName(spec.name));
    }
    if KINDS.iter().any(|k| k.name == spec.name) {
        return Err(RegisterError::Taken(spec.name, builtin_names()));
    }
    let mut reg = REGISTERED.write().unwrap_or_else(|e| e.into_inner());
    match reg.iter().find(|k| k.name == spec.name) {
        Some(k) if **k == *spec => Ok(()),
        Some(_) => Err(RegisterError::Taken(spec.name, builtin_names())),
        None => {
            reg.push(spec);
            Ok(())
        }
    }
}

/// The environment variable in which the launcher passes the registered kinds' specs
/// (JSON, [`export_registered`]) to every stage process, so that a built-in stage's
/// executable validates (and derives the limits of) a graph naming kinds it does not
/// define.
pub const KINDS_ENV: &str = "FACETRACK_KINDS";

/// A port in the launcher's kind list: name, direction, message, required, many, doc,
/// answers ([`PortSpec`]).
type PortDecl = (
    String,
    Direction,
    MessageType,
    bool,
    bool,
    String,
    Option<String>,
);

/// An owned mirror of [`KindSpec`] for [`KINDS_ENV`].
#[derive(Debug, Serialize, Deserialize)]
struct KindDecl {
    name: String,
    doc: String,
    ports: Vec<PortDecl>,
    params: Vec<ParamDecl>,
}

#[derive(Debug, Serialize, Deserialize)]
struct ParamDecl {
    name: String,
    doc: String,
    /// `int`, `float`, `bool`, `string`, `path` or `enum`.
    ty: String,
    min: Option<f64>,
    max: Option<f64>,
    values: Vec<String>,
    /// `required`, `optional`, or the default's type beside `default`.
    default_kind: String,
    default: Option<serde_json::Value>,
}

/// The specs of the kinds the running program registered, as JSON (for [`KINDS_ENV`]);
/// `None` when it registered none.
pub fn export_registered() -> Option<String> {
    let reg = REGISTERED.read().unwrap_or_else(|e| e.into_inner());
    if reg.is_empty() {
        return None;
    }
    let decls: Vec<KindDecl> = reg
        .iter()
        .map(|k| KindDecl {
            name: k.name.into(),
            doc: k.doc.into(),
            ports: k
                .ports
                .iter()
                .map(|p| {
                    (
                        p.name.into(),
                        p.direction,
                        p.message,
                        p.required,
                        p.many,
                        p.doc.into(),
                        p.answers.map(String::from),
                    )
                })
                .collect(),
            params: k.params.iter().map(param_decl).collect(),
        })
        .collect();
    serde_json::to_string(&decls).ok()
}

fn param_decl(p: &ParamSpec) -> ParamDecl {
    let (ty, min, max, values) = match p.ty {
        ParamType::Int { min, max } => {
            ("int", min.map(|v| v as f64), max.map(|v| v as f64), vec![])
        }
        ParamType::Float { min, max } => ("float", min, max, vec![]),
        ParamType::Bool => ("bool", None, None, vec![]),
        ParamType::String => ("string", None, None, vec![]),
        ParamType::Path => ("path", None, None, vec![]),
        ParamType::Enum(v) => (
            "enum",
            None,
            None,
            v.iter().map(|s| s.to_string()).collect(),
        ),
    };
    let (default_kind, default) = match p.default {
        ParamDefault::Required => ("required", None),
        ParamDefault::Optional => ("optional", None),
        ParamDefault::Int(v) => ("int", Some(serde_json::Value::from(v))),
        ParamDefault::Float(v) => ("float", Some(serde_json::Value::from(v))),
        ParamDefault::Bool(v) => ("bool", Some(serde_json::Value::from(v))),
        ParamDefault::Str(v) => ("str", Some(serde_json::Value::from(v))),
    };
    ParamDecl {
        name: p.name.into(),
        doc: p.doc.into(),
        ty: ty.into(),
        min,
        max,
        values,
        default_kind: default_kind.into(),
        default,
    }
}

fn leak(s: String) -> &'static str {
    Box::leak(s.into_boxed_str())
}

/// Registers the kinds [`KINDS_ENV`] names (in a stage process the launcher started); a
/// malformed value is an error naming the variable. Leaks the specs (once per process).
pub fn register_from_env() -> Result<(), String> {
    let Ok(text) = std::env::var(KINDS_ENV) else {
        return Ok(());
    };
    for spec in specs_from_json(&text)? {
        if kind(spec.name).is_some() {
            continue; // this program defines it itself
        }
        register(Box::leak(Box::new(spec))).map_err(|e| format!("{KINDS_ENV}: {e}"))?;
    }
    Ok(())
}

/// The specs of an [`export_registered`] text (their strings leaked).
fn specs_from_json(text: &str) -> Result<Vec<KindSpec>, String> {
    let decls: Vec<KindDecl> = serde_json::from_str(text)
        .map_err(|e| format!("{KINDS_ENV}: not the launcher's kind list: {e}"))?;
    let mut specs = Vec::new();
    for d in decls {
        let ports: Vec<PortSpec> = d
            .ports
            .into_iter()
            .map(
                |(name, direction, message, required, many, doc, answers)| PortSpec {
                    name: leak(name),
                    direction,
                    message,
                    required,
                    many,
                    doc: leak(doc),
                    answers: answers.map(leak),
                },
            )
            .collect();
        let mut params = Vec::new();
        for p in d.params {
            let bad = || format!("{KINDS_ENV}: kind `{}`, parameter `{}`", d.name, p.name);
            let ty = match p.ty.as_str() {
                "int" => ParamType::Int {
                    min: p.min.map(|v| v as i64),
                    max: p.max.map(|v| v as i64),
                },
                "float" => ParamType::Float {
                    min: p.min,
                    max: p.max,
                },
                "bool" => ParamType::Bool,
                "string" => ParamType::String,
                "path" => ParamType::Path,
                "enum" => ParamType::Enum(Box::leak(
                    p.values
                        .into_iter()
                        .map(leak)
                        .collect::<Vec<_>>()
                        .into_boxed_slice(),
                )),
                _ => return Err(bad()),
            };
            let v = p.default.as_ref();
            let default = match p.default_kind.as_str() {
                "required" => ParamDefault::Required,
                "optional" => ParamDefault::Optional,
                "int" => ParamDefault::Int(v.and_then(|v| v.as_i64()).ok_or_else(bad)?),
                "float" => ParamDefault::Float(v.and_then(|v| v.as_f64()).ok_or_else(bad)?),
                "bool" => ParamDefault::Bool(v.and_then(|v| v.as_bool()).ok_or_else(bad)?),
                "str" => ParamDefault::Str(leak(
                    v.and_then(|v| v.as_str()).ok_or_else(bad)?.to_string(),
                )),
                _ => return Err(bad()),
            };
            params.push(ParamSpec {
                name: leak(p.name),
                ty,
                default,
                doc: leak(p.doc),
            });
        }
        specs.push(KindSpec {
            name: leak(d.name),
            doc: leak(d.doc),
            ports: Box::leak(ports.into_boxed_slice()),
            params: Box::leak(params.into_boxed_slice()),
        });
    }
    Ok(specs)
}

/// The kind called `name`: a built-in one, or one the running program registered.
pub fn kind(name: &str) -> Option<&'static KindSpec> {
    KINDS.iter().find(|k| k.name == name).or_else(|| {
        REGISTERED
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .iter()
            .copied()
            .find(|k| k.name == name)
    })
}

/// Whether `name` is a built-in kind (run by a `facetrack-<kind>` executable) rather
/// than one the running program registered (run by the program itself).
pub fn is_builtin(name: &str) -> bool {
    KINDS.iter().any(|k| k.name == name)
}

fn builtin_names() -> String {
    KINDS.iter().map(|k| k.name).collect::<Vec<_>>().join(", ")
}

/// The names of every kind (built-in, then registered), comma-separated (for hints).
pub fn kind_names() -> String {
    let reg = REGISTERED.read().unwrap_or_else(|e| e.into_inner());
    KINDS
        .iter()
        .chain(reg.iter().copied())
        .map(|k| k.name)
        .collect::<Vec<_>>()
        .join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;

    static TEST_KIND: KindSpec = KindSpec {
        name: "catalogue-test-kind",
        doc: "a kind of the tests",
        ports: &[
            input("final", MessageType::FinalState, "in"),
            PortSpec {
                required: false,
                many: true,
                ..input("frames", MessageType::Frame, "frames")
            },
            output("state", MessageType::State, "out"),
        ],
        params: &[
            param(
                "n",
                ParamType::Int {
                    min: Some(1),
                    max: Some(9),
                },
                ParamDefault::Int(3),
                "n",
            ),
            param(
                "x",
                ParamType::Float {
                    min: None,
                    max: Some(1.5),
                },
                ParamDefault::Float(0.25),
                "x",
            ),
            param("on", ParamType::Bool, ParamDefault::Bool(true), "on"),
            param(
                "mode",
                ParamType::Enum(&["a", "b"]),
                ParamDefault::Str("b"),
                "mode",
            ),
            param("out", ParamType::Path, ParamDefault::Required, "out"),
            param("tag", ParamType::String, ParamDefault::Optional, "tag"),
        ],
    };

    #[test]
    fn registered_kinds_are_found_and_cross_processes_unchanged() {
        register(&TEST_KIND).unwrap();
        register(&TEST_KIND).unwrap(); // again: a no-op
        assert_eq!(kind("catalogue-test-kind"), Some(&TEST_KIND));
        assert!(!is_builtin("catalogue-test-kind") && is_builtin("sink"));
        assert!(kind_names().contains("catalogue-test-kind"));
        // What the launcher passes to its stage processes reads back as the same spec.
        let text = export_registered().unwrap();
        let back = specs_from_json(&text).unwrap();
        assert!(back.contains(&TEST_KIND), "{text}");
        assert!(specs_from_json("[{").is_err());
    }

    #[test]
    fn a_kind_cannot_take_a_builtin_name_or_a_bad_one() {
        static SINK: KindSpec = KindSpec {
            name: "sink",
            doc: "",
            ports: &[],
            params: &[],
        };
        static BAD: KindSpec = KindSpec {
            name: "Bad Name",
            doc: "",
            ports: &[],
            params: &[],
        };
        assert!(matches!(
            register(&SINK),
            Err(RegisterError::Taken("sink", _))
        ));
        assert_eq!(register(&BAD), Err(RegisterError::BadName("Bad Name")));
    }
}
