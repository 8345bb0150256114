//! Faults injected into live seven-process runs (`facetrack run pipelines/paper.ron`, every
//! stage `restart: (policy: OnFailure, ..)`), on a synthetic `talk` clip with an init
//! file:
//!
//! - for each of the seven stage kinds in turn, SIGKILL of that stage's process once the
//!   sink has written a third of the frames: the run ends with exit 0, states.csv has
//!   exactly one row per input frame, in order, and every row equals the uninterrupted
//!   run's (the restarted process takes over the dead one's state: 0 frames to
//!   re-converge); the overlay has every frame; report.json counts the restart;
//! - the same kill with `policy: Never` for that stage fails fast, naming the stage;
//! - a stage that always crashes ends the run non-zero once its restart budget is spent,
//!   naming it and its last error.

mod common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use common::{root, rows_written, run_ok, stage_pid, start_run, tmp};
use facetrack::io::states_csv::{read_states, StateRow};

/// Frames of the clip.
const FRAMES: usize = 150;
/// The kill comes once the sink has written this many rows.
const KILL_AFTER: usize = 50;

struct Clip {
    /// The clip, its init file and the library tracker's states on it.
    r: common::Reference,
    /// An uninterrupted run of the graph.
    uninterrupted: Vec<StateRow>,
}

fn clip() -> &'static Clip {
    static C: OnceLock<Clip> = OnceLock::new();
    C.get_or_init(|| {
        let r = common::talk_reference(FRAMES, "fault-clip");
        let out = tmp("fault-uninterrupted");
        run_ok(&mut common::run_cmd("pipelines/paper.ron", &r, &out));
        Clip {
            uninterrupted: read_states(&out.join("states.csv")).unwrap(),
            r,
        }
    })
}

/// `facetrack run GRAPH` on the clip, writing to `out` (and the profile to `profile`),
/// from the repository root (the graph's relative paths hold).
fn run(graph: &Path, out: &Path, profile: Option<&Path>) -> std::process::Command {
    let mut c = common::run_cmd(&graph.to_string_lossy(), &clip().r, out);
    if let Some(p) = profile {
        c.arg("--profile").arg(p);
    }
    c.current_dir(root());
    c
}

/// Starts `cmd`, waits until `out/states.csv` has [`KILL_AFTER`] rows, SIGKILLs stage
/// `stage`; returns the launcher's exit status, its stderr and the rows at the kill.
fn kill_mid_run(
    cmd: &mut std::process::Command,
    out: &Path,
    stage: &str,
) -> (std::process::ExitStatus, String, usize) {
    let live = start_run(cmd);
    let states = out.join("states.csv");
    let t = Instant::now();
    while rows_written(&states) < KILL_AFTER {
        assert!(
            t.elapsed() < Duration::from_secs(120),
            "the run did not reach frame {KILL_AFTER}"
        );
        std::thread::sleep(Duration::from_millis(2));
    }
    let pid = stage_pid(live.run, stage).unwrap_or_else(|| panic!("no process for {stage}"));
    let at = rows_written(&states);
    // SAFETY: kill(2) on a pid we just found; no memory is involved.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0, "kill {pid}");
    let (status, stderr) = live.finish();
    (status, stderr, at)
}

/// `pipelines/paper.ron` with `from` replaced by `to` in `stage`'s entry (written to `dir`).
fn graph_with(dir: &Path, stage: &str, from: &str, to: &str) -> PathBuf {
    let text = std::fs::read_to_string(root().join("pipelines/paper.ron")).unwrap();
    let entry = format!("name: \"{stage}\",");
    let at = text
        .find(&entry)
        .expect("the stage is in pipelines/paper.ron");
    let (head, tail) = text.split_at(at);
    let i = tail.find(from).expect("the stage's entry has it");
    let changed = format!("{head}{}{to}{}", &tail[..i], &tail[i + from.len()..]);
    // Relative paths (samples/) stay valid: the graph is read from the repository root.
    let path = dir.join("graph.ron");
    std::fs::write(&path, changed).unwrap();
    path
}

/// Asserts that `rows` are one per frame and equal the uninterrupted run's; returns the
/// largest difference.
fn assert_same_as_uninterrupted(what: &str, rows: &[StateRow]) -> f64 {
    let c = clip();
    let frames: Vec<u64> = rows.iter().map(|r| r.frame).collect();
    assert_eq!(
        frames,
        (0..FRAMES as u64).collect::<Vec<_>>(),
        "{what}: one row per frame"
    );
    let mut differing = 0;
    let mut worst = 0.0f64;
    for (a, b) in rows.iter().zip(&c.uninterrupted) {
        assert_eq!(a.status, b.status, "{what}: frame {}", a.frame);
        let d = a
            .state
            .iter()
            .zip(&b.state)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max);
        if d > 0.0 {
            differing += 1;
        }
        worst = worst.max(d);
    }
    assert!(
        worst <= 1e-4,
        "{what}: max |Δ| {worst} against the uninterrupted run"
    );
    // The restarted process takes over exactly: re-convergence takes 0 frames.
    assert_eq!(differing, 0, "{what}: frames differing after the restart");
    worst
}

#[test]
fn uninterrupted_run_matches_the_library() {
    let c = clip();
    let worst = common::max_delta(&c.uninterrupted, &c.r.states);
    assert_eq!(c.uninterrupted.len(), FRAMES);
    eprintln!("uninterrupted run vs library: max |Δ| {worst:.2e}");
}

#[test]
fn every_stage_kind_survives_sigkill() {
    // The default graph has one stage of each of the seven kinds.
    let graph = facetrack::graph::load(&root().join("pipelines/paper.ron")).unwrap();
    let stages: Vec<&str> = graph.stages.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(stages.len(), 7);
    for stage in stages {
        let d = tmp(&format!("fault-{stage}"));
        let out = d.join("out");
        let prof = d.join("profile");
        let mut cmd = run(&root().join("pipelines/paper.ron"), &out, Some(&prof));
        let t = Instant::now();
        let (status, stderr, at) = kill_mid_run(&mut cmd, &out, stage);
        let took = t.elapsed();
        assert!(status.success(), "{stage}: the run failed:\n{stderr}");
        assert!(
            stderr.contains(&format!(
                "stage `{stage}` failed (signal: 9 (SIGKILL)); restart 1 of 3"
            )),
            "{stage}: the restart is logged:\n{stderr}"
        );
        let rows = read_states(&out.join("states.csv")).unwrap();
        let worst = assert_same_as_uninterrupted(stage, &rows);
        // The overlay has every frame, those drawn before a sink restart included.
        let overlay = facetrack::video::VideoReader::open(&out.join("overlay.mp4")).unwrap();
        let mut overlay = overlay;
        let mut n = 0;
        while overlay.read_gray().unwrap().is_some() {
            n += 1;
        }
        assert_eq!(n, FRAMES, "{stage}: overlay frames");
        // The profile report counts the restart.
        let report: serde_json::Value =
            serde_json::from_slice(&std::fs::read(prof.join("report.json")).unwrap()).unwrap();
        let restarts = report["restarts"].as_array().unwrap();
        assert_eq!(restarts.len(), 1, "{stage}: {report}");
        assert_eq!(restarts[0]["stage"], stage);
        eprintln!(
            "{stage}: SIGKILL at row {at}, restarted at frame {}, {FRAMES} rows, \
             max |Δ| {worst:.1e}, {:.1} s",
            restarts[0]["frame"],
            took.as_secs_f64()
        );
    }
}

#[test]
fn policy_never_fails_fast_naming_the_stage() {
    let d = tmp("fault-never");
    let out = d.join("out");
    let graph = graph_with(&d, "pose-cca", "policy: OnFailure", "policy: Never");
    let mut cmd = run(&graph, &out, None);
    let (status, stderr, _) = kill_mid_run(&mut cmd, &out, "pose-cca");
    assert!(!status.success());
    assert!(
        stderr.contains("stage `pose-cca` failed (signal: 9 (SIGKILL))"),
        "{stderr}"
    );
    assert!(!stderr.contains("restart 1"), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
}

#[test]
fn a_stopped_stage_is_found_stalled_and_restarted() {
    let d = tmp("fault-stall");
    let out = d.join("out");
    let graph = graph_with(
        &d,
        "mouth-cca",
        "window_s: 60)",
        "window_s: 60, stall_ms: 1000)",
    );
    let mut cmd = run(&graph, &out, None);
    let live = start_run(&mut cmd);
    let states = out.join("states.csv");
    let t = Instant::now();
    while rows_written(&states) < KILL_AFTER {
        assert!(t.elapsed() < Duration::from_secs(120), "no progress");
        std::thread::sleep(Duration::from_millis(2));
    }
    let pid = stage_pid(live.run, "mouth-cca").expect("mouth-cca runs");
    let stopped = Instant::now();
    // SAFETY: kill(2) on a pid we just found; no memory is involved.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGSTOP) }, 0);
    let (status, stderr) = live.finish();
    assert!(status.success(), "{stderr}");
    assert!(
        stderr.contains("stage `mouth-cca` failed (stalled: stopped for 1.")
            && stderr.contains("s (stall_ms 1000)); restart 1 of 3"),
        "{stderr}"
    );
    let rows = read_states(&states).unwrap();
    let worst = assert_same_as_uninterrupted("stall", &rows);
    eprintln!(
        "mouth-cca stopped: found stalled and restarted, run done {:.1} s later, max |Δ| {worst:.1e}",
        stopped.elapsed().as_secs_f64()
    );
}

#[test]
fn a_stage_that_always_crashes_spends_its_budget() {
    let d = tmp("fault-budget");
    let crasher = d.join("crasher.sh");
    std::fs::write(
        &crasher,
        "#!/bin/sh\necho \"error: simulated crash of the test stage\" >&2\nexit 3\n",
    )
    .unwrap();
    std::fs::set_permissions(
        &crasher,
        std::os::unix::fs::PermissionsExt::from_mode(0o755),
    )
    .unwrap();
    let text = std::fs::read_to_string(root().join("pipelines/paper.ron")).unwrap();
    let stage = format!(
        "(name: \"crasher\", exec: \"{}\", ports: [(name: \"final\", direction: In, \
         message: FinalState)], restart: (policy: OnFailure, max_restarts: 2, \
         backoff_ms: 50, window_s: 60)),\n    ],\n    links: [\n        \
         (\"sink.final\", \"crasher.final\"),",
        crasher.display()
    );
    let graph = d.join("graph.ron");
    std::fs::write(&graph, text.replacen("    ],\n    links: [", &stage, 1)).unwrap();
    let out = d.join("out");
    clip(); // made (synthesised, tracked) before the clock starts
    let t = Instant::now();
    let o = common::output_of(&mut run(&graph, &out, None));
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{stderr}");
    assert!(
        stderr.contains(
            "stage `crasher` failed (exit status: 3) after 2 restart(s) within 60 s, its \
             restart budget (`max_restarts`); its last error: error: simulated crash of the \
             test stage"
        ),
        "{stderr}"
    );
    assert_eq!(
        stderr
            .matches("stage `crasher` failed (exit status: 3): error: simulated")
            .count(),
        2,
        "two restarts logged:\n{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
    eprintln!("budget spent after {:.1} s", t.elapsed().as_secs_f64());
}

#[test]
fn a_run_that_hangs_is_killed_with_its_processes_and_fails_the_test() {
    // The deadline every run of the suite is waited for with (`common::DEADLINE`), here
    // 1 s: a process that never ends, with a child of its own (as the launcher has its
    // stages), is killed with the child, and the test fails naming both and their output.
    let mut sh = std::process::Command::new("sh");
    sh.args(["-c", "echo started >&2; sleep 600 & sleep 600"])
        .stderr(std::process::Stdio::piped());
    let mut child = sh.spawn().unwrap();
    let mut err = child.stderr.take().unwrap();
    let output = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = std::io::Read::read_to_string(&mut err, &mut s);
        s
    });
    let pid = child.id() as i32;
    let waited = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        common::wait_for(
            &mut child,
            "the hanging run",
            output,
            Duration::from_secs(1),
        )
    }));
    let message = waited.expect_err("the wait gives up");
    let message = message
        .downcast_ref::<String>()
        .cloned()
        .unwrap_or_default();
    assert!(
        message.starts_with("the hanging run did not end within 1 s; killed:"),
        "{message}"
    );
    // The shell and the two sleeps it started are named.
    assert!(message.contains(&format!("\n{pid} sh -c ")), "{message}");
    let sleeps = message
        .lines()
        .filter(|l| l.ends_with(" sleep 600") && !l.contains("sh -c"))
        .count();
    assert_eq!(sleeps, 2, "{message}");
    assert!(message.contains("its output:\nstarted\n"), "{message}");
    // Nothing is left: no process has the shell as its parent any more.
    assert_eq!(common::descendants(pid), Vec::<i32>::new());
}
