//! Rotation conventions of the BU head-pose data, and the conversion from ours.
//!
//! # Our convention (the tracker's state)
//!
//! See [`crate::model::camera`]: model frame x to the model's left (image right), y up,
//! z towards the viewer; `R = Rz(rz)·Ry(ry)·Rx(rx)`; positive rx = the face looks down,
//! positive ry = the nose moves to the image right, positive rz = counter-clockwise as the
//! viewer sees it. Radians.
//!
//! # The BU convention (as OpenFace's published scripts read it)
//!
//! The camera frame of OpenCV / OpenFace: x to the image right, **y down, z forward** (away
//! from the camera, into the scene). A head pose is the rotation `R_bu` of the head in that
//! frame, given by three angles `(pitch, yaw, roll)` composed as
//! `R_bu = Rx(pitch)·Ry(yaw)·Rz(roll)` (OpenFace's `Euler2Rot`; [`bu_rotation`]) and read
//! back by the inverse decomposition (`Rot2Euler`; [`bu_euler`], yaw in [−90°, 90°]).
//! Degrees in the files, radians in these functions.
//!
//! # Conversion
//!
//! The two camera frames differ by `S = diag(1, −1, −1)` (a half turn about x), so a head
//! rotation `R` in our frame is `R_bu = S·R·S` in theirs ([`ours_to_bu`]; `S` is its own
//! inverse, so [`bu_to_ours`] is the same conjugation). For a single-axis rotation this
//! is: pitch = rx, yaw = −ry, roll = −rz (the half turn about x keeps x and flips y and z);
//! for combined rotations the Euler orders differ (Z·Y·X against X·Y·Z) and the matrices
//! are converted, not the angles.
//!
//! # Re-referencing (OpenFace's `calcBUerror`)
//!
//! Both the ground truth and the estimate are re-referenced to their own first compared
//! frame: `R'_t = R_0ᵀ·R_t` ([`rereference`]), so that a slightly different "frontal" pose
//! of the two does not count as error; then each angle of `R'_t` is compared.
//!
//! Whether the Flock-of-Birds angles of the BU `.dat` files follow exactly this sign
//! convention cannot be checked without the data: it is the reading of OpenFace's scripts,
//! an assumption stated in docs/accuracy.md ("The paper's experiments"). A sign flip would
//! show in the Figure-2 plots as a mirrored curve.

use nalgebra::Matrix3;

use crate::model::rotation;

/// `S = diag(1, −1, −1)`: our camera frame (y up, z to the viewer) to OpenCV's (y down, z
/// forward).
fn flip() -> Matrix3<f64> {
    Matrix3::from_diagonal(&nalgebra::Vector3::new(1.0, -1.0, -1.0))
}

/// `Rx(pitch)·Ry(yaw)·Rz(roll)` (OpenFace's `Euler2Rot`), radians.
pub fn bu_rotation(pitch: f64, yaw: f64, roll: f64) -> Matrix3<f64> {
    let (sx, cx) = pitch.sin_cos();
    let (sy, cy) = yaw.sin_cos();
    let (sz, cz) = roll.sin_cos();
    let rx = Matrix3::new(1.0, 0.0, 0.0, 0.0, cx, -sx, 0.0, sx, cx);
    let ry = Matrix3::new(cy, 0.0, sy, 0.0, 1.0, 0.0, -sy, 0.0, cy);
    let rz = Matrix3::new(cz, -sz, 0.0, sz, cz, 0.0, 0.0, 0.0, 1.0);
    rx * ry * rz
}

/// `(pitch, yaw, roll)` of a rotation in the `Rx·Ry·Rz` order (OpenFace's `Rot2Euler`),
/// radians, yaw in [−π/2, π/2].
pub fn bu_euler(r: &Matrix3<f64>) -> [f64; 3] {
    // R = Rx(a)Ry(b)Rz(c): R02 = sin b, R12 = −sin a cos b, R22 = cos a cos b,
    // R01 = −cos b sin c, R00 = cos b cos c.
    let yaw = r[(0, 2)].clamp(-1.0, 1.0).asin();
    let pitch = (-r[(1, 2)]).atan2(r[(2, 2)]);
    let roll = (-r[(0, 1)]).atan2(r[(0, 0)]);
    [pitch, yaw, roll]
}

/// Our `(rx, ry, rz)` (radians) to BU `(pitch, yaw, roll)` (radians): `S·R·S`, decomposed.
pub fn ours_to_bu(rx: f64, ry: f64, rz: f64) -> [f64; 3] {
    let s = flip();
    bu_euler(&(s * rotation(rx, ry, rz) * s))
}

/// BU `(pitch, yaw, roll)` (radians) to our `(rx, ry, rz)` (radians).
pub fn bu_to_ours(pitch: f64, yaw: f64, roll: f64) -> [f64; 3] {
    let s = flip();
    crate::model::euler_from_rotation(&(s * bu_rotation(pitch, yaw, roll) * s))
}

/// BU angles (radians) of every rotation re-referenced to the first: `R_0ᵀ·R_t`.
/// Empty input gives an empty output.
pub fn rereference(angles: &[[f64; 3]]) -> Vec<[f64; 3]> {
    let Some(first) = angles.first() else {
        return Vec::new();
    };
    let r0t = bu_rotation(first[0], first[1], first[2]).transpose();
    angles
        .iter()
        .map(|a| bu_euler(&(r0t * bu_rotation(a[0], a[1], a[2]))))
        .collect()
}

/// OpenFace's fold of an estimated angle in degrees: above 90° subtract 180°, below −90°
/// add 180° (applied to the estimates only, as its script does).
pub fn fold_90(deg: f64) -> f64 {
    if deg > 90.0 {
        deg - 180.0
    } else if deg < -90.0 {
        deg + 180.0
    } else {
        deg
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const EPS: f64 = 1e-12;

    fn close(a: &[f64; 3], b: &[f64; 3], eps: f64) {
        for k in 0..3 {
            assert!((a[k] - b[k]).abs() <= eps, "{a:?} != {b:?}");
        }
    }

    fn d(v: f64) -> f64 {
        v.to_radians()
    }

    #[test]
    fn single_axes_by_hand() {
        // Pitch only: S·Rx(a)·S = Rx(a).
        close(&ours_to_bu(d(10.0), 0.0, 0.0), &[d(10.0), 0.0, 0.0], EPS);
        // Yaw only: S·Ry(b)·S = Ry(−b).
        close(&ours_to_bu(0.0, d(20.0), 0.0), &[0.0, d(-20.0), 0.0], EPS);
        // Roll only: S·Rz(c)·S = Rz(−c).
        close(&ours_to_bu(0.0, 0.0, d(-7.0)), &[0.0, 0.0, d(7.0)], EPS);
    }

    #[test]
    fn bu_rotation_by_hand() {
        // Rx(90°)·Ry(90°) sends x → (0, 1, 0)... written out: Ry(90°) x = −z,
        // Rx(90°)(−z) = (0, 1, 0).
        let r = bu_rotation(d(90.0), d(90.0), 0.0);
        let x = r * nalgebra::Vector3::x();
        assert!((x - nalgebra::Vector3::y()).norm() < EPS, "{x}");
        // Yaw 30°: R02 = sin 30° = 0.5.
        let r = bu_rotation(0.0, d(30.0), 0.0);
        assert!((r[(0, 2)] - 0.5).abs() < EPS);
        // Pitch 30°, yaw 0, roll 0: R12 = −sin 30°.
        let r = bu_rotation(d(30.0), 0.0, 0.0);
        assert!((r[(1, 2)] + 0.5).abs() < EPS);
    }

    #[test]
    fn combined_rotation_by_hand() {
        // Ours rx = 90°, ry = 90° (R = Ry(90°)·Rx(90°)) is, in BU's frame,
        // S·R·S = Ry(−90°)·Rx(90°). Its matrix, written out: columns Rx(90°) e_i rotated by
        // Ry(−90°): e_x → (0, 0, 1); e_y → Rx e_y = e_z → (−1, 0, 0); e_z → −e_y.
        let s = flip();
        let m = s * rotation(d(90.0), d(90.0), 0.0) * s;
        let want = Matrix3::new(0.0, -1.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0);
        assert!((m - want).norm() < 1e-12, "{m}");
        // A generic case: the conversion is not angle by angle.
        let ours = [d(20.0), d(30.0), d(10.0)];
        let bu = ours_to_bu(ours[0], ours[1], ours[2]);
        assert!((bu[0] - ours[0]).abs() > d(0.5), "{bu:?}");
        let back = bu_rotation(bu[0], bu[1], bu[2]);
        assert!((back - s * rotation(ours[0], ours[1], ours[2]) * s).norm() < 1e-12);
    }

    #[test]
    fn round_trips() {
        for &(a, b, c) in &[
            (0.1, -0.2, 0.3),
            (-0.6, 0.9, -1.2),
            (0.0, 1.4, 0.0),
            (1.0, -0.3, 2.5),
        ] {
            let bu = ours_to_bu(a, b, c);
            close(&bu_to_ours(bu[0], bu[1], bu[2]), &[a, b, c], 1e-9);
            let e = bu_euler(&bu_rotation(a, b, c));
            close(&e, &[a, b, c], 1e-9);
        }
    }

    #[test]
    fn rereferencing_by_hand() {
        // Yaw 10° then yaw 25°, same pitch and roll 0: relative yaw 0° and 15°.
        let r = rereference(&[[0.0, d(10.0), 0.0], [0.0, d(25.0), 0.0]]);
        close(&r[0], &[0.0, 0.0, 0.0], EPS);
        close(&r[1], &[0.0, d(15.0), 0.0], 1e-12);
        // First frame pitched 90°, second pitched 90° then rolled... R0 = Rx(90°),
        // R1 = Rx(90°)·Rz(30°): R0ᵀ·R1 = Rz(30°), roll 30°.
        let r = rereference(&[[d(90.0), 0.0, 0.0], [d(90.0), 0.0, d(30.0)]]);
        close(&r[1], &[0.0, 0.0, d(30.0)], 1e-12);
        // A constant offset disappears: every frame the same gives zeros.
        let a = [d(5.0), d(-40.0), d(12.0)];
        for v in rereference(&[a, a, a]) {
            close(&v, &[0.0; 3], 1e-12);
        }
        assert!(rereference(&[]).is_empty());
    }

    #[test]
    fn fold() {
        assert_eq!(fold_90(100.0), -80.0);
        assert_eq!(fold_90(-95.0), 85.0);
        assert_eq!(fold_90(90.0), 90.0);
        assert_eq!(fold_90(-3.0), -3.0);
    }
}
