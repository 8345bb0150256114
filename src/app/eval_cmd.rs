//! The paper's experiments: `facetrack eval bu DIR` and `facetrack eval talking-face DIR`
//! ([`eval_bu()`], [`eval_talking_face()`]), with the paper's metrics and plots, the
//! sensitivity experiment (`--pose-noise`), and the fixtures of `facetrack synth --format
//! bu|talking-face` ([`synth_fixture`]) that let both run on sequences with a known
//! answer.
//!
//! **Pose noise.** With `--pose-noise` every sequence is tracked a second time with the
//! pose noise of the paper's §5 (uniform, ±3° on each rotation and ±10 % of the head
//! width on each translation, added before the animation SFIs: the same
//! [`PoseNoise`] as [`super::sensitivity`]), and both runs are scored. When the data
//! set folder has the true states (`gt.csv`, as the fixtures do), the animation-parameter
//! and vertex point errors of both runs are reported too ([`crate::eval::evaluate`]).

use std::path::{Path, PathBuf};

use crate::eval::bu::{
    self, BuSequenceReport, OPENFACE_BU_CAMERA, OPENFACE_BU_MAE_DEG, OPENFACE_BU_MEAN_DEG,
};
use crate::eval::landmarks::{self as lm, LandmarkReport};
use crate::eval::talking_face::{self as tf, PointReport};
use crate::eval::{self, EvalOptions, EvalReport};
use crate::fit::CORRESPONDENCES;
use crate::io::init::Init;
use crate::io::states_csv::{self, StateRow, StatesWriter, Status};
use crate::model::{Camera, FaceModel, State};
use crate::plot::{self, Chart, Curve, Figure};
use crate::synth::formats::{format_pts, SynthFormat, BU_INCHES_PER_UNIT};
use crate::track::{PoseNoise, TrackerConfig};
use crate::video::{Codec, VideoReader, VideoWriter};

use super::initialise::{self, InitSource};
use super::{
    default_background, io_err, read_background_spec, row, track_video, AppError, SynthArgs,
    TrackOptions,
};

mod eval_bu;
mod eval_talking_face;

pub use eval_bu::{eval_bu, format_bu, BuCamera, BuEvalOptions, BuEvalReport, BuNoisy, BuSequence};
pub use eval_talking_face::{
    eval_talking_face, format_talking_face, parse_frames, TalkingFaceNoisy, TalkingFaceOptions,
    TalkingFaceReport,
};

fn mae_line(label: &str, v: &[f64; 3]) -> String {
    format!(
        "{label:<28}{:>8.2}{:>8.2}{:>8.2}{:>8.2}\n",
        v[0],
        v[1],
        v[2],
        (v[0] + v[1] + v[2]) / 3.0
    )
}

fn au_lines(s: &mut String, clean: Option<&EvalReport>, noisy: Option<&EvalReport>) {
    if let (Some(c), Some(n)) = (clean, noisy) {
        s.push_str(&format!(
            "  AU MAE mean {:.4} without, {:.4} with pose noise; vertex point std {:.3} / {:.3} px\n",
            c.au_mae_mean, n.au_mae_mean, c.point_std_px, n.point_std_px
        ));
    }
}

/// Rotation noise of the sensitivity experiment, degrees (paper §5).
pub const NOISE_ROT_DEG: f64 = 3.0;
/// Translation noise of the sensitivity experiment, percent of the head width (§5).
pub const NOISE_TRANS_PCT: f64 = 10.0;

fn pose_noise(model: &FaceModel) -> PoseNoise {
    PoseNoise {
        rot: NOISE_ROT_DEG.to_radians(),
        trans: NOISE_TRANS_PCT / 100.0 * model.face_width(),
    }
}

// ---------------------------------------------------------------------------------------
// Fixtures

/// What [`synth_fixture`] wrote.
#[derive(Debug, Clone)]
pub struct FixtureSummary {
    /// The files written (the frames of a talking-face fixture as one pattern).
    pub files: Vec<PathBuf>,
    /// Frames rendered.
    pub frames: usize,
}

/// The iBUG points that have no Candide vertex, as means of iBUG points that have one:
/// the fixture's annotation of those points (never scored).
const FIXTURE_IBUG_FILL: [(usize, [usize; 2]); 22] = [
    (1, [0, 2]),
    (3, [2, 4]),
    (5, [4, 7]),
    (6, [4, 7]),
    (10, [9, 12]),
    (11, [9, 12]),
    (13, [12, 14]),
    (15, [14, 16]),
    (18, [17, 19]),
    (20, [19, 21]),
    (23, [22, 24]),
    (25, [24, 26]),
    (27, [28, 28]),
    (29, [28, 30]),
    (50, [49, 51]),
    (52, [51, 53]),
    (56, [55, 57]),
    (58, [57, 59]),
    (61, [60, 62]),
    (63, [62, 64]),
    (65, [64, 66]),
    (67, [66, 60]),
];

/// 68 iBUG points of projected vertices `proj`: the Candide vertex of each corresponding
/// point, [`FIXTURE_IBUG_FILL`] for the others.
fn ibug_points(proj: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let mut p = vec![[f64::NAN; 2]; crate::io::pts::N_PTS];
    for &(i, v) in &CORRESPONDENCES {
        p[i] = proj[v];
    }
    for (i, [a, b]) in FIXTURE_IBUG_FILL {
        p[i] = [(p[a][0] + p[b][0]) / 2.0, (p[a][1] + p[b][1]) / 2.0];
    }
    p
}

/// `facetrack synth --format bu|talking-face`: renders `args.scenario` into `args.out`
/// in a data set's layout (see [`crate::synth::formats`]). BU: `NAME.avi` (320×240 unless
/// `args.size`), `NAME.dat`, `NAME.gt.csv`, NAME the scenario. Talking face:
/// `franck_NNNNN.jpg` / `.pts` (360×288 unless `args.size`), `gt.csv`.
pub fn synth_fixture(args: &SynthArgs, format: SynthFormat) -> Result<FixtureSummary, AppError> {
    if format == SynthFormat::Native {
        let s = super::synth_scenario(args)?;
        return Ok(FixtureSummary {
            files: vec![s.video, s.gt, s.init],
            frames: s.frames,
        });
    }
    let model = FaceModel::load_default(args.model.as_deref())?;
    let scenario = crate::synth::scenario(&args.scenario)?;
    let texture = crate::synth::TextureSource::from_still(
        &model,
        &args.texture,
        args.texture.with_extension("pts"),
    )?;
    let background = match &args.background {
        Some(spec) => read_background_spec(spec)?,
        None => default_background()?,
    };
    let (width, height, face) = match (format, args.size) {
        (_, Some((w, h))) => (w, h, 0.4 * w as f64),
        (SynthFormat::Bu, None) => (320, 240, 110.0),
        _ => (360, 288, 150.0),
    };
    let opts = crate::synth::SynthOptions {
        seed: args.seed,
        frames: args.frames,
        width,
        height,
        face_width_px: face,
        ..crate::synth::SynthOptions::default()
    };
    std::fs::create_dir_all(&args.out).map_err(io_err(&args.out))?;
    let gs = model.shape(&texture.shape_units);
    let camera = Camera::for_image(width, height);
    let mut proj = vec![[0.0; 2]; crate::model::N_VERTICES];
    let name = &args.scenario;
    let mut files = Vec::new();
    let info = match format {
        SynthFormat::Bu => {
            let video = args.out.join(format!("{name}.avi"));
            let dat = args.out.join(format!("{name}.dat"));
            let gt = args.out.join(format!("{name}.gt.csv"));
            let mut writer = VideoWriter::create(&video, 30.0, width, height, Codec::Mjpg)?;
            let mut gtw = StatesWriter::create(&gt)?;
            let mut text = String::new();
            let info = crate::synth::generate(
                &model,
                &scenario,
                &texture,
                &background,
                &opts,
                |i, frame, b| {
                    writer.write(super::view_of(frame)?)?;
                    model.project(&gs, b, &camera, &mut proj);
                    gtw.write(&row(i as u64, Status::Gt, b, &[0.0; 3], &proj))?;
                    if i == 0 {
                        // The first row, which the scorer skips.
                        text += &(bu::format_dat_row(0.0, b, BU_INCHES_PER_UNIT) + "\n");
                    }
                    text += &(bu::format_dat_row((i + 1) as f64, b, BU_INCHES_PER_UNIT) + "\n");
                    Ok::<(), AppError>(())
                },
            )?;
            writer.finish()?;
            gtw.flush()?;
            std::fs::write(&dat, text).map_err(io_err(&dat))?;
            files.extend([video, dat, gt]);
            info
        }
        _ => {
            let gt = args.out.join("gt.csv");
            let mut gtw = StatesWriter::create(&gt)?;
            let out = &args.out;
            let info = crate::synth::generate(
                &model,
                &scenario,
                &texture,
                &background,
                &opts,
                |i, frame, b| {
                    let jpg = out.join(format!("franck_{i:05}.jpg"));
                    crate::video::write_image(&jpg, super::view_of(frame)?)?;
                    model.project(&gs, b, &camera, &mut proj);
                    let fgnet = tf::ibug_to_fgnet(&ibug_points(&proj));
                    let pts = jpg.with_extension("pts");
                    std::fs::write(&pts, format_pts(&fgnet)).map_err(io_err(&pts))?;
                    gtw.write(&row(i as u64, Status::Gt, b, &[0.0; 3], &proj))?;
                    Ok::<(), AppError>(())
                },
            )?;
            gtw.flush()?;
            files.extend([
                args.out.join("franck_%05d.jpg"),
                args.out.join("franck_%05d.pts"),
                gt,
            ]);
            info
        }
    };
    Ok(FixtureSummary {
        files,
        frames: info.frames,
    })
}

// ---------------------------------------------------------------------------------------
// Shared

/// Rows of states.csv with their frame numbers shifted by `offset`.
fn shifted(mut rows: Vec<StateRow>, offset: u64) -> Vec<StateRow> {
    for r in &mut rows {
        r.frame += offset;
    }
    rows
}

/// AU and vertex errors against a gt.csv, if there is one.
fn au_report(
    gt: Option<&Path>,
    est: &[StateRow],
    model: &FaceModel,
) -> Result<Option<EvalReport>, AppError> {
    let Some(gt) = gt.filter(|p| p.is_file()) else {
        return Ok(None);
    };
    let gt_rows = states_csv::read_states(gt)?;
    let opts = EvalOptions::new(model.face_width());
    Ok(Some(eval::evaluate(&gt_rows, est, &opts)?))
}

fn write_json<T: serde::Serialize>(path: &Path, value: &T) -> Result<(), AppError> {
    let text = serde_json::to_string_pretty(value).map_err(|e| AppError::Other(e.to_string()))?;
    crate::io::write_atomic(path, (text + "\n").as_bytes()).map_err(io_err(path))
}

fn plot_err(e: plot::PlotError) -> AppError {
    AppError::Other(e.to_string())
}

/// Tracks `input` from `init` into `out` (states.csv), optionally with pose noise.
fn track(
    input: &Path,
    init: InitSource,
    out: &Path,
    model: Option<&Path>,
    noise: Option<PoseNoise>,
    max_frames: Option<usize>,
) -> Result<Vec<StateRow>, AppError> {
    let s = track_video(&TrackOptions {
        input: input.to_path_buf(),
        init,
        out: out.to_path_buf(),
        model: model.map(Path::to_path_buf),
        config: TrackerConfig::default(),
        save_model: None,
        load_model: None,
        pose_noise: noise,
        max_frames,
        overlay: None,
        session: super::session::SessionOptions::default(),
        jsonl: false,
    })?;
    Ok(states_csv::read_states(&s.states)?)
}

// ---------------------------------------------------------------------------------------
// Landmarks

/// What `facetrack eval landmarks` scores against the reference.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub enum LandmarkEstimate {
    /// A tracker's states.csv (its vertices through [`CORRESPONDENCES`]).
    States(PathBuf),
    /// Another landmark reference (two landmarkers measured against each other).
    Reference(PathBuf),
}

/// Options of [`eval_landmarks`].
#[derive(Debug, Clone)]
pub struct LandmarksEvalOptions {
    /// The reference (`tools/make-references`, [`crate::eval::landmarks`]).
    pub reference: PathBuf,
    /// What is scored.
    pub estimate: LandmarkEstimate,
    /// Also score the model floor (a landmark fit to every reference frame).
    pub floor: bool,
    /// Candide-3 model file (for the floor).
    pub model: Option<PathBuf>,
    /// Write the reports (with the per-frame NME) here.
    pub json: Option<PathBuf>,
}

/// What `facetrack eval landmarks` found.
#[derive(Debug, Clone, serde::Serialize)]
pub struct LandmarksEvalReport {
    /// The reference file.
    pub reference: PathBuf,
    /// What was scored.
    pub estimate: LandmarkEstimate,
    /// The estimate's score.
    pub report: LandmarkReport,
    /// The model floor's score, with [`LandmarksEvalOptions::floor`].
    pub floor: Option<LandmarkReport>,
}

/// `facetrack eval landmarks`: NME of states.csv (or another reference) against a
/// landmark reference, and optionally the model floor; see [`crate::eval::landmarks`].
pub fn eval_landmarks(opts: &LandmarksEvalOptions) -> Result<LandmarksEvalReport, AppError> {
    let reference = lm::read_reference(&opts.reference)?;
    let est = match &opts.estimate {
        LandmarkEstimate::States(p) => lm::estimate_from_states(&states_csv::read_states(p)?),
        LandmarkEstimate::Reference(p) => lm::estimate_from_reference(&lm::read_reference(p)?),
    };
    let report = lm::score(&reference, &est)?;
    let floor = if opts.floor {
        let model = FaceModel::load_default(opts.model.as_deref())?;
        Some(lm::score(
            &reference,
            &lm::floor_estimate(&model, &reference)?,
        )?)
    } else {
        None
    };
    let r = LandmarksEvalReport {
        reference: opts.reference.clone(),
        estimate: opts.estimate.clone(),
        report,
        floor,
    };
    if let Some(j) = &opts.json {
        write_json(j, &r)?;
    }
    Ok(r)
}

/// The landmark report as a table: the estimate, and the floor beside it if scored.
pub fn format_landmarks(r: &LandmarksEvalReport) -> String {
    let name = match &r.estimate {
        LandmarkEstimate::States(_) => "tracker",
        LandmarkEstimate::Reference(_) => "landmarker",
    };
    let mut cols = vec![(name, &r.report)];
    if let Some(f) = &r.floor {
        cols.push(("model floor", f));
    }
    let mut s = format!("against {}\n", r.reference.display());
    s += &lm::format_reports(&cols);
    if let Some(f) = &r.floor {
        s += &format!(
            "tracker / floor (mean NME): {:.2}x\n",
            r.report.nme_mean_pct / f.nme_mean_pct
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_ranges() {
        assert_eq!(parse_frames("0..10"), Ok((0, 9)));
        assert_eq!(parse_frames("5..=7"), Ok((5, 7)));
        assert!(parse_frames("5..5").unwrap_err().contains("empty"));
        assert!(parse_frames("a..5").unwrap_err().contains("expected A..B"));
    }

    #[test]
    fn fixture_points_fill_every_ibug_point() {
        let proj: Vec<[f64; 2]> = (0..crate::model::N_VERTICES)
            .map(|v| [v as f64, 2.0 * v as f64])
            .collect();
        let p = ibug_points(&proj);
        assert!(p.iter().all(|q| q[0].is_finite() && q[1].is_finite()));
        // The scored FGNet points of a fixture are their vertices exactly.
        let f = tf::ibug_to_fgnet(&p);
        for (k, v) in tf::scored_points() {
            assert_eq!(f[k], proj[v], "FGNet {k}");
        }
    }
}
