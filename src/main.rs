//! The `facetrack` command line: a thin layer over [`facetrack::app`].
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use facetrack::app;
use facetrack::track::TrackerConfig;
use facetrack::warp::Normalisation;

/// Monocular 3D head pose and facial animation tracking (Candide-3 + CCA).
#[derive(Parser, Debug)]
#[command(name = "facetrack", version, about)]
struct Cli {
    /// More log output on stderr: -v for what happens (acquisitions, losses, cuts,
    /// training), -vv for details (detection times), -vvv for everything.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    verbose: u8,
    /// dlib's 68-point landmark model, read by `--init auto` and the re-acquisition
    /// (default: FACETRACK_LANDMARKS, else Debian's libdlib-data file
    /// /usr/share/dlib/shape_predictor_68_face_landmarks.dat). Sets FACETRACK_LANDMARKS
    /// for this process and the pipeline's stage processes.
    #[arg(long, global = true, value_name = "PATH")]
    landmarks: Option<PathBuf>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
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
struct CorrectArgs {
    /// Drift correction: check every Nth tracked frame against 68 landmarks (dlib's shape
    /// predictor) and correct the track; 0 = off (the paper's tracker).
    #[arg(long, default_value_t = facetrack::track::correct::CorrectionConfig::default().every)]
    correct_every: u32,
    /// Drift correction: the check of frame n is applied when frame n + K starts (>= 1).
    #[arg(long, default_value_t = facetrack::track::correct::CorrectionConfig::default().delay)]
    correct_delay: u32,
    /// Drift correction: how far each check moves the output offset toward the bias a
    /// blend measured, in [0, 1] (0: no offset, the reported state is the tracker's).
    #[arg(long, default_value_t = facetrack::track::correct::CorrectionConfig::default().offset_gain)]
    correct_offset_gain: f64,
}

impl CorrectArgs {
    /// The correction asked for (`None`: off), checked.
    fn config(&self) -> anyhow::Result<Option<facetrack::track::correct::CorrectionConfig>> {
        let correction =
            (self.correct_every > 0).then(|| facetrack::track::correct::CorrectionConfig {
                every: self.correct_every,
                delay: self.correct_delay,
                offset_gain: self.correct_offset_gain,
                ..Default::default()
            });
        if let Some(c) = &correction {
            c.validate()?;
        }
        Ok(correction)
    }
}

/// How `batch` and `worker` track each video.
#[derive(clap::Args, Debug)]
struct BatchTrackArgs {
    /// The init of videos without their own `init=`: auto, FILE.ron, FILE.pts or FILE.csv.
    #[arg(long, default_value = "auto")]
    init: String,
    /// Run this pipeline graph in process for each video (its capture's input, CCA
    /// stages' init and sink's out set per video) instead of the library tracker.
    #[arg(long)]
    graph: Option<PathBuf>,
    /// Candide-3 model file (default: FACETRACK_MODEL, models/, ../shared/models/).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Use raw brightness patches instead of zero-mean/unit-variance.
    #[arg(long)]
    raw: bool,
    /// Do not look for the face again after a loss or a shot cut.
    #[arg(long)]
    no_reacquire: bool,
    /// Also write OUT/NAME/states.jsonl.
    #[arg(long)]
    jsonl: bool,
    /// Stop each video after this many frames.
    #[arg(long)]
    max_frames: Option<usize>,
    #[command(flatten)]
    correct: CorrectArgs,
}

impl BatchTrackArgs {
    fn settings(self) -> anyhow::Result<app::batch::VideoSettings> {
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
enum EvalDataset {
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

fn run_eval_dataset(d: EvalDataset) -> anyhow::Result<()> {
    use app::eval_cmd as ec;
    let no_font =
        || eprintln!("note: no TrueType font found (see facetrack::plot); the plots have no text");
    match d {
        EvalDataset::Landmarks {
            reference,
            states,
            against,
            floor,
            json,
            model,
        } => {
            let estimate = match (states, against) {
                (Some(s), _) => ec::LandmarkEstimate::States(s),
                (None, Some(a)) => ec::LandmarkEstimate::Reference(a),
                (None, None) => anyhow::bail!("eval landmarks: give --states or --against"),
            };
            let r = ec::eval_landmarks(&ec::LandmarksEvalOptions {
                reference,
                estimate,
                floor,
                model,
                json: json.clone(),
            })?;
            print!("{}", ec::format_landmarks(&r));
            if let Some(j) = json {
                println!("wrote {}", j.display());
            }
        }
        EvalDataset::Bu {
            dir,
            out,
            camera,
            pose_noise,
            max_frames,
            model,
        } => {
            let camera = match camera.as_str() {
                "openface" => ec::BuCamera::OpenFace,
                "image" => ec::BuCamera::Image,
                c => anyhow::bail!("--camera {c}: expected openface or image"),
            };
            let r = ec::eval_bu(&ec::BuEvalOptions {
                dir,
                out,
                model,
                camera,
                pose_noise,
                max_frames,
            })?;
            print!("{}", ec::format_bu(&r));
            for s in &r.sequences {
                println!("wrote {}", s.plot.display());
            }
            println!("wrote {}", r.json.display());
            if !r.plots_have_text {
                no_font();
            }
        }
        EvalDataset::TalkingFace {
            dir,
            frames,
            out,
            pose_noise,
            model,
        } => {
            let r = ec::eval_talking_face(&ec::TalkingFaceOptions {
                dir,
                out,
                frames,
                model,
                pose_noise,
            })?;
            print!("{}", ec::format_talking_face(&r));
            for p in &r.plots {
                println!("wrote {}", p.display());
            }
            println!("wrote {}", r.json.display());
            if !r.plots_have_text {
                no_font();
            }
        }
    }
    Ok(())
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.cmd {
        Cmd::Track {
            correct,
            input,
            init,
            out,
            model,
            raw,
            save_model,
            load_model,
            max_frames,
            overlay,
            no_reacquire,
            gt,
            jsonl,
        } => {
            let correction = correct.config()?;
            let mut config = TrackerConfig::default();
            if raw {
                config.normalisation = Normalisation::Raw;
            }
            let s = app::track_video(&app::TrackOptions {
                input,
                init: app::initialise::InitSource::parse(&init),
                out,
                model,
                config,
                save_model,
                load_model,
                pose_noise: None,
                max_frames,
                overlay: overlay.clone(),
                session: app::session::SessionOptions {
                    reacquire: !no_reacquire,
                    correction,
                    ..Default::default()
                },
                jsonl,
            })?;
            println!(
                "tracked {} frames ({} lost, {} reacquired, {} corrected, shot cuts at {:?}): training {:.3} s, tracking {:.3} ms/frame",
                s.frames,
                s.lost,
                s.reacquired,
                s.corrected,
                s.cuts,
                s.train_s,
                s.track_s_per_frame * 1e3
            );
            if let Some(c) = &s.corrections {
                println!(
                    "landmark checks: {} ({} agreed, {} blended, {} reset, {} judged lost, {} gated)",
                    c.checked, c.agreed, c.blend, c.reset, c.lost, c.gated
                );
            }
            println!("wrote {}", s.states.display());
            println!("wrote {}", s.events.display());
            if jsonl {
                println!("wrote {}", s.states.with_extension("jsonl").display());
            }
            print_plots(&s.states, gt.as_deref())?;
            if let Some(o) = &overlay {
                println!("wrote {}", o.display());
            }
        }
        Cmd::Batch {
            manifest,
            out,
            jobs,
            shard,
            shards,
            track,
        } => {
            let env = |k: &str| std::env::var(k).ok();
            let shard = app::batch::shard::resolve(shard, shards, &env)?;
            let r = app::batch::run_batch(&app::batch::BatchOptions {
                manifest,
                out: out.clone(),
                jobs: jobs.unwrap_or_else(app::batch::default_jobs),
                shard,
                settings: track.settings()?,
            })?;
            print!("{}", app::batch::format_summary(&r));
            println!("wrote {}", app::batch::report_path(&out, shard).display());
            if r.failed > 0 {
                anyhow::bail!(
                    "{} of {} videos failed (their errors are above and in the report)",
                    r.failed,
                    r.videos.len()
                );
            }
        }
        Cmd::Enqueue { queue, manifest } => {
            let n = app::batch::queue::enqueue(&queue, &manifest)?;
            println!(
                "enqueued {n} videos on {queue} (stream {}, subject {})",
                app::batch::queue::STREAM,
                app::batch::queue::SUBJECT
            );
        }
        Cmd::Worker {
            queue,
            out,
            idle_exit,
            ack_wait,
            max_deliver,
            track,
        } => {
            let secs = |what: &str, v: f64| {
                std::time::Duration::try_from_secs_f64(v)
                    .map_err(|_| anyhow::anyhow!("{what} {v}: give a number of seconds >= 0"))
            };
            let s = app::batch::queue::worker(&app::batch::queue::WorkerOptions {
                url: queue,
                out,
                idle_exit: idle_exit.map(|v| secs("--idle-exit", v)).transpose()?,
                ack_wait: secs("--ack-wait", ack_wait)?,
                max_deliver,
                settings: track.settings()?,
            })?;
            let count = |st| s.videos.iter().filter(|v| v.status == st).count();
            use app::batch::Status;
            println!(
                "worker: {} done, {} skipped, {} failed deliveries, {} malformed messages",
                count(Status::Done),
                count(Status::Skipped),
                count(Status::Failed),
                s.malformed
            );
        }
        Cmd::Synth {
            scenario,
            out,
            frames,
            texture,
            background,
            seed,
            model,
            size,
            format,
        } => {
            let samples = app::samples_dir();
            let args = app::SynthArgs {
                scenario,
                out,
                frames,
                texture: texture.unwrap_or_else(|| samples.join("takeo.ppm")),
                background,
                model,
                seed,
                size,
            };
            if format != facetrack::synth::formats::SynthFormat::Native {
                let s = app::eval_cmd::synth_fixture(&args, format)?;
                println!("rendered {} frames", s.frames);
                for f in &s.files {
                    println!("wrote {}", f.display());
                }
                return Ok(());
            }
            let s = app::synth_scenario(&args)?;
            println!(
                "rendered {} frames\nwrote {}\nwrote {}\nwrote {}",
                s.frames,
                s.video.display(),
                s.gt.display(),
                s.init.display()
            );
            if let Some(((a, b), p)) = &s.occlusion {
                println!(
                    "wrote {} (occluder on frames {a}..{b}: in the video, not in gt.csv)",
                    p.display()
                );
            }
        }
        Cmd::Eval {
            dataset: Some(d), ..
        } => run_eval_dataset(d)?,
        Cmd::Eval {
            dataset: None,
            gt,
            states,
            json,
            model,
            window,
        } => {
            let (Some(gt), Some(states)) = (gt, states) else {
                anyhow::bail!(
                    "eval: give --gt GT.csv and --states STATES.csv, or a data set: \
                     `eval bu DIR` or `eval talking-face DIR`"
                );
            };
            let r = app::eval_files(&gt, &states, json.as_deref(), model.as_deref())?;
            print!("{}", facetrack::eval::format_table(&r));
            if let Some(j) = &json {
                println!("wrote {}", j.display());
            }
            if let Some(w) = window {
                let wj = json.as_ref().map(|j| j.with_extension("window.json"));
                let r = app::eval_window_files(&gt, &states, w, wj.as_deref(), model.as_deref())?;
                print!("\n{}", facetrack::eval::format_window(&r));
                if let Some(j) = wj {
                    println!("wrote {}", j.display());
                }
            }
        }
        Cmd::Sensitivity {
            input,
            init,
            gt,
            out,
            max_frames,
            model,
        } => {
            let r = app::sensitivity(&input, &init, &gt, &out, model.as_deref(), max_frames)?;
            println!(
                "without pose noise:\n{}",
                facetrack::eval::format_table(&r.clean)
            );
            println!(
                "with pose noise (±{}°, ±{} % of head width before the animation SFIs):\n{}",
                r.rot_noise_deg,
                r.trans_noise_pct_width,
                facetrack::eval::format_table(&r.noisy)
            );
            let path = out.join("sensitivity.json");
            facetrack::io::write_atomic(
                &path,
                (serde_json::to_string_pretty(&r)? + "\n").as_bytes(),
            )
            .with_context(|| format!("writing {}", path.display()))?;
            println!(
                "AU MAE mean: {:.4} without, {:.4} with pose noise\nwrote {}",
                r.clean.au_mae_mean,
                r.noisy.au_mae_mean,
                path.display()
            );
        }
        Cmd::Graph {
            file,
            check: _,
            dot,
            set,
        } => {
            let g = facetrack::graph::load_with_overrides(&file, &set)?;
            if dot {
                print!("{}", facetrack::graph::to_dot(&g));
            } else {
                println!(
                    "{}: valid ({} stages, {} links)",
                    file.display(),
                    g.graph.stages.len(),
                    g.graph.links.len()
                );
            }
        }
        Cmd::Run {
            graph,
            in_process,
            set,
            input,
            init,
            out,
            profile,
            ready_timeout,
        } => {
            let text = std::fs::read_to_string(&graph)
                .with_context(|| format!("reading {}", graph.display()))?;
            let mut overrides = facetrack::pipeline::shorthand_overrides(
                &text,
                &graph.display().to_string(),
                input.as_deref(),
                init.as_deref(),
                out.as_deref(),
            )?;
            overrides.extend(set);
            let g = facetrack::graph::load_with_overrides(&graph, &overrides)?;
            g.graph.permissions.apply();
            if in_process || g.graph.transport == facetrack::graph::Transport::InProcess {
                let opts = facetrack::pipeline::RunOptions {
                    profile_dir: profile.clone(),
                    ..Default::default()
                };
                let r = facetrack::pipeline::run_in_process(&g, opts)?;
                print!("{}", r.format_table());
                if let Some(dir) = &profile {
                    println!(
                        "wrote {} and {}",
                        dir.join("report.json").display(),
                        dir.join("trace.json").display()
                    );
                }
                print_sink_outputs(&g.graph)?;
            } else {
                let opts = facetrack::pipeline::launcher::LaunchOptions {
                    sets: overrides,
                    profile_dir: profile.clone(),
                    stage_dir: None,
                    verbose: true,
                    idle_probe: None,
                    ready_timeout: Some(std::time::Duration::from_secs_f64(ready_timeout)),
                };
                let r = match facetrack::pipeline::launcher::launch(&graph, &opts) {
                    Err(facetrack::pipeline::launcher::LaunchError::Interrupted(reason)) => {
                        eprintln!("facetrack: interrupted ({reason:?}); every stage was stopped");
                        return Err(Interrupted.into());
                    }
                    r => r?,
                };
                print!("{}", r.profile.format_table());
                println!(
                    "run {}: {} frames captured, {} written",
                    r.run, r.frames_in, r.frames_out
                );
                if let Some(dir) = &profile {
                    println!(
                        "wrote {} and {}",
                        dir.join("report.json").display(),
                        dir.join("trace.json").display()
                    );
                }
                print_sink_outputs(&g.graph)?;
            }
        }
        Cmd::BenchPipeline {
            frames,
            iterations,
            work,
        } => {
            let r = app::bench_pipeline::run(&app::bench_pipeline::BenchPipelineArgs {
                frames,
                iterations,
                work: work.clone(),
                root: std::env::current_dir()?,
            })?;
            print!("{}", app::bench_pipeline::format_table(&r));
            let json = work.join("bench-pipeline.json");
            facetrack::io::write_atomic(
                &json,
                (serde_json::to_string_pretty(&r)? + "\n").as_bytes(),
            )
            .with_context(|| format!("writing {}", json.display()))?;
            println!("wrote {}", json.display());
        }
        Cmd::Bench { json, runs, model } => {
            let r = app::bench::run(model.as_deref(), runs)?;
            print!("{}", app::bench::format_table(&r));
            if let Some(parent) = json.parent() {
                std::fs::create_dir_all(parent).ok();
            }
            facetrack::io::write_atomic(
                &json,
                (serde_json::to_string_pretty(&r)? + "\n").as_bytes(),
            )
            .with_context(|| format!("writing {}", json.display()))?;
            println!("wrote {}", json.display());
        }
    }
    Ok(())
}

/// Parses `WIDTHxHEIGHT`.
fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let bad = || format!("`{s}`: expected WIDTHxHEIGHT with even sides, e.g. 720x576");
    let (w, h) = s.split_once('x').ok_or_else(bad)?;
    let (w, h): (usize, usize) = (w.parse().map_err(|_| bad())?, h.parse().map_err(|_| bad())?);
    if w < 64 || h < 64 || w % 2 == 1 || h % 2 == 1 {
        return Err(bad());
    }
    Ok((w, h))
}

/// Parses a positive number of seconds (at most a day).
fn positive_seconds(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v > 0.0 && v <= 86_400.0 => Ok(v),
        _ => Err(format!(
            "`{s}`: expected a number of seconds above 0 and at most 86400, e.g. 120"
        )),
    }
}

/// A run stopped by Ctrl-C (exit status 130).
#[derive(Debug)]
struct Interrupted;

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("interrupted")
    }
}

impl std::error::Error for Interrupted {}

/// Writes the pose and animation plots beside `states` and says where.
/// Prints what each built-in sink of the graph wrote (states.csv, states.jsonl and the
/// overlay video when its params ask for them), and plots its states.
fn print_sink_outputs(graph: &facetrack::graph::Graph) -> anyhow::Result<()> {
    for s in graph
        .stages
        .iter()
        .filter(|s| s.kind.as_deref() == Some("sink"))
    {
        let Some(out) = s.params.get("out").and_then(|v| v.as_str()) else {
            continue;
        };
        let out = std::path::Path::new(out);
        let states = out.join("states.csv");
        if !states.is_file() {
            continue;
        }
        println!("wrote {}", states.display());
        let asked = |name: &str| s.params.get(name).and_then(|v| v.as_bool()) == Some(true);
        for (param, file) in [("jsonl", "states.jsonl"), ("overlay", "overlay.mp4")] {
            let p = out.join(file);
            if asked(param) && p.is_file() {
                println!("wrote {}", p.display());
            }
        }
        print_plots(&states, None)?;
    }
    Ok(())
}

fn print_plots(states: &std::path::Path, gt: Option<&std::path::Path>) -> anyhow::Result<()> {
    let (files, text) = app::plots::plot_states(states, gt)?;
    for f in &files {
        println!("wrote {}", f.display());
    }
    if !text {
        eprintln!(
            "facetrack: no font found for the plots' text (install fonts-dejavu-core, or set \
             FACETRACK_FONT=FILE.ttf): the plots have no labels"
        );
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if let Some(p) = &cli.landmarks {
        // Before any thread starts; the stage processes inherit it.
        std::env::set_var(facetrack::landmarks::PATH_ENV, p);
    }
    // What facetrack creates is the user's alone unless a graph says otherwise.
    facetrack::graph::Permissions::User.apply();
    let level = match cli.verbose {
        0 => tracing::Level::WARN,
        1 => tracing::Level::INFO,
        2 => tracing::Level::DEBUG,
        _ => tracing::Level::TRACE,
    };
    tracing_subscriber::fmt()
        .with_max_level(level)
        .with_writer(std::io::stderr)
        .with_target(false)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) if e.is::<Interrupted>() => ExitCode::from(130),
        Err(e) => {
            eprintln!("facetrack: error: {}", error_text(&e));
            ExitCode::FAILURE
        }
    }
}

/// `e` and its causes, each once: many errors name their cause in their own message
/// already (`stage `x`: {source}`), so a cause whose text is there is not repeated.
fn error_text(e: &anyhow::Error) -> String {
    let mut out = e.to_string();
    for cause in e.chain().skip(1) {
        let c = cause.to_string();
        if !out.contains(&c) {
            out += ": ";
            out += &c;
        }
    }
    out
}
