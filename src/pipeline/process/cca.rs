//! The CCA stage processes (`pose-cca`, `upper-face-cca`, `mouth-cca` and their `-fused`
//! kinds): each trains (or loads) its SFI on frame 0, then refines every state it is
//! given, asking patch-warp for its patches or warping the frame itself.

use super::*;

/// The frame service an unfused CCA stage trains from: the one feeding the patch-warp
/// its requests go to.
fn training_frames(ctx: &Ctx<'_>) -> Result<FrameSubscriber, ProcessError> {
    for l in ctx.graph.links_from(ctx.name(), "requests") {
        if let Some(f) = ctx.graph.links_to(&l.to.stage, "frames").next() {
            return ctx.frame_subscriber_of(&f.from.stage, &f.from.port);
        }
    }
    Err(StageError::Protocol(
        "cannot find frame 0 to train on: link `requests` to a patch-warp stage whose `frames` is linked"
            .into(),
    )
    .into())
}

pub(super) fn cca(ctx: &Ctx<'_>, mut rec: Recorder, fused: bool) -> Result<Recorder, ProcessError> {
    let k = sfi_of_kind(ctx.stage.kind_name()).unwrap_or(0);
    let (states, state_link) = ctx.linked::<StateMsg>("state")?;
    let references = ctx.subscriber::<RefUpdateMsg>("reference")?;
    let frames = if fused {
        Some(ctx.frames("frames")?)
    } else {
        None
    };
    // A restarted stage that kept its training (or that frame 0 had no face) needs no
    // frame 0.
    let trained_file = ctx
        .run_dir
        .as_ref()
        .map(|d| recovery::trained_path(d, ctx.name()));
    let kept = match (&trained_file, ctx.kept_person()?) {
        (Some(path), Some(f0)) if path.is_file() || f0.person.is_none() => Some((path.clone(), f0)),
        _ => None,
    };
    let training = if fused || kept.is_some() {
        None
    } else {
        Some(training_frames(ctx)?)
    };
    let patches = if fused {
        None
    } else {
        Some(ctx.linked::<PatchMsg>("patches")?.0)
    };
    let out = ctx.publisher_keeping::<StateMsg>("state", 1)?;
    let requests = if fused {
        None
    } else {
        Some(ctx.publisher_keeping::<StateMsg>("requests", 1)?)
    };
    let w_state = Waiter::new()?;
    let _s1 = w_state.watch(&states)?;
    let _s2 = w_state.watch_shutdown(ctx.node)?;
    let _s3 = w_state.watch_recovery(ctx.node)?;
    let w_ref = Waiter::new()?;
    let _r1 = references.as_ref().map(|r| w_ref.watch(r)).transpose()?;
    let _r2 = w_ref.watch_shutdown(ctx.node)?;
    let _r3 = w_ref.watch_recovery(ctx.node)?;
    let w_frames = Waiter::new()?;
    let _f1 = frames.as_ref().map(|f| w_frames.watch(f)).transpose()?;
    let _f2 = w_frames.watch_shutdown(ctx.node)?;
    let _f3 = w_frames.watch_recovery(ctx.node)?;
    let w_train = Waiter::new()?;
    let t1 = training.as_ref().map(|f| w_train.watch(f)).transpose()?;
    let t2 = w_train.watch_shutdown(ctx.node)?;
    let t3 = w_train.watch_recovery(ctx.node)?;
    let w_patch = Waiter::new()?;
    let _p1 = patches.as_ref().map(|p| w_patch.watch(p)).transpose()?;
    let _p2 = w_patch.watch_shutdown(ctx.node)?;
    let _p3 = w_patch.watch_recovery(ctx.node)?;
    ctx.ready()?;

    let mut held = None;
    let config = ctx.config();
    let acquisitions = ctx.acquisitions();
    let (mut stage, model) = match kept {
        Some((path, f0)) => match &f0.person {
            Some(person) => {
                println!("rejoining with the SFI trained by the earlier process");
                let s = CcaStage::rejoin(k, person, config.clone(), &path, ctx.run.0)?;
                (Some(s), f0.model)
            }
            None => {
                println!("rejoining: frame 0 had no face, the tracker comes with the states");
                (None, f0.model)
            }
        },
        None => {
            // Frame 0 (a restarted process waits for it: the capture keeps it in flight
            // until frame 1 is finished).
            let input = match (&frames, &training) {
                (Some(f), _) => Some((f, &w_frames)),
                (None, Some(t)) => Some((t, &w_train)),
                (None, None) => None,
            };
            let Some((input, waiter)) = input else {
                return Ok(rec);
            };
            let Some(frame0) = ctx.frame0(input, waiter, &mut rec)? else {
                return Ok(rec);
            };
            let f0 = ctx.person(&frame0)?;
            let stage = match &f0.person {
                Some(person) => {
                    let view0 = frame0.checked_view().map_err(StageError::from)?;
                    let mut stage = match str_of(&ctx.stage.params, "trained") {
                        Some(path) => {
                            CcaStage::load(k, person, config.clone(), Path::new(path), ctx.run.0)?
                        }
                        None => CcaStage::train(k, person, &view0, config.clone(), ctx.run.0)?,
                    };
                    if let Some(path) = trained_file.as_ref().filter(|_| ctx.restartable()) {
                        stage.save(path)?;
                    }
                    if ctx.restart > 0 {
                        stage.set_rejoining();
                    }
                    Some(stage)
                }
                None => None,
            };
            // An unfused stage needed frame 0 only: stop reading frames.
            if fused {
                held = Some(frame0);
            }
            (stage, f0.model)
        }
    };
    drop((t1, t2, t3));
    drop(training);
    while let Some((state, wait_ns)) = ctx.next(&states, &w_state, "a state")? {
        rec.count_received(1);
        // A state sent again after a restart, already handled.
        if stage.as_ref().is_some_and(|s| s.is_stale(state.seq)) {
            continue;
        }
        // The state's tracker: a face reference-update found again, or the first face.
        let was = stage.as_ref().map(CcaStage::epoch);
        let stage = CcaStage::follow(
            &mut stage,
            k,
            &state,
            acquisitions.as_deref(),
            &model,
            &config,
            ctx.run.0,
            ctx.restart > 0,
        )?;
        if was != Some(state.epoch) {
            println!(
                "frame {}: tracking with tracker {} (trained by reference-update on frame {})",
                state.seq,
                state.epoch,
                state.seq.saturating_sub(1)
            );
        }
        if let Some(h) = hop_ns(&state.lineage) {
            rec.record_hop(&state_link, h);
        }
        while let Some(seq) = stage.reference_needed(state.seq) {
            match &references {
                Some(r) => {
                    let (m, _) = must(
                        ctx.next(r, &w_ref, &format!("the reference update of frame {seq}"))?,
                        "a reference update",
                    )?;
                    rec.count_received(1);
                    // Every CCA stage sees every SFI's update: apply only its own, once.
                    if m.header.sfi as usize == k && !stage.has_reference(m.header.seq) {
                        stage
                            .on_reference_parts(&m.header, m.values().map_err(StageError::from)?)?;
                    }
                }
                None => {
                    // Without a reference link the frame-0 reference is kept.
                    let header = crate::pipeline::messages::RefUpdateHeader {
                        run_id: state.run_id,
                        seq,
                        sfi: k as u32,
                        len: 0,
                        alpha: 1.0,
                        _pad: 0,
                    };
                    stage.on_reference_parts(&header, &[])?;
                }
            }
        }
        // A rejoining stage may learn only now that the frame is closed.
        if stage.is_stale(state.seq) {
            continue;
        }
        let start = monotonic_ns();
        let result = if let Some(frames) = &frames {
            while held.as_ref().is_none_or(|f| f.seq() < state.seq) {
                // Return the old sample before taking the next.
                drop(held.take());
                let (f, _) = must(
                    ctx.next(frames, &w_frames, &format!("frame {}", state.seq))?,
                    "a frame",
                )?;
                rec.count_received(1);
                held = Some(f);
            }
            let frame = held.as_ref().ok_or_else(|| {
                StageError::Protocol(format!("frame {} did not arrive", state.seq))
            })?;
            stage.on_state_fused(state, frame)?
        } else {
            let (patches, requests) = match (&patches, &requests) {
                (Some(p), Some(r)) => (p, r),
                _ => unreachable!("unfused stages have both ports"),
            };
            let rec_ref = &mut rec;
            stage.on_state_with(state, |mut req| {
                req.lineage[LINEAGE_REQUEST] = monotonic_ns();
                let (seq, iter) = (req.seq, req.stage_iter);
                requests
                    .send(req)
                    .map_err(|e| StageError::Protocol(e.to_string()))?;
                loop {
                    let got = ctx
                        .next_soon(patches, &w_patch, "a patch")
                        .map_err(|e| StageError::Protocol(e.to_string()))?;
                    let (p, _) = got.ok_or_else(|| {
                        StageError::Protocol("the run ended while a patch was expected".into())
                    })?;
                    rec_ref.count_received(1);
                    // Patches come on this stage's own service (`ValidGraph::service_port`):
                    // skip answers to requests sent again after a restart (and, should a
                    // graph share one requester's service, other SFIs').
                    if p.header.sfi as usize == k
                        && p.header.seq == seq
                        && p.header.stage_iter == iter
                    {
                        return Ok(Box::new(p));
                    }
                }
            })?
        };
        if state.b.iter().all(|v| v.is_finite()) && !result.b.iter().all(|v| v.is_finite()) {
            // This stage's correction broke the state: the frame will be lost.
            if rec.count_health("non-finite state") == 1 {
                eprintln!(
                    "warning: frame {}: this stage's correction is not finite; reference-update \
                     marks the frame lost and the next one starts from the last good state",
                    state.seq
                );
            }
        }
        out.send(result)?;
        rec.record("state", state.seq, wait_ns, start, monotonic_ns());
    }
    Ok(rec)
}
