//! Real video scored against the committed independent reference: `facetrack track` on
//! `single_face.mp4` (72 frames, default settings: the drift correction on) and `facetrack eval landmarks` against
//! MediaPipe face mesh's points (`eval/ref/`, made by `tools/make-references`; see
//! docs/evaluation-real.md), and the command's errors on bad input.

mod common;

use common::{bin, root, run_err, run_ok, tmp};
use facetrack::io::samples_dir;

/// NME against MediaPipe that `track` with its defaults gave on single_face.mp4, percent:
/// the landmark-fitted initialisation and the drift correction (checks every 5 frames,
/// delay 3, output offset, learned shape, each frame reported 2 frames late;
/// docs/correction.md). Each frame as it is tracked (`--report-lag 0`,
/// [`MEASURED_LAG0_NME_PCT`]) 4.60 (4.56–4.64 over seven training seeds); without the
/// correction ([`MEASURED_UNCORRECTED_NME_PCT`]) 5.93; with the shape held
/// ([`MEASURED_HELD_SHAPE_NME_PCT`]) 4.61; with the eye-based b0 of the paper 8.76.
pub const MEASURED_NME_PCT: f64 = 4.46;
/// The bound asserted: today's number with a margin for decoder and libm differences
/// (the target is 4.5 %).
pub const NME_BOUND_PCT: f64 = 4.6;
/// NME against MediaPipe of `track --report-lag 0` (each frame written as it is
/// tracked, the checks of later frames not in it) on single_face.mp4, percent.
pub const MEASURED_LAG0_NME_PCT: f64 = 4.60;
/// NME against MediaPipe of `track --correct-hold-shape` (the correction without the
/// learned shape) on single_face.mp4, percent.
pub const MEASURED_HELD_SHAPE_NME_PCT: f64 = 4.61;
/// NME against MediaPipe of `track --correct-every 0` (the landmark initialisation, no
/// drift correction) on single_face.mp4, percent.
pub const MEASURED_UNCORRECTED_NME_PCT: f64 = 5.93;
/// The model floor against the same reference, measured with the same command (`--floor`):
/// no tracker can be far below it, so a score under 90 % of it means the scorer is broken.
pub const FLOOR_NME_PCT: f64 = 3.56;

fn reference(name: &str) -> std::path::PathBuf {
    root().join("eval/ref").join(name)
}

fn number(report: &serde_json::Value, key: &str) -> f64 {
    report[key]
        .as_f64()
        .unwrap_or_else(|| panic!("{key} in {report}"))
}

/// `facetrack track` on single_face.mp4 with `args` into a fresh `name` folder, scored
/// against MediaPipe: the printed table, the JSON report and the folder.
fn track_and_score(name: &str, args: &[&str]) -> (String, serde_json::Value, std::path::PathBuf) {
    let out = tmp(name);
    run_ok(
        bin()
            .arg("track")
            .arg("--input")
            .arg(samples_dir().join("single_face.mp4"))
            .arg("--out")
            .arg(&out)
            .args(args),
    );
    let json = out.join("nme.json");
    let text = run_ok(
        bin()
            .args(["eval", "landmarks", "--ref"])
            .arg(reference("single_face.mp4.mediapipe.csv"))
            .arg("--states")
            .arg(out.join("states.csv"))
            .arg("--json")
            .arg(&json),
    );
    println!("{text}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    (text, v["report"].clone(), out)
}

#[test]
fn single_face_against_mediapipe() {
    let (text, r, _) = track_and_score("evlm-track", &[]);
    let r = &r;
    let nme = number(r, "nme_mean_pct");
    println!("NME {nme:.2} % (measured {MEASURED_NME_PCT} %, bound {NME_BOUND_PCT} %)");
    assert_eq!(r["frames_scored"], 72, "{r}");
    assert_eq!(r["lost_with_face"], 0, "{r}");
    assert_eq!(r["reacquisitions"], 0, "{r}");
    assert_eq!(r["per_frame"].as_array().unwrap().len(), 72);
    assert!(nme <= NME_BOUND_PCT, "NME {nme:.2} % > {NME_BOUND_PCT} %");
    assert!(
        nme >= 0.9 * FLOOR_NME_PCT,
        "NME {nme:.2} % below the model floor"
    );
    assert!(text.contains("NME mean (%)") && text.contains(&format!("{nme:.2}")));
}

/// The drift correction's output offset removes most of what the mouth SFI gets wrong on
/// the smile: with its defaults (checks every 5 frames) the NME is at least 1 point
/// below the same tracker's without it, in the same run; and learning the shape (the
/// default) takes at least 0.1 of it (against `--correct-hold-shape`, measured 4.73 %).
#[test]
fn the_drift_correction_lowers_the_nme_on_single_face() {
    let (_, plain, _) = track_and_score("evlm-plain", &["--correct-every", "0"]);
    let (_, corrected, _) = track_and_score("evlm-corrected", &[]);
    let (_, held, _) = track_and_score("evlm-held", &["--correct-hold-shape"]);
    let (p, c, h) = (
        number(&plain, "nme_mean_pct"),
        number(&corrected, "nme_mean_pct"),
        number(&held, "nme_mean_pct"),
    );
    println!(
        "NME {p:.2} % without, {c:.2} % with the correction, {h:.2} % with its shape held \
         (measured {MEASURED_UNCORRECTED_NME_PCT} / {MEASURED_NME_PCT} / \
         {MEASURED_HELD_SHAPE_NME_PCT} %)"
    );
    assert!(c <= p - 1.0, "corrected {c:.2} % is not 1 below {p:.2} %");
    assert!(
        c <= h - 0.1,
        "learning the shape: {c:.2} %, holding it {h:.2} %"
    );
    assert_eq!(held["lost_with_face"], 0, "{held}");
    assert_eq!(plain["lost_with_face"], 0, "{plain}");
}

/// By default each frame is written two frames late (`--report-lag 2`), with the checks
/// applied by then: with the default delay 3, every frame gets the checks of the frames
/// up to its own. The frames before the first check (frame 5) are written as with
/// `--report-lag 0`, the rows, statuses and JSON lines are the same in number and
/// order, later rows change, and the NME falls by at least 0.05 points in the same run
/// (measured 4.60 → 4.46 %).
#[test]
fn reporting_each_frame_two_frames_late_gives_it_the_checks_up_to_its_own() {
    let (_, now, now_dir) = track_and_score("evlm-lag0", &["--report-lag", "0"]);
    let (_, late, late_dir) = track_and_score("evlm-lag2", &["--jsonl"]);
    let (n, l) = (number(&now, "nme_mean_pct"), number(&late, "nme_mean_pct"));
    println!(
        "NME {n:.2} % as tracked, {l:.2} % two frames late (measured \
         {MEASURED_LAG0_NME_PCT} / {MEASURED_NME_PCT} %)"
    );
    assert!(
        l <= n - 0.05,
        "two frames late {l:.2} %, as tracked {n:.2} %"
    );
    assert_eq!(late["lost_with_face"], 0, "{late}");
    let rows = |dir: &std::path::Path| -> Vec<String> {
        std::fs::read_to_string(dir.join("states.csv"))
            .unwrap()
            .lines()
            .map(str::to_string)
            .collect()
    };
    let (a, b) = (rows(&now_dir), rows(&late_dir));
    assert_eq!(a.len(), b.len());
    // The header and frames 0..=4.
    assert_eq!(a[..6], b[..6], "the rows before the first check");
    let status = |r: &str| r.split(',').take(2).collect::<Vec<_>>().join(",");
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(status(x), status(y));
    }
    assert!(a[6..] != b[6..], "no row changed");
    // states.jsonl: one line per frame, in order.
    let jsonl = std::fs::read_to_string(late_dir.join("states.jsonl")).unwrap();
    for (k, line) in jsonl.lines().enumerate() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        assert_eq!(v["frame"], k as u64, "line {k}");
    }
    assert_eq!(jsonl.lines().count(), 72);
    // A lag without the correction is refused.
    let err = run_err(
        bin()
            .args(["track", "--input"])
            .arg(samples_dir().join("single_face.mp4"))
            .arg("--out")
            .arg(tmp("evlm-lag-off"))
            .args(["--report-lag", "2", "--correct-every", "0"]),
    );
    assert!(
        err.contains("--report-lag 2") && err.contains("--correct-every 0"),
        "{err}"
    );
}

#[test]
fn the_two_references_agree_and_the_floor_is_below_both() {
    let text = run_ok(
        bin()
            .args(["eval", "landmarks", "--ref"])
            .arg(reference("single_face.mp4.dlib.csv"))
            .arg("--against")
            .arg(reference("single_face.mp4.mediapipe.csv")),
    );
    let mean = |t: &str| -> Vec<f64> {
        t.lines()
            .find(|l| l.starts_with("NME mean (%)"))
            .unwrap_or_else(|| panic!("{t}"))
            .split_whitespace()
            .skip(3)
            .map(|v| v.parse().unwrap())
            .collect()
    };
    // MediaPipe against dlib through the 46 pairs: 3.74 % when measured.
    let m = mean(&text)[0];
    assert!((3.0..4.5).contains(&m), "MediaPipe vs dlib {m} %\n{text}");
}

#[test]
fn bad_inputs_name_the_file() {
    let dir = tmp("evlm-bad");
    let states = dir.join("states.csv");
    std::fs::write(&states, "frame,status\n").unwrap();
    let e = run_err(
        bin()
            .args(["eval", "landmarks", "--ref"])
            .arg(dir.join("none.csv"))
            .arg("--states")
            .arg(&states),
    );
    assert!(
        e.contains("none.csv: cannot read the landmark reference"),
        "{e}"
    );
    let bad_ref = dir.join("bad.csv");
    std::fs::write(&bad_ref, "frame,x0,y1\n").unwrap();
    let e = run_err(
        bin()
            .args(["eval", "landmarks", "--ref"])
            .arg(&bad_ref)
            .arg("--states")
            .arg(&states),
    );
    assert!(
        e.contains("bad.csv:1: header column 2: expected `y0`, found `y1`"),
        "{e}"
    );
    let e = run_err(
        bin()
            .args(["eval", "landmarks", "--ref"])
            .arg(reference("single_face.mp4.mediapipe.csv"))
            .arg("--states")
            .arg(&states),
    );
    assert!(e.contains("states.csv:1: header column"), "{e}");
}
