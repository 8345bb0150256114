//! Automatic initialisation: a frontal b0 from a face detection (the face box and, when
//! found, the two eye centres; the detector is OpenCV's Haar cascades in
//! `video::detect`).
//!
//! - With both eyes: a similarity from the eye centres to the Candide eye centres (the
//!   means of the vertices paired with iBUG 36–41 and 42–47 in [`CORRESPONDENCES`]):
//!   roll from the eye line, depth from the eye distance, tx, ty from the eye midpoint.
//! - With the face box only: depth from the box width, tx, ty from the box centre, roll 0,
//!   with the box-to-model ratios [`BOX_WIDTH_PER_FACE_WIDTH`] and [`BOX_CENTRE_Y`]
//!   measured on takeo's face (its still and the synthetic sequences).
//!
//! Pitch, yaw, the shape units and the animation parameters start at 0: the paper's
//! tracker is initialised on a near-frontal, neutral face.

use nalgebra::Vector2;

use super::{FitError, CORRESPONDENCES};
use crate::model::{rotation, Camera, FaceModel, State, N_STATE};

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

/// The coarse b0 of a detection seen by `camera` (see the module documentation).
pub fn coarse_b0(model: &FaceModel, det: &Detection, camera: &Camera) -> Result<State, FitError> {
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
            let scale = d_i.norm() / d_m.norm(); // pixels per model unit
            let rz = (-d_i.y).atan2(d_i.x) - (-d_m.y).atan2(d_m.x);
            let c_m = rotation(0.0, 0.0, rz) * ((ml + mr) / 2.0);
            let c_i = Vector2::new((l[0] + r[0]) / 2.0, (l[1] + r[1]) / 2.0);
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
