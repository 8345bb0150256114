//! Errors of graph files and `--set` overrides: one error per mistake, with where it is
//! and a hint.

use crate::graph::catalogue::{Direction, MessageType};

/// A place in a graph file: `file:line:col`, both 1-based.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Location {
    /// The file name as given to [`crate::graph::parse`] or [`crate::graph::load`].
    pub file: String,
    /// Line, from 1.
    pub line: usize,
    /// Column in characters, from 1.
    pub col: usize,
}

impl std::fmt::Display for Location {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}:{}:{}", self.file, self.line, self.col)
    }
}

/// What is wrong, without where (see [`GraphError`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Problem {
    /// The text is not RON, or does not match the schema (unknown or missing field, wrong
    /// value shape). The message is ron's.
    #[error("syntax error: {message}")]
    Syntax {
        /// ron's message.
        message: String,
    },
    /// A stage name is empty, or contains a dot, whitespace or a quote.
    #[error("invalid stage name \"{stage}\"")]
    InvalidStageName {
        /// The name.
        stage: String,
    },
    /// Two stages have the same name.
    #[error("duplicate stage name \"{stage}\"")]
    DuplicateStage {
        /// The name.
        stage: String,
    },
    /// A stage has both `kind` and `exec`, or neither.
    #[error("stage \"{stage}\" must have exactly one of `kind` and `exec`")]
    StageSource {
        /// The stage.
        stage: String,
    },
    /// `kind` names no built-in kind.
    #[error("unknown stage kind \"{kind}\" in stage \"{stage}\"")]
    UnknownKind {
        /// The stage.
        stage: String,
        /// The kind written.
        kind: String,
    },
    /// A built-in stage declares `ports` (they are fixed by its kind).
    #[error("stage \"{stage}\" declares ports, but its kind fixes them")]
    PortsOnBuiltin {
        /// The stage.
        stage: String,
    },
    /// An `exec` stage has no `ports`.
    #[error("exec stage \"{stage}\" declares no ports")]
    MissingPorts {
        /// The stage.
        stage: String,
    },
    /// An `exec` stage declares two ports with the same name and direction.
    #[error("stage \"{stage}\" declares {direction} port \"{port}\" twice")]
    DuplicatePort {
        /// The stage.
        stage: String,
        /// The port.
        port: String,
        /// Its direction.
        direction: Direction,
    },
    /// The `exec` file does not exist.
    #[error("executable of stage \"{stage}\" not found: {path}")]
    ExecNotFound {
        /// The stage.
        stage: String,
        /// The path looked at (resolved against the graph file's folder).
        path: String,
    },
    /// The `exec` file exists but is not an executable file.
    #[error("executable of stage \"{stage}\" is not an executable file: {path}")]
    ExecNotExecutable {
        /// The stage.
        stage: String,
        /// The path looked at.
        path: String,
    },
    /// A parameter the kind does not have.
    #[error("unknown parameter \"{param}\" for stage \"{stage}\" (kind {kind})")]
    UnknownParam {
        /// The stage.
        stage: String,
        /// The kind.
        kind: String,
        /// The parameter written.
        param: String,
    },
    /// A required parameter is missing.
    #[error("missing required parameter \"{param}\" for stage \"{stage}\" (kind {kind})")]
    MissingParam {
        /// The stage.
        stage: String,
        /// The kind.
        kind: String,
        /// The missing parameter.
        param: String,
    },
    /// A parameter value of the wrong type or out of range.
    #[error("parameter \"{param}\" of stage \"{stage}\" must be {expected}, found {found}")]
    ParamType {
        /// The stage.
        stage: String,
        /// The parameter.
        param: String,
        /// What it takes.
        expected: String,
        /// What was given.
        found: String,
    },
    /// A link endpoint that is not `"stage.port"`.
    #[error("malformed link endpoint \"{endpoint}\"")]
    MalformedEndpoint {
        /// The endpoint as written.
        endpoint: String,
    },
    /// A link or override names a stage that does not exist.
    #[error("unknown stage \"{stage}\" in \"{reference}\"")]
    UnknownStage {
        /// The stage name.
        stage: String,
        /// The endpoint or override that names it.
        reference: String,
    },
    /// A link names a port the stage does not have (in that direction).
    #[error("unknown {direction} port \"{port}\" on stage \"{stage}\"")]
    UnknownPort {
        /// The stage.
        stage: String,
        /// The port name.
        port: String,
        /// The direction the link needs there.
        direction: Direction,
    },
    /// The two ends of a link carry different message types.
    #[error("message type mismatch: \"{from}\" sends {from_type} but \"{to}\" takes {to_type}")]
    TypeMismatch {
        /// Source endpoint.
        from: String,
        /// Target endpoint.
        to: String,
        /// Source message type.
        from_type: MessageType,
        /// Target message type.
        to_type: MessageType,
    },
    /// The same link twice.
    #[error("duplicate link \"{from}\" -> \"{to}\"")]
    DuplicateLink {
        /// Source endpoint.
        from: String,
        /// Target endpoint.
        to: String,
    },
    /// A second link into an input that takes one.
    #[error("input \"{to}\" is already fed by \"{first}\"; it takes one link")]
    FanIn {
        /// Target endpoint.
        to: String,
        /// The link already feeding it.
        first: String,
    },
    /// A required input that no link feeds.
    #[error("required input \"{stage}.{port}\" is not connected")]
    UnconnectedInput {
        /// The stage.
        stage: String,
        /// The input port.
        port: String,
    },
    /// Stages that no source stage reaches: a cycle fed by nothing.
    #[error("stage \"{stage}\" is in a cycle that no source feeds: {cycle}")]
    CycleWithoutSource {
        /// The first such stage in file order.
        stage: String,
        /// The cycle, `a -> b -> a`.
        cycle: String,
    },
    /// An explicit limit below what the graph needs, or zero.
    #[error("limit `{name}` = {given} is too small: the graph needs at least {needed}")]
    Limit {
        /// The limit field.
        name: String,
        /// The value given.
        given: usize,
        /// The least value that works.
        needed: usize,
    },
    /// A profiling option out of range.
    #[error("profiling: {message}")]
    Profiling {
        /// What is wrong.
        message: String,
    },
    /// A waiting option out of range.
    #[error("waiting: {message}")]
    Waiting {
        /// What is wrong.
        message: String,
    },
    /// A `--set` argument that is not `stage.param=value`.
    #[error("malformed override")]
    MalformedOverride,
}

/// A graph file or override error. Displays as
/// `file:line:col: <problem>` then `  hint: <hint>` on a second line.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GraphError {
    /// The graph file cannot be read.
    #[error("{path}: cannot read the graph file: {message}; check the path (the default graph is pipeline.ron at the repository root)")]
    Read {
        /// The path.
        path: String,
        /// The I/O error.
        message: String,
    },
    /// A mistake in the graph file.
    #[error("{location}: {problem}\n  hint: {hint}")]
    Invalid {
        /// Where.
        location: Location,
        /// What.
        problem: Box<Problem>,
        /// How to fix it.
        hint: String,
    },
    /// A mistake in a `--set stage.param=value` override.
    #[error("--set {spec}: {problem}\n  hint: {hint}")]
    Override {
        /// The override as given.
        spec: String,
        /// What.
        problem: Box<Problem>,
        /// How to fix it.
        hint: String,
    },
}

impl GraphError {
    /// The problem, unless the file could not be read.
    pub fn problem(&self) -> Option<&Problem> {
        match self {
            GraphError::Read { .. } => None,
            GraphError::Invalid { problem, .. } | GraphError::Override { problem, .. } => {
                Some(problem.as_ref())
            }
        }
    }

    /// Where in the graph file, for file errors.
    pub fn location(&self) -> Option<&Location> {
        match self {
            GraphError::Invalid { location, .. } => Some(location),
            _ => None,
        }
    }

    /// The line in the graph file, for file errors.
    pub fn line(&self) -> Option<usize> {
        self.location().map(|l| l.line)
    }

    /// The hint, unless the file could not be read.
    pub fn hint(&self) -> Option<&str> {
        match self {
            GraphError::Read { .. } => None,
            GraphError::Invalid { hint, .. } | GraphError::Override { hint, .. } => Some(hint),
        }
    }
}
