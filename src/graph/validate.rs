//! The validator: turns a parsed [`Graph`] into a [`ValidGraph`] or the first mistake,
//! and the `--set` override parser.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};

use crate::graph::catalogue::{
    self, Direction, KindSpec, MessageType, ParamDefault, ParamSpec, ParamType,
};
use crate::graph::error::{GraphError, Problem};
use crate::graph::limits::{self, Limits};
use crate::graph::locate::Locator;
use crate::graph::{Graph, Restart, Value};

mod links;
use links::{check_inputs, check_reachable, check_report_lag, validate_links};

/// A validated graph, ready to be wired.
#[derive(Debug, Clone, PartialEq)]
pub struct ValidGraph {
    /// The graph as parsed (after overrides).
    pub graph: Graph,
    /// The file name it came from.
    pub file: String,
    /// The folder relative `exec` paths were resolved against.
    pub base_dir: PathBuf,
    /// The stages, in file order.
    pub stages: Vec<ValidStage>,
    /// The links, in file order, with their message type.
    pub links: Vec<ResolvedLink>,
    /// The derived (and overridden) iceoryx2 limits.
    pub limits: Limits,
}

impl ValidGraph {
    /// The stage called `name`.
    pub fn stage(&self, name: &str) -> Option<&ValidStage> {
        self.stages.iter().find(|s| s.name == name)
    }

    /// The links leaving `stage.port` (an output).
    pub fn links_from<'a>(
        &'a self,
        stage: &'a str,
        port: &'a str,
    ) -> impl Iterator<Item = &'a ResolvedLink> + 'a {
        self.links
            .iter()
            .filter(move |l| l.from.stage == stage && l.from.port == port)
    }

    /// The links entering `stage.port` (an input).
    pub fn links_to<'a>(
        &'a self,
        stage: &'a str,
        port: &'a str,
    ) -> impl Iterator<Item = &'a ResolvedLink> + 'a {
        self.links
            .iter()
            .filter(move |l| l.to.stage == stage && l.to.port == port)
    }

    /// The port part of the name of the service that carries `from_stage.from_port` to
    /// stage `to_stage` between processes ([`crate::pipeline::ipc::service_name`]).
    ///
    /// It is the output's name, except for an output that answers an input
    /// ([`PortSpec::answers`](crate::graph::PortSpec::answers)) when `to_stage` sends on
    /// that input: then `"{from_port}.{to_stage}"`, a service of `to_stage`'s answers
    /// alone (stage names have no dots). patch-warp answers each CCA stage's patch
    /// requests on its own service, so a patch reaches only the stage that asked for it.
    pub fn service_port(&self, from_stage: &str, from_port: &str, to_stage: &str) -> String {
        if self.asks(from_stage, from_port, to_stage) {
            format!("{from_port}.{to_stage}")
        } else {
            from_port.to_string()
        }
    }

    /// Whether `to_stage` sends on the input that output `from_stage.from_port` answers.
    pub fn asks(&self, from_stage: &str, from_port: &str, to_stage: &str) -> bool {
        let answers = match self.stage(from_stage).map(|s| &s.source) {
            Some(StageSource::Kind(k)) => k.port(from_port, Direction::Out).and_then(|p| p.answers),
            _ => None,
        };
        answers.is_some_and(|input| {
            self.links_to(from_stage, input)
                .any(|l| l.from.stage == to_stage)
        })
    }
}

/// What runs a stage.
#[derive(Debug, Clone, PartialEq)]
pub enum StageSource {
    /// A built-in kind.
    Kind(&'static KindSpec),
    /// An executable, its path resolved against the graph file's folder.
    Exec(PathBuf),
}

/// A validated stage.
#[derive(Debug, Clone, PartialEq)]
pub struct ValidStage {
    /// Its name.
    pub name: String,
    /// Built-in kind or executable.
    pub source: StageSource,
    /// Parameters: as written, plus the defaults of the kind's parameters left out.
    pub params: BTreeMap<String, Value>,
    /// Restart policy.
    pub restart: Restart,
    /// Its ports (from the kind, or as declared for `exec`).
    pub ports: Vec<Port>,
}

impl ValidStage {
    /// The kind's name, or `exec` for executables.
    pub fn kind_name(&self) -> &str {
        match &self.source {
            StageSource::Kind(k) => k.name,
            StageSource::Exec(_) => "exec",
        }
    }

    /// A `landmarks` stage's report lag (its `report_lag`, which validation filled in
    /// when the graph left it out): how many frames reference-update holds each final
    /// state. 0 for every other kind.
    pub fn report_lag(&self) -> u64 {
        self.landmarks_frames("report_lag")
    }

    /// A `landmarks` stage's correction delay (its `delay`, filled in likewise): the
    /// answer to the check of frame `n` is applied when frame `n + delay` starts. 0 for
    /// every other kind.
    pub fn check_delay(&self) -> u64 {
        self.landmarks_frames("delay")
    }

    /// A `landmarks` stage's frame-count parameter `name`; 0 for every other kind.
    fn landmarks_frames(&self, name: &str) -> u64 {
        if self.kind_name() != "landmarks" {
            return 0;
        }
        self.params
            .get(name)
            .and_then(Value::as_int)
            .map_or(0, |v| v.max(0) as u64)
    }

    /// The port called `name` with that direction.
    pub fn port(&self, name: &str, direction: Direction) -> Option<&Port> {
        self.ports
            .iter()
            .find(|p| p.name == name && p.direction == direction)
    }
}

/// How many frames the capture of `stages` keeps in flight: its `max_in_flight`
/// ([`crate::graph::catalogue::MAX_IN_FLIGHT`], when the graph leaves it out) plus the
/// `report_lag` of a `landmarks` stage. Reference-update sends the final state of frame
/// `m` (which comes back on `done`) only after closing frame `m + report_lag`, so the
/// frames the lag holds are in flight besides those `max_in_flight` counts: with 2 the
/// capture keeps the next frame ready while the chain tracks one, lag or none (at
/// `report_lag + 1`, the window before, the capture published a frame only once the
/// chain had asked for it: 1.38x against 1.17x the paper graph's time per frame,
/// docs/speed.md).
pub fn max_in_flight(stages: &[ValidStage]) -> u64 {
    let own = stages
        .iter()
        .find(|s| s.kind_name() == "capture")
        .and_then(|s| s.params.get("max_in_flight"))
        .and_then(|v| v.as_int())
        .unwrap_or(crate::graph::catalogue::MAX_IN_FLIGHT)
        .max(1) as u64;
    let lag = stages.iter().map(|s| s.report_lag()).max().unwrap_or(0);
    own + lag
}

/// A port of a validated stage.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Port {
    /// Name.
    pub name: String,
    /// Input or output.
    pub direction: Direction,
    /// Message type.
    pub message: MessageType,
    /// Inputs: must be connected.
    pub required: bool,
    /// Inputs: may take several links.
    pub many: bool,
}

/// One end of a link.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Endpoint {
    /// Stage name.
    pub stage: String,
    /// Port name.
    pub port: String,
}

impl std::fmt::Display for Endpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}.{}", self.stage, self.port)
    }
}

/// A validated link.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ResolvedLink {
    /// The output.
    pub from: Endpoint,
    /// The input.
    pub to: Endpoint,
    /// What it carries.
    pub message: MessageType,
}

struct Ctx<'a> {
    loc: Locator<'a>,
}

impl Ctx<'_> {
    fn err(&self, at: Option<usize>, problem: Problem, hint: String) -> GraphError {
        GraphError::Invalid {
            location: self.loc.at(at),
            problem: Box::new(problem),
            hint,
        }
    }
}

fn list(items: impl IntoIterator<Item = impl AsRef<str>>) -> String {
    let v: Vec<String> = items.into_iter().map(|s| s.as_ref().to_string()).collect();
    if v.is_empty() {
        "(none)".to_string()
    } else {
        v.join(", ")
    }
}

fn port_list(ports: &[Port], direction: Direction) -> String {
    let names = ports
        .iter()
        .filter(|p| p.direction == direction)
        .map(|p| format!("{} ({})", p.name, p.message));
    list(names)
}

/// Validates `graph`, parsed from `text` (named `file`, whose folder anchors `exec`).
pub fn validate(graph: Graph, text: &str, file: &str) -> Result<ValidGraph, GraphError> {
    let names: Vec<&str> = graph.stages.iter().map(|s| s.name.as_str()).collect();
    let links: Vec<(&str, &str)> = graph.links.iter().map(|l| (l.from(), l.to())).collect();
    let ctx = Ctx {
        loc: Locator::new(text, file, &names, &links),
    };
    let base_dir = match Path::new(file).parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };

    let p = graph.profiling.histogram_precision;
    if !(1..=5).contains(&p) {
        return Err(ctx.err(
            ctx.loc.section_field("profiling", "histogram_precision"),
            Problem::Profiling {
                message: format!("histogram_precision must be in 1..=5, found {p}"),
            },
            "histogram_precision is the number of significant decimal digits kept by the \
             latency histograms; 3 is usual"
                .into(),
        ));
    }

    let spin = graph.waiting.spin_us;
    if spin > crate::graph::Waiting::MAX_SPIN_US {
        return Err(ctx.err(
            ctx.loc.section_field("waiting", "spin_us"),
            Problem::Waiting {
                message: format!(
                    "spin_us must be in 0..={}, found {spin}",
                    crate::graph::Waiting::MAX_SPIN_US
                ),
            },
            "spin_us is how long a stage polls before it parks (µs); a long spin takes a \
             core from the other stages on a small machine, 100 is the default"
                .into(),
        ));
    }

    let mut stages = Vec::with_capacity(graph.stages.len());
    let mut seen: HashSet<&str> = HashSet::new();
    for (i, stage) in graph.stages.iter().enumerate() {
        let name = stage.name.as_str();
        if name.is_empty()
            || name
                .chars()
                .any(|c| c == '.' || c == '"' || c == '=' || c.is_whitespace())
        {
            return Err(ctx.err(
                ctx.loc.stage(i),
                Problem::InvalidStageName {
                    stage: name.to_string(),
                },
                "a stage name is used in links as \"name.port\": it must be non-empty, without \
                 dots, '=', quotes or whitespace (e.g. \"pose-cca\")"
                    .into(),
            ));
        }
        if !seen.insert(name) {
            return Err(ctx.err(
                ctx.loc.stage(i),
                Problem::DuplicateStage {
                    stage: name.to_string(),
                },
                format!(
                    "stage names must be unique; rename one of the \"{name}\" stages (e.g. \
                     \"{name}-2\") and its links"
                ),
            ));
        }
        stages.push(validate_stage(&ctx, i, stage, &base_dir)?);
    }

    let resolved = validate_links(&ctx, &graph, &stages)?;
    check_inputs(&ctx, &stages, &resolved)?;
    check_report_lag(&ctx, &stages, &resolved)?;
    check_reachable(&ctx, &stages, &resolved)?;
    let limits = limits::derive(&graph, &stages, &resolved).map_err(|(name, given, needed)| {
        ctx.err(
            ctx.loc.section_field("limits", &name),
            Problem::Limit {
                name: name.clone(),
                given,
                needed,
            },
            format!(
                "remove `{name}` from `limits` to use the value derived from the graph, or \
                 raise it to at least {needed}"
            ),
        )
    })?;

    Ok(ValidGraph {
        graph,
        file: file.to_string(),
        base_dir,
        stages,
        links: resolved,
        limits,
    })
}

fn validate_stage(
    ctx: &Ctx,
    i: usize,
    stage: &crate::graph::Stage,
    base_dir: &Path,
) -> Result<ValidStage, GraphError> {
    let name = &stage.name;
    match (&stage.kind, &stage.exec) {
        (Some(kind_name), None) => {
            let Some(kind) = catalogue::kind(kind_name) else {
                return Err(ctx.err(
                    ctx.loc.stage_field(i, "kind"),
                    Problem::UnknownKind {
                        stage: name.clone(),
                        kind: kind_name.clone(),
                    },
                    format!(
                        "valid kinds: {}; a kind of your own is registered by the program that \
                         defines it (facetrack::pipeline::stage::register), which then runs the \
                         graph; or run a program with `exec: \"path\"` and `ports`",
                        catalogue::kind_names()
                    ),
                ));
            };
            if stage.ports.is_some() {
                return Err(ctx.err(
                    ctx.loc.stage_field(i, "ports"),
                    Problem::PortsOnBuiltin {
                        stage: name.clone(),
                    },
                    format!(
                        "remove `ports`: kind {} has the ports {}",
                        kind.name,
                        list(
                            kind.ports
                                .iter()
                                .map(|p| format!("{} {} ({})", p.direction, p.name, p.message))
                        )
                    ),
                ));
            }
            let mut params = BTreeMap::new();
            for (key, value) in &stage.params {
                let Some(spec) = kind.params.iter().find(|p| p.name == key) else {
                    return Err(ctx.err(
                        ctx.loc.param(i, key),
                        Problem::UnknownParam {
                            stage: name.clone(),
                            kind: kind.name.into(),
                            param: key.clone(),
                        },
                        format!(
                            "kind {} takes the parameters: {}",
                            kind.name,
                            list(kind.params.iter().map(|p| p.name))
                        ),
                    ));
                };
                let value = check_value(spec, value).map_err(|found| {
                    ctx.err(
                        ctx.loc.param(i, key),
                        Problem::ParamType {
                            stage: name.clone(),
                            param: key.clone(),
                            expected: spec.ty.to_string(),
                            found,
                        },
                        param_hint(spec),
                    )
                })?;
                params.insert(key.clone(), value);
            }
            for spec in kind.params {
                if params.contains_key(spec.name) {
                    continue;
                }
                let default = match spec.default {
                    ParamDefault::Required => {
                        return Err(ctx.err(
                            ctx.loc.param(i, spec.name),
                            Problem::MissingParam {
                                stage: name.clone(),
                                kind: kind.name.into(),
                                param: spec.name.into(),
                            },
                            format!(
                                "add \"{}\": <{}> to the params of stage \"{name}\" ({}), or \
                                 pass --set {name}.{}=...",
                                spec.name, spec.ty, spec.doc, spec.name
                            ),
                        ));
                    }
                    ParamDefault::Optional => continue,
                    ParamDefault::Int(v) => Value::Int(v),
                    ParamDefault::Float(v) => Value::Float(v),
                    ParamDefault::Bool(v) => Value::Bool(v),
                    ParamDefault::Str(v) => Value::String(v.into()),
                };
                params.insert(spec.name.to_string(), default);
            }
            let ports = kind
                .ports
                .iter()
                .map(|p| Port {
                    name: p.name.into(),
                    direction: p.direction,
                    message: p.message,
                    required: p.required,
                    many: p.many,
                })
                .collect();
            Ok(ValidStage {
                name: name.clone(),
                source: StageSource::Kind(kind),
                params,
                restart: stage.restart.clone(),
                ports,
            })
        }
        (None, Some(exec)) => {
            let Some(decls) = &stage.ports else {
                return Err(ctx.err(
                    ctx.loc.stage_field(i, "exec"),
                    Problem::MissingPorts {
                        stage: name.clone(),
                    },
                    "an exec stage must declare its ports, e.g. `ports: [(name: \"final\", \
                     direction: In, message: FinalState)]`"
                        .into(),
                ));
            };
            let mut ports: Vec<Port> = Vec::new();
            for d in decls {
                if ports
                    .iter()
                    .any(|p| p.name == d.name && p.direction == d.direction)
                {
                    return Err(ctx.err(
                        ctx.loc.stage_field(i, "ports"),
                        Problem::DuplicatePort {
                            stage: name.clone(),
                            port: d.name.clone(),
                            direction: d.direction,
                        },
                        "port names must be unique per direction".into(),
                    ));
                }
                ports.push(Port {
                    name: d.name.clone(),
                    direction: d.direction,
                    message: d.message,
                    required: d.direction == Direction::In && d.required,
                    many: d.direction == Direction::In && d.many,
                });
            }
            let path = resolve_exec(exec, base_dir);
            check_exec(&path).map_err(|missing| {
                let shown = path.display().to_string();
                let (problem, hint) = if missing {
                    (
                        Problem::ExecNotFound {
                            stage: name.clone(),
                            path: shown,
                        },
                        format!(
                            "a relative exec path is relative to the graph file's folder ({}); \
                             a bare program name is looked up in {} and then in PATH; build \
                             the program first or fix the path",
                            base_dir.display(),
                            stage_dir().display()
                        ),
                    )
                } else {
                    (
                        Problem::ExecNotExecutable {
                            stage: name.clone(),
                            path: shown.clone(),
                        },
                        format!("make it executable: chmod +x {shown}"),
                    )
                };
                ctx.err(ctx.loc.stage_field(i, "exec"), problem, hint)
            })?;
            Ok(ValidStage {
                name: name.clone(),
                source: StageSource::Exec(path),
                params: stage.params.clone(),
                restart: stage.restart.clone(),
                ports,
            })
        }
        _ => Err(ctx.err(
            ctx.loc.stage(i),
            Problem::StageSource {
                stage: name.clone(),
            },
            format!(
                "write `kind: \"...\"` for a built-in stage ({}) or `exec: \"path\"` with \
                 `ports` for a program",
                catalogue::kind_names()
            ),
        )),
    }
}

/// The folder of the built-in stage executables (`facetrack-<kind>`): `FACETRACK_STAGE_DIR`,
/// else the folder of the running program.
pub fn stage_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("FACETRACK_STAGE_DIR") {
        return PathBuf::from(d);
    }
    std::env::current_exe()
        .ok()
        .and_then(|p| p.parent().map(Path::to_path_buf))
        .unwrap_or_else(|| PathBuf::from("."))
}

/// Where an `exec` path points: an absolute path as is; a bare program name (no `/`) in
/// [`stage_dir`] (next to `facetrack`, where `cargo build` puts the shipped custom stages),
/// then in `PATH`; any other relative path against the graph file's folder.
pub fn resolve_exec(exec: &Path, base_dir: &Path) -> PathBuf {
    if exec.is_absolute() {
        return exec.to_path_buf();
    }
    let bare = exec.components().count() == 1 && !exec.as_os_str().to_string_lossy().contains('/');
    if bare {
        let mut dirs = vec![stage_dir()];
        if let Some(path) = std::env::var_os("PATH") {
            dirs.extend(std::env::split_paths(&path));
        }
        if let Some(found) = dirs
            .iter()
            .map(|d| d.join(exec))
            .find(|p| check_exec(p).is_ok())
        {
            return found;
        }
        return stage_dir().join(exec);
    }
    base_dir.join(exec)
}

/// `Err(true)`: does not exist; `Err(false)`: not an executable file.
fn check_exec(path: &Path) -> Result<(), bool> {
    let meta = std::fs::metadata(path).map_err(|_| true)?;
    if !meta.is_file() {
        return Err(false);
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        if meta.permissions().mode() & 0o111 == 0 {
            return Err(false);
        }
    }
    Ok(())
}

fn param_hint(spec: &ParamSpec) -> String {
    let example = match spec.ty {
        ParamType::Int { min, .. } => min.unwrap_or(0).to_string(),
        ParamType::Float { .. } => "1.0".into(),
        ParamType::Bool => "true".into(),
        ParamType::String | ParamType::Path => "\"...\"".into(),
        ParamType::Enum(values) => format!("\"{}\"", values.first().copied().unwrap_or("")),
    };
    format!(
        "\"{}\" takes {} ({}), e.g. \"{}\": {example}",
        spec.name, spec.ty, spec.doc, spec.name
    )
}

/// Checks `value` against `spec`; the normalised value, or a description of what was
/// found.
pub(crate) fn check_value(spec: &ParamSpec, value: &Value) -> Result<Value, String> {
    let bad = || value.describe();
    match spec.ty {
        ParamType::Int { min, max } => {
            let v = value.as_int().ok_or_else(bad)?;
            if min.is_some_and(|m| v < m) || max.is_some_and(|m| v > m) {
                return Err(bad());
            }
            Ok(Value::Int(v))
        }
        ParamType::Float { min, max } => {
            let v = value.as_f64().ok_or_else(bad)?;
            if !v.is_finite() || min.is_some_and(|m| v < m) || max.is_some_and(|m| v > m) {
                return Err(bad());
            }
            Ok(Value::Float(v))
        }
        ParamType::Bool => value.as_bool().map(Value::Bool).ok_or_else(bad),
        ParamType::String => value
            .as_str()
            .map(|s| Value::String(s.into()))
            .ok_or_else(bad),
        ParamType::Path => match value.as_str() {
            Some(s) if !s.is_empty() => Ok(Value::String(s.into())),
            _ => Err(bad()),
        },
        ParamType::Enum(values) => match value.as_str() {
            Some(s) if values.contains(&s) => Ok(Value::String(s.into())),
            _ => Err(bad()),
        },
    }
}

/// Parses `spec` and applies it (see [`crate::graph::apply_override`]).
pub(crate) fn apply_override(graph: &mut Graph, spec: &str) -> Result<(), GraphError> {
    let err = |problem: Problem, hint: String| GraphError::Override {
        spec: spec.to_string(),
        problem: Box::new(problem),
        hint,
    };
    let parsed = spec
        .split_once('=')
        .and_then(|(key, value)| key.split_once('.').map(|(s, p)| (s, p, value)))
        .filter(|(s, p, _)| !s.is_empty() && !p.is_empty());
    let Some((stage_name, param, raw)) = parsed else {
        return Err(err(
            Problem::MalformedOverride,
            "write --set stage.param=value, e.g. --set capture.input=samples/single_face.mp4"
                .into(),
        ));
    };
    let stage_names: Vec<String> = graph.stages.iter().map(|s| s.name.clone()).collect();
    let Some(stage) = graph.stages.iter_mut().find(|s| s.name == stage_name) else {
        return Err(err(
            Problem::UnknownStage {
                stage: stage_name.into(),
                reference: spec.into(),
            },
            format!("stages: {}", list(stage_names)),
        ));
    };
    let unquoted = raw
        .strip_prefix('"')
        .and_then(|r| r.strip_suffix('"'))
        .unwrap_or(raw);
    let value = match (&stage.kind, &stage.exec) {
        (Some(kind_name), _) => {
            let Some(kind) = catalogue::kind(kind_name) else {
                return Err(err(
                    Problem::UnknownKind {
                        stage: stage_name.into(),
                        kind: kind_name.clone(),
                    },
                    format!("valid kinds: {}", catalogue::kind_names()),
                ));
            };
            let Some(pspec) = kind.param(param) else {
                return Err(err(
                    Problem::UnknownParam {
                        stage: stage_name.into(),
                        kind: kind.name.into(),
                        param: param.into(),
                    },
                    format!(
                        "kind {} takes the parameters: {}",
                        kind.name,
                        list(kind.params.iter().map(|p| p.name))
                    ),
                ));
            };
            let typed = match pspec.ty {
                ParamType::Int { .. } => raw.trim().parse::<i64>().ok().map(Value::Int),
                ParamType::Float { .. } => raw.trim().parse::<f64>().ok().map(Value::Float),
                ParamType::Bool => raw.trim().parse::<bool>().ok().map(Value::Bool),
                ParamType::String | ParamType::Path | ParamType::Enum(_) => {
                    Some(Value::String(unquoted.into()))
                }
            };
            let found = format!("{raw:?}");
            let checked = typed
                .ok_or(found.clone())
                .and_then(|v| check_value(pspec, &v).map_err(|_| found.clone()));
            checked.map_err(|found| {
                err(
                    Problem::ParamType {
                        stage: stage_name.into(),
                        param: param.into(),
                        expected: pspec.ty.to_string(),
                        found,
                    },
                    param_hint(pspec),
                )
            })?
        }
        _ => infer(raw, unquoted),
    };
    stage.params.insert(param.to_string(), value);
    Ok(())
}

fn infer(raw: &str, unquoted: &str) -> Value {
    if raw.starts_with('"') {
        return Value::String(unquoted.into());
    }
    if let Ok(b) = raw.parse::<bool>() {
        Value::Bool(b)
    } else if let Ok(i) = raw.parse::<i64>() {
        Value::Int(i)
    } else if let Some(x) = raw.parse::<f64>().ok().filter(|x| x.is_finite()) {
        Value::Float(x)
    } else {
        Value::String(raw.into())
    }
}

impl Restart {
    /// Whether the stage may be restarted (and so briefly overlap its predecessor).
    pub fn restarts(&self) -> bool {
        self.policy == crate::graph::RestartPolicy::OnFailure && self.max_restarts > 0
    }
}
