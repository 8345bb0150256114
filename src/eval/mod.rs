//! Comparing a tracker's output (`states.csv`) against the ground truth (`gt.csv`).
//!
//! Both files have the layout of [`crate::io::states_csv`]; read them with
//! [`read_states`](crate::io::states_csv::read_states) and pass the rows to [`evaluate`].
//! Rows are matched by frame number. Frames before [`EvalOptions::skip_frames`] are
//! ignored entirely; of the rest, frames in only one file are counted
//! ([`EvalReport::missing_in_states`], [`EvalReport::missing_in_gt`]) and the first
//! [`MAX_LISTED`] of them listed, and every frame in both files is *compared*.
//!
//! # Metrics
//!
//! For each compared frame (Δ = estimate − ground truth):
//!
//! - **rotation error** per axis, in degrees: |Δrx|, |Δry|, |Δrz|, each difference
//!   wrapped into [−180°, 180°] first (179° against −179° is a 2° error);
//! - **translation error** per axis, in percent of the face width:
//!   |Δt| / [`EvalOptions::face_width`] × 100 (translations and face width in model units);
//! - **animation-parameter error**: |Δa| for each of the 9 parameters (unitless);
//! - **point distances**: for each selected vertex ([`EvalOptions::points`]), the
//!   Euclidean distance in pixels between its ground-truth and estimated image positions;
//!   the frame's *mean* and *population standard deviation* (divided by N, the number of
//!   points, not N − 1) of these distances.
//!
//! The report gives means over the compared frames: [`EvalReport::rot_mae_deg`],
//! [`EvalReport::trans_mae_pct_face_width`], [`EvalReport::au_mae`],
//! [`EvalReport::point_mean_px`] and [`EvalReport::point_std_px`] — the latter is the
//! metric of the Candide/CCA tracking paper: the per-frame standard deviation of the
//! point distances, averaged over frames. [`EvalReport::rot_max_deg`] is the largest
//! rotation error per axis.
//!
//! A frame is **diverged** if its rotation error on any axis exceeds
//! [`EvalOptions::divergence_deg`] (10° by default). A frame with a non-finite value
//! (NaN or infinite) in either file's state or selected vertex positions is **non-finite**:
//! it counts as diverged and in [`EvalReport::non_finite_frames`], and is left out of all
//! means and maxima. Diverged frames with finite values, and frames the tracker marked
//! `lost`, stay in the means. With no finite compared frame the means are NaN (`null` in
//! JSON).

pub mod bu;
pub mod euler;
pub mod landmarks;
pub mod talking_face;

use std::collections::{BTreeMap, BTreeSet};
use std::f64::consts::{PI, TAU};
use std::fmt::Write as _;

use crate::io::states_csv::{StateRow, Status};
use crate::model::{ANIM_NAMES, N_ANIM, N_VERTICES};

/// How many missing frame numbers a report lists (it counts them all).
pub const MAX_LISTED: usize = 20;
/// Default rotation error, in degrees, above which a frame counts as diverged.
pub const DEFAULT_DIVERGENCE_DEG: f64 = 10.0;

/// Settings of [`evaluate`].
#[derive(Debug, Clone, PartialEq)]
pub struct EvalOptions {
    /// Face width in model units; translation errors are given in percent of it. Must be
    /// finite and positive.
    pub face_width: f64,
    /// Vertex indices used for the point metrics; `None` uses all [`N_VERTICES`].
    /// Duplicates are ignored. Must not be empty, each index below [`N_VERTICES`].
    pub points: Option<Vec<usize>>,
    /// Frames whose number is below this are ignored (0: none).
    pub skip_frames: usize,
    /// Rotation error, in degrees, above which a frame is diverged. Must be finite and ≥ 0.
    pub divergence_deg: f64,
}

impl EvalOptions {
    /// Options with the given face width, all points, no skipped frames and
    /// [`DEFAULT_DIVERGENCE_DEG`].
    pub fn new(face_width: f64) -> Self {
        EvalOptions {
            face_width,
            points: None,
            skip_frames: 0,
            divergence_deg: DEFAULT_DIVERGENCE_DEG,
        }
    }
}

/// Result of [`evaluate`]. Means are over the compared frames with finite values
/// (`frames - non_finite_frames` of them).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EvalReport {
    /// Frames compared: present in both files (after skipping).
    pub frames: usize,
    /// Ground-truth frames with no row in states.csv.
    pub missing_in_states: usize,
    /// states.csv frames with no ground-truth row.
    pub missing_in_gt: usize,
    /// The first [`MAX_LISTED`] frames counted in `missing_in_states`.
    pub missing_in_states_frames: Vec<u64>,
    /// The first [`MAX_LISTED`] frames counted in `missing_in_gt`.
    pub missing_in_gt_frames: Vec<u64>,
    /// Mean absolute rotation error about x, y, z, in degrees.
    pub rot_mae_deg: [f64; 3],
    /// Largest absolute rotation error about x, y, z, in degrees.
    pub rot_max_deg: [f64; 3],
    /// Mean absolute translation error along x, y, z, in percent of `face_width`.
    pub trans_mae_pct_face_width: [f64; 3],
    /// Mean absolute error of each animation parameter, keyed by its name in
    /// [`ANIM_NAMES`].
    pub au_mae: BTreeMap<String, f64>,
    /// Mean of the values of `au_mae`.
    pub au_mae_mean: f64,
    /// Mean over frames of the population standard deviation of the point distances, in
    /// pixels (the paper's metric).
    pub point_std_px: f64,
    /// Mean over frames of the mean point distance, in pixels.
    pub point_mean_px: f64,
    /// Number of vertices used for the point metrics.
    pub n_points: usize,
    /// Compared frames with a rotation error above `divergence_deg` on any axis, or with
    /// a non-finite value.
    pub diverged_frames: usize,
    /// Compared frames with a non-finite value (also counted as diverged, left out of the
    /// means).
    pub non_finite_frames: usize,
    /// Compared frames whose states.csv status is `lost`.
    pub lost_frames: usize,
    /// Face width used, in model units.
    pub face_width: f64,
    /// Divergence threshold used, in degrees.
    pub divergence_deg: f64,
    /// Frames below this number were ignored.
    pub skip_frames: usize,
}

/// Why [`evaluate`] could not produce a report.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EvalError {
    /// No frame number is in both inputs (after skipping).
    #[error(
        "no frame is in both the ground truth ({gt_frames} frames{}) and states.csv \
         ({est_frames} frames{}){}; check that both files come from the same video",
        range(*gt_range),
        range(*est_range),
        skipped(*skip_frames)
    )]
    NoCommonFrames {
        /// Ground-truth rows considered (after skipping).
        gt_frames: usize,
        /// states.csv rows considered (after skipping).
        est_frames: usize,
        /// First and last ground-truth frame considered.
        gt_range: Option<(u64, u64)>,
        /// First and last states.csv frame considered.
        est_range: Option<(u64, u64)>,
        /// [`EvalOptions::skip_frames`].
        skip_frames: usize,
    },
    /// The face width is not a finite positive number.
    #[error("face width must be a positive number of model units, got {value}")]
    BadFaceWidth {
        /// The value given.
        value: f64,
    },
    /// The divergence threshold is not a finite number ≥ 0.
    #[error("divergence threshold must be a number of degrees, 0 or more, got {value}")]
    BadDivergence {
        /// The value given.
        value: f64,
    },
    /// A point index is not a vertex of the model.
    #[error(
        "point index {index} is not a Candide-3 vertex: indices go from 0 to {}",
        n_vertices - 1
    )]
    PointIndex {
        /// The index given.
        index: usize,
        /// Number of vertices ([`N_VERTICES`]).
        n_vertices: usize,
    },
    /// The list of points is empty.
    #[error("the list of points is empty: give at least one vertex index, or none to use all")]
    NoPoints,
    /// A row does not have [`N_VERTICES`] vertices.
    #[error("{which} row for frame {frame} has {got} vertices, expected {expected}")]
    VertexCount {
        /// `ground truth` or `states`.
        which: &'static str,
        /// Frame of the row.
        frame: u64,
        /// [`N_VERTICES`].
        expected: usize,
        /// Number found.
        got: usize,
    },
    /// Two rows of one input have the same frame number.
    #[error("{which} has two rows for frame {frame}")]
    DuplicateFrame {
        /// `ground truth` or `states`.
        which: &'static str,
        /// The repeated frame.
        frame: u64,
    },
}

fn range(r: Option<(u64, u64)>) -> String {
    match r {
        Some((a, b)) => format!(", {a}..={b}"),
        None => String::new(),
    }
}

fn skipped(skip: usize) -> String {
    if skip == 0 {
        String::new()
    } else {
        format!(" after skipping frames below {skip}")
    }
}

const GT: &str = "ground truth";
const EST: &str = "states";

/// Rows of one input at or after `skip`, by frame number.
fn by_frame<'a>(
    rows: &'a [StateRow],
    skip: u64,
    which: &'static str,
) -> Result<BTreeMap<u64, &'a StateRow>, EvalError> {
    let mut map = BTreeMap::new();
    for r in rows.iter().filter(|r| r.frame >= skip) {
        if map.insert(r.frame, r).is_some() {
            return Err(EvalError::DuplicateFrame {
                which,
                frame: r.frame,
            });
        }
    }
    Ok(map)
}

fn first_last(map: &BTreeMap<u64, &StateRow>) -> Option<(u64, u64)> {
    Some((*map.keys().next()?, *map.keys().next_back()?))
}

fn check_vertices(r: &StateRow, which: &'static str) -> Result<(), EvalError> {
    if r.vertices.len() == N_VERTICES {
        Ok(())
    } else {
        Err(EvalError::VertexCount {
            which,
            frame: r.frame,
            expected: N_VERTICES,
            got: r.vertices.len(),
        })
    }
}

/// |a − b| in degrees for angles in radians, wrapped into [0°, 180°].
fn angle_error_deg(a: f64, b: f64) -> f64 {
    let d = (a - b).abs();
    let d = if d <= PI {
        d
    } else {
        let m = d.rem_euclid(TAU);
        if m > PI {
            TAU - m
        } else {
            m
        }
    };
    d.to_degrees()
}

/// Mean and population standard deviation.
fn mean_std(values: &[f64]) -> (f64, f64) {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / n;
    (mean, var.sqrt())
}

/// Compares `est` (states.csv rows) against `gt` (gt.csv rows); see the module docs for
/// the metrics. Neither input needs to be sorted.
pub fn evaluate(
    gt: &[StateRow],
    est: &[StateRow],
    opts: &EvalOptions,
) -> Result<EvalReport, EvalError> {
    if !(opts.face_width.is_finite() && opts.face_width > 0.0) {
        return Err(EvalError::BadFaceWidth {
            value: opts.face_width,
        });
    }
    if !(opts.divergence_deg.is_finite() && opts.divergence_deg >= 0.0) {
        return Err(EvalError::BadDivergence {
            value: opts.divergence_deg,
        });
    }
    let points: Vec<usize> = match &opts.points {
        None => (0..N_VERTICES).collect(),
        Some(list) => {
            if let Some(&index) = list.iter().find(|&&i| i >= N_VERTICES) {
                return Err(EvalError::PointIndex {
                    index,
                    n_vertices: N_VERTICES,
                });
            }
            let set: BTreeSet<usize> = list.iter().copied().collect();
            if set.is_empty() {
                return Err(EvalError::NoPoints);
            }
            set.into_iter().collect()
        }
    };

    let skip = u64::try_from(opts.skip_frames).unwrap_or(u64::MAX);
    let gt_map = by_frame(gt, skip, GT)?;
    let est_map = by_frame(est, skip, EST)?;

    let mut frames = 0usize;
    let mut missing_in_states = Vec::new();
    let mut n_missing_in_states = 0usize;
    let mut lost = 0usize;
    let mut non_finite = 0usize;
    let mut diverged = 0usize;
    let mut n_finite = 0usize;
    let mut rot_sum = [0.0; 3];
    let mut rot_max = [0.0f64; 3];
    let mut trans_sum = [0.0; 3];
    let mut au_sum = [0.0; N_ANIM];
    let mut point_std_sum = 0.0;
    let mut point_mean_sum = 0.0;
    let mut distances = Vec::with_capacity(points.len());

    for (&frame, &g) in &gt_map {
        let Some(&e) = est_map.get(&frame) else {
            n_missing_in_states += 1;
            if missing_in_states.len() < MAX_LISTED {
                missing_in_states.push(frame);
            }
            continue;
        };
        check_vertices(g, GT)?;
        check_vertices(e, EST)?;
        frames += 1;
        if e.status == Status::Lost {
            lost += 1;
        }
        let finite_vertices = |r: &StateRow| {
            points
                .iter()
                .all(|&i| r.vertices[i].iter().all(|v| v.is_finite()))
        };
        let finite = g.state.iter().chain(&e.state).all(|v| v.is_finite())
            && finite_vertices(g)
            && finite_vertices(e);
        if !finite {
            non_finite += 1;
            diverged += 1;
            continue;
        }
        n_finite += 1;

        let mut frame_diverged = false;
        for k in 0..3 {
            let err = angle_error_deg(e.state[k], g.state[k]);
            rot_sum[k] += err;
            rot_max[k] = rot_max[k].max(err);
            frame_diverged |= err > opts.divergence_deg;
        }
        if frame_diverged {
            diverged += 1;
        }
        for (k, sum) in trans_sum.iter_mut().enumerate() {
            *sum += (e.state[3 + k] - g.state[3 + k]).abs() / opts.face_width * 100.0;
        }
        for (j, sum) in au_sum.iter_mut().enumerate() {
            *sum += (e.state[6 + j] - g.state[6 + j]).abs();
        }
        distances.clear();
        distances.extend(points.iter().map(|&i| {
            let [gx, gy] = g.vertices[i];
            let [ex, ey] = e.vertices[i];
            (ex - gx).hypot(ey - gy)
        }));
        let (mean, std) = mean_std(&distances);
        point_mean_sum += mean;
        point_std_sum += std;
    }

    let missing_in_gt: Vec<u64> = est_map
        .keys()
        .copied()
        .filter(|f| !gt_map.contains_key(f))
        .collect();
    if frames == 0 {
        return Err(EvalError::NoCommonFrames {
            gt_frames: gt_map.len(),
            est_frames: est_map.len(),
            gt_range: first_last(&gt_map),
            est_range: first_last(&est_map),
            skip_frames: opts.skip_frames,
        });
    }

    // Means over the finite frames (NaN if there are none).
    let n = n_finite as f64;
    let (rot_max, n) = if n_finite == 0 {
        ([f64::NAN; 3], f64::NAN)
    } else {
        (rot_max, n)
    };
    let au_mae: BTreeMap<String, f64> = ANIM_NAMES
        .iter()
        .zip(au_sum)
        .map(|(name, s)| ((*name).to_owned(), s / n))
        .collect();
    let au_mae_mean = au_sum.iter().sum::<f64>() / n / N_ANIM as f64;

    Ok(EvalReport {
        frames,
        missing_in_states: n_missing_in_states,
        missing_in_gt: missing_in_gt.len(),
        missing_in_states_frames: missing_in_states,
        missing_in_gt_frames: missing_in_gt.into_iter().take(MAX_LISTED).collect(),
        rot_mae_deg: rot_sum.map(|s| s / n),
        rot_max_deg: rot_max,
        trans_mae_pct_face_width: trans_sum.map(|s| s / n),
        au_mae,
        au_mae_mean,
        point_std_px: point_std_sum / n,
        point_mean_px: point_mean_sum / n,
        n_points: points.len(),
        diverged_frames: diverged,
        non_finite_frames: non_finite,
        lost_frames: lost,
        face_width: opts.face_width,
        divergence_deg: opts.divergence_deg,
        skip_frames: opts.skip_frames,
    })
}

/// Rotation error, in degrees, within which (on every axis) a frame after a scoring window
/// counts towards the tracker being back ([`window_report`]).
pub const RECOVERY_DEG: f64 = 1.5;
/// Consecutive frames within [`RECOVERY_DEG`] that make the tracker count as back.
pub const RECOVERY_RUN: usize = 5;

/// Scores of a window of frames `first..=last` (e.g. an occlusion) and of the recovery
/// after it: [`window_report`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct WindowReport {
    /// First frame of the window.
    pub first: u64,
    /// Last frame of the window (included).
    pub last: u64,
    /// The report of the frames inside the window alone ([`evaluate`]).
    pub inside: EvalReport,
    /// Frames after `last` until the tracker is back: the first frame `f > last` that
    /// starts [`RECOVERY_RUN`] consecutive compared frames, each with a rotation error
    /// ≤ [`RECOVERY_DEG`] on every axis, gives `f − last − 1` (0: back on the first frame
    /// after the window). `None`: never back before the end of the files.
    pub recovery_frames: Option<u64>,
    /// [`RECOVERY_DEG`].
    pub recovery_deg: f64,
    /// [`RECOVERY_RUN`].
    pub recovery_run: usize,
}

/// Scores the frames `first..=last` of `est` against `gt` ([`evaluate`] on those rows) and
/// counts the frames until the tracker is back after them (see
/// [`WindowReport::recovery_frames`]). A non-finite or `lost` frame after the window
/// breaks a run.
pub fn window_report(
    gt: &[StateRow],
    est: &[StateRow],
    (first, last): (u64, u64),
    opts: &EvalOptions,
) -> Result<WindowReport, EvalError> {
    let within = |rows: &[StateRow]| -> Vec<StateRow> {
        rows.iter()
            .filter(|r| (first..=last).contains(&r.frame))
            .cloned()
            .collect()
    };
    let inside = evaluate(&within(gt), &within(est), opts)?;
    let gt_map = by_frame(gt, last.saturating_add(1), GT)?;
    let est_map = by_frame(est, last.saturating_add(1), EST)?;
    let mut run_start = None;
    let mut run = 0usize;
    let mut recovery = None;
    for (&frame, g) in &gt_map {
        let Some(e) = est_map.get(&frame) else {
            continue;
        };
        let ok = e.status != Status::Lost
            && (0..3).all(|k| {
                let err = angle_error_deg(e.state[k], g.state[k]);
                err.is_finite() && err <= RECOVERY_DEG
            });
        if ok {
            if run == 0 {
                run_start = Some(frame);
            }
            run += 1;
            if run >= RECOVERY_RUN {
                recovery = run_start.map(|f| f - last - 1);
                break;
            }
        } else {
            run = 0;
        }
    }
    Ok(WindowReport {
        first,
        last,
        inside,
        recovery_frames: recovery,
        recovery_deg: RECOVERY_DEG,
        recovery_run: RECOVERY_RUN,
    })
}

/// The window report as text: rotation MAE and max inside it, divergence, recovery.
pub fn format_window(w: &WindowReport) -> String {
    let r = &w.inside;
    let mut s = format!(
        "window frames {}..={} ({} compared)\n",
        w.first, w.last, r.frames
    );
    let _ = writeln!(
        s,
        "{:<LABEL$}{:>VALUE$.4}{:>VALUE$.4}{:>VALUE$.4}",
        "  rotation MAE (deg)", r.rot_mae_deg[0], r.rot_mae_deg[1], r.rot_mae_deg[2]
    );
    let _ = writeln!(
        s,
        "{:<LABEL$}{:>VALUE$.4}{:>VALUE$.4}{:>VALUE$.4}",
        "  rotation max (deg)", r.rot_max_deg[0], r.rot_max_deg[1], r.rot_max_deg[2]
    );
    let _ = writeln!(s, "{:<LABEL$}{:>VALUE$}", "  diverged", r.diverged_frames);
    let _ = writeln!(s, "{:<LABEL$}{:>VALUE$}", "  lost", r.lost_frames);
    let back = match w.recovery_frames {
        Some(n) => n.to_string(),
        None => "never".into(),
    };
    let _ = writeln!(
        s,
        "{:<LABEL$}{back:>VALUE$}",
        format!(
            "recovery (frames to {}x ≤ {}°)",
            w.recovery_run, w.recovery_deg
        )
    );
    s
}

const LABEL: usize = 34;
const VALUE: usize = 10;

fn frame_list(count: usize, listed: &[u64]) -> String {
    if count == 0 {
        return String::new();
    }
    let list: Vec<String> = listed.iter().map(u64::to_string).collect();
    let more = if count > listed.len() { ", …" } else { "" };
    format!("   (frames {}{more})", list.join(", "))
}

/// The report as a human-readable table with aligned columns (values with 4 decimals).
pub fn format_table(report: &EvalReport) -> String {
    let mut s = String::new();
    let triple = |s: &mut String, label: &str, v: &[f64; 3]| {
        let _ = writeln!(
            s,
            "{label:<LABEL$}{:>VALUE$.4}{:>VALUE$.4}{:>VALUE$.4}",
            v[0], v[1], v[2]
        );
    };
    let value = |s: &mut String, label: &str, v: f64| {
        let _ = writeln!(s, "{label:<LABEL$}{v:>VALUE$.4}");
    };
    let count = |s: &mut String, label: &str, v: usize, extra: &str| {
        let _ = writeln!(s, "{label:<LABEL$}{v:>VALUE$}{extra}");
    };

    let _ = writeln!(
        s,
        "{:<LABEL$}{:>VALUE$}{:>VALUE$}{:>VALUE$}",
        "", "x", "y", "z"
    );
    triple(&mut s, "rotation MAE (deg)", &report.rot_mae_deg);
    triple(&mut s, "rotation max (deg)", &report.rot_max_deg);
    triple(
        &mut s,
        "translation MAE (% face width)",
        &report.trans_mae_pct_face_width,
    );
    s.push('\n');
    let _ = writeln!(s, "animation parameter MAE");
    for name in ANIM_NAMES {
        let v = report.au_mae.get(name).copied().unwrap_or(f64::NAN);
        value(&mut s, &format!("  {name}"), v);
    }
    value(&mut s, "  mean", report.au_mae_mean);
    s.push('\n');
    value(
        &mut s,
        &format!("point std (px, {} points)", report.n_points),
        report.point_std_px,
    );
    value(&mut s, "point mean distance (px)", report.point_mean_px);
    s.push('\n');
    count(&mut s, "frames compared", report.frames, "");
    count(
        &mut s,
        "missing in states.csv",
        report.missing_in_states,
        &frame_list(report.missing_in_states, &report.missing_in_states_frames),
    );
    count(
        &mut s,
        "missing in gt.csv",
        report.missing_in_gt,
        &frame_list(report.missing_in_gt, &report.missing_in_gt_frames),
    );
    count(
        &mut s,
        &format!("diverged (> {}° or non-finite)", report.divergence_deg),
        report.diverged_frames,
        "",
    );
    count(&mut s, "non-finite", report.non_finite_frames, "");
    count(&mut s, "lost", report.lost_frames, "");
    value(&mut s, "face width (model units)", report.face_width);
    if report.skip_frames > 0 {
        count(&mut s, "frames skipped below", report.skip_frames, "");
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::states_csv::{format_row, header, parse_states};
    use crate::model::N_STATE;

    const EPS: f64 = 1e-9;

    fn assert_close(a: f64, b: f64) {
        assert!((a - b).abs() <= EPS, "{a} != {b}");
    }

    /// Ground truth: a slightly rotated head, vertex i at (10 i, 5 i + 1).
    fn gt_row(frame: u64) -> StateRow {
        let mut state = [0.0; N_STATE];
        state[0] = 5f64.to_radians();
        state[1] = -3f64.to_radians();
        state[2] = 2f64.to_radians();
        state[3] = 0.5;
        state[4] = -0.25;
        state[5] = 8.0;
        state[6 + 1] = 0.3; // jaw_drop
        StateRow {
            frame,
            status: Status::Gt,
            state,
            residuals: [0.0; 3],
            vertices: (0..N_VERTICES)
                .map(|i| [10.0 * i as f64, 5.0 * i as f64 + 1.0])
                .collect(),
        }
    }

    /// gt frames 0..=3; estimates for 0, 1, 2 and 5:
    /// - every frame: rx + 1°, tx + 0.02, jaw_drop + 0.1;
    /// - frame 1: ry − 12° (diverged);
    /// - frame 2: status lost;
    /// - point distances over vertices 0..4: frame 0 [0, 0, 5, 5], frame 1 [1, 1, 1, 1],
    ///   frame 2 [0, 0, 0, 4].
    fn case() -> (Vec<StateRow>, Vec<StateRow>) {
        let gt: Vec<StateRow> = (0..4).map(gt_row).collect();
        let mut est = Vec::new();
        for frame in [0u64, 1, 2, 5] {
            let mut r = gt_row(frame);
            r.status = Status::Tracked;
            r.state[0] += 1f64.to_radians();
            r.state[3] += 0.02;
            r.state[6 + 1] += 0.1;
            r.residuals = [0.1, 0.2, 0.3];
            let v = &mut r.vertices;
            match frame {
                0 => {
                    v[2][0] += 3.0;
                    v[2][1] += 4.0;
                    v[3][0] -= 5.0;
                }
                1 => {
                    r.state[1] -= 12f64.to_radians();
                    v[0][0] += 1.0;
                    v[1][1] -= 1.0;
                    v[2][0] -= 0.6;
                    v[2][1] += 0.8;
                    v[3][1] += 1.0;
                }
                2 => {
                    r.status = Status::Lost;
                    v[3][1] -= 4.0;
                }
                _ => r.status = Status::Lost,
            }
            est.push(r);
        }
        (gt, est)
    }

    fn opts() -> EvalOptions {
        EvalOptions {
            points: Some(vec![0, 1, 2, 3]),
            ..EvalOptions::new(2.0)
        }
    }

    fn check_case(r: &EvalReport) {
        assert_eq!(r.frames, 3);
        assert_eq!((r.missing_in_states, r.missing_in_gt), (1, 1));
        assert_eq!(r.missing_in_states_frames, [3]);
        assert_eq!(r.missing_in_gt_frames, [5]);
        assert_close(r.rot_mae_deg[0], 1.0);
        assert_close(r.rot_mae_deg[1], 4.0); // (0 + 12 + 0) / 3
        assert_close(r.rot_mae_deg[2], 0.0);
        assert_close(r.rot_max_deg[0], 1.0);
        assert_close(r.rot_max_deg[1], 12.0);
        assert_close(r.rot_max_deg[2], 0.0);
        assert_close(r.trans_mae_pct_face_width[0], 1.0); // 0.02 / 2.0 * 100
        assert_close(r.trans_mae_pct_face_width[1], 0.0);
        assert_close(r.trans_mae_pct_face_width[2], 0.0);
        assert_eq!(r.au_mae.len(), N_ANIM);
        for (name, &v) in &r.au_mae {
            assert_close(v, if name == "jaw_drop" { 0.1 } else { 0.0 });
        }
        assert_close(r.au_mae_mean, 0.1 / 9.0);
        // Per-frame std: 2.5 (mean 2.5), 0 (mean 1), sqrt(3) (mean 1).
        assert_close(r.point_std_px, (2.5 + 0.0 + 3f64.sqrt()) / 3.0);
        assert_close(r.point_mean_px, (2.5 + 1.0 + 1.0) / 3.0);
        assert_eq!(r.n_points, 4);
        assert_eq!(r.diverged_frames, 1);
        assert_eq!(r.non_finite_frames, 0);
        assert_eq!(r.lost_frames, 1); // frame 5 is lost too but has no ground truth
        assert_eq!(r.face_width, 2.0);
    }

    #[test]
    fn hand_computed_case() {
        let (gt, est) = case();
        check_case(&evaluate(&gt, &est, &opts()).unwrap());
        // Input order does not matter.
        let (mut gt, mut est) = case();
        gt.reverse();
        est.swap(0, 2);
        check_case(&evaluate(&gt, &est, &opts()).unwrap());
    }

    #[test]
    fn through_csv_text() {
        // Degrees in the file, radians in memory: the +1° offset survives the round trip.
        let (gt, est) = case();
        let text = |rows: &[StateRow]| {
            let mut s = header() + "\n";
            rows.iter().for_each(|r| format_row(r, &mut s));
            s
        };
        let gt = parse_states(&text(&gt), "gt.csv").unwrap();
        let est = parse_states(&text(&est), "states.csv").unwrap();
        check_case(&evaluate(&gt, &est, &opts()).unwrap());
    }

    #[test]
    fn all_points_and_population_std() {
        let gt = vec![gt_row(0)];
        let mut est = gt.clone();
        // Every vertex moved by (3, 4): distance 5 each, std 0.
        est[0].vertices.iter_mut().for_each(|v| {
            v[0] += 3.0;
            v[1] += 4.0
        });
        let r = evaluate(&gt, &est, &EvalOptions::new(1.0)).unwrap();
        assert_eq!(r.n_points, N_VERTICES);
        assert_close(r.point_mean_px, 5.0);
        assert_close(r.point_std_px, 0.0);
        // Two points, distances 0 and 2: population std 1 (the sample std would be √2).
        let mut est = gt.clone();
        est[0].vertices[7][1] += 2.0;
        let o = EvalOptions {
            points: Some(vec![7, 4, 7]),
            ..EvalOptions::new(1.0)
        };
        let r = evaluate(&gt, &est, &o).unwrap();
        assert_eq!(r.n_points, 2);
        assert_close(r.point_std_px, 1.0);
        assert_close(r.point_mean_px, 1.0);
    }

    #[test]
    fn non_finite_frames_are_diverged_and_excluded() {
        let (gt, mut est) = case();
        est[0].state[4] = f64::NAN; // frame 0: ty
        est[2].vertices[3] = [f64::INFINITY, 0.0]; // frame 2: a selected vertex
        let r = evaluate(&gt, &est, &opts()).unwrap();
        assert_eq!(r.frames, 3);
        assert_eq!(r.non_finite_frames, 2);
        assert_eq!(r.diverged_frames, 3); // frame 1 (12°) + the two non-finite
        assert_eq!(r.lost_frames, 1);
        // Means are those of frame 1 alone.
        assert_close(r.rot_mae_deg[1], 12.0);
        assert_close(r.point_std_px, 0.0);
        assert_close(r.point_mean_px, 1.0);
        // A non-finite vertex outside the selected points does not matter.
        let (gt, mut est) = case();
        est[0].vertices[50] = [f64::NAN; 2];
        check_case(&evaluate(&gt, &est, &opts()).unwrap());
        // No finite frame: means are NaN, counts still given.
        let (gt, mut est) = case();
        est.iter_mut().for_each(|r| r.state[0] = f64::NAN);
        let r = evaluate(&gt, &est, &opts()).unwrap();
        assert_eq!(
            (r.frames, r.non_finite_frames, r.diverged_frames),
            (3, 3, 3)
        );
        assert!(r.rot_mae_deg[0].is_nan() && r.rot_max_deg[0].is_nan() && r.point_std_px.is_nan());
        assert!(serde_json::to_string(&r)
            .unwrap()
            .contains("\"point_std_px\":null"));
    }

    #[test]
    fn rotation_errors_wrap_around() {
        let gt = vec![gt_row(0)];
        let mut est = gt.clone();
        let mut gt = gt;
        gt[0].state[2] = 179f64.to_radians();
        est[0].state[2] = (-179f64).to_radians();
        est[0].state[0] = gt[0].state[0] + 361f64.to_radians();
        let r = evaluate(&gt, &est, &EvalOptions::new(1.0)).unwrap();
        assert_close(r.rot_mae_deg[2], 2.0);
        assert_close(r.rot_mae_deg[0], 1.0);
        assert_eq!(r.diverged_frames, 0);
    }

    #[test]
    fn skip_and_threshold() {
        let (gt, est) = case();
        let o = EvalOptions {
            skip_frames: 2,
            ..opts()
        };
        let r = evaluate(&gt, &est, &o).unwrap();
        assert_eq!((r.frames, r.missing_in_states, r.missing_in_gt), (1, 1, 1));
        assert_eq!(r.diverged_frames, 0);
        assert_close(r.point_std_px, 3f64.sqrt());
        let o = EvalOptions {
            divergence_deg: 0.5,
            ..opts()
        };
        assert_eq!(evaluate(&gt, &est, &o).unwrap().diverged_frames, 3);
        let o = EvalOptions {
            divergence_deg: 12.5,
            ..opts()
        };
        assert_eq!(evaluate(&gt, &est, &o).unwrap().diverged_frames, 0);
    }

    #[test]
    fn many_missing_frames_are_counted_and_some_listed() {
        let gt: Vec<StateRow> = (0..100).map(gt_row).collect();
        let est: Vec<StateRow> = (90..200).map(gt_row).collect();
        let r = evaluate(&gt, &est, &EvalOptions::new(1.0)).unwrap();
        assert_eq!(
            (r.frames, r.missing_in_states, r.missing_in_gt),
            (10, 90, 100)
        );
        assert_eq!(r.missing_in_states_frames, (0..20).collect::<Vec<u64>>());
        assert_eq!(r.missing_in_gt_frames, (100..120).collect::<Vec<u64>>());
        assert!(format_table(&r).contains("(frames 0, 1, 2,"));
        assert!(format_table(&r).contains("19, …)"));
    }

    #[test]
    fn errors() {
        let (gt, est) = case();
        for w in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let e = evaluate(&gt, &est, &EvalOptions::new(w)).unwrap_err();
            assert!(matches!(e, EvalError::BadFaceWidth { .. }), "{e}");
        }
        let o = EvalOptions {
            divergence_deg: -1.0,
            ..opts()
        };
        assert!(matches!(
            evaluate(&gt, &est, &o),
            Err(EvalError::BadDivergence { .. })
        ));
        let o = EvalOptions {
            points: Some(vec![0, 113]),
            ..opts()
        };
        let e = evaluate(&gt, &est, &o).unwrap_err();
        assert_eq!(
            e,
            EvalError::PointIndex {
                index: 113,
                n_vertices: 113
            }
        );
        assert_eq!(
            e.to_string(),
            "point index 113 is not a Candide-3 vertex: indices go from 0 to 112"
        );
        let o = EvalOptions {
            points: Some(vec![]),
            ..opts()
        };
        assert_eq!(evaluate(&gt, &est, &o), Err(EvalError::NoPoints));

        let far: Vec<StateRow> = (10..12).map(gt_row).collect();
        let e = evaluate(&gt, &far, &opts()).unwrap_err();
        assert_eq!(
            e,
            EvalError::NoCommonFrames {
                gt_frames: 4,
                est_frames: 2,
                gt_range: Some((0, 3)),
                est_range: Some((10, 11)),
                skip_frames: 0
            }
        );
        assert!(e.to_string().starts_with(
            "no frame is in both the ground truth (4 frames, 0..=3) and states.csv (2 frames, 10..=11)"
        ));
        let o = EvalOptions {
            skip_frames: 50,
            ..opts()
        };
        let e = evaluate(&gt, &est, &o).unwrap_err();
        assert!(
            e.to_string()
                .contains("(0 frames) after skipping frames below 50"),
            "{e}"
        );
        assert!(matches!(
            evaluate(&[], &[], &opts()),
            Err(EvalError::NoCommonFrames { .. })
        ));

        let mut dup = est.clone();
        dup.push(est[0].clone());
        assert_eq!(
            evaluate(&gt, &dup, &opts()),
            Err(EvalError::DuplicateFrame {
                which: "states",
                frame: 0
            })
        );
        let mut short = est.clone();
        short[1].vertices.truncate(3);
        assert_eq!(
            evaluate(&gt, &short, &opts()),
            Err(EvalError::VertexCount {
                which: "states",
                frame: 1,
                expected: 113,
                got: 3
            })
        );
    }

    #[test]
    fn table_contains_the_numbers() {
        let (gt, est) = case();
        let r = evaluate(&gt, &est, &opts()).unwrap();
        let t = format_table(&r);
        let line = |label: &str| {
            t.lines()
                .find(|l| l.starts_with(label))
                .unwrap_or_else(|| panic!("no `{label}` in\n{t}"))
                .split_whitespace()
                .rev()
                .take(3)
                .collect::<Vec<_>>()
        };
        assert_eq!(line("rotation MAE (deg)"), ["0.0000", "4.0000", "1.0000"]);
        assert_eq!(line("rotation max (deg)"), ["0.0000", "12.0000", "1.0000"]);
        assert_eq!(
            line("translation MAE (% face width)"),
            ["0.0000", "0.0000", "1.0000"]
        );
        assert_eq!(line("  jaw_drop")[0], "0.1000");
        assert_eq!(line("  upper_lip_raiser")[0], "0.0000");
        assert_eq!(line("  mean")[0], "0.0111");
        assert_eq!(line("point std (px, 4 points)")[0], "1.4107");
        assert_eq!(line("point mean distance (px)")[0], "1.5000");
        assert_eq!(line("frames compared")[0], "3");
        assert_eq!(line("diverged")[0], "1");
        assert_eq!(line("lost")[0], "1");
        assert!(t.contains("missing in states.csv"));
        assert!(t.contains("(frames 3)") && t.contains("(frames 5)"), "{t}");
        // Values of one column end at the same place.
        let width = |label: &str| t.lines().find(|l| l.starts_with(label)).unwrap().len();
        assert_eq!(width("  jaw_drop"), width("frames compared"));
        assert_eq!(width("  jaw_drop"), width("point mean distance"));
        assert_eq!(width("rotation MAE"), width("translation MAE"));
    }

    #[test]
    fn window_and_recovery() {
        // Frames 0..20; the estimate is off by 5° in yaw on frames 5..=9 (the window)
        // and by 2° on 10..=12, 0.5° from 13 on: back 3 frames after the window.
        let gt: Vec<StateRow> = (0..20).map(gt_row).collect();
        let est: Vec<StateRow> = (0..20)
            .map(|f| {
                let mut r = gt_row(f);
                r.status = Status::Tracked;
                let off = match f {
                    5..=9 => 5.0,
                    10..=12 => 2.0,
                    13.. => 0.5,
                    _ => 0.0,
                };
                r.state[1] += f64::to_radians(off);
                r
            })
            .collect();
        let w = window_report(&gt, &est, (5, 9), &EvalOptions::new(1.0)).unwrap();
        assert_eq!(w.inside.frames, 5);
        assert_close(w.inside.rot_mae_deg[1], 5.0);
        assert_close(w.inside.rot_mae_deg[0], 0.0);
        assert_eq!(w.recovery_frames, Some(3));
        assert!(format_window(&w).contains("recovery (frames to 5x ≤ 1.5°)"));
        // A lost frame inside the first run of 5 restarts it.
        let mut est2 = est.clone();
        est2[14].status = Status::Lost;
        let w = window_report(&gt, &est2, (5, 9), &EvalOptions::new(1.0)).unwrap();
        assert_eq!(w.recovery_frames, Some(5));
        // Never back: off by 2° to the end.
        let mut est3 = est.clone();
        est3[13..]
            .iter_mut()
            .for_each(|r| r.state[1] += f64::to_radians(1.5));
        let w = window_report(&gt, &est3, (5, 9), &EvalOptions::new(1.0)).unwrap();
        assert_eq!(w.recovery_frames, None);
        assert!(format_window(&w).contains("never"));
        let w = window_report(&gt, &est, (0, 4), &EvalOptions::new(1.0)).unwrap();
        assert_eq!(w.recovery_frames, Some(8)); // 5..=12 are off: the run starts at 13
                                                // Back at once: 0.
        let w = window_report(&gt, &est, (10, 12), &EvalOptions::new(1.0)).unwrap();
        assert_eq!(w.recovery_frames, Some(0));
        // A window with no frame is the evaluation's error.
        assert!(matches!(
            window_report(&gt, &est, (50, 60), &EvalOptions::new(1.0)),
            Err(EvalError::NoCommonFrames { .. })
        ));
    }

    #[test]
    fn report_serializes() {
        let (gt, est) = case();
        let r = evaluate(&gt, &est, &opts()).unwrap();
        let json = serde_json::to_string(&r).unwrap();
        assert!(json.contains("\"jaw_drop\":0.1"), "{json}");
        let back: EvalReport = serde_json::from_str(&json).unwrap();
        // serde_json's default float parsing may be off by an ulp.
        let floats = |r: &EvalReport| {
            let mut v = vec![r.au_mae_mean, r.point_std_px, r.point_mean_px, r.face_width];
            v.extend(r.rot_mae_deg.iter().chain(&r.rot_max_deg));
            v.extend(r.trans_mae_pct_face_width);
            v.extend(r.au_mae.values());
            v
        };
        for (a, b) in floats(&r).into_iter().zip(floats(&back)) {
            assert!((a - b).abs() <= 1e-12 * a.abs().max(1.0), "{a} vs {b}");
        }
        let ints = |r: &EvalReport| {
            (
                [r.frames, r.missing_in_states, r.missing_in_gt, r.n_points],
                [
                    r.diverged_frames,
                    r.non_finite_frames,
                    r.lost_frames,
                    r.skip_frames,
                ],
                r.missing_in_states_frames.clone(),
                r.missing_in_gt_frames.clone(),
                r.au_mae.keys().cloned().collect::<Vec<_>>(),
            )
        };
        assert_eq!(ints(&back), ints(&r));
    }
}
