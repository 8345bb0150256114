//! Tracking accuracy on the ground-truth synthetic sequences, full length (300 frames,
//! `long` 1000): the tracker is trained on frame 0 only and must meet the targets
//! on every one (rotation MAE ≤ 1° per axis, tx/ty ≤ 1 % of the face width, tz ≤ 2 %,
//! every animation parameter ≤ 0.05, no divergence, no lost frame).

use facetrack::app::{rendered_sequence, row};
use facetrack::eval::{evaluate, EvalOptions, EvalReport};
use facetrack::io::states_csv::Status;
use facetrack::model::{FaceModel, N_VERTICES};
use facetrack::track::{Tracker, TrackerConfig};

fn run(name: &str, frames: usize, config: TrackerConfig) -> EvalReport {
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
