//! `facetrack bench`: medians of the tracker's hot paths on a rendered sequence, against
//! the paper's 46 ms per frame and 23.2 s of training (3.0 GHz P4 + GPU texture mapping).

use std::time::Instant;

use serde::Serialize;

use super::{rendered_sequence, view_of, AppError, RenderedSequence};
use crate::frame::{Frame, PixelFormat};
use crate::model::FaceModel;
use crate::track::{Tracker, TrackerConfig};

/// The paper's per-frame tracking time, milliseconds.
pub const PAPER_FRAME_MS: f64 = 46.0;
/// The paper's training time, seconds.
pub const PAPER_TRAIN_S: f64 = 23.2;

/// One benchmark line.
#[derive(Debug, Clone, Serialize)]
pub struct BenchLine {
    /// What was measured.
    pub name: String,
    /// Median, microseconds.
    pub median_us: f64,
    /// 10th percentile, microseconds.
    pub p10_us: f64,
    /// 90th percentile, microseconds.
    pub p90_us: f64,
    /// Samples.
    pub runs: usize,
    /// Paper time / our median, where the paper gives one.
    pub speedup_vs_paper: Option<f64>,
}

/// The whole report.
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    /// Lines in table order.
    pub lines: Vec<BenchLine>,
    /// Frame size used.
    pub frame_size: [usize; 2],
    /// Patch lengths per SFI.
    pub patch_lengths: Vec<usize>,
}

fn line(name: &str, mut us: Vec<f64>, paper_us: Option<f64>) -> BenchLine {
    us.sort_by(|a, b| a.total_cmp(b));
    let q = |p: f64| us[((us.len() - 1) as f64 * p).round() as usize];
    let median = q(0.5);
    BenchLine {
        name: name.to_string(),
        median_us: median,
        p10_us: q(0.1),
        p90_us: q(0.9),
        runs: us.len(),
        speedup_vs_paper: paper_us.map(|p| p / median),
    }
}

fn time<F: FnMut()>(runs: usize, mut f: F) -> Vec<f64> {
    (0..runs)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e6
        })
        .collect()
}

/// Runs the benchmark (`runs` repetitions per median).
pub fn run(model_path: Option<&std::path::Path>, runs: usize) -> Result<BenchReport, AppError> {
    let runs = runs.max(5);
    let model = FaceModel::load_default(model_path)?;
    let RenderedSequence {
        frames,
        states,
        texture,
        ..
    } = rendered_sequence(&model, "yaw-sweep", Some(100))?;
    let f0 = view_of(&frames[0])?;
    let camera = crate::model::Camera::for_image(f0.width(), f0.height());
    let config = TrackerConfig::default();
    let train = || {
        Tracker::train(
            &model,
            &f0,
            &states[0],
            &texture.shape_units,
            camera,
            config.clone(),
        )
    };
    let tracker = train()?;
    let mut lines = Vec::new();
    // Per-SFI warp at b0.
    let pts = tracker.clone().project_vertices(&states[0]);
    for sfi in tracker.sfis() {
        let mut out = vec![0.0f32; sfi.template.len()];
        let us = time(runs * 10, || {
            let _ = sfi.template.warp(&f0, &pts, config.normalisation, &mut out);
        });
        lines.push(line(
            &format!(
                "warp {} ({} px)",
                sfi.template.spec().name,
                sfi.template.len()
            ),
            us,
            None,
        ));
    }
    for sfi in tracker.sfis() {
        let r = vec![0.5f32; sfi.template.len()];
        let mut d = vec![0.0f64; sfi.params.len()];
        let us = time(runs * 10, || sfi.g.apply_unchecked(&r, &mut d));
        lines.push(line(
            &format!(
                "CCA update {} ({}x{})",
                sfi.template.spec().name,
                sfi.template.len(),
                sfi.params.len()
            ),
            us,
            None,
        ));
    }
    // Per-frame tracking over the sequence, repeated.
    let views: Vec<_> = frames.iter().map(view_of).collect::<Result<_, _>>()?;
    let mut per_frame = Vec::new();
    let passes = (runs / views.len()).max(3);
    for _ in 0..passes {
        let mut t = tracker.clone();
        for v in &views[1..] {
            let s = Instant::now();
            t.track(v)?;
            per_frame.push(s.elapsed().as_secs_f64() * 1e6);
        }
    }
    lines.push(line(
        "track one frame (3 SFIs x 5 iterations + reference update)",
        per_frame,
        Some(PAPER_FRAME_MS * 1e3),
    ));
    // Video gives the tracker BGR frames: the same frames as 3-channel BGR.
    let colour: Vec<Frame> = frames.iter().map(gray_to_bgr).collect();
    let colour_views: Vec<_> = colour.iter().map(view_of).collect::<Result<_, _>>()?;
    let mut per_frame = Vec::new();
    for _ in 0..passes {
        let mut t = tracker.clone();
        for v in &colour_views[1..] {
            let s = Instant::now();
            t.track(v)?;
            per_frame.push(s.elapsed().as_secs_f64() * 1e6);
        }
    }
    lines.push(line(
        "track one BGR frame (the same frames, 3 channels, as from video)",
        per_frame,
        Some(PAPER_FRAME_MS * 1e3),
    ));
    let mut train_us = Vec::new();
    for _ in 0..5 {
        let s = Instant::now();
        train()?;
        train_us.push(s.elapsed().as_secs_f64() * 1e6);
    }
    lines.push(line(
        "train all three SFIs (757 samples)",
        train_us,
        Some(PAPER_TRAIN_S * 1e6),
    ));
    // The 68-point landmarker (the drift correction's call): loading its model, and one
    // prediction in the box of the tracked face (the square around its projected mesh).
    // Parsed from the .dat (no cache), and read from the cache's binary copy
    // (`landmarks::cache`, written by the first load of a benchmark-own cache directory).
    let lm_path = crate::landmarks::model_path(None);
    let cache_dir = std::env::temp_dir().join(format!("facetrack-bench-{}", std::process::id()));
    let load = |cache: Option<&std::path::Path>| {
        crate::landmarks::ShapePredictor::load_cached(&lm_path, cache)
            .map_err(|e| AppError::Other(e.to_string()))
    };
    let mut parse_us = Vec::new();
    let mut copy_us = Vec::new();
    for _ in 0..3 {
        let s = Instant::now();
        load(None)?;
        parse_us.push(s.elapsed().as_secs_f64() * 1e6);
    }
    load(Some(&cache_dir))?;
    for _ in 0..3 {
        let s = Instant::now();
        let (_, how) = load(Some(&cache_dir))?;
        copy_us.push(s.elapsed().as_secs_f64() * 1e6);
        if how != crate::landmarks::cache::Loaded::FromCopy {
            let _ = std::fs::remove_dir_all(&cache_dir);
            return Err(AppError::Other(format!(
                "{}: the landmark model's copy was not used ({how:?})",
                cache_dir.display()
            )));
        }
    }
    let _ = std::fs::remove_dir_all(&cache_dir);
    lines.push(line(
        "load the 68-point landmark model: parse the .dat",
        parse_us,
        None,
    ));
    lines.push(line(
        "load the 68-point landmark model: its cached copy",
        copy_us,
        None,
    ));
    let (sp, _) = load(None)?;
    let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
    for p in &pts {
        (x0, y0, x1, y1) = (x0.min(p[0]), y0.min(p[1]), x1.max(p[0]), y1.max(p[1]));
    }
    let side = (x1 - x0).max(y1 - y0);
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let bx = crate::landmarks::LandmarkBox {
        left: cx - side / 2.0,
        top: cy - side / 2.0,
        right: cx + side / 2.0,
        bottom: cy + side / 2.0,
    };
    let mut failed = None;
    let us = time(runs * 10, || {
        if let Err(e) = sp.predict(&f0, &bx) {
            failed = Some(e);
        }
    });
    if let Some(e) = failed {
        return Err(AppError::Other(e.to_string()));
    }
    lines.push(line(
        &format!(
            "68 landmarks in the tracked box ({:.0} px, 15 levels x 500 trees)",
            side
        ),
        us,
        None,
    ));
    // The same from a cold cache, as in a pipeline between two checks (the frames and the
    // chain's work in between evict the leaves read): 64 MB, twice the last-level cache
    // of this machine, written before each call (not timed); alternated call by call with
    // the same on the copy of the leaves on huge pages that the landmarks stage reads
    // (ShapePredictor::on_huge_pages).
    let mut copy_us = Vec::new();
    let mut huge = None;
    for _ in 0..5 {
        let t = Instant::now();
        let h = sp.on_huge_pages();
        copy_us.push(t.elapsed().as_secs_f64() * 1e6);
        huge = h.ok();
    }
    let mut evict = vec![1u8; 64 << 20];
    let mut failed = None;
    let (mut cold, mut cold_huge) = (Vec::with_capacity(runs), Vec::with_capacity(runs));
    for i in 0..2 * runs {
        let on_huge = i % 2 == 1;
        let Some(p) = (if on_huge { huge.as_ref() } else { Some(&sp) }) else {
            continue;
        };
        for line in evict.chunks_mut(64) {
            line[0] = line[0].wrapping_add(i as u8);
        }
        std::hint::black_box(&evict);
        let t = Instant::now();
        if let Err(e) = p.predict(&f0, &bx) {
            failed = Some(e);
        }
        let us = t.elapsed().as_secs_f64() * 1e6;
        if on_huge {
            cold_huge.push(us);
        } else {
            cold.push(us);
        }
    }
    drop(evict);
    if let Some(e) = failed {
        return Err(AppError::Other(e.to_string()));
    }
    lines.push(line(
        "the same 68 landmarks, the model out of the cache (64 MB written before each)",
        cold,
        None,
    ));
    if huge.is_some() {
        lines.push(line(
            "the same, out of the cache, its leaves on huge pages (the landmarks stage's)",
            cold_huge,
            None,
        ));
        lines.push(line(
            "copy the 68-point model's leaves onto huge pages (65 MB)",
            copy_us,
            None,
        ));
    }
    // A drift-correction check (`correct::observe`): the prediction above and the fits
    // to its points, from a tracked state a little off the face's (1° pitch, 1 % depth),
    // with the person's shape held and with its shape units fitted too (a track that
    // learns its shape).
    let subject = crate::track::correct::Subject::of(&tracker);
    let mut start = states[0];
    start[0] += 1f64.to_radians();
    start[5] *= 1.01;
    for (learn, what) in [(false, "the shape held"), (true, "the shape learned")] {
        let mut failed = None;
        let us = time(runs * 10, || {
            if let Err(e) = crate::track::correct::observe(&sp, &subject, &f0, 0, &start, learn) {
                failed = Some(e);
            }
        });
        if let Some(e) = failed {
            return Err(AppError::Other(e.to_string()));
        }
        lines.push(line(
            &format!("a drift-correction check: the 68 landmarks and the fits, {what}"),
            us,
            None,
        ));
    }
    Ok(BenchReport {
        lines,
        frame_size: [f0.width(), f0.height()],
        patch_lengths: tracker.sfis().iter().map(|s| s.template.len()).collect(),
    })
}

/// A packed BGR copy of a gray frame (B = G = R).
fn gray_to_bgr(f: &Frame) -> Frame {
    let mut data = Vec::with_capacity(3 * f.width * f.height);
    for y in 0..f.height {
        for &g in &f.data[y * f.stride..y * f.stride + f.width] {
            data.extend_from_slice(&[g, g, g]);
        }
    }
    Frame {
        width: f.width,
        height: f.height,
        stride: 3 * f.width,
        format: PixelFormat::Bgr8,
        data,
    }
}

/// The human table.
pub fn format_table(r: &BenchReport) -> String {
    let mut s = format!(
        "facetrack bench ({}x{} frames, single thread)\n{:<62} {:>11} {:>11} {:>11} {:>14}\n",
        r.frame_size[0], r.frame_size[1], "what", "median µs", "p10 µs", "p90 µs", "vs paper"
    );
    for l in &r.lines {
        let paper = l
            .speedup_vs_paper
            .map(|x| format!("{x:.0}x faster"))
            .unwrap_or_default();
        s += &format!(
            "{:<62} {:>11.2} {:>11.2} {:>11.2} {:>14}\n",
            l.name, l.median_us, l.p10_us, l.p90_us, paper
        );
    }
    s += &format!(
        "paper: {PAPER_FRAME_MS} ms per frame, {PAPER_TRAIN_S} s training (3.0 GHz P4, OpenGL texture mapping)\n"
    );
    s
}
