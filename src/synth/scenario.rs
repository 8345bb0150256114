//! Scripted trajectories `b(t)` relative to the start state `b0`.
//!
//! A [`Scenario`] gives, for each frame `t`, an offset from `b0` ([`Scenario::delta`]):
//! angles (radians) and tx, ty (model units) are added, tz is scaled by `1 + delta[5]`
//! (so depth changes are relative), the 9 animation parameters are added (b0 has neutral
//! animation, so they are absolute). Every offset is 0 at frame 0: frame 0 is `b0` exactly.
//! Angles add to b0's Euler angles, which for the frontal b0 of [`super::generate`] is the
//! same as composing rotations.
//!
//! Head motion is made of slow sines (starting at 0), animation of keyframes joined by
//! smootherstep (C², at rest at each key). At 25 frames/s the fastest rotation is
//! ~1.3°/frame (≈ 32°/s) and the fastest translation well under 1 px/frame at the default
//! face size; the blinks take 4 frames to close and 5 to open.

use std::f64::consts::PI;

use crate::model::{State, N_POSE, N_STATE};

use super::SynthError;

/// The scenario names, in the order [`names`] lists them.
const NAMES: [&str; 6] = ["yaw-sweep", "nod-roll", "talk", "long", "zoom", "occlusion"];

/// Frames of the `occlusion` scenario during which the hand overlaps the face: it enters
/// over [`OCCLUSION_RAMP`] frames from frame 120, covers ~30% of the face, and is out of
/// it again from frame 180.
pub const OCCLUSION_WINDOW: (usize, usize) = (120, 180);
/// Frames the hand takes to slide in (and out) at each end of [`OCCLUSION_WINDOW`].
pub const OCCLUSION_RAMP: usize = 12;

/// Length of the scripted animation loop of `talk` (also tiled in `long`).
const TALK_LEN: usize = 300;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    YawSweep,
    NodRoll,
    Talk,
    Long,
    Zoom,
    Occlusion,
}

/// A scripted sequence.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    /// Its name (`yaw-sweep`, ...).
    pub name: &'static str,
    /// What it does, one line.
    pub description: &'static str,
    /// Number of frames.
    pub frames: usize,
    kind: Kind,
}

/// The names of all scenarios.
pub fn names() -> &'static [&'static str] {
    &NAMES
}

/// The scenario called `name`; an unknown name is an error listing the valid ones.
pub fn scenario(name: &str) -> Result<Scenario, SynthError> {
    let (kind, frames, description) = match name {
        "yaw-sweep" => (
            Kind::YawSweep,
            300,
            "yaw ±30° (two sweeps), small pitch and roll, neutral face",
        ),
        "nod-roll" => (
            Kind::NodRoll,
            300,
            "pitch ±20° and roll ±20° at different rates, small yaw, neutral face",
        ),
        "talk" => (
            Kind::Talk,
            TALK_LEN,
            "all 9 animation parameters (speech-like mouth, brows, blinks, gaze) with moderate head motion",
        ),
        "long" => (
            Kind::Long,
            1000,
            "1000 frames mixing yaw ±28°, pitch ±12°, roll ±12°, translations, depth ±20% and the talk animation",
        ),
        "zoom" => (
            Kind::Zoom,
            300,
            "depth tz ±30% (away to 1.3x, towards to 0.7x, smoothly), mild rotations, the talk animation",
        ),
        "occlusion" => (
            Kind::Occlusion,
            300,
            "a hand-like blob slides over ~30% of the face for frames 120..180 (in the video only, not in gt.csv), mild motion, the talk animation",
        ),
        _ => {
            return Err(SynthError::UnknownScenario {
                name: name.to_string(),
                valid: NAMES.join(", "),
            })
        }
    };
    Ok(Scenario {
        name: NAMES.iter().find(|n| **n == name).copied().unwrap_or("?"),
        description,
        frames,
        kind,
    })
}

/// `a · sin(2π t / period)`.
fn wave(t: f64, a: f64, period: f64) -> f64 {
    a * (2.0 * PI * t / period).sin()
}

fn smootherstep(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    x * x * x * (x * (6.0 * x - 15.0) + 10.0)
}

/// Keyframed curve: `keys` are (frame, value), frames increasing; constant outside.
fn keyed(keys: &[(f64, f64)], t: f64) -> f64 {
    let (Some(first), Some(last)) = (keys.first(), keys.last()) else {
        return 0.0;
    };
    if t <= first.0 {
        return first.1;
    }
    if t >= last.0 {
        return last.1;
    }
    for w in keys.windows(2) {
        let ((t0, v0), (t1, v1)) = (w[0], w[1]);
        if t <= t1 {
            return v0 + (v1 - v0) * smootherstep((t - t0) / (t1 - t0));
        }
    }
    last.1
}

// The talk script: keyframes per animation parameter over TALK_LEN frames, 0 at both ends.
const UPPER_LIP: &[(f64, f64)] = &[
    (0.0, 0.0),
    (30.0, 0.3),
    (60.0, 0.6),
    (90.0, 0.1),
    (140.0, 0.45),
    (190.0, 0.0),
    (240.0, 0.5),
    (299.0, 0.0),
];
const JAW: &[(f64, f64)] = &[
    (0.0, 0.0),
    (20.0, 0.4),
    (35.0, 0.1),
    (55.0, 0.7),
    (75.0, 0.2),
    (95.0, 0.5),
    (120.0, 0.0),
    (150.0, 0.6),
    (170.0, 0.15),
    (200.0, 0.55),
    (230.0, 0.05),
    (260.0, 0.7),
    (299.0, 0.0),
];
const STRETCH: &[(f64, f64)] = &[
    (0.0, 0.0),
    (40.0, 0.5),
    (80.0, -0.3),
    (130.0, 0.2),
    (170.0, -0.1),
    (210.0, 0.5),
    (250.0, -0.3),
    (299.0, 0.0),
];
const CORNER: &[(f64, f64)] = &[
    (0.0, 0.0),
    (50.0, 0.6),
    (100.0, 0.0),
    (150.0, 0.3),
    (200.0, 0.6),
    (260.0, 0.1),
    (299.0, 0.0),
];
const BROW_LOWER: &[(f64, f64)] = &[
    (0.0, 0.0),
    (45.0, 0.6),
    (95.0, -0.3),
    (145.0, 0.2),
    (195.0, -0.3),
    (245.0, 0.6),
    (299.0, 0.0),
];
const BROW_RAISE: &[(f64, f64)] = &[
    (0.0, 0.0),
    (35.0, 0.7),
    (85.0, 0.1),
    (135.0, 0.5),
    (185.0, 0.0),
    (235.0, 0.7),
    (299.0, 0.0),
];
const EYES: &[(f64, f64)] = &[
    (0.0, 0.0),
    (38.0, 0.0),
    (42.0, 0.8),
    (43.0, 0.8),
    (48.0, 0.0),
    (118.0, 0.0),
    (122.0, 0.8),
    (123.0, 0.8),
    (128.0, 0.0),
    (160.0, 0.0),
    (175.0, 0.4),
    (195.0, 0.4),
    (205.0, 0.0),
    (208.0, 0.0),
    (212.0, 0.8),
    (213.0, 0.8),
    (218.0, 0.0),
    (299.0, 0.0),
];
const GAZE: &[(f64, f64)] = &[
    (0.0, 0.0),
    (25.0, 0.6),
    (50.0, 0.6),
    (70.0, -0.6),
    (100.0, -0.6),
    (130.0, 0.0),
    (180.0, 0.4),
    (220.0, -0.3),
    (260.0, 0.6),
    (299.0, 0.0),
];

/// The talk animation at frame `t` (tiled every TALK_LEN frames).
fn talk_animation(t: usize) -> [f64; 9] {
    let t = (t % TALK_LEN) as f64;
    let gaze = keyed(GAZE, t);
    [
        keyed(UPPER_LIP, t),
        keyed(JAW, t),
        keyed(STRETCH, t),
        keyed(CORNER, t),
        keyed(BROW_LOWER, t),
        keyed(BROW_RAISE, t),
        keyed(EYES, t),
        gaze, // both eyes turn together (conjugate gaze)
        gaze,
    ]
}

impl Scenario {
    /// The offset of frame `t` from b0 (see the module doc for how each entry applies);
    /// all zeros at `t = 0`. Frames past the end continue the script.
    pub fn delta(&self, t: usize) -> State {
        let tf = t as f64;
        let deg = |d: f64| d.to_radians();
        let mut d = [0.0; N_STATE];
        match self.kind {
            Kind::YawSweep => {
                d[0] = deg(wave(tf, 4.0, 110.0));
                d[1] = deg(wave(tf, 30.0, 150.0));
                d[2] = deg(wave(tf, 3.0, 170.0));
            }
            Kind::NodRoll => {
                d[0] = deg(wave(tf, 20.0, 110.0));
                d[1] = deg(wave(tf, 3.0, 200.0));
                d[2] = deg(wave(tf, 20.0, 150.0));
            }
            Kind::Talk => {
                d[0] = deg(wave(tf, 5.0, 90.0));
                d[1] = deg(wave(tf, 10.0, 140.0));
                d[2] = deg(wave(tf, 5.0, 170.0));
                d[3] = wave(tf, 0.05, 210.0);
                d[4] = wave(tf, 0.03, 160.0);
                d[5] = wave(tf, 0.03, 250.0);
                d[N_POSE..].copy_from_slice(&talk_animation(t));
            }
            Kind::Long => {
                d[0] = deg(wave(tf, 12.0, 190.0));
                d[1] = deg(wave(tf, 28.0, 260.0));
                d[2] = deg(wave(tf, 12.0, 310.0));
                d[3] = wave(tf, 0.15, 370.0);
                d[4] = wave(tf, 0.10, 290.0);
                d[5] = wave(tf, 0.20, 500.0);
                d[N_POSE..].copy_from_slice(&talk_animation(t));
            }
            Kind::Zoom | Kind::Occlusion => {
                d[0] = deg(wave(tf, 4.0, 130.0));
                d[1] = deg(wave(tf, 8.0, 170.0));
                d[2] = deg(wave(tf, 3.0, 190.0));
                d[5] = if self.kind == Kind::Zoom {
                    // One period over the 300 frames: away (+30%) by frame 75, towards
                    // (−30%) by frame 225, back at the start distance at the end.
                    wave(tf, 0.30, 300.0)
                } else {
                    wave(tf, 0.03, 250.0)
                };
                d[N_POSE..].copy_from_slice(&talk_animation(t));
            }
        }
        d
    }

    /// The frames `[first, end)` during which something not in the ground truth covers
    /// part of the face (`occlusion`: [`OCCLUSION_WINDOW`]); `None` for the others.
    pub fn occlusion_window(&self) -> Option<(usize, usize)> {
        (self.kind == Kind::Occlusion).then_some(OCCLUSION_WINDOW)
    }

    /// Where the occluder of frame `t` is: 0 in place over the face, 1 (or more) fully
    /// beside it, `None` on frames outside [`Scenario::occlusion_window`]. It slides in
    /// over the first [`OCCLUSION_RAMP`] frames of the window and out over the last ones
    /// (smootherstep).
    pub fn occluder_offset(&self, t: usize) -> Option<f64> {
        let (a, b) = self.occlusion_window()?;
        if t < a || t >= b {
            return None;
        }
        let ramp = OCCLUSION_RAMP as f64;
        let into = (t - a) as f64 / ramp;
        let out = (b - 1 - t) as f64 / ramp;
        Some(1.0 - smootherstep(into.min(out)))
    }

    /// The state of frame `t`: b0 with [`Scenario::delta`] applied.
    pub fn state(&self, b0: &State, t: usize) -> State {
        let d = self.delta(t);
        let mut b = *b0;
        for k in 0..N_STATE {
            if k == 5 {
                b[5] = b0[5] * (1.0 + d[5]);
            } else {
                b[k] += d[k];
            }
        }
        b
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::N_ANIM;

    #[test]
    fn names_and_unknown() {
        for n in names() {
            assert_eq!(scenario(n).unwrap().name, *n);
        }
        let e = scenario("dance").unwrap_err().to_string();
        assert!(
            e.contains("`dance`") && e.contains("yaw-sweep, nod-roll, talk, long, zoom, occlusion"),
            "{e}"
        );
    }

    #[test]
    fn lengths_and_frame_zero() {
        let want = [
            ("yaw-sweep", 300),
            ("nod-roll", 300),
            ("talk", 300),
            ("long", 1000),
            ("zoom", 300),
            ("occlusion", 300),
        ];
        let mut b0 = [0.0; N_STATE];
        b0[4] = -0.1;
        b0[5] = 4.5;
        for (n, len) in want {
            let s = scenario(n).unwrap();
            assert_eq!(s.frames, len, "{n}");
            assert_eq!(s.delta(0), [0.0; N_STATE], "{n}");
            assert_eq!(s.state(&b0, 0), b0, "{n}");
        }
    }

    fn range(s: &Scenario, k: usize) -> (f64, f64) {
        (0..s.frames)
            .map(|t| s.delta(t)[k])
            .fold((f64::MAX, f64::MIN), |(l, h), v| (l.min(v), h.max(v)))
    }

    #[test]
    fn ranges_are_reached() {
        let s = scenario("yaw-sweep").unwrap();
        let (lo, hi) = range(&s, 1);
        assert!((lo.to_degrees() + 30.0).abs() < 0.5 && (hi.to_degrees() - 30.0).abs() < 0.5);
        let s = scenario("nod-roll").unwrap();
        for k in [0, 2] {
            let (lo, hi) = range(&s, k);
            assert!((lo.to_degrees() + 20.0).abs() < 0.5 && (hi.to_degrees() - 20.0).abs() < 0.5);
        }
        let s = scenario("talk").unwrap();
        let want = [
            (0.0, 0.6),
            (0.0, 0.7),
            (-0.3, 0.5),
            (0.0, 0.6),
            (-0.3, 0.6),
            (0.0, 0.7),
            (0.0, 0.8),
            (-0.6, 0.6),
            (-0.6, 0.6),
        ];
        for (a, (wl, wh)) in want.iter().enumerate() {
            let (lo, hi) = range(&s, N_POSE + a);
            assert!(
                (lo - wl).abs() < 1e-9 && (hi - wh).abs() < 1e-9,
                "param {a}: {lo}..{hi}"
            );
        }
        let (lo, hi) = range(&s, 1);
        assert!(lo.to_degrees() < -9.5 && hi.to_degrees() > 9.5);
        // Blinks: eyes_closed crosses 0.5 at least 3 times from below.
        let eyes: Vec<f64> = (0..s.frames).map(|t| s.delta(t)[N_POSE + 6]).collect();
        let blinks = eyes
            .windows(2)
            .filter(|w| w[0] < 0.5 && w[1] >= 0.5)
            .count();
        assert!(blinks >= 3, "{blinks} blinks");
        let s = scenario("long").unwrap();
        let (lo, hi) = range(&s, 5);
        assert!(
            (lo + 0.2).abs() < 1e-3 && (hi - 0.2).abs() < 1e-3,
            "{lo}..{hi}"
        );
        for a in 0..N_ANIM {
            let (lo, hi) = range(&s, N_POSE + a);
            assert!(hi - lo > 0.5, "long moves param {a}");
        }
        let s = scenario("zoom").unwrap();
        let (lo, hi) = range(&s, 5);
        assert!(
            (lo + 0.3).abs() < 1e-3 && (hi - 0.3).abs() < 1e-3,
            "{lo}..{hi}"
        );
        assert!(
            s.delta(299)[5].abs() < 0.01,
            "zoom ends near the start distance"
        );
        assert_eq!(s.occlusion_window(), None);
    }

    #[test]
    fn the_occluder_slides_in_and_out_inside_its_window() {
        let s = scenario("occlusion").unwrap();
        assert_eq!(s.occlusion_window(), Some((120, 180)));
        assert_eq!(s.occluder_offset(119), None);
        assert_eq!(s.occluder_offset(180), None);
        assert_eq!(s.occluder_offset(120), Some(1.0));
        assert_eq!(s.occluder_offset(179), Some(1.0));
        for t in 132..=167 {
            assert_eq!(s.occluder_offset(t), Some(0.0), "frame {t}");
        }
        let o: Vec<f64> = (120..132).map(|t| s.occluder_offset(t).unwrap()).collect();
        assert!(o.windows(2).all(|w| w[1] < w[0]), "{o:?}");
        assert_eq!(scenario("talk").unwrap().occluder_offset(150), None);
    }

    #[test]
    fn per_frame_steps_are_bounded() {
        for n in names() {
            let s = scenario(n).unwrap();
            for t in 1..s.frames {
                let (a, b) = (s.delta(t - 1), s.delta(t));
                for k in 0..3 {
                    let step = (b[k] - a[k]).abs().to_degrees();
                    assert!(step <= 1.5, "{n} frame {t} angle {k}: {step}°");
                }
                for k in N_POSE..N_STATE {
                    assert!((b[k] - a[k]).abs() <= 0.4, "{n} frame {t} param {k}");
                }
            }
        }
    }
}
