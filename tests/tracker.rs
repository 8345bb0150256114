//! Known-answer tests of the tracker's pieces on real texture: the warp of a rendered
//! frame reproduces the texture's patch; one perturbed frame is corrected towards the
//! truth (the sign test); trained models survive a save/load round trip and bad files are
//! refused with a clear error.

use facetrack::app::{default_background, samples_dir};
use facetrack::frame::Frame;
use facetrack::model::{Camera, FaceModel, State};
use facetrack::synth::{self, render_face, SynthOptions, TextureSource};
use facetrack::track::{store, Tracker, TrackerConfig};
use facetrack::warp::{Normalisation, SfiSpec, Template};

fn setup() -> (FaceModel, TextureSource, Frame, State) {
    let model = FaceModel::load_default(None).unwrap();
    let still = samples_dir().join("takeo.ppm");
    let texture = TextureSource::from_still(&model, &still, still.with_extension("pts")).unwrap();
    let opts = SynthOptions::default();
    let bg = default_background().unwrap();
    let bg = synth::fit_background(&bg, opts.width, opts.height).unwrap();
    let b0 = synth::start_state(&model, &texture.shape_units, &opts);
    (model, texture, bg, b0)
}

fn render(model: &FaceModel, tex: &TextureSource, bg: &Frame, b: &State) -> Frame {
    let mut f = bg.clone();
    render_face(model, tex, b, &mut f).unwrap();
    f.view().unwrap().to_gray()
}

/// Frame 0 rendered at `b0` and the default tracker trained on it.
fn trained(model: &FaceModel, tex: &TextureSource, bg: &Frame, b0: &State) -> (Frame, Tracker) {
    let f0 = render(model, tex, bg, b0);
    let cam = Camera::for_image(640, 480);
    let tracker = Tracker::train(
        model,
        &f0.view().unwrap(),
        b0,
        &tex.shape_units,
        cam,
        TrackerConfig::default(),
    )
    .unwrap();
    (f0, tracker)
}

#[test]
fn warp_of_a_rendered_frame_reproduces_the_texture_patch() {
    let (model, tex, bg, b0) = setup();
    let gs = model.shape(&tex.shape_units);
    // The reference: the patch cut straight out of the photo at its fitted state.
    let photo = tex.image.view().unwrap().to_gray();
    let mut tex_pts = vec![[0.0; 2]; 113];
    model.project(&gs, &tex.state, &tex.camera, &mut tex_pts);
    let cam = Camera::for_image(640, 480);
    for spec in [SfiSpec::pose(), SfiSpec::upper(), SfiSpec::mouth()] {
        let t = Template::new(&model, &spec).unwrap();
        let mut want = vec![0.0f32; t.len()];
        t.warp(
            &photo.view().unwrap(),
            &tex_pts,
            Normalisation::Raw,
            &mut want,
        )
        .unwrap();
        for (k, (rx, ry, jaw)) in [(0.0, 0.0, 0.0), (0.0, 20.0, 0.0), (15.0, -10.0, 0.5)]
            .iter()
            .enumerate()
        {
            let mut b = b0;
            b[0] = f64::to_radians(*rx);
            b[1] = f64::to_radians(*ry);
            b[7] = *jaw;
            let frame = render(&model, &tex, &bg, &b);
            let mut pts = vec![[0.0; 2]; 113];
            model.project(&gs, &b, &cam, &mut pts);
            let front = model.front_facing(&pts);
            let mut got = vec![0.0f32; t.len()];
            t.warp(&frame.view().unwrap(), &pts, Normalisation::Raw, &mut got)
                .unwrap();
            let (mut sum, mut n) = (0.0f64, 0usize);
            for (face, range) in t.runs() {
                if front[face] {
                    for i in range {
                        sum += (got[i] - want[i]).abs() as f64;
                        n += 1;
                    }
                }
            }
            let mae = sum / n as f64;
            // Stated tolerance: 1.5 grey levels mean absolute difference (two bilinear
            // resamplings of a 1.9x upsampled photo; measured 0.46-1.12), over at least
            // 80 % of the patch (the front-facing part).
            eprintln!(
                "{} case {k}: MAE {mae:.2} grey levels over {n} of {} pixels",
                spec.name,
                t.len()
            );
            assert!(mae < 1.5, "{} case {k}: MAE {mae:.2}", spec.name);
            assert!(
                n > t.len() * 8 / 10,
                "{} case {k}: only {n} front-facing pixels",
                spec.name
            );
        }
    }
}

#[test]
fn one_perturbed_frame_is_corrected_towards_the_truth() {
    let (model, tex, bg, b0) = setup();
    let (f0, tracker) = trained(&model, &tex, &bg, &b0);
    // Each parameter alone: start off by +Δ (and −Δ) on the same frame; tracking must
    // bring the estimate at least 80 % of the way back, with the right sign.
    let deltas: [(usize, f64); 15] = [
        (0, 4f64.to_radians()),
        (1, 4f64.to_radians()),
        (2, 4f64.to_radians()),
        (3, 0.05),
        (4, 0.05),
        (5, 0.03 * b0[5]),
        (6, 0.3),
        (7, 0.3),
        (8, 0.3),
        (9, 0.3),
        (10, 0.3),
        (11, 0.3),
        (12, 0.2),
        (13, 0.3),
        (14, 0.3),
    ];
    for (i, d) in deltas {
        for sign in [1.0, -1.0] {
            let mut t = tracker.clone();
            let mut start = b0;
            start[i] += sign * d;
            t.set_state(start);
            let r = t.track(&f0.view().unwrap()).unwrap();
            let before = (start[i] - b0[i]).abs();
            let after = (r.state[i] - b0[i]).abs();
            assert!(
                after < 0.2 * before,
                "param {i} off by {:+}: error {before:.4} -> {after:.4} (estimate {:.4}, truth {:.4})",
                sign * d,
                r.state[i],
                b0[i]
            );
        }
    }
}

#[test]
fn trained_models_round_trip_and_bad_files_are_refused() {
    let (model, tex, bg, b0) = setup();
    let (_, tracker) = trained(&model, &tex, &bg, &b0);
    let dir = std::env::temp_dir().join(format!("ft-store-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("model.ftm");
    store::save(&tracker, &p).unwrap();
    let loaded = store::load(&model, &p).unwrap();
    let mut b = b0;
    b[1] = 3f64.to_radians();
    let f1 = render(&model, &tex, &bg, &b);
    let (mut a, mut c) = (tracker.clone(), loaded);
    let ra = a.track(&f1.view().unwrap()).unwrap();
    let rc = c.track(&f1.view().unwrap()).unwrap();
    assert_eq!(
        ra.state, rc.state,
        "a loaded model tracks exactly like the trained one"
    );

    let bytes = std::fs::read(&p).unwrap();
    // Wrong version.
    let mut v = bytes.clone();
    let off = b"facetrack-trained-model\n".len();
    v[off] = 9;
    std::fs::write(dir.join("v.ftm"), &v).unwrap();
    let e = store::load(&model, &dir.join("v.ftm"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("format version 9") && e.contains("retrain"),
        "{e}"
    );
    // Truncated payload.
    std::fs::write(dir.join("t.ftm"), &bytes[..bytes.len() - 100]).unwrap();
    let e = store::load(&model, &dir.join("t.ftm"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("truncated"), "{e}");
    // Not a model at all.
    std::fs::write(dir.join("x.ftm"), b"hello").unwrap();
    let e = store::load(&model, &dir.join("x.ftm"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("not a facetrack trained model"), "{e}");
    // Another model file (different hash).
    let mut other = model.clone();
    other.sha256 = "0".repeat(64);
    let e = store::load(&other, &p).unwrap_err().to_string();
    assert!(e.contains("SHA-256") && e.contains("retrain"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// `Tracker::train` trains its SFIs on threads of their own: each SFI's map and
/// reference are exactly those of training that SFI alone (`Tracker::train_sfi`, what a
/// pipeline stage does), bit for bit, and two trainings give the same tracker.
#[test]
fn threaded_training_equals_training_each_sfi_alone() {
    let (model, tex, bg, b0) = setup();
    let (f0, tracker) = trained(&model, &tex, &bg, &b0);
    let cam = Camera::for_image(640, 480);
    let config = TrackerConfig::default();
    assert_eq!(tracker.sfis().len(), config.sfis.len());
    for (k, got) in tracker.sfis().iter().enumerate() {
        let alone = Tracker::train_sfi(
            &model,
            &f0.view().unwrap(),
            &b0,
            &tex.shape_units,
            cam,
            config.clone(),
            k,
        )
        .unwrap();
        assert_eq!(got.params, alone.params, "SFI {k}");
        assert_eq!(got.g, alone.g, "SFI {k}: G");
        assert_eq!(got.x_ref, alone.x_ref, "SFI {k}: reference");
        assert!(got.g.rank > 0, "SFI {k}: an empty map");
    }
    let (_, again) = trained(&model, &tex, &bg, &b0);
    for (a, b) in tracker.sfis().iter().zip(again.sfis()) {
        assert_eq!(a.g, b.g);
    }
}
