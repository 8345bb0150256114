//! The `facetrack` binary's command-line declarations (clap): the commands, their
//! arguments and the parsers of their values. `main.rs` runs them over
//! [`facetrack::app`]. This module belongs to the binary, not to the library.

use std::path::PathBuf;

use clap::{Parser, Subcommand};
use facetrack::app;
use facetrack::track::TrackerConfig;
use facetrack::warp::Normalisation;

/// Monocular 3D head pose and facial animation tracking (Candide-3 + CCA).
#[derive(Parser, Debug)]
#[command(name = "facetrack", version, about)]
pub(crate) struct Cli {
    /// More log output on stderr: -v for what happens (acquisitions, losses, cuts,
    /// training), -vv for details (detection times), -vvv for everything.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    pub(crate) verbose: u8,
    /// dlib's 68-point landmark model, read by `--init auto` and the re-acquisition
    /// (default: FACETRACK_LANDMARKS, else Debian's libdlib-data file
    /// /usr/share/dlib/shape_predictor_68_face_landmarks.dat). Sets FACETRACK_LANDMARKS
    /// for this process and the pipeline's stage processes.
    #[arg(long, global = true, value_name = "PATH")]
    pub(crate) landmarks: Option<PathBuf>,
    #[command(subcommand)]
    pub(crate) cmd: Cmd,
}

#[derive(Subcommand, Debug)]
pub(crate) enum Cmd {
    /// Track a video with the in-process library tracker; writes OUT/states.csv.
    Track {
        /// Input video (any container FFmpeg reads).
        #[arg(long)]
        input: PathBuf,
        /// The state of frame 0: `auto` (face and eye detection), an init file (RON:
        /// pose, animation parameters, shape units) or 68 landmarks of frame 0 (.pts or
        /// .csv, iBUG order).
        #[arg(long, default_value = "auto")]
        init: String,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        /// Candide-3 model file (default: FACETRACK_MODEL, models/, ../shared/models/).
        #[arg(long)]
        model: Option<PathBuf>,
        /// Use raw brightness patches (the paper's setting) instead of zero-mean/unit-variance.
        #[arg(long)]
        raw: bool,
        /// Save the trained tracker to this file.
        #[arg(long)]
        save_model: Option<PathBuf>,
        /// Load a trained tracker instead of training on frame 0.
        #[arg(long)]
        load_model: Option<PathBuf>,
        /// Also write the overlay video (the mesh on every frame): .mp4 or .avi.
        #[arg(long)]
        overlay: Option<PathBuf>,
        /// Do not look for the face again after a loss or a shot cut (every later frame
        /// is `lost`); by default the frames without a tracked face are searched: every
        /// frame for the first 5 of a stretch without a face, then every 3rd (a cut
        /// starts a stretch).
        #[arg(long)]
        no_reacquire: bool,
        /// Ground truth (a gt.csv, e.g. from `facetrack synth`) drawn beside the estimate
        /// in OUT/pose.png and OUT/animation.png.
        #[arg(long)]
        gt: Option<PathBuf>,
        /// Also write OUT/states.jsonl (one JSON object per frame).
        #[arg(long)]
        jsonl: bool,
        /// Stop after this many frames.
        #[arg(long)]
        max_frames: Option<usize>,
        #[command(flatten)]
        correct: CorrectArgs,
    },
    /// Track every video of a manifest (a file, one video per line, or a folder) into
    /// OUT/NAME/, atomically; rerun to do only the unfinished. Writes OUT/batch.json.
    Batch {
        /// The manifest: a text file (one video per line, `#` comments, optional
        /// ` init=SPEC` at a line's end) or a folder of videos.
        manifest: PathBuf,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        /// Videos tracked at once (default: the cores).
        #[arg(long)]
        jobs: Option<usize>,
        /// Do shard I of N (0-based): the videos at positions I, I+N, I+2N, ...
        #[arg(long)]
        shard: Option<facetrack::app::batch::Shard>,
        /// Do shard JOB_COMPLETION_INDEX of N (a Kubernetes Indexed Job).
        #[arg(long)]
        shards: Option<usize>,
        #[command(flatten)]
        track: BatchTrackArgs,
    },
    /// Publish every video of a manifest to the NATS JetStream work queue of `worker`.
    Enqueue {
        /// The server: nats://HOST:PORT (JetStream on).
        #[arg(long)]
        queue: String,
        /// The manifest (as `batch`'s); its paths are sent absolute.
        manifest: PathBuf,
    },
    /// Track the videos of the NATS JetStream work queue into OUT/NAME/, one at a time,
    /// as `batch` does; ack each only once its folder is in place.
    Worker {
        /// The server: nats://HOST:PORT (JetStream on).
        #[arg(long)]
        queue: String,
        /// Output folder (shared by the workers).
        #[arg(long)]
        out: PathBuf,
        /// Exit after this many seconds without a video (default: never).
        #[arg(long, value_name = "SECONDS")]
        idle_exit: Option<f64>,
        /// Seconds without an ack or a heartbeat after which the server gives a video
        /// to another worker (set when the first worker creates the consumer).
        #[arg(long, default_value_t = 30.0, value_name = "SECONDS")]
        ack_wait: f64,
        /// Deliveries of a video before it is recorded as failed (set when the first
        /// worker creates the consumer).
        #[arg(long, default_value_t = 3)]
        max_deliver: i64,
        #[command(flatten)]
        track: BatchTrackArgs,
    },
    /// Render a ground-truth synthetic sequence: OUT/video.avi, OUT/gt.csv, OUT/init.ron.
    Synth {
        /// Scenario: yaw-sweep, nod-roll, talk, long, zoom, occlusion.
        #[arg(long)]
        scenario: String,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        /// Number of frames (default: the scenario's).
        #[arg(long)]
        frames: Option<usize>,
        /// Face photo with a 68-point .pts beside it (default: samples/takeo.ppm).
        #[arg(long)]
        texture: Option<PathBuf>,
        /// Background video or image, optionally cropped: PATH@x,y,w,h (default: the
        /// car-seat half of samples/breakingbad.jpg).
        #[arg(long)]
        background: Option<String>,
        /// Random seed for noise.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Candide-3 model file.
        #[arg(long)]
        model: Option<PathBuf>,
        /// Output size WIDTHxHEIGHT (default 640x480; both even).
        #[arg(long, value_parser = parse_size)]
        size: Option<(usize, usize)>,
        /// Layout: native (video.avi, gt.csv, init.ron), bu (NAME.avi + NAME.dat,
        /// 320x240) or talking-face (franck_NNNNN.jpg + .pts, 360x288).
        #[arg(long, default_value = "native", value_parser = facetrack::synth::formats::SynthFormat::parse)]
        format: facetrack::synth::formats::SynthFormat,
    },
    /// Compare states.csv with a ground truth gt.csv (prints a table, writes JSON), or
    /// run the paper's experiments: `eval bu DIR`, `eval talking-face DIR`; or score real
    /// video against a landmark reference: `eval landmarks`.
    #[command(args_conflicts_with_subcommands = true)]
    Eval {
        /// The paper's experiments on a data set folder.
        #[command(subcommand)]
        dataset: Option<EvalDataset>,
        /// Ground truth (states.csv layout).
        #[arg(long)]
        gt: Option<PathBuf>,
        /// Estimated states.
        #[arg(long)]
        states: Option<PathBuf>,
        /// Write the report here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Candide-3 model file (for the face width).
        #[arg(long)]
        model: Option<PathBuf>,
        /// Also score the frames A..B (B excluded) or A..=B alone, and the frames until
        /// the rotation error is back within 1.5° after them (e.g. the occlusion of
        /// `synth --scenario occlusion`: its OUT/occlusion-window.txt); its JSON goes to
        /// JSON with the extension .window.json.
        #[arg(long, value_parser = app::eval_cmd::parse_frames)]
        window: Option<(u64, u64)>,
    },
    /// The paper's sensitivity experiment: AU error with and without pose noise.
    Sensitivity {
        /// Input video.
        #[arg(long)]
        input: PathBuf,
        /// Initialisation file.
        #[arg(long)]
        init: PathBuf,
        /// Ground truth.
        #[arg(long)]
        gt: PathBuf,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        /// Stop after this many frames.
        #[arg(long)]
        max_frames: Option<usize>,
        /// Candide-3 model file.
        #[arg(long)]
        model: Option<PathBuf>,
    },
    /// Check a pipeline graph file (one error with file:line:col and a hint) or print it
    /// as Graphviz DOT.
    Graph {
        /// The graph file (RON), e.g. pipeline.ron.
        file: PathBuf,
        /// Validate only (the default).
        #[arg(long)]
        check: bool,
        /// Print the graph as Graphviz DOT.
        #[arg(long)]
        dot: bool,
        /// Override a parameter: stage.param=value (repeatable).
        #[arg(long = "set")]
        set: Vec<String>,
    },
    /// Run a pipeline graph: one process per stage (iceoryx2); with --in-process, one thread per stage in this process.
    /// Writes OUT/states.csv (the sink's `out`).
    Run {
        /// The graph file (RON).
        #[arg(default_value = "pipeline.ron")]
        graph: PathBuf,
        /// Run every stage as a thread of this process (crossbeam channels), whatever
        /// the graph's transport.
        #[arg(long)]
        in_process: bool,
        /// Override a parameter: stage.param=value (repeatable, applied after the
        /// shorthands below).
        #[arg(long = "set")]
        set: Vec<String>,
        /// Shorthand for the capture stage's `input`.
        #[arg(long)]
        input: Option<PathBuf>,
        /// Shorthand for every CCA stage's `init`: auto, FILE.ron or FILE.pts.
        #[arg(long)]
        init: Option<String>,
        /// Shorthand for the sink's `out`.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Write DIR/report.json and DIR/trace.json (Chrome trace events, opens in
        /// Perfetto), the same files in process and between processes.
        #[arg(long, value_name = "DIR")]
        profile: Option<PathBuf>,
        /// Between processes: how long each stage process may take to say `ready`
        /// (its model loads included) before the run stops, seconds.
        #[arg(long, value_name = "SECONDS", default_value_t = 60.0,
              value_parser = positive_seconds)]
        ready_timeout: f64,
    },
    /// Pipeline benchmark: raw iceoryx2 ping-pong baseline, our per-hop overhead, and
    /// end-to-end latency / throughput of the seven-process, fused and in-process graphs
    /// on a preloaded 720x576 synthetic stream.
    BenchPipeline {
        /// Frames of the synthetic stream.
        #[arg(long, default_value_t = 300)]
        frames: usize,
        /// Round trips per baseline message size.
        #[arg(long, default_value_t = 2000)]
        iterations: usize,
        /// Working folder; the JSON report is written here too.
        #[arg(long, default_value = "out/bench-pipeline")]
        work: PathBuf,
    },
    /// Speed table: warp, CCA update, per-frame tracking, training (medians).
    Bench {
        /// Write the JSON report here.
        #[arg(long, default_value = "out/bench.json")]
        json: PathBuf,
        /// Repetitions for each median.
        #[arg(long, default_value_t = 200)]
        runs: usize,
        /// Candide-3 model file.
        #[arg(long)]
        model: Option<PathBuf>,
    },
}

/// The drift correction of `track`, `batch` and `worker` (docs/correction.md): on by
/// default, with the defaults of the default graph's `landmarks` stage, so that `track`
/// and `facetrack run pipeline.ron` give the same states.
#[derive(clap::Args, Debug)]
pub(crate) struct CorrectArgs {
    /// Drift correction: check every Nth tracked frame against 68 landmarks (dlib's shape
    /// predictor) and correct the track; 0 = off (the paper's tracker).
    #[arg(long, default_value_t = facetrack::track::correct::CorrectionConfig::default().every)]
    pub(crate) correct_every: u32,
    /// Drift correction: the check of frame n is applied when frame n + K starts (>= 1).
    #[arg(long, default_value_t = facetrack::track::correct::CorrectionConfig::default().delay)]
    pub(crate) correct_delay: u32,
    /// Drift correction: how far each check moves the output offset toward the bias a
    /// blend measured, in [0, 1] (0: no offset, the reported state is the tracker's).
    #[arg(long, default_value_t = facetrack::track::correct::CorrectionConfig::default().offset_gain)]
    pub(crate) correct_offset_gain: f64,
    /// Drift correction: keep the acquisition's shape units for the reported vertices (by
    /// default each check also fits the person's shape and the vertices use the running
    /// mean of those fits, unless the init file gave the shape).
    #[arg(long)]
    pub(crate) correct_hold_shape: bool,
    /// Drift correction: write each frame N frames late, with the checks applied by then
    /// (its tracked state plus their offset, its vertices with the shape learned by
    /// then); N = the delay − 1 gives every frame the checks of the frames up to its
    /// own. 0: each frame as it is tracked. Default: that of the default graph's
    /// `landmarks` stage (2).
    #[arg(long)]
    pub(crate) report_lag: Option<u32>,
}

impl CorrectArgs {
    /// The correction asked for (`None`: off), checked.
    pub(crate) fn config(
        &self,
    ) -> anyhow::Result<Option<facetrack::track::correct::CorrectionConfig>> {
        if let Some(lag) = self
            .report_lag
            .filter(|&l| l > 0 && self.correct_every == 0)
        {
            anyhow::bail!(
                "--report-lag {lag} writes frames late to give them the drift correction's later \
                 checks, but --correct-every 0 turns the correction off: drop one of the two"
            );
        }
        let defaults = facetrack::track::correct::CorrectionConfig::default();
        let config = facetrack::track::correct::CorrectionConfig {
            every: self.correct_every,
            delay: self.correct_delay,
            offset_gain: self.correct_offset_gain,
            learn_shape: !self.correct_hold_shape,
            report_lag: self.report_lag.unwrap_or(defaults.report_lag),
            ..defaults
        };
        let correction = (self.correct_every > 0).then_some(config);
        if let Some(c) = &correction {
            c.validate()?;
        }
        Ok(correction)
    }
}

/// How `batch` and `worker` track each video.
#[derive(clap::Args, Debug)]
pub(crate) struct BatchTrackArgs {
    /// The init of videos without their own `init=`: auto, FILE.ron, FILE.pts or FILE.csv.
    #[arg(long, default_value = "auto")]
    pub(crate) init: String,
    /// Run this pipeline graph in process for each video (its capture's input, CCA
    /// stages' init and sink's out set per video) instead of the library tracker.
    #[arg(long)]
    pub(crate) graph: Option<PathBuf>,
    /// Candide-3 model file (default: FACETRACK_MODEL, models/, ../shared/models/).
    #[arg(long)]
    pub(crate) model: Option<PathBuf>,
    /// Use raw brightness patches instead of zero-mean/unit-variance.
    #[arg(long)]
    pub(crate) raw: bool,
    /// Do not look for the face again after a loss or a shot cut.
    #[arg(long)]
    pub(crate) no_reacquire: bool,
    /// Also write OUT/NAME/states.jsonl.
    #[arg(long)]
    pub(crate) jsonl: bool,
    /// Stop each video after this many frames.
    #[arg(long)]
    pub(crate) max_frames: Option<usize>,
    #[command(flatten)]
    pub(crate) correct: CorrectArgs,
}

impl BatchTrackArgs {
    pub(crate) fn settings(self) -> anyhow::Result<app::batch::VideoSettings> {
        if let (Some(lag), Some(_)) = (self.correct.report_lag, &self.graph) {
            anyhow::bail!(
                "--report-lag {lag} is the library tracker's: with --graph the report lag is \
                 the `report_lag` of the graph's `landmarks` stage; set it in the graph file"
            );
        }
        let mut config = TrackerConfig::default();
        if self.raw {
            config.normalisation = Normalisation::Raw;
        }
        Ok(app::batch::VideoSettings {
            init: app::initialise::InitSource::parse(&self.init),
            model: self.model,
            config,
            session: app::session::SessionOptions {
                reacquire: !self.no_reacquire,
                correction: self.correct.config()?,
                ..Default::default()
            },
            jsonl: self.jsonl,
            max_frames: self.max_frames,
            graph: self.graph,
        })
    }
}

/// The data sets of `facetrack eval`.
#[derive(Subcommand, Debug)]
pub(crate) enum EvalDataset {
    /// Real video: NME of a tracker's mesh against a 68-point landmark reference
    /// (eval/ref/, tools/make-references) through the 46 iBUG-Candide pairs; prints a
    /// table, writes JSON with the per-frame NME.
    Landmarks {
        /// The reference: CLIP.mediapipe.csv or CLIP.dlib.csv.
        #[arg(long = "ref")]
        reference: PathBuf,
        /// The tracker's states.csv.
        #[arg(long, required_unless_present = "against")]
        states: Option<PathBuf>,
        /// Another reference to score instead of states.csv (landmarker against
        /// landmarker).
        #[arg(long, conflicts_with = "states")]
        against: Option<PathBuf>,
        /// Also score the model floor: per frame, a fit of pose, shape units and
        /// animation to the reference's own points.
        #[arg(long)]
        floor: bool,
        /// Write the report here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Candide-3 model file (for --floor).
        #[arg(long)]
        model: Option<PathBuf>,
    },
    /// BU head pose: track every NAME.avi of DIR (auto init), score against NAME.dat
    /// as OpenFace's scripts do; OUT/NAME-pose.png, OUT/bu-report.json.
    Bu {
        /// Folder of NAME.avi + NAME.dat.
        dir: PathBuf,
        /// Output folder.
        #[arg(long, default_value = "out/eval-bu")]
        out: PathBuf,
        /// Tracking camera: openface (fx = fy = 500, cx = 160, cy = 120) or image
        /// (focal = frame width).
        #[arg(long, default_value = "openface")]
        camera: String,
        /// Also track with pose noise (±3°, ±10 % of the head width) and score both.
        #[arg(long)]
        pose_noise: bool,
        /// Track at most this many frames per sequence.
        #[arg(long)]
        max_frames: Option<usize>,
        /// Candide-3 model file.
        #[arg(long)]
        model: Option<PathBuf>,
    },
    /// FGNet talking face: init from the first frame's points, track, the paper's point
    /// std metric; OUT/talking-face-*.png, OUT/talking-face-report.json.
    TalkingFace {
        /// Folder of franck_NNNNN.jpg + franck_NNNNN.pts.
        dir: PathBuf,
        /// Frames A..B (B excluded) or A..=B, by number (default: all).
        #[arg(long, value_parser = app::eval_cmd::parse_frames)]
        frames: Option<(u64, u64)>,
        /// Output folder.
        #[arg(long, default_value = "out/eval-talking-face")]
        out: PathBuf,
        /// Also track with pose noise (±3°, ±10 % of the head width) and score both.
        #[arg(long)]
        pose_noise: bool,
        /// Candide-3 model file.
        #[arg(long)]
        model: Option<PathBuf>,
    },
}

/// Parses `WIDTHxHEIGHT`.
pub(crate) fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let bad = || format!("`{s}`: expected WIDTHxHEIGHT with even sides, e.g. 720x576");
    let (w, h) = s.split_once('x').ok_or_else(bad)?;
    let (w, h): (usize, usize) = (w.parse().map_err(|_| bad())?, h.parse().map_err(|_| bad())?);
    if w < 64 || h < 64 || w % 2 == 1 || h % 2 == 1 {
        return Err(bad());
    }
    Ok((w, h))
}

/// Parses a positive number of seconds (at most a day).
pub(crate) fn positive_seconds(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v > 0.0 && v <= 86_400.0 => Ok(v),
        _ => Err(format!(
            "`{s}`: expected a number of seconds above 0 and at most 86400, e.g. 120"
        )),
    }
}
