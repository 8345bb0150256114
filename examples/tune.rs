//! Parameter study of the tracker on the synthetic scenarios: one summary line per
//! scenario. Settings come from environment variables (see `config()`), so the defaults
//! in `TrackerConfig::default()` can be chosen on measurements:
//! `cargo run --release --example tune` (FRAMES=160 NORM=raw|z RT=1e-4 ROT=12 ...;
//! LIDS=0,1 the SFIs with the lid mask, LIDS=none none; SEED= the training seed; AUS=1
//! every animation parameter's MAE; DUMP=file per-frame truth/estimate; ANCHOR=γ the
//! reference update's pull toward the frame-0 reference, 0 the paper's update).
use facetrack::app::{rendered_sequence, row};
use facetrack::eval::{evaluate, EvalOptions};
use facetrack::io::states_csv::Status;
use facetrack::model::{FaceModel, N_VERTICES};
use facetrack::track::{Tracker, TrackerConfig};
use facetrack::warp::Normalisation;

fn env(name: &str) -> Option<f64> {
    std::env::var(name).ok().and_then(|v| v.parse().ok())
}

fn config() -> TrackerConfig {
    let mut c = TrackerConfig::default();
    if let Ok(n) = std::env::var("NORM") {
        c.normalisation = if n == "raw" {
            Normalisation::Raw
        } else {
            Normalisation::ZeroMeanUnitVar
        };
    }
    if let Some(v) = env("RT") {
        c.cca_rel_tol = v;
    }
    if let Some(v) = env("ROT") {
        for i in 0..3 {
            c.ranges[i] = v.to_radians();
        }
    }
    if let Some(v) = env("TXY") {
        c.ranges[3] = v;
        c.ranges[4] = v;
    }
    if let Some(v) = env("TZ") {
        c.ranges[5] = v;
    }
    if let Some(v) = env("AU") {
        for i in 6..13 {
            c.ranges[i] = v;
        }
    }
    if let Some(v) = env("EYE") {
        c.ranges[13] = v;
        c.ranges[14] = v;
    }
    if let Some(v) = env("ITERS") {
        c.iterations = v as usize;
    }
    if let Some(v) = env("ALPHA") {
        c.alpha = v;
    }
    if let Some(v) = env("CLAMP") {
        c.residual_clamp = Some(v as f32);
    }
    if std::env::var("MASK").is_ok() {
        c.mask_back_facing = true;
    }
    if let Some(v) = env("POSEX") {
        c.sfis[0].spec.region[0] = -v;
        c.sfis[0].spec.region[1] = v;
    }
    if let Some(v) = env("POSEY0") {
        c.sfis[0].spec.region[2] = v;
    }
    if let Some(v) = env("POSEY1") {
        c.sfis[0].spec.region[3] = v;
    }
    if std::env::var("NOMASK").is_ok() {
        c.mask_back_facing = false;
    }
    if let Some(v) = env("ECLO") {
        c.anim_limits[6].0 = v;
    }
    if let Some(v) = env("ECHI") {
        c.anim_limits[6].1 = v;
    }
    if let Some(v) = env("ECR") {
        c.ranges[12] = v;
    }
    if std::env::var("NOHOLD").is_ok() {
        c.gaze_hold_above = None;
    }
    if let Some(v) = env("HOLD") {
        c.gaze_hold_above = Some(v);
    }
    if let Some(v) = env("GRAZE") {
        c.grazing_cos = v;
    }
    if let Some(v) = env("NUIS") {
        c.sfis[0].nuisance = v;
    }
    if let Some(v) = env("NUISAU") {
        c.sfis[1].nuisance = v;
        c.sfis[2].nuisance = v;
    }
    if let Some(v) = env("PASSES") {
        c.passes = v as usize;
    }
    // LIDS=0,1: SFIs whose lid-covered eye pixels are left out (LIDS=none: no SFI).
    if let Ok(v) = std::env::var("LIDS") {
        for s in &mut c.sfis {
            s.mask_lids = false;
        }
        for k in v.split(',').filter_map(|k| k.parse::<usize>().ok()) {
            c.sfis[k].mask_lids = true;
        }
    }
    if let Some(v) = env("SEED") {
        c.seed = v as u64;
    }
    if let Some(v) = env("ANCHOR") {
        c.ref_anchor = v;
    }
    if let Some(v) = env("SCALE") {
        for s in &mut c.sfis {
            s.samples = (s.samples as f64 * v) as usize;
        }
    }
    c
}

thread_local!(static LAST: std::cell::RefCell<String> = const { std::cell::RefCell::new(String::new()) });

fn main() {
    let model = FaceModel::load_default(None).unwrap();
    let frames = env("FRAMES").map(|v| v as usize);
    let names = std::env::var("SCEN").unwrap_or("yaw-sweep,nod-roll,talk,long".into());
    let mut au_worst = 0.0f64;
    for name in names.split(',') {
        let seq = rendered_sequence(&model, name, frames).unwrap();
        let (video, truth, camera, texture) = (&seq.frames, &seq.states, seq.camera, &seq.texture);
        let gs = model.shape(&texture.shape_units);
        let t0 = std::time::Instant::now();
        let mut tracker = Tracker::train(
            &model,
            &video[0].view().unwrap(),
            &truth[0],
            &texture.shape_units,
            camera,
            config(),
        )
        .unwrap();
        let train = t0.elapsed().as_secs_f64();
        let mut pts = vec![[0.0; 2]; N_VERTICES];
        let (mut g, mut e) = (Vec::new(), Vec::new());
        let mut track_s = 0.0f64;
        for (i, (f, b)) in video.iter().zip(truth).enumerate() {
            model.project(&gs, b, &camera, &mut pts);
            g.push(row(i as u64, Status::Gt, b, &[0.0; 3], &pts));
            let oracle = std::env::var("ORACLE").unwrap_or_default();
            let s = if i == 0 {
                truth[0]
            } else if oracle == "pose" || oracle == "anim" {
                // Diagnosis: the other SFIs' parameters are set to the truth.
                let mut st = *tracker.state();
                let (fixed, run): (std::ops::Range<usize>, Vec<usize>) = if oracle == "pose" {
                    (0..6, vec![1, 2])
                } else {
                    (6..15, vec![0])
                };
                for k in fixed {
                    st[k] = b[k];
                }
                for k in run {
                    tracker.refine_sfi(k, &f.view().unwrap(), &mut st).unwrap();
                }
                tracker.set_state(st);
                st
            } else {
                let t = std::time::Instant::now();
                let st = tracker.track(&f.view().unwrap()).unwrap().state;
                track_s += t.elapsed().as_secs_f64();
                st
            };
            if let Ok(d) = std::env::var("DUMP") {
                use std::io::Write;
                let mut f = std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(&d)
                    .unwrap();
                writeln!(
                    f,
                    "{name} {i} {}",
                    (0..15)
                        .map(|k| format!("{:.3}/{:.3}", b[k], s[k]))
                        .collect::<Vec<_>>()
                        .join(" ")
                )
                .unwrap();
            }
            e.push(row(
                i as u64,
                Status::Tracked,
                &s,
                &[0.0; 3],
                &tracker.project_vertices(&s),
            ));
        }
        let r = evaluate(&g, &e, &EvalOptions::new(model.face_width())).unwrap();
        let (wn, wv) =
            r.au_mae.iter().fold(
                ("", 0.0f64),
                |a, (k, v)| if *v > a.1 { (k.as_str(), *v) } else { a },
            );
        au_worst = au_worst.max(wv);
        LAST.with(|l| {
            l.borrow_mut().push_str(&format!(
                "{name}: {:?}\n",
                r.au_mae
                    .iter()
                    .map(|(k, v)| format!("{}={v:.3}", &k[..8.min(k.len())]))
                    .collect::<Vec<_>>()
            ))
        });
        println!(
            "{name:10} rot {:.2} {:.2} {:.2} (max {:.1} {:.1} {:.1}) t% {:.2} {:.2} {:.2} AU mean {:.3} worst {wn} {wv:.3} pts {:.2}px div {} train {:.0}ms track {:.0}us/frame",
            r.rot_mae_deg[0], r.rot_mae_deg[1], r.rot_mae_deg[2], r.rot_max_deg[0], r.rot_max_deg[1], r.rot_max_deg[2],
            r.trans_mae_pct_face_width[0], r.trans_mae_pct_face_width[1], r.trans_mae_pct_face_width[2],
            r.au_mae_mean, r.point_std_px, r.diverged_frames, train * 1e3,
            track_s * 1e6 / (video.len().max(2) - 1) as f64
        );
    }
    println!("worst AU MAE {au_worst:.3}");
    if std::env::var("AUS").is_ok() {
        println!("{}", LAST.with(|l| l.borrow().clone()));
    }
}
