//! The loops of the chain stages not yet written on the [`crate::pipeline::stage::Stage`]
//! trait, as threads of the in-process runner: capture, the CCA stages, patch-warp and
//! reference-update (the sink and the `landmarks` stage are hosted by `host.rs`).

use super::*;
use std::time::Duration;

/// With `done` linked, the capture keeps at most `window` frames ahead of the final
/// states coming back, as between processes (a decoded frame waits for room; a
/// preloaded one is taken only then); without it the bounded channels pace it.
pub(super) fn capture_body(mut cap: Capture, window: u64) -> Body {
    Box::new(move |mut ports: Ports, mut st: Stats| {
        let done = ports.input("done");
        let (mut sent, mut finished) = (1u64, 0u64);
        // Takes the next final state off `done` (they come in frame order).
        let take = |done: &Inbox, finished: &mut u64| -> Result<(), PipelineError> {
            match done.recv() {
                Some(Msg::Final(f)) if f.state.seq == *finished => {
                    *finished += 1;
                    Ok(())
                }
                Some(other) => Err(done.protocol(format!("unexpected {other:?}"))),
                None => Err(done.closed()),
            }
        };
        let preloaded = cap.is_preloaded();
        loop {
            let t = monotonic_ns();
            let mut f = if preloaded {
                None
            } else {
                cap.next_frame().map_err(stage_err(&ports.stage))?
            };
            if !preloaded && f.is_none() {
                break;
            }
            // Service time is the decode; the wait for room is not.
            let decoded = monotonic_ns();
            if let Some(d) = done.as_ref() {
                while sent - finished >= window {
                    take(d, &mut finished)?;
                }
            }
            if preloaded {
                f = cap.next_frame().map_err(stage_err(&ports.stage))?;
            }
            let Some(f) = f else {
                break;
            };
            st.record_span("frame", f.header.seq, t, decoded);
            ports.send("frames", Msg::Frame(f))?;
            sent += 1;
        }
        // Frame 0 (read by the runner for training) included.
        st.rec.set_frames(sent);
        // The end of the stream, for a stage that holds final states back (a report lag).
        ports.send(
            "end",
            Msg::End(crate::pipeline::messages::EndMsg {
                run_id: cap.run_id(),
                frames: sent,
            }),
        )?;
        // Every frame's final state comes back before the capture stops listening.
        if let Some(d) = done.as_ref() {
            while finished < sent {
                take(d, &mut finished)?;
            }
        }
        Ok(st)
    })
}

/// What a CCA stage thread needs to follow the epochs of its states: the trackers
/// reference-update publishes, and what to build its stage from.
pub(super) struct Follow {
    pub(super) k: usize,
    pub(super) acquisitions: Arc<MemAcquisitions>,
    pub(super) model: FaceModel,
    pub(super) config: TrackerConfig,
    pub(super) run_id: u64,
}

/// `stage` is `None` when frame 0 had no face: the stage comes with the first state, of
/// the first tracker reference-update trained. `spin`: how long it polls for a patch
/// after its request before it blocks (the graph's `waiting`).
pub(super) fn cca_body(
    mut stage: Option<CcaStage>,
    fused: bool,
    follow: Follow,
    window: u64,
    spin: Duration,
) -> Body {
    Box::new(move |mut ports: Ports, mut st: Stats| {
        let states = required_input(&mut ports, "state")?;
        let mut references = ports.input("reference");
        let mut frames = if fused {
            Some(required_input(&mut ports, "frames")?)
        } else {
            None
        };
        let patches = if fused {
            None
        } else {
            Some(required_input(&mut ports, "patches")?)
        };
        if let Some(f) = frames.as_mut() {
            f.keep = window as usize + 1;
        }
        let sfi = follow.k;
        while let Some(msg) = recv_keeping_frames(&states, frames.as_mut(), Duration::ZERO)? {
            let Msg::State(state) = msg else {
                return Err(states.protocol(format!("unexpected {msg:?}")));
            };
            let stage = CcaStage::follow(
                &mut stage,
                follow.k,
                &state,
                Some(follow.acquisitions.as_ref()),
                &follow.model,
                &follow.config,
                follow.run_id,
                false,
            )
            .map_err(stage_err(&ports.stage))?;
            if let Some(refs) = references.as_mut() {
                while stage.reference_needed(state.seq).is_some() {
                    match refs.recv() {
                        // Updates of the tracker before a re-acquisition are skipped.
                        Some(Msg::Ref(r)) if stage.has_reference(r.header.seq) => {}
                        Some(Msg::Ref(r)) => {
                            stage.on_reference(&r).map_err(stage_err(&ports.stage))?
                        }
                        Some(other) => return Err(refs.protocol(format!("unexpected {other:?}"))),
                        None => return Err(refs.closed()),
                    }
                }
            } else {
                // Without a reference link the trained reference is kept.
                while let Some(seq) = stage.reference_needed(state.seq) {
                    stage
                        .on_reference(&RefUpdate {
                            header: crate::pipeline::messages::RefUpdateHeader {
                                run_id: state.run_id,
                                seq,
                                sfi: sfi as u32,
                                len: 0,
                                alpha: 1.0,
                                _pad: 0,
                            },
                            data: Vec::new().into(),
                        })
                        .map_err(stage_err(&ports.stage))?;
                }
            }
            let out = if let Some(frames) = frames.as_mut() {
                let frame = frames.frame(state.seq)?.ok_or_else(|| frames.closed())?;
                let t = monotonic_ns();
                let out = stage
                    .on_state_fused(state, &frame)
                    .map_err(stage_err(&ports.stage))?;
                ports.send("state", Msg::State(out))?;
                st.record("state", out.seq, t);
                continue;
            } else {
                let t = monotonic_ns();
                let patches = patches.as_ref().ok_or_else(|| PipelineError::Unsupported {
                    stage: ports.stage.clone(),
                    reason: "no patches input".into(),
                })?;
                let ports_ref = &ports;
                let out = stage.on_state_with(state, |req| {
                    ports_ref
                        .send("requests", Msg::Request { sfi, state: req })
                        .map_err(|e| StageError::Protocol(e.to_string()))?;
                    match patches.recv_soon(spin) {
                        Some(Msg::Patch(p)) => Ok(p),
                        Some(other) => Err(StageError::Protocol(format!(
                            "`patches`: unexpected {other:?}"
                        ))),
                        None => Err(StageError::Protocol(
                            "`patches` closed while a patch was expected".into(),
                        )),
                    }
                });
                (out.map_err(stage_err(&ports.stage))?, t)
            };
            ports.send("state", Msg::State(out.0))?;
            st.record("state", out.0.seq, out.1);
        }
        Ok(st)
    })
}

/// `spin`: how long it polls for the next request before it blocks (the graph's
/// `waiting`).
pub(super) fn patch_warp_body(mut pw: PatchWarp, window: u64, spin: Duration) -> Body {
    Box::new(move |mut ports: Ports, mut st: Stats| {
        let requests = required_input(&mut ports, "requests")?;
        let mut frames = required_input(&mut ports, "frames")?;
        frames.keep = window as usize + 1;
        while let Some(msg) = recv_keeping_frames(&requests, Some(&mut frames), spin)? {
            let Msg::Request { sfi, state } = msg else {
                return Err(requests.protocol(format!("unexpected {msg:?}")));
            };
            let frame = frames.frame(state.seq)?.ok_or_else(|| frames.closed())?;
            let t = monotonic_ns();
            let p = pw
                .on_request(sfi, &state, &frame)
                .map_err(stage_err(&ports.stage))?;
            ports.send("patches", Msg::Patch(p))?;
            st.record("request", state.seq, t);
        }
        Ok(st)
    })
}

/// `tracker0`: the initialisation's tracker (with the frame-0 references), `None` when
/// frame 0 had no face.
pub(super) fn reference_update_body(
    mut ru: ReferenceUpdate,
    frame0: FrameRef,
    tracker0: Option<crate::track::Tracker>,
) -> Body {
    Box::new(move |mut ports: Ports, mut st: Stats| {
        let states = required_input(&mut ports, "state")?;
        let mut frames = required_input(&mut ports, "frames")?;
        let observations = ports.input("observations");
        let end = ports.input("end");
        let run_id = frame0.header.run_id;
        // The stream's frame count, once the capture said it ended.
        let mut frames_in_stream: Option<u64> = None;
        // The next frame to close; `None` at the end of the stream (every frame of it
        // closed: the held final states then go) or of the frames.
        let next_frame = |frames: &mut Inbox,
                          n: &mut Option<u64>,
                          closed: u64|
         -> Result<Option<FrameRef>, PipelineError> {
            loop {
                if n.is_some_and(|n| closed + 1 >= n) {
                    return Ok(None);
                }
                let Some(e) = end.as_ref().filter(|_| n.is_none()) else {
                    return frames.next_frame();
                };
                match recv_or_frame(e, frames)? {
                    Came::Frame(f) => return Ok(Some(f)),
                    Came::Primary(Some(Msg::End(m))) => {
                        m.validate(run_id)
                            .map_err(|err| e.protocol(err.to_string()))?;
                        *n = Some(m.frames);
                    }
                    Came::Primary(Some(other)) => {
                        return Err(e.protocol(format!("unexpected {other:?}")))
                    }
                    Came::Primary(None) => return frames.next_frame(),
                }
            }
        };
        let send_finals = |finals: Vec<crate::pipeline::messages::FinalStateMsg>,
                           st: &mut Stats,
                           ports: &Ports|
         -> Result<(), PipelineError> {
            for f in finals {
                if f.state.lineage[LINEAGE_CAPTURE] > 0 {
                    st.latencies.push(
                        f.state.lineage[LINEAGE_FINAL]
                            .saturating_sub(f.state.lineage[LINEAGE_CAPTURE]),
                    );
                }
                if f.state.status
                    == crate::pipeline::messages::status_code(crate::io::states_csv::Status::Lost)
                {
                    st.lost += 1;
                }
                ports.send("final", Msg::Final(Box::new(f)))?;
            }
            Ok(())
        };
        let close = |out: crate::pipeline::stages::FrameOutputs,
                     st: &mut Stats,
                     ports: &Ports|
         -> Result<(), PipelineError> {
            if let Some(c) = out.check {
                ports.send("checks", Msg::Check(c))?;
            }
            for r in out.references {
                ports.send("reference", Msg::Ref(r))?;
            }
            send_finals(out.finals, st, ports)
        };
        let out = ru
            .start(&frame0, tracker0)
            .map_err(stage_err(&ports.stage))?;
        close(out, &mut st, &ports)?;
        // The frame to close next, and its shot-cut signature when it was computed ahead.
        let mut current =
            next_frame(&mut frames, &mut frames_in_stream, ru.last_seq())?.map(|f| (f, None));
        while let Some((frame, cut)) = current.take() {
            let t0 = monotonic_ns();
            let step = ru
                .on_frame_prepared(&frame, cut)
                .map_err(stage_err(&ports.stage))?;
            let (out, t) = match step {
                FrameStep::Seed(seed) => {
                    ports.send("state", Msg::State(seed))?;
                    // While the chain tracks this frame, the next one (with two frames in
                    // flight it comes meanwhile) is summarised for the shot-cut test, off
                    // the critical path; then only the state is waited for.
                    let got = loop {
                        if current.is_some() {
                            break states.recv();
                        }
                        match recv_or_frame(&states, &mut frames)? {
                            Came::Primary(m) => break m,
                            Came::Frame(next) => {
                                let sig =
                                    ru.cut_signature(&next).map_err(stage_err(&ports.stage))?;
                                current = Some((next, Some(sig)));
                            }
                        }
                    };
                    let state = match got {
                        Some(Msg::State(s)) => s,
                        Some(other) => return Err(states.protocol(format!("unexpected {other:?}"))),
                        None => return Err(states.closed()),
                    };
                    // The landmark checks' answers that came, then those whose
                    // correction applies to the next frame, waited for.
                    if let Some(obs) = &observations {
                        while let Some(msg) = obs.try_recv() {
                            let Msg::Observation(m) = msg else {
                                return Err(obs.protocol(format!("unexpected {msg:?}")));
                            };
                            ru.on_observation(&m).map_err(stage_err(&ports.stage))?;
                        }
                    }
                    while let (Some(_), Some(obs)) = (ru.due_check(frame.header.seq), &observations)
                    {
                        match obs.recv() {
                            Some(Msg::Observation(m)) => {
                                ru.on_observation(&m).map_err(stage_err(&ports.stage))?
                            }
                            Some(other) => {
                                return Err(obs.protocol(format!("unexpected {other:?}")))
                            }
                            None => return Err(obs.closed()),
                        }
                    }
                    let t = monotonic_ns();
                    let out = ru
                        .on_state(state, &frame)
                        .map_err(stage_err(&ports.stage))?;
                    (out, t)
                }
                // A frame without a face: searched (and maybe acquired) here.
                FrameStep::Closed(out) => (out, t0),
            };
            close(out, &mut st, &ports)?;
            st.record("frame", frame.header.seq, t);
            if current.is_none() {
                current = next_frame(&mut frames, &mut frames_in_stream, ru.last_seq())?
                    .map(|f| (f, None));
            }
        }
        // The end of the stream: the final states a report lag still holds.
        send_finals(ru.finish(), &mut st, &ports)?;
        Ok(st)
    })
}
