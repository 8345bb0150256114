//! A stage kind defined outside facetrack, on the stage runtime
//! ([`facetrack::pipeline::stage`]): one module (the `HeadMotion` type and its spec) and
//! one registration, then the same graph runs over iceoryx2 (one process per stage; this
//! program is started again for its own kind) or in one process over crossbeam channels.
//!
//! The kind `head-motion` takes the final states (and optionally the frames) and writes
//! `head-motion.csv`: per frame its status, the head's yaw in degrees, the yaw smoothed
//! over the last `window` tracked frames, and the frame's mean grey level. It passes every
//! final state on (`pipelines/custom-stage.ron` links it to the capture's `done`, so the
//! run ends only when it has seen every frame). It keeps a snapshot, so a restarted
//! process continues the file where the one before stopped; a frame that went with the
//! killed process (frames are not kept for a restart) has an empty mean grey, and a
//! warning says so.
//!
//! ```text
//! cargo run --release --example custom_stage -- run pipelines/custom-stage.ron [--in-process] [--set k=v]...
//! ```

use std::collections::{BTreeMap, VecDeque};
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use facetrack::graph::catalogue::{self, KindSpec, MessageType, ParamDefault, ParamType, PortSpec};
use facetrack::io::states_csv::Status;
use facetrack::pipeline::messages::status_from_code;
use facetrack::pipeline::stage::{self, Inbound, Message, Outputs, Stage, StageContext};
use facetrack::pipeline::{StageError, StateMsg};
use serde::{Deserialize, Serialize};

/// The kind's ports and parameters: what the validator checks a graph against.
static SPEC: KindSpec = KindSpec {
    name: "head-motion",
    doc: "writes the head's yaw, smoothed, and each frame's mean grey to head-motion.csv",
    ports: &[
        catalogue::input("final", MessageType::FinalState, "the final states"),
        PortSpec {
            required: false,
            ..catalogue::input(
                "frames",
                MessageType::Frame,
                "the frames (for the mean grey column)",
            )
        },
        catalogue::output(
            "final",
            MessageType::FinalState,
            "every final state, passed on",
        ),
    ],
    params: &[
        catalogue::param(
            "out",
            ParamType::Path,
            ParamDefault::Required,
            "folder of head-motion.csv",
        ),
        catalogue::param(
            "window",
            ParamType::Int {
                min: Some(1),
                max: Some(1000),
            },
            ParamDefault::Int(5),
            "tracked frames the yaw is smoothed over",
        ),
    ],
};

/// The typed parameters (the validator filled in the defaults).
#[derive(Deserialize)]
struct Params {
    out: PathBuf,
    window: usize,
}

/// What a final state gives a row.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
struct Pose {
    status: u32,
    yaw_deg: f64,
    smoothed_deg: f64,
}

/// The stage. Everything but the open file is in its snapshot.
struct HeadMotion {
    path: PathBuf,
    file: File,
    state: Kept,
}

/// The snapshot: rows written, the file's length then, the smoothing window, and the
/// halves of rows still waiting for their other half (a frame arrives before its final
/// state; at most the frames in flight).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct Kept {
    window: usize,
    with_frames: bool,
    next_row: u64,
    bytes: u64,
    recent: VecDeque<f64>,
    newest_frame: Option<u64>,
    poses: BTreeMap<u64, Pose>,
    greys: BTreeMap<u64, f64>,
}

const HEADER: &str = "frame,status,yaw_deg,yaw_smoothed_deg,mean_grey\n";

impl HeadMotion {
    fn io(&self, e: std::io::Error) -> StageError {
        StageError::Io {
            path: self.path.clone(),
            source: e,
        }
    }

    /// Writes every row whose two halves are in, in frame order.
    fn write_ready(&mut self) -> Result<(), StageError> {
        let mut text = String::new();
        loop {
            let seq = self.state.next_row;
            let Some(pose) = self.state.poses.get(&seq).copied() else {
                break;
            };
            let grey = match self.state.with_frames {
                true => match self.state.greys.remove(&seq) {
                    Some(g) => format!("{g:.4}"),
                    // A later frame came, so this one never will: it went with a process
                    // of this stage that was killed (frames are not kept for a restart).
                    None if self.state.newest_frame.is_some_and(|n| n > seq) => {
                        eprintln!("warning: frame {seq} was lost in a restart: no mean grey");
                        String::new()
                    }
                    None => break,
                },
                false => String::new(),
            };
            self.state.poses.remove(&seq);
            text += &format!(
                "{seq},{},{:.6},{:.6},{grey}\n",
                pose.status, pose.yaw_deg, pose.smoothed_deg
            );
            self.state.next_row += 1;
        }
        if !text.is_empty() {
            self.file
                .write_all(text.as_bytes())
                .map_err(|e| self.io(e))?;
            self.state.bytes += text.len() as u64;
        }
        Ok(())
    }
}

impl Stage for HeadMotion {
    type Params = Params;

    fn spec() -> &'static KindSpec {
        &SPEC
    }

    fn new(p: Params, ctx: &StageContext) -> Result<Self, StageError> {
        let path = p.out.join("head-motion.csv");
        let io = |e| StageError::Io {
            path: path.clone(),
            source: e,
        };
        std::fs::create_dir_all(&p.out).map_err(io)?;
        // A restarted process opens the file as it is; `restore` cuts it back to the
        // snapshot's length.
        let mut file = OpenOptions::new()
            .create(true)
            .write(true)
            .truncate(ctx.restart == 0)
            .open(&path)
            .map_err(io)?;
        if ctx.restart == 0 {
            file.write_all(HEADER.as_bytes()).map_err(io)?;
        }
        Ok(Self {
            path,
            file,
            state: Kept {
                window: p.window,
                with_frames: ctx.is_linked("frames"),
                bytes: HEADER.len() as u64,
                ..Kept::default()
            },
        })
    }

    fn on_message(&mut self, m: Inbound<'_>, out: &mut Outputs<'_>) -> Result<(), StageError> {
        match (m.port, m.message) {
            ("frames", Message::Frame(f)) => {
                let v = f.checked_view()?;
                let mut sum = 0.0f64;
                for y in 0..v.height() {
                    for x in 0..v.width() {
                        sum += f64::from(v.luma(x, y));
                    }
                }
                let n = (v.width() * v.height()).max(1) as f64;
                let seq = f.frame_header().seq;
                self.state.greys.insert(seq, sum / n);
                self.state.newest_frame = Some(self.state.newest_frame.map_or(seq, |s| s.max(seq)));
            }
            ("final", Message::Final(f)) => {
                let s: &StateMsg = &f.state;
                let yaw = s.b[1].to_degrees();
                let lost = matches!(status_from_code(s.status), Some(Status::Lost));
                let tracked = yaw.is_finite() && !lost;
                if tracked {
                    self.state.recent.push_back(yaw);
                    while self.state.recent.len() > self.state.window {
                        self.state.recent.pop_front();
                    }
                }
                let r = &self.state.recent;
                let smoothed = match r.is_empty() {
                    true => f64::NAN,
                    false => r.iter().sum::<f64>() / r.len() as f64,
                };
                self.state.poses.insert(
                    s.seq,
                    Pose {
                        status: s.status,
                        yaw_deg: yaw,
                        smoothed_deg: smoothed,
                    },
                );
                out.send_final("final", f)?;
            }
            (port, other) => {
                return Err(StageError::Protocol(format!(
                    "head-motion: {other:?} on `{port}`"
                )))
            }
        }
        self.write_ready()
    }

    fn snapshot_room(&self) -> usize {
        64 * 1024
    }

    fn snapshot(&self) -> Vec<u8> {
        serde_json::to_vec(&self.state).unwrap_or_default()
    }

    fn restore(&mut self, snapshot: &[u8]) -> Result<(), StageError> {
        self.state = serde_json::from_slice(snapshot)
            .map_err(|e| StageError::Protocol(format!("head-motion snapshot: {e}")))?;
        // Rows written after the snapshot are written again: cut them off.
        self.file
            .set_len(self.state.bytes)
            .map_err(|e| self.io(e))?;
        use std::io::Seek;
        self.file
            .seek(std::io::SeekFrom::End(0))
            .map_err(|e| self.io(e))?;
        Ok(())
    }

    fn finish(&mut self) -> Result<(), StageError> {
        self.write_ready()?;
        self.file.sync_all().map_err(|e| self.io(e))?;
        if !self.state.poses.is_empty() {
            return Err(StageError::Protocol(format!(
                "head-motion: the final states of frames {:?} came without their frames",
                self.state.poses.keys().collect::<Vec<_>>()
            )));
        }
        Ok(())
    }
}

fn main() -> ExitCode {
    if let Err(e) = stage::register::<HeadMotion>() {
        eprintln!("error: {e}");
        return ExitCode::FAILURE;
    }
    // Started by the launcher as the `head-motion` stage: host it over iceoryx2.
    if let Some(code) = facetrack::pipeline::process::serve_registered() {
        return code;
    }
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// `run GRAPH [--in-process] [--set stage.param=value]...`
fn run() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    anyhow::ensure!(
        args.next().as_deref() == Some("run"),
        "usage: custom_stage run GRAPH [--in-process] [--set stage.param=value]..."
    );
    let graph = PathBuf::from(
        args.next()
            .ok_or_else(|| anyhow::anyhow!("no graph file"))?,
    );
    let (mut in_process, mut sets) = (false, Vec::new());
    while let Some(a) = args.next() {
        match a.as_str() {
            "--in-process" => in_process = true,
            "--set" => sets.push(
                args.next()
                    .ok_or_else(|| anyhow::anyhow!("--set needs a value"))?,
            ),
            other => anyhow::bail!("unknown argument `{other}`"),
        }
    }
    if in_process {
        let g = facetrack::graph::load_with_overrides(&graph, &sets)?;
        let r = facetrack::pipeline::run_in_process(&g, Default::default())?;
        println!("in process: {} frames", r.frames_out);
    } else {
        let opts = facetrack::pipeline::launcher::LaunchOptions {
            sets,
            ..Default::default()
        };
        let r = facetrack::pipeline::launcher::launch(&graph, &opts)?;
        println!(
            "{} processes: {} frames",
            r.profile.stages.len(),
            r.frames_out
        );
    }
    Ok(())
}
