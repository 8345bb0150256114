//! [`run_in_process`]: the graph checked ([`plan`]), frame 0 read and the SFIs trained on
//! it ([`train_ccas`]), every stage's thread body built, the channels wired ([`wire`]),
//! the threads run ([`run_threads`]) and the report gathered ([`gather`]).

use super::*;

fn run_id() -> u64 {
    crate::pipeline::messages::monotonic_ns() ^ ((std::process::id() as u64) << 40)
}

/// What [`run_in_process`] runs: the stages by kind, and the one capture,
/// reference-update, sink and CCA stage per SFI (with its init source) it needs.
struct Plan<'g> {
    by_kind: HashMap<&'g str, Vec<usize>>,
    capture_i: usize,
    ref_i: usize,
    sink_i: usize,
    cca: Vec<(usize, InitSource)>,
}

/// Checks what of `graph` can run in one process and reads every init file, before
/// anything is opened.
fn plan(graph: &ValidGraph) -> Result<Plan<'_>, PipelineError> {
    // Check what can run and read every init file before opening anything.
    let mut by_kind: HashMap<&str, Vec<usize>> = HashMap::new();
    let mut cca: Vec<Option<(usize, InitSource)>> = vec![None, None, None];
    for (i, s) in graph.stages.iter().enumerate() {
        let kind = match &s.source {
            StageSource::Kind(k) => k.name,
            StageSource::Exec(p) => {
                return Err(PipelineError::Unsupported {
                    stage: s.name.clone(),
                    reason: format!(
                        "`exec` stages ({}) run only with the multi-process transport",
                        p.display()
                    ),
                })
            }
        };
        by_kind.entry(kind).or_default().push(i);
        if let Some(k) = sfi_of_kind(kind) {
            if cca[k].is_some() {
                return Err(PipelineError::Unsupported {
                    stage: s.name.clone(),
                    reason: format!("a second stage for SFI {k}"),
                });
            }
            cca[k] = Some((i, init_source(&s.name, &s.params)?));
        }
    }
    let one = |kind: &str| -> Result<usize, PipelineError> {
        match by_kind.get(kind).map(Vec::as_slice) {
            Some([i]) => Ok(*i),
            Some(many) => Err(PipelineError::Unsupported {
                stage: graph.stages[many[1]].name.clone(),
                reason: format!("the in-process runner takes one `{kind}` stage"),
            }),
            None => Err(PipelineError::Unsupported {
                stage: graph.file.clone(),
                reason: format!("the graph has no `{kind}` stage"),
            }),
        }
    };
    let capture_i = one("capture")?;
    let ref_i = one("reference-update")?;
    let sink_i = one("sink")?;
    let cca: Vec<(usize, InitSource)> = cca
        .into_iter()
        .enumerate()
        .map(|(k, c)| {
            c.ok_or_else(|| PipelineError::Unsupported {
                stage: graph.file.clone(),
                reason: format!("the graph has no CCA stage for SFI {k}"),
            })
        })
        .collect::<Result<_, _>>()?;
    for (i, init) in &cca[1..] {
        if *init != cca[0].1 {
            return Err(PipelineError::Unsupported {
                stage: graph.stages[*i].name.clone(),
                reason: format!(
                    "its init (`{init}`) differs from that of `{}` (`{}`): the stages must \
                     track one person",
                    graph.stages[cca[0].0].name, cca[0].1
                ),
            });
        }
    }
    Ok(Plan {
        by_kind,
        capture_i,
        ref_i,
        sink_i,
        cca,
    })
}

/// The channels of `graph`: one per linked input port, bounded by the feeding outputs'
/// buffers; each stage's [`Ports`].
fn wire(graph: &ValidGraph) -> Vec<Ports> {
    let mut ports: Vec<Ports> = graph
        .stages
        .iter()
        .map(|s| Ports {
            stage: s.name.clone(),
            ..Ports::default()
        })
        .collect();
    let index: HashMap<&str, usize> = graph
        .stages
        .iter()
        .enumerate()
        .map(|(i, s)| (s.name.as_str(), i))
        .collect();
    let mut senders: HashMap<(usize, String), Sender<Msg>> = HashMap::new();
    for l in &graph.links {
        let (Some(&from), Some(&to)) = (
            index.get(l.from.stage.as_str()),
            index.get(l.to.stage.as_str()),
        ) else {
            continue;
        };
        let key = (to, l.to.port.clone());
        let tx = match senders.get(&key) {
            Some(tx) => tx.clone(),
            None => {
                let cap = graph
                    .links_to(&l.to.stage, &l.to.port)
                    .filter_map(|f| graph.limits.service(&f.from.stage, &f.from.port))
                    .map(|s| s.buffer)
                    .max()
                    .unwrap_or(2)
                    .max(1);
                let (tx, rx) = bounded(cap);
                ports[to].inputs.insert(l.to.port.clone(), rx);
                let from: Vec<String> = graph
                    .links_to(&l.to.stage, &l.to.port)
                    .map(|f| format!("{}.{}", f.from.stage, f.from.port))
                    .collect();
                let name = format!("{} -> {}.{}", from.join(", "), l.to.stage, l.to.port);
                ports[to].links.insert(l.to.port.clone(), name.into());
                senders.insert(key, tx.clone());
                tx
            }
        };
        let target_sfi = sfi_of_kind(graph.stages[to].kind_name());
        ports[from]
            .outputs
            .entry(l.from.port.clone())
            .or_default()
            .push(Out { target_sfi, tx });
    }
    drop(senders);
    ports
}

/// What each stage thread returned, by stage index.
type ThreadResults = Vec<(usize, Result<Stats, PipelineError>)>;

/// Runs every stage's body on a thread of its own over its ports and waits for all;
/// their results and the wall time in seconds. `trace`: keep trace events.
fn run_threads(
    graph: &ValidGraph,
    bodies: Vec<Option<Body>>,
    ports: Vec<Ports>,
    trace: bool,
) -> Result<(ThreadResults, f64), PipelineError> {
    // One thread per stage, each with its recorder.
    let precision = graph.graph.profiling.histogram_precision;
    let t_run = Instant::now();
    let mut handles = Vec::new();
    for (i, (body, p)) in bodies.into_iter().zip(ports).enumerate() {
        let Some(body) = body else {
            continue;
        };
        let name = graph.stages[i].name.clone();
        let st = Stats::new(&name, graph.stages[i].kind_name(), precision, trace)?;
        let h = std::thread::Builder::new()
            .name(name.clone())
            .spawn(move || {
                body(p, st).map(|mut st| {
                    // What the thread received after its last recorded message.
                    let m = take_meter();
                    st.rec.count_received(m.received);
                    for (link, ns) in &m.hops {
                        st.rec.record_hop(link, *ns);
                    }
                    st.cpu_ns = thread_cpu_ns();
                    st
                })
            })
            .map_err(|e| PipelineError::Stage {
                stage: name.clone(),
                source: StageError::Protocol(format!("cannot start its thread: {e}")),
            })?;
        handles.push((i, h));
    }
    let mut results = Vec::new();
    for (i, h) in handles {
        let r = h.join().unwrap_or_else(|_| {
            Err(PipelineError::Panicked {
                stage: graph.stages[i].name.clone(),
            })
        });
        results.push((i, r));
    }
    let track_s = t_run.elapsed().as_secs_f64();
    Ok((results, track_s))
}

/// The run's report from the stage threads' results (`capture_i`, `ref_i`, `sink_i`:
/// those stages' indices), the states file, and the training and tracking times.
fn gather(
    graph: &ValidGraph,
    mut results: ThreadResults,
    [capture_i, ref_i, sink_i]: [usize; 3],
    states_csv: PathBuf,
    train_s: f64,
    track_s: f64,
) -> RunReport {
    let mut report = RunReport {
        frames_in: 0,
        frames_out: 0,
        lost: 0,
        states_csv,
        train_s,
        track_s,
        latency_p50_us: 0.0,
        latency_p99_us: 0.0,
        stages: Vec::new(),
        profile: RunProfile {
            stages: Vec::new(),
            frames: 0,
            wall_s: track_s,
            transport: "in-process".into(),
            graph: graph.file.clone(),
            restarts: Vec::new(),
        },
    };
    results.sort_by_key(|(i, _)| *i);
    for (i, r) in results {
        let Ok(st) = r else { continue };
        let s = &graph.stages[i];
        let mut p = st.rec.finish((track_s * 1e9) as u64);
        // The thread's CPU time, not the process's.
        p.cpu_ns = st.cpu_ns;
        let messages = if p.frames > 0 { p.frames } else { p.count };
        if i == capture_i {
            report.frames_in = messages;
        }
        if i == sink_i {
            report.frames_out = messages;
        }
        if i == ref_i {
            report.lost = st.lost;
            let mut lat: Vec<f64> = st.latencies.iter().map(|v| *v as f64 / 1e3).collect();
            lat.sort_by(f64::total_cmp);
            report.latency_p50_us = percentile(&lat, 0.5);
            report.latency_p99_us = percentile(&lat, 0.99);
        }
        report.stages.push(StageReport {
            name: s.name.clone(),
            kind: s.kind_name().to_string(),
            messages,
            p50_us: p.service_us.p50,
            p99_us: p.service_us.p99,
        });
        report.profile.stages.push(p);
    }
    report
}

/// Each SFI's CCA stage, trained on frame 0 (or loaded from its `trained` file), the
/// three in parallel.
fn train_ccas(
    graph: &ValidGraph,
    cca: &[(usize, InitSource)],
    people: &[Person],
    configs: &[TrackerConfig],
    view0: &crate::frame::FrameView<'_>,
    run_id: u64,
) -> Result<Vec<Option<CcaStage>>, PipelineError> {
    let trained: Vec<Result<CcaStage, PipelineError>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..3)
            .map(|k| {
                let (person, config) = (&people[k], configs[k].clone());
                let stage = &graph.stages[cca[k].0];
                let name = stage.name.clone();
                let trained = str_param(&stage.params, "trained").map(PathBuf::from);
                scope.spawn(move || {
                    match trained {
                        // A saved model instead of training (its frame-0 references too).
                        Some(path) => CcaStage::load(k, person, config, &path, run_id),
                        None => CcaStage::train(k, person, view0, config, run_id),
                    }
                    .map_err(stage_err(&name))
                })
            })
            .collect();
        handles
            .into_iter()
            .zip(cca)
            .map(|(h, (i, _))| {
                h.join().unwrap_or_else(|_| {
                    Err(PipelineError::Panicked {
                        stage: graph.stages[*i].name.clone(),
                    })
                })
            })
            .collect()
    });
    trained.into_iter().map(|r| r.map(Some)).collect()
}

/// Runs `graph` in this process (whatever its `transport` says) and returns the counts
/// and timings. Every built-in kind runs; `exec` stages cannot (they are programs).
/// Each of `pose-cca`, `upper-face-cca` and `mouth-cca` (fused or not) must appear once,
/// with the same init file contents, and there must be one capture, one
/// reference-update and one sink.
pub fn run_in_process(graph: &ValidGraph, opts: RunOptions) -> Result<RunReport, PipelineError> {
    let run_id = run_id();
    let mut models = HashMap::new();
    let Plan {
        by_kind,
        capture_i,
        ref_i,
        sink_i,
        cca,
    } = plan(graph)?;

    // Capture: open, and read frame 0 for training.
    let cap_stage = &graph.stages[capture_i];
    let input = PathBuf::from(str_param(&cap_stage.params, "input").unwrap_or_default());
    let pacing = match str_param(&cap_stage.params, "pacing") {
        Some("realtime") => Pacing::Realtime,
        _ => Pacing::AsFastAsPossible,
    };
    let max_frames = cap_stage
        .params
        .get("max_frames")
        .and_then(Value::as_int)
        .map(|m| m.max(1) as u64);
    let mut capture = Capture::open_sized(
        &input,
        run_id,
        max_frames,
        pacing,
        crate::pipeline::stages::camera_size(&cap_stage.params),
    )
    .map_err(stage_err(&cap_stage.name))?;
    if cap_stage
        .params
        .get("preload")
        .and_then(Value::as_bool)
        .unwrap_or(false)
    {
        capture.preload().map_err(stage_err(&cap_stage.name))?;
    }
    let frame0 = capture
        .next_frame()
        .map_err(stage_err(&cap_stage.name))?
        .ok_or_else(|| PipelineError::Stage {
            stage: cap_stage.name.clone(),
            source: StageError::Protocol(format!("{}: the video has no frames", input.display())),
        })?;

    // The state of frame 0, once for every stage. With `auto` and no face on frame 0,
    // reference-update searches the next frames and trains on the first face it finds.
    let view0 = frame0.view().map_err(|e| PipelineError::Stage {
        stage: cap_stage.name.clone(),
        source: e.into(),
    })?;
    let first = &graph.stages[cca[0].0];
    let ref_stage = &graph.stages[ref_i];
    let reacquire = reacquire_param(ref_stage);
    let loads = cca
        .iter()
        .any(|(i, _)| str_param(&graph.stages[*i].params, "trained").is_some());
    let init = match resolve_init(
        &first.name,
        &cca[0].1,
        &stage_model(&first.name, &first.params, &mut models)?,
        &view0,
        &input.display().to_string(),
    ) {
        Ok(init) => Some(init),
        Err(PipelineError::Initialise { source, .. })
            if matches!(*source, InitialiseError::NoFace { .. }) && reacquire && !loads =>
        {
            None
        }
        Err(e) => return Err(e),
    };
    let (width, height) = (frame0.header.width as usize, frame0.header.height as usize);

    // Train every SFI on frame 0, in parallel.
    let t_train = Instant::now();
    let mut cca_models = Vec::new();
    let mut configs = Vec::new();
    for (i, _) in &cca {
        let s = &graph.stages[*i];
        cca_models.push(stage_model(&s.name, &s.params, &mut models)?);
        configs.push(cca_config(s));
    }
    let people: Option<Vec<Person>> = init.as_ref().map(|init| {
        cca_models
            .iter()
            .map(|m| Person::new(m.clone(), init.clone(), width, height))
            .collect()
    });
    let cca_stages = match &people {
        None => vec![None, None, None],
        Some(people) => train_ccas(graph, &cca, people, &configs, &view0, run_id)?,
    };
    let train_s = t_train.elapsed().as_secs_f64();
    let person = people.as_ref().map(|p| &p[0]);
    let camera = person
        .map(|p| p.camera)
        .unwrap_or_else(|| crate::model::Camera::for_image(width, height));
    let acquisitions = Arc::new(MemAcquisitions::default());

    // Reference update, patch-warp and sink over the same person.
    let ref_config = reference_config(ref_stage);
    let ref_model = stage_model(&ref_stage.name, &ref_stage.params, &mut models)?;
    let ru_tracker = match person {
        Some(person) => Some(
            Person {
                model: ref_model.clone(),
                ..person.clone()
            }
            .tracker(
                ref_config.clone(),
                cca_stages
                    .iter()
                    .flatten()
                    .map(|c| c.trained().clone())
                    .collect(),
            )
            .map_err(|e| PipelineError::Stage {
                stage: ref_stage.name.clone(),
                source: e.into(),
            })?,
        ),
        None => None,
    };
    let sink_stage = &graph.stages[sink_i];
    let out = PathBuf::from(str_param(&sink_stage.params, "out").unwrap_or_default());
    // The rows of `facetrack track`, byte for byte: vertices projected again in f64.
    let sink_ctx = crate::pipeline::stage::StageContext::of(graph, sink_stage, run_id, 0, false);
    let sink = crate::pipeline::stage::params_of(sink_stage)
        .and_then(|p| <SinkStage as crate::pipeline::stage::Stage>::new(p, &sink_ctx))
        .map_err(stage_err(&sink_stage.name))?
        .with_projector(ru_tracker.clone(), acquisitions.clone(), ref_model.clone())
        .with_subscriber(opts.final_subscriber.clone());
    let mut sink = Some(sink);
    let ru_opts = SessionOptions {
        reacquire,
        // As `facetrack track`: an init file's or a trained model's shape was given.
        given_start_shape: cca[0].1.gives_shape(loads),
        ..SessionOptions::default()
    };
    let ru = match crate::pipeline::landmarks::correction_of(graph, &ref_stage.name)
        .map_err(stage_err(&ref_stage.name))?
    {
        None => ReferenceUpdate::new(&ref_model, camera, ref_config, ru_opts, run_id),
        Some(c) => ReferenceUpdate::with_checks(&ref_model, camera, ref_config, ru_opts, c, run_id),
    }
    .with_acquisitions(acquisitions.clone());

    let mut bodies: Vec<Option<Body>> = (0..graph.stages.len()).map(|_| None).collect();
    let window = crate::pipeline::stages::max_in_flight(graph);
    bodies[capture_i] = Some(capture_body(capture, window));
    // Spin-then-park for the waits answered within microseconds, as between processes.
    let spin = graph.graph.waiting.spin();
    bodies[ref_i] = Some(reference_update_body(ru, frame0.clone(), ru_tracker));
    for (k, ((i, _), stage)) in cca.iter().zip(cca_stages).enumerate() {
        let fused = graph.stages[*i].kind_name().ends_with("-fused");
        let follow = Follow {
            k,
            acquisitions: acquisitions.clone(),
            model: cca_models[k].clone(),
            config: configs[k].clone(),
            run_id,
        };
        bodies[*i] = Some(cca_body(stage, fused, follow, window, spin));
    }
    // Stages of the kinds the running program registered, over the stage runtime.
    for (i, s) in graph.stages.iter().enumerate() {
        let StageSource::Kind(spec) = &s.source else {
            continue;
        };
        let sctx = crate::pipeline::stage::StageContext::of(graph, s, run_id, 0, false);
        let built = if i == sink_i {
            sink.take()
                .map(|sink| Ok(Box::new(sink) as crate::pipeline::stage::BoxedStage))
        } else {
            crate::pipeline::stage::build_registered(s, &sctx)
        };
        if let Some(built) = built {
            let built = built.map_err(stage_err(&s.name))?;
            // Frame 0 was read here, before the capture thread: hand it over first.
            let from_capture: Vec<&'static str> = spec
                .ports
                .iter()
                .filter(|p| p.direction == crate::graph::Direction::In)
                .filter(|p| {
                    graph
                        .links_to(&s.name, p.name)
                        .any(|l| l.from.stage == cap_stage.name && l.from.port == "frames")
                })
                .map(|p| p.name)
                .collect();
            bodies[i] = Some(crate::pipeline::host::thread_body(
                spec,
                built,
                Some((frame0.clone(), from_capture)),
            ));
        }
    }
    if let Some(pws) = by_kind.get("patch-warp") {
        for &i in pws {
            let s = &graph.stages[i];
            let model = stage_model(&s.name, &s.params, &mut models)?;
            let p = person.map(|p| Person {
                model: model.clone(),
                ..p.clone()
            });
            let pw = PatchWarp::new(&model, p.as_ref(), TrackerConfig::default(), run_id)
                .map_err(stage_err(&s.name))?
                .with_acquisitions(acquisitions.clone());
            bodies[i] = Some(patch_warp_body(pw, window, spin));
        }
    }

    let ports = wire(graph);

    let (mut results, track_s) = run_threads(graph, bodies, ports, opts.profile_dir.is_some())?;

    // The first real error wins over the disconnections it caused.
    if let Some(e) = results
        .iter()
        .position(|(_, r)| matches!(r, Err(e) if !matches!(e, PipelineError::Disconnected { .. })))
        .or_else(|| results.iter().position(|(_, r)| r.is_err()))
    {
        if let (_, Err(err)) = results.swap_remove(e) {
            return Err(err);
        }
    }
    let mut report = gather(
        graph,
        results,
        [capture_i, ref_i, sink_i],
        out.join("states.csv"),
        train_s,
        track_s,
    );
    report.profile.frames = report.frames_out;
    if let Some(dir) = &opts.profile_dir {
        report
            .profile
            .write(dir)
            .map_err(|e| PipelineError::Stage {
                stage: graph.file.clone(),
                source: StageError::Protocol(format!("writing the profile: {e}")),
            })?;
    }
    if report.frames_in != report.frames_out {
        return Err(PipelineError::Unaccounted {
            frames_in: report.frames_in,
            frames_out: report.frames_out,
        });
    }
    Ok(report)
}
