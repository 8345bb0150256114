//! `facetrack batch`, `enqueue` and `worker`: many videos, on one machine or many.
//!
//! - [`manifest`]: the list of videos (a file or a folder) and their output names;
//! - [`shard`]: the deterministic part of it a cluster task does (`--shard I/N`,
//!   Kubernetes Indexed Jobs, Slurm job arrays);
//! - [`output`]: one video into `DIR/NAME/`, atomically, through the same code as
//!   `facetrack track` ([`crate::app::track_video_with`]) or `facetrack run
//!   --in-process` with a graph;
//! - [`run_batch`]: `--jobs N` videos at once on threads, a progress bar, and the report
//!   (`DIR/batch.json`, [`format_summary`]);
//! - [`queue`]: the NATS JetStream work queue of `enqueue` and `worker`.

pub mod manifest;
pub mod output;
pub mod queue;
pub mod shard;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use serde::{Deserialize, Serialize};
use thiserror::Error;

pub use manifest::{Entry, ManifestError};
pub use output::{Status, VideoReport, VideoSettings};
pub use shard::{Shard, ShardError};

/// Errors that stop a whole batch (a video's failure does not: it is in the report).
#[derive(Debug, Error)]
pub enum BatchError {
    /// The manifest is bad.
    #[error(transparent)]
    Manifest(#[from] ManifestError),
    /// The shard is bad.
    #[error(transparent)]
    Shard(#[from] ShardError),
    /// `--jobs 0`.
    #[error("--jobs 0: give at least 1 (the default is the number of cores)")]
    NoJobs,
    /// The output folder or the report cannot be written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The path.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
}

/// Options of [`run_batch`].
#[derive(Debug, Clone)]
pub struct BatchOptions {
    /// The manifest file or folder.
    pub manifest: PathBuf,
    /// The output folder.
    pub out: PathBuf,
    /// Videos tracked at once.
    pub jobs: usize,
    /// This process's part of the manifest (None: all of it).
    pub shard: Option<Shard>,
    /// How each video is tracked.
    pub settings: VideoSettings,
}

/// `DIR/batch.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BatchReport {
    /// The manifest.
    pub manifest: PathBuf,
    /// The shard done (`I/N`), if any.
    pub shard: Option<String>,
    /// Videos tracked at once.
    pub jobs: usize,
    /// Videos of this run (this shard), in manifest order; a video not yet reached when
    /// the report was written is absent.
    pub videos: Vec<VideoReport>,
    /// Videos tracked by this run.
    pub done: usize,
    /// Videos already finished.
    pub skipped: usize,
    /// Videos that failed.
    pub failed: usize,
    /// Frames written by this run.
    pub frames: u64,
    /// Wall time of this run, seconds.
    pub seconds: f64,
    /// Whether every video of the run has been reached.
    pub complete: bool,
}

impl BatchReport {
    fn new(opts: &BatchOptions, videos: Vec<VideoReport>, seconds: f64, complete: bool) -> Self {
        let count = |s| videos.iter().filter(|v| v.status == s).count();
        Self {
            manifest: opts.manifest.clone(),
            shard: opts.shard.map(|s| s.to_string()),
            jobs: opts.jobs,
            done: count(Status::Done),
            skipped: count(Status::Skipped),
            failed: count(Status::Failed),
            frames: videos
                .iter()
                .filter(|v| v.status == Status::Done)
                .map(|v| v.frames)
                .sum(),
            seconds,
            complete,
            videos,
        }
    }
}

/// The report's path: `DIR/batch.json`, or `DIR/batch-shard-I-of-N.json` for a shard
/// (the shards of a manifest share DIR).
pub fn report_path(out: &Path, shard: Option<Shard>) -> PathBuf {
    match shard {
        None => out.join("batch.json"),
        Some(s) => out.join(format!("batch-shard-{}-of-{}.json", s.index, s.count)),
    }
}

fn write_report(path: &Path, r: &BatchReport) -> Result<(), BatchError> {
    let io = |source| BatchError::Io {
        path: path.to_path_buf(),
        source,
    };
    let text = serde_json::to_string_pretty(r).map_err(|e| io(e.into()))? + "\n";
    crate::io::write_atomic(path, text.as_bytes()).map_err(io)
}

/// The number of cores (the default `--jobs`).
pub fn default_jobs() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// `facetrack batch`: tracks every video of the manifest (of the shard) into
/// `out/NAME/`, `jobs` at a time, each on a thread of its own with its own reader,
/// model and tracker; rewrites the report after every video. Only problems with the
/// manifest, the shard or the output folder are errors; failed videos are in the
/// report (`failed`).
pub fn run_batch(opts: &BatchOptions) -> Result<BatchReport, BatchError> {
    if opts.jobs == 0 {
        return Err(BatchError::NoJobs);
    }
    let entries = shard::select(manifest::load(&opts.manifest)?, opts.shard);
    std::fs::create_dir_all(&opts.out).map_err(|source| BatchError::Io {
        path: opts.out.clone(),
        source,
    })?;
    let report = report_path(&opts.out, opts.shard);
    let t = Instant::now();
    let bars = indicatif::MultiProgress::new();
    let videos_bar = bars.add(
        indicatif::ProgressBar::new(entries.len() as u64).with_style(
            indicatif::ProgressStyle::with_template(
                "{wide_bar} {pos}/{len} videos, {elapsed} elapsed, {eta} left",
            )
            .expect("a valid template"),
        ),
    );
    let frames_bar = bars.add(
        indicatif::ProgressBar::no_length().with_style(
            indicatif::ProgressStyle::with_template("{pos} frames, {per_sec}")
                .expect("a valid template"),
        ),
    );
    let results: Mutex<Vec<Option<VideoReport>>> = Mutex::new(vec![None; entries.len()]);
    let next = AtomicUsize::new(0);
    let first_error: Mutex<Option<BatchError>> = Mutex::new(None);
    std::thread::scope(|s| {
        for _ in 0..opts.jobs.min(entries.len()) {
            s.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::SeqCst);
                let Some(e) = entries.get(i) else { break };
                let v = output::process(e, &opts.settings, &opts.out, &frames_bar);
                if v.status == Status::Failed {
                    bars.suspend(|| {
                        eprintln!(
                            "facetrack batch: {} failed: {}",
                            e.name,
                            v.error.as_deref().unwrap_or("")
                        )
                    });
                }
                videos_bar.inc(1);
                let mut r = results.lock().unwrap_or_else(|p| p.into_inner());
                r[i] = Some(v);
                let so_far: Vec<VideoReport> = r.iter().flatten().cloned().collect();
                let partial = BatchReport::new(opts, so_far, t.elapsed().as_secs_f64(), false);
                if let Err(e) = write_report(&report, &partial) {
                    first_error
                        .lock()
                        .unwrap_or_else(|p| p.into_inner())
                        .get_or_insert(e);
                }
            });
        }
    });
    videos_bar.finish_and_clear();
    frames_bar.finish_and_clear();
    if let Some(e) = first_error.into_inner().unwrap_or_else(|p| p.into_inner()) {
        return Err(e);
    }
    let videos: Vec<VideoReport> = results
        .into_inner()
        .unwrap_or_else(|p| p.into_inner())
        .into_iter()
        .flatten()
        .collect();
    let r = BatchReport::new(opts, videos, t.elapsed().as_secs_f64(), true);
    write_report(&report, &r)?;
    Ok(r)
}

/// The summary table: videos, frames, seconds and frames per second by status, then
/// one line per failed video with its error.
pub fn format_summary(r: &BatchReport) -> String {
    let mut s = format!(
        "{:<8} {:>7} {:>8} {:>9} {:>8}\n",
        "status", "videos", "frames", "seconds", "fps"
    );
    let mut line = |name: &str, n: usize, frames: u64, secs: f64| {
        let fps = if secs > 0.0 && frames > 0 {
            format!("{:.1}", frames as f64 / secs)
        } else {
            "-".into()
        };
        s += &format!("{name:<8} {n:>7} {frames:>8} {secs:>9.2} {fps:>8}\n");
    };
    let of = |st| {
        r.videos
            .iter()
            .filter(move |v: &&VideoReport| v.status == st)
    };
    let cpu: f64 = of(Status::Done).map(|v| v.seconds).sum();
    line("done", r.done, r.frames, cpu);
    line(
        "skipped",
        r.skipped,
        of(Status::Skipped).map(|v| v.frames).sum(),
        0.0,
    );
    line(
        "failed",
        r.failed,
        0,
        of(Status::Failed).map(|v| v.seconds).sum(),
    );
    line("wall", r.videos.len(), r.frames, r.seconds);
    for v in of(Status::Failed) {
        s += &format!("failed {}: {}\n", v.name, v.error.as_deref().unwrap_or(""));
    }
    s
}
