//! Known answers of the drift correction (`track::correct`, `app::session`): landmarks
//! projected from a known state are fitted back to it; applying a check moves the state by
//! exactly the gain's share of the measured difference (a reset by all of it, with the
//! references back at their anchors); a session applies each check exactly `delay` frames
//! after the frame checked, and the same checks given from outside (the pipeline's way)
//! give the same states bit for bit; the reported state carries the output offset, the
//! bias the last blend measured; a frame a check resets, or re-acquires after judging the
//! track lost, is `corrected`.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use facetrack::app::session::{Session, SessionOptions};
use facetrack::app::{rendered_sequence, RenderedSequence};
use facetrack::fit::CORRESPONDENCES;
use facetrack::frame::FrameView;
use facetrack::io::pts::N_PTS;
use facetrack::io::states_csv::Status;
use facetrack::model::{FaceModel, State, N_STATE, N_VERTICES};
use facetrack::track::correct::{
    self, Action, CorrectError, CorrectionConfig, Landmarker, Observation, Outcome,
};
use facetrack::track::{Tracker, TrackerConfig};

/// The 68 points a perfect landmarker would give for the model at `b` (the 22 iBUG points
/// without a Candide vertex at the centroid: the fit does not use them).
fn landmarks_of(t: &mut Tracker, b: &State) -> Vec<[f64; 2]> {
    let v = t.project_vertices(b);
    let mut pts = vec![[0.0; 2]; N_PTS];
    let mut c = [0.0; 2];
    for &(i, k) in &CORRESPONDENCES {
        pts[i] = v[k];
        c[0] += v[k][0] / CORRESPONDENCES.len() as f64;
        c[1] += v[k][1] / CORRESPONDENCES.len() as f64;
    }
    for (i, p) in pts.iter_mut().enumerate() {
        if !CORRESPONDENCES.iter().any(|&(j, _)| j == i) {
            *p = c;
        }
    }
    pts
}

fn digest(f: &FrameView<'_>) -> u64 {
    f.data().iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
    })
}

/// A landmarker that knows the truth of every frame of a rendered sequence (by content),
/// and counts its calls.
struct Oracle {
    truth: HashMap<u64, Vec<[f64; 2]>>,
    calls: Mutex<Vec<u64>>,
}

impl Oracle {
    fn new(seq: &RenderedSequence, t: &mut Tracker) -> Self {
        let truth = seq
            .frames
            .iter()
            .zip(&seq.states)
            .map(|(f, b)| (digest(&f.view().unwrap()), landmarks_of(t, b)))
            .collect();
        Self {
            truth,
            calls: Mutex::new(Vec::new()),
        }
    }
}

impl Landmarker for Oracle {
    fn locate(
        &self,
        frame: &FrameView<'_>,
        _expected: &[[f64; 2]],
    ) -> Result<Option<Vec<[f64; 2]>>, CorrectError> {
        let d = digest(frame);
        self.calls.lock().unwrap().push(d);
        Ok(self.truth.get(&d).cloned())
    }
}

fn setup(frames: usize) -> (FaceModel, RenderedSequence, Tracker) {
    let model = FaceModel::load_default(None).unwrap();
    let seq = rendered_sequence(&model, "talk", Some(frames)).unwrap();
    let tracker = Tracker::train(
        &model,
        &seq.frames[0].view().unwrap(),
        &seq.states[0],
        &seq.texture.shape_units,
        seq.camera,
        TrackerConfig::default(),
    )
    .unwrap();
    (model, seq, tracker)
}

fn offset(b: &State) -> State {
    let mut o = *b;
    o[1] += 4f64.to_radians();
    o[3] += 0.05;
    o[5] *= 1.08;
    o[7] += 0.2; // jaw drop
    o[13] += 0.3; // eyeball yaw: not shown by landmarks
    o
}

#[test]
fn landmarks_of_a_known_state_are_fitted_back() {
    let (_, seq, mut t) = setup(2);
    let truth = seq.states[1];
    let oracle = Oracle::new(&seq, &mut t);
    let start = offset(&truth);
    let subject = correct::Subject::of(&t);
    let frame = seq.frames[1].view().unwrap();
    let obs = correct::observe(&oracle, &subject, &frame, 1, &start, true).unwrap();
    let Outcome::Fitted {
        fitted,
        disagreement,
        fit_nme,
        shape_units,
    } = obs.outcome
    else {
        panic!("{:?}", obs.outcome)
    };
    for i in 0..3 {
        assert!(
            (fitted[i] - truth[i]).abs().to_degrees() < 0.05,
            "rotation {i}: {} vs {}",
            fitted[i].to_degrees(),
            truth[i].to_degrees()
        );
    }
    for i in 3..6 {
        assert!(
            (fitted[i] - truth[i]).abs() < 2e-3 * truth[5],
            "translation {i}"
        );
    }
    assert!(
        (fitted[7] - truth[7]).abs() < 0.02,
        "jaw drop {} vs {}",
        fitted[7],
        truth[7]
    );
    assert_eq!(
        fitted[13], start[13],
        "the eyeball yaw is not fitted: it keeps the start's"
    );
    assert!(fit_nme < 1e-3, "exact points fit exactly: {fit_nme}");
    // The shape units are fitted too: near the person's (the fit's prior pulls them
    // toward the neutral shape): at the true state, their 46 scored vertices are less
    // than half as far from the person's as the neutral shape's are. Not fitted when the
    // check does not learn the shape.
    assert_eq!(shape_units.len(), seq.texture.shape_units.len());
    let m = t.model().clone();
    let error = |units: &[f64]| {
        let (mut got, mut want) = (vec![[0.0; 2]; N_VERTICES], vec![[0.0; 2]; N_VERTICES]);
        m.project(&m.shape(units), &truth, &seq.camera, &mut got);
        m.project(
            &m.shape(&seq.texture.shape_units),
            &truth,
            &seq.camera,
            &mut want,
        );
        CORRESPONDENCES
            .iter()
            .map(|&(_, v)| (got[v][0] - want[v][0]).hypot(got[v][1] - want[v][1]))
            .sum::<f64>()
            / CORRESPONDENCES.len() as f64
    };
    let (neutral, fitted_shape) = (error(&vec![0.0; shape_units.len()]), error(&shape_units));
    assert!(
        fitted_shape < 0.5 * neutral,
        "{fitted_shape} px vs {neutral} px"
    );
    let without = correct::observe(&oracle, &subject, &frame, 1, &start, false).unwrap();
    assert!(
        matches!(without.outcome, Outcome::Fitted { shape_units, .. } if shape_units.is_empty())
    );
    // The disagreement, computed independently: the 46 vertices at the start vs the truth.
    let (a, b) = (t.project_vertices(&start), t.project_vertices(&truth));
    let lm = landmarks_of(&mut t, &truth);
    let eye = (lm[36][0] - lm[45][0]).hypot(lm[36][1] - lm[45][1]);
    let want = CORRESPONDENCES
        .iter()
        .map(|&(_, v)| (a[v][0] - b[v][0]).hypot(a[v][1] - b[v][1]))
        .sum::<f64>()
        / 46.0
        / eye;
    assert!(
        (disagreement - want).abs() < 0.02 * want,
        "{disagreement} vs {want}"
    );
}

#[test]
fn applying_a_check_moves_the_state_by_the_gain() {
    let (_, seq, mut t) = setup(2);
    let mut tracked = seq.states[1];
    tracked[13] = 0.1;
    let mut fitted = offset(&tracked);
    fitted[13] = tracked[13];
    let obs = |disagreement| Observation {
        frame: 1,
        tracked,
        outcome: Outcome::Fitted {
            fitted,
            disagreement,
            fit_nme: 0.03,
            shape_units: Vec::new(),
        },
    };
    // The state has moved on since the frame checked.
    let mut now = tracked;
    now[2] += 0.01;
    now[13] = -0.2;
    t.set_state(now);
    let c = CorrectionConfig::default();
    assert_eq!(
        correct::apply(&c, &mut t, &obs(0.05)).unwrap(),
        Action::Blend
    );
    let got = *t.state();
    for i in 0..N_STATE {
        let w = c.gain * (1.0 - c.dead_band / 0.05);
        let want = if i < 13 {
            now[i] + w * (fitted[i] - tracked[i])
        } else {
            now[i]
        };
        assert!(
            (got[i] - want).abs() < 1e-12,
            "entry {i}: {} vs {want}",
            got[i]
        );
    }
    // A reset applies all of it and puts every reference back at its anchor.
    for k in 0..t.sfis().len() {
        let mut r = t.sfis()[k].x_ref.clone();
        r.iter_mut().for_each(|v| *v += 0.5);
        t.set_reference(k, &r).unwrap();
    }
    t.set_state(now);
    assert_eq!(
        correct::apply(&c, &mut t, &obs(0.1)).unwrap(),
        Action::Reset
    );
    for i in 0..13 {
        assert!((t.state()[i] - (now[i] + fitted[i] - tracked[i])).abs() < 1e-12);
    }
    for (k, s) in t.sfis().iter().enumerate() {
        assert_eq!(s.x_ref, t.anchors()[k], "SFI {k}'s reference is its anchor");
    }
    // Lost and gated leave the tracker as it is.
    t.set_state(now);
    assert_eq!(correct::apply(&c, &mut t, &obs(0.3)).unwrap(), Action::Lost);
    assert_eq!(*t.state(), now);
}

/// A session over `seq` with `config`: the reported states, the tracker's own states, the
/// observations made outside (with `external`) and the session.
struct Run {
    states: Vec<State>,
    statuses: Vec<Status>,
    tracker_states: Vec<State>,
    /// The vertices reported.
    pts: Vec<Vec<[f64; 2]>>,
    observations: Vec<Observation>,
    session: Session,
}

fn run(
    seq: &RenderedSequence,
    model: &FaceModel,
    tracker: &Tracker,
    landmarker: Option<Arc<dyn Landmarker>>,
    external: Option<&dyn Landmarker>,
    config: &CorrectionConfig,
) -> Run {
    let opts = SessionOptions {
        correction: Some(config.clone()),
        ..SessionOptions::default()
    };
    run_with(seq, model, tracker, (landmarker, external), opts)
}

/// [`run`] with the session's options `opts` (their correction's config).
fn run_with(
    seq: &RenderedSequence,
    model: &FaceModel,
    tracker: &Tracker,
    (landmarker, external): (Option<Arc<dyn Landmarker>>, Option<&dyn Landmarker>),
    opts: SessionOptions,
) -> Run {
    assert!(opts.correction.is_some(), "a correction");
    let mut s = Session::new(model, seq.camera, TrackerConfig::default(), opts);
    if let Some(l) = landmarker {
        s = s.with_landmarker(l);
    }
    let first = s
        .start(&seq.frames[0].view().unwrap(), Some(tracker.clone()))
        .unwrap();
    let mut r = Run {
        states: vec![first.state],
        statuses: vec![first.status],
        tracker_states: vec![first.tracker_state],
        pts: vec![first.pts],
        observations: Vec::new(),
        session: s,
    };
    let s = &mut r.session;
    for (n, f) in seq.frames.iter().enumerate().skip(1) {
        let v = f.view().unwrap();
        let out = s.step(&v, None).unwrap();
        r.states.push(out.state);
        r.statuses.push(out.status);
        r.tracker_states.push(out.tracker_state);
        r.pts.push(out.pts.clone());
        if let Some(l) = external {
            // The pipeline's way: the session asks, a landmarks stage answers (a check is
            // of the tracker's own state).
            let asked = s.requested_checks().to_vec();
            for frame in asked {
                assert_eq!(frame, n as u64, "a check is asked for on its own frame");
                let subject = s.check_subject(frame).expect("the person checked").clone();
                let learn = s.learns_shape();
                let obs =
                    correct::observe(l, &subject, &v, frame, &out.tracker_state, learn).unwrap();
                r.observations.push(obs.clone());
                s.submit_check(obs).unwrap();
            }
        }
    }
    r
}

/// Checks every 5 frames, applied 3 frames later, without a dead band: every check of a
/// close track blends (the other settings the defaults).
fn blending() -> CorrectionConfig {
    CorrectionConfig {
        every: 5,
        delay: 3,
        dead_band: 0.0,
        ..CorrectionConfig::default()
    }
}

#[test]
fn a_session_applies_each_check_delay_frames_later_and_outside_checks_agree() {
    let (model, seq, mut t) = setup(40);
    let oracle = Arc::new(Oracle::new(&seq, &mut t));
    let config = blending();
    let Run {
        states: local,
        session: s,
        ..
    } = run(&seq, &model, &t, Some(oracle.clone()), None, &config);
    // Checked: frames 5, 10, …, 35; applied at 8, …, 38 (all inside the 40 frames).
    let calls = oracle.calls.lock().unwrap().clone();
    let want: Vec<u64> = (5..40)
        .step_by(5)
        .map(|n| digest(&seq.frames[n].view().unwrap()))
        .collect();
    assert_eq!(calls, want, "the landmarker ran on frames 5, 10, …, 35");
    let counts = s.correction_counts();
    assert_eq!(counts.checked, 7);
    assert_eq!(counts.blend, 7, "{counts:?}");
    // A check changes nothing before its frame: frames up to 7 are those of the paper's
    // tracker, frame 8 is not.
    let (paper, _) = {
        let opts = SessionOptions::default();
        let mut s = Session::new(&model, seq.camera, TrackerConfig::default(), opts);
        let mut st = vec![
            s.start(&seq.frames[0].view().unwrap(), Some(t.clone()))
                .unwrap()
                .state,
        ];
        for f in &seq.frames[1..] {
            st.push(s.step(&f.view().unwrap(), None).unwrap().state);
        }
        (st, s)
    };
    assert_eq!(local[..8], paper[..8]);
    assert_ne!(local[8], paper[8]);
    // The same checks made outside the session give the same states, bit for bit.
    let outside = Oracle::new(&seq, &mut t);
    let external = run(&seq, &model, &t, None, Some(&outside), &config);
    assert_eq!(external.states, local);
    assert_eq!(external.session.correction_counts(), counts);
    // The output offset: from frame n + delay on (until the next check's), the reported
    // state is the tracker's plus the bias the blend of frame n measured (offset gain 1),
    // on the pose and the shown animation parameters; the eyeball yaws are the tracker's.
    assert_eq!(external.states[..8], external.tracker_states[..8]);
    for obs in &external.observations {
        let Outcome::Fitted { fitted, .. } = &obs.outcome else {
            panic!("the oracle always finds the face");
        };
        let from = (obs.frame + 3) as usize;
        for m in from..(from + 5).min(40) {
            let (r, b) = (&external.states[m], &external.tracker_states[m]);
            for i in 0..N_STATE {
                let want = if i < N_STATE - 2 {
                    fitted[i] - obs.tracked[i]
                } else {
                    0.0
                };
                assert!(
                    (r[i] - b[i] - want).abs() < 1e-12,
                    "frame {m}, entry {i}: offset {} where the check of frame {} measured {want}",
                    r[i] - b[i],
                    obs.frame
                );
            }
        }
    }
    assert_ne!(external.states[8], external.tracker_states[8]);
}

/// `Session::report_again` (what `track --report-lag N` writes): an earlier frame's
/// answer reported again after frame `m + 2` is tracked carries exactly the offset and the
/// shape that frame `m + 3` is reported with (the checks applied when it starts), on its
/// own tracker state; the tracking is not changed, and an answer of another track is
/// returned as it was.
#[test]
fn a_frame_reported_again_later_takes_the_checks_applied_by_then() {
    let (model, seq, mut t) = setup(40);
    let oracle = Arc::new(Oracle::new(&seq, &mut t));
    let config = blending();
    let opts = SessionOptions {
        correction: Some(config.clone()),
        ..SessionOptions::default()
    };
    let mut s = Session::new(&model, seq.camera, TrackerConfig::default(), opts);
    s = s.with_landmarker(oracle);
    let mut outcomes = vec![s
        .start(&seq.frames[0].view().unwrap(), Some(t.clone()))
        .unwrap()];
    let mut again = Vec::new();
    for f in &seq.frames[1..] {
        outcomes.push(s.step(&f.view().unwrap(), None).unwrap());
        if outcomes.len() >= 3 {
            let m = outcomes.len() - 3;
            again.push(s.report_again(outcomes[m].clone(), s.epoch()));
        }
    }
    // The tracking is that of a run without anyone asking again.
    let second = Arc::new(Oracle::new(&seq, &mut t));
    let plain = run(&seq, &model, &t, Some(second), None, &config);
    let tracked: Vec<State> = outcomes.iter().map(|o| o.tracker_state).collect();
    assert_eq!(tracked, plain.tracker_states);
    for (m, a) in again.iter().enumerate().take(outcomes.len() - 3) {
        let (o, later) = (&outcomes[m], &outcomes[m + 3]);
        assert_eq!(a.status, o.status);
        assert_eq!(a.tracker_state, o.tracker_state);
        assert_eq!(a.residuals, o.residuals);
        assert_eq!(a.shape_units, later.shape_units, "frame {m}");
        for i in 0..N_STATE {
            let (got, want) = (
                a.state[i] - a.tracker_state[i],
                later.state[i] - later.tracker_state[i],
            );
            assert!(
                (got - want).abs() < 1e-12,
                "frame {m}, entry {i}: offset {got}, frame {} reported with {want}",
                m + 3
            );
        }
    }
    // Frames 0–4 precede the first check (frame 5, applied at 8): as reported; frames
    // 5–7 get its offset three frames earlier than they did.
    assert_eq!(again[..5], outcomes[..5]);
    for m in 5..8 {
        assert_ne!(again[m].state, outcomes[m].state, "frame {m}");
        assert_ne!(again[m].pts, outcomes[m].pts, "frame {m}");
    }
    // An answer of another track (epoch) is returned as it was.
    assert_eq!(
        s.report_again(outcomes[20].clone(), s.epoch() + 1),
        outcomes[20]
    );
}

#[test]
fn the_checks_learn_the_person_s_shape_and_the_vertices_use_it() {
    let (model, seq, mut t) = setup(40);
    let person = seq.texture.shape_units.clone();
    assert!(
        person.iter().map(|v| v * v).sum::<f64>().sqrt() > 0.3,
        "{person:?}"
    );
    // Landmarks of the person's shape; a tracker that starts from the neutral shape.
    let outside = Oracle::new(&seq, &mut t);
    let frame0 = seq.frames[0].view().unwrap();
    let neutral_units = vec![0.0; person.len()];
    let neutral = Tracker::train(
        &model,
        &frame0,
        &seq.states[0],
        &neutral_units,
        seq.camera,
        TrackerConfig::default(),
    )
    .unwrap();
    let config = CorrectionConfig {
        learn_shape: true,
        ..blending()
    };
    let learned = run(&seq, &model, &neutral, None, Some(&outside), &config);
    let held_config = CorrectionConfig {
        learn_shape: false,
        ..config.clone()
    };
    let held = run(&seq, &model, &neutral, None, Some(&outside), &held_config);
    let counts = learned.session.correction_counts();
    assert_eq!((counts.checked, counts.blend), (7, 7), "{counts:?}");
    let project = |units: &[f64], b: &State| {
        let mut p = vec![[0.0; 2]; N_VERTICES];
        model.project(&model.shape(units), b, &seq.camera, &mut p);
        p
    };
    let worst = |a: &[[f64; 2]], b: &[[f64; 2]]| {
        a.iter()
            .zip(b)
            .map(|(p, q)| (p[0] - q[0]).hypot(p[1] - q[1]))
            .fold(0.0f64, f64::max)
    };
    // Until the first check applies (frame 8), the vertices are the tracker's shape's.
    for m in 0..8 {
        assert!(
            worst(
                &learned.pts[m],
                &project(&neutral_units, &learned.states[m])
            ) < 1e-9
        );
    }
    // From frame n + 3 of the k-th check on, the vertices are the reported state's with
    // the mean of the acquisition's shape units and the k checks' (computed here as a
    // sum: the session's running mean agrees to rounding).
    let mut sum = neutral_units.clone();
    for (k, obs) in learned.observations.iter().enumerate() {
        let Outcome::Fitted { shape_units, .. } = &obs.outcome else {
            panic!("the oracle always finds the face");
        };
        assert_eq!(shape_units.len(), person.len());
        for (a, v) in sum.iter_mut().zip(shape_units) {
            *a += v;
        }
        let mean: Vec<f64> = sum.iter().map(|v| v / (k + 2) as f64).collect();
        let from = (obs.frame + 3) as usize;
        for m in from..(from + 5).min(40) {
            let d = worst(&learned.pts[m], &project(&mean, &learned.states[m]));
            assert!(d < 1e-9, "frame {m}: {d} px from the mean shape's vertices");
        }
    }
    // Holding the shape, the vertices stay the tracker's shape's; and so they do when
    // the start shape was given (an init file's): the same checks, nothing learned.
    let given = SessionOptions {
        correction: Some(config.clone()),
        given_start_shape: true,
        ..SessionOptions::default()
    };
    let given = run_with(&seq, &model, &neutral, (None, Some(&outside)), given);
    for r in [&held, &given] {
        for m in 0..40 {
            assert!(worst(&r.pts[m], &project(&neutral_units, &r.states[m])) < 1e-9);
        }
    }
    assert_eq!(given.states, held.states);
    // A check made outside fits the shape units only for a track that learns them.
    assert!(learned.session.learns_shape());
    for (r, units) in [(&learned, person.len()), (&held, 0), (&given, 0)] {
        assert!(!r.observations.is_empty());
        for obs in &r.observations {
            let Outcome::Fitted { shape_units, .. } = &obs.outcome else {
                panic!("the oracle always finds the face");
            };
            assert_eq!(shape_units.len(), units, "frame {}", obs.frame);
        }
    }
    // And the learned shape is the person's: its vertices, at the true states, are much
    // nearer the person's than the neutral shape's are.
    let mean_error = |units: &[f64]| {
        let truth = project(&person, &seq.states[39]);
        let got = project(units, &seq.states[39]);
        CORRESPONDENCES
            .iter()
            .map(|&(_, v)| (got[v][0] - truth[v][0]).hypot(got[v][1] - truth[v][1]))
            .sum::<f64>()
            / CORRESPONDENCES.len() as f64
    };
    let last: Vec<f64> = sum.iter().map(|v| v / 8.0).collect();
    let (before, after) = (mean_error(&neutral_units), mean_error(&last));
    println!("mean vertex error of the shape: neutral {before:.3} px, learned {after:.3} px");
    assert!(
        after < 0.5 * before,
        "neutral {before} px, learned {after} px"
    );
}

#[test]
fn a_check_that_was_not_asked_for_is_refused() {
    let (model, seq, t) = setup(3);
    let opts = SessionOptions {
        correction: Some(CorrectionConfig::default()),
        ..SessionOptions::default()
    };
    let mut s = Session::new(&model, seq.camera, TrackerConfig::default(), opts);
    s.start(&seq.frames[0].view().unwrap(), Some(t)).unwrap();
    let e = s
        .submit_check(Observation {
            frame: 7,
            tracked: seq.states[0],
            outcome: Outcome::NoFace,
        })
        .unwrap_err()
        .to_string();
    assert!(e.contains("frame 7, which was not requested"), "{e}");
}

#[test]
fn a_frame_the_landmarks_reset_or_reacquire_is_corrected() {
    let (model, seq, mut t) = setup(30);
    let oracle = Arc::new(Oracle::new(&seq, &mut t));
    // Every check disagrees beyond a reset threshold this low: checks of frames 5, 10, …
    // reset frames 8, 13, …, 28.
    let reset = CorrectionConfig {
        every: 5,
        delay: 3,
        dead_band: 0.0,
        reset_above: 1e-9,
        lost_above: 10.0,
        ..CorrectionConfig::default()
    };
    let r = run(&seq, &model, &t, Some(oracle.clone()), None, &reset);
    let counts = r.session.correction_counts();
    assert_eq!((counts.checked, counts.reset), (5, 5), "{counts:?}");
    let want: Vec<Status> = (0..30)
        .map(|n| match n {
            0 => Status::Init,
            n if n >= 8 && (n - 8) % 5 == 0 => Status::Corrected,
            _ => Status::Tracked,
        })
        .collect();
    assert_eq!(r.statuses, want);
    let corrected: Vec<String> = r
        .session
        .events()
        .iter()
        .map(|e| format!("{e:?}"))
        .filter(|e| e.starts_with("Corrected"))
        .collect();
    assert_eq!(corrected.len(), 5, "{corrected:?}");
    assert!(
        corrected[0].contains("frame: 8") && corrected[0].contains("checked: 5"),
        "{corrected:?}"
    );
    // The same checks from outside (the pipeline's way) label the same frames.
    let outside = Oracle::new(&seq, &mut t);
    let external = run(&seq, &model, &t, None, Some(&outside), &reset);
    assert_eq!(external.statuses, want);

    // Beyond `lost_above` the track is judged lost when frame 8 begins, and the face
    // found again on it: `corrected` too, not `reacquired`. Each new track's checks
    // count from its acquisition: 8 + 5 = 13 → 16, then 21 → 24 (29 → 32 is past the end).
    let lost = CorrectionConfig {
        reset_above: 1e-9,
        lost_above: 2e-9,
        ..reset
    };
    let r = run(&seq, &model, &t, Some(oracle), None, &lost);
    let counts = r.session.correction_counts();
    assert_eq!((counts.checked, counts.lost), (3, 3), "{counts:?}");
    let want: Vec<Status> = (0..30)
        .map(|n| match n {
            0 => Status::Init,
            8 | 16 | 24 => Status::Corrected,
            _ => Status::Tracked,
        })
        .collect();
    assert_eq!(r.statuses, want);
}
