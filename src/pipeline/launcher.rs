//! `facetrack run` between processes: one process per stage, over iceoryx2.
//!
//! 1. Validates the graph (with the run's overrides) and checks what the multi-process
//!    run needs (one `capture`, its `done` input linked).
//! 2. Picks a fresh [`RunId`]: every service of the run is named `facetrack/<run>/…`, so
//!    two runs at once never see each other. Creating the launcher's own node removes the
//!    resources of dead nodes left by killed runs (logged).
//! 3. Starts every stage but the capture ([`super::process`] protocol: built-in kinds run
//!    the `facetrack-<kind>` executables next to this program, or in
//!    `FACETRACK_STAGE_DIR`; `exec` stages the graph's program), and waits until each has
//!    written `ready` on its control channel ([`super::control`]); then starts the
//!    capture, so that frame 0 reaches every stage.
//! 4. While the run goes, shows progress (frames, fps) from the sink's final states,
//!    forwards every stage's output prefixed with its name, and watches the processes:
//!    a stage that exits with an error, is killed, or stalls (busy on one message, or
//!    stopped, past its `stall_ms`: it is killed) is restarted when its `restart` policy
//!    allows it ([`super::recovery`]: after the backoff, the dead node's resources are
//!    removed, the new process gets `FACETRACK_RESTART` (the capture also
//!    `FACETRACK_RESUME_FRAME`), and once it is ready the run's recovery event makes
//!    every stage send its last messages again). Otherwise, or once the budget
//!    (`max_restarts` within `window_s`) is spent, the run stops (shutdown event to every
//!    stage, a kill after a grace period) and fails naming the stage and its error.
//!    Ctrl-C stops the run and exits 130.
//! 5. At the end, gathers each stage's profile into a [`RunProfile`] (the printed table;
//!    report.json and trace.json with `--profile DIR`) and checks that every captured
//!    frame reached the sink.
//!
//! The only timed wake-up is the launcher's own 4 Hz check of its children (exit status,
//! stalls and progress line); the stages wait on events only.

use std::collections::HashMap;
use std::io::{BufRead, BufReader, IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crossbeam_channel::{unbounded, Receiver, Sender};
use thiserror::Error;

use super::control;
use super::ipc::{IpcError, IpcNode, RunId, ShutdownReason, Subscriber, Waiter, Wake};
use super::messages::FinalStateMsg;
use super::process::service_config;
use super::profile::{ProfileError, RestartRecord, RunProfile, StageProfile};
use super::recovery;
use crate::graph::{GraphError, StageSource, ValidGraph, Value};

mod command;
mod progress;
mod supervise;
use command::stage_program;
use supervise::{supervise, Setting};

/// Errors of a multi-process run.
#[derive(Debug, Error)]
pub enum LaunchError {
    /// The graph is invalid.
    #[error(transparent)]
    Graph(#[from] GraphError),
    /// The graph cannot run between processes.
    #[error("{file}: {reason}")]
    Unsupported {
        /// The graph file.
        file: String,
        /// Why, and what to change.
        reason: String,
    },
    /// A stage executable is missing.
    #[error(
        "stage `{stage}`: executable {} not found; build the stages (`cargo build --release`) \
         or set FACETRACK_STAGE_DIR to the folder holding facetrack-{kind}",
        path.display()
    )]
    MissingExecutable {
        /// The stage.
        stage: String,
        /// Its kind.
        kind: String,
        /// Where it was looked for.
        path: PathBuf,
    },
    /// A stage could not be started.
    #[error("stage `{stage}`: cannot start {}: {source}", path.display())]
    Spawn {
        /// The stage.
        stage: String,
        /// The program.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// A stage failed.
    #[error("stage `{stage}` failed ({status}): {message}")]
    StageFailed {
        /// The stage.
        stage: String,
        /// Its exit status.
        status: String,
        /// Its last error line.
        message: String,
    },
    /// A stage kept failing: its restart budget is spent.
    #[error(
        "stage `{stage}` failed ({status}) after {restarts} restart(s) within {window_s} s, \
         its restart budget (`max_restarts`); its last error: {message}"
    )]
    RestartBudget {
        /// The stage.
        stage: String,
        /// Restarts within the window.
        restarts: u32,
        /// The window, seconds.
        window_s: u64,
        /// Its last exit status.
        status: String,
        /// Its last error line.
        message: String,
    },
    /// Every stage waited with no frame written, even after each was asked to send its
    /// last messages again: a message the run needs was lost (a bug).
    #[error(
        "the run stopped: no frame written after frame {frames} for {seconds:.1} s while \
         every stage waited, and again after each was asked to send its last messages \
         again; waiting: {waiting}. This is a bug: report it with the output above"
    )]
    NoProgress {
        /// Frames written when it stopped.
        frames: u64,
        /// How long nothing moved, seconds.
        seconds: f64,
        /// What each stage waited for (`stage: what; ...`).
        waiting: String,
    },
    /// A stage did not become ready in time.
    #[error(
        "stage `{stage}` did not write `ready` on its control channel (fd 3, \
         FACETRACK_CONTROL_FD; docs/pipeline.md) within {seconds} s{hint}"
    )]
    NotReady {
        /// The stage.
        stage: String,
        /// The timeout, seconds.
        seconds: f64,
        /// What the stage did instead, if it is known (`ready` printed on stdout).
        hint: String,
    },
    /// The user interrupted the run.
    #[error("interrupted ({0:?}); every stage was stopped")]
    Interrupted(ShutdownReason),
    /// Frames went missing between capture and sink.
    #[error("{frames_in} frames captured but {frames_out} written by the sink")]
    Unaccounted {
        /// Frames produced by the capture.
        frames_in: u64,
        /// Rows written by the sink.
        frames_out: u64,
    },
    /// The transport failed in the launcher.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// Writing the profile failed.
    #[error(transparent)]
    Profile(#[from] ProfileError),
}

/// Options of [`launch`].
#[derive(Debug, Clone, Default)]
pub struct LaunchOptions {
    /// Overrides `stage.param=value`, applied in order (every stage gets them too).
    pub sets: Vec<String>,
    /// Write report.json and trace.json here (and keep per-message trace events).
    pub profile_dir: Option<PathBuf>,
    /// Where the built-in stage executables are (default: `FACETRACK_STAGE_DIR`, else
    /// the folder of the running program).
    pub stage_dir: Option<PathBuf>,
    /// Print progress and the stages' output on stderr.
    pub verbose: bool,
    /// Before starting the capture, let the ready stages idle this long and measure the
    /// CPU time each uses meanwhile ([`LaunchReport::idle_cpu`]).
    pub idle_probe: Option<Duration>,
    /// How long a stage process may take to say `ready` on its control channel (its
    /// model loads included) before the run stops; `None`: 60 s.
    pub ready_timeout: Option<Duration>,
}

/// What a multi-process run did.
#[derive(Debug, Clone)]
pub struct LaunchReport {
    /// The run id (in every service name).
    pub run: RunId,
    /// Frames produced by the capture.
    pub frames_in: u64,
    /// Rows written by the sink.
    pub frames_out: u64,
    /// Every stage's profile, the end-to-end numbers and the table.
    pub profile: RunProfile,
    /// Wall time from the first stage started to the last one ended, seconds.
    pub wall_s: f64,
    /// The stages' stdout lines other than the protocol's (stage, line), in order.
    pub stdout_lines: Vec<(String, String)>,
    /// With [`LaunchOptions::idle_probe`]: per stage (but the capture), the CPU time it
    /// used while idle and waiting for frame 0, as a percentage of one core.
    pub idle_cpu: Vec<(String, f64)>,
}

/// CPU time (user + system) of process `pid` so far, from /proc (USER_HZ = 100).
fn cpu_of(pid: u32) -> Option<Duration> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let ns = super::profile::parse_proc_stat_cpu_ns(&stat)?;
    Some(Duration::from_nanos(ns))
}

/// The executable of built-in `kind`: `facetrack-<kind without -fused>`.
pub fn stage_executable(dir: &Path, kind: &str) -> PathBuf {
    dir.join(format!(
        "facetrack-{}",
        kind.strip_suffix("-fused").unwrap_or(kind)
    ))
}

/// The folder of the built-in stage executables (see [`crate::graph::stage_dir`]).
pub fn default_stage_dir() -> PathBuf {
    crate::graph::stage_dir()
}

/// Runs the graph at `graph_path` with one process per stage; see the module
/// documentation.
pub fn launch(graph_path: &Path, opts: &LaunchOptions) -> Result<LaunchReport, LaunchError> {
    super::process::quiet_iceoryx2();
    let graph = crate::graph::load_with_overrides(graph_path, &opts.sets)?;
    let unsupported = |reason: String| LaunchError::Unsupported {
        file: graph.file.clone(),
        reason,
    };
    let captures: Vec<usize> = (0..graph.stages.len())
        .filter(|&i| graph.stages[i].kind_name() == "capture")
        .collect();
    let [capture] = captures[..] else {
        return Err(unsupported(format!(
            "a multi-process run needs exactly one `capture` stage, the graph has {}",
            captures.len()
        )));
    };
    let capture_name = graph.stages[capture].name.clone();
    if graph.links_to(&capture_name, "done").next().is_none() {
        return Err(unsupported(format!(
            "between processes the capture paces itself on the final states coming back: \
             add the link (\"sink.final\", \"{capture_name}.done\")"
        )));
    }
    let sink = graph.stages.iter().position(|s| s.kind_name() == "sink");
    let stage_dir = opts.stage_dir.clone().unwrap_or_else(default_stage_dir);

    let run = RunId::generate();
    let node = IpcNode::new(run, "launcher", graph.limits.max_nodes)?;
    if opts.verbose {
        eprintln!(
            "facetrack run: run {run}, {} stages of {} (standalone subscribers: --run {run})",
            graph.stages.len(),
            graph.file
        );
    }
    if opts.verbose {
        // Only the executables the graph names run: say which, resolved.
        let programs = (0..graph.stages.len())
            .map(|i| {
                stage_program(&graph, i, &stage_dir)
                    .map(|p| format!("{}={}", graph.stages[i].name, p.display()))
            })
            .collect::<Result<Vec<_>, _>>()?;
        eprintln!("facetrack run: executables: {}", programs.join(", "));
    }
    let cleaned = node.startup_cleanup();
    if cleaned.removed > 0 {
        eprintln!(
            "facetrack run: removed the stale resources of {} dead node(s) of earlier runs: {}",
            cleaned.removed,
            cleaned.removed_names.join(", ")
        );
    }
    if cleaned.failed > 0 {
        eprintln!(
            "facetrack run: could not remove the stale resources of {} dead node(s): {}; \
             remove them with a later run, or delete /tmp/iceoryx2 and /dev/shm/iox2_* when \
             no facetrack runs",
            cleaned.failed,
            cleaned.failed_names.join(", ")
        );
    }
    // Runs killed before they could remove their run folder.
    let stale = recovery::remove_stale_run_dirs(|r| {
        super::ipc::nodes_of_run(r).is_ok_and(|n| !n.is_empty())
    });
    if !stale.is_empty() {
        eprintln!(
            "facetrack run: removed {} run folder(s) of runs that were killed: {}",
            stale.len(),
            stale
                .iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    // The run folder: what a restarted process needs, every stage's heartbeat for the
    // stall check, and the trackers reference-update trains on faces it finds again.
    let dir = recovery::run_dir_for(run);
    std::fs::create_dir_all(&dir).map_err(|source| LaunchError::Spawn {
        stage: "launcher".into(),
        path: dir.clone(),
        source,
    })?;
    let set = Setting {
        graph_path,
        graph: &graph,
        opts,
        stage_dir: &stage_dir,
        run,
        node: &node,
        run_dir: Some(dir.clone()),
    };
    let result = supervise(set, capture, sink);
    let _ = std::fs::remove_dir_all(&dir);
    result
}
