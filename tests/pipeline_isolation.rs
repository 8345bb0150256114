//! Runs of the seven-process pipeline leave nothing behind and never meet: the stale
//! resources of a run killed with SIGKILL (every process of it) are found and removed,
//! by name, by the next run; two runs at once on different inputs each give exactly their
//! own library states.
//!
//! The two tests take turns (a lock): any new iceoryx2 node removes dead nodes, so the
//! second test's processes could clean up the first test's killed run before the run
//! whose log the first test reads.

use std::os::unix::fs::PermissionsExt;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use facetrack::io::states_csv::read_states;
use facetrack::pipeline::ipc::{node_states_of_run, nodes_of_run};

mod common;
use common::{
    bin, max_delta, reference, root, run_cmd, run_ok, start_run, tmp, track_cmd, LiveRun, FRAMES,
};

static SERIAL: Mutex<()> = Mutex::new(());

#[test]
fn a_killed_runs_stale_resources_are_removed_by_name_at_the_next_start() {
    use std::os::unix::process::CommandExt;
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let r = reference();
    let out = tmp("killed");
    // Its own process group, so that one SIGKILL reaches the launcher and every stage.
    let LiveRun {
        mut child,
        run,
        stderr: reader,
    } = start_run(
        run_cmd("pipelines/paper.ron", r, &out)
            .args(["--set", "capture.pacing=realtime"])
            .process_group(0)
            .stdout(std::process::Stdio::null()),
    );
    // Its shared memory is the user's alone (the graph's default `permissions: User`):
    // while it runs, every iceoryx2 data segment is 0600 (the tests of this binary take
    // turns, so the segments are this run's).
    let segments: Vec<_> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().ends_with(".data"))
        .collect();
    assert!(!segments.is_empty(), "the run has shared memory");
    for e in &segments {
        let mode = e.metadata().unwrap().permissions().mode() & 0o777;
        assert_eq!(mode & 0o077, 0, "{:?} is {mode:o}", e.path());
    }
    // SAFETY: kill(2) with a valid process group and signal has no memory effects.
    assert_eq!(
        unsafe { libc::kill(-(child.id() as i32), libc::SIGKILL) },
        0
    );
    child.wait().unwrap();
    reader.join().unwrap();
    // The processes die (the stages a moment after the launcher: under load, a process
    // unmapping large shared memory can take a while); their nodes stay behind, dead,
    // until someone cleans up.
    let t = Instant::now();
    loop {
        let states = node_states_of_run(run).unwrap();
        if states.iter().all(|(_, alive)| !alive) {
            break;
        }
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "still alive a minute after SIGKILL: {states:?}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let stale = nodes_of_run(run).unwrap();
    assert_eq!(stale.len(), 8, "the killed run's nodes: {stale:?}");

    // The next run removes them, names them, and tracks as if nothing had happened.
    let out2 = tmp("after-kill");
    let text = run_ok(&mut run_cmd("pipelines/paper.ron", r, &out2));
    let line = text
        .lines()
        .find(|l| l.contains("removed the stale resources of"))
        .unwrap_or_else(|| panic!("no clean-up line:\n{text}"));
    for name in &stale {
        assert!(
            line.contains(name.as_str()),
            "{name} not named in: {line}\n{text}"
        );
    }
    assert!(
        nodes_of_run(run).unwrap().is_empty(),
        "the killed run's nodes are gone"
    );
    let states = read_states(&out2.join("states.csv")).unwrap();
    max_delta(&r.states, &states);
}

#[test]
fn two_runs_at_once_on_different_inputs_each_get_their_own_states() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let r = reference();
    // A second input: another scenario, and the library's states on it.
    let d = tmp("second");
    let syn = d.join("syn");
    run_ok(
        bin()
            .args(["synth", "--scenario", "yaw-sweep", "--frames"])
            .arg(FRAMES.to_string())
            .arg("--out")
            .arg(&syn),
    );
    let (video2, init2) = (syn.join("video.avi"), syn.join("init.ron"));
    run_ok(&mut track_cmd(&video2, &init2, &d.join("trk")));
    let solo2 = read_states(&d.join("trk").join("states.csv")).unwrap();

    let (out1, out2) = (tmp("both-1"), tmp("both-2"));
    let mut second = bin();
    second
        .arg("run")
        .arg(root().join("pipelines/paper.ron"))
        .arg("--input")
        .arg(&video2)
        .arg("--init")
        .arg(&init2)
        .arg("--out")
        .arg(&out2);
    let mut first = run_cmd("pipelines/paper.ron", r, &out1);
    let a = first.spawn().unwrap();
    let b = second.spawn().unwrap();
    let (a, b) = (a.wait_with_output().unwrap(), b.wait_with_output().unwrap());
    assert!(a.status.success() && b.status.success(), "{a:?}\n{b:?}");
    let s1 = read_states(&out1.join("states.csv")).unwrap();
    let s2 = read_states(&out2.join("states.csv")).unwrap();
    assert_eq!((s1.len(), s2.len()), (FRAMES, FRAMES));
    // Each run's states are its own input's library states (max_delta asserts 1e-5 on
    // every parameter and the statuses); the two inputs' states are far apart.
    max_delta(&r.states, &s1);
    max_delta(&solo2, &s2);
    // The outputs are the user's alone: files 0600, the folder 0700.
    for f in ["states.csv", "overlay.mp4", "pose.png"] {
        let mode = std::fs::metadata(out1.join(f))
            .unwrap()
            .permissions()
            .mode()
            & 0o777;
        assert_eq!(mode, 0o600, "{f}: {mode:o}");
    }
    let apart = r.states[FRAMES - 1].state[1] - solo2[FRAMES - 1].state[1];
    assert!(apart.abs() > 1e-3, "the two inputs differ: {apart}");
}

#[test]
fn a_graph_can_open_what_its_run_creates_to_everyone() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let r = reference();
    let d = tmp("open");
    let text = std::fs::read_to_string(root().join("pipelines/in-process.ron")).unwrap();
    let end = text.rfind(')').unwrap();
    let graph = d.join("open.ron");
    std::fs::write(
        &graph,
        format!("{}    permissions: All,\n)\n", &text[..end]),
    )
    .unwrap();
    let out = d.join("out");
    run_ok(
        bin()
            .arg("run")
            .arg(&graph)
            .arg("--input")
            .arg(&r.video)
            .arg("--init")
            .arg(&r.init)
            .arg("--out")
            .arg(&out),
    );
    let mode = |p: &std::path::Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode(&out.join("states.csv")), 0o644);
    assert_eq!(mode(&out), 0o755);
}
