//! Loss of track and shot cuts: when the tracker's answer for a frame cannot be trusted.
//!
//! The paper initialises by hand and names re-synchronisation after divergence as future
//! work; this module supplies the two signals a re-acquisition needs
//! (`app::session` acts on them):
//!
//! - [`judge`]: a tracked frame is **lost** when its state is non-finite, the pose SFI's
//!   RMS residual against its reference exceeds [`HealthConfig::max_pose_residual`] (with
//!   zero-mean/unit-variance patches the residual r and the correlation ρ of patch and
//!   reference are tied by r² = 2(1 − ρ): 1.0 is ρ = 0.5), more than
//!   [`HealthConfig::max_outside_fraction`] of the patch samples fall outside the frame,
//!   the projected face is smaller than [`HealthConfig::min_face_px`] or its centre leaves
//!   the frame, or the pose is implausible (pitch or yaw beyond
//!   [`HealthConfig::max_pitch_yaw_deg`]);
//! - [`CutDetector`]: a **shot cut** is a frame whose luminance changes abruptly from the
//!   previous one: both the mean absolute difference of the two frames (on a grid of every
//!   [`CutConfig::step`]-th pixel) exceeds [`CutConfig::mean_abs_diff`] and the Hellinger
//!   distance of their 32-bin luminance histograms exceeds [`CutConfig::hist_distance`].
//!
//! The defaults were measured on the sample clips (`tools/fetch-samples`). Within shots,
//! the mean absolute difference stayed at or below 5.4 grey levels and the histogram
//! distance at or below 0.09. At the cuts (Megamind.avi frames 1, 98, 154 and 200,
//! face_noface.mov 72–73, noface_face.mov 96 and 168), the mean absolute difference was
//! 34–144 and the distance 0.17–1.0. While tracking single_face.mp4, the pose residual
//! stayed at or below 0.72; at the cut of face_noface.mov it was 0.96, then 1.3.

use std::fmt;

use serde::{Deserialize, Serialize};

use super::TrackResult;
use crate::frame::{FrameView, PixelFormat};
use crate::model::State;

/// Thresholds of [`judge`] and the [`CutDetector`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HealthConfig {
    /// The pose SFI's (the first SFI's) RMS residual above which a frame is lost.
    /// Default 1.0.
    pub max_pose_residual: f64,
    /// The fraction of patch samples outside the frame above which a frame is lost.
    /// Default 0.3.
    pub max_outside_fraction: f64,
    /// Pitch or yaw, degrees, beyond which the pose is implausible. Default 70.
    pub max_pitch_yaw_deg: f64,
    /// The projected face's width (its vertices' bounding box), pixels, below which a
    /// frame is lost. Default 24.
    pub min_face_px: f64,
    /// The shot-cut detector.
    pub cut: CutConfig,
}

impl Default for HealthConfig {
    fn default() -> Self {
        Self {
            max_pose_residual: 1.0,
            max_outside_fraction: 0.3,
            max_pitch_yaw_deg: 70.0,
            min_face_px: 24.0,
            cut: CutConfig::default(),
        }
    }
}

/// Thresholds of the [`CutDetector`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CutConfig {
    /// Mean absolute luminance difference to the previous frame (grey levels, 0–255)
    /// that a cut exceeds. Default 15.
    pub mean_abs_diff: f64,
    /// Hellinger distance (0–1) of the 32-bin luminance histograms that a cut exceeds.
    /// Default 0.12.
    pub hist_distance: f64,
    /// Every `step`-th pixel of every `step`-th row is compared. Default 4.
    pub step: usize,
}

impl Default for CutConfig {
    fn default() -> Self {
        Self {
            mean_abs_diff: 15.0,
            hist_distance: 0.12,
            step: 4,
        }
    }
}

/// Why a frame was judged lost.
#[derive(Debug, Clone, PartialEq)]
pub enum LossReason {
    /// The state is not finite, or the face is behind the camera.
    NonFinite,
    /// The pose SFI's residual exceeded the limit.
    Residual {
        /// The residual.
        value: f64,
        /// The limit.
        limit: f64,
    },
    /// Too many patch samples fell outside the frame.
    Outside {
        /// The fraction outside.
        fraction: f64,
    },
    /// The projected face is too small or its centre is outside the frame.
    LeftImage {
        /// The face's width, pixels.
        width_px: f64,
        /// The face's centre, pixels.
        centre: [f64; 2],
    },
    /// Pitch or yaw beyond the limit.
    Pose {
        /// Pitch, degrees.
        pitch_deg: f64,
        /// Yaw, degrees.
        yaw_deg: f64,
    },
    /// A shot cut.
    Cut(CutScore),
    /// The landmarks of a checked frame disagree with its tracked state
    /// ([`crate::track::correct`]).
    Landmarks {
        /// The frame checked.
        frame: u64,
        /// The disagreement.
        disagreement: f64,
        /// The limit.
        limit: f64,
    },
}

impl fmt::Display for LossReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LossReason::NonFinite => f.write_str("non-finite state or face behind the camera"),
            LossReason::Residual { value, limit } => {
                write!(f, "pose residual {value:.3} above {limit}")
            }
            LossReason::Outside { fraction } => {
                write!(f, "{:.0} % of the patch outside the frame", fraction * 100.0)
            }
            LossReason::LeftImage { width_px, centre } => write!(
                f,
                "face {width_px:.0} px wide centred at ({:.0}, {:.0}): too small or outside the frame",
                centre[0], centre[1]
            ),
            LossReason::Pose { pitch_deg, yaw_deg } => {
                write!(f, "implausible pose: pitch {pitch_deg:.0}°, yaw {yaw_deg:.0}°")
            }
            LossReason::Cut(s) => write!(
                f,
                "shot cut (mean difference {:.1}, histogram distance {:.3})",
                s.mean_abs_diff, s.hist_distance
            ),
            LossReason::Landmarks {
                frame,
                disagreement,
                limit,
            } => write!(
                f,
                "the landmarks of frame {frame} disagree with the tracked state \
                 (disagreement {:.1} % of the eye distance, above {:.1} %)",
                disagreement * 100.0,
                limit * 100.0
            ),
        }
    }
}

/// The verdict on a tracked frame: `None` when it is trustworthy, else why it is lost.
///
/// `res` is the tracker's result, `pts` the projected vertices at `res.state`,
/// `samples` the number of patch samples of all SFIs together (`res.outside` counts those
/// of them outside the frame), `size` the frame's width and height.
pub fn judge(
    cfg: &HealthConfig,
    res: &TrackResult,
    pts: &[[f64; 2]],
    samples: usize,
    size: (usize, usize),
) -> Option<LossReason> {
    let b: &State = &res.state;
    if b.iter().any(|v| !v.is_finite())
        || b[5] <= 0.0
        || res.residuals.iter().any(|r| !r.is_finite())
    {
        return Some(LossReason::NonFinite);
    }
    if let Some(&r) = res.residuals.first() {
        if r > cfg.max_pose_residual {
            return Some(LossReason::Residual {
                value: r,
                limit: cfg.max_pose_residual,
            });
        }
    }
    let fraction = res.outside as f64 / samples.max(1) as f64;
    if fraction > cfg.max_outside_fraction {
        return Some(LossReason::Outside { fraction });
    }
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in pts {
        for a in 0..2 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let width_px = hi[0] - lo[0];
    let centre = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
    let inside = centre[0] >= 0.0
        && centre[1] >= 0.0
        && centre[0] < size.0 as f64
        && centre[1] < size.1 as f64;
    // NaN width (no finite vertex) is lost too.
    if width_px.is_nan() || width_px < cfg.min_face_px || !inside {
        return Some(LossReason::LeftImage { width_px, centre });
    }
    let (pitch_deg, yaw_deg) = (b[0].to_degrees(), b[1].to_degrees());
    if pitch_deg.abs() > cfg.max_pitch_yaw_deg || yaw_deg.abs() > cfg.max_pitch_yaw_deg {
        return Some(LossReason::Pose { pitch_deg, yaw_deg });
    }
    None
}

/// How much a frame differs from the previous one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CutScore {
    /// Mean absolute luminance difference, grey levels.
    pub mean_abs_diff: f64,
    /// Hellinger distance of the 32-bin luminance histograms, 0–1.
    pub hist_distance: f64,
}

/// A frame's summary: its subsampled luminance and their histogram.
#[derive(Debug, Clone)]
struct Signature {
    size: (usize, usize),
    thumb: Vec<u8>,
    hist: [f64; 32],
}

/// A [`CutDetector`]'s memory of the last frame it saw, to continue in another process
/// ([`CutDetector::snapshot`], [`CutDetector::restore`]).
#[derive(Debug, Clone, PartialEq)]
pub struct CutSnapshot {
    /// The frame's width and height.
    pub size: (usize, usize),
    /// Its luminance on the detector's grid, row by row.
    pub thumb: Vec<u8>,
    /// Its 32-bin luminance histogram (fractions).
    pub hist: [f64; 32],
}

/// Detects shot cuts frame by frame (see the module documentation).
#[derive(Debug, Clone)]
pub struct CutDetector {
    cfg: CutConfig,
    prev: Option<Signature>,
    last: Option<CutScore>,
}

impl CutDetector {
    /// A detector that has seen no frame.
    pub fn new(cfg: CutConfig) -> Self {
        Self {
            cfg,
            prev: None,
            last: None,
        }
    }

    /// Takes the next frame; returns its score when it is a cut. The first frame, and a
    /// frame whose size differs from the previous one's, are never cuts.
    pub fn observe(&mut self, frame: &FrameView<'_>) -> Option<CutScore> {
        self.observe_prepared(frame, None)
    }

    /// [`CutDetector::observe`] with the frame's signature computed beforehand
    /// ([`CutSignature::of`], on another thread or while waiting for something else):
    /// the same answer, bit for bit. A signature of another grid step or frame size than
    /// this detector's for `frame` is not used (the frame's is computed).
    pub fn observe_prepared(
        &mut self,
        frame: &FrameView<'_>,
        prepared: Option<CutSignature>,
    ) -> Option<CutScore> {
        let sig = match prepared {
            Some(p)
                if p.step == self.cfg.step.max(1)
                    && p.sig.size == (frame.width(), frame.height()) =>
            {
                p.sig
            }
            _ => Signature::of(frame, self.cfg.step),
        };
        let score = self.prev.as_ref().and_then(|p| {
            (p.size == sig.size).then(|| {
                let n = sig.thumb.len().max(1) as f64;
                // An integer sum (below 2^53: the f64 sum of the same terms, exactly).
                let mad = sig
                    .thumb
                    .iter()
                    .zip(&p.thumb)
                    .map(|(a, b)| u64::from(a.abs_diff(*b)))
                    .sum::<u64>() as f64
                    / n;
                let bc: f64 = sig
                    .hist
                    .iter()
                    .zip(&p.hist)
                    .map(|(a, b)| (a * b).sqrt())
                    .sum();
                CutScore {
                    mean_abs_diff: mad,
                    hist_distance: (1.0 - bc).max(0.0).sqrt(),
                }
            })
        });
        self.prev = Some(sig);
        self.last = score;
        score.filter(|s| {
            s.mean_abs_diff > self.cfg.mean_abs_diff && s.hist_distance > self.cfg.hist_distance
        })
    }

    /// The last frame seen (`None` before the first).
    pub fn snapshot(&self) -> Option<CutSnapshot> {
        self.prev.as_ref().map(|p| CutSnapshot {
            size: p.size,
            thumb: p.thumb.clone(),
            hist: p.hist,
        })
    }

    /// Continues from a [`CutDetector::snapshot`]: the next frame is compared with it.
    pub fn restore(&mut self, snap: Option<CutSnapshot>) {
        self.prev = snap.map(|s| Signature {
            size: s.size,
            thumb: s.thumb,
            hist: s.hist,
        });
        self.last = None;
    }

    /// How many grid samples a frame of `width`×`height` has (the length of
    /// [`CutSnapshot::thumb`]).
    pub fn thumb_len(&self, width: usize, height: usize) -> usize {
        let step = self.cfg.step.max(1);
        width.div_ceil(step) * height.div_ceil(step)
    }

    /// The score of the last observed frame against its predecessor (`None` for the
    /// first frame), cut or not.
    pub fn last_score(&self) -> Option<CutScore> {
        self.last
    }
}

/// A frame's summary for the shot-cut test, computed apart from the test itself
/// ([`CutDetector::observe_prepared`]): its luminance on the grid of `cfg.step` and their
/// histogram. The pipeline's reference-update computes the next frame's while it waits
/// for a state, `facetrack track` on its decoding thread.
#[derive(Debug, Clone)]
pub struct CutSignature {
    step: usize,
    sig: Signature,
}

impl CutSignature {
    /// The signature of `frame` for a detector of `cfg`.
    pub fn of(frame: &FrameView<'_>, cfg: &CutConfig) -> Self {
        Self {
            step: cfg.step.max(1),
            sig: Signature::of(frame, cfg.step),
        }
    }
}

impl Signature {
    fn of(frame: &FrameView<'_>, step: usize) -> Self {
        let step = step.max(1);
        let (w, h) = (frame.width(), frame.height());
        let mut thumb = Vec::with_capacity(w.div_ceil(step) * h.div_ceil(step));
        match frame.format() {
            // The bytes themselves, what `luma` gives for gray pixels, read row by row
            // rather than through the per-pixel accessor (docs/speed.md).
            PixelFormat::Gray8 => {
                let (data, stride) = (frame.data(), frame.stride());
                for y in (0..h).step_by(step) {
                    thumb.extend(data[y * stride..y * stride + w].iter().step_by(step));
                }
            }
            PixelFormat::Bgr8 => {
                for y in (0..h).step_by(step) {
                    for x in (0..w).step_by(step) {
                        thumb.push(frame.luma(x, y).clamp(0.0, 255.0) as u8);
                    }
                }
            }
        }
        // Counted in integers, four interleaved tallies (neighbouring samples often
        // share a bin): the same fractions as adding 1.0 per sample, exactly.
        let mut tally = [[0u32; 32]; 4];
        for (i, &v) in thumb.iter().enumerate() {
            tally[i % 4][(v / 8) as usize] += 1;
        }
        let n = thumb.len().max(1) as f64;
        let hist = std::array::from_fn(|b| {
            f64::from(tally[0][b] + tally[1][b] + tally[2][b] + tally[3][b]) / n
        });
        Signature {
            size: (w, h),
            thumb,
            hist,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::Frame;
    use crate::track::Status;

    fn result(state: State, residuals: Vec<f64>, outside: usize) -> TrackResult {
        TrackResult {
            state,
            residuals,
            status: Status::Tracked,
            outside,
        }
    }

    fn face_pts(cx: f64, cy: f64, w: f64) -> Vec<[f64; 2]> {
        vec![[cx - w / 2.0, cy - w / 2.0], [cx + w / 2.0, cy + w / 2.0]]
    }

    fn good_state() -> State {
        let mut b = [0.0; 15];
        b[5] = 5.0;
        b
    }

    #[test]
    fn a_good_frame_passes_and_each_rule_fails_its_case() {
        let cfg = HealthConfig::default();
        let pts = face_pts(320.0, 240.0, 200.0);
        let ok = result(good_state(), vec![0.5, 0.6, 1.5], 0);
        assert_eq!(judge(&cfg, &ok, &pts, 1000, (640, 480)), None);

        let mut b = good_state();
        b[2] = f64::NAN;
        let r = result(b, vec![0.5], 0);
        assert_eq!(
            judge(&cfg, &r, &pts, 1000, (640, 480)),
            Some(LossReason::NonFinite)
        );
        let mut b = good_state();
        b[5] = -1.0;
        assert_eq!(
            judge(&cfg, &result(b, vec![0.5], 0), &pts, 1000, (640, 480)),
            Some(LossReason::NonFinite)
        );
        // Only the pose SFI's residual counts: the mouth's 1.5 above passed.
        assert_eq!(
            judge(
                &cfg,
                &result(good_state(), vec![1.2], 0),
                &pts,
                1000,
                (640, 480)
            ),
            Some(LossReason::Residual {
                value: 1.2,
                limit: 1.0
            })
        );
        assert_eq!(
            judge(
                &cfg,
                &result(good_state(), vec![0.5], 400),
                &pts,
                1000,
                (640, 480)
            ),
            Some(LossReason::Outside { fraction: 0.4 })
        );
        // 300 of 1000 is not above 0.3.
        assert_eq!(
            judge(
                &cfg,
                &result(good_state(), vec![0.5], 300),
                &pts,
                1000,
                (640, 480)
            ),
            None
        );
        let small = face_pts(320.0, 240.0, 20.0);
        assert!(matches!(
            judge(&cfg, &ok, &small, 1000, (640, 480)),
            Some(LossReason::LeftImage { width_px, .. }) if (width_px - 20.0).abs() < 1e-9
        ));
        let gone = face_pts(700.0, 240.0, 200.0);
        assert!(matches!(
            judge(&cfg, &ok, &gone, 1000, (640, 480)),
            Some(LossReason::LeftImage { centre, .. }) if centre == [700.0, 240.0]
        ));
        let mut b = good_state();
        b[1] = 75f64.to_radians();
        assert!(matches!(
            judge(&cfg, &result(b, vec![0.5], 0), &pts, 1000, (640, 480)),
            Some(LossReason::Pose { yaw_deg, .. }) if (yaw_deg - 75.0).abs() < 1e-9
        ));
    }

    fn filled(v: u8) -> Frame {
        Frame::filled(64, 48, PixelFormat::Gray8, v)
    }

    #[test]
    fn cut_scores_are_the_hand_computed_ones() {
        let mut d = CutDetector::new(CutConfig::default());
        assert_eq!(d.observe(&filled(10).view().unwrap()), None);
        assert_eq!(d.last_score(), None, "the first frame has no predecessor");
        // 10 → 12: same histogram bin (8..16), difference 2: no cut.
        assert_eq!(d.observe(&filled(12).view().unwrap()), None);
        let s = d.last_score().unwrap();
        assert_eq!(s.mean_abs_diff, 2.0);
        assert_eq!(s.hist_distance, 0.0);
        // 12 → 200: all mass moves to another bin: distance 1, difference 188: a cut.
        let cut = d.observe(&filled(200).view().unwrap()).expect("a cut");
        assert_eq!(cut.mean_abs_diff, 188.0);
        assert_eq!(cut.hist_distance, 1.0);
        // Half the frame changes 200 → 100: difference 50; half the histogram's mass
        // moves: Bhattacharyya coefficient √(1·0.5), distance √(1 − √0.5).
        let mut half = filled(200);
        for row in half.data.chunks_mut(64).take(24) {
            row.fill(100);
        }
        let s = d.observe(&half.view().unwrap()).expect("a cut");
        assert!((s.mean_abs_diff - 50.0).abs() < 1e-9, "{s:?}");
        assert!(
            (s.hist_distance - (1.0 - 0.5f64.sqrt()).sqrt()).abs() < 1e-9,
            "{s:?}"
        );
        // A different size starts over.
        assert_eq!(
            d.observe(&Frame::filled(32, 32, PixelFormat::Gray8, 0).view().unwrap()),
            None
        );
        assert_eq!(d.last_score(), None);
    }

    #[test]
    fn a_small_brightness_shift_is_not_a_cut() {
        // Large difference but histograms only partly apart: gradient shifted by a few
        // grey levels keeps the distance small.
        let mut a = filled(0);
        for (i, v) in a.data.iter_mut().enumerate() {
            *v = (i % 64 * 4) as u8;
        }
        let mut b = a.clone();
        for v in b.data.iter_mut() {
            *v = v.saturating_add(4);
        }
        let mut d = CutDetector::new(CutConfig::default());
        d.observe(&a.view().unwrap());
        assert_eq!(d.observe(&b.view().unwrap()), None);
        let s = d.last_score().unwrap();
        assert!(s.mean_abs_diff <= 4.0 && s.hist_distance < 0.12, "{s:?}");
    }

    /// The signature by its definition: every `step`-th pixel's luma, and the fraction
    /// of those in each 8-level bin, summed as 1.0 per sample.
    fn signature_by_definition(f: &FrameView<'_>, step: usize) -> (Vec<u8>, [f64; 32]) {
        let mut thumb = Vec::new();
        let mut hist = [0.0; 32];
        for y in (0..f.height()).step_by(step) {
            for x in (0..f.width()).step_by(step) {
                let v = f.luma(x, y).clamp(0.0, 255.0) as u8;
                thumb.push(v);
                hist[(v / 8) as usize] += 1.0;
            }
        }
        let n = thumb.len() as f64;
        for v in &mut hist {
            *v /= n;
        }
        (thumb, hist)
    }

    #[test]
    fn signatures_and_scores_are_those_of_the_definition_bit_for_bit() {
        // Gray with a row stride wider than the image (as a decoder's), sizes that the
        // step does not divide, and BGR; pseudo-random pixels.
        let mut rng = crate::rng::SplitMix64::new(7);
        let mut frames = Vec::new();
        for (w, h, stride, format) in [
            (37, 23, 48, PixelFormat::Gray8),
            (64, 48, 64, PixelFormat::Gray8),
            (33, 17, 3 * 33, PixelFormat::Bgr8),
        ] {
            let pair: Vec<Frame> = (0..2)
                .map(|_| Frame {
                    width: w,
                    height: h,
                    stride,
                    format,
                    data: (0..stride * h)
                        .map(|_| (rng.next_u64() >> 56) as u8)
                        .collect(),
                })
                .collect();
            frames.push(pair);
        }
        for pair in &frames {
            let mut d = CutDetector::new(CutConfig::default());
            let (a, b) = (pair[0].view().unwrap(), pair[1].view().unwrap());
            d.observe(&a);
            let (ta, ha) = signature_by_definition(&a, 4);
            let snap = d.snapshot().unwrap();
            assert_eq!(snap.thumb, ta);
            assert_eq!(snap.hist, ha, "bit for bit");
            d.observe(&b);
            let (tb, hb) = signature_by_definition(&b, 4);
            let mad = ta
                .iter()
                .zip(&tb)
                .map(|(x, y)| x.abs_diff(*y) as f64)
                .sum::<f64>()
                / ta.len() as f64;
            let bc: f64 = ha.iter().zip(&hb).map(|(x, y)| (x * y).sqrt()).sum();
            let s = d.last_score().unwrap();
            assert_eq!(s.mean_abs_diff, mad);
            assert_eq!(s.hist_distance, (1.0 - bc).max(0.0).sqrt());
        }
    }

    #[test]
    fn a_prepared_signature_gives_the_same_answers_and_a_mismatched_one_is_not_used() {
        let frames: Vec<Frame> = [10u8, 12, 200, 201, 30]
            .iter()
            .map(|&v| filled(v))
            .collect();
        let cfg = CutConfig::default();
        let (mut plain, mut prepared, mut wrong) = (
            CutDetector::new(cfg.clone()),
            CutDetector::new(cfg.clone()),
            CutDetector::new(cfg.clone()),
        );
        let coarse = CutConfig {
            step: 7,
            ..cfg.clone()
        };
        let mut cuts = 0;
        for f in &frames {
            let v = f.view().unwrap();
            let a = plain.observe(&v);
            let b = prepared.observe_prepared(&v, Some(CutSignature::of(&v, &cfg)));
            // Of another grid step: the frame's own signature is used instead.
            let c = wrong.observe_prepared(&v, Some(CutSignature::of(&v, &coarse)));
            assert_eq!(a, b);
            assert_eq!(a, c);
            assert_eq!(plain.last_score(), prepared.last_score());
            assert_eq!(plain.snapshot(), wrong.snapshot());
            cuts += usize::from(a.is_some());
        }
        assert_eq!(cuts, 2, "12 → 200 and 201 → 30");
        // Of another frame size: not used either.
        let small = Frame {
            width: 8,
            height: 8,
            stride: 8,
            format: PixelFormat::Gray8,
            data: vec![200; 64],
        };
        let v = frames[0].view().unwrap();
        let mut d = CutDetector::new(cfg.clone());
        d.observe_prepared(&v, Some(CutSignature::of(&small.view().unwrap(), &cfg)));
        assert_eq!(d.snapshot().unwrap().size, (64, 48));
    }

    #[test]
    fn a_restored_detector_compares_the_next_frame_with_the_snapshot() {
        let mut d = CutDetector::new(CutConfig::default());
        assert_eq!(d.snapshot(), None);
        d.observe(&filled(12).view().unwrap());
        let snap = d.snapshot().expect("a frame was seen");
        assert_eq!(snap.size, (64, 48));
        assert_eq!(snap.thumb.len(), d.thumb_len(64, 48));
        // Another detector (another process) taking over finds the same cut, 12 → 200.
        let mut taken = CutDetector::new(CutConfig::default());
        taken.restore(Some(snap));
        let cut = taken.observe(&filled(200).view().unwrap()).expect("a cut");
        assert_eq!(cut, d.observe(&filled(200).view().unwrap()).unwrap());
        assert_eq!(cut.mean_abs_diff, 188.0);
        // Restored from nothing, the next frame is a first frame.
        taken.restore(None);
        assert_eq!(taken.observe(&filled(10).view().unwrap()), None);
        assert_eq!(taken.last_score(), None);
    }
}
