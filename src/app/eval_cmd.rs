//! The paper's experiments: `facetrack eval bu DIR` and `facetrack eval talking-face DIR`
//! ([`eval_bu`], [`eval_talking_face`]), with the paper's metrics and plots, the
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
// BU

/// The camera the BU sequences are tracked with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum BuCamera {
    /// OpenFace's intrinsics for BU: fx = fy = 500, cx = 160, cy = 120
    /// ([`OPENFACE_BU_CAMERA`]).
    OpenFace,
    /// The default camera of the frame size (focal = width), as `facetrack track`.
    Image,
}

/// Options of [`eval_bu`].
#[derive(Debug, Clone)]
pub struct BuEvalOptions {
    /// The folder of `NAME.avi` + `NAME.dat`.
    pub dir: PathBuf,
    /// Output folder.
    pub out: PathBuf,
    /// Candide-3 model file.
    pub model: Option<PathBuf>,
    /// Tracking camera.
    pub camera: BuCamera,
    /// Also run the sensitivity experiment.
    pub pose_noise: bool,
    /// Track at most this many frames of each sequence.
    pub max_frames: Option<usize>,
}

/// The pose-noise run of one BU sequence.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BuNoisy {
    /// The BU score with pose noise.
    pub score: BuSequenceReport,
    /// AU and point errors without pose noise (when `NAME.gt.csv` exists).
    pub clean_au: Option<EvalReport>,
    /// AU and point errors with pose noise (when `NAME.gt.csv` exists).
    pub noisy_au: Option<EvalReport>,
}

/// One BU sequence's results.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BuSequence {
    /// The score.
    pub score: BuSequenceReport,
    /// The Figure-2 plot.
    pub plot: PathBuf,
    /// The pose-noise run, with `--pose-noise`.
    pub noisy: Option<BuNoisy>,
}

/// What `facetrack eval bu` found.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BuEvalReport {
    /// Per sequence, by name.
    pub sequences: Vec<BuSequence>,
    /// Mean absolute error of pitch, yaw, roll over all frames pooled, degrees.
    pub mae_deg: [f64; 3],
    /// Mean of `mae_deg`.
    pub mae_mean_deg: f64,
    /// The same with pose noise, with `--pose-noise`.
    pub noisy_mae_deg: Option<[f64; 3]>,
    /// OpenFace 1.x's published MAE on BU uniform-light (pitch, yaw, roll).
    pub openface_mae_deg: [f64; 3],
    /// The camera used.
    pub camera: BuCamera,
    /// Whether the plots have text (a font was found).
    pub plots_have_text: bool,
    /// The JSON report.
    pub json: PathBuf,
}

/// The `NAME.avi` files of `dir` with their `NAME.dat`, sorted by name.
fn bu_sequences(dir: &Path) -> Result<Vec<(String, PathBuf, PathBuf)>, AppError> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).map_err(io_err(dir))? {
        let p = e.map_err(io_err(dir))?.path();
        if p.extension().and_then(|x| x.to_str()) != Some("avi") {
            continue;
        }
        let name = p
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("")
            .to_string();
        let dat = p.with_extension("dat");
        if !dat.is_file() {
            return Err(AppError::Other(format!(
                "{}: no ground truth {} beside it; each BU sequence NAME.avi needs NAME.dat",
                p.display(),
                dat.display()
            )));
        }
        out.push((name, p, dat));
    }
    out.sort();
    if out.is_empty() {
        return Err(AppError::Other(format!(
            "{}: no BU sequences (NAME.avi with NAME.dat) in this folder",
            dir.display()
        )));
    }
    Ok(out)
}

/// The state of frame 0 by the `auto` initialisation, re-expressed for `camera`: the
/// same rotation and animation, the distance scaled by the focal lengths and the model
/// origin kept at the same pixel. Written to `path` (RON) with the camera.
fn auto_init_for_camera(
    model: &FaceModel,
    video: &Path,
    camera: Camera,
    path: &Path,
) -> Result<(), AppError> {
    let mut reader = VideoReader::open(video)?;
    let first = reader
        .read_gray()?
        .ok_or_else(|| AppError::Other(format!("{}: the video has no frames", video.display())))?;
    let view = super::view_of(&first)?;
    let init = initialise::initialise(
        &InitSource::Auto,
        model,
        &view,
        &video.display().to_string(),
    )?
    .init;
    let own = Camera::for_image(first.width, first.height);
    let b = init.state();
    let (u, v) = (
        own.cx + own.focal * b[3] / b[5],
        own.cy - own.focal * b[4] / b[5],
    );
    let mut nb: State = b;
    nb[5] = b[5] * camera.focal / own.focal;
    nb[3] = (u - camera.cx) * nb[5] / camera.focal;
    nb[4] = -(v - camera.cy) * nb[5] / camera.focal;
    Init::from_state(&nb, &init.shape_units, Some(camera)).write(path)?;
    Ok(())
}

fn bu_figure(s: &BuSequenceReport, noisy: Option<&BuSequenceReport>) -> Figure {
    let names = ["pitch", "yaw", "roll"];
    let charts = (0..3)
        .map(|k| {
            let series = |v: &[[f64; 3]]| -> Vec<(f64, f64)> {
                v.iter()
                    .enumerate()
                    .map(|(t, a)| (t as f64, a[k]))
                    .collect()
            };
            let mut curves = vec![
                Curve::solid("ground truth", series(&s.gt_deg), 0),
                Curve::dashed("estimate", series(&s.est_deg), 1),
            ];
            if let Some(n) = noisy {
                curves.push(Curve::dashed("estimate, pose noise", series(&n.est_deg), 2));
            }
            Chart {
                title: format!("{}: {} (MAE {:.2}°)", s.name, names[k], s.mae_deg[k]),
                x_label: "frame".into(),
                y_label: format!("{} (deg)", names[k]),
                curves,
            }
        })
        .collect();
    Figure {
        width: 900,
        height: 780,
        charts,
    }
}

/// `facetrack eval bu DIR`: tracks every sequence (auto-initialised on frame 0), scores
/// it as OpenFace's scripts do ([`crate::eval::bu`]), plots `OUT/NAME-pose.png`
/// (the paper's Figure 2: estimate dashed, ground truth solid) and writes
/// `OUT/bu-report.json`.
pub fn eval_bu(opts: &BuEvalOptions) -> Result<BuEvalReport, AppError> {
    let model = FaceModel::load_default(opts.model.as_deref())?;
    let seqs = bu_sequences(&opts.dir)?;
    std::fs::create_dir_all(&opts.out).map_err(io_err(&opts.out))?;
    let mut results = Vec::new();
    let mut text = true;
    for (name, video, dat) in &seqs {
        let gt = bu::read_dat(dat).map_err(|e| AppError::Other(e.to_string()))?;
        let dir = opts.out.join(name);
        std::fs::create_dir_all(&dir).map_err(io_err(&dir))?;
        let init = match opts.camera {
            BuCamera::Image => InitSource::Auto,
            BuCamera::OpenFace => {
                let p = dir.join("init.ron");
                auto_init_for_camera(&model, video, OPENFACE_BU_CAMERA, &p)?;
                InitSource::File(p)
            }
        };
        let m = opts.model.as_deref();
        let est = track(
            video,
            init.clone(),
            &dir.join("clean"),
            m,
            None,
            opts.max_frames,
        )?;
        let rot = |rows: &[StateRow]| -> Vec<[f64; 3]> {
            rows.iter()
                .map(|r| [r.state[0], r.state[1], r.state[2]])
                .collect()
        };
        let score = bu::score_sequence(name, &gt, &rot(&est))
            .map_err(|e| AppError::Other(e.to_string()))?;
        let gt_csv = video.with_extension("gt.csv");
        let noisy = if opts.pose_noise {
            let nest = track(
                video,
                init,
                &dir.join("noisy"),
                m,
                Some(pose_noise(&model)),
                opts.max_frames,
            )?;
            Some(BuNoisy {
                score: bu::score_sequence(name, &gt, &rot(&nest))
                    .map_err(|e| AppError::Other(e.to_string()))?,
                clean_au: au_report(Some(&gt_csv), &est, &model)?,
                noisy_au: au_report(Some(&gt_csv), &nest, &model)?,
            })
        } else {
            None
        };
        let plot_path = opts.out.join(format!("{name}-pose.png"));
        let info = plot::write_png(
            &plot_path,
            &bu_figure(&score, noisy.as_ref().map(|n| &n.score)),
        )
        .map_err(plot_err)?;
        text &= info.text;
        results.push(BuSequence {
            score,
            plot: plot_path,
            noisy,
        });
    }
    let scores: Vec<BuSequenceReport> = results.iter().map(|r| r.score.clone()).collect();
    let mae = bu::pooled_mae(&scores).unwrap_or([f64::NAN; 3]);
    let noisy_mae = opts.pose_noise.then(|| {
        let n: Vec<BuSequenceReport> = results
            .iter()
            .filter_map(|r| r.noisy.as_ref().map(|n| n.score.clone()))
            .collect();
        bu::pooled_mae(&n).unwrap_or([f64::NAN; 3])
    });
    let json = opts.out.join("bu-report.json");
    let report = BuEvalReport {
        sequences: results,
        mae_deg: mae,
        mae_mean_deg: mae.iter().sum::<f64>() / 3.0,
        noisy_mae_deg: noisy_mae,
        openface_mae_deg: OPENFACE_BU_MAE_DEG,
        camera: opts.camera,
        plots_have_text: text,
        json: json.clone(),
    };
    write_json(&json, &report)?;
    Ok(report)
}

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

/// The BU report as a table (MAE in degrees).
pub fn format_bu(r: &BuEvalReport) -> String {
    let mut s = format!(
        "{:<28}{:>8}{:>8}{:>8}{:>8}\n",
        "MAE (deg)", "pitch", "yaw", "roll", "mean"
    );
    for q in &r.sequences {
        s += &mae_line(
            &format!("{} ({} frames)", q.score.name, q.score.frames),
            &q.score.mae_deg,
        );
        if let Some(n) = &q.noisy {
            s += &mae_line("  with pose noise", &n.score.mae_deg);
            au_lines(&mut s, n.clean_au.as_ref(), n.noisy_au.as_ref());
        }
        if let Some((g, e)) = q.score.length_mismatch {
            s += &format!("  note: {g} ground-truth rows (after the first), {e} tracked frames\n");
        }
    }
    s += &mae_line("all frames (ours)", &r.mae_deg);
    if let Some(n) = &r.noisy_mae_deg {
        s += &mae_line("all frames, pose noise", n);
    }
    let o = &r.openface_mae_deg;
    s += &format!(
        "{:<28}{:>8.2}{:>8.2}{:>8.2}{:>8.2}\n",
        "OpenFace 1.x (published)", o[0], o[1], o[2], OPENFACE_BU_MEAN_DEG
    );
    s
}

// ---------------------------------------------------------------------------------------
// Talking face

/// Options of [`eval_talking_face`].
#[derive(Debug, Clone)]
pub struct TalkingFaceOptions {
    /// The folder of `franck_NNNNN.jpg` + `.pts`.
    pub dir: PathBuf,
    /// Output folder.
    pub out: PathBuf,
    /// Frames `first..=last` by their number (`None`: all).
    pub frames: Option<(u64, u64)>,
    /// Candide-3 model file.
    pub model: Option<PathBuf>,
    /// Also run the sensitivity experiment.
    pub pose_noise: bool,
}

/// Parses `A..B` (B excluded, as a Rust range) or `A..=B` (B included) into `(A, last)`.
pub fn parse_frames(s: &str) -> Result<(u64, u64), String> {
    let bad = || format!("`{s}`: expected A..B (B excluded) or A..=B, e.g. 0..1720");
    let (a, b, incl) = if let Some((a, b)) = s.split_once("..=") {
        (a, b, true)
    } else {
        let (a, b) = s.split_once("..").ok_or_else(bad)?;
        (a, b, false)
    };
    let a: u64 = a.trim().parse().map_err(|_| bad())?;
    let b: u64 = b.trim().parse().map_err(|_| bad())?;
    let last = if incl { Some(b) } else { b.checked_sub(1) };
    match last {
        Some(l) if l >= a => Ok((a, l)),
        _ => Err(format!("`{s}`: the range is empty")),
    }
}

/// The point metric with and without pose noise.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TalkingFaceNoisy {
    /// The point metric with pose noise.
    pub points: PointReport,
    /// AU and vertex errors with pose noise (with `gt.csv`).
    pub au: Option<EvalReport>,
}

/// What `facetrack eval talking-face` found.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TalkingFaceReport {
    /// Frame numbers evaluated (first, last).
    pub first: u64,
    /// Last frame number.
    pub last: u64,
    /// The point metric (the paper's).
    pub points: PointReport,
    /// AU and vertex errors (when the folder has `gt.csv`).
    pub au: Option<EvalReport>,
    /// The pose-noise run.
    pub noisy: Option<TalkingFaceNoisy>,
    /// RMS residual of the landmark fit of the first frame, pixels.
    pub init_fit_rms_px: Option<f64>,
    /// Plots: per-frame std (Figure 4), per-point std.
    pub plots: Vec<PathBuf>,
    /// Whether the plots have text.
    pub plots_have_text: bool,
    /// The JSON report.
    pub json: PathBuf,
}

/// The `franck_NNNNN.jpg` of `dir` in `range`, by number, each with its `.pts`.
fn tf_frames(dir: &Path, range: Option<(u64, u64)>) -> Result<Vec<(u64, PathBuf)>, AppError> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).map_err(io_err(dir))? {
        let p = e.map_err(io_err(dir))?.path();
        let Some(name) = p.file_name().and_then(|n| n.to_str()) else {
            continue;
        };
        let Some(num) = name
            .strip_prefix("franck_")
            .and_then(|n| n.strip_suffix(".jpg"))
            .and_then(|n| n.parse::<u64>().ok())
        else {
            continue;
        };
        if range.is_some_and(|(a, b)| num < a || num > b) {
            continue;
        }
        out.push((num, p));
    }
    out.sort();
    if out.is_empty() {
        return Err(AppError::Other(format!(
            "{}: no franck_NNNNN.jpg frames{} in this folder",
            dir.display(),
            range
                .map(|(a, b)| format!(" numbered {a}..={b}"))
                .unwrap_or_default()
        )));
    }
    for w in out.windows(2) {
        if w[1].0 != w[0].0 + 1 {
            return Err(AppError::Other(format!(
                "{}: frames {} to {} are missing; the frames must be consecutive (use \
                 --frames A..B to pick a run)",
                dir.display(),
                w[0].0 + 1,
                w[1].0 - 1
            )));
        }
    }
    for (_, p) in &out {
        let pts = p.with_extension("pts");
        if !pts.is_file() {
            return Err(AppError::Other(format!(
                "{}: no annotation {} beside it",
                p.display(),
                pts.display()
            )));
        }
    }
    Ok(out)
}

/// Links (or copies) `frames` to `dir/%05d.jpg`, numbered from 0.
fn link_frames(frames: &[(u64, PathBuf)], dir: &Path) -> Result<PathBuf, AppError> {
    if dir.exists() {
        std::fs::remove_dir_all(dir).map_err(io_err(dir))?;
    }
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    for (i, (_, p)) in frames.iter().enumerate() {
        let dst = dir.join(format!("{i:05}.jpg"));
        let src = std::fs::canonicalize(p).map_err(io_err(p))?;
        if std::fs::hard_link(&src, &dst).is_err() {
            std::fs::copy(&src, &dst).map_err(io_err(&dst))?;
        }
    }
    Ok(dir.join("%05d.jpg"))
}

fn tf_figures(r: &PointReport, noisy: Option<&PointReport>, first: u64) -> [Figure; 2] {
    let frames = |p: &PointReport| -> Vec<(f64, f64)> {
        p.frame_std_px
            .iter()
            .enumerate()
            .map(|(t, v)| ((first + t as u64) as f64, *v))
            .collect()
    };
    let points = |p: &PointReport| -> Vec<(f64, f64)> {
        p.point_std_px
            .iter()
            .enumerate()
            .map(|(k, v)| (k as f64, *v))
            .collect()
    };
    let mut c1 = vec![Curve::solid("std over the points", frames(r), 0)];
    let mut c2 = vec![Curve::solid("std over the frames", points(r), 0)];
    if let Some(n) = noisy {
        c1.push(Curve::dashed("with pose noise", frames(n), 1));
        c2.push(Curve::dashed("with pose noise", points(n), 1));
    }
    [
        Figure {
            width: 900,
            height: 360,
            charts: vec![Chart {
                title: format!(
                    "standard deviation of the {} point distances per frame (mean {:.2} px)",
                    r.vertices.len(),
                    r.mean_std_px
                ),
                x_label: "frame".into(),
                y_label: "std (px)".into(),
                curves: c1,
            }],
        },
        Figure {
            width: 900,
            height: 360,
            charts: vec![Chart {
                title: "standard deviation of each point's distance over the sequence".into(),
                x_label: "scored point (order of FGNET_TO_IBUG)".into(),
                y_label: "std (px)".into(),
                curves: c2,
            }],
        },
    ]
}

/// `facetrack eval talking-face DIR`: initialises from the first frame's points (landmark
/// fit, through the iBUG order), tracks, and scores the paper's point metric
/// ([`crate::eval::talking_face`]); plots `OUT/talking-face-frame-std.png` (Figure 4) and
/// `OUT/talking-face-point-std.png`, writes `OUT/talking-face-report.json`.
pub fn eval_talking_face(opts: &TalkingFaceOptions) -> Result<TalkingFaceReport, AppError> {
    let model = FaceModel::load_default(opts.model.as_deref())?;
    let frames = tf_frames(&opts.dir, opts.frames)?;
    std::fs::create_dir_all(&opts.out).map_err(io_err(&opts.out))?;
    let read = |p: &Path| -> Result<Vec<[f64; 2]>, AppError> {
        crate::io::pts::read_pts(p).map_err(|e| AppError::Other(e.to_string()))
    };
    let gt: Vec<Vec<[f64; 2]>> = frames
        .iter()
        .map(|(_, p)| read(&p.with_extension("pts")))
        .collect::<Result<_, _>>()?;
    let first_pts = frames[0].1.with_extension("pts");
    tf::check_layout(&gt[0], &first_pts).map_err(|e| AppError::Other(e.to_string()))?;
    let init_pts = opts.out.join("init-ibug.pts");
    std::fs::write(&init_pts, format_pts(&tf::fgnet_to_ibug(&gt[0]))).map_err(io_err(&init_pts))?;
    let input = link_frames(&frames, &opts.out.join("frames"))?;
    // The landmark fit, once, for its residual; the tracker does it again from the file.
    let fit_rms = {
        let mut r = VideoReader::open(&input)?;
        let f = r
            .read_gray()?
            .ok_or_else(|| AppError::Other("no frames".into()))?;
        initialise::initialise(
            &InitSource::Landmarks(init_pts.clone()),
            &model,
            &super::view_of(&f)?,
            &input.display().to_string(),
        )?
        .fit_rms_px
    };
    let m = opts.model.as_deref();
    let first = frames[0].0;
    let last = frames[frames.len() - 1].0;
    let points = tf::scored_points();
    let gt_csv = opts.dir.join("gt.csv");
    let run = |name: &str,
               noise: Option<PoseNoise>|
     -> Result<(PointReport, Option<EvalReport>), AppError> {
        let est = track(
            &input,
            InitSource::Landmarks(init_pts.clone()),
            &opts.out.join(name),
            m,
            noise,
            None,
        )?;
        let verts: Vec<Vec<[f64; 2]>> = est.iter().map(|r| r.vertices.clone()).collect();
        let pr =
            tf::point_metric(&gt, &verts, &points).map_err(|e| AppError::Other(e.to_string()))?;
        let au = au_report(Some(&gt_csv), &shifted(est, first), &model)?;
        Ok((pr, au))
    };
    let (pr, au) = run("clean", None)?;
    let noisy = if opts.pose_noise {
        let (p, a) = run("noisy", Some(pose_noise(&model)))?;
        Some(TalkingFaceNoisy { points: p, au: a })
    } else {
        None
    };
    let mut plots = Vec::new();
    let mut text = true;
    let figs = tf_figures(&pr, noisy.as_ref().map(|n| &n.points), first);
    for (fig, name) in figs
        .iter()
        .zip(["talking-face-frame-std.png", "talking-face-point-std.png"])
    {
        let p = opts.out.join(name);
        text &= plot::write_png(&p, fig).map_err(plot_err)?.text;
        plots.push(p);
    }
    let json = opts.out.join("talking-face-report.json");
    let report = TalkingFaceReport {
        first,
        last,
        points: pr,
        au,
        noisy,
        init_fit_rms_px: fit_rms,
        plots,
        plots_have_text: text,
        json: json.clone(),
    };
    write_json(&json, &report)?;
    Ok(report)
}

/// The talking-face report as text.
pub fn format_talking_face(r: &TalkingFaceReport) -> String {
    let p = &r.points;
    let mut s = format!(
        "frames {}..={} ({} frames), {} scored points (FGNet → iBUG → Candide)\n",
        r.first,
        r.last,
        p.frames,
        p.vertices.len()
    );
    if let Some(rms) = r.init_fit_rms_px {
        s += &format!("landmark fit of frame {}: {rms:.2} px rms\n", r.first);
    }
    s += &format!(
        "point std per frame, mean over frames (paper's metric): {:.3} px\n\
         mean point distance: {:.3} px\n",
        p.mean_std_px, p.mean_distance_px
    );
    let (kmax, vmax) =
        p.point_std_px
            .iter()
            .enumerate()
            .fold(
                (0, f64::NEG_INFINITY),
                |a, (k, v)| if *v > a.1 { (k, *v) } else { a },
            );
    s += &format!(
        "largest per-point std over the sequence: {vmax:.3} px (FGNet point {})\n",
        p.fgnet_points.get(kmax).copied().unwrap_or(0)
    );
    if let Some(a) = &r.au {
        s += &format!(
            "against gt.csv: AU MAE mean {:.4}, rotation MAE {:.2}/{:.2}/{:.2} deg\n",
            a.au_mae_mean, a.rot_mae_deg[0], a.rot_mae_deg[1], a.rot_mae_deg[2]
        );
    }
    if let Some(n) = &r.noisy {
        s += &format!(
            "with pose noise (±{NOISE_ROT_DEG}°, ±{NOISE_TRANS_PCT} % of the head width): \
             point std {:.3} px, mean distance {:.3} px\n",
            n.points.mean_std_px, n.points.mean_distance_px
        );
        au_lines(&mut s, r.au.as_ref(), n.au.as_ref());
    }
    s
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
