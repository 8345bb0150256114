//! The contract commands end to end through files: `facetrack synth`, `track`, `eval`,
//! and their errors on bad input (one clear message naming the file, non-zero exit).

use std::path::{Path, PathBuf};

mod common;
use common::{bin, run_err, run_ok, tmp, track_cmd};

#[test]
fn synth_track_eval_round_trip() {
    let d = tmp("rt");
    let syn = d.join("syn");
    let text = run_ok(
        bin()
            .args(["synth", "--scenario", "talk", "--frames", "40", "--out"])
            .arg(&syn),
    );
    assert!(text.contains("rendered 40 frames"), "{text}");
    for f in ["video.avi", "gt.csv", "init.ron"] {
        assert!(syn.join(f).is_file(), "{f} missing");
    }
    let trk = d.join("trk");
    let text = run_ok(&mut track_cmd(
        &syn.join("video.avi"),
        &syn.join("init.ron"),
        &trk,
    ));
    assert!(
        text.contains("tracked 40 frames (0 lost, 0 reacquired, 0 corrected, shot cuts at [])"),
        "{text}"
    );
    let states = std::fs::read_to_string(trk.join("states.csv")).unwrap();
    let lines: Vec<&str> = states.lines().collect();
    assert_eq!(lines.len(), 41, "header + one line per frame");
    assert!(lines[0].starts_with("frame,status,rx,ry,rz,tx,ty,tz,upper_lip_raiser,jaw_drop"));
    assert_eq!(lines[0].split(',').count(), 246);
    assert!(lines[1].starts_with("0,init,"));
    assert!(lines[2].starts_with("1,tracked,"));
    let json = d.join("report.json");
    let text = run_ok(
        bin()
            .arg("eval")
            .arg("--gt")
            .arg(syn.join("gt.csv"))
            .arg("--states")
            .arg(trk.join("states.csv"))
            .arg("--json")
            .arg(&json),
    );
    assert!(text.contains("rotation MAE"), "{text}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    for key in [
        "rot_mae_deg",
        "trans_mae_pct_face_width",
        "au_mae",
        "point_std_px",
        "diverged_frames",
    ] {
        assert!(report.get(key).is_some(), "{key} missing from the report");
    }
    assert_eq!(report["frames"], 40);
    assert_eq!(report["diverged_frames"], 0);
    let rot = report["rot_mae_deg"].as_array().unwrap();
    assert!(rot.iter().all(|v| v.as_f64().unwrap() < 1.0), "{rot:?}");
    // The same video through a saved model gives the same states.
    let model = d.join("model.ftm");
    let trk2 = d.join("trk2");
    run_ok(
        track_cmd(&syn.join("video.avi"), &syn.join("init.ron"), &trk)
            .arg("--save-model")
            .arg(&model),
    );
    run_ok(
        track_cmd(&syn.join("video.avi"), &syn.join("init.ron"), &trk2)
            .arg("--load-model")
            .arg(&model),
    );
    assert_eq!(
        std::fs::read_to_string(trk.join("states.csv")).unwrap(),
        std::fs::read_to_string(trk2.join("states.csv")).unwrap()
    );
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn bad_inputs_give_one_clear_error() {
    let d = tmp("bad");
    let init = d.join("init.ron");
    std::fs::write(
        &init,
        "Init(rotation_deg: (0, 0, 0), translation: (0, 0, 4.5))\n",
    )
    .unwrap();
    // Missing video.
    let e = run_err(&mut track_cmd(&d.join("nope.mp4"), &init, &d));
    assert!(e.contains("nope.mp4"), "{e}");
    // Malformed init file: names file, line and column.
    let bad = d.join("bad.ron");
    std::fs::write(
        &bad,
        "Init(\n  rotation_deg: (0, 0),\n  translation: (0, 0, 4))\n",
    )
    .unwrap();
    let video = samples("single_face.mp4");
    let e = run_err(&mut track_cmd(&video, &bad, &d));
    assert!(e.contains("bad.ron:2:"), "{e}");
    // A camera that is not there (no camera on this machine: the argument handling and
    // the error are what can be tested).
    let e = run_err(&mut track_cmd(Path::new("/dev/video97"), &init, &d));
    assert!(
        e.contains("/dev/video97") && e.contains("no such camera device"),
        "{e}"
    );
    // A bad landmark file for --init: named with its line.
    let pts = d.join("frame0.csv");
    std::fs::write(&pts, "x,y\n1,2\n3,oops\n").unwrap();
    let e = run_err(
        bin()
            .arg("track")
            .arg("--input")
            .arg(&video)
            .arg("--init")
            .arg(&pts)
            .arg("--out")
            .arg(&d),
    );
    assert!(e.contains("frame0.csv: line 3"), "{e}");
    // Missing model file.
    let e = run_err(
        track_cmd(&video, &init, &d)
            .arg("--model")
            .arg(d.join("none.wfm")),
    );
    assert!(e.contains("none.wfm") && e.contains("--model"), "{e}");
    // Unknown scenario lists the valid ones.
    let e = run_err(
        bin()
            .args(["synth", "--scenario", "dance", "--out"])
            .arg(&d),
    );
    assert!(e.contains("yaw-sweep") && e.contains("dance"), "{e}");
    // A states file with a broken line.
    let gt = d.join("gt.csv");
    std::fs::write(&gt, "frame,status\n0,gt\n").unwrap();
    let e = run_err(
        bin()
            .arg("eval")
            .arg("--gt")
            .arg(&gt)
            .arg("--states")
            .arg(&gt),
    );
    assert!(e.contains("gt.csv"), "{e}");
    // A ready timeout that is no time at all.
    let e = run_err(bin().args(["run", "pipeline.ron", "--ready-timeout", "0"]));
    assert!(
        e.contains("--ready-timeout") && e.contains("above 0 and at most 86400"),
        "{e}"
    );
    std::fs::remove_dir_all(&d).ok();
}

fn samples(name: &str) -> PathBuf {
    facetrack::io::samples_dir().join(name)
}

#[test]
fn graph_check_and_dot() {
    let top = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let text = run_ok(
        bin()
            .arg("graph")
            .arg(top.join("pipeline.ron"))
            .arg("--check"),
    );
    assert!(text.contains("valid (8 stages"), "{text}");
    let dot = run_ok(
        bin()
            .arg("graph")
            .arg(top.join("pipeline.ron"))
            .arg("--dot"),
    );
    assert!(dot.starts_with("digraph facetrack {"), "{dot}");
    for stage in [
        "capture",
        "patch-warp",
        "pose-cca",
        "upper-face-cca",
        "mouth-cca",
        "reference-update",
        "sink",
        "landmarks",
    ] {
        assert!(
            dot.contains(&format!("\"{stage}\" [label=")),
            "{stage} missing from the DOT"
        );
    }
    let d = tmp("graph");
    let bad = d.join("bad.ron");
    std::fs::write(&bad, "(\n  transport: Ipc,\n  stages: [\n    (name: \"capture\", kind: \"camera\"),\n  ],\n  links: [],\n)\n").unwrap();
    let e = run_err(bin().arg("graph").arg(&bad));
    assert!(
        e.contains("bad.ron:4:")
            && e.contains("unknown stage kind \"camera\"")
            && e.contains("hint: valid kinds"),
        "{e}"
    );
    let e = run_err(
        bin()
            .arg("graph")
            .arg(top.join("pipeline.ron"))
            .args(["--set", "capture.pacing=sometimes"]),
    );
    assert!(e.contains("capture.pacing"), "{e}");
    std::fs::remove_dir_all(&d).ok();
}
