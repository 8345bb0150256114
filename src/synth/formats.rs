//! The fixture formats of `facetrack synth --format`: a synthetic sequence written the
//! way the two evaluation data sets are, so that `facetrack eval bu` and `facetrack eval
//! talking-face` can be run (and tested) on sequences with a known answer.
//!
//! - [`SynthFormat::Bu`]: `NAME.avi` (Motion JPEG) and `NAME.dat` in the column layout of
//!   [`crate::eval::bu`] (first row a copy of frame 0, which the scorer skips; then one
//!   row per frame), rotations converted to the BU convention
//!   ([`crate::eval::euler`]), translations in the OpenCV camera frame times
//!   [`BU_INCHES_PER_UNIT`].
//! - [`SynthFormat::TalkingFace`]: `franck_NNNNN.jpg` and `franck_NNNNN.pts` (FGNet
//!   point order, [`crate::eval::talking_face`]): each annotated point is the projection
//!   of its Candide vertex (exact for the scored points, interpolated for the others).
//!
//! Both also write `gt.csv` (the true states, [`crate::io::states_csv`]) so that the
//! animation-parameter errors of `--pose-noise` can be reported.

use crate::io::pts::PTS_ORIGIN;

/// Inches per Candide model unit in the fixtures' `.dat` translations (the neutral
/// Candide face is 1.22 units between the temples, about 5.5 inches on an adult): only
/// a plausible scale, since the translations are not scored.
pub const BU_INCHES_PER_UNIT: f64 = 4.5;

/// Output layout of `facetrack synth`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SynthFormat {
    /// `video.avi` (FFV1), `gt.csv`, `init.ron`.
    Native,
    /// BU head-pose layout.
    Bu,
    /// FGNet talking-face layout.
    TalkingFace,
}

impl SynthFormat {
    /// `native`, `bu` or `talking-face`.
    pub fn parse(s: &str) -> Result<Self, String> {
        match s {
            "native" => Ok(Self::Native),
            "bu" => Ok(Self::Bu),
            "talking-face" => Ok(Self::TalkingFace),
            _ => Err(format!(
                "unknown format `{s}`; valid formats are: native, bu, talking-face"
            )),
        }
    }
}

/// The text of a 68-point `.pts` file for 0-based pixel points (1-based in the file, as
/// [`crate::io::pts`] reads it).
pub fn format_pts(points: &[[f64; 2]]) -> String {
    let mut s = format!("version: 1\nn_points: {}\n{{\n", points.len());
    for p in points {
        s += &format!("{:.4} {:.4}\n", p[0] + PTS_ORIGIN, p[1] + PTS_ORIGIN);
    }
    s + "}\n"
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pts_text_reads_back() {
        let pts: Vec<[f64; 2]> = (0..68).map(|i| [i as f64 + 0.25, 2.0 * i as f64]).collect();
        let back = crate::io::pts::parse_pts(&format_pts(&pts), "x.pts").unwrap();
        assert_eq!(back, pts);
        assert_eq!(SynthFormat::parse("bu"), Ok(SynthFormat::Bu));
        assert!(SynthFormat::parse("x")
            .unwrap_err()
            .contains("native, bu, talking-face"));
    }
}
