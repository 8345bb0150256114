//! The FGNet talking-face video: its 68-point annotations, their relation to the iBUG
//! 68-point order of [`crate::fit`], and the paper's point metric.
//!
//! # Files
//!
//! Frames `franck_NNNNN.jpg` with `franck_NNNNN.pts` beside them, in the menpo `.pts`
//! layout (`version: 1`, `n_points: 68`, `{`, 68 lines `x y`, `}`), read by
//! [`crate::io::pts`] (which takes the coordinates as 1-based, like the iBUG files).
//!
//! # Point numbering: FGNet is not iBUG
//!
//! The talking face was annotated with Manchester's 68-point AAM markup, the XM2VTS
//! layout (as in Stasm's landmark table), **not** the iBUG/300-W order that
//! [`crate::fit::CORRESPONDENCES`] uses: 15 jaw points (0 = temple on the image left,
//! 7 = chin, 14 = temple on the image right); brows 15–20 (image right: outer, outer
//! top, inner top, inner, then two lower points) and 21–26 (image left, same order);
//! eyes 27–31 (image left: outer, top, inner, bottom, pupil) and 32–36 (image right);
//! nose 37–47 (sides from the top left round the base, nostrils 46, 47) and the tip 67;
//! mouth 48–59 (outer lip as iBUG 48–59), 60–66 inner lip (61 top of the lower lip,
//! 66 bottom of the upper lip).
//!
//! - [`FGNET_TO_IBUG`]: the FGNet points that are the same facial point as an iBUG
//!   point which has a Candide vertex. These (31 points) are the points scored: FGNet
//!   point → iBUG point → Candide vertex ([`scored_points`]). The paper used 52 points
//!   "closer to the corresponding Candide model points"; its list is not published.
//! - [`IBUG_FROM_FGNET`]: all 68 iBUG points from FGNet ones (means where there is no
//!   exact equivalent), to initialise through the landmark fit.
//! - [`FGNET_FROM_IBUG`]: the converse, to write fixtures in the FGNet order.
//!
//! Evidence for the layout: Stasm's XM2VTS table (names and order above, "left/right
//! with respect to the viewer"), and an independent published MUCT (XM2VTS-numbered)
//! mapping to a 3D face model that names 27 and 32 the right and left outer eye corners,
//! 48 and 54 the right and left mouth corners and 67 the nose tip (the subject's right
//! being the image left), as assumed here. The brows' order (image right first) rests on
//! Stasm's table alone.
//!
//! Because the layout is read from documentation, not checked on the data, the reader
//! checks the first frame's geometry ([`check_layout`]): the points assumed on the image
//! left must be left of their partners (eye corners, mouth corners, temples, brows); a
//! mirrored or different markup is an error naming the file and the pair.
//!
//! # Metric (the paper's §5, Figure 4)
//!
//! For each frame, the distances between the annotated and estimated image positions of
//! the scored points; the frame's *population standard deviation* of them (over the
//! points); its mean over frames (the paper's number), and for each point the mean and
//! population standard deviation of its distance over the frames (the paper's per-point
//! figure).

use std::path::Path;

use thiserror::Error;

use crate::fit::CORRESPONDENCES;
use crate::io::pts::N_PTS;

/// FGNet point → iBUG point, for the points that are the same facial point (see the
/// module doc) and that the fit pairs with a Candide vertex.
pub const FGNET_TO_IBUG: [(usize, usize); 31] = [
    // jaw: temples, the mouth line, either side of the chin, the chin
    (0, 0),
    (3, 4),
    (6, 7),
    (7, 8),
    (8, 9),
    (11, 12),
    (14, 16),
    // brows: outer and inner ends
    (21, 17),
    (24, 21),
    (18, 22),
    (15, 26),
    // nose: tip, base
    (67, 30),
    (39, 31),
    (40, 32),
    (41, 33),
    (42, 34),
    (43, 35),
    // eye corners
    (27, 36),
    (29, 39),
    (34, 42),
    (32, 45),
    // mouth: outer lip, inner lip centres
    (48, 48),
    (49, 49),
    (51, 51),
    (53, 53),
    (54, 54),
    (55, 55),
    (57, 57),
    (59, 59),
    (66, 62),
    (61, 66),
];

/// iBUG point `i` ≈ the mean of FGNet points `IBUG_FROM_FGNET[i]` (one point where
/// [`FGNET_TO_IBUG`] pairs them; interpolations otherwise).
pub const IBUG_FROM_FGNET: [&[usize]; N_PTS] = [
    // jaw 0..=16 from FGNet 0..=14
    &[0],
    &[1],
    &[2],
    &[2, 3],
    &[3],
    &[4],
    &[5],
    &[6],
    &[7],
    &[8],
    &[9],
    &[10],
    &[11],
    &[11, 12],
    &[12],
    &[13],
    &[14],
    // brows 17..=26
    &[21],
    &[22],
    &[22, 23],
    &[23],
    &[24],
    &[18],
    &[17],
    &[16, 17],
    &[16],
    &[15],
    // nose 27..=35
    &[37, 45],
    &[38, 44],
    &[38, 44, 67],
    &[67],
    &[39],
    &[40],
    &[41],
    &[42],
    &[43],
    // eyes 36..=47
    &[27],
    &[27, 28, 28],
    &[28, 28, 29],
    &[29],
    &[29, 30, 30],
    &[27, 30, 30],
    &[34],
    &[34, 33, 33],
    &[33, 33, 32],
    &[32],
    &[32, 35, 35],
    &[34, 35, 35],
    // mouth 48..=59: the same outer lip
    &[48],
    &[49],
    &[50],
    &[51],
    &[52],
    &[53],
    &[54],
    &[55],
    &[56],
    &[57],
    &[58],
    &[59],
    // inner lip 60..=67
    &[48, 48, 66],
    &[48, 66],
    &[66],
    &[54, 66],
    &[54, 54, 66],
    &[54, 61],
    &[61],
    &[48, 61],
];

/// FGNet point `k` ≈ the mean of iBUG points `FGNET_FROM_IBUG[k]` (the converse of
/// [`IBUG_FROM_FGNET`], to write fixtures; exact for the pairs of [`FGNET_TO_IBUG`]).
pub const FGNET_FROM_IBUG: [&[usize]; N_PTS] = [
    // jaw 0..=14
    &[0],
    &[1],
    &[2],
    &[4],
    &[5],
    &[6],
    &[7],
    &[8],
    &[9],
    &[10],
    &[11],
    &[12],
    &[14],
    &[15],
    &[16],
    // brow on the image right 15..=20: outer, outer top, inner top, inner, lower two
    &[26],
    &[25],
    &[23],
    &[22],
    &[22, 23, 24],
    &[24, 25, 26],
    // brow on the image left 21..=26
    &[17],
    &[18],
    &[20],
    &[21],
    &[19, 20, 21],
    &[17, 18, 19],
    // eye on the image left 27..=31: outer, top, inner, bottom, pupil
    &[36],
    &[37, 38],
    &[39],
    &[40, 41],
    &[37, 38, 40, 41],
    // eye on the image right 32..=36
    &[45],
    &[43, 44],
    &[42],
    &[46, 47],
    &[43, 44, 46, 47],
    // nose 37..=47
    &[27, 39],
    &[28, 31],
    &[31],
    &[32],
    &[33],
    &[34],
    &[35],
    &[28, 35],
    &[27, 42],
    &[31, 32],
    &[34, 35],
    // mouth 48..=59
    &[48],
    &[49],
    &[50],
    &[51],
    &[52],
    &[53],
    &[54],
    &[55],
    &[56],
    &[57],
    &[58],
    &[59],
    // inner lip 60..=66
    &[60, 67],
    &[66],
    &[65, 66],
    &[64, 65],
    &[63, 64],
    &[62, 63],
    &[62],
    // nose tip
    &[30],
];

/// The scored points: `(FGNet point, Candide vertex)` for every pair of
/// [`FGNET_TO_IBUG`], through [`CORRESPONDENCES`].
pub fn scored_points() -> Vec<(usize, usize)> {
    FGNET_TO_IBUG
        .iter()
        .filter_map(|&(f, i)| {
            CORRESPONDENCES
                .iter()
                .find(|&&(ci, _)| ci == i)
                .map(|&(_, v)| (f, v))
        })
        .collect()
}

fn mean_of(pts: &[[f64; 2]], idx: &[usize]) -> [f64; 2] {
    let n = idx.len() as f64;
    let s = idx
        .iter()
        .fold([0.0, 0.0], |a, &k| [a[0] + pts[k][0], a[1] + pts[k][1]]);
    [s[0] / n, s[1] / n]
}

/// FGNet-ordered points to the iBUG order ([`IBUG_FROM_FGNET`]).
pub fn fgnet_to_ibug(fgnet: &[[f64; 2]]) -> Vec<[f64; 2]> {
    IBUG_FROM_FGNET
        .iter()
        .map(|idx| mean_of(fgnet, idx))
        .collect()
}

/// iBUG-ordered points to the FGNet order ([`FGNET_FROM_IBUG`]).
pub fn ibug_to_fgnet(ibug: &[[f64; 2]]) -> Vec<[f64; 2]> {
    FGNET_FROM_IBUG
        .iter()
        .map(|idx| mean_of(ibug, idx))
        .collect()
}

/// Errors of the talking-face metric.
#[derive(Debug, Error, PartialEq)]
pub enum TalkingFaceError {
    /// The annotation does not have the assumed layout.
    #[error(
        "{file}: FGNet point {left} should be left of point {right} in the image ({what}), \
         but x = {left_x:.1} ≥ {right_x:.1}: the annotation is mirrored or not the FGNet \
         talking-face (XM2VTS) 68-point markup this evaluation assumes; see \
         facetrack::eval::talking_face"
    )]
    Layout {
        /// The `.pts` file.
        file: String,
        /// Which pair.
        what: &'static str,
        /// The point assumed on the image left.
        left: usize,
        /// Its partner.
        right: usize,
        /// x of `left`.
        left_x: f64,
        /// x of `right`.
        right_x: f64,
    },
    /// A frame has the wrong number of points.
    #[error("frame {frame}: {got} points, expected {expected}")]
    PointCount {
        /// Frame position.
        frame: usize,
        /// Found.
        got: usize,
        /// Expected.
        expected: usize,
    },
    /// Nothing to compare.
    #[error("no frame to compare")]
    NoFrames,
}

/// Checks that FGNet-ordered points `pts` (of `file`) have the assumed left/right layout.
pub fn check_layout(pts: &[[f64; 2]], file: &Path) -> Result<(), TalkingFaceError> {
    if pts.len() != N_PTS {
        return Err(TalkingFaceError::PointCount {
            frame: 0,
            got: pts.len(),
            expected: N_PTS,
        });
    }
    for (what, left, right) in [
        ("temples", 0, 14),
        ("outer eye corners", 27, 32),
        ("inner eye corners", 29, 34),
        ("mouth corners", 48, 54),
        ("outer brow ends", 21, 15),
    ] {
        if pts[left][0] >= pts[right][0] {
            return Err(TalkingFaceError::Layout {
                file: file.display().to_string(),
                what,
                left,
                right,
                left_x: pts[left][0],
                right_x: pts[right][0],
            });
        }
    }
    Ok(())
}

/// The point metric of a sequence.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PointReport {
    /// Frames compared.
    pub frames: usize,
    /// FGNet index of each scored point, in order.
    pub fgnet_points: Vec<usize>,
    /// Candide vertex of each scored point.
    pub vertices: Vec<usize>,
    /// Per frame: population standard deviation of the point distances, pixels
    /// (the paper's Figure 4).
    pub frame_std_px: Vec<f64>,
    /// Per frame: mean point distance, pixels.
    pub frame_mean_px: Vec<f64>,
    /// Mean over frames of `frame_std_px` (the paper's number).
    pub mean_std_px: f64,
    /// Mean over frames of `frame_mean_px`.
    pub mean_distance_px: f64,
    /// Per point: mean distance over the frames, pixels.
    pub point_mean_px: Vec<f64>,
    /// Per point: population standard deviation of its distance over the frames, pixels
    /// (the paper's per-point figure).
    pub point_std_px: Vec<f64>,
}

fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    (
        m,
        (v.iter().map(|d| (d - m).powi(2)).sum::<f64>() / n).sqrt(),
    )
}

/// The metric for annotated FGNet points `gt[t]` (68 per frame) against the estimated
/// Candide vertex positions `est[t]` of the same frames, over `points` (`(FGNet point,
/// vertex)`, e.g. [`scored_points`]).
pub fn point_metric(
    gt: &[Vec<[f64; 2]>],
    est: &[Vec<[f64; 2]>],
    points: &[(usize, usize)],
) -> Result<PointReport, TalkingFaceError> {
    let n = gt.len().min(est.len());
    if n == 0 || points.is_empty() {
        return Err(TalkingFaceError::NoFrames);
    }
    let mut per_point: Vec<Vec<f64>> = vec![Vec::with_capacity(n); points.len()];
    let (mut frame_std, mut frame_mean) = (Vec::with_capacity(n), Vec::with_capacity(n));
    for t in 0..n {
        if gt[t].len() != N_PTS {
            return Err(TalkingFaceError::PointCount {
                frame: t,
                got: gt[t].len(),
                expected: N_PTS,
            });
        }
        let max_v = points.iter().map(|p| p.1).max().unwrap_or(0);
        if est[t].len() <= max_v {
            return Err(TalkingFaceError::PointCount {
                frame: t,
                got: est[t].len(),
                expected: max_v + 1,
            });
        }
        let d: Vec<f64> = points
            .iter()
            .map(|&(f, v)| (gt[t][f][0] - est[t][v][0]).hypot(gt[t][f][1] - est[t][v][1]))
            .collect();
        for (k, dk) in d.iter().enumerate() {
            per_point[k].push(*dk);
        }
        let (m, s) = mean_std(&d);
        frame_mean.push(m);
        frame_std.push(s);
    }
    let (point_mean, point_std): (Vec<f64>, Vec<f64>) =
        per_point.iter().map(|v| mean_std(v)).unzip();
    Ok(PointReport {
        frames: n,
        fgnet_points: points.iter().map(|p| p.0).collect(),
        vertices: points.iter().map(|p| p.1).collect(),
        mean_std_px: frame_std.iter().sum::<f64>() / n as f64,
        mean_distance_px: frame_mean.iter().sum::<f64>() / n as f64,
        frame_std_px: frame_std,
        frame_mean_px: frame_mean,
        point_mean_px: point_mean,
        point_std_px: point_std,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tables_are_consistent() {
        let scored = scored_points();
        assert_eq!(scored.len(), FGNET_TO_IBUG.len(), "every pair has a vertex");
        for &(f, i) in &FGNET_TO_IBUG {
            assert_eq!(IBUG_FROM_FGNET[i], &[f], "iBUG {i}");
            assert_eq!(FGNET_FROM_IBUG[f], &[i], "FGNet {f}");
        }
        for idx in IBUG_FROM_FGNET.iter().chain(FGNET_FROM_IBUG.iter()) {
            assert!(!idx.is_empty() && idx.iter().all(|&k| k < N_PTS));
        }
        let mut seen = std::collections::BTreeSet::new();
        assert!(
            scored.iter().all(|p| seen.insert(p.0)),
            "FGNet points unique"
        );
    }

    #[test]
    fn paired_points_survive_the_round_trip() {
        let ibug: Vec<[f64; 2]> = (0..N_PTS)
            .map(|i| [i as f64 * 3.0, 100.0 - i as f64])
            .collect();
        let back = fgnet_to_ibug(&ibug_to_fgnet(&ibug));
        for &(_, i) in &FGNET_TO_IBUG {
            assert_eq!(back[i], ibug[i], "iBUG {i}");
        }
        // A mean: iBUG 3 is the mean of FGNet 2 and 3 (iBUG 2 and 4).
        let f = ibug_to_fgnet(&ibug);
        assert_eq!(fgnet_to_ibug(&f)[3], [9.0, 97.0]);
    }

    #[test]
    fn layout_check() {
        let mut pts: Vec<[f64; 2]> = (0..N_PTS).map(|i| [i as f64, 0.0]).collect();
        // 21 must be left of 15: fails as laid out (21 > 15).
        let e = check_layout(&pts, Path::new("f.pts")).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("f.pts: FGNet point 21 should be left of point 15"),
            "{e}"
        );
        pts[21][0] = 10.0;
        check_layout(&pts, Path::new("f.pts")).unwrap();
    }

    #[test]
    fn hand_computed_metric() {
        // Two points (FGNet 0 → vertex 0, FGNet 1 → vertex 1), two frames.
        // Frame 0: distances 3 and 5 → std 1, mean 4. Frame 1: 0 and 0.
        let mut gt = vec![vec![[0.0; 2]; N_PTS]; 2];
        gt[0][1] = [10.0, 0.0];
        let est = vec![vec![[3.0, 0.0], [10.0, 5.0]], vec![[0.0, 0.0], [0.0, 0.0]]];
        let r = point_metric(&gt, &est, &[(0, 0), (1, 1)]).unwrap();
        assert_eq!(r.frames, 2);
        assert_eq!(r.frame_std_px, [1.0, 0.0]);
        assert_eq!(r.frame_mean_px, [4.0, 0.0]);
        assert_eq!(r.mean_std_px, 0.5);
        assert_eq!(r.mean_distance_px, 2.0);
        // Point 0: 3, 0 → mean 1.5, std 1.5; point 1: 5, 0 → 2.5, 2.5.
        assert_eq!(r.point_mean_px, [1.5, 2.5]);
        assert_eq!(r.point_std_px, [1.5, 2.5]);
        assert_eq!(
            point_metric(&[], &est, &[(0, 0)]),
            Err(TalkingFaceError::NoFrames)
        );
    }
}
