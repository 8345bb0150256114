//! How the launcher starts a stage process: which program (a built-in stage's
//! executable, this program for a kind it registered, or the graph's `exec` program),
//! its command line and environment (the [`crate::pipeline::process`] protocol), and what
//! a restarted one is told.

use super::*;

/// The executable of stage `index`: the built-in kind's next to facetrack (or in
/// `stage_dir`), this program for a kind it registered, or the graph's `exec` program.
pub(super) fn stage_program(
    graph: &ValidGraph,
    index: usize,
    stage_dir: &Path,
) -> Result<PathBuf, LaunchError> {
    let s = &graph.stages[index];
    Ok(match &s.source {
        // A kind the running program registered runs in this program itself
        // (`process::serve_registered`).
        StageSource::Kind(k) if !crate::graph::catalogue::is_builtin(k.name) => {
            std::env::current_exe().map_err(|e| LaunchError::Spawn {
                stage: s.name.clone(),
                path: PathBuf::from("(this program)"),
                source: e,
            })?
        }
        StageSource::Kind(k) => {
            let p = stage_executable(stage_dir, k.name);
            if !p.is_file() {
                return Err(LaunchError::MissingExecutable {
                    stage: s.name.clone(),
                    kind: k.name.strip_suffix("-fused").unwrap_or(k.name).to_string(),
                    path: p,
                });
            }
            p
        }
        StageSource::Exec(p) => p.clone(),
    })
}

/// How a stage process is started again: its restart count, the run folder, and for
/// the capture the frame to resume at.
#[derive(Debug, Clone, Default)]
pub(super) struct Restarting {
    pub(super) run_dir: Option<PathBuf>,
    pub(super) restart: u32,
    pub(super) resume_frame: u64,
}

/// The command line of stage `index` (the [`crate::pipeline::process`] protocol).
pub(super) fn stage_command(
    graph_path: &Path,
    graph: &ValidGraph,
    index: usize,
    run: RunId,
    opts: &LaunchOptions,
    stage_dir: &Path,
    restarting: &Restarting,
) -> Result<Command, LaunchError> {
    let s = &graph.stages[index];
    let program = stage_program(graph, index, stage_dir)?;
    let mut cmd = Command::new(&program);
    cmd.arg("--graph")
        .arg(graph_path)
        .arg("--stage")
        .arg(&s.name)
        .arg("--run")
        .arg(run.to_string());
    for set in &opts.sets {
        cmd.arg("--set").arg(set);
    }
    if opts.profile_dir.is_some() {
        cmd.arg("--trace");
    }
    if matches!(s.source, StageSource::Exec(_)) {
        for (k, v) in &s.params {
            cmd.arg("--param").arg(format!("{k}={}", value_text(v)));
        }
        for p in s
            .ports
            .iter()
            .filter(|p| p.direction == crate::graph::Direction::In)
        {
            for l in graph.links_to(&s.name, &p.name) {
                let port = graph.service_port(&l.from.stage, &l.from.port, &s.name);
                let service = crate::pipeline::ipc::service_name(run, &l.from.stage, &port)?;
                cmd.arg("--input").arg(format!("{}={service}", p.name));
            }
        }
    }
    if let Some(dir) = &restarting.run_dir {
        cmd.env(recovery::RUN_DIR_ENV, dir);
    }
    if restarting.restart > 0 {
        cmd.env(recovery::RESTART_ENV, restarting.restart.to_string())
            .env(recovery::RESUME_ENV, restarting.resume_frame.to_string());
    }
    // The kinds this program registered: every stage process validates the same graph.
    if let Some(kinds) = crate::graph::catalogue::export_registered() {
        cmd.env(crate::graph::catalogue::KINDS_ENV, kinds);
    }
    cmd.env("FACETRACK_RUN_ID", run.to_string())
        .env("FACETRACK_STAGE", &s.name)
        .env("FACETRACK_GRAPH", graph_path)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    Ok(cmd)
}

fn value_text(v: &Value) -> String {
    match v {
        Value::Bool(b) => b.to_string(),
        Value::Int(i) => i.to_string(),
        Value::Float(x) => x.to_string(),
        Value::String(s) => s.clone(),
    }
}
