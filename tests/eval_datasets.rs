//! The paper's experiments on generated fixtures in the data sets' own layouts:
//! `facetrack synth --format bu|talking-face`, then `facetrack eval bu DIR` and
//! `facetrack eval talking-face DIR`, with known answers (the ground truth scored against
//! itself is 0; the tracker on a clean fixture stays under a measured bound), the plots
//! written and decodable, and the errors on bad folders.

use std::path::{Path, PathBuf};

use facetrack::eval::bu::{read_dat, score_sequence};
use facetrack::eval::talking_face::{point_metric, scored_points};
use facetrack::io::pts::read_pts;
use facetrack::io::states_csv::read_states;

mod common;
use common::{bin, run_err, run_ok, tmp};

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn png_size(path: &Path) -> (u32, u32) {
    image::open(path).unwrap().to_rgb8().dimensions()
}

fn synth(format: &str, scenario: &str, frames: usize, out: &Path) -> String {
    run_ok(
        bin()
            .args([
                "synth",
                "--format",
                format,
                "--scenario",
                scenario,
                "--frames",
            ])
            .arg(frames.to_string())
            .arg("--out")
            .arg(out),
    )
}

#[test]
fn bu_fixture_known_answers() {
    let d = tmp("bu");
    let data = d.join("data");
    let text = synth("bu", "yaw-sweep", 50, &data);
    assert!(text.contains("rendered 50 frames"), "{text}");
    let (avi, dat) = (data.join("yaw-sweep.avi"), data.join("yaw-sweep.dat"));
    // 320x240 video, 50 frames; the .dat has the skipped first row and one per frame.
    let mut r = facetrack::video::VideoReader::open(&avi).unwrap();
    let mut n = 0;
    while let Some(f) = r.read_gray().unwrap() {
        assert_eq!((f.width, f.height), (320, 240));
        n += 1;
    }
    assert_eq!(n, 50);
    let rows = read_dat(&dat).unwrap();
    assert_eq!(rows.len(), 51);

    // Ground truth against itself, through the files: 0.
    let gt_states = read_states(&data.join("yaw-sweep.gt.csv")).unwrap();
    let rot: Vec<[f64; 3]> = gt_states
        .iter()
        .map(|r| [r.state[0], r.state[1], r.state[2]])
        .collect();
    let s = score_sequence("yaw-sweep", &rows, &rot).unwrap();
    assert_eq!(s.frames, 50);
    assert!(s.mae_deg.iter().all(|v| *v < 1e-4), "{:?}", s.mae_deg);
    // The fixture really moves: yaw spans more than 10°.
    let yaw: Vec<f64> = s.gt_deg.iter().map(|a| a[1]).collect();
    let span =
        yaw.iter().cloned().fold(f64::MIN, f64::max) - yaw.iter().cloned().fold(f64::MAX, f64::min);
    assert!(span > 10.0, "yaw span {span}");

    // The tracker, auto-initialised, with the camera the fixture was rendered with.
    let out = d.join("eval");
    let text = run_ok(
        bin()
            .args(["eval", "bu"])
            .arg(&data)
            .args(["--camera", "image", "--out"])
            .arg(&out),
    );
    assert!(text.contains("OpenFace 1.x (published)"), "{text}");
    assert!(text.contains("yaw-sweep (50 frames)"), "{text}");
    let rep = json(&out.join("bu-report.json"));
    let mae = |rep: &serde_json::Value| -> Vec<f64> {
        (0..3)
            .map(|k| rep["mae_deg"][k].as_f64().unwrap())
            .collect()
    };
    // Measured 0.94 / 1.02 / 0.19 (pitch / yaw / roll).
    assert!(mae(&rep).iter().all(|v| *v < 1.5), "MAE {:?}", mae(&rep));
    assert_eq!(rep["sequences"][0]["score"]["frames"], 50);
    assert_eq!(png_size(&out.join("yaw-sweep-pose.png")), (900, 780));

    // OpenFace's intrinsics (focal 500, the default) on a fixture rendered with focal 320:
    // the perspective mismatch costs accuracy. Measured 1.12 / 3.44 / 0.57.
    let out = d.join("eval-openface");
    run_ok(bin().args(["eval", "bu"]).arg(&data).arg("--out").arg(&out));
    let rep = json(&out.join("bu-report.json"));
    assert_eq!(rep["camera"], "OpenFace");
    assert!(mae(&rep).iter().all(|v| *v < 4.5), "MAE {:?}", mae(&rep));
}

#[test]
fn talking_face_fixture_known_answers() {
    let d = tmp("tf");
    let data = d.join("data");
    synth("talking-face", "talk", 40, &data);
    for f in [
        "franck_00000.jpg",
        "franck_00000.pts",
        "franck_00039.pts",
        "gt.csv",
    ] {
        assert!(data.join(f).is_file(), "{f} missing");
    }
    assert_eq!(png_size(&data.join("franck_00000.jpg")), (360, 288));

    // Annotations against the true vertices: 0 (4 decimals in the files).
    let gt = read_states(&data.join("gt.csv")).unwrap();
    let pts: Vec<Vec<[f64; 2]>> = (0..40)
        .map(|i| read_pts(data.join(format!("franck_{i:05}.pts"))).unwrap())
        .collect();
    let verts: Vec<Vec<[f64; 2]>> = gt.iter().map(|r| r.vertices.clone()).collect();
    let m = point_metric(&pts, &verts, &scored_points()).unwrap();
    assert_eq!(m.frames, 40);
    assert!(m.mean_distance_px < 1e-3, "{}", m.mean_distance_px);

    // The tracker, initialised from frame 10's points, frames 10..=39, with pose noise.
    let out = d.join("eval");
    let text = run_ok(
        bin()
            .args(["eval", "talking-face"])
            .arg(&data)
            .args(["--frames", "10..40", "--pose-noise", "--out"])
            .arg(&out),
    );
    assert!(
        text.contains("frames 10..=39 (30 frames), 31 scored points"),
        "{text}"
    );
    assert!(text.contains("with pose noise"), "{text}");
    // The image sequence's end is no warning (OpenCV logs only errors).
    assert!(!text.contains("WARN"), "{text}");
    let rep = json(&out.join("talking-face-report.json"));
    assert_eq!(
        (rep["first"].as_u64(), rep["last"].as_u64()),
        (Some(10), Some(39))
    );
    let std = rep["points"]["mean_std_px"].as_f64().unwrap();
    // Measured 1.66 px (most of it the landmark fit of frame 10: FGNet has no point for
    // some of the iBUG points the fit uses, and the jaw line is approximate).
    assert!(std < 2.5, "point std {std}");
    // The pose noise degrades the animation SFIs (measured ~9.7 px).
    let noisy = rep["noisy"]["points"]["mean_std_px"].as_f64().unwrap();
    assert!(noisy > 2.0 * std, "noisy {noisy} clean {std}");
    assert_eq!(rep["points"]["frame_std_px"].as_array().unwrap().len(), 30);
    assert_eq!(rep["points"]["point_std_px"].as_array().unwrap().len(), 31);
    // gt.csv is there: AU errors with and without the noise.
    assert!(rep["au"]["au_mae_mean"].as_f64().is_some());
    assert!(rep["noisy"]["au"]["au_mae_mean"].as_f64().is_some());
    for p in ["talking-face-frame-std.png", "talking-face-point-std.png"] {
        assert_eq!(png_size(&out.join(p)), (900, 360), "{p}");
    }
}

#[test]
fn bad_folders_are_clear_errors() {
    let d = tmp("bad");
    let e = run_err(
        bin()
            .args(["eval", "bu"])
            .arg(&d)
            .arg("--out")
            .arg(d.join("o")),
    );
    assert!(
        e.contains("no BU sequences (NAME.avi with NAME.dat)"),
        "{e}"
    );
    std::fs::write(d.join("x.avi"), b"").unwrap();
    let e = run_err(
        bin()
            .args(["eval", "bu"])
            .arg(&d)
            .arg("--out")
            .arg(d.join("o")),
    );
    assert!(e.contains("x.dat beside it"), "{e}");
    std::fs::write(d.join("x.dat"), "1 2 3 4 5 6 7\n1 2 3 4 5 6\n").unwrap();
    let e = run_err(
        bin()
            .args(["eval", "bu"])
            .arg(&d)
            .arg("--out")
            .arg(d.join("o")),
    );
    assert!(e.contains("x.dat:2: 6 columns"), "{e}");

    // A mirrored annotation: the layout check names the file and the pair.
    let t = tmp("bad-tf");
    let src: PathBuf = common_still();
    std::fs::copy(&src, t.join("franck_00000.jpg")).unwrap();
    let mut text = String::from("version: 1\nn_points: 68\n{\n");
    for i in 0..68 {
        text += &format!("{} {}\n", 100 - i, 50 + i);
    }
    text += "}\n";
    std::fs::write(t.join("franck_00000.pts"), text).unwrap();
    let e = run_err(
        bin()
            .args(["eval", "talking-face"])
            .arg(&t)
            .arg("--out")
            .arg(t.join("o")),
    );
    assert!(
        e.contains("franck_00000.pts: FGNet point 0 should be left of point 14"),
        "{e}"
    );
    let e = run_err(
        bin()
            .args(["eval", "talking-face"])
            .arg(&t)
            .args(["--frames", "5..9"]),
    );
    assert!(
        e.contains("no franck_NNNNN.jpg frames numbered 5..=8"),
        "{e}"
    );
    let e = run_err(bin().arg("eval"));
    assert!(
        e.contains("give --gt GT.csv and --states STATES.csv, or a data set"),
        "{e}"
    );
}

/// Any JPEG: the sample still.
fn common_still() -> PathBuf {
    facetrack::io::samples_dir().join("single_face.jpg")
}
