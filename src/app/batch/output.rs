//! One video of a batch into its output folder, atomically: tracked into
//! `DIR/NAME.partial/`, renamed to `DIR/NAME/` when complete. `DIR/NAME/` therefore
//! exists only whole, a video whose `DIR/NAME/` exists is finished (and skipped), and a
//! `DIR/NAME.partial/` left by a killed run is stale (removed before the video is
//! redone). `DIR/NAME/batch-entry.json` records which video it holds, so that an
//! output name reused by another video is an error, not a silent skip.

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::manifest::Entry;
use crate::app::initialise::InitSource;
use crate::app::session::SessionOptions;
use crate::app::{track_video_with, TrackOptions};
use crate::track::TrackerConfig;

/// The record of a finished video in its folder.
pub const ENTRY_FILE: &str = "batch-entry.json";

/// How every video of a batch (or a queue worker) is tracked.
#[derive(Debug, Clone)]
pub struct VideoSettings {
    /// The init of videos without their own `init=`.
    pub init: InitSource,
    /// Model file (None: the default search).
    pub model: Option<PathBuf>,
    /// Tracker configuration.
    pub config: TrackerConfig,
    /// Loss and re-acquisition.
    pub session: SessionOptions,
    /// Also write states.jsonl.
    pub jsonl: bool,
    /// Stop each video after this many frames.
    pub max_frames: Option<usize>,
    /// Run this pipeline graph in process instead of the library tracker: its capture's
    /// `input`, CCA stages' `init` and sink's `out` set per video.
    pub graph: Option<PathBuf>,
}

/// What became of a video.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    /// Tracked by this run.
    Done,
    /// Already finished (its output folder existed).
    Skipped,
    /// Not tracked; see the error.
    Failed,
}

impl Status {
    /// `done`, `skipped` or `failed`.
    pub fn as_str(self) -> &'static str {
        match self {
            Status::Done => "done",
            Status::Skipped => "skipped",
            Status::Failed => "failed",
        }
    }
}

/// One video's line of the report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VideoReport {
    /// The video.
    pub input: PathBuf,
    /// Its output folder's name.
    pub name: String,
    /// Done, skipped or failed.
    pub status: Status,
    /// Why it failed.
    pub error: Option<String>,
    /// Frames written (for a skipped video: those its finished run recorded).
    pub frames: u64,
    /// Wall time of this run on it, seconds (0 when skipped).
    pub seconds: f64,
}

/// `DIR/NAME/batch-entry.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EntryRecord {
    /// The video.
    pub input: PathBuf,
    /// The init it was tracked from.
    pub init: String,
    /// Frames written.
    pub frames: u64,
    /// Seconds it took.
    pub seconds: f64,
}

/// The final folder of `name` in `out`.
pub fn final_dir(out: &Path, name: &str) -> PathBuf {
    out.join(name)
}

/// The folder `name` is written into before its rename.
pub fn partial_dir(out: &Path, name: &str) -> PathBuf {
    out.join(format!("{name}.partial"))
}

/// Whether `entry` is finished in `out`: `Ok(Some(frames))` if so, `Ok(None)` if not,
/// an error if `out/NAME/` holds another video or no readable record.
pub fn finished(out: &Path, entry: &Entry) -> Result<Option<u64>, String> {
    let dir = final_dir(out, &entry.name);
    if !dir.is_dir() {
        return Ok(None);
    }
    let rec = dir.join(ENTRY_FILE);
    let text = std::fs::read_to_string(&rec).map_err(|e| {
        format!(
            "{}: {e}; {} is not a finished batch output (move it away, or choose another --out)",
            rec.display(),
            dir.display()
        )
    })?;
    let r: EntryRecord = serde_json::from_str(&text).map_err(|e| {
        format!(
            "{}: {e}; remove {} to redo the video",
            rec.display(),
            dir.display()
        )
    })?;
    if r.input != entry.input {
        return Err(format!(
            "{} holds the outputs of {}, not of {}: two manifests with the same stem share \
             this --out; give this batch another --out",
            dir.display(),
            r.input.display(),
            entry.input.display()
        ));
    }
    Ok(Some(r.frames))
}

/// Tracks `entry` into `out` atomically (see the module documentation), or skips it if
/// finished; counts its frames on `progress`. A failure is in the report, not an `Err`:
/// one video does not stop the others.
pub fn process(
    entry: &Entry,
    settings: &VideoSettings,
    out: &Path,
    progress: &indicatif::ProgressBar,
) -> VideoReport {
    let t = Instant::now();
    let report = |status, error, frames| VideoReport {
        input: entry.input.clone(),
        name: entry.name.clone(),
        status,
        error,
        frames,
        seconds: if status == Status::Skipped {
            0.0
        } else {
            t.elapsed().as_secs_f64()
        },
    };
    match finished(out, entry) {
        Ok(Some(frames)) => return report(Status::Skipped, None, frames),
        Ok(None) => {}
        Err(e) => return report(Status::Failed, Some(e), 0),
    }
    let partial = partial_dir(out, &entry.name);
    match track_into(entry, settings, &partial, progress) {
        Ok(frames) => {
            let fin = final_dir(out, &entry.name);
            match std::fs::rename(&partial, &fin) {
                Ok(()) => report(Status::Done, None, frames),
                // Finished meanwhile by another process (a redelivered queue message).
                Err(_) if finished(out, entry).ok().flatten().is_some() => {
                    let _ = std::fs::remove_dir_all(&partial);
                    report(Status::Skipped, None, frames)
                }
                Err(e) => report(
                    Status::Failed,
                    Some(format!(
                        "renaming {} to {}: {e}",
                        partial.display(),
                        fin.display()
                    )),
                    0,
                ),
            }
        }
        Err(e) => {
            let _ = std::fs::remove_dir_all(&partial);
            report(Status::Failed, Some(e), 0)
        }
    }
}

/// Tracks `entry` into the fresh folder `partial` and records it there; the frames.
fn track_into(
    entry: &Entry,
    settings: &VideoSettings,
    partial: &Path,
    progress: &indicatif::ProgressBar,
) -> Result<u64, String> {
    let t = Instant::now();
    if partial.exists() {
        std::fs::remove_dir_all(partial)
            .map_err(|e| format!("removing the stale {}: {e}", partial.display()))?;
    }
    let init = match &entry.init {
        Some(s) => InitSource::parse(s),
        None => settings.init.clone(),
    };
    let frames = match &settings.graph {
        None => {
            let opts = TrackOptions {
                input: entry.input.clone(),
                init: init.clone(),
                out: partial.to_path_buf(),
                model: settings.model.clone(),
                config: settings.config.clone(),
                save_model: None,
                load_model: None,
                pose_noise: None,
                max_frames: settings.max_frames,
                overlay: None,
                session: settings.session.clone(),
                jsonl: settings.jsonl,
            };
            track_video_with(&opts, Some(progress))
                .map_err(|e| e.to_string())?
                .frames as u64
        }
        Some(g) => run_graph(g, entry, &init, partial, progress)?,
    };
    let rec = EntryRecord {
        input: entry.input.clone(),
        init: init.to_string(),
        frames,
        seconds: t.elapsed().as_secs_f64(),
    };
    let path = partial.join(ENTRY_FILE);
    let text = serde_json::to_string_pretty(&rec).map_err(|e| e.to_string())? + "\n";
    crate::io::write_atomic(&path, text.as_bytes())
        .map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(frames)
}

/// Runs the graph `g` in process on `entry`, writing into `partial`; the frames written.
fn run_graph(
    g: &Path,
    entry: &Entry,
    init: &InitSource,
    partial: &Path,
    progress: &indicatif::ProgressBar,
) -> Result<u64, String> {
    let file = g.display().to_string();
    let text = std::fs::read_to_string(g).map_err(|e| format!("{file}: {e}"))?;
    let init = init.to_string();
    let overrides = crate::pipeline::shorthand_overrides(
        &text,
        &file,
        Some(&entry.input),
        Some(&init),
        Some(partial),
    )
    .map_err(|e| e.to_string())?;
    let valid =
        crate::graph::parse_with_overrides(&text, &file, &overrides).map_err(|e| e.to_string())?;
    std::fs::create_dir_all(partial).map_err(|e| format!("{}: {e}", partial.display()))?;
    let r = crate::pipeline::run_in_process(&valid, Default::default())
        .map_err(|e| format!("{}: {e}", entry.input.display()))?;
    progress.inc(r.frames_out);
    Ok(r.frames_out)
}
