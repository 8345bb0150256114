//! The supervision of a multi-process run (step 4 of [`super`]'s documentation): the
//! stage processes started, watched, restarted and stopped, their output forwarded and
//! their profiles gathered.

use super::command::{stage_command, Restarting};
use super::progress::Progress;
use super::*;

mod watch;
use watch::{all_waiting, idle_probe, kill_stalled, Quiet, Verdict};

enum Event {
    Ready(usize),
    Profile(usize, Box<StageProfile>),
    Stdout(usize, String),
    Stderr(usize, String),
}

struct Running {
    name: String,
    child: Child,
    status: Option<std::process::ExitStatus>,
    last_error: String,
    /// Since when the process has been seen stopped (SIGSTOP).
    stopped_since: Option<Instant>,
}

/// Forwards the lines of stage `i`'s stream `kind` as events.
fn reader<R: std::io::Read + Send + 'static>(
    i: usize,
    stream: R,
    tx: Sender<Event>,
    kind: Stream,
) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        for line in BufReader::new(stream).lines() {
            let Ok(line) = line else { break };
            let ev = match kind {
                Stream::Stdout => Event::Stdout(i, line),
                Stream::Stderr => Event::Stderr(i, line),
                Stream::Control => match control::parse(&line) {
                    Ok(control::ControlLine::Ready) => Event::Ready(i),
                    Ok(control::ControlLine::Profile(p)) => Event::Profile(i, p),
                    Err(e) => Event::Stderr(i, format!("control channel: {e}")),
                },
            };
            if tx.send(ev).is_err() {
                break;
            }
        }
    })
}

/// The three streams the launcher reads of every stage process.
#[derive(Clone, Copy)]
enum Stream {
    Stdout,
    Stderr,
    Control,
}

/// Starts the stages of `set` (`capture`: the capture's index, `sink`: the sink's),
/// watches them (restarting those whose policy says so), and gathers the report.
pub(super) fn supervise(
    set: Setting<'_>,
    capture: usize,
    sink: Option<usize>,
) -> Result<LaunchReport, LaunchError> {
    let (graph, opts, run, node) = (set.graph, set.opts, set.run, set.node);
    // Progress: the sink's republished final states (one of the external subscribers).
    let progress: Option<Subscriber<FinalStateMsg>> = match sink {
        Some(i) => {
            let name = &graph.stages[i].name;
            let cfg = service_config(graph, name, "final");
            Some(node.subscriber::<FinalStateMsg>(name, "final", &cfg)?)
        }
        None => None,
    };
    let waiter = Waiter::new()?;
    let _w1 = progress.as_ref().map(|p| waiter.watch(p)).transpose()?;
    let _w2 = waiter.watch_shutdown(node)?;
    let mut sv = Supervisor::new(set, progress.as_ref());
    let idle_cpu = match sv.start(capture) {
        Ok(idle_cpu) => idle_cpu,
        Err(e) => {
            sv.state.failure.get_or_insert(e);
            Vec::new()
        }
    };
    let interrupted = sv.watch(&waiter)?;
    let capture_name = graph.stages[capture].name.clone();
    let ended = sv.end(interrupted, idle_cpu)?;
    report(graph, opts, run, &capture_name, sink, ended)
}

/// What every stage process of a run is started from.
pub(super) struct Setting<'a> {
    /// The graph file (passed to every stage process).
    pub(super) graph_path: &'a Path,
    /// The graph, validated with the run's overrides.
    pub(super) graph: &'a ValidGraph,
    /// The run's options.
    pub(super) opts: &'a LaunchOptions,
    /// Where the built-in stage executables are.
    pub(super) stage_dir: &'a Path,
    /// The run id.
    pub(super) run: RunId,
    /// The launcher's node.
    pub(super) node: &'a IpcNode,
    /// The run folder (checkpoints, heartbeats, trained trackers).
    pub(super) run_dir: Option<PathBuf>,
}

/// The launcher's side of a run: the stage processes, the threads reading their
/// output, their restart budgets and the progress seen so far.
struct Supervisor<'a> {
    set: Setting<'a>,
    /// The sink's republished final states (the progress line, the restart's frame).
    progress: Option<&'a Subscriber<FinalStateMsg>>,
    tx: Sender<Event>,
    rx: Receiver<Event>,
    running: Vec<Option<Running>>,
    readers: Vec<std::thread::JoinHandle<()>>,
    state: LoopState,
    budget: Vec<Budget>,
    restarts: Vec<RestartRecord>,
    live: Progress,
    t_start: Instant,
    ready_timeout: Duration,
    /// Since when every stage has waited with no frame written ([`Supervisor::quiet`]).
    quiet: Quiet,
}

impl<'a> Supervisor<'a> {
    fn new(set: Setting<'a>, progress: Option<&'a Subscriber<FinalStateMsg>>) -> Self {
        let n = set.graph.stages.len();
        let (tx, rx) = unbounded::<Event>();
        Self {
            progress,
            tx,
            rx,
            running: (0..n).map(|_| None).collect(),
            readers: Vec::new(),
            state: LoopState {
                profiles: HashMap::new(),
                stdout_lines: Vec::new(),
                ready: vec![false; n],
                ready_on_stdout: vec![false; n],
                failure: None,
                verbose: set.opts.verbose,
            },
            budget: (0..n).map(|_| Budget::default()).collect(),
            restarts: Vec::new(),
            live: Progress::default(),
            t_start: Instant::now(),
            ready_timeout: set.opts.ready_timeout.unwrap_or(DEFAULT_READY_TIMEOUT),
            quiet: Quiet::new(Instant::now()),
            set,
        }
    }

    /// The run-wide stall check: when every stage has waited (none busy, none starting,
    /// none stopped; each with a heartbeat) for the longest `stall_ms` of the graph with
    /// no frame written, a message the run needs is gone. The first time the run's
    /// recovery event is raised, so that every stage sends its last messages again (as
    /// after a restart: receivers drop what they had); the second time, with still no
    /// frame written, the run fails with what each stage waits for. Any frame written,
    /// or any stage at work, starts the watch again.
    fn quiet(&mut self) -> Result<(), LaunchError> {
        let limit = self
            .set
            .graph
            .stages
            .iter()
            .map(|s| s.restart.stall_ms)
            .max()
            .unwrap_or(0);
        let waiting = match (self.progress, self.set.run_dir.as_deref()) {
            (Some(_), Some(dir)) if limit > 0 => all_waiting(&self.running, dir),
            _ => None,
        };
        let frames = self.live.frames;
        let limit = Duration::from_millis(limit);
        match self
            .quiet
            .judge(waiting.is_some(), frames, limit, Instant::now())
        {
            Verdict::Fine => Ok(()),
            Verdict::Nudge { seconds } => {
                eprintln!(
                    "facetrack run: warning: no frame written after frame {frames} for \
                     {seconds:.1} s while every stage waits ({}); asking every stage to send \
                     its last messages again",
                    waiting.unwrap_or_default()
                );
                Ok(self.set.node.request_recovery()?)
            }
            Verdict::Stop { seconds } => Err(LaunchError::NoProgress {
                frames,
                seconds,
                waiting: waiting.unwrap_or_default(),
            }),
        }
    }

    /// Starts the process of stage `i`, with the readers of its three streams.
    fn spawn(&mut self, i: usize, restarting: &Restarting) -> Result<(), LaunchError> {
        let set = &self.set;
        let s = &set.graph.stages[i];
        let mut cmd = stage_command(
            set.graph_path,
            set.graph,
            i,
            set.run,
            set.opts,
            set.stage_dir,
            restarting,
        )?;
        let spawn_err = |cmd: &Command, source| LaunchError::Spawn {
            stage: s.name.clone(),
            path: PathBuf::from(cmd.get_program()),
            source,
        };
        let pipe = control::attach(&mut cmd).map_err(|e| spawn_err(&cmd, e))?;
        let mut child = cmd.spawn().map_err(|e| spawn_err(&cmd, e))?;
        let tx = &self.tx;
        self.readers
            .push(reader(i, pipe.started(), tx.clone(), Stream::Control));
        if let Some(out) = child.stdout.take() {
            self.readers
                .push(reader(i, out, tx.clone(), Stream::Stdout));
        }
        if let Some(err) = child.stderr.take() {
            self.readers
                .push(reader(i, err, tx.clone(), Stream::Stderr));
        }
        self.running[i] = Some(Running {
            name: s.name.clone(),
            child,
            status: None,
            last_error: String::new(),
            stopped_since: None,
        });
        Ok(())
    }

    /// Starts every stage but the capture and waits until each is ready (restarting
    /// those that fail on the way, as their policies allow), probes their idle CPU
    /// when asked, then starts the capture. Returns the idle probe's figures.
    fn start(&mut self, capture: usize) -> Result<Vec<(String, f64)>, LaunchError> {
        let first = Restarting {
            run_dir: self.set.run_dir.clone(),
            ..Restarting::default()
        };
        for i in (0..self.running.len()).filter(|&i| i != capture) {
            self.spawn(i, &first)?;
        }
        loop {
            let waited = wait_ready(
                &self.rx,
                &mut self.running,
                &mut self.state,
                |i| i != capture,
                self.ready_timeout,
            );
            match waited {
                Ok(()) => break,
                Err(LaunchError::StageFailed { stage, .. }) => {
                    let i = self.index_of(&stage);
                    match self.running[i].as_ref().and_then(|r| r.status) {
                        Some(st) => self.restart(i, st.to_string())?,
                        None => {
                            return Err(LaunchError::StageFailed {
                                stage,
                                status: "unknown".into(),
                                message: String::new(),
                            })
                        }
                    }
                }
                Err(e) => return Err(e),
            }
        }
        let idle_cpu = match self.set.opts.idle_probe {
            Some(d) => idle_probe(&self.running, d),
            None => Vec::new(),
        };
        self.spawn(capture, &first)?;
        Ok(idle_cpu)
    }

    /// The index of stage `name` in the graph.
    fn index_of(&self, name: &str) -> usize {
        self.set
            .graph
            .stages
            .iter()
            .position(|s| s.name == name)
            .unwrap_or(0)
    }

    /// Takes the final states the sink republished since the last look.
    fn take_progress(&mut self) {
        if let Some(p) = self.progress {
            while let Ok(Some(m)) = p.receive() {
                self.live.add(&m, Instant::now());
            }
        }
    }

    /// Restarts stage `i`, which just failed with `status`, if its policy allows; waits
    /// until the new process is ready, then raises the run's recovery event. Returns the
    /// error that ends the run otherwise.
    fn restart(&mut self, i: usize, status: String) -> Result<(), LaunchError> {
        let graph = self.set.graph;
        let policy = &graph.stages[i].restart;
        let mut status = status;
        loop {
            // Its last words first.
            std::thread::sleep(Duration::from_millis(50));
            drain_events(&self.rx, &mut self.running, &mut self.state);
            let (name, message) = self.running[i]
                .as_ref()
                .map(|r| (r.name.clone(), r.last_error.clone()))
                .unwrap_or_default();
            if !policy.restarts() {
                return Err(LaunchError::StageFailed {
                    stage: name,
                    status,
                    message,
                });
            }
            let window = Duration::from_secs(policy.window_s);
            let b = &mut self.budget[i];
            b.times.retain(|t| t.elapsed() <= window);
            if b.times.len() as u32 >= policy.max_restarts {
                return Err(LaunchError::RestartBudget {
                    stage: name,
                    restarts: b.times.len() as u32,
                    window_s: policy.window_s,
                    status,
                    message,
                });
            }
            b.times.push(Instant::now());
            b.total += 1;
            let (n, in_window) = (b.total, b.times.len());
            self.take_progress();
            let resume_frame = self.live.frames;
            eprintln!(
                "facetrack run: stage `{name}` failed ({status}){}; restart {in_window} of {} \
                 within {} s in {} ms, at frame {resume_frame}",
                if message.is_empty() {
                    String::new()
                } else {
                    format!(": {message}")
                },
                policy.max_restarts,
                policy.window_s,
                policy.backoff_ms
            );
            self.restarts.push(RestartRecord {
                stage: name.clone(),
                restart: n,
                status: status.clone(),
                last_error: message,
                frame: resume_frame,
                at_s: self.t_start.elapsed().as_secs_f64(),
            });
            std::thread::sleep(Duration::from_millis(policy.backoff_ms));
            // The dead process's ports and shared memory go before its successor opens
            // the same services.
            match self.set.node.cleanup_dead_nodes() {
                Ok(c) if c.removed > 0 => eprintln!(
                    "facetrack run: removed the resources of {}",
                    c.removed_names.join(", ")
                ),
                _ => {}
            }
            self.state.ready[i] = false;
            let again = Restarting {
                run_dir: self.set.run_dir.clone(),
                restart: n,
                resume_frame,
            };
            self.spawn(i, &again)?;
            let waited = wait_ready(
                &self.rx,
                &mut self.running,
                &mut self.state,
                |j| j == i,
                self.ready_timeout,
            );
            match waited {
                Ok(()) => break,
                Err(LaunchError::StageFailed { stage, .. }) if stage == graph.stages[i].name => {
                    if let Some(st) = self.running[i].as_ref().and_then(|r| r.status) {
                        status = st.to_string();
                    }
                }
                Err(e) => return Err(e),
            }
        }
        self.set.node.request_recovery()?;
        Ok(())
    }

    /// The run: waits until every process has ended, restarting the stages that fail
    /// while it goes and stopping the run on a failure it cannot restart or a signal.
    /// Returns the signal's reason, if one stopped the run.
    fn watch(&mut self, waiter: &Waiter) -> Result<Option<ShutdownReason>, LaunchError> {
        let node = self.set.node;
        let mut interrupted = None;
        let mut last_print = Instant::now();
        let mut shutdown_at: Option<Instant> = None;
        let is_tty = std::io::stderr().is_terminal();
        if self.state.failure.is_some() {
            let _ = node.request_shutdown();
            shutdown_at = Some(Instant::now());
        }
        let mut ending = false;
        loop {
            // Once the run's shutdown has been seen the waiter reports it at once on
            // every call: then just give the stages a moment to exit (no spinning).
            let wake = if ending {
                std::thread::sleep(Duration::from_millis(20));
                Wake::Deadline
            } else {
                waiter.wait(Some(Duration::from_millis(250)))?
            };
            if let Wake::Shutdown(reason) = wake {
                ending = true;
                if reason != ShutdownReason::Requested && interrupted.is_none() {
                    interrupted = Some(reason);
                    let _ = node.request_shutdown();
                    shutdown_at.get_or_insert_with(Instant::now);
                }
            }
            self.take_progress();
            drain_events(&self.rx, &mut self.running, &mut self.state);
            // Every stage that failed since the last look (each is handled in turn).
            let (mut failed, mut all_done) = reap(&mut self.running);
            let quiet = self.state.failure.is_none() && interrupted.is_none();
            // Stalls: a stage busy on one message, or stopped, past its `stall_ms` is
            // killed and handled as a failure.
            if failed.is_empty() && quiet && !ending {
                let run_dir = self.set.run_dir.as_deref();
                failed.extend(kill_stalled(&mut self.running, self.set.graph, run_dir));
                if failed.is_empty() {
                    if let Err(e) = self.quiet() {
                        self.state.failure = Some(e);
                    }
                }
            }
            for (i, st) in failed {
                if !(self.state.failure.is_none() && interrupted.is_none()) {
                    continue;
                }
                if ending {
                    // The run is ending anyway: the failure is the run's.
                    let r = self.running[i].as_ref();
                    self.state.failure = Some(LaunchError::StageFailed {
                        stage: r.map(|r| r.name.clone()).unwrap_or_default(),
                        status: st,
                        message: r.map(|r| r.last_error.clone()).unwrap_or_default(),
                    });
                    continue;
                }
                // A stage died mid-run: restart it.
                match self.restart(i, st) {
                    Ok(()) => all_done = false,
                    Err(e) => self.state.failure = Some(e),
                }
            }
            if (self.state.failure.is_some() || interrupted.is_some()) && shutdown_at.is_none() {
                let _ = node.request_shutdown();
                shutdown_at = Some(Instant::now());
            }
            if shutdown_at.is_some_and(|t| t.elapsed() > Duration::from_secs(5)) {
                for r in self.running.iter_mut().flatten() {
                    if r.status.is_none() {
                        let _ = r.child.kill();
                    }
                }
            }
            if self.set.opts.verbose && is_tty && last_print.elapsed() > Duration::from_millis(500)
            {
                eprint!("\r{}", self.live.line());
                let _ = std::io::stderr().flush();
                last_print = Instant::now();
            }
            if all_done {
                break;
            }
        }
        if self.set.opts.verbose && is_tty {
            eprintln!();
        }
        Ok(interrupted)
    }

    /// After [`Supervisor::watch`]: the output readers joined and their last lines
    /// handled; the run's error, or what its report is made of.
    fn end(
        self,
        interrupted: Option<ShutdownReason>,
        idle_cpu: Vec<(String, f64)>,
    ) -> Result<Ended, LaunchError> {
        let wall_s = self.t_start.elapsed().as_secs_f64();
        let Supervisor {
            tx,
            rx,
            mut running,
            readers,
            mut state,
            restarts,
            ..
        } = self;
        drop(tx);
        for h in readers {
            let _ = h.join();
        }
        drain_events(&rx, &mut running, &mut state);
        // A stage killed before its error line: report what is known.
        if let Some(reason) = interrupted {
            return Err(LaunchError::Interrupted(reason));
        }
        if let Some(e) = state.failure.take() {
            return Err(e);
        }
        Ok(Ended {
            profiles: state.profiles,
            restarts,
            wall_s,
            stdout_lines: state.stdout_lines,
            idle_cpu,
        })
    }
}

/// What a run that ended without an error leaves for its report.
struct Ended {
    profiles: HashMap<usize, StageProfile>,
    restarts: Vec<RestartRecord>,
    wall_s: f64,
    stdout_lines: Vec<(String, String)>,
    idle_cpu: Vec<(String, f64)>,
}

/// The report of a run that ended without an error: the stages' profiles in graph
/// order (written with `--profile`), and the frames the capture sent and the sink
/// wrote, which must agree.
fn report(
    graph: &ValidGraph,
    opts: &LaunchOptions,
    run: RunId,
    capture_name: &str,
    sink: Option<usize>,
    mut ended: Ended,
) -> Result<LaunchReport, LaunchError> {
    let mut stages = Vec::new();
    for (i, _) in graph.stages.iter().enumerate() {
        if let Some(p) = ended.profiles.remove(&i) {
            stages.push(p);
        }
    }
    let frames_in = stages
        .iter()
        .find(|p| p.stage == capture_name)
        .map(|p| p.frames)
        .unwrap_or(0);
    let frames_out = sink
        .and_then(|i| stages.iter().find(|p| p.stage == graph.stages[i].name))
        .map(|p| p.frames)
        .unwrap_or(0);
    let profile = RunProfile {
        stages,
        frames: frames_out,
        wall_s: ended.wall_s,
        transport: "Ipc".into(),
        graph: graph.file.clone(),
        restarts: ended.restarts,
    };
    if let Some(dir) = &opts.profile_dir {
        profile.write(dir)?;
    }
    if sink.is_some() && frames_in != frames_out {
        return Err(LaunchError::Unaccounted {
            frames_in,
            frames_out,
        });
    }
    Ok(LaunchReport {
        run,
        frames_in,
        frames_out,
        profile,
        wall_s: ended.wall_s,
        stdout_lines: ended.stdout_lines,
        idle_cpu: ended.idle_cpu,
    })
}

/// The processes that ended since the last look: those that failed (with their exit
/// status), and whether every process has ended.
fn reap(running: &mut [Option<Running>]) -> (Vec<(usize, String)>, bool) {
    let mut all_done = true;
    let mut failed = Vec::new();
    for (i, r) in running.iter_mut().enumerate() {
        let Some(r) = r.as_mut() else { continue };
        if r.status.is_none() {
            match r.child.try_wait() {
                Ok(Some(st)) => {
                    r.status = Some(st);
                    if !st.success() {
                        failed.push((i, st.to_string()));
                    }
                }
                Ok(None) => all_done = false,
                Err(_) => {}
            }
        }
    }
    (failed, all_done)
}

/// The restarts of one stage: when (for the window) and how many in all.
#[derive(Debug, Default)]
struct Budget {
    times: Vec<Instant>,
    total: u32,
}

struct LoopState {
    profiles: HashMap<usize, StageProfile>,
    stdout_lines: Vec<(String, String)>,
    ready: Vec<bool>,
    /// Stages that printed `ready` on stdout (not their control channel): the hint of
    /// [`LaunchError::NotReady`].
    ready_on_stdout: Vec<bool>,
    failure: Option<LaunchError>,
    verbose: bool,
}

fn handle(ev: Event, running: &mut [Option<Running>], st: &mut LoopState) {
    let name = |i: usize, running: &[Option<Running>]| {
        running[i]
            .as_ref()
            .map(|r| r.name.clone())
            .unwrap_or_default()
    };
    match ev {
        Event::Ready(i) => st.ready[i] = true,
        Event::Profile(i, p) => {
            st.profiles.insert(i, *p);
        }
        Event::Stdout(i, line) => {
            let n = name(i, running);
            if line == control::READY_LINE {
                st.ready_on_stdout[i] = true;
            }
            if st.verbose {
                println!("[{n}] {line}");
            }
            st.stdout_lines.push((n, line));
        }
        Event::Stderr(i, line) => {
            let n = name(i, running);
            if line.contains("No config file was loaded") || line.contains("Config::global_config")
            {
                return;
            }
            // The last line a stage wrote on stderr is the error shown if it fails; its
            // `info: ` lines (e.g. dead nodes of other runs it removed) are not errors.
            if !is_info(&line) {
                if let Some(r) = running[i].as_mut() {
                    r.last_error = line.clone();
                }
            }
            eprintln!("[{n}] {line}");
        }
    }
}

/// Whether a stage's stderr line is informational (`info: …`), never shown as the
/// stage's last error.
fn is_info(line: &str) -> bool {
    line.starts_with("info: ")
}

fn drain_events(rx: &Receiver<Event>, running: &mut [Option<Running>], st: &mut LoopState) {
    while let Ok(ev) = rx.try_recv() {
        handle(ev, running, st);
    }
}

/// How long a stage may take to say `ready` (its model loads included), unless
/// [`LaunchOptions::ready_timeout`] says otherwise.
pub(super) const DEFAULT_READY_TIMEOUT: Duration = Duration::from_secs(60);

/// Waits until every stage `want(i)` said `ready` on its control channel; fails if one
/// exits first or `timeout` passes.
fn wait_ready(
    rx: &Receiver<Event>,
    running: &mut [Option<Running>],
    st: &mut LoopState,
    want: impl Fn(usize) -> bool,
    timeout: Duration,
) -> Result<(), LaunchError> {
    let deadline = Instant::now() + timeout;
    loop {
        if (0..running.len()).all(|i| !want(i) || running[i].is_none() || st.ready[i]) {
            return Ok(());
        }
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(ev) => handle(ev, running, st),
            Err(_) => {
                let exited = running.iter_mut().enumerate().find_map(|(i, r)| {
                    // Only processes not seen ending yet (a restarted stage's replaced one
                    // is gone; an ended one was handled).
                    let r = r.as_mut().filter(|r| r.status.is_none())?;
                    let status = r.child.try_wait().ok().flatten()?;
                    r.status = Some(status);
                    Some((i, status))
                });
                if let Some((i, status)) = exited {
                    // Collect its last words before reporting.
                    std::thread::sleep(Duration::from_millis(100));
                    while let Ok(ev) = rx.try_recv() {
                        handle(ev, running, st);
                    }
                    let r = running[i].as_ref();
                    return Err(LaunchError::StageFailed {
                        stage: r.map(|r| r.name.clone()).unwrap_or_default(),
                        status: status.to_string(),
                        message: r.map(|r| r.last_error.clone()).unwrap_or_default(),
                    });
                }
                if Instant::now() > deadline {
                    let late = (0..running.len()).find(|&i| want(i) && !st.ready[i]);
                    let stage = late
                        .and_then(|i| running[i].as_ref().map(|r| r.name.clone()))
                        .unwrap_or_default();
                    let hint = match late {
                        Some(i) if st.ready_on_stdout[i] => "; it printed `ready` on stdout, \
                            which is its own output: write it to the file descriptor \
                            $FACETRACK_CONTROL_FD instead"
                            .to_string(),
                        _ => "; if it is only slow to start (a large model to load), give \
                            it longer with `facetrack run --ready-timeout SECONDS`"
                            .to_string(),
                    };
                    return Err(LaunchError::NotReady {
                        stage,
                        seconds: timeout.as_secs_f64(),
                        hint,
                    });
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::watch::{is_stopped, stalled};
    use super::*;

    /// The launcher's view of one running stage `name` (process `child`), not ready yet.
    fn one_stage(name: &str, child: std::process::Child) -> (Vec<Option<Running>>, LoopState) {
        let running = vec![Some(Running {
            name: name.into(),
            child,
            status: None,
            last_error: String::new(),
            stopped_since: None,
        })];
        let st = LoopState {
            profiles: HashMap::new(),
            stdout_lines: Vec::new(),
            ready: vec![false],
            ready_on_stdout: vec![false],
            failure: None,
            verbose: false,
        };
        (running, st)
    }

    #[test]
    fn a_stages_info_lines_never_become_its_last_error() {
        let child = Command::new("true").spawn().unwrap();
        let (mut running, mut st) = one_stage("patch-warp", child);
        let last = |running: &[Option<Running>]| running[0].as_ref().unwrap().last_error.clone();
        // A stage that removed another run's dead node, then was killed: no error to show.
        let info = "info: removed the resources of 1 dead node(s): facetrack/314c/pose-cca";
        handle(Event::Stderr(0, info.into()), &mut running, &mut st);
        assert_eq!(last(&running), "");
        // An error stays the last error when an info line follows it.
        handle(
            Event::Stderr(0, "error: bad frame".into()),
            &mut running,
            &mut st,
        );
        handle(Event::Stderr(0, info.into()), &mut running, &mut st);
        assert_eq!(last(&running), "error: bad frame");
        // Warnings and other lines (a custom stage's own words) do count.
        handle(
            Event::Stderr(0, "fatal: no camera".into()),
            &mut running,
            &mut st,
        );
        assert_eq!(last(&running), "fatal: no camera");
        let _ = running[0].as_mut().unwrap().child.wait();
    }

    #[test]
    fn ready_on_stdout_is_not_ready_and_the_error_says_where_it_goes() {
        let child = Command::new("sleep").arg("5").spawn().unwrap();
        let (mut running, mut st) = one_stage("my-sink", child);
        let (tx, rx) = unbounded();
        tx.send(Event::Stdout(0, "ready".into())).unwrap();
        let e = wait_ready(&rx, &mut running, &mut st, |_| true, Duration::from_secs(1))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("stage `my-sink` did not write `ready` on its control channel (fd 3")
                && e.contains("it printed `ready` on stdout")
                && e.contains("$FACETRACK_CONTROL_FD"),
            "{e}"
        );
        // The same line on the control channel is ready.
        tx.send(Event::Ready(0)).unwrap();
        wait_ready(&rx, &mut running, &mut st, |_| true, Duration::from_secs(1)).unwrap();
        let r = running[0].as_mut().unwrap();
        let _ = r.child.kill();
        let _ = r.child.wait();
    }

    #[test]
    fn a_stage_silent_past_the_timeout_is_named_with_the_option_that_gives_it_longer() {
        let child = Command::new("sleep").arg("5").spawn().unwrap();
        let (mut running, mut st) = one_stage("landmarks", child);
        let (_tx, rx) = unbounded();
        let t = Instant::now();
        let e = wait_ready(
            &rx,
            &mut running,
            &mut st,
            |_| true,
            Duration::from_millis(300),
        )
        .unwrap_err();
        assert!(
            t.elapsed() >= Duration::from_millis(300),
            "{:?}",
            t.elapsed()
        );
        assert!(matches!(e, LaunchError::NotReady { .. }), "{e:?}");
        let e = e.to_string();
        assert!(
            e.contains("stage `landmarks` did not write `ready`")
                && e.contains("within 0.3 s")
                && e.contains("--ready-timeout SECONDS"),
            "{e}"
        );
        let r = running[0].as_mut().unwrap();
        let _ = r.child.kill();
        let _ = r.child.wait();
    }
    #[test]
    fn a_process_stopped_mid_message_is_reported_stopped_not_busy() {
        let dir = std::env::temp_dir().join(format!("ft-stall-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        // No inherited pipes: a stopped child holding the test's stdout would hang
        // whoever reads it, and the guard kills it even if an assertion fails.
        let child = Command::new("sleep")
            .arg("5")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        struct Kill(i32);
        impl Drop for Kill {
            fn drop(&mut self) {
                // SAFETY: kill(2) on our own child's pid; no memory is involved.
                unsafe { libc::kill(self.0, libc::SIGKILL) };
            }
        }
        let _kill = Kill(child.id() as i32);
        let (mut running, _) = one_stage("mouth-cca", child);
        let r = running[0].as_mut().unwrap();
        // Its heartbeat says busy since 2 s ago: it was stopped in the middle of a
        // message, well before the launcher's first look.
        let since = crate::pipeline::messages::monotonic_ns() - 2_000_000_000;
        std::fs::write(recovery::beat_path(&dir, "mouth-cca"), since.to_le_bytes()).unwrap();
        let limit = Duration::from_millis(300);
        // Running: the heartbeat judges it.
        let why = stalled(r, Some(&dir), limit).unwrap();
        assert!(
            why.starts_with("stalled: busy on one message for 2."),
            "{why}"
        );
        // SAFETY: kill(2) on our own child's pid; no memory is involved.
        assert_eq!(unsafe { libc::kill(r.child.id() as i32, libc::SIGSTOP) }, 0);
        let t = Instant::now();
        while !is_stopped(r.child.id()) {
            assert!(t.elapsed() < Duration::from_secs(5), "never seen stopped");
            std::thread::sleep(Duration::from_millis(1));
        }
        // Stopped: timed from the first look, whatever the heartbeat says.
        assert_eq!(stalled(r, Some(&dir), limit), None);
        std::thread::sleep(limit + Duration::from_millis(50));
        let why = stalled(r, Some(&dir), limit).unwrap();
        assert!(
            why.starts_with("stalled: stopped for 0.") && why.ends_with("s (stall_ms 300)"),
            "{why}"
        );
        let _ = r.child.kill();
        let _ = r.child.wait();
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_run_quiet_past_the_limit_is_nudged_once_then_stopped() {
        let t0 = Instant::now();
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        let limit = Duration::from_millis(1000);
        let mut q = Quiet::new(t0);
        // Frames written, or a stage at work: fine, and the quiet starts again.
        assert_eq!(q.judge(true, 5, limit, at(0)), Verdict::Fine);
        assert_eq!(q.judge(false, 5, limit, at(900)), Verdict::Fine);
        assert_eq!(q.judge(true, 5, limit, at(1000)), Verdict::Fine);
        assert_eq!(q.judge(true, 5, limit, at(1900)), Verdict::Fine);
        // Past the limit from the last sign of work (900 ms): the stages are asked to
        // send again.
        assert_eq!(
            q.judge(true, 5, limit, at(2100)),
            Verdict::Nudge { seconds: 1.2 }
        );
        // Quiet again for the limit after that: the run stops, timed from the start.
        assert_eq!(q.judge(true, 5, limit, at(2900)), Verdict::Fine);
        assert_eq!(
            q.judge(true, 5, limit, at(3200)),
            Verdict::Stop { seconds: 2.3 }
        );
        // A nudge that helped (a frame written) is forgotten: the next quiet is nudged.
        let mut q = Quiet::new(t0);
        assert_eq!(q.judge(true, 5, limit, at(0)), Verdict::Fine);
        assert!(matches!(
            q.judge(true, 5, limit, at(1100)),
            Verdict::Nudge { .. }
        ));
        // Work alone after the nudge does not forget it: no frame came.
        assert_eq!(q.judge(false, 5, limit, at(1500)), Verdict::Fine);
        assert_eq!(q.judge(true, 5, limit, at(1600)), Verdict::Fine);
        // Timed from the start of the quiet, before the nudge.
        assert_eq!(
            q.judge(true, 5, limit, at(2700)),
            Verdict::Stop { seconds: 2.7 }
        );
        let mut q = Quiet::new(t0);
        assert_eq!(q.judge(true, 5, limit, at(0)), Verdict::Fine);
        assert!(matches!(
            q.judge(true, 5, limit, at(1100)),
            Verdict::Nudge { .. }
        ));
        assert_eq!(q.judge(true, 6, limit, at(1200)), Verdict::Fine);
        assert!(matches!(
            q.judge(true, 6, limit, at(2300)),
            Verdict::Nudge { .. }
        ));
    }

    #[test]
    fn a_run_is_all_waiting_only_when_every_heartbeat_says_so() {
        let dir = std::env::temp_dir().join(format!("ft-quiet-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let spawn = || {
            Command::new("sleep")
                .arg("5")
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .unwrap()
        };
        let (mut running, _) = one_stage("capture", spawn());
        running.extend(one_stage("sink", spawn()).0);
        let capture = recovery::Beat::create(&recovery::beat_path(&dir, "capture")).unwrap();
        // The sink has no heartbeat yet: not judged.
        assert_eq!(all_waiting(&running, &dir), None);
        let sink = recovery::Beat::create(&recovery::beat_path(&dir, "sink")).unwrap();
        // Both starting (untimed work): not waiting.
        assert_eq!(all_waiting(&running, &dir), None);
        capture.busy().unwrap();
        capture.waiting("a final state on `done`").unwrap();
        sink.busy().unwrap();
        assert_eq!(all_waiting(&running, &dir), None);
        sink.waiting("its next message").unwrap();
        assert_eq!(
            all_waiting(&running, &dir).as_deref(),
            Some("capture: a final state on `done`; sink: its next message")
        );
        // A stopped stage is the stall check's, not this one's.
        let pid = running[1].as_ref().unwrap().child.id();
        // SAFETY: kill(2) on our own child's pid; no memory is involved.
        assert_eq!(unsafe { libc::kill(pid as i32, libc::SIGSTOP) }, 0);
        let t = Instant::now();
        while !is_stopped(pid) {
            assert!(t.elapsed() < Duration::from_secs(5), "never seen stopped");
            std::thread::sleep(Duration::from_millis(1));
        }
        assert_eq!(all_waiting(&running, &dir), None);
        for r in running.iter_mut().flatten() {
            let _ = r.child.kill();
            r.status = r.child.wait().ok();
        }
        // Ended processes: not a run that waits.
        assert_eq!(all_waiting(&running, &dir), None);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_run_stopped_for_no_progress_says_where_it_stood_and_what_each_stage_waited_for() {
        let e = LaunchError::NoProgress {
            frames: 50,
            seconds: 20.4,
            waiting: "capture: a final state on `done`; sink: its next message".into(),
        }
        .to_string();
        assert_eq!(
            e,
            "the run stopped: no frame written after frame 50 for 20.4 s while every stage \
             waited, and again after each was asked to send its last messages again; \
             waiting: capture: a final state on `done`; sink: its next message. This is a \
             bug: report it with the output above"
        );
    }
}
