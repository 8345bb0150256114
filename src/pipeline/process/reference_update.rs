//! The `reference-update` stage process: closes each frame as the library does, sends the
//! reference updates, the final state and the next seed, keeps its checkpoint, and
//! exchanges the landmark checks with a `landmarks` stage.

use super::*;

pub(super) fn reference_update(ctx: &Ctx<'_>, mut rec: Recorder) -> Result<Recorder, ProcessError> {
    let frames = ctx.frames("frames")?;
    let (states, state_link) = ctx.linked::<StateMsg>("state")?;
    let keep = ctx.keep_finals();
    let seeds = ctx.publisher_keeping::<StateMsg>("state", 1)?;
    let finals = ctx.publisher_keeping::<FinalStateMsg>("final", keep)?;
    let refs =
        ctx.publisher_keeping::<RefUpdateMsg>("reference", crate::pipeline::messages::N_SFI)?;
    // The drift correction, its checks made by a `landmarks` stage.
    let correction = crate::pipeline::landmarks::correction_of(ctx.graph, ctx.name())?;
    let checks = match &correction {
        Some(_) => Some(
            ctx.publisher_keeping::<crate::pipeline::messages::CheckMsg>(
                "checks",
                crate::pipeline::host::CHECKS_KEPT,
            )?,
        ),
        None => None,
    };
    let observations =
        ctx.subscriber::<crate::pipeline::messages::ObservationMsg>("observations")?;
    let w_obs = Waiter::new()?;
    let _o1 = observations.as_ref().map(|o| w_obs.watch(o)).transpose()?;
    let _o2 = w_obs.watch_shutdown(ctx.node)?;
    let _o3 = w_obs.watch_recovery(ctx.node)?;
    // The end of the stream (the capture's frame count), for the final states a report
    // lag holds back (the graph's validator requires the link then).
    let end_in = ctx.subscriber::<EndMsg>("end")?;
    let w_frames = Waiter::new()?;
    let _f1 = w_frames.watch(&frames)?;
    let _f2 = w_frames.watch_shutdown(ctx.node)?;
    let _f3 = w_frames.watch_recovery(ctx.node)?;
    let _f4 = end_in.as_ref().map(|e| w_frames.watch(e)).transpose()?;
    let w_state = Waiter::new()?;
    let _s1 = w_state.watch(&states)?;
    let _s2 = w_state.watch_shutdown(ctx.node)?;
    let _s3 = w_state.watch_recovery(ctx.node)?;
    // The state, or the next frame if it comes first ([`StateOrFrame`]).
    let w_either = Waiter::new()?;
    let _e1 = w_either.watch(&states)?;
    let _e2 = w_either.watch(&frames)?;
    let _e3 = w_either.watch_shutdown(ctx.node)?;
    let _e4 = w_either.watch_recovery(ctx.node)?;
    ctx.ready()?;

    let config = ctx.config();
    let ckpt_path = ctx
        .run_dir
        .as_ref()
        .filter(|_| ctx.restartable())
        .map(|d| recovery::checkpoint_path(d, ctx.name()));
    let kept = match (&ckpt_path, ctx.restart > 0) {
        (Some(path), true) => match (Checkpoint::read(path)?, ctx.kept_person()?) {
            (Some((_, bytes)), Some(f0)) => {
                Some((recovery::ReferenceCheckpoint::decode(&bytes, path)?, f0))
            }
            _ => None,
        },
        _ => None,
    };
    let acquisitions = ctx.acquisitions();
    let opts = SessionOptions {
        reacquire: reacquire_param(ctx.stage),
        // As `facetrack track`: an init file's or a trained model's shape was given.
        given_start_shape: ctx.graph_init()?.gives_shape(ctx.trained_file().is_some()),
        ..SessionOptions::default()
    };
    let new_ru = |f0: &Frame0Person| {
        let mut ru = match &correction {
            None => ReferenceUpdate::new(
                &f0.model,
                f0.camera(),
                config.clone(),
                opts.clone(),
                ctx.run.0,
            ),
            Some(c) => ReferenceUpdate::with_checks(
                &f0.model,
                f0.camera(),
                config.clone(),
                opts.clone(),
                c.clone(),
                ctx.run.0,
            ),
        };
        if let Some(a) = &acquisitions {
            ru = ru.with_acquisitions(a.clone());
        }
        ru
    };
    // Opened once the frame size is known: room for the references, `keep` finals and
    // the cut detector's frame.
    let open_ckpt = |f0: &Frame0Person| -> Result<Option<Checkpoint>, ProcessError> {
        ckpt_path
            .as_deref()
            .map(|path| {
                let lens = ReferenceUpdate::reference_lens(&f0.model, &config)?;
                let thumb =
                    crate::track::health::CutDetector::new(SessionOptions::default().health.cut)
                        .thumb_len(f0.width, f0.height);
                let checks = correction
                    .as_ref()
                    .map(|c| recovery::ReferenceCheckpoint::checks_in_flight(c.delay));
                Ok(Checkpoint::create(
                    path,
                    recovery::ReferenceCheckpoint::max_len(
                        &lens,
                        (
                            keep,
                            correction.as_ref().map_or(0, |c| c.report_lag as usize),
                        ),
                        thumb,
                        checks,
                    ),
                )?)
            })
            .transpose()
    };
    let mut ckpt: Option<Checkpoint>;
    let mut recent: VecDeque<FinalStateMsg> = VecDeque::with_capacity(keep + 1);
    let mut msg = RefUpdateMsg::zeroed();
    let send_refs = |refs_out: &[crate::pipeline::stages::RefUpdate],
                     msg: &mut RefUpdateMsg|
     -> Result<(), ProcessError> {
        for r in refs_out {
            msg.header = r.header;
            let n = r.data.len().min(msg.values.len());
            msg.values[..n].copy_from_slice(&r.data[..n]);
            refs.send(*msg)?;
        }
        Ok(())
    };
    let mut events = 0;
    let mut ru = match kept {
        Some((c, f0)) => {
            let mut ru = new_ru(&f0);
            // The tracker it followed: the initialisation's (the checkpoint's references
            // replace the frame-0 ones) or the one of the checkpoint's epoch.
            let tracker = match (c.session.tracking, c.session.epoch, &f0.person) {
                (false, _, _) => None,
                (true, 0, Some(person)) => {
                    let sfis = c
                        .references
                        .iter()
                        .enumerate()
                        .map(|(k, r)| {
                            Tracker::reference_sfi_from(&person.model, &config, k, r.clone())
                        })
                        .collect::<Result<Vec<_>, _>>()
                        .map_err(StageError::from)?;
                    Some(
                        person
                            .tracker(config.clone(), sfis)
                            .map_err(StageError::from)?,
                    )
                }
                (true, epoch, _) => {
                    let a = acquisitions.as_deref().ok_or_else(|| {
                        StageError::Protocol("no run folder to take the tracker from".into())
                    })?;
                    Some(a.fetch(&f0.model, epoch)?)
                }
            };
            ru.rejoin(&c, tracker)?;
            println!("rejoining after frame {} (checkpoint)", c.seq);
            ckpt = open_ckpt(&f0)?;
            // What the earlier process sent last may have died with it: send it again.
            if c.seq > 0 && c.session.tracking {
                let t = ru.session().tracker().expect("tracking");
                let again: Vec<_> = t
                    .sfis()
                    .iter()
                    .enumerate()
                    .map(|(k, sfi)| crate::pipeline::stages::RefUpdate {
                        header: crate::pipeline::messages::RefUpdateHeader {
                            run_id: ctx.run.0,
                            seq: c.seq,
                            sfi: k as u32,
                            len: sfi.x_ref.len() as u32,
                            alpha: config.alpha as f32,
                            _pad: 0,
                        },
                        data: sfi.x_ref.as_slice().into(),
                    })
                    .collect();
                send_refs(&again, &mut msg)?;
            }
            for f in &c.finals {
                finals.send(*f)?;
                recent.push_back(*f);
            }
            events = ru.session().events().len();
            ru
        }
        None => {
            let Some(frame0) = ctx.frame0(&frames, &w_frames, &mut rec)? else {
                return Ok(rec);
            };
            let f0 = ctx.person(&frame0)?;
            let view0 = frame0.checked_view().map_err(StageError::from)?;
            // The frame-0 references: those of the trained-model file the CCA stages
            // load, or computed from frame 0 as their training does.
            let tracker = match &f0.person {
                None => None,
                Some(person) => {
                    let sfis = match ctx.trained_file() {
                        Some(path) => crate::track::store::load(&person.model, &path)
                            .map_err(StageError::from)?
                            .sfis()
                            .to_vec(),
                        None => (0..config.sfis.len())
                            .map(|k| {
                                Tracker::reference_sfi(
                                    &person.model,
                                    &view0,
                                    &person.b0(),
                                    &person.init.shape_units,
                                    person.camera,
                                    config.clone(),
                                    k,
                                )
                            })
                            .collect::<Result<Vec<_>, _>>()
                            .map_err(StageError::from)?,
                    };
                    Some(
                        person
                            .tracker(config.clone(), sfis)
                            .map_err(StageError::from)?,
                    )
                }
            };
            let mut ru = new_ru(&f0);
            let out = ru.start(&frame0, tracker)?;
            events = log_events(&ru, events, &mut rec);
            for f in &out.finals {
                health(&mut rec, f);
            }
            ckpt = open_ckpt(&f0)?;
            keep_sending(&out.finals, &ru, ckpt.as_mut(), &mut recent, keep)?;
            send_refs(&out.references, &mut msg)?;
            for f in &out.finals {
                finals.send(*f)?;
            }
            ru
        }
    };
    // The next frame, taken while the chain tracked the one before, with its shot-cut
    // signature.
    let mut ahead: Option<(super::super::ipc::Frame, crate::track::health::CutSignature)> = None;
    // The number of frames of the stream, once the capture said it ended.
    let mut end: Option<u64> = None;
    let next_in = FrameOrEnd {
        frames: &frames,
        end: end_in.as_ref(),
    };
    loop {
        let (frame, wait_ns, cut) = match ahead.take() {
            Some((f, sig)) => (f, 0, Some(sig)),
            None => {
                let Some((got, wait_ns)) = ctx.next(&next_in, &w_frames, "the next frame")? else {
                    break;
                };
                rec.count_received(1);
                match got {
                    Next::Frame(frame) => (frame, wait_ns, None),
                    Next::End(m) => {
                        m.validate(ctx.run.0).map_err(StageError::from)?;
                        end = Some(m.frames);
                        if ru.last_seq() + 1 >= m.frames {
                            send_held(
                                &mut ru,
                                &mut rec,
                                ckpt.as_mut(),
                                &mut recent,
                                keep,
                                &finals,
                            )?;
                        }
                        continue;
                    }
                }
            }
        };
        if frame.seq() <= ru.last_seq() {
            // Sent again after a restart: closed already.
            continue;
        }
        let step_start = monotonic_ns();
        let (out, start, wait_ns) = match ru.on_frame_prepared(&frame, cut)? {
            FrameStep::Seed(seed) => {
                seeds.send(seed)?;
                let what = format!("the state of frame {}", frame.seq());
                let mut state_wait_ns = 0;
                let state = loop {
                    // While the chain tracks this frame, the next one (with two frames in
                    // flight it comes meanwhile) is taken and summarised for the shot-cut
                    // test, off the critical path; then only the state is waited for.
                    let (got, w) = if ahead.is_none() {
                        let either = StateOrFrame {
                            states: &states,
                            frames: &frames,
                        };
                        must(ctx.next(&either, &w_either, &what)?, "a state")?
                    } else {
                        let (s, w) = must(ctx.next(&states, &w_state, &what)?, "a state")?;
                        (Arrival::State(s), w)
                    };
                    rec.count_received(1);
                    state_wait_ns += w;
                    match got {
                        // A state of an earlier frame, sent again after a restart.
                        Arrival::State(s) if s.seq >= frame.seq() => break s,
                        Arrival::State(_) => {}
                        // One sent again after a restart is dropped, as above.
                        Arrival::Frame(next) if next.seq() > frame.seq() => {
                            let sig = ru.cut_signature(&next)?;
                            ahead = Some((next, sig));
                        }
                        Arrival::Frame(_) => {}
                    }
                };
                // The landmark checks' answers that came (taken at once: the queue stays
                // short whatever the delay), then those whose correction applies to the
                // next frame, waited for.
                if let Some(obs) = &observations {
                    while let Some(m) = obs.receive()? {
                        rec.count_received(1);
                        ru.on_observation(&m)?;
                    }
                }
                let mut check_wait_ns = 0;
                while let (Some(n), Some(obs)) = (ru.due_check(frame.seq()), &observations) {
                    let (m, w) = must(
                        ctx.next(obs, &w_obs, &format!("the landmark check of frame {n}"))?,
                        "a landmark check",
                    )?;
                    rec.count_received(1);
                    check_wait_ns += w;
                    ru.on_observation(&m)?;
                }
                // Service time: closing the frame (the CCA stages' work before is waited
                // for).
                let start = monotonic_ns();
                if let Some(h) = hop_ns(&state.lineage) {
                    rec.record_hop(&state_link, h);
                }
                (
                    ru.on_state(state, &frame)?,
                    start,
                    wait_ns + state_wait_ns + check_wait_ns,
                )
            }
            // No face followed: the frame was searched here.
            FrameStep::Closed(out) => (out, step_start, wait_ns),
        };
        events = log_events(&ru, events, &mut rec);
        for f in &out.finals {
            health(&mut rec, f);
        }
        // The check goes out before the checkpoint that says it was asked for: a process
        // killed in between leaves a successor that closes the frame again and asks again
        // (the landmarks stage drops the repeat; its answer, sent again, is taken early).
        // The other way round, a successor would wait for the answer to a check never sent.
        if let (Some(c), Some(p)) = (out.check, &checks) {
            p.send(c)?;
        }
        keep_sending(&out.finals, &ru, ckpt.as_mut(), &mut recent, keep)?;
        send_refs(&out.references, &mut msg)?;
        for f in &out.finals {
            finals.send(*f)?;
        }
        // The stream's last frame closed: the final states a report lag holds go too.
        if end.is_some_and(|n| ru.last_seq() + 1 >= n) {
            send_held(&mut ru, &mut rec, ckpt.as_mut(), &mut recent, keep, &finals)?;
        }
        rec.record("frame", frame.seq(), wait_ns, start, monotonic_ns());
    }
    Ok(rec)
}

/// Writes the checkpoint after the last frame closed, saying that `sent` are sent: the
/// last `keep` final states sent are in it, for a successor to send again. (Kept before
/// they are sent: whatever was sent, a restart can send again.)
fn keep_sending(
    sent: &[FinalStateMsg],
    ru: &ReferenceUpdate,
    ckpt: Option<&mut Checkpoint>,
    recent: &mut VecDeque<FinalStateMsg>,
    keep: usize,
) -> Result<(), ProcessError> {
    let Some(c) = ckpt else {
        return Ok(());
    };
    for f in sent {
        if recent.len() == keep {
            recent.pop_front();
        }
        recent.push_back(*f);
    }
    c.write(
        ru.last_seq(),
        &ru.checkpoint(recent.iter().copied().collect()).encode(),
    )?;
    Ok(())
}

/// At the end of the stream, once its last frame is closed: sends the final states a
/// report lag still holds (none a second time), counting the lost ones.
fn send_held(
    ru: &mut ReferenceUpdate,
    rec: &mut Recorder,
    ckpt: Option<&mut Checkpoint>,
    recent: &mut VecDeque<FinalStateMsg>,
    keep: usize,
    finals: &Publisher<FinalStateMsg>,
) -> Result<(), ProcessError> {
    let held = ru.finish();
    if held.is_empty() {
        return Ok(());
    }
    for f in &held {
        health(rec, f);
    }
    keep_sending(&held, ru, ckpt, recent, keep)?;
    for f in held {
        finals.send(f)?;
    }
    Ok(())
}

/// What came while reference-update waited for a frame's state.
enum Arrival {
    State(StateMsg),
    Frame(crate::pipeline::ipc::Frame),
}

/// What came while reference-update waited for the next frame.
enum Next {
    Frame(crate::pipeline::ipc::Frame),
    End(EndMsg),
}

/// The next frame, or the end of the stream (taken only when no frame is queued: the
/// frames before it are closed first).
struct FrameOrEnd<'a> {
    frames: &'a FrameSubscriber,
    end: Option<&'a Subscriber<EndMsg>>,
}

impl Inbound for FrameOrEnd<'_> {
    type Item = Next;
    fn take(&self) -> Result<Option<Next>, IpcError> {
        if let Some(f) = self.frames.receive()? {
            return Ok(Some(Next::Frame(f)));
        }
        match self.end {
            Some(e) => Ok(e.receive()?.map(Next::End)),
            None => Ok(None),
        }
    }
    fn pending(&self) -> Result<bool, IpcError> {
        Ok(self.frames.has_samples()?
            || match self.end {
                Some(e) => e.has_samples()?,
                None => false,
            })
    }
}

/// The state reference-update waits for, or the next frame if that comes first (the
/// state taken first when both are there). Waited on only while no frame is taken
/// ahead: a frame left queued would wake that wait again and again.
struct StateOrFrame<'a> {
    states: &'a Subscriber<StateMsg>,
    frames: &'a FrameSubscriber,
}

impl Inbound for StateOrFrame<'_> {
    type Item = Arrival;
    fn take(&self) -> Result<Option<Arrival>, IpcError> {
        if let Some(s) = self.states.receive()? {
            return Ok(Some(Arrival::State(s)));
        }
        Ok(self.frames.receive()?.map(Arrival::Frame))
    }
    fn pending(&self) -> Result<bool, IpcError> {
        Ok(self.states.has_samples()? || self.frames.has_samples()?)
    }
}

/// Prints the session's events after the first `seen` (shot cuts, losses,
/// acquisitions) and counts them as health events; returns how many there are now.
fn log_events(ru: &ReferenceUpdate, seen: usize, rec: &mut Recorder) -> usize {
    use crate::app::session::Event;
    let all = ru.session().events();
    for e in all.iter().skip(seen) {
        match e {
            Event::Cut {
                frame,
                mean_abs_diff,
                hist_distance,
            } => {
                rec.count_health("shot cut");
                println!(
                    "frame {frame}: shot cut (mean abs diff {mean_abs_diff:.1}, histogram \
                     distance {hist_distance:.2})"
                );
            }
            Event::Lost { frame, reason } => {
                rec.count_health("track lost");
                println!("frame {frame}: track lost: {reason}");
            }
            Event::Corrected {
                frame,
                checked,
                action,
                disagreement,
            } => {
                rec.count_health("landmark correction");
                println!(
                    "frame {frame}: landmark check of frame {checked}: {action} (disagreement \
                     {:.1} % of the eye distance)",
                    disagreement * 100.0
                );
            }
            Event::Acquired {
                frame,
                status,
                face,
            } => {
                if *status != "init" || face.is_some() {
                    rec.count_health("face acquired by search");
                }
                match face {
                    Some(f) => println!(
                        "frame {frame}: face found at ({:.0}, {:.0}) {:.0}x{:.0}, tracker {} \
                         trained ({status})",
                        f[0],
                        f[1],
                        f[2],
                        f[3],
                        ru.session().epoch()
                    ),
                    None => println!("frame {frame}: tracking the initialisation's face"),
                }
            }
        }
    }
    all.len()
}

/// Counts the frames closed without a face (`lost`) as a health event.
fn health(rec: &mut Recorder, f: &FinalStateMsg) {
    if f.state.status().ok() == Some(crate::io::states_csv::Status::Lost) {
        rec.count_health("frame lost");
    }
}
