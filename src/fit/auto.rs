//! Automatic initialisation: a near-frontal b0 from a face detection (the face box and,
//! when found, the two eye centres; the detector is OpenCV's Haar cascades in
//! `video::detect`).
//!
//! - With both eyes: a similarity from the eye centres to the Candide eye centres (the
//!   means of the vertices paired with iBUG 36–41 and 42–47 in [`CORRESPONDENCES`]):
//!   roll from the eye line, depth from the eye distance, tx, ty from the eye midpoint.
//! - With the face box only: depth from the box width, tx, ty from the box centre, roll 0,
//!   with the box-to-model ratios [`BOX_WIDTH_PER_FACE_WIDTH`] and [`BOX_CENTRE_Y`]
//!   measured on takeo's face (its still and the synthetic sequences).
//!
//! Pitch, the shape units and the animation parameters start at 0: the paper's tracker is
//! initialised on a near-frontal, neutral face.
//!
//! Yaw is refined by [`auto_b0`] when both eyes were found: a face is mirror-symmetric, and
//! the shape-free pose patch (the 96x72 SFI, whose model rectangle is centred on the
//! model's symmetry plane) is most symmetric at the head's true yaw. For each yaw in
//! ±[`YAW_SEARCH_DEG`]° (1° steps) the b0 is re-derived from the same two eyes (so they stay
//! where they were seen, foreshortened by the yaw) and the patch's asymmetry measured —
//! the mean squared difference between mirrored pixels, after removing a left-to-right
//! brightness ramp (side light), over the patch variance. The best yaw is refined by a
//! parabola through its neighbours. A minimum on the search's edge, or one not clearly
//! below the edges ([`YAW_CLEAR_MIN`]), is no answer: yaw then stays 0. Where it answers
//! on the synthetic yaw-sweep frames (yaw 0, ±17.6°, ±28.5°) it is within 3° of the truth,
//! and on takeo's still 2.3° from the landmark fit (the frontal b0: 3.9°); strong pitch
//! biases it (up to 3.6° on nod-roll) — `tests/auto_init.rs`.

use nalgebra::Vector2;

use super::{FitError, CORRESPONDENCES};
use crate::frame::FrameView;
use crate::model::{rotation, Camera, FaceModel, State, N_STATE};
use crate::warp::{SfiSpec, Template};

/// The yaw range, degrees either way, that [`auto_b0`] searches.
pub const YAW_SEARCH_DEG: i32 = 40;

/// The asymmetry at the best yaw must be below this fraction of the smaller of the two at
/// the search's edges; otherwise the patch holds no clear symmetry (a wrong eye, a strong
/// pitch) and yaw stays 0.
pub const YAW_CLEAR_MIN: f64 = 0.6;

/// A face found in an image, pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    /// The face box: x, y (top left), width, height.
    pub face: [f64; 4],
    /// The eye centres, image-left first, when both were found.
    pub eyes: Option<[[f64; 2]; 2]>,
}

/// Haar face box width over the model's face width (1.22 units) seen at the true pose:
/// the mean of takeo's still against its landmark fit (1.212) and of frame 0 of the
/// synthetic sequences against their ground truth (1.109), `tests/auto_init.rs`.
pub const BOX_WIDTH_PER_FACE_WIDTH: f64 = 1.16;

/// The model point (x = 0, y = this, model units) at the Haar box centre, measured like
/// [`BOX_WIDTH_PER_FACE_WIDTH`] (−0.016 and 0.001).
pub const BOX_CENTRE_Y: f64 = -0.008;

/// The Candide eye centres (image-left eye first) in the model frame at shape 0.
fn model_eyes(model: &FaceModel) -> [nalgebra::Vector3<f64>; 2] {
    let gs = model.shape(&[]);
    let mean = |range: std::ops::RangeInclusive<usize>| {
        let mut s = nalgebra::Vector3::zeros();
        let mut n = 0.0;
        for &(i, v) in &CORRESPONDENCES {
            if range.contains(&i) {
                s += gs[v];
                n += 1.0;
            }
        }
        s / n
    };
    [mean(36..=41), mean(42..=47)]
}

/// The coarse b0 of a detection seen by `camera`, frontal (see the module documentation).
pub fn coarse_b0(model: &FaceModel, det: &Detection, camera: &Camera) -> Result<State, FitError> {
    coarse_b0_at_yaw(model, det, camera, 0.0)
}

/// The coarse b0 of a detection with the head turned by `yaw` (radians): with both eyes,
/// roll from the eye line, and depth and tx, ty from the eye distance and midpoint as the
/// model's eyes appear at that yaw.
fn coarse_b0_at_yaw(
    model: &FaceModel,
    det: &Detection,
    camera: &Camera,
    yaw: f64,
) -> Result<State, FitError> {
    let [x, y, w, h] = det.face;
    if !(w > 1.0 && h > 1.0 && x.is_finite() && y.is_finite()) {
        return Err(FitError::Degenerate("the face box is empty"));
    }
    let mut b = [0.0; N_STATE];
    match det.eyes {
        Some([l, r]) => {
            let [ml, mr] = model_eyes(model);
            // Image convention (y down) for the model's eye line.
            let d_m = Vector2::new(mr.x - ml.x, -(mr.y - ml.y));
            let d_i = Vector2::new(r[0] - l[0], r[1] - l[1]);
            if d_i.norm() < 1.0 || d_m.norm() < 1e-9 {
                return Err(FitError::Degenerate("the two eyes coincide"));
            }
            let rz = (-d_i.y).atan2(d_i.x) - (-d_m.y).atan2(d_m.x);
            let rot = rotation(0.0, yaw, rz);
            // The model's eye line as seen at this pose.
            let seen = rot * (mr - ml);
            let scale = d_i.norm() / Vector2::new(seen.x, seen.y).norm(); // pixels per unit
            let c_m = rot * ((ml + mr) / 2.0);
            let c_i = Vector2::new((l[0] + r[0]) / 2.0, (l[1] + r[1]) / 2.0);
            b[1] = yaw;
            b[2] = rz;
            b[3] = (c_i.x - camera.cx) / scale - c_m.x;
            b[4] = -(c_i.y - camera.cy) / scale - c_m.y;
            b[5] = camera.focal / scale + c_m.z;
        }
        None => {
            let scale = w / (BOX_WIDTH_PER_FACE_WIDTH * model.face_width());
            let (cx, cy) = (x + w / 2.0, y + h / 2.0);
            b[3] = (cx - camera.cx) / scale;
            b[4] = -(cy - camera.cy) / scale - BOX_CENTRE_Y;
            b[5] = camera.focal / scale;
        }
    }
    Ok(b)
}

/// The automatic b0 of a detection in `frame`: [`coarse_b0`], with the yaw refined by the
/// patch's mirror symmetry when both eyes were found (see the module documentation).
pub fn auto_b0(
    model: &FaceModel,
    frame: &FrameView<'_>,
    det: &Detection,
    camera: &Camera,
) -> Result<State, FitError> {
    let b = coarse_b0(model, det, camera)?;
    match symmetric_yaw(model, frame, det, camera)? {
        Some(yaw) => coarse_b0_at_yaw(model, det, camera, yaw),
        None => Ok(b),
    }
}

/// The yaw (radians) at which the pose patch of `frame` is most mirror-symmetric, with
/// the b0 re-derived from the detection's eyes at each yaw; `None` without both eyes or
/// without a clear minimum inside the search (see the module documentation).
pub fn symmetric_yaw(
    model: &FaceModel,
    frame: &FrameView<'_>,
    det: &Detection,
    camera: &Camera,
) -> Result<Option<f64>, FitError> {
    if det.eyes.is_none() {
        return Ok(None);
    }
    let template = Template::new(model, &SfiSpec::pose())
        .map_err(|_| FitError::Degenerate("the pose patch template cannot be built"))?;
    let pairs = mirror_pairs(&template);
    let gs = model.shape(&[]);
    let mut pts = vec![[0.0; 2]; gs.len()];
    let mut x = vec![0f32; template.len()];
    let mut curve = Vec::with_capacity(2 * YAW_SEARCH_DEG as usize + 1);
    for deg in -YAW_SEARCH_DEG..=YAW_SEARCH_DEG {
        let b = coarse_b0_at_yaw(model, det, camera, f64::from(deg).to_radians())?;
        model.project(&gs, &b, camera, &mut pts);
        let a = match template.warp_raw(frame, &pts, &mut x) {
            // A patch partly outside the frame is no measure of the face's symmetry.
            Ok(stats) if stats.outside * 20 <= x.len() => asymmetry(&x, &pairs),
            _ => f64::INFINITY,
        };
        curve.push(a);
    }
    let (k, &best) = curve
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))
        .expect("the search has points");
    let edge = curve[0].min(curve[curve.len() - 1]);
    tracing::debug!(
        best_deg = k as i32 - YAW_SEARCH_DEG,
        best,
        edge,
        "yaw by symmetry"
    );
    if k == 0 || k == curve.len() - 1 || !best.is_finite() || best >= YAW_CLEAR_MIN * edge {
        return Ok(None);
    }
    // A parabola through the best yaw and its neighbours.
    let (am, a0, ap) = (curve[k - 1], best, curve[k + 1]);
    let den = am - 2.0 * a0 + ap;
    let offset = if den > 0.0 && den.is_finite() {
        (0.5 * (am - ap) / den).clamp(-0.5, 0.5)
    } else {
        0.0
    };
    let deg = (k as f64 - f64::from(YAW_SEARCH_DEG)) + offset;
    Ok(Some(deg.to_radians()))
}

/// Patch index pairs (left, right) of pixels mirrored about the template's vertical
/// centre line, with the left pixel's signed column offset from that line.
fn mirror_pairs(t: &Template) -> Vec<(usize, usize, f64)> {
    let (w, h) = (t.spec().width, t.spec().height);
    let mask = t.mask();
    let centre = (w as f64 - 1.0) / 2.0;
    let mut pairs = Vec::new();
    for row in 0..h {
        for s in 0..w / 2 {
            let (i, j) = (mask[row * w + s], mask[row * w + w - 1 - s]);
            if i != u32::MAX && j != u32::MAX {
                pairs.push((i as usize, j as usize, s as f64 - centre));
            }
        }
    }
    pairs
}

/// The asymmetry of patch `x` over mirrored `pairs`: the mean squared mirrored difference,
/// after removing the best left-to-right brightness ramp `c·u`, over the patch variance.
/// A perfectly symmetric patch (up to a ramp) gives 0; unrelated halves about 1.
fn asymmetry(x: &[f32], pairs: &[(usize, usize, f64)]) -> f64 {
    if pairs.is_empty() {
        return f64::INFINITY;
    }
    // With a ramp c·u, x_i − x_j = 2c·u_i + (asymmetry): c by least squares.
    let (mut uu, mut ud) = (0.0, 0.0);
    let mut sum = 0.0;
    for &(i, j, u) in pairs {
        let d = f64::from(x[i]) - f64::from(x[j]);
        uu += 4.0 * u * u;
        ud += 2.0 * u * d;
        sum += f64::from(x[i]) + f64::from(x[j]);
    }
    let c = if uu > 0.0 { ud / uu } else { 0.0 };
    let mean = sum / (2 * pairs.len()) as f64;
    let (mut num, mut den) = (0.0, 0.0);
    for &(i, j, u) in pairs {
        let (a, b) = (f64::from(x[i]), f64::from(x[j]));
        num += (a - b - 2.0 * c * u).powi(2);
        den += (a - mean).powi(2) + (b - mean).powi(2);
    }
    if den > 0.0 {
        num / den
    } else {
        f64::INFINITY
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> FaceModel {
        FaceModel::load_default(None).expect("model")
    }

    /// Eyes projected from a known pose give back that pose's roll, tx, ty, tz.
    #[test]
    fn eyes_of_a_known_frontal_pose_give_it_back() {
        let m = model();
        let cam = Camera::for_image(640, 480);
        let mut truth = [0.0; N_STATE];
        truth[2] = 0.2; // roll
        truth[3] = 0.1;
        truth[4] = -0.05;
        truth[5] = 5.0;
        let [ml, mr] = model_eyes(&m);
        let r = rotation(0.0, 0.0, truth[2]);
        let project = |p: nalgebra::Vector3<f64>| {
            let q = r * p + nalgebra::Vector3::new(truth[3], truth[4], 0.0);
            cam.project(&q, truth[5]).expect("in front")
        };
        let det = Detection {
            face: [100.0, 100.0, 200.0, 200.0],
            eyes: Some([project(ml), project(mr)]),
        };
        let b = coarse_b0(&m, &det, &cam).expect("b0");
        assert!((b[2] - truth[2]).abs() < 1e-9, "roll {}", b[2]);
        // The eyes sit in front of the origin, so depth is exact only to first order.
        assert!((b[5] - truth[5]).abs() / truth[5] < 0.01, "tz {}", b[5]);
        assert!((b[3] - truth[3]).abs() < 0.01 && (b[4] - truth[4]).abs() < 0.01);
    }

    /// Eyes projected from a pose turned by 20° give back its depth at that yaw, and the
    /// frontal b0 of the same eyes is too far away by the foreshortening.
    #[test]
    fn eyes_of_a_turned_pose_give_its_depth_at_that_yaw() {
        let m = model();
        let cam = Camera::for_image(640, 480);
        let mut truth = [0.0; N_STATE];
        truth[1] = 20f64.to_radians();
        truth[5] = 5.0;
        let [ml, mr] = model_eyes(&m);
        let r = rotation(0.0, truth[1], 0.0);
        let project = |p: nalgebra::Vector3<f64>| cam.project(&(r * p), truth[5]).unwrap();
        let det = Detection {
            face: [100.0, 100.0, 200.0, 200.0],
            eyes: Some([project(ml), project(mr)]),
        };
        let turned = coarse_b0_at_yaw(&m, &det, &cam, truth[1]).unwrap();
        assert_eq!(turned[1], truth[1]);
        assert!((turned[5] - 5.0).abs() / 5.0 < 0.01, "tz {}", turned[5]);
        assert!(
            turned[3].abs() < 0.01 && turned[4].abs() < 0.01,
            "{turned:?}"
        );
        let frontal = coarse_b0(&m, &det, &cam).unwrap();
        // cos 20° = 0.940: the frontal reading puts the face ~6 % further away.
        assert!(
            frontal[5] / turned[5] > 1.05,
            "{} {}",
            frontal[5],
            turned[5]
        );
    }

    /// Hand-computed asymmetries: mirrored equal values give 0, with or without a
    /// left-to-right ramp; an alternating row gives 1.6, worked out below.
    #[test]
    fn asymmetry_of_small_patches() {
        // Two pairs at column offsets −1.5 and −0.5 (a 4-wide row): x = [a, b, b', a'].
        let pairs = [(0, 3, -1.5), (1, 2, -0.5)];
        assert_eq!(asymmetry(&[1.0, 5.0, 5.0, 1.0], &pairs), 0.0);
        // The same plus a ramp 2·u (u = −1.5, −0.5, 0.5, 1.5).
        let ramped = [1.0 - 3.0, 5.0 - 1.0, 5.0 + 1.0, 1.0 + 3.0];
        assert!(asymmetry(&ramped, &pairs) < 1e-12);
        // x = [1, −1, 1, −1]: mirrored differences d = 2 (u = −1.5) and −2 (u = −0.5).
        // Ramp c = Σ2u·d / Σ4u² = (−6 + 2) / 10 = −0.4; residuals d − 2c·u = 2 − 1.2 = 0.8
        // and −2 − 0.4 = −2.4; num = 0.64 + 5.76 = 6.4; den = 4 (mean 0): 1.6.
        let a = asymmetry(&[1.0, -1.0, 1.0, -1.0], &pairs);
        assert!((a - 1.6).abs() < 1e-12, "{a}");
        // A flat patch has no symmetry to measure.
        assert_eq!(asymmetry(&[2.0; 4], &pairs), f64::INFINITY);
    }

    #[test]
    fn the_pose_template_mirrors_onto_itself() {
        let t = Template::new(&model(), &SfiSpec::pose()).unwrap();
        let pairs = mirror_pairs(&t);
        // Candide is symmetric: nearly every patch pixel has its mirror in the patch.
        assert!(
            pairs.len() * 2 > t.len() * 95 / 100,
            "{} of {}",
            pairs.len(),
            t.len()
        );
    }

    #[test]
    fn empty_boxes_and_coincident_eyes_are_errors() {
        let m = model();
        let cam = Camera::for_image(640, 480);
        let empty = Detection {
            face: [0.0, 0.0, 0.0, 0.0],
            eyes: None,
        };
        assert!(coarse_b0(&m, &empty, &cam).is_err());
        let same = Detection {
            face: [0.0, 0.0, 100.0, 100.0],
            eyes: Some([[50.0, 40.0], [50.0, 40.0]]),
        };
        assert!(coarse_b0(&m, &same, &cam).is_err());
    }
}
