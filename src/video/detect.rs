//! Face and eye detection with OpenCV's Haar cascades (Debian package `opencv-data`), for
//! the automatic initialisation ([`crate::fit::auto`]).
//!
//! The largest face is kept; eyes are searched in the upper 60 % of its box with a finer
//! scale step, and kept only when one is found in each half of the box (then the largest
//! of each half). Cascades are looked for in `FACETRACK_HAAR_DIR`, then
//! `/usr/share/opencv4/haarcascades`, then `/usr/share/opencv/haarcascades`.

use std::path::PathBuf;

use opencv::core::{Rect, Size, Vector};
use opencv::objdetect::CascadeClassifier;
use opencv::prelude::*;
use thiserror::Error;

use crate::fit::auto::Detection;
use crate::frame::FrameView;

/// The face cascade file.
pub const FACE_CASCADE: &str = "haarcascade_frontalface_default.xml";
/// The eye cascade file.
pub const EYE_CASCADE: &str = "haarcascade_eye.xml";

/// Two eye centres, image-left first, pixels.
type EyePair = [[f64; 2]; 2];

/// Errors of the detector.
#[derive(Debug, Error)]
pub enum DetectError {
    /// A cascade file is missing.
    #[error(
        "Haar cascade {name} not found in {}; install the Debian package opencv-data \
         (tools/setup does) or set FACETRACK_HAAR_DIR",
        looked.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
    )]
    Missing {
        /// The file name.
        name: &'static str,
        /// The folders looked in.
        looked: Vec<PathBuf>,
    },
    /// OpenCV failed.
    #[error("{what}: {message}")]
    OpenCv {
        /// What was being done.
        what: String,
        /// OpenCV's message.
        message: String,
    },
}

fn cv(what: &str) -> impl FnOnce(opencv::Error) -> DetectError + '_ {
    move |e| DetectError::OpenCv {
        what: what.to_string(),
        message: e.message,
    }
}

/// The folders cascades are looked for in, in order.
pub fn cascade_dirs() -> Vec<PathBuf> {
    let mut v = Vec::new();
    if let Some(d) = std::env::var_os("FACETRACK_HAAR_DIR") {
        v.push(PathBuf::from(d));
    }
    v.push(PathBuf::from("/usr/share/opencv4/haarcascades"));
    v.push(PathBuf::from("/usr/share/opencv/haarcascades"));
    v
}

fn load(name: &'static str) -> Result<CascadeClassifier, DetectError> {
    let dirs = cascade_dirs();
    let path = dirs
        .iter()
        .map(|d| d.join(name))
        .find(|p| p.is_file())
        .ok_or_else(|| DetectError::Missing {
            name,
            looked: dirs.clone(),
        })?;
    let shown = path.display().to_string();
    let c = CascadeClassifier::new(&shown).map_err(cv(&shown))?;
    if c.empty().map_err(cv(&shown))? {
        return Err(DetectError::OpenCv {
            what: shown,
            message: "the file is not a cascade OpenCV can read".into(),
        });
    }
    Ok(c)
}

/// A face-and-eyes detector.
pub struct FaceDetector {
    face: CascadeClassifier,
    eye: CascadeClassifier,
}

impl std::fmt::Debug for FaceDetector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FaceDetector").finish_non_exhaustive()
    }
}

impl FaceDetector {
    /// Loads the two cascades (see the module documentation for where).
    pub fn new() -> Result<Self, DetectError> {
        Ok(Self {
            face: load(FACE_CASCADE)?,
            eye: load(EYE_CASCADE)?,
        })
    }

    /// The face of a gray or BGR frame and its eyes; `None` when no face is seen.
    ///
    /// The image is searched upright, then turned by ±15° and ±30° (the frontal cascade
    /// misses heads rolled more than about 10°); the first face with both eyes wins (the
    /// largest at that angle), else the largest face seen upright, without eyes.
    pub fn detect(&mut self, frame: &FrameView<'_>) -> Result<Option<Detection>, DetectError> {
        let mut scratch = Vec::new();
        let mat = super::view_to_mat(frame, &mut scratch).map_err(cv("wrapping the frame"))?;
        let mut eq = Mat::default();
        if frame.format() == crate::frame::PixelFormat::Gray8 {
            opencv::imgproc::equalize_hist(&mat, &mut eq).map_err(cv("equalising"))?;
        } else {
            let mut gray = Mat::default();
            opencv::imgproc::cvt_color(&mat, &mut gray, opencv::imgproc::COLOR_BGR2GRAY, 0)
                .map_err(cv("converting to gray"))?;
            opencv::imgproc::equalize_hist(&gray, &mut eq).map_err(cv("equalising"))?;
        }
        let min_side = (frame.width().min(frame.height()) / 20).max(24) as i32;
        let centre = [
            (frame.width() as f64 - 1.0) / 2.0,
            (frame.height() as f64 - 1.0) / 2.0,
        ];
        let mut upright: Option<Detection> = None;
        for angle_deg in [0.0f64, -15.0, 15.0, -30.0, 30.0] {
            let turned;
            let img = if angle_deg == 0.0 {
                &eq
            } else {
                turned = rotate(&eq, angle_deg, centre)?;
                &turned
            };
            let found = self.faces_with_eyes(img, min_side)?;
            // Back to the frame: undo the turn.
            let back = |p: [f64; 2]| turn(p, -angle_deg, centre);
            let with_eyes = found
                .iter()
                .filter(|(_, e)| e.is_some())
                .max_by_key(|(r, _)| r.area());
            if let Some((r, Some([l, rr]))) = with_eyes {
                let c = back([
                    r.x as f64 + r.width as f64 / 2.0,
                    r.y as f64 + r.height as f64 / 2.0,
                ]);
                let (w, h) = (r.width as f64, r.height as f64);
                return Ok(Some(Detection {
                    face: [c[0] - w / 2.0, c[1] - h / 2.0, w, h],
                    eyes: Some([back(*l), back(*rr)]),
                }));
            }
            if angle_deg == 0.0 {
                upright = found
                    .iter()
                    .max_by_key(|(r, _)| r.area())
                    .map(|(r, _)| Detection {
                        face: [r.x as f64, r.y as f64, r.width as f64, r.height as f64],
                        eyes: None,
                    });
            }
        }
        Ok(upright)
    }

    /// Faces of `img` (a strict pass, then a finer, more permissive one) with their eye
    /// centres when one eye is found in each half of the upper 60 % of the box.
    fn faces_with_eyes(
        &mut self,
        img: &Mat,
        min_side: i32,
    ) -> Result<Vec<(Rect, Option<EyePair>)>, DetectError> {
        let mut faces = Vector::<Rect>::new();
        let (min, max) = (Size::new(min_side, min_side), Size::new(0, 0));
        for (scale, neighbours) in [(1.1, 4), (1.05, 3)] {
            self.face
                .detect_multi_scale(img, &mut faces, scale, neighbours, 0, min, max)
                .map_err(cv("detecting faces"))?;
            if !faces.is_empty() {
                break;
            }
        }
        let mut out = Vec::new();
        for face in faces.iter() {
            let upper = Rect::new(face.x, face.y, face.width, face.height * 6 / 10);
            let roi = Mat::roi(img, upper).map_err(cv("the eye region"))?;
            let mut eyes = Vector::<Rect>::new();
            let min_eye = (face.width / 10).max(8);
            self.eye
                .detect_multi_scale(
                    &roi,
                    &mut eyes,
                    1.05,
                    3,
                    0,
                    Size::new(min_eye, min_eye),
                    Size::new(face.width / 2, face.width / 2),
                )
                .map_err(cv("detecting eyes"))?;
            let half = face.width as f64 / 2.0;
            let best = |left: bool| {
                eyes.iter()
                    .filter(|r| ((r.x as f64 + r.width as f64 / 2.0) < half) == left)
                    .max_by_key(|r| r.area())
                    .map(|r| {
                        [
                            (upper.x + r.x) as f64 + r.width as f64 / 2.0,
                            (upper.y + r.y) as f64 + r.height as f64 / 2.0,
                        ]
                    })
            };
            out.push((face, best(true).zip(best(false)).map(|(l, r)| [l, r])));
        }
        Ok(out)
    }
}

/// `p` turned by `angle_deg` about `c`, in image coordinates (y down; positive angles
/// turn the picture counter-clockwise on screen, as OpenCV's rotation matrix does).
fn turn(p: [f64; 2], angle_deg: f64, c: [f64; 2]) -> [f64; 2] {
    let (s, co) = angle_deg.to_radians().sin_cos();
    let (dx, dy) = (p[0] - c[0], p[1] - c[1]);
    [c[0] + co * dx + s * dy, c[1] - s * dx + co * dy]
}

/// `img` turned by `angle_deg` about `c` (edges replicated), so that a point `p` of `img`
/// lands at [`turn`]`(p, angle_deg, c)`.
fn rotate(img: &Mat, angle_deg: f64, c: [f64; 2]) -> Result<Mat, DetectError> {
    let (s, co) = angle_deg.to_radians().sin_cos();
    let m = Mat::from_slice_2d(&[
        [co, s, c[0] - co * c[0] - s * c[1]],
        [-s, co, c[1] + s * c[0] - co * c[1]],
    ])
    .map_err(cv("the rotation"))?;
    let mut out = Mat::default();
    opencv::imgproc::warp_affine(
        img,
        &mut out,
        &m,
        img.size().map_err(cv("the image size"))?,
        opencv::imgproc::INTER_LINEAR,
        opencv::core::BORDER_REPLICATE,
        opencv::core::Scalar::default(),
    )
    .map_err(cv("turning the image"))?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::turn;

    #[test]
    fn turning_there_and_back_is_the_identity() {
        let c = [100.0, 50.0];
        let p = [130.0, 20.0];
        let q = turn(turn(p, 15.0, c), -15.0, c);
        assert!((q[0] - p[0]).abs() < 1e-9 && (q[1] - p[1]).abs() < 1e-9);
        // 90° counter-clockwise on screen: right of the centre goes up (smaller y).
        let r = turn([110.0, 50.0], 90.0, c);
        assert!(
            (r[0] - 100.0).abs() < 1e-9 && (r[1] - 40.0).abs() < 1e-9,
            "{r:?}"
        );
    }
}
