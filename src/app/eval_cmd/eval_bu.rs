//! `facetrack eval bu DIR`: the BU head-pose experiment (paper §5), its metrics, report
//! and plots.

use super::*;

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
    let view = crate::app::view_of(&first)?;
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
