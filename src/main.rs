//! The `facetrack` command line: a thin layer over [`facetrack::app`].
use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;
use facetrack::app;
use facetrack::track::TrackerConfig;
use facetrack::warp::Normalisation;

mod cli;
use cli::{Cli, Cmd, EvalDataset};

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
