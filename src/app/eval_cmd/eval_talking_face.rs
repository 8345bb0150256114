//! `facetrack eval talking-face DIR`: the FGNet talking-face experiment (paper §5), its
//! point errors, report and plots.

use super::*;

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
            &crate::app::view_of(&f)?,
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
