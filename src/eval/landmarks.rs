//! Scoring tracked meshes against a 68-point landmark reference
//! (`facetrack eval landmarks`): the accuracy measure for real video, where there is no
//! ground-truth state.
//!
//! # Reference files
//!
//! One row per frame, written by `tools/make-references` (MediaPipe face mesh or dlib,
//! `eval/ref/`):
//!
//! ```text
//! # facetrack landmark reference; image 640x360; mediapipe 0.10.21; ...
//! frame,x0,y0,x1,y1,...,x67,y67
//! 0,312.41,180.02,...
//! 1,,,,...
//! ```
//!
//! Lines starting with `#` before the header are comments; one of them may give the image
//! size as `image WIDTHxHEIGHT` (needed by [`floor_estimate`], which fits the model with
//! the camera of that size). Points are the 68 iBUG points (0-based, in iBUG order) in
//! pixels, pixel `(i, j)` centred at `(i, j)` as in [`crate::model::camera`]. A frame where
//! the landmarker found no face has all 136 fields empty (or `nan`); frame numbers
//! strictly increase.
//!
//! # The measure
//!
//! The **NME** of a frame is the mean, over the 46 pairs of
//! [`CORRESPONDENCES`], of the distance between the
//! estimate's point (the Candide vertex of the pair) and the reference's iBUG point,
//! divided by the reference's outer-eye-corner distance (iBUG points 36 and 45), in
//! percent. A frame is **scored** when the reference has a face there and the estimate a
//! finite, not-`lost` mesh. The report gives the mean, median, 90th percentile (nearest
//! rank: the ⌈0.9 n⌉-th smallest) and maximum over the scored frames, and counts the
//! frames where the reference has a face but the tracker is `lost` (or has no row), the
//! re-acquisitions (rows with status `reacquired`) and the reference frames with no face.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::fit::{fit_landmarks, FitError, FitOptions, CORRESPONDENCES};
use crate::io::pts::N_PTS;
use crate::io::states_csv::{StateRow, Status};
use crate::model::{Camera, FaceModel, N_VERTICES};

/// iBUG point of the subject's right outer eye corner (the image left).
pub const RIGHT_EYE_OUTER: usize = 36;
/// iBUG point of the subject's left outer eye corner (the image right).
pub const LEFT_EYE_OUTER: usize = 45;

/// One frame of a reference: its 68 points, or `None` where no face was found.
#[derive(Debug, Clone, PartialEq)]
pub struct RefFrame {
    /// Frame number (0-based, decoding order).
    pub frame: u64,
    /// The 68 iBUG points in pixels; `None`: no face on this frame.
    pub points: Option<Vec<[f64; 2]>>,
}

/// A landmark reference file, read by [`read_reference`].
#[derive(Debug, Clone, PartialEq)]
pub struct Reference {
    /// The file (or other source) name, for messages.
    pub source: String,
    /// Image size from an `image WIDTHxHEIGHT` comment, if there is one.
    pub image_size: Option<(usize, usize)>,
    /// The frames, by increasing frame number.
    pub frames: Vec<RefFrame>,
}

/// Errors reading a reference or scoring against it. Each names the file (and line) and
/// says what was expected.
#[derive(Debug, thiserror::Error)]
pub enum LandmarksError {
    /// The file could not be read.
    #[error("{}: cannot read the landmark reference: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// No header line.
    #[error(
        "{file}: no header line `frame,x0,y0,…,x67,y67`; a landmark reference is made by \
         tools/make-references (see docs/evaluation-real.md)"
    )]
    Empty {
        /// File name.
        file: String,
    },
    /// The header is not `frame,x0,y0,…,x67,y67`.
    #[error(
        "{file}:{line}: header column {index}: expected `{expected}`, found `{found}`; the \
         header of a landmark reference is `frame,x0,y0,…,x67,y67` (iBUG 68 points)"
    )]
    Header {
        /// File name.
        file: String,
        /// Line (1-based).
        line: usize,
        /// 0-based column.
        index: usize,
        /// Column name expected.
        expected: String,
        /// What is there (empty: the header ends early).
        found: String,
    },
    /// A row has the wrong number of fields.
    #[error(
        "{file}:{line}: expected {expected} comma-separated fields (frame and 68 x,y pairs), \
         found {got}"
    )]
    FieldCount {
        /// File name.
        file: String,
        /// Line (1-based).
        line: usize,
        /// 137.
        expected: usize,
        /// Fields found.
        got: usize,
    },
    /// A field does not parse.
    #[error("{file}:{line}: column `{column}`: expected {expected}, found `{value}`")]
    Field {
        /// File name.
        file: String,
        /// Line (1-based).
        line: usize,
        /// Column name.
        column: String,
        /// The field.
        value: String,
        /// What the column must hold.
        expected: &'static str,
    },
    /// Some points of a row are given and others empty.
    #[error(
        "{file}:{line}: frame {frame} has {given} of the 136 coordinates; a row has either \
         all 68 points or none (no face: all fields empty)"
    )]
    PartialFace {
        /// File name.
        file: String,
        /// Line (1-based).
        line: usize,
        /// Frame number.
        frame: u64,
        /// Coordinates given.
        given: usize,
    },
    /// The outer eye corners coincide: the frame cannot be normalised.
    #[error(
        "{file}:{line}: frame {frame}: the outer eye corners (points 36 and 45) are at the \
         same place; the row is not a 68-point iBUG markup of a face"
    )]
    Degenerate {
        /// File name.
        file: String,
        /// Line (1-based).
        line: usize,
        /// Frame number.
        frame: u64,
    },
    /// Frame numbers do not strictly increase.
    #[error("{file}:{line}: frame {frame} does not come after frame {previous}; frame numbers must strictly increase")]
    FrameOrder {
        /// File name.
        file: String,
        /// Line (1-based).
        line: usize,
        /// The frame.
        frame: u64,
        /// The frame of the row before.
        previous: u64,
    },
    /// An `image` comment that does not parse.
    #[error("{file}:{line}: `image {text}`: expected the image size as `image WIDTHxHEIGHT`, e.g. `image 640x360`")]
    ImageSize {
        /// File name.
        file: String,
        /// Line (1-based).
        line: usize,
        /// The text after `image`.
        text: String,
    },
    /// The model floor needs the image size, and the file does not give it.
    #[error(
        "{file}: no `# ... image WIDTHxHEIGHT` comment line, which the model floor needs \
         for its camera; remake the reference with tools/make-references"
    )]
    NoImageSize {
        /// File name.
        file: String,
    },
    /// The landmark fit of the model floor failed on a frame.
    #[error("{file}: frame {frame}: the model fit to the reference points failed: {source}")]
    Fit {
        /// File name.
        file: String,
        /// Frame.
        frame: u64,
        /// Why.
        #[source]
        source: FitError,
    },
    /// No reference frame with a face has an estimate row.
    #[error(
        "no frame is both in the reference {file} ({ref_frames} frames, {with_face} with a \
         face) and in the estimate ({est_frames} rows); check that both come from the same video"
    )]
    NoCommonFrames {
        /// The reference file.
        file: String,
        /// Reference rows.
        ref_frames: usize,
        /// Reference rows with a face.
        with_face: usize,
        /// Estimate rows.
        est_frames: usize,
    },
}

const N_FIELDS: usize = 1 + 2 * N_PTS;

fn column(index: usize) -> String {
    match index {
        0 => "frame".into(),
        i => format!("{}{}", if i % 2 == 1 { 'x' } else { 'y' }, (i - 1) / 2),
    }
}

/// Parses `image WxH` inside a comment line, if the comment has the word `image`.
fn image_size(
    comment: &str,
    file: &str,
    line: usize,
) -> Result<Option<(usize, usize)>, LandmarksError> {
    for part in comment.split(';') {
        let Some(text) = part.trim().strip_prefix("image ") else {
            continue;
        };
        let text = text.trim();
        let size = text
            .split_once('x')
            .and_then(|(w, h)| Some((w.parse::<usize>().ok()?, h.parse::<usize>().ok()?)))
            .filter(|&(w, h)| w > 0 && h > 0);
        return match size {
            Some(s) => Ok(Some(s)),
            None => Err(LandmarksError::ImageSize {
                file: file.into(),
                line,
                text: text.into(),
            }),
        };
    }
    Ok(None)
}

/// Parses the text of a reference file; `source` names it in errors. See the module doc
/// for the layout.
pub fn parse_reference(text: &str, source: &str) -> Result<Reference, LandmarksError> {
    let file = source.to_string();
    let mut image = None;
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim_end_matches('\r')));
    // Comments, then the header.
    let header = loop {
        match lines.next() {
            Some((n, l)) if l.trim_start().starts_with('#') => {
                if let Some(s) = image_size(l.trim_start().trim_start_matches('#'), &file, n)? {
                    image = Some(s);
                }
            }
            Some((_, l)) if l.trim().is_empty() => {}
            Some(h) => break h,
            None => return Err(LandmarksError::Empty { file }),
        }
    };
    let (hline, htext) = header;
    let names: Vec<&str> = htext.split(',').map(str::trim).collect();
    for index in 0..N_FIELDS.max(names.len()) {
        let expected = if index < N_FIELDS {
            column(index)
        } else {
            "the end of the line".into()
        };
        let found = names.get(index).copied().unwrap_or("");
        if index >= N_FIELDS || found != expected {
            return Err(LandmarksError::Header {
                file,
                line: hline,
                index,
                expected,
                found: found.into(),
            });
        }
    }
    let mut frames: Vec<RefFrame> = Vec::new();
    for (n, l) in lines {
        if l.trim().is_empty() {
            continue;
        }
        let fields: Vec<&str> = l.split(',').map(str::trim).collect();
        if fields.len() != N_FIELDS {
            return Err(LandmarksError::FieldCount {
                file,
                line: n,
                expected: N_FIELDS,
                got: fields.len(),
            });
        }
        let frame: u64 = fields[0].parse().map_err(|_| LandmarksError::Field {
            file: file.clone(),
            line: n,
            column: "frame".into(),
            value: fields[0].into(),
            expected: "a frame number (0, 1, 2, …)",
        })?;
        if let Some(prev) = frames.last() {
            if frame <= prev.frame {
                return Err(LandmarksError::FrameOrder {
                    file,
                    line: n,
                    frame,
                    previous: prev.frame,
                });
            }
        }
        let mut coords = Vec::with_capacity(2 * N_PTS);
        for (k, f) in fields[1..].iter().enumerate() {
            if f.is_empty() || f.eq_ignore_ascii_case("nan") {
                continue;
            }
            match f.parse::<f64>() {
                Ok(v) if v.is_finite() => coords.push(v),
                _ => {
                    return Err(LandmarksError::Field {
                        file,
                        line: n,
                        column: column(k + 1),
                        value: (*f).into(),
                        expected: "a finite number of pixels, or nothing where no face was found",
                    })
                }
            }
        }
        let points = match coords.len() {
            0 => None,
            c if c == 2 * N_PTS => {
                let p: Vec<[f64; 2]> = coords.chunks(2).map(|c| [c[0], c[1]]).collect();
                if eye_distance(&p) <= 0.0 {
                    return Err(LandmarksError::Degenerate {
                        file,
                        line: n,
                        frame,
                    });
                }
                Some(p)
            }
            given => {
                return Err(LandmarksError::PartialFace {
                    file,
                    line: n,
                    frame,
                    given,
                })
            }
        };
        frames.push(RefFrame { frame, points });
    }
    Ok(Reference {
        source: file,
        image_size: image,
        frames,
    })
}

/// Reads a reference file (see the module doc).
pub fn read_reference(path: &Path) -> Result<Reference, LandmarksError> {
    let text = std::fs::read_to_string(path).map_err(|source| LandmarksError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_reference(&text, &path.display().to_string())
}

fn eye_distance(p: &[[f64; 2]]) -> f64 {
    let [a, b] = [p[RIGHT_EYE_OUTER], p[LEFT_EYE_OUTER]];
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// One frame of the estimate being scored: 68 iBUG-indexed points (only those of
/// [`CORRESPONDENCES`] are read), or none.
#[derive(Debug, Clone, PartialEq)]
pub struct EstFrame {
    /// Frame number.
    pub frame: u64,
    /// Tracking status (`None` for an estimate that is itself a landmarker's output).
    pub status: Option<Status>,
    /// The points, `None` where the estimate has no face (a landmarker that found none).
    pub points: Option<Vec<[f64; 2]>>,
}

/// The 68 iBUG-indexed points of projected Candide vertices: vertex `v` at iBUG `i` for
/// each pair `(i, v)` of [`CORRESPONDENCES`], NaN elsewhere.
pub fn ibug_of_vertices(vertices: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let mut p = vec![[f64::NAN; 2]; N_PTS];
    for &(i, v) in &CORRESPONDENCES {
        p[i] = vertices[v];
    }
    p
}

/// The estimate of states.csv rows: each row's vertices at their iBUG points.
pub fn estimate_from_states(rows: &[StateRow]) -> Vec<EstFrame> {
    rows.iter()
        .map(|r| EstFrame {
            frame: r.frame,
            status: Some(r.status),
            points: (r.vertices.len() == N_VERTICES).then(|| ibug_of_vertices(&r.vertices)),
        })
        .collect()
}

/// Another reference as an estimate (to measure two landmarkers against each other).
pub fn estimate_from_reference(r: &Reference) -> Vec<EstFrame> {
    r.frames
        .iter()
        .map(|f| EstFrame {
            frame: f.frame,
            status: None,
            points: f.points.clone(),
        })
        .collect()
}

/// The model floor: on every reference frame with a face, [`fit_landmarks`] of pose, the
/// 14 shape units and the 9 animation parameters to the reference's own points (camera
/// of the reference's image size), its vertices as the estimate. What the Candide-3 model
/// can do at best through these pairs.
pub fn floor_estimate(model: &FaceModel, r: &Reference) -> Result<Vec<EstFrame>, LandmarksError> {
    let (w, h) = r.image_size.ok_or_else(|| LandmarksError::NoImageSize {
        file: r.source.clone(),
    })?;
    let camera = Camera::for_image(w, h);
    let opts = FitOptions {
        fit_animation: true,
        ..FitOptions::default()
    };
    let mut out = Vec::new();
    let mut proj = vec![[0.0; 2]; N_VERTICES];
    for f in &r.frames {
        let Some(pts) = &f.points else { continue };
        let fit =
            fit_landmarks(model, pts, &camera, &opts).map_err(|source| LandmarksError::Fit {
                file: r.source.clone(),
                frame: f.frame,
                source,
            })?;
        let gs = model.shape(&fit.shape_units);
        model.project(&gs, &fit.state, &camera, &mut proj);
        out.push(EstFrame {
            frame: f.frame,
            status: Some(Status::Tracked),
            points: Some(ibug_of_vertices(&proj)),
        });
    }
    Ok(out)
}

/// NME of one frame, in percent: the mean distance over the pairs of [`CORRESPONDENCES`]
/// between `est` and `reference` (both 68 iBUG-indexed points) over the reference's
/// outer-eye-corner distance. NaN if an estimate point is not finite.
pub fn frame_nme_pct(reference: &[[f64; 2]], est: &[[f64; 2]]) -> f64 {
    let sum: f64 = CORRESPONDENCES
        .iter()
        .map(|&(i, _)| (est[i][0] - reference[i][0]).hypot(est[i][1] - reference[i][1]))
        .sum();
    sum / CORRESPONDENCES.len() as f64 / eye_distance(reference) * 100.0
}

/// The NME of one scored frame.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FrameNme {
    /// Frame number.
    pub frame: u64,
    /// NME in percent of the outer-eye-corner distance.
    pub nme_pct: f64,
}

/// What [`score`] found. NMEs are in percent of the reference's outer-eye-corner distance;
/// NaN (`null` in JSON) when no frame was scored.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LandmarkReport {
    /// Rows of the reference.
    pub ref_frames: usize,
    /// Frames scored: the reference has a face, the estimate a finite mesh not `lost`.
    pub frames_scored: usize,
    /// Mean NME over the scored frames.
    pub nme_mean_pct: f64,
    /// Median NME.
    pub nme_median_pct: f64,
    /// 90th percentile (nearest rank).
    pub nme_p90_pct: f64,
    /// Largest NME.
    pub nme_max_pct: f64,
    /// Frames where the reference has a face and the estimate is `lost`, has no face, or
    /// has no row.
    pub lost_with_face: usize,
    /// Of those, the frames with no estimate row at all.
    pub missing_in_estimate: usize,
    /// Estimate rows (frames of the reference) with a non-finite point, not scored.
    pub non_finite: usize,
    /// Estimate rows with status `reacquired` (all rows, in the reference or not).
    pub reacquisitions: usize,
    /// Estimate rows with status `corrected`: the drift correction's landmarks disagreed
    /// with the tracked mesh and moved it (all rows).
    pub corrections: usize,
    /// Reference frames with no face.
    pub ref_no_face: usize,
    /// Pairs scored per frame ([`CORRESPONDENCES`]).
    pub n_pairs: usize,
    /// The NME of every scored frame, by frame.
    pub per_frame: Vec<FrameNme>,
}

/// Scores `est` against `reference` (see the module doc).
pub fn score(reference: &Reference, est: &[EstFrame]) -> Result<LandmarkReport, LandmarksError> {
    let by_frame: BTreeMap<u64, &EstFrame> = est.iter().map(|e| (e.frame, e)).collect();
    let mut per_frame = Vec::new();
    let (mut lost, mut missing, mut non_finite, mut no_face, mut common) = (0, 0, 0, 0, 0);
    for f in &reference.frames {
        let Some(rp) = &f.points else {
            no_face += 1;
            continue;
        };
        let Some(e) = by_frame.get(&f.frame) else {
            missing += 1;
            lost += 1;
            continue;
        };
        common += 1;
        let points = match &e.points {
            Some(p) if e.status != Some(Status::Lost) => p,
            _ => {
                lost += 1;
                continue;
            }
        };
        let nme = frame_nme_pct(rp, points);
        if nme.is_finite() {
            per_frame.push(FrameNme {
                frame: f.frame,
                nme_pct: nme,
            });
        } else {
            non_finite += 1;
        }
    }
    if common == 0 {
        return Err(LandmarksError::NoCommonFrames {
            file: reference.source.clone(),
            ref_frames: reference.frames.len(),
            with_face: reference.frames.len() - no_face,
            est_frames: est.len(),
        });
    }
    let mut sorted: Vec<f64> = per_frame.iter().map(|f| f.nme_pct).collect();
    sorted.sort_by(f64::total_cmp);
    let n = sorted.len();
    let rank = |q: f64| {
        if n == 0 {
            f64::NAN
        } else {
            sorted[((q * n as f64).ceil() as usize).clamp(1, n) - 1]
        }
    };
    let median = if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        sorted[n / 2]
    } else {
        (sorted[n / 2 - 1] + sorted[n / 2]) / 2.0
    };
    Ok(LandmarkReport {
        ref_frames: reference.frames.len(),
        frames_scored: n,
        nme_mean_pct: sorted.iter().sum::<f64>() / n as f64,
        nme_median_pct: median,
        nme_p90_pct: rank(0.9),
        nme_max_pct: rank(1.0),
        lost_with_face: lost,
        missing_in_estimate: missing,
        non_finite,
        reacquisitions: est
            .iter()
            .filter(|e| e.status == Some(Status::Reacquired))
            .count(),
        corrections: est
            .iter()
            .filter(|e| e.status == Some(Status::Corrected))
            .count(),
        ref_no_face: no_face,
        n_pairs: CORRESPONDENCES.len(),
        per_frame,
    })
}

/// One report as table lines (label, value), for [`format_reports`].
fn lines(r: &LandmarkReport) -> Vec<(String, String)> {
    let pct = |v: f64| format!("{v:.2}");
    vec![
        ("frames scored".into(), r.frames_scored.to_string()),
        ("NME mean (%)".into(), pct(r.nme_mean_pct)),
        ("NME median (%)".into(), pct(r.nme_median_pct)),
        ("NME p90 (%)".into(), pct(r.nme_p90_pct)),
        ("NME max (%)".into(), pct(r.nme_max_pct)),
        (
            "face in reference, lost".into(),
            r.lost_with_face.to_string(),
        ),
        (
            "  of which no row".into(),
            r.missing_in_estimate.to_string(),
        ),
        ("non-finite".into(), r.non_finite.to_string()),
        ("re-acquisitions".into(), r.reacquisitions.to_string()),
        ("landmark corrections".into(), r.corrections.to_string()),
        ("no face in reference".into(), r.ref_no_face.to_string()),
    ]
}

/// Reports side by side as a table with one column per `(title, report)`.
pub fn format_reports(columns: &[(&str, &LandmarkReport)]) -> String {
    const LABEL: usize = 28;
    const VALUE: usize = 14;
    let mut s = format!("{:<LABEL$}", "");
    for (t, _) in columns {
        let _ = write!(s, "{t:>VALUE$}");
    }
    s.push('\n');
    let cols: Vec<Vec<(String, String)>> = columns.iter().map(|(_, r)| lines(r)).collect();
    if let Some(first) = cols.first() {
        for (k, (label, _)) in first.iter().enumerate() {
            let _ = write!(s, "{label:<LABEL$}");
            for c in &cols {
                let _ = write!(s, "{:>VALUE$}", c[k].1);
            }
            s.push('\n');
        }
    }
    if let Some((_, r)) = columns.first() {
        let _ = writeln!(
            s,
            "(NME: mean distance over the {} iBUG-Candide pairs / outer-eye-corner distance)",
            r.n_pairs
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::N_STATE;

    fn model() -> FaceModel {
        FaceModel::load_default(None).expect("the Candide-3 model (../shared/models)")
    }

    /// A slightly turned, smiling head seen by the camera of a 640x360 image.
    fn known_state() -> ([f64; N_STATE], Vec<f64>) {
        let mut b = [0.0; N_STATE];
        b[0] = 4f64.to_radians();
        b[1] = -7f64.to_radians();
        b[2] = 2f64.to_radians();
        b[3] = 0.1;
        b[4] = -0.05;
        b[5] = 6.0;
        b[6 + 1] = 0.2;
        let mut su = vec![0.0; 14];
        su[0] = 0.3;
        (b, su)
    }

    fn projected(m: &FaceModel, b: &[f64; N_STATE], su: &[f64]) -> Vec<[f64; 2]> {
        let gs = m.shape(su);
        let mut proj = vec![[0.0; 2]; N_VERTICES];
        m.project(&gs, b, &Camera::for_image(640, 360), &mut proj);
        proj
    }

    /// A reference text with the given rows (`None`: no face).
    fn text(rows: &[(u64, Option<Vec<[f64; 2]>>)]) -> String {
        let mut s = String::from("# a test; image 640x360; made here\n");
        s += &(0..N_FIELDS).map(column).collect::<Vec<_>>().join(",");
        s.push('\n');
        for (f, p) in rows {
            s += &f.to_string();
            match p {
                Some(p) => p.iter().for_each(|q| s += &format!(",{},{}", q[0], q[1])),
                None => s += &",".repeat(2 * N_PTS),
            }
            s.push('\n');
        }
        s
    }

    /// Reference points of the Candide vertices; the iBUG points without a vertex sit
    /// on the first vertex (never read).
    fn ref_points(proj: &[[f64; 2]]) -> Vec<[f64; 2]> {
        let mut p = vec![proj[0]; N_PTS];
        for &(i, v) in &CORRESPONDENCES {
            p[i] = proj[v];
        }
        p
    }

    fn state_row(frame: u64, status: Status, vertices: Vec<[f64; 2]>) -> StateRow {
        StateRow {
            frame,
            status,
            state: [0.0; N_STATE],
            residuals: [0.0; 3],
            vertices,
        }
    }

    #[test]
    fn header_columns() {
        assert_eq!(column(0), "frame");
        assert_eq!(column(1), "x0");
        assert_eq!(column(2), "y0");
        assert_eq!(column(136), "y67");
    }

    #[test]
    fn projected_vertices_score_zero_and_a_shift_scores_its_size() {
        let m = model();
        let (b, su) = known_state();
        let proj = projected(&m, &b, &su);
        let rp = ref_points(&proj);
        let eye = (rp[36][0] - rp[45][0]).hypot(rp[36][1] - rp[45][1]);
        let r = parse_reference(
            &text(&[(0, Some(rp.clone())), (1, Some(rp)), (2, None)]),
            "r.csv",
        )
        .unwrap();
        assert_eq!(r.image_size, Some((640, 360)));
        // Frame 0 exact, frame 1 every vertex moved by (3, 4): 5 px.
        let moved: Vec<[f64; 2]> = proj.iter().map(|v| [v[0] + 3.0, v[1] + 4.0]).collect();
        let rows = vec![
            state_row(0, Status::Init, proj.clone()),
            state_row(1, Status::Tracked, moved),
            state_row(2, Status::Tracked, proj.clone()),
        ];
        let rep = score(&r, &estimate_from_states(&rows)).unwrap();
        assert_eq!(rep.frames_scored, 2);
        assert_eq!(
            rep.per_frame[0],
            FrameNme {
                frame: 0,
                nme_pct: 0.0
            }
        );
        let want = 5.0 / eye * 100.0;
        assert!(
            (rep.per_frame[1].nme_pct - want).abs() < 1e-9,
            "{:?}",
            rep.per_frame
        );
        assert!((rep.nme_mean_pct - want / 2.0).abs() < 1e-9);
        assert!((rep.nme_median_pct - want / 2.0).abs() < 1e-9);
        assert!((rep.nme_p90_pct - want).abs() < 1e-9);
        assert!((rep.nme_max_pct - want).abs() < 1e-9);
        assert_eq!(
            (rep.ref_no_face, rep.lost_with_face, rep.reacquisitions),
            (1, 0, 0)
        );
        assert_eq!(rep.n_pairs, 46);
        // One pair off by d: NME d / 46 / eye.
        let mut one = proj.clone();
        one[CORRESPONDENCES[7].1][1] += 2.3;
        let rep = score(
            &r,
            &estimate_from_states(&[state_row(0, Status::Init, one)]),
        )
        .unwrap();
        assert!((rep.nme_mean_pct - 2.3 / 46.0 / eye * 100.0).abs() < 1e-9);
    }

    #[test]
    fn lost_reacquired_missing_and_counts() {
        let m = model();
        let (b, su) = known_state();
        let proj = projected(&m, &b, &su);
        let rp = ref_points(&proj);
        let rows: Vec<_> = (0..6).map(|f| (f, (f != 4).then(|| rp.clone()))).collect();
        let r = parse_reference(&text(&rows), "r.csv").unwrap();
        let mut nan = proj.clone();
        nan[CORRESPONDENCES[0].1] = [f64::NAN; 2];
        let est = vec![
            state_row(0, Status::Init, proj.clone()),
            state_row(1, Status::Lost, proj.clone()),
            state_row(2, Status::Reacquired, proj.clone()),
            state_row(3, Status::Tracked, nan),
            state_row(4, Status::Lost, proj.clone()),
            // frame 5: no row
            state_row(9, Status::Reacquired, proj.clone()),
            state_row(10, Status::Corrected, proj.clone()),
        ];
        let rep = score(&r, &estimate_from_states(&est)).unwrap();
        assert_eq!(rep.frames_scored, 2); // 0 and 2
        assert_eq!(rep.lost_with_face, 2); // 1 and 5 (4 has no face in the reference)
        assert_eq!(rep.missing_in_estimate, 1);
        assert_eq!(rep.non_finite, 1);
        assert_eq!(rep.reacquisitions, 2);
        assert_eq!(rep.corrections, 1);
        assert_eq!(rep.ref_no_face, 1);
        assert_eq!(rep.ref_frames, 6);
        let t = format_reports(&[("tracker", &rep)]);
        assert!(
            t.contains("face in reference, lost") && t.contains("re-acquisitions"),
            "{t}"
        );
        // A landmarker as the estimate: its no-face frames count as lost (frame 1; 2, 3
        // and 5 have no row; 4 has no face in the reference).
        let other = parse_reference(&text(&[(0, Some(rp.clone())), (1, None)]), "o.csv").unwrap();
        let rep = score(&r, &estimate_from_reference(&other)).unwrap();
        assert_eq!(
            (
                rep.frames_scored,
                rep.lost_with_face,
                rep.missing_in_estimate
            ),
            (1, 4, 3)
        );
        assert_eq!(rep.nme_mean_pct, 0.0);
        // Nothing in common.
        let e = score(&r, &[]).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("no frame is both in the reference r.csv (6 frames, 5 with a face)"),
            "{e}"
        );
    }

    #[test]
    fn the_floor_of_a_model_face_is_near_zero() {
        let m = model();
        let (b, su) = known_state();
        let rp = ref_points(&projected(&m, &b, &su));
        let r = parse_reference(&text(&[(0, Some(rp)), (1, None)]), "r.csv").unwrap();
        let floor = floor_estimate(&m, &r).unwrap();
        assert_eq!(floor.len(), 1);
        let rep = score(&r, &floor).unwrap();
        assert_eq!(rep.frames_scored, 1);
        // The fit's priors keep it a little off the exact answer.
        assert!(rep.nme_mean_pct < 0.5, "floor {}", rep.nme_mean_pct);
        // Without an image size the floor has no camera.
        let no_size = Reference {
            image_size: None,
            ..r
        };
        let e = floor_estimate(&m, &no_size).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("r.csv: no `# ... image WIDTHxHEIGHT`"),
            "{e}"
        );
    }

    fn err(text: &str) -> String {
        parse_reference(text, "r.csv").unwrap_err().to_string()
    }

    #[test]
    fn bad_files_name_the_line() {
        let good = text(&[(0, Some(vec![[1.0, 2.0]; N_PTS])), (1, None)]);
        // The test rows have both eyes at one place.
        assert!(
            err(&good).starts_with("r.csv:3: frame 0: the outer eye corners"),
            "{}",
            err(&good)
        );
        let mut pts = vec![[1.0, 2.0]; N_PTS];
        pts[45] = [50.0, 2.0];
        let good = text(&[(0, Some(pts.clone())), (3, None)]);
        let r = parse_reference(&good, "r.csv").unwrap();
        assert_eq!(r.frames.len(), 2);
        assert_eq!(
            r.frames[1],
            RefFrame {
                frame: 3,
                points: None
            }
        );

        assert!(err("").starts_with("r.csv: no header line"));
        assert!(err("# only a comment\n").starts_with("r.csv: no header line"));
        let e = err(&good.replace(",x3,", ",x4,"));
        assert!(
            e.starts_with("r.csv:2: header column 7: expected `x3`, found `x4`"),
            "{e}"
        );
        let e = err(&good.replace(",y67\n", ",y67,extra\n"));
        assert!(
            e.contains("header column 137: expected `the end of the line`"),
            "{e}"
        );
        let e = err(&good.replace("image 640x360", "image 640by360"));
        assert!(
            e.starts_with("r.csv:1: `image 640by360`: expected the image size"),
            "{e}"
        );
        let row3 = format!("3{}", ",".repeat(2 * N_PTS));
        let e = err(&good.replace(&row3, "3,,"));
        assert!(
            e.starts_with("r.csv:4: expected 137 comma-separated fields"),
            "{e}"
        );
        let e = err(&good.replace(&row3, &format!("x{}", ",".repeat(2 * N_PTS))));
        assert!(
            e.starts_with("r.csv:4: column `frame`: expected a frame number"),
            "{e}"
        );
        let e = err(&good.replace(&row3, &format!("0{}", ",".repeat(2 * N_PTS))));
        assert!(
            e.starts_with("r.csv:4: frame 0 does not come after frame 0"),
            "{e}"
        );
        let e = err(&good.replace(&row3, &format!("3,7{}", ",".repeat(2 * N_PTS - 1))));
        assert!(
            e.starts_with("r.csv:4: frame 3 has 1 of the 136 coordinates"),
            "{e}"
        );
        let e = err(&good.replace("0,1,2,", "0,1,two,"));
        assert!(
            e.starts_with("r.csv:3: column `y0`: expected a finite number"),
            "{e}"
        );
        let e = err(&good.replace("0,1,2,", "0,1,inf,"));
        assert!(e.contains("column `y0`"), "{e}");
        let e = read_reference(Path::new("/nonexistent/r.csv"))
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("/nonexistent/r.csv: cannot read the landmark reference"),
            "{e}"
        );
    }
}
