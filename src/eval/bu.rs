//! The Boston University (BU) head-pose data: reading the ground truth and scoring a
//! tracker the way OpenFace's published scripts (`calcBUerror`) do.
//!
//! # The `.dat` ground truth
//!
//! Each sequence `NAME.avi` (320×240) has `NAME.dat`: a whitespace-separated numeric
//! matrix, one row per sample. The layout is not documented by the data set; this reader
//! follows OpenFace's scripts, and every column index lives in [`BuColumns::OPENFACE`]:
//!
//! | column (1-based) | meaning (assumed) |
//! | --- | --- |
//! | 1 | undocumented (a frame index or a time) — ignored |
//! | 2, 3, 4 | translation x, y, z (most likely inches) — not scored |
//! | 5 | roll, degrees |
//! | 6 | yaw, degrees |
//! | 7 | pitch, degrees |
//!
//! # Scoring
//!
//! As `calcBUerror`: the first row of the `.dat` is skipped; the remaining row `j` is
//! paired with tracked frame `j` (by position; if the lengths differ, the shorter one
//! sets the number of frames compared and [`BuSequenceReport::length_mismatch`] says
//! so). The ground-truth angles are `(pitch, yaw, roll)` in the convention of
//! [`super::euler`]; our states are converted to it ([`super::euler::ours_to_bu`]). Both
//! series are re-referenced to their first compared frame ([`super::euler::rereference`]),
//! the estimated angles (degrees) folded into [−90°, 90°] ([`super::euler::fold_90`]),
//! and the mean absolute error of each angle reported, per sequence and over all frames
//! of all sequences pooled (the script's `meanError`).

use std::path::{Path, PathBuf};

use thiserror::Error;

use super::euler::{fold_90, ours_to_bu, rereference};

/// OpenFace 1.x on BU uniform-light, mean absolute error in degrees (pitch, yaw, roll),
/// as published; printed beside our numbers.
pub const OPENFACE_BU_MAE_DEG: [f64; 3] = [2.76, 4.10, 2.57];
/// OpenFace 1.x's published mean of the three angles on BU uniform-light, degrees (as
/// published: the mean of the rounded angles above is 3.14).
pub const OPENFACE_BU_MEAN_DEG: f64 = 3.15;

/// The camera intrinsics of OpenFace's BU runs: fx = fy = 500, cx = 160, cy = 120.
pub const OPENFACE_BU_CAMERA: crate::model::Camera = crate::model::Camera {
    focal: 500.0,
    cx: 160.0,
    cy: 120.0,
};

/// Which `.dat` column (0-based) holds what.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BuColumns {
    /// Translation x, y, z (most likely inches).
    pub translation: [usize; 3],
    /// Pitch, yaw, roll in degrees.
    pub pitch_yaw_roll: [usize; 3],
    /// Columns a row must have.
    pub min_columns: usize,
}

impl BuColumns {
    /// The layout OpenFace's scripts read (see the module doc): translation in columns
    /// 2–4, roll 5, yaw 6, pitch 7 (1-based).
    pub const OPENFACE: BuColumns = BuColumns {
        translation: [1, 2, 3],
        pitch_yaw_roll: [6, 5, 4],
        min_columns: 7,
    };
}

/// One `.dat` row.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DatRow {
    /// Column 1 (frame index or time; not used).
    pub index: f64,
    /// Translation (most likely inches).
    pub translation: [f64; 3],
    /// Pitch, yaw, roll, degrees.
    pub pitch_yaw_roll_deg: [f64; 3],
}

/// Errors of the BU reader and scorer.
#[derive(Debug, Error)]
pub enum BuError {
    /// The file could not be read.
    #[error("{path}: cannot read the BU ground truth: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// A line is not a row of numbers.
    #[error(
        "{source_name}:{line}: {message} (expected a BU .dat row: at least 7 \
         whitespace-separated numbers, roll/yaw/pitch in degrees in columns 5/6/7)"
    )]
    Syntax {
        /// The file name.
        source_name: String,
        /// 1-based line.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// Too few rows to score.
    #[error(
        "{source_name}: {rows} rows; need at least 2 (the first row is skipped, as \
         OpenFace's scripts do)"
    )]
    TooShort {
        /// The file name.
        source_name: String,
        /// Rows found.
        rows: usize,
    },
    /// No tracked frame to compare.
    #[error("{name}: no tracked frames to compare with the ground truth")]
    NoFrames {
        /// The sequence.
        name: String,
    },
}

/// Reads a `.dat` file.
pub fn read_dat(path: &Path) -> Result<Vec<DatRow>, BuError> {
    let text = std::fs::read_to_string(path).map_err(|source| BuError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_dat(&text, &path.display().to_string())
}

/// Parses the text of a `.dat` file (`source` names it in errors). Blank lines are
/// skipped.
pub fn parse_dat(text: &str, source: &str) -> Result<Vec<DatRow>, BuError> {
    let c = BuColumns::OPENFACE;
    let mut rows = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let err = |message: String| BuError::Syntax {
            source_name: source.to_string(),
            line: i + 1,
            message,
        };
        let mut v = Vec::new();
        for (k, f) in line.split_whitespace().enumerate() {
            match f.parse::<f64>() {
                Ok(x) if x.is_finite() => v.push(x),
                _ => {
                    return Err(err(format!(
                        "column {}: `{f}` is not a finite number",
                        k + 1
                    )))
                }
            }
        }
        if v.len() < c.min_columns {
            return Err(err(format!("{} columns", v.len())));
        }
        rows.push(DatRow {
            index: v[0],
            translation: c.translation.map(|k| v[k]),
            pitch_yaw_roll_deg: c.pitch_yaw_roll.map(|k| v[k]),
        });
    }
    if rows.len() < 2 {
        return Err(BuError::TooShort {
            source_name: source.to_string(),
            rows: rows.len(),
        });
    }
    Ok(rows)
}

/// One `.dat` line for a pose in our convention (`b[0..3]` radians, `b[3..6]` model
/// units), in the column layout of [`BuColumns::OPENFACE`]: column 1 `index`, the
/// translation in OpenCV's camera frame (x right, y down, z forward: `tx`, `−ty`, `tz`)
/// times `inches_per_unit`, then roll, yaw, pitch in degrees (6 decimals).
pub fn format_dat_row(index: f64, b: &[f64], inches_per_unit: f64) -> String {
    let [p, y, r] = ours_to_bu(b[0], b[1], b[2]).map(f64::to_degrees);
    let t = [b[3], -b[4], b[5]].map(|v| v * inches_per_unit);
    format!(
        "{index} {:.6} {:.6} {:.6} {r:.6} {y:.6} {p:.6}",
        t[0], t[1], t[2]
    )
}

/// Scores of one sequence.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BuSequenceReport {
    /// Sequence name (`NAME` of `NAME.avi`).
    pub name: String,
    /// Frames compared.
    pub frames: usize,
    /// Ground-truth rows after the skipped first one, and tracked frames, when they
    /// differ (`None` when equal).
    pub length_mismatch: Option<(usize, usize)>,
    /// Mean absolute error of pitch, yaw, roll, degrees.
    pub mae_deg: [f64; 3],
    /// Mean of `mae_deg`.
    pub mae_mean_deg: f64,
    /// Re-referenced ground-truth pitch, yaw, roll per compared frame, degrees.
    pub gt_deg: Vec<[f64; 3]>,
    /// Re-referenced, folded estimated pitch, yaw, roll per compared frame, degrees.
    pub est_deg: Vec<[f64; 3]>,
}

/// Scores estimated states (our convention, one per tracked frame in order: `[rx, ry,
/// rz]` radians) against the `.dat` rows of sequence `name` (see the module doc).
pub fn score_sequence(
    name: &str,
    gt: &[DatRow],
    est_rot: &[[f64; 3]],
) -> Result<BuSequenceReport, BuError> {
    let gt = gt.get(1..).unwrap_or(&[]);
    let n = gt.len().min(est_rot.len());
    if n == 0 {
        return Err(BuError::NoFrames {
            name: name.to_string(),
        });
    }
    let gt_rad: Vec<[f64; 3]> = gt[..n]
        .iter()
        .map(|r| r.pitch_yaw_roll_deg.map(f64::to_radians))
        .collect();
    let est_rad: Vec<[f64; 3]> = est_rot[..n]
        .iter()
        .map(|r| ours_to_bu(r[0], r[1], r[2]))
        .collect();
    let gt_deg: Vec<[f64; 3]> = rereference(&gt_rad)
        .into_iter()
        .map(|a| a.map(f64::to_degrees))
        .collect();
    let est_deg: Vec<[f64; 3]> = rereference(&est_rad)
        .into_iter()
        .map(|a| a.map(|v| fold_90(v.to_degrees())))
        .collect();
    let mut sum = [0.0; 3];
    for (g, e) in gt_deg.iter().zip(&est_deg) {
        for k in 0..3 {
            sum[k] += (e[k] - g[k]).abs();
        }
    }
    let mae_deg = sum.map(|s| s / n as f64);
    Ok(BuSequenceReport {
        name: name.to_string(),
        frames: n,
        length_mismatch: (gt.len() != est_rot.len()).then_some((gt.len(), est_rot.len())),
        mae_deg,
        mae_mean_deg: mae_deg.iter().sum::<f64>() / 3.0,
        gt_deg,
        est_deg,
    })
}

/// The pooled score over sequences: every compared frame of every sequence weighs the
/// same (OpenFace's `meanError`). `None` with no frames.
pub fn pooled_mae(seqs: &[BuSequenceReport]) -> Option<[f64; 3]> {
    let n: usize = seqs.iter().map(|s| s.frames).sum();
    if n == 0 {
        return None;
    }
    let mut sum = [0.0; 3];
    for s in seqs {
        for (acc, m) in sum.iter_mut().zip(s.mae_deg) {
            *acc += m * s.frames as f64;
        }
    }
    Some(sum.map(|v| v / n as f64))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn columns_and_errors() {
        let text = "1 0.5 -1 30 3 -4 5\n\n2 0 0 0 1.5 2.5 3.5 99\n";
        let rows = parse_dat(text, "a.dat").unwrap();
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[0].translation, [0.5, -1.0, 30.0]);
        // Column 7 pitch, 6 yaw, 5 roll.
        assert_eq!(rows[0].pitch_yaw_roll_deg, [5.0, -4.0, 3.0]);
        assert_eq!(rows[1].pitch_yaw_roll_deg, [3.5, 2.5, 1.5]);
        let e = parse_dat("1 2 3 4 5 6 7\n1 2 x 4 5 6 7\n", "b.dat").unwrap_err();
        assert!(e.to_string().starts_with("b.dat:2: column 3: `x`"), "{e}");
        let e = parse_dat("1 2 3\n", "c.dat").unwrap_err();
        assert!(e.to_string().starts_with("c.dat:1: 3 columns"), "{e}");
        let e = parse_dat("1 2 3 4 5 6 7\n", "d.dat").unwrap_err();
        assert!(e.to_string().contains("1 rows; need at least 2"), "{e}");
    }

    #[test]
    fn a_written_row_reads_back() {
        let b = [0.1, -0.2, 0.05, 0.3, -0.4, 5.0];
        let line = format_dat_row(7.0, &b, 2.0);
        let rows = parse_dat(&format!("{line}\n{line}\n"), "x").unwrap();
        let want = ours_to_bu(b[0], b[1], b[2]).map(f64::to_degrees);
        for (got, w) in rows[0].pitch_yaw_roll_deg.iter().zip(want) {
            assert!((got - w).abs() < 1e-6);
        }
        assert_eq!(rows[0].translation, [0.6, 0.8, 10.0]);
        assert_eq!(rows[0].index, 7.0);
    }

    #[test]
    fn hand_computed_score() {
        // Ground truth (after the skipped first row): yaw 10°, 20°, 40°; everything else 0.
        // Re-referenced: 0, 10, 30. The estimate, in our convention, turns ry = −5°, −15°,
        // −25° (BU yaw = −ry: 5, 15, 25 → re-referenced 0, 10, 20): errors 0, 0, 10 → yaw
        // MAE 10/3.
        let row = |yaw: f64| DatRow {
            index: 0.0,
            translation: [0.0; 3],
            pitch_yaw_roll_deg: [0.0, yaw, 0.0],
        };
        let gt = [row(99.0), row(10.0), row(20.0), row(40.0)];
        let est: Vec<[f64; 3]> = [-5.0f64, -15.0, -25.0]
            .iter()
            .map(|d| [0.0, d.to_radians(), 0.0])
            .collect();
        let r = score_sequence("s", &gt, &est).unwrap();
        assert_eq!(r.frames, 3);
        assert_eq!(r.length_mismatch, None);
        assert!(
            r.mae_deg[0].abs() < 1e-9 && r.mae_deg[2].abs() < 1e-9,
            "{r:?}"
        );
        assert!((r.mae_deg[1] - 10.0 / 3.0).abs() < 1e-9, "{r:?}");
        assert!((r.mae_mean_deg - 10.0 / 9.0).abs() < 1e-9);
        // One estimate fewer: two frames compared, mismatch reported.
        let r2 = score_sequence("s", &gt, &est[..2]).unwrap();
        assert_eq!((r2.frames, r2.length_mismatch), (2, Some((3, 2))));
        assert!(r2.mae_deg[1].abs() < 1e-9);
        // Pooled: (3 · 10/3 + 2 · 0) / 5 = 2.
        let p = pooled_mae(&[r, r2]).unwrap();
        assert!((p[1] - 2.0).abs() < 1e-9, "{p:?}");
        assert!(score_sequence("s", &gt[..1], &est).is_err());
    }

    #[test]
    fn ground_truth_against_itself_is_zero() {
        // States converted to the .dat and scored against themselves: 0 for any motion.
        let states: Vec<[f64; 6]> = (0..20)
            .map(|t| {
                let t = t as f64 / 10.0;
                [
                    0.3 * t.sin(),
                    0.5 * (1.3 * t).cos(),
                    -0.2 * t,
                    0.0,
                    0.0,
                    5.0,
                ]
            })
            .collect();
        let mut text = format_dat_row(0.0, &states[0], 1.0) + "\n";
        for (i, b) in states.iter().enumerate() {
            text += &(format_dat_row(i as f64 + 1.0, b, 1.0) + "\n");
        }
        let gt = parse_dat(&text, "x").unwrap();
        let est: Vec<[f64; 3]> = states.iter().map(|b| [b[0], b[1], b[2]]).collect();
        let r = score_sequence("x", &gt, &est).unwrap();
        assert!(r.mae_deg.iter().all(|v| *v < 1e-5), "{:?}", r.mae_deg);
    }
}
