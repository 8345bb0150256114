//! Pose, camera and projection conventions.
//!
//! **Model frame**: Candide's own: x to the model's left (the viewer's right when the face
//! looks at the camera), y up, z out of the face towards the viewer; units are Candide
//! units (the neutral model is 1.22 wide between the temples).
//!
//! **Rotation**: `R = Rz(θz) · Ry(θy) · Rx(θx)` applied to model points (x first), angles in
//! radians, right-handed: θx is pitch (positive: the face looks down, the nose moves down
//! in the image), θy is yaw (positive: the nose moves to the image right, i.e. the person
//! turns to their left), θz is roll (positive: the face turns counter-clockwise as the
//! viewer sees it). The unit tests pin each of these down.
//!
//! **Translation and camera**: a point p of the model goes to `q = R·p + (tx, ty, 0)` and
//! lies at distance `d = tz − q_z` in front of a pinhole camera looking along −z (so
//! `tz` is the distance from the camera to the model origin, which sits close to the nose).
//! Image coordinates: `u = cx + f·q_x / d`, `v = cy − f·q_y / d` (v grows downwards);
//! pixel `(i, j)` has its centre at `(i, j)`.

use nalgebra::{Matrix3, Vector3};

/// A pinhole camera.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Camera {
    /// Focal length in pixels.
    pub focal: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
}

impl Camera {
    /// The default camera for a `width x height` image: focal length = image width,
    /// principal point at the image centre.
    pub fn for_image(width: usize, height: usize) -> Self {
        Self {
            focal: width as f64,
            cx: (width as f64 - 1.0) / 2.0,
            cy: (height as f64 - 1.0) / 2.0,
        }
    }

    /// Projects a point already in camera-aligned model space (`q`, with `tz`): see the
    /// module doc. Returns `None` behind or on the camera plane.
    #[inline]
    pub fn project(&self, q: &Vector3<f64>, tz: f64) -> Option<[f64; 2]> {
        let d = tz - q.z;
        if d <= 1e-9 {
            return None;
        }
        Some([
            self.cx + self.focal * q.x / d,
            self.cy - self.focal * q.y / d,
        ])
    }
}

/// The rotation matrix `Rz(rz)·Ry(ry)·Rx(rx)`.
pub fn rotation(rx: f64, ry: f64, rz: f64) -> Matrix3<f64> {
    let (sx, cx) = rx.sin_cos();
    let (sy, cy) = ry.sin_cos();
    let (sz, cz) = rz.sin_cos();
    let rxm = Matrix3::new(1.0, 0.0, 0.0, 0.0, cx, -sx, 0.0, sx, cx);
    let rym = Matrix3::new(cy, 0.0, sy, 0.0, 1.0, 0.0, -sy, 0.0, cy);
    let rzm = Matrix3::new(cz, -sz, 0.0, sz, cz, 0.0, 0.0, 0.0, 1.0);
    rzm * rym * rxm
}

/// Euler angles `(rx, ry, rz)` of a rotation matrix in the `Rz·Ry·Rx` convention
/// (ry in [−π/2, π/2]).
pub fn euler_from_rotation(r: &Matrix3<f64>) -> [f64; 3] {
    let ry = (-r[(2, 0)]).clamp(-1.0, 1.0).asin();
    let rx = r[(2, 1)].atan2(r[(2, 2)]);
    let rz = r[(1, 0)].atan2(r[(0, 0)]);
    [rx, ry, rz]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_round_trips_through_euler() {
        for &(a, b, c) in &[(0.1, -0.3, 0.2), (-0.5, 0.4, -0.1), (0.0, 0.0, 0.0)] {
            let e = euler_from_rotation(&rotation(a, b, c));
            assert!(
                (e[0] - a).abs() < 1e-12 && (e[1] - b).abs() < 1e-12 && (e[2] - c).abs() < 1e-12
            );
        }
    }

    #[test]
    fn hand_computed_rotations() {
        // 90° yaw takes +z (towards the viewer) to +x (viewer's right).
        let r = rotation(0.0, std::f64::consts::FRAC_PI_2, 0.0);
        let p = r * Vector3::new(0.0, 0.0, 1.0);
        assert!((p - Vector3::new(1.0, 0.0, 0.0)).norm() < 1e-12);
        // 90° pitch takes +z to −y: the nose points down, the face looks down.
        let r = rotation(std::f64::consts::FRAC_PI_2, 0.0, 0.0);
        let p = r * Vector3::new(0.0, 0.0, 1.0);
        assert!((p - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12);
        // 90° roll takes +x to +y (counter-clockwise on screen).
        let r = rotation(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let p = r * Vector3::new(1.0, 0.0, 0.0);
        assert!((p - Vector3::new(0.0, 1.0, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn hand_computed_projection() {
        let cam = Camera::for_image(640, 480);
        assert_eq!(cam.focal, 640.0);
        assert_eq!((cam.cx, cam.cy), (319.5, 239.5));
        // A point at model (0.5, 0.25, 0) with tz = 8: u = 319.5 + 640*0.5/8 = 359.5,
        // v = 239.5 - 640*0.25/8 = 219.5.
        let p = cam.project(&Vector3::new(0.5, 0.25, 0.0), 8.0).unwrap();
        assert!((p[0] - 359.5).abs() < 1e-12 && (p[1] - 219.5).abs() < 1e-12);
        // z towards the viewer brings the point closer: d = 8 - 0.2.
        let p = cam.project(&Vector3::new(0.5, 0.0, 0.2), 8.0).unwrap();
        assert!((p[0] - (319.5 + 640.0 * 0.5 / 7.8)).abs() < 1e-12);
        assert!(cam.project(&Vector3::new(0.0, 0.0, 9.0), 8.0).is_none());
    }
}
