//! The pipeline computes what the library tracker computes: on a synthetic talk sequence
//! the per-frame states of `facetrack track` and of the in-process graphs (the
//! seven-stage `pipelines/in-process.ron` with patch-warp, and the fused
//! `pipelines/fused.ron`) agree to 1e-5 on every parameter of every frame, and
//! states.csv has one line per input frame; so do the seven-process and fused graphs run
//! one process per stage, and the Rust (UDP) and Python custom sinks plugged into a live
//! pipeline receive every final state. A missing init file is one clear error.

use std::path::Path;

use facetrack::graph;
use facetrack::io::states_csv::{read_states, StateRow};
use facetrack::pipeline::{run_in_process, PipelineError, RunOptions};

mod common;
use common::{
    bin, max_delta, reference, root, run_cmd, run_err, run_id_of, run_ok, start_run, tmp,
    track_cmd, LiveRun, FRAMES,
};

fn overrides(g: &Path, video: &Path, init: &Path, out: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(g).unwrap();
    let parsed = graph::parse_syntax(&text, &g.display().to_string()).unwrap();
    let mut v = Vec::new();
    for s in &parsed.stages {
        match s.kind.as_deref() {
            Some("capture") => v.push(format!("{}.input={}", s.name, video.display())),
            Some("sink") => v.push(format!("{}.out={}", s.name, out.display())),
            Some(k) if k.contains("-cca") => v.push(format!("{}.init={}", s.name, init.display())),
            _ => {}
        }
    }
    v
}

fn check_graph(file: &str, tag: &str) {
    let r = reference();
    let out = tmp(tag);
    let g = root().join(file);
    let vg = graph::load_with_overrides(&g, &overrides(&g, &r.video, &r.init, &out)).unwrap();
    let report = run_in_process(&vg, RunOptions::default()).unwrap();
    print!("{file}:\n{}", report.format_table());
    assert_eq!(report.frames_in, FRAMES as u64);
    assert_eq!(report.frames_out, FRAMES as u64);
    let text = std::fs::read_to_string(&report.states_csv).unwrap();
    assert_eq!(
        text.lines().count(),
        FRAMES + 1,
        "header + one line per frame"
    );
    let states = read_states(&report.states_csv).unwrap();
    let d = max_delta(&r.states, &states);
    println!("{file}: max |Δ| library vs pipeline = {d:e}");
}

#[test]
fn seven_stage_graph_with_patch_warp_matches_the_library() {
    check_graph("pipelines/in-process.ron", "seven");
}

#[test]
fn fused_graph_matches_the_library() {
    check_graph("pipelines/fused.ron", "fused");
}

#[test]
fn cli_run_in_process_matches_the_library() {
    let r = reference();
    let out = tmp("cli");
    let prof = tmp("cli-profile");
    let text = run_ok(
        run_cmd("pipelines/fused.ron", r, &out)
            .arg("--in-process")
            .args(["--set", "sink.jsonl=true"])
            .arg("--profile")
            .arg(&prof),
    );
    assert!(text.contains("pose-cca"), "{text}");
    // It says where it wrote each output (the graph's sink has `overlay: true`).
    for f in [
        "states.csv",
        "states.jsonl",
        "overlay.mp4",
        "pose.png",
        "animation.png",
    ] {
        let line = format!("wrote {}", out.join(f).display());
        assert!(text.lines().any(|l| l == line), "no `{line}` in:\n{text}");
        assert!(out.join(f).is_file(), "{f}");
    }
    let states = read_states(&out.join("states.csv")).unwrap();
    max_delta(&r.states, &states);
    let jsonl = std::fs::read_to_string(out.join("states.jsonl")).unwrap();
    assert_eq!(jsonl.lines().count(), FRAMES);
    // `--profile` in process: the report of a multi-process run, from the same recorders.
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(prof.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["transport"], "in-process", "{report}");
    assert_eq!(report["frames"], FRAMES as u64);
    // The steady rate leaves the start-up out: above the whole run's.
    let steady = report["steady_fps"].as_f64().unwrap();
    assert!(steady > report["fps"].as_f64().unwrap(), "{report}");
    let stages = report["stages"].as_array().unwrap();
    assert_eq!(stages.len(), vg_stage_count("pipelines/fused.ron"));
    let of = |name: &str| {
        stages
            .iter()
            .find(|s| s["stage"] == name)
            .unwrap_or_else(|| panic!("no stage {name} in {report}"))
    };
    // The capture produced every frame, each CCA stage handled every state after frame 0,
    // the sink wrote every row; a service time was measured.
    assert_eq!(of("capture")["frames"], FRAMES as u64);
    assert_eq!(of("pose-cca")["count"], FRAMES as u64 - 1);
    assert_eq!(of("sink")["frames"], FRAMES as u64);
    assert!(
        of("pose-cca")["service_us"]["p50"].as_f64().unwrap() > 0.0,
        "{report}"
    );
    // Messages received, waits and each thread's CPU time are measured in process too:
    // the capture gets every final state back on `done`; the sink every final state and
    // every frame but frame 0 (which the runner hands to the stages itself).
    assert_eq!(of("capture")["received"], FRAMES as u64, "{report}");
    assert_eq!(of("sink")["received"], 2 * FRAMES as u64 - 1, "{report}");
    for s in stages {
        // The CCA stages wait for the capture's frames most of the time.
        let name = s["stage"].as_str().unwrap();
        if name.ends_with("-cca") {
            assert!(
                s["wait_us"]["p50"].as_f64().unwrap() > 1.0,
                "{name}: {report}"
            );
        }
        let cpu = s["cpu_pct"].as_f64().unwrap_or(-1.0);
        assert!(cpu > 0.0 && cpu <= 100.5, "{name}: cpu {cpu}: {report}");
    }
    // The hop latency of every final state into the sink, named as between processes.
    let links = report["links"].as_array().unwrap();
    let into_sink = links
        .iter()
        .find(|l| l["link"] == "reference-update.final -> sink.final")
        .unwrap_or_else(|| panic!("no link into the sink in {report}"));
    assert_eq!(into_sink["count"], FRAMES as u64, "{report}");
    assert!(into_sink["p50_us"].as_f64().unwrap() > 0.0, "{report}");
    // The sink's capture-to-sink latency, one per frame after frame 0.
    assert_eq!(
        report["end_to_end_us"]["count"],
        FRAMES as u64 - 1,
        "{report}"
    );
    let trace: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(prof.join("trace.json")).unwrap()).unwrap();
    assert!(trace["traceEvents"].as_array().unwrap().len() > FRAMES * 3);
    let line = format!(
        "wrote {} and {}",
        prof.join("report.json").display(),
        prof.join("trace.json").display()
    );
    assert!(
        text.lines().any(|l| l == line),
        "no `{line}` in:
{text}"
    );
}

#[test]
fn missing_init_file_is_one_clear_error_naming_stage_and_file() {
    let r = reference();
    let out = tmp("noinit");
    let g = root().join("pipelines/in-process.ron");
    let mut ov = overrides(&g, &r.video, &r.init, &out);
    ov.push("upper-face-cca.init=/nonexistent/person.init.ron".into());
    let vg = graph::load_with_overrides(&g, &ov).unwrap();
    let err = run_in_process(&vg, RunOptions::default()).unwrap_err();
    assert!(matches!(err, PipelineError::InitMissing { .. }), "{err:?}");
    let msg = err.to_string();
    assert!(msg.contains("upper-face-cca"), "{msg}");
    assert!(msg.contains("/nonexistent/person.init.ron"), "{msg}");
    // Through the CLI: non-zero exit, one line on stderr, no panic.
    let mut o = bin();
    o.arg("run")
        .arg(&g)
        .arg("--in-process")
        .arg("--input")
        .arg(&r.video)
        .arg("--init")
        .arg(&r.init)
        .arg("--out")
        .arg(&out)
        .args(["--set", "mouth-cca.init=missing.init.ron"]);
    let o = common::output_of(&mut o);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(
        stderr.contains("mouth-cca") && stderr.contains("missing.init.ron"),
        "{stderr}"
    );
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
}

/// (c) of the equivalence: the default seven-process graph (`pipelines/paper.ron`, one process
/// per stage over iceoryx2) and the fused one give the library's states.
fn check_multi_process(file: &str, tag: &str) {
    let r = reference();
    let out = tmp(tag);
    let prof = tmp(&format!("{tag}-profile"));
    let text = run_ok(run_cmd(file, r, &out).arg("--profile").arg(&prof));
    println!("{file}:\n{text}");
    assert!(
        text.contains(&format!("{FRAMES} frames captured, {FRAMES} written")),
        "{text}"
    );
    let states = read_states(&out.join("states.csv")).unwrap();
    let d = max_delta(&r.states, &states);
    println!("{file} between processes: max |Δ| library vs pipeline = {d:e}");
    // The sink's overlay video has every frame, at the input's size.
    let mut overlay = facetrack::video::VideoReader::open(&out.join("overlay.mp4")).unwrap();
    let mut n = 0;
    while let Some(f) = overlay.read_bgr().unwrap() {
        assert_eq!((f.width, f.height), (640, 480));
        n += 1;
    }
    assert_eq!(n, FRAMES, "overlay frames");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(prof.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["frames"], FRAMES as u64);
    // Between processes the start-up (frame 0's training) is most of the wall time: the
    // steady rate leaves it out.
    let steady = report["steady_fps"].as_f64().unwrap();
    assert!(steady > report["fps"].as_f64().unwrap(), "{report}");
    assert!(report["startup_ms"].as_f64().unwrap() > 0.0, "{report}");
    // The frames published before the first row waited for the training: the steady
    // latency leaves them out.
    let all = report["end_to_end_us"]["count"].as_u64().unwrap();
    let steady = report["end_to_end_steady_us"]["count"].as_u64().unwrap();
    assert!(steady > 0 && steady < all, "{report}");
    let stages = report["stages"].as_array().unwrap();
    assert_eq!(
        stages.len(),
        vg_stage_count(file),
        "one profile per stage: {report}"
    );
    let trace: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(prof.join("trace.json")).unwrap()).unwrap();
    assert!(trace["traceEvents"].as_array().unwrap().len() > FRAMES * stages.len());
}

fn vg_stage_count(file: &str) -> usize {
    graph::load(&root().join(file)).unwrap().stages.len()
}

#[test]
fn seven_process_graph_matches_the_library() {
    check_multi_process("pipelines/paper.ron", "mp-seven");
}

#[test]
fn fused_multi_process_graph_matches_the_library() {
    check_multi_process("pipelines/fused.ron", "mp-fused");
}

/// Checks that the JSON lines a custom sink produced carry the pose of every row of
/// states.csv: `rot(v)` and `trans(v)` read a line's rotation (degrees) and translation.
fn check_sink_lines(
    lines: &[serde_json::Value],
    states: &[StateRow],
    rot: impl Fn(&serde_json::Value) -> [f64; 3],
    trans: impl Fn(&serde_json::Value) -> [f64; 3],
) {
    assert_eq!(lines.len(), states.len(), "one line per frame");
    for (v, s) in lines.iter().zip(states) {
        assert_eq!(v["frame"].as_u64(), Some(s.frame), "{v}");
        let (r, t) = (rot(v), trans(v));
        for i in 0..3 {
            assert!(
                (r[i].to_radians() - s.state[i]).abs() < 1e-9,
                "frame {}: {v}",
                s.frame
            );
            assert!(
                (t[i] - s.state[3 + i]).abs() < 1e-9,
                "frame {}: {v}",
                s.frame
            );
        }
    }
}

fn triple(v: &serde_json::Value) -> [f64; 3] {
    [0, 1, 2].map(|i| v[i].as_f64().unwrap())
}

#[test]
fn rust_udp_sink_gets_every_final_state_of_a_live_pipeline() {
    let r = reference();
    let out = tmp("udp");
    let socket = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    socket
        .set_read_timeout(Some(std::time::Duration::from_secs(120)))
        .unwrap();
    let address = socket.local_addr().unwrap();
    let receiver = std::thread::spawn(move || {
        let mut lines = Vec::new();
        let mut buf = vec![0u8; 65536];
        while lines.len() < FRAMES {
            let n = socket.recv(&mut buf).expect("a datagram");
            lines.push(serde_json::from_slice::<serde_json::Value>(&buf[..n]).unwrap());
        }
        lines
    });
    let text = run_ok(
        run_cmd("pipelines/custom-sink.ron", r, &out)
            .arg("--set")
            .arg(format!("udp-sink.address={address}")),
    );
    assert!(
        text.contains(&format!(
            "udp-sink: {FRAMES} datagrams to {address}, 0 frames missed"
        )),
        "{text}"
    );
    let lines = receiver.join().unwrap();
    let states = read_states(&out.join("states.csv")).unwrap();
    check_sink_lines(
        &lines,
        &states,
        |v| triple(&v["rotation_deg"]),
        |v| triple(&v["translation"]),
    );
}

#[test]
fn python_sink_gets_every_final_state_of_a_live_pipeline() {
    let python = root().join("target/py/bin/python3");
    assert!(
        std::env::var_os("FACETRACK_PYTHON").is_some() || python.exists(),
        "{} is missing: run tools/setup-python (tools/test does) to make the venv with \
         the iceoryx2 PyPI package",
        python.display()
    );
    let r = reference();
    let out = tmp("py");
    let jsonl = out.join("py-sink.jsonl");
    let text = run_ok(
        run_cmd("pipelines/python-sink.ron", r, &out)
            .arg("--set")
            .arg(format!("py-sink.out={}", jsonl.display())),
    );
    assert!(
        text.contains(&format!("python-sink: {FRAMES} frames")),
        "{text}"
    );
    assert!(text.contains("[py-sink] frame 25 tracked"), "{text}");
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&jsonl)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let states = read_states(&out.join("states.csv")).unwrap();
    let p = |v: &serde_json::Value, k: &str| v["pose"][k].as_f64().unwrap();
    check_sink_lines(
        &lines,
        &states,
        |v| [p(v, "rx_deg"), p(v, "ry_deg"), p(v, "rz_deg")],
        |v| [p(v, "tx"), p(v, "ty"), p(v, "tz")],
    );
}

#[test]
fn ctrl_c_stops_every_stage_and_leaves_no_shared_memory() {
    let r = reference();
    let out = tmp("sigint");
    // Realtime pacing: 60 frames take 2.4 s; interrupt soon after every stage is up.
    let LiveRun {
        mut child,
        run,
        stderr: reader,
    } = start_run(
        run_cmd("pipelines/paper.ron", r, &out)
            .args(["--set", "capture.pacing=realtime"])
            .stdout(std::process::Stdio::piped()),
    );
    std::thread::sleep(std::time::Duration::from_millis(500));
    // SAFETY: kill(2) with a valid pid and signal has no memory effects.
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGINT) }, 0);
    let (status, text) = common::wait_within(&mut child, "the interrupted run", reader);
    assert_eq!(status.code(), Some(130), "{text}");
    assert!(text.contains("interrupted"), "{text}");
    assert!(!text.contains("panicked"), "{text}");
    let left = facetrack::pipeline::ipc::nodes_of_run(run).unwrap();
    assert!(left.is_empty(), "nodes of run {run} left behind: {left:?}");
    // The sink stopped between frames: states.csv parses (whole rows only) and the run
    // did not get to the end (under load it may not have written a row yet).
    let states = read_states(&out.join("states.csv")).unwrap();
    assert!(states.len() < FRAMES, "{} rows", states.len());
}

#[test]
fn a_failing_stage_fails_the_run_naming_it_and_stops_the_others() {
    let r = reference();
    let out = tmp("fail");
    let output = common::output_of(
        run_cmd("pipelines/paper.ron", r, &out)
            .args(["--set", "reference-update.model=/nonexistent/candide3.wfm"]),
    );
    let text = String::from_utf8_lossy(&output.stderr).to_string();
    assert!(!output.status.success(), "{text}");
    assert!(
        text.contains("stage `reference-update` failed") && text.contains("candide3.wfm"),
        "{text}"
    );
    assert!(!text.contains("panicked"), "{text}");
    let run = text
        .lines()
        .find_map(run_id_of)
        .expect("the launcher announces its run id");
    let left = facetrack::pipeline::ipc::nodes_of_run(run).unwrap();
    assert!(left.is_empty(), "nodes of run {run} left behind: {left:?}");
}

#[test]
fn stages_that_load_a_saved_model_track_as_the_library() {
    let r = reference();
    let d = tmp("trained");
    let model = d.join("talk.ftmodel");
    run_ok(
        track_cmd(&r.video, &r.init, &d.join("trk"))
            .arg("--save-model")
            .arg(&model),
    );
    let out = d.join("run");
    let mut cmd = run_cmd("pipelines/paper.ron", r, &out);
    for stage in ["pose-cca", "upper-face-cca", "mouth-cca"] {
        cmd.arg("--set")
            .arg(format!("{stage}.trained={}", model.display()));
    }
    run_ok(&mut cmd);
    let states = read_states(&out.join("states.csv")).unwrap();
    max_delta(&r.states, &states);
    // The file is really read: a missing one is the stage's error.
    let missing = d.join("missing.ftmodel");
    let err = run_err(
        run_cmd("pipelines/paper.ron", r, &d.join("run2"))
            .arg("--set")
            .arg(format!("mouth-cca.trained={}", missing.display())),
    );
    assert!(
        err.contains("stage `mouth-cca` failed") && err.contains("missing.ftmodel"),
        "{err}"
    );
}
