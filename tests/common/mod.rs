//! Helpers shared by the integration tests that drive the `facetrack` binary.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use facetrack::io::states_csv::{read_states, StateRow};

/// The `facetrack` binary under test.
pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_facetrack"))
}

/// A fresh, empty temporary folder unique to this test process and `name`.
pub fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ft-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// `facetrack track --input VIDEO --init INIT --out OUT --correct-every 0`: the paper's
/// tracker (without the drift correction, which `track` has by default), the library side
/// of the paper graphs (`pipelines/paper.ron`, `in-process.ron`, `fused.ron`).
pub fn track_cmd(video: &Path, init: &Path, out: &Path) -> Command {
    let mut c = bin();
    c.arg("track")
        .arg("--input")
        .arg(video)
        .arg("--init")
        .arg(init)
        .arg("--out")
        .arg(out)
        .args(["--correct-every", "0"]);
    c
}

/// How long a test waits for a command (a `facetrack run` with its stage processes
/// included) to end before it kills it and fails: a run that hangs fails its test in
/// minutes with what it printed, instead of holding CI until its time limit. The
/// longest command of the suite takes about 60 s on a loaded 2-core CI machine.
pub const DEADLINE: Duration = Duration::from_secs(300);

/// The pids of the processes descended from `pid` (from /proc: their parent pids).
pub fn descendants(pid: i32) -> Vec<i32> {
    let mut parents: Vec<(i32, i32)> = Vec::new();
    for e in std::fs::read_dir("/proc").into_iter().flatten().flatten() {
        let Ok(p) = e.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(e.path().join("stat")) else {
            continue;
        };
        // `pid (comm) state ppid ...`: the command may hold spaces and parentheses.
        let Some(after) = stat.rfind(')').map(|i| &stat[i + 1..]) else {
            continue;
        };
        if let Some(ppid) = after.split_whitespace().nth(1).and_then(|v| v.parse().ok()) {
            parents.push((p, ppid));
        }
    }
    let mut found = vec![pid];
    let mut i = 0;
    while i < found.len() {
        let parent = found[i];
        found.extend(
            parents
                .iter()
                .filter(|(_, pp)| *pp == parent)
                .map(|(p, _)| *p),
        );
        i += 1;
    }
    found.remove(0);
    found
}

/// The command line of process `pid`, its arguments joined by spaces.
fn cmdline(pid: i32) -> String {
    std::fs::read(format!("/proc/{pid}/cmdline"))
        .map(|b| {
            b.split(|&c| c == 0)
                .filter(|a| !a.is_empty())
                .map(|a| String::from_utf8_lossy(a).into_owned())
                .collect::<Vec<_>>()
                .join(" ")
        })
        .unwrap_or_default()
}

/// Waits until `child` exits, at most [`DEADLINE`]. Past it, SIGKILLs `child` and every
/// process under it (a launcher's stages), then panics naming `what`, the processes
/// that were still there and `output` (joined once they are gone: the text they wrote).
pub fn wait_within<T: std::fmt::Display + Default>(
    child: &mut std::process::Child,
    what: &str,
    output: std::thread::JoinHandle<T>,
) -> (std::process::ExitStatus, T) {
    wait_for(child, what, output, DEADLINE)
}

/// [`wait_within`] with the deadline `limit`.
pub fn wait_for<T: std::fmt::Display + Default>(
    child: &mut std::process::Child,
    what: &str,
    output: std::thread::JoinHandle<T>,
    limit: Duration,
) -> (std::process::ExitStatus, T) {
    let t = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return (status, output.join().unwrap());
        }
        if t.elapsed() > limit {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    // The processes under it are found first (once it is gone they have another parent),
    // and it is killed first (a launcher would start a killed stage again).
    let pid = child.id() as i32;
    let under = descendants(pid);
    let mut alive = vec![format!("{pid} {}", cmdline(pid))];
    alive.extend(under.iter().map(|p| format!("{p} {}", cmdline(*p))));
    let _ = child.kill();
    let _ = child.wait();
    for p in under {
        // SAFETY: kill(2) on a pid just read; no memory is involved.
        unsafe { libc::kill(p, libc::SIGKILL) };
    }
    let text = output.join().unwrap_or_default();
    panic!(
        "{what} did not end within {} s; killed:\n{}\nits output:\n{text}",
        limit.as_secs_f64(),
        alive.join("\n")
    );
}

/// A command's two output streams, shown one after the other.
#[derive(Default)]
struct Streams {
    stdout: String,
    stderr: String,
}

impl std::fmt::Display for Streams {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}{}", self.stdout, self.stderr)
    }
}

/// Runs `cmd` with stdout and stderr collected, within [`wait_within`]'s deadline;
/// returns its status and its two streams.
fn output_within(cmd: &mut Command) -> (std::process::ExitStatus, Streams) {
    use std::io::Read;
    use std::process::Stdio;
    let mut child = cmd
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let read_all = |mut r: Box<dyn Read + Send>| {
        std::thread::spawn(move || {
            let mut s = Vec::new();
            let _ = r.read_to_end(&mut s);
            String::from_utf8_lossy(&s).into_owned()
        })
    };
    let out = read_all(Box::new(child.stdout.take().unwrap()));
    let err = read_all(Box::new(child.stderr.take().unwrap()));
    let both = std::thread::spawn(move || Streams {
        stdout: out.join().unwrap_or_default(),
        stderr: err.join().unwrap_or_default(),
    });
    wait_within(&mut child, &format!("{cmd:?}"), both)
}

/// Runs `cmd`, asserts success, returns stdout followed by stderr.
pub fn run_ok(cmd: &mut Command) -> String {
    let (status, out) = output_within(cmd);
    let text = out.to_string();
    assert!(status.success(), "{cmd:?} failed:\n{text}");
    text
}

/// Runs `cmd`, asserts failure without a panic, returns stderr.
pub fn run_err(cmd: &mut Command) -> String {
    let (status, out) = output_within(cmd);
    let text = out.stderr;
    assert!(!status.success(), "{cmd:?} should fail");
    assert!(!text.contains("panicked"), "{cmd:?} panicked:\n{text}");
    text
}

/// Runs `cmd` with stdout and stderr collected, within the deadline: `cmd.output()`
/// for commands that start a run.
pub fn output_of(cmd: &mut Command) -> std::process::Output {
    let (status, out) = output_within(cmd);
    std::process::Output {
        status,
        stdout: out.stdout.into_bytes(),
        stderr: out.stderr.into_bytes(),
    }
}

/// Frames of the reference sequence.
pub const FRAMES: usize = 60;

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The synthetic sequence and the library tracker's states on it, made once.
pub struct Reference {
    /// The rendered video.
    pub video: PathBuf,
    /// Its init file.
    pub init: PathBuf,
    /// The library tracker's states on it.
    pub states: Vec<StateRow>,
}

pub fn reference() -> &'static Reference {
    static R: OnceLock<Reference> = OnceLock::new();
    R.get_or_init(|| talk_reference(FRAMES, "ref"))
}

/// A synthetic `talk` sequence of `frames` frames (in the temporary folder `name`) and
/// the library tracker's states on it.
pub fn talk_reference(frames: usize, name: &str) -> Reference {
    let d = tmp(name);
    let (syn, trk) = (d.join("syn"), d.join("trk"));
    synth_then_track(&syn, &trk, frames, None);
    Reference {
        video: syn.join("video.avi"),
        init: syn.join("init.ron"),
        states: read_states(&trk.join("states.csv")).unwrap(),
    }
}

/// `facetrack synth --scenario talk` of `frames` frames (with `seed`, else the synth's
/// default) into `syn`, then `facetrack track` of its video from its init file into
/// `trk` (whose states.csv is the library's answer).
pub fn synth_then_track(syn: &Path, trk: &Path, frames: usize, seed: Option<u64>) {
    let mut synth = bin();
    synth
        .args(["synth", "--scenario", "talk", "--frames"])
        .arg(frames.to_string())
        .arg("--out")
        .arg(syn);
    if let Some(seed) = seed {
        synth.arg("--seed").arg(seed.to_string());
    }
    run_ok(&mut synth);
    run_ok(&mut track_cmd(
        &syn.join("video.avi"),
        &syn.join("init.ron"),
        trk,
    ));
}

/// Largest |Δ| over every parameter and residual of every frame; asserts the rows
/// line up (frame numbers, statuses).
pub fn max_delta(a: &[StateRow], b: &[StateRow]) -> f64 {
    assert_eq!(a.len(), b.len(), "row counts");
    let mut worst = 0.0f64;
    for (x, y) in a.iter().zip(b) {
        assert_eq!(x.frame, y.frame);
        assert_eq!(x.status, y.status, "frame {}", x.frame);
        for (i, (p, q)) in x.state.iter().zip(&y.state).enumerate() {
            let d = (p - q).abs();
            assert!(d <= 1e-5, "frame {} parameter {i}: {p} vs {q}", x.frame);
            worst = worst.max(d);
        }
        for (p, q) in x.vertices.iter().zip(&y.vertices) {
            assert!((p[0] - q[0]).abs() <= 1e-3 && (p[1] - q[1]).abs() <= 1e-3);
        }
    }
    worst
}

/// `facetrack run FILE` on the reference sequence, writing to `out`.
pub fn run_cmd(file: &str, r: &Reference, out: &Path) -> std::process::Command {
    let mut c = bin();
    c.arg("run")
        .arg(root().join(file))
        .arg("--input")
        .arg(&r.video)
        .arg("--init")
        .arg(&r.init)
        .arg("--out")
        .arg(out);
    c
}

/// A `facetrack run` going on: the launcher's process, its run id, and the thread that
/// collects its stderr (joined: the whole text).
pub struct LiveRun {
    /// The launcher.
    pub child: std::process::Child,
    /// The run id it announced.
    pub run: facetrack::pipeline::ipc::RunId,
    /// Collects stderr until the launcher exits.
    pub stderr: std::thread::JoinHandle<String>,
}

/// The run id the launcher announces on stderr.
pub fn run_id_of(stderr_line: &str) -> Option<facetrack::pipeline::ipc::RunId> {
    let rest = stderr_line.strip_prefix("facetrack run: run ")?;
    rest.split(',').next()?.parse().ok()
}

impl LiveRun {
    /// Waits for the launcher to exit (within [`DEADLINE`], else the run is killed and
    /// the test fails with its stderr); its status and whole stderr.
    pub fn finish(self) -> (std::process::ExitStatus, String) {
        let LiveRun {
            mut child,
            run,
            stderr,
        } = self;
        wait_within(&mut child, &format!("run {run}"), stderr)
    }
}

/// Spawns `cmd` (a `facetrack run` of the seven-stage `pipelines/paper.ron`) with stderr piped and waits
/// until every stage is up: the capture, started last, has its node, and the run has
/// its eight nodes (seven stages and the launcher).
pub fn start_run(cmd: &mut Command) -> LiveRun {
    use std::io::{BufRead, BufReader};
    use std::time::{Duration, Instant};
    let mut child = cmd.stderr(std::process::Stdio::piped()).spawn().unwrap();
    let stderr = child.stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    let stderr = std::thread::spawn(move || {
        let mut all = String::new();
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            if let Some(id) = run_id_of(&line) {
                let _ = tx.send(id);
            }
            all += &line;
            all += "\n";
        }
        all
    });
    let run = rx
        .recv_timeout(Duration::from_secs(60))
        .expect("the launcher announces its run id");
    let t = Instant::now();
    let mut alive = Vec::new();
    while t.elapsed() < Duration::from_secs(60) {
        alive = facetrack::pipeline::ipc::nodes_of_run(run).unwrap();
        if alive.iter().any(|n| n.ends_with("/capture")) {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    assert_eq!(alive.len(), 8, "seven stages and the launcher: {alive:?}");
    LiveRun { child, run, stderr }
}

/// The pid of stage `stage`'s process in run `run` (from /proc: its command line has
/// `--stage NAME` and `--run RUN`).
pub fn stage_pid(run: facetrack::pipeline::ipc::RunId, stage: &str) -> Option<i32> {
    let run = run.to_string();
    for e in std::fs::read_dir("/proc").ok()?.flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(cmd) = std::fs::read(e.path().join("cmdline")) else {
            continue;
        };
        let args: Vec<&[u8]> = cmd.split(|&b| b == 0).collect();
        let has = |flag: &str, value: &str| {
            args.windows(2)
                .any(|w| w[0] == flag.as_bytes() && w[1] == value.as_bytes())
        };
        if has("--stage", stage) && has("--run", &run) {
            return Some(pid);
        }
    }
    None
}

/// Rows in `states.csv` so far (whole lines, header excluded).
pub fn rows_written(states: &Path) -> usize {
    std::fs::read(states)
        .map(|b| b.iter().filter(|&&c| c == b'\n').count().saturating_sub(1))
        .unwrap_or(0)
}

/// The pid of the process of stage `stage` whose command line names `dir` (the run's
/// `--set` overrides, passed to every stage, do): for runs whose launcher announces no
/// run id.
pub fn stage_pid_in(stage: &str, dir: &Path) -> Option<i32> {
    let dir = dir.display().to_string();
    for e in std::fs::read_dir("/proc").ok()?.flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(cmd) = std::fs::read(e.path().join("cmdline")) else {
            continue;
        };
        let args: Vec<String> = cmd
            .split(|&b| b == 0)
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect();
        let is_stage = args.windows(2).any(|w| w[0] == "--stage" && w[1] == stage);
        if is_stage && args.iter().any(|a| a.contains(&dir)) {
            return Some(pid);
        }
    }
    None
}

/// Runs `cmd` (a run whose launcher announces no run id), and once `file` has `rows`
/// rows SIGKILLs the process of stage `stage` (found by [`stage_pid_in`] `dir`); returns
/// the launcher's exit status and its whole stderr.
pub fn run_killing(
    cmd: &mut Command,
    file: &Path,
    rows: usize,
    stage: &str,
    dir: &Path,
) -> (std::process::ExitStatus, String) {
    use std::io::Read;
    use std::time::{Duration, Instant};
    let mut child = cmd
        .stderr(std::process::Stdio::piped())
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let collect = std::thread::spawn(move || {
        let mut all = String::new();
        let _ = std::io::BufReader::new(stderr).read_to_string(&mut all);
        all
    });
    let t = Instant::now();
    while rows_written(file) < rows {
        assert!(
            t.elapsed() < Duration::from_secs(120),
            "{} did not reach {rows} rows",
            file.display()
        );
        std::thread::sleep(Duration::from_millis(2));
    }
    let pid = stage_pid_in(stage, dir).unwrap_or_else(|| panic!("no process for {stage}"));
    // SAFETY: kill(2) on a pid just read; no memory is involved.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0, "kill {pid}");
    wait_within(&mut child, &format!("{cmd:?}"), collect)
}
