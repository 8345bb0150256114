//! Pictures of a tracking run: the pose and the animation parameters over time, beside
//! states.csv, against the ground truth when one is given (like the paper's Figure 2).
//!
//! - `pose.png`: rotations (degrees), tx and ty, tz (model units);
//! - `animation.png`: the mouth (parameters 1–4), the brows (5–6), the eyes (7–9).
//!
//! Estimates are drawn dashed and the ground truth solid in the same colour; lost frames
//! (non-finite states) break the estimate's line.

use std::path::{Path, PathBuf};

use super::AppError;
use crate::io::states_csv::{read_states, StateRow};
use crate::model::ANIM_NAMES;
use crate::plot::{write_png, Chart, Curve, Figure};

/// The state columns of one chart: (index in the state, name); rotations are converted
/// to degrees.
type Panel = (&'static str, &'static str, &'static [(usize, &'static str)]);

const POSE: [Panel; 3] = [
    ("rotation", "degrees", &[(0, "rx"), (1, "ry"), (2, "rz")]),
    ("translation", "model units", &[(3, "tx"), (4, "ty")]),
    ("depth", "model units", &[(5, "tz")]),
];

const ANIMATION: [Panel; 3] = [
    (
        "mouth",
        "parameter",
        &[
            (6, ANIM_NAMES[0]),
            (7, ANIM_NAMES[1]),
            (8, ANIM_NAMES[2]),
            (9, ANIM_NAMES[3]),
        ],
    ),
    (
        "brows",
        "parameter",
        &[(10, ANIM_NAMES[4]), (11, ANIM_NAMES[5])],
    ),
    (
        "eyes",
        "parameter",
        &[
            (12, ANIM_NAMES[6]),
            (13, ANIM_NAMES[7]),
            (14, ANIM_NAMES[8]),
        ],
    ),
];

/// The points of state column `i` over frames (rotations in degrees).
fn series(rows: &[StateRow], i: usize) -> Vec<(f64, f64)> {
    rows.iter()
        .map(|r| {
            let v = r.state[i];
            (r.frame as f64, if i < 3 { v.to_degrees() } else { v })
        })
        .collect()
}

fn figure(rows: &[StateRow], gt: Option<&[StateRow]>, panels: &[Panel]) -> Figure {
    let charts = panels
        .iter()
        .map(|(title, unit, cols)| {
            let mut curves = Vec::new();
            for (c, &(i, name)) in cols.iter().enumerate() {
                if let Some(gt) = gt {
                    curves.push(Curve::solid(format!("{name} truth"), series(gt, i), c));
                    curves.push(Curve::dashed(name.to_string(), series(rows, i), c));
                } else {
                    curves.push(Curve::solid(name.to_string(), series(rows, i), c));
                }
            }
            Chart {
                title: title.to_string(),
                x_label: "frame".into(),
                y_label: unit.to_string(),
                curves,
            }
        })
        .collect();
    Figure {
        width: 1000,
        height: 900,
        charts,
    }
}

/// Writes `pose.png` and `animation.png` beside `states` (a states.csv), with the
/// ground truth of `gt` (a gt.csv) if given; returns the files written and whether
/// their text could be drawn (a font was found).
pub fn plot_states(states: &Path, gt: Option<&Path>) -> Result<(Vec<PathBuf>, bool), AppError> {
    let rows = read_states(states)?;
    let gt_rows = gt.map(read_states).transpose()?;
    let dir = states.parent().unwrap_or(Path::new("."));
    let mut written = Vec::new();
    let mut text = true;
    for (name, panels) in [("pose.png", &POSE), ("animation.png", &ANIMATION)] {
        let path = dir.join(name);
        let info = write_png(&path, &figure(&rows, gt_rows.as_deref(), panels))
            .map_err(|e| AppError::Other(e.to_string()))?;
        text &= info.text;
        written.push(info.path);
    }
    Ok((written, text))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::states_csv::{StatesWriter, Status};
    use crate::model::{N_STATE, N_VERTICES};

    fn row(frame: u64, v: f64) -> StateRow {
        let mut state = [v; N_STATE];
        state[5] = 5.0;
        StateRow {
            frame,
            status: if v.is_nan() {
                Status::Lost
            } else {
                Status::Tracked
            },
            state,
            residuals: [0.0; 3],
            vertices: vec![[0.0; 2]; N_VERTICES],
        }
    }

    #[test]
    fn both_pictures_are_written_with_their_size_and_curves_per_column() {
        let dir = std::env::temp_dir().join(format!("ft-plots-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let states = dir.join("states.csv");
        let mut w = StatesWriter::create(&states).unwrap();
        for f in 0..30u64 {
            // A lost stretch in the middle.
            let v = if (10..15).contains(&f) {
                f64::NAN
            } else {
                (f as f64 / 10.0).sin() * 0.1
            };
            w.write(&row(f, v)).unwrap();
        }
        w.flush().unwrap();
        drop(w);
        let (files, _) = plot_states(&states, Some(&states)).unwrap();
        assert_eq!(files, vec![dir.join("pose.png"), dir.join("animation.png")]);
        for f in &files {
            let img = image::open(f).unwrap();
            assert_eq!((img.width(), img.height()), (1000, 900), "{}", f.display());
        }
        // With ground truth, each column is two curves, truth solid, estimate dashed.
        let rows = read_states(&states).unwrap();
        let fig = figure(&rows, Some(&rows), &POSE);
        assert_eq!(fig.charts[0].curves.len(), 6);
        assert!(!fig.charts[0].curves[0].dashed && fig.charts[0].curves[1].dashed);
        // Rotations in degrees; the lost frames are NaN points (a break in the line).
        let rx = &fig.charts[0].curves[1].points;
        assert!((rx[5].1 - (0.5f64.sin() * 0.1).to_degrees()).abs() < 1e-3);
        assert!(rx[12].1.is_nan());
        let fig = figure(&rows, None, &ANIMATION);
        let n: usize = fig.charts.iter().map(|c| c.curves.len()).sum();
        assert_eq!(n, 9, "one curve per animation parameter");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
