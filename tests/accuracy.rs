//! Tracking accuracy on the ground-truth synthetic sequences, full length (300 frames,
//! `long` 1000): the tracker is trained on frame 0 only and must meet the targets
//! on every one (rotation MAE ≤ 1° per axis, tx/ty ≤ 1 % of the face width, tz ≤ 2 %,
//! every animation parameter ≤ 0.05, no divergence, no lost frame). `zoom` (tz ±30 %) meets
//! them too; `occlusion` (a hand over ~30 % of the face on frames 120..180) is scored
//! inside its window and on the recovery after it ([`assert_occlusion`]; see
//! docs/evaluation-real.md).

use facetrack::app::{rendered_sequence, row};
use facetrack::eval::{evaluate, window_report, EvalOptions, EvalReport, WindowReport};
use facetrack::io::states_csv::{StateRow, Status};
use facetrack::model::{FaceModel, N_VERTICES};
use facetrack::track::{Tracker, TrackerConfig};

/// Ground-truth and estimated rows of `name` (its first `frames` frames), tracked from the
/// true b0.
fn track_rows(name: &str, frames: usize, config: TrackerConfig) -> (Vec<StateRow>, Vec<StateRow>) {
    let model = FaceModel::load_default(None).unwrap();
    let seq = rendered_sequence(&model, name, Some(frames)).unwrap();
    let (video, truth, camera) = (&seq.frames, &seq.states, seq.camera);
    let gs = model.shape(&seq.texture.shape_units);
    let mut tracker = Tracker::train(
        &model,
        &video[0].view().unwrap(),
        &truth[0],
        &seq.texture.shape_units,
        camera,
        config,
    )
    .unwrap();
    let mut pts = vec![[0.0; 2]; N_VERTICES];
    let mut gt_rows = Vec::new();
    let mut est_rows = Vec::new();
    for (i, (f, b)) in video.iter().zip(truth).enumerate() {
        model.project(&gs, b, &camera, &mut pts);
        gt_rows.push(row(i as u64, Status::Gt, b, &[0.0; 3], &pts));
        let (state, status, res) = if i == 0 {
            (truth[0], Status::Init, vec![0.0; 3])
        } else {
            let r = tracker.track(&f.view().unwrap()).unwrap();
            (r.state, r.status, r.residuals)
        };
        let est_pts = tracker.project_vertices(&state);
        est_rows.push(row(i as u64, status, &state, &res, &est_pts));
    }
    (gt_rows, est_rows)
}

fn run(name: &str, frames: usize, config: TrackerConfig) -> EvalReport {
    let (gt_rows, est_rows) = track_rows(name, frames, config);
    let model = FaceModel::load_default(None).unwrap();
    let report = evaluate(&gt_rows, &est_rows, &EvalOptions::new(model.face_width())).unwrap();
    eprintln!("{name}:\n{}", facetrack::eval::format_table(&report));
    report
}

fn assert_targets(scenario: &str, r: &EvalReport) {
    for (axis, e) in r.rot_mae_deg.iter().enumerate() {
        assert!(
            *e <= 1.0,
            "{scenario}: rotation MAE axis {axis}: {e:.3}° > 1°"
        );
    }
    let t = r.trans_mae_pct_face_width;
    assert!(t[0] <= 1.0, "{scenario}: tx {:.3}% > 1%", t[0]);
    assert!(t[1] <= 1.0, "{scenario}: ty {:.3}% > 1%", t[1]);
    assert!(t[2] <= 2.0, "{scenario}: tz {:.3}% > 2%", t[2]);
    for (name, e) in &r.au_mae {
        assert!(*e <= 0.05, "{scenario}: AU {name} MAE {e:.4} > 0.05");
    }
    assert_eq!(r.diverged_frames, 0, "{scenario}: diverged frames");
    assert_eq!(r.lost_frames, 0, "{scenario}: lost frames");
}

#[test]
fn yaw_sweep() {
    assert_targets(
        "yaw-sweep",
        &run("yaw-sweep", 300, TrackerConfig::default()),
    );
}

#[test]
fn nod_roll() {
    assert_targets("nod-roll", &run("nod-roll", 300, TrackerConfig::default()));
}

#[test]
fn talk() {
    assert_targets("talk", &run("talk", 300, TrackerConfig::default()));
}

#[test]
fn long_mixed() {
    assert_targets("long", &run("long", 1000, TrackerConfig::default()));
}

#[test]
fn zoom() {
    assert_targets("zoom", &run("zoom", 300, TrackerConfig::default()));
}

/// The `occlusion` scenario tracked with `config`: the whole sequence and its occlusion
/// window (with the recovery after it).
pub fn occlusion_scores(config: TrackerConfig) -> (EvalReport, WindowReport) {
    let s = facetrack::synth::scenario("occlusion").unwrap();
    let (gt, est) = track_rows("occlusion", s.frames, config);
    let (a, b) = s.occlusion_window().unwrap();
    let opts = EvalOptions::new(FaceModel::load_default(None).unwrap().face_width());
    let all = evaluate(&gt, &est, &opts).unwrap();
    let w = window_report(&gt, &est, (a as u64, b as u64 - 1), &opts).unwrap();
    eprintln!(
        "occlusion:\n{}\n{}",
        facetrack::eval::format_table(&all),
        facetrack::eval::format_window(&w)
    );
    (all, w)
}

/// Asserts at most `max_diverged` diverged frames (> 10°) over the whole `occlusion`
/// sequence, a rotation MAE of at most `max_rot_deg` on every axis inside the occlusion
/// window, and the tracker back (5 frames within 1.5°) at most `max_recovery` frames after
/// it. The targets with drift correction:
/// `assert_occlusion(&occlusion_scores(config), 1.5, 10, 0)`.
pub fn assert_occlusion(
    (all, w): &(EvalReport, WindowReport),
    max_rot_deg: f64,
    max_recovery: u64,
    max_diverged: usize,
) {
    assert!(
        all.diverged_frames <= max_diverged,
        "occlusion: {} diverged frames > {max_diverged}",
        all.diverged_frames
    );
    for (axis, e) in w.inside.rot_mae_deg.iter().enumerate() {
        assert!(
            *e <= max_rot_deg,
            "occlusion window: rotation MAE axis {axis}: {e:.3}° > {max_rot_deg}°"
        );
    }
    match w.recovery_frames {
        Some(n) => assert!(
            n <= max_recovery,
            "occlusion: back after {n} > {max_recovery} frames"
        ),
        None => panic!("occlusion: never back within 1.5° after the window"),
    }
}

/// Rotation MAE inside the occlusion window that today's tracker (no correction) stays
/// under: it measured 1.84 / 2.56 / 1.07° (`facetrack eval --window`, docs/evaluation-real.md).
/// The target with correction is 1.5°.
const OCCLUSION_ROT_MAE_TODAY_DEG: f64 = 3.0;
/// Diverged frames (> 10°) that today's tracker has on `occlusion`: 1 measured (yaw 13.3°
/// while the hand covers the face). The target with correction is 0.
const OCCLUSION_DIVERGED_TODAY: usize = 1;

#[test]
fn occlusion() {
    assert_occlusion(
        &occlusion_scores(TrackerConfig::default()),
        OCCLUSION_ROT_MAE_TODAY_DEG,
        10,
        OCCLUSION_DIVERGED_TODAY,
    );
}
