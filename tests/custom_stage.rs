//! A stage kind defined outside facetrack (`examples/custom_stage.rs`, kind
//! `head-motion`, on the stage runtime) wired into a graph in RON
//! (`pipelines/custom-stage.ron`) and run both ways: one process per stage over iceoryx2,
//! and one process over crossbeam channels. Its file is checked against known answers
//! (the sink's states.csv and the video decoded here), and a SIGKILLed head-motion
//! process is restarted from its snapshot without a row lost or written twice (a frame
//! that went with the killed process has no mean grey, and a warning names it).

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::{max_delta, reference, root, run_ok, tmp, Reference, FRAMES};
use facetrack::io::states_csv::read_states;

/// The example program (cargo test builds the examples next to the binaries).
fn program() -> PathBuf {
    let bin = Path::new(env!("CARGO_BIN_EXE_facetrack"));
    let p = bin
        .parent()
        .expect("the binaries' folder")
        .join("examples/custom_stage");
    assert!(
        p.is_file(),
        "{} is missing: `cargo test` builds it (or `cargo build --example custom_stage`)",
        p.display()
    );
    p
}

/// `custom_stage run pipelines/custom-stage.ron` on the reference sequence into `out`.
fn run_cmd(r: &Reference, out: &Path, in_process: bool) -> Command {
    let mut c = Command::new(program());
    c.arg("run").arg(root().join("pipelines/custom-stage.ron"));
    if in_process {
        c.arg("--in-process");
    }
    let init = r.init.display().to_string();
    let sets = [
        format!("capture.input={}", r.video.display()),
        format!("pose-cca.init={init}"),
        format!("upper-face-cca.init={init}"),
        format!("mouth-cca.init={init}"),
        format!("sink.out={}", out.display()),
        format!("head-motion.out={}", out.display()),
    ];
    for s in sets {
        c.arg("--set").arg(s);
    }
    // The built-in stages' executables are next to `facetrack`.
    let bins = Path::new(env!("CARGO_BIN_EXE_facetrack")).parent().unwrap();
    c.env("FACETRACK_STAGE_DIR", bins);
    c
}

/// One row of head-motion.csv.
#[derive(Debug, PartialEq)]
struct Row {
    frame: u64,
    status: u32,
    yaw: f64,
    smoothed: f64,
    grey: f64,
}

fn rows(path: &Path) -> Vec<Row> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next(),
        Some("frame,status,yaw_deg,yaw_smoothed_deg,mean_grey")
    );
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            assert_eq!(f.len(), 5, "{l}");
            Row {
                frame: f[0].parse().unwrap(),
                status: f[1].parse().unwrap(),
                yaw: f[2].parse().unwrap(),
                smoothed: f[3].parse().unwrap(),
                // Empty: the frame went with a killed process.
                grey: if f[4].is_empty() {
                    f64::NAN
                } else {
                    f[4].parse().unwrap()
                },
            }
        })
        .collect()
}

/// The mean grey level of every frame of `video`, decoded here.
fn mean_greys(video: &Path) -> Vec<f64> {
    let mut reader = facetrack::video::VideoReader::open(video).unwrap();
    let mut out = Vec::new();
    while let Some(f) = reader.read_gray().unwrap() {
        let v = f.view().unwrap();
        let mut sum = 0.0;
        for y in 0..v.height() {
            for x in 0..v.width() {
                sum += f64::from(v.luma(x, y));
            }
        }
        out.push(sum / (v.width() * v.height()) as f64);
    }
    out
}

/// Checks head-motion.csv of `out` against the sink's states.csv there and the video.
fn check_against_known_answers(r: &Reference, out: &Path, lost_greys: bool) -> Vec<Row> {
    let got = rows(&out.join("head-motion.csv"));
    let states = read_states(&out.join("states.csv")).unwrap();
    // The tracking chain is undisturbed by the extra stage: the library's states.
    max_delta(&r.states, &states);
    assert_eq!(got.len(), r.states.len());
    let greys = mean_greys(&r.video);
    assert_eq!(greys.len(), r.states.len());
    let window = 5;
    for (i, (row, s)) in got.iter().zip(&states).enumerate() {
        assert_eq!(row.frame, i as u64);
        assert_eq!(row.frame, s.frame);
        let yaw = s.state[1].to_degrees();
        assert!(
            (row.yaw - yaw).abs() < 1e-4,
            "frame {i}: {} vs {yaw}",
            row.yaw
        );
        // Every frame of the synthetic sequence is tracked: the mean of the last 5.
        let from = (i + 1).saturating_sub(window);
        let mean: f64 = states[from..=i]
            .iter()
            .map(|s| s.state[1].to_degrees())
            .sum::<f64>()
            / (i + 1 - from) as f64;
        assert!(
            (row.smoothed - mean).abs() < 1e-4,
            "frame {i}: smoothed {} vs {mean}",
            row.smoothed
        );
        assert!(
            (row.grey - greys[i]).abs() < 1e-3 || (lost_greys && row.grey.is_nan()),
            "frame {i}: grey {} vs {}",
            row.grey,
            greys[i]
        );
    }
    got
}

#[test]
fn a_kind_defined_outside_facetrack_runs_over_both_transports() {
    let r = reference();
    let (ipc, threads) = (tmp("custom-ipc"), tmp("custom-threads"));
    let text = run_ok(&mut run_cmd(r, &ipc, false));
    assert!(
        text.contains(&format!("8 processes: {FRAMES} frames")),
        "{text}"
    );
    let text = run_ok(&mut run_cmd(r, &threads, true));
    assert!(
        text.contains(&format!("in process: {FRAMES} frames")),
        "{text}"
    );
    let a = check_against_known_answers(r, &ipc, false);
    let b = check_against_known_answers(r, &threads, false);
    assert_eq!(a, b, "the same file both ways");
}

#[test]
fn facetrack_itself_names_the_unregistered_kind() {
    // `facetrack` did not register `head-motion`: one clear error naming the stage and
    // the way to define a kind.
    let out = common::bin()
        .arg("graph")
        .arg(root().join("pipelines/custom-stage.ron"))
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(text.contains("custom-stage.ron:"), "{text}");
    assert!(text.contains("head-motion"), "{text}");
    assert!(
        text.contains("facetrack::pipeline::stage::register"),
        "{text}"
    );
}

#[test]
fn a_killed_custom_stage_continues_from_its_snapshot() {
    // Long enough to be killed in the middle (as tests/fault_injection.rs).
    let r = &common::talk_reference(150, "custom-clip");
    let (clean, killed) = (tmp("custom-clean"), tmp("custom-killed"));
    run_ok(&mut run_cmd(r, &clean, false));
    // Kill head-motion once it has written a third of the rows.
    let csv = killed.join("head-motion.csv");
    let (status, text) = common::run_killing(
        &mut run_cmd(r, &killed, false),
        &csv,
        50,
        "head-motion",
        &killed,
    );
    assert!(status.success(), "{text}");
    assert!(
        text.contains("stage `head-motion` failed (signal: 9 (SIGKILL))"),
        "{text}"
    );
    // Every row once, in order, equal to the uninterrupted run's; the frames that went
    // with the killed process (at most the two in flight) have no grey, and are named.
    let a = check_against_known_answers(r, &killed, true);
    let b = check_against_known_answers(r, &clean, false);
    let lost: Vec<u64> = a
        .iter()
        .filter(|x| x.grey.is_nan())
        .map(|x| x.frame)
        .collect();
    assert!(lost.len() <= 2, "{lost:?}");
    for f in &lost {
        assert!(
            text.contains(&format!("frame {f} was lost in a restart")),
            "{text}"
        );
    }
    for (x, y) in a.iter().zip(&b) {
        if !x.grey.is_nan() {
            assert_eq!(x, y);
        } else {
            assert_eq!(
                (x.frame, x.status, x.yaw, x.smoothed),
                (y.frame, y.status, y.yaw, y.smoothed)
            );
        }
    }
}
