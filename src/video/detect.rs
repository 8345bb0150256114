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

/// The face cascade file: `alt2` rather than `default`, which on Megamind.avi's second
/// shot finds a box on the hair above the face (with two "eyes" in the hair) and not the
/// face itself; `alt2` finds the face there and matches `default` on the other clips and
/// stills (`tests/reacquire.rs` checks where the acquired face is).
pub const FACE_CASCADE: &str = "haarcascade_frontalface_alt2.xml";
/// The eye cascade file.
pub const EYE_CASCADE: &str = "haarcascade_eye.xml";

/// Faces wider than this (pixels) are scaled down to it for the eye search.
const EYE_FACE_WIDTH: f64 = 160.0;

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
    super::quiet_opencv();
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

    /// The face of a gray or BGR frame and its eyes; `None` when no face is seen
    /// ([`DetectOptions::default`], the thorough search of the initialisation).
    pub fn detect(&mut self, frame: &FrameView<'_>) -> Result<Option<Detection>, DetectError> {
        self.detect_with(frame, &DetectOptions::default())
    }

    /// [`FaceDetector::detect`] with explicit options.
    ///
    /// Faces are searched on the frame scaled down so that its longer side is at most
    /// [`DetectOptions::search_side`] pixels, upright, then turned by each of
    /// [`DetectOptions::angles`] (the frontal cascade misses heads rolled more than about
    /// 10°); eyes are searched in each face's box at full resolution, the face scaled
    /// down to at most 160 px wide. The first face with
    /// both eyes wins (the largest at that angle), else, unless
    /// [`DetectOptions::require_eyes`], the largest face seen upright, without eyes.
    pub fn detect_with(
        &mut self,
        frame: &FrameView<'_>,
        opts: &DetectOptions,
    ) -> Result<Option<Detection>, DetectError> {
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
        let long = frame.width().max(frame.height()) as f64;
        let scale = (opts.search_side.max(64) as f64 / long).min(1.0);
        let scaled;
        let small: &Mat = if scale < 1.0 {
            let mut s = Mat::default();
            opencv::imgproc::resize(
                &eq,
                &mut s,
                Size::new(0, 0),
                scale,
                scale,
                opencv::imgproc::INTER_AREA,
            )
            .map_err(cv("scaling the frame down"))?;
            scaled = s;
            &scaled
        } else {
            &eq
        };
        let min_side = ((frame.width().min(frame.height()) as f64 / 20.0 * scale) as i32).max(24);
        let centre = [
            (frame.width() as f64 - 1.0) / 2.0,
            (frame.height() as f64 - 1.0) / 2.0,
        ];
        let mut upright: Option<Detection> = None;
        let angles = std::iter::once(0.0).chain(opts.angles.iter().copied().filter(|a| *a != 0.0));
        for angle_deg in angles {
            let (img, img_small);
            let (full, search) = if angle_deg == 0.0 {
                (&eq, small)
            } else {
                img = rotate(&eq, angle_deg, centre)?;
                if scale < 1.0 {
                    let c_small = [centre[0] * scale, centre[1] * scale];
                    img_small = rotate(small, angle_deg, c_small)?;
                    (&img, &img_small)
                } else {
                    (&img, &img)
                }
            };
            let found = self.faces_with_eyes(search, full, scale, min_side, opts.fine_pass)?;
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
            if angle_deg == 0.0 && !opts.require_eyes {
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

    /// Faces of `search` (`full` scaled by `scale`; a strict pass, then, with
    /// `fine_pass`, a finer, more permissive one), in `full`'s pixels, with their eye
    /// centres (searched in `full`) when one eye is found in each half of the upper 60 %
    /// of the box.
    fn faces_with_eyes(
        &mut self,
        search: &Mat,
        full: &Mat,
        scale: f64,
        min_side: i32,
        fine_pass: bool,
    ) -> Result<Vec<(Rect, Option<EyePair>)>, DetectError> {
        let mut faces = Vector::<Rect>::new();
        let (min, max) = (Size::new(min_side, min_side), Size::new(0, 0));
        let passes: &[(f64, i32)] = if fine_pass {
            &[(1.1, 4), (1.05, 3)]
        } else {
            &[(1.1, 4)]
        };
        for &(step, neighbours) in passes {
            self.face
                .detect_multi_scale(search, &mut faces, step, neighbours, 0, min, max)
                .map_err(cv("detecting faces"))?;
            if !faces.is_empty() {
                break;
            }
        }
        let (fw, fh) = (full.cols(), full.rows());
        let mut out = Vec::new();
        for small in faces.iter() {
            // The box in full-resolution pixels, clipped to the image.
            let x = ((small.x as f64 / scale).round() as i32).clamp(0, fw - 1);
            let y = ((small.y as f64 / scale).round() as i32).clamp(0, fh - 1);
            let w = ((small.width as f64 / scale).round() as i32).min(fw - x);
            let h = ((small.height as f64 / scale).round() as i32).min(fh - y);
            let face = Rect::new(x, y, w, h);
            if w < 8 || h < 8 {
                continue;
            }
            let upper = Rect::new(face.x, face.y, face.width, face.height * 6 / 10);
            let roi = Mat::roi(full, upper).map_err(cv("the eye region"))?;
            // Eyes are searched with the face scaled down to at most EYE_FACE_WIDTH
            // pixels: the cascade's cost grows with the square of the face size, its
            // precision does not.
            let k = (EYE_FACE_WIDTH / face.width as f64).min(1.0);
            let region = if k < 1.0 {
                let mut r = Mat::default();
                opencv::imgproc::resize(
                    &roi,
                    &mut r,
                    Size::new(0, 0),
                    k,
                    k,
                    opencv::imgproc::INTER_AREA,
                )
                .map_err(cv("scaling the eye region"))?;
                r
            } else {
                roi.try_clone().map_err(cv("the eye region"))?
            };
            let fw_k = (face.width as f64 * k).round() as i32;
            let mut eyes = Vector::<Rect>::new();
            let min_eye = (fw_k / 10).max(8);
            self.eye
                .detect_multi_scale(
                    &region,
                    &mut eyes,
                    1.05,
                    3,
                    0,
                    Size::new(min_eye, min_eye),
                    Size::new(fw_k / 2, fw_k / 2),
                )
                .map_err(cv("detecting eyes"))?;
            let half = fw_k as f64 / 2.0;
            let best = |left: bool| {
                eyes.iter()
                    .filter(|r| ((r.x as f64 + r.width as f64 / 2.0) < half) == left)
                    .max_by_key(|r| r.area())
                    .map(|r| {
                        [
                            upper.x as f64 + (r.x as f64 + r.width as f64 / 2.0) / k,
                            upper.y as f64 + (r.y as f64 + r.height as f64 / 2.0) / k,
                        ]
                    })
            };
            out.push((face, best(true).zip(best(false)).map(|(l, r)| [l, r])));
        }
        Ok(out)
    }
}

/// How [`FaceDetector::detect_with`] searches.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectOptions {
    /// Faces are searched on the frame scaled down to this longer side, pixels (eyes at
    /// full resolution). Default 640.
    pub search_side: usize,
    /// Roll angles, degrees, tried in this order after the upright search when no face
    /// with both eyes was found. Default −15, 15, −30, 30.
    pub angles: Vec<f64>,
    /// A second, finer and more permissive face pass when the first finds nothing.
    /// Default on.
    pub fine_pass: bool,
    /// Only a face with both eyes counts (the re-acquisition's rule: a face without eyes
    /// is too often a pattern). Default off.
    pub require_eyes: bool,
}

impl Default for DetectOptions {
    fn default() -> Self {
        Self {
            search_side: 640,
            angles: vec![-15.0, 15.0, -30.0, 30.0],
            fine_pass: true,
            require_eyes: false,
        }
    }
}

impl DetectOptions {
    /// The search of the re-acquisition after a loss, run on the frames the session's
    /// search schedule names until a face is found: a coarser image (longer side 480), upright and ±15°, one pass, both eyes
    /// required.
    pub fn reacquire() -> Self {
        Self {
            search_side: 480,
            angles: vec![-15.0, 15.0],
            fine_pass: false,
            require_eyes: true,
        }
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
