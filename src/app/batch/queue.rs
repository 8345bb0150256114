//! The NATS JetStream work queue of `facetrack enqueue` and `facetrack worker`.
//!
//! `enqueue` publishes one message per manifest entry on subject [`SUBJECT`] of the
//! work-queue stream [`STREAM`] (created if missing): a JSON [`Job`] with the video's
//! absolute path, its output name (the manifest's rule, [`super::manifest`]) and its
//! own init if any. Each message carries a `Nats-Msg-Id` (the name and the path), so
//! enqueueing a manifest twice within the server's duplicate window (2 minutes by
//! default) adds nothing.
//!
//! `worker` pulls one message at a time from the durable consumer [`CONSUMER`] (created
//! by the first worker with its `--ack-wait` and `--max-deliver`) and tracks the video
//! into `--out` exactly as `facetrack batch` does ([`super::output::process`]: atomic
//! `NAME.partial/` → `NAME/`). Delivery is at least once:
//!
//! - the message is acked (and the ack confirmed by the server) only after the video's
//!   folder is in place, so a worker killed mid-video loses nothing: once the ack wait
//!   has passed without news, the server redelivers the video to another worker, which
//!   clears the dead worker's stale `NAME.partial/` and redoes it;
//! - while a video is tracked, the worker tells the server it is still at work
//!   (`AckKind::Progress`) every third of the ack wait, so a long video is not
//!   redelivered while alive;
//! - a redelivered video whose folder exists (finished, but its ack was lost) is acked
//!   without being tracked again;
//! - a video that fails is given back (`Nak`, redelivered after [`RETRY_DELAY`]) until
//!   its last delivery (`--max-deliver`), then recorded in `OUT/NAME.failed.json` and
//!   terminated (`Term`): a poison video does not loop;
//! - a message that is not a [`Job`] is reported on stderr (stream sequence and what is
//!   wrong) and terminated.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use async_nats::jetstream::{self, consumer::pull, message::AckKind, stream};
use futures_util::StreamExt;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::manifest::{self, Entry, ManifestError};
use super::output::{self, Status, VideoReport, VideoSettings};

/// The work-queue stream.
pub const STREAM: &str = "FACETRACK_VIDEOS";
/// The subject of the videos.
pub const SUBJECT: &str = "facetrack.videos";
/// The durable consumer the workers share.
pub const CONSUMER: &str = "facetrack-workers";
/// How long a failed video waits before its next delivery.
pub const RETRY_DELAY: Duration = Duration::from_secs(1);

/// Errors of [`enqueue`] and [`worker`].
#[derive(Debug, Error)]
pub enum QueueError {
    /// The server cannot be reached.
    #[error("cannot reach the NATS server at {url}: {message} (is nats-server running there?)")]
    Connect {
        /// The `--queue` URL.
        url: String,
        /// The client's error.
        message: String,
    },
    /// The server answers but JetStream does not.
    #[error("{url}: JetStream: {message} (start the server with JetStream on: nats-server -js)")]
    JetStream {
        /// The `--queue` URL.
        url: String,
        /// The client's error.
        message: String,
    },
    /// The manifest is bad.
    #[error(transparent)]
    Manifest(#[from] ManifestError),
    /// A path cannot be made absolute, or the output folder cannot be made.
    #[error("{}: {source}", path.display())]
    Io {
        /// The path.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// Bad `--ack-wait` or `--max-deliver`.
    #[error("{0}")]
    Options(String),
}

/// One video of the queue: the payload of a message.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Job {
    /// The video, absolute.
    pub input: PathBuf,
    /// Its output folder's name.
    pub name: String,
    /// Its own init (overrides the worker's `--init`).
    #[serde(default)]
    pub init: Option<String>,
}

impl Job {
    /// Parses and checks a message payload: JSON, an absolute input, a name that is a
    /// plain folder name (no `/`, not hidden, not a `.partial`).
    pub fn parse(payload: &[u8]) -> Result<Job, String> {
        let j: Job = serde_json::from_slice(payload).map_err(|e| {
            format!(
                "not a facetrack job ({e}); expected JSON {{\"input\": \"/abs/video.mp4\", \
                 \"name\": \"video\", \"init\": null}} as `facetrack enqueue` publishes"
            )
        })?;
        if !j.input.is_absolute() {
            return Err(format!(
                "input `{}` is not an absolute path (workers may run anywhere)",
                j.input.display()
            ));
        }
        let n = &j.name;
        if n.is_empty()
            || n.contains(['/', '\\', '\0'])
            || n.starts_with('.')
            || n.ends_with(".partial")
        {
            return Err(format!(
                "name `{n}` is not a plain output folder name (no `/`, not starting with `.`, \
                 not ending in `.partial`)"
            ));
        }
        Ok(j)
    }

    fn entry(&self) -> Entry {
        Entry {
            input: self.input.clone(),
            init: self.init.clone(),
            name: self.name.clone(),
            written: self.input.display().to_string(),
            line: 0,
        }
    }
}

fn runtime() -> Result<tokio::runtime::Runtime, QueueError> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|source| QueueError::Io {
            path: PathBuf::from("(tokio runtime)"),
            source,
        })
}

async fn connect(url: &str) -> Result<jetstream::Context, QueueError> {
    let client = async_nats::ConnectOptions::new()
        .connection_timeout(Duration::from_secs(5))
        .connect(url)
        .await
        .map_err(|e| QueueError::Connect {
            url: url.to_string(),
            message: e.to_string(),
        })?;
    Ok(jetstream::new(client))
}

async fn work_stream(js: &jetstream::Context, url: &str) -> Result<stream::Stream, QueueError> {
    js.get_or_create_stream(stream::Config {
        name: STREAM.to_string(),
        subjects: vec![SUBJECT.to_string()],
        retention: stream::RetentionPolicy::WorkQueue,
        ..Default::default()
    })
    .await
    .map_err(|e| QueueError::JetStream {
        url: url.to_string(),
        message: e.to_string(),
    })
}

/// `facetrack enqueue`: publishes every entry of `manifest` (paths made absolute);
/// returns how many.
pub fn enqueue(url: &str, manifest_path: &Path) -> Result<usize, QueueError> {
    let entries = manifest::load(manifest_path)?;
    let mut jobs = Vec::new();
    for e in entries {
        let input = std::path::absolute(&e.input).map_err(|source| QueueError::Io {
            path: e.input.clone(),
            source,
        })?;
        jobs.push(Job {
            input,
            name: e.name,
            init: e.init,
        });
    }
    runtime()?.block_on(async {
        let js = connect(url).await?;
        work_stream(&js, url).await?;
        let publish_err = |j: &Job, e: String| QueueError::JetStream {
            url: url.to_string(),
            message: format!("publishing {}: {e}", j.input.display()),
        };
        for j in &jobs {
            let payload = serde_json::to_vec(j).map_err(|e| publish_err(j, e.to_string()))?;
            let id = format!("{}:{}", j.name, j.input.display());
            let ack = js
                .send_publish(
                    SUBJECT,
                    jetstream::message::PublishMessage::build()
                        .payload(payload.into())
                        .message_id(id),
                )
                .await
                .map_err(|e| publish_err(j, e.to_string()))?;
            ack.await.map_err(|e| publish_err(j, e.to_string()))?;
        }
        Ok(jobs.len())
    })
}

/// Options of [`worker`].
#[derive(Debug, Clone)]
pub struct WorkerOptions {
    /// `nats://HOST:PORT`.
    pub url: String,
    /// The output folder.
    pub out: PathBuf,
    /// Exit after this long without a message (None: never).
    pub idle_exit: Option<Duration>,
    /// The consumer's ack wait (when this worker creates it).
    pub ack_wait: Duration,
    /// The consumer's deliveries per message (when this worker creates it).
    pub max_deliver: i64,
    /// How each video is tracked.
    pub settings: VideoSettings,
}

/// What a worker did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct WorkerSummary {
    /// The videos it handled (one line per delivery).
    pub videos: Vec<VideoReport>,
    /// Messages that were not jobs (terminated).
    pub malformed: usize,
}

/// `facetrack worker`: handles messages until `idle_exit` passes without one (see the
/// module documentation); prints one line per delivery on stdout.
pub fn worker(opts: &WorkerOptions) -> Result<WorkerSummary, QueueError> {
    if opts.ack_wait < Duration::from_secs(1) {
        return Err(QueueError::Options(
            "--ack-wait must be at least 1 second".into(),
        ));
    }
    if opts.max_deliver < 1 {
        return Err(QueueError::Options(
            "--max-deliver must be at least 1".into(),
        ));
    }
    std::fs::create_dir_all(&opts.out).map_err(|source| QueueError::Io {
        path: opts.out.clone(),
        source,
    })?;
    runtime()?.block_on(work(opts))
}

async fn work(opts: &WorkerOptions) -> Result<WorkerSummary, QueueError> {
    let url = opts.url.as_str();
    let js_err = |e: String| QueueError::JetStream {
        url: url.to_string(),
        message: e,
    };
    let js = connect(url).await?;
    let stream = work_stream(&js, url).await?;
    let consumer: jetstream::consumer::Consumer<pull::Config> = stream
        .get_or_create_consumer(
            CONSUMER,
            pull::Config {
                durable_name: Some(CONSUMER.to_string()),
                ack_policy: jetstream::consumer::AckPolicy::Explicit,
                ack_wait: opts.ack_wait,
                max_deliver: opts.max_deliver,
                ..Default::default()
            },
        )
        .await
        .map_err(|e| js_err(e.to_string()))?;
    let max_deliver = consumer.cached_info().config.max_deliver;
    let mut summary = WorkerSummary::default();
    let mut idle_since = Instant::now();
    let hidden = indicatif::ProgressBar::hidden();
    loop {
        if let Some(idle) = opts.idle_exit {
            if idle_since.elapsed() >= idle {
                return Ok(summary);
            }
        }
        let mut batch = consumer
            .fetch()
            .max_messages(1)
            .expires(Duration::from_secs(1))
            .messages()
            .await
            .map_err(|e| js_err(e.to_string()))?;
        let Some(msg) = batch.next().await else {
            continue;
        };
        let msg = msg.map_err(|e| js_err(e.to_string()))?;
        let (seq, delivered) = match msg.info() {
            Ok(i) => (i.stream_sequence, i.delivered),
            Err(_) => (0, 1),
        };
        let job = match Job::parse(&msg.payload) {
            Ok(j) => j,
            Err(e) => {
                eprintln!("facetrack worker: message {seq} of stream {STREAM}: {e}; terminated");
                summary.malformed += 1;
                if let Err(e) = msg.ack_with(AckKind::Term).await {
                    eprintln!("facetrack worker: terminating message {seq}: {e}");
                }
                idle_since = Instant::now();
                continue;
            }
        };
        let entry = job.entry();
        let settings = opts.settings.clone();
        let out = opts.out.clone();
        let bar = hidden.clone();
        let mut task =
            tokio::task::spawn_blocking(move || output::process(&entry, &settings, &out, &bar));
        let beat = opts.ack_wait / 3;
        let report = loop {
            match tokio::time::timeout(beat, &mut task).await {
                Ok(r) => break r,
                Err(_) => {
                    if let Err(e) = msg.ack_with(AckKind::Progress).await {
                        eprintln!("facetrack worker: heartbeat for {}: {e}", job.name);
                    }
                }
            }
        };
        let mut report = match report {
            Ok(r) => r,
            Err(e) => VideoReport {
                input: job.input.clone(),
                name: job.name.clone(),
                status: Status::Failed,
                error: Some(format!("the tracking thread ended abnormally: {e}")),
                frames: 0,
                seconds: 0.0,
            },
        };
        let failed_record = opts.out.join(format!("{}.failed.json", job.name));
        let outcome = match report.status {
            Status::Done | Status::Skipped => {
                let _ = std::fs::remove_file(&failed_record);
                msg.double_ack().await.map_err(|e| e.to_string())
            }
            Status::Failed if delivered >= max_deliver => {
                let rec = serde_json::json!({
                    "input": job.input,
                    "name": job.name,
                    "error": report.error,
                    "deliveries": delivered,
                });
                let text = format!("{rec:#}\n");
                if let Err(e) = crate::io::write_atomic(&failed_record, text.as_bytes()) {
                    eprintln!("facetrack worker: {}: {e}", failed_record.display());
                }
                msg.ack_with(AckKind::Term).await.map_err(|e| e.to_string())
            }
            Status::Failed => msg
                .ack_with(AckKind::Nak(Some(RETRY_DELAY)))
                .await
                .map_err(|e| e.to_string()),
        };
        if let Err(e) = outcome {
            eprintln!(
                "facetrack worker: answering the server for {}: {e} (the video will be \
                 redelivered; its finished folder, if any, is kept)",
                job.name
            );
        }
        let what = match report.status {
            Status::Failed if delivered < max_deliver => {
                format!("failed (delivery {delivered} of {max_deliver}, will be retried)")
            }
            Status::Failed => format!(
                "failed (delivery {delivered} of {max_deliver}, recorded in {})",
                failed_record.display()
            ),
            s => s.as_str().to_string(),
        };
        println!(
            "{} {what}: {} frames, {:.2} s{}",
            job.name,
            report.frames,
            report.seconds,
            report
                .error
                .as_deref()
                .map(|e| format!(": {e}"))
                .unwrap_or_default()
        );
        if report.status == Status::Failed && delivered < max_deliver {
            report.error = report.error.map(|e| format!("{e} (will be retried)"));
        }
        summary.videos.push(report);
        idle_since = Instant::now();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jobs_are_checked_before_anything_is_written() {
        let ok = Job::parse(br#"{"input": "/v/a.mp4", "name": "a", "init": null}"#).unwrap();
        assert_eq!(ok.entry().input, PathBuf::from("/v/a.mp4"));
        let no_init = Job::parse(br#"{"input": "/v/a.mp4", "name": "a"}"#).unwrap();
        assert_eq!(no_init.init, None);
        let e = Job::parse(b"hello").unwrap_err();
        assert!(e.starts_with("not a facetrack job"), "{e}");
        let e = Job::parse(br#"{"input": "/v/a.mp4", "name": "a", "x": 1}"#).unwrap_err();
        assert!(e.contains("unknown field `x`"), "{e}");
        let e = Job::parse(br#"{"input": "v/a.mp4", "name": "a"}"#).unwrap_err();
        assert!(e.contains("not an absolute path"), "{e}");
        for bad in ["../up", "a/b", ".hidden", "x.partial", ""] {
            let msg = format!(r#"{{"input": "/v/a.mp4", "name": "{bad}"}}"#);
            let e = Job::parse(msg.as_bytes()).unwrap_err();
            assert!(e.contains("not a plain output folder name"), "{bad}: {e}");
        }
    }
}
