//! The `capture` stage process: decodes the input and writes each frame once into a loaned
//! iceoryx2 sample, keeping at most `max_in_flight` frames ahead of the final states
//! coming back on `done`; after the last frame it sends the frame count on `end`.

use super::*;

/// The wire description of a decoded frame.
fn meta_of(frame: &crate::pipeline::stages::FrameRef) -> Result<FrameMeta, ProcessError> {
    let f = &frame.frame;
    let format = WirePixelFormat::from_code(format_code(f.format))
        .ok_or_else(|| StageError::Protocol(format!("unsupported pixel format {:?}", f.format)))?;
    Ok(FrameMeta {
        t_capture_ns: frame.header.t_capture_ns,
        width: f.width as u32,
        height: f.height as u32,
        stride: f.stride as u32,
        format,
    })
}

/// The frames the capture sent that the run has not finished, kept to be sent again
/// when a restarted stage rejoins (it may have died holding one); frame 0 is kept until
/// frame 1 is finished, since a restarted CCA stage may need to train on it.
struct InFlight {
    publisher: Rc<crate::pipeline::ipc::FramePublisher>,
    frames: RefCell<VecDeque<crate::pipeline::stages::FrameRef>>,
}

impl InFlight {
    fn push(&self, f: crate::pipeline::stages::FrameRef) {
        self.frames.borrow_mut().push_back(f);
    }

    /// Frames before `finished` came back: drop them (but frame 0 while frame 1 is out).
    fn finished(&self, finished: u64) {
        self.frames
            .borrow_mut()
            .retain(|f| f.header.seq >= finished || (f.header.seq == 0 && finished < 2));
    }
}

impl Resend for InFlight {
    fn send_again(&self) -> Result<usize, IpcError> {
        self.publisher.update_connections()?;
        let next = self.publisher.next_seq();
        let frames = self.frames.borrow();
        let mut result = Ok(frames.len());
        for f in frames.iter() {
            self.publisher.set_next_seq(f.header.seq);
            let meta = match meta_of(f) {
                Ok(m) => m,
                Err(e) => {
                    result = Err(IpcError::Send {
                        service: self.publisher.service().to_string(),
                        reason: e.to_string(),
                    });
                    break;
                }
            };
            let sent = self
                .publisher
                .loan(f.frame.data.len())
                .and_then(|l| l.write_from_slice(&f.frame.data))
                .and_then(|s| s.send(meta));
            if let Err(e) = sent {
                result = Err(e);
                break;
            }
        }
        self.publisher.set_next_seq(next);
        result
    }
}

pub(super) fn capture(ctx: &Ctx<'_>, mut rec: Recorder) -> Result<Recorder, ProcessError> {
    let p = &ctx.stage.params;
    let input = PathBuf::from(str_of(p, "input").unwrap_or_default());
    let pacing = match str_of(p, "pacing") {
        Some("realtime") => Pacing::Realtime,
        _ => Pacing::AsFastAsPossible,
    };
    let max_frames = p
        .get("max_frames")
        .and_then(Value::as_int)
        .map(|m| m.max(1) as u64);
    let window = crate::pipeline::stages::max_in_flight(ctx.graph);
    let size = crate::pipeline::stages::camera_size(p);
    let mut cap = Capture::open_sized(&input, ctx.run.0, max_frames, pacing, size)?;
    // A restarted capture resumes at the first frame the sink has not written.
    let resume = if ctx.restart > 0 {
        recovery::resume_from_env()
    } else {
        0
    };
    if resume > 0 {
        let at = cap.skip(resume)?;
        println!("resuming at frame {at}");
    }
    if p.get("preload").and_then(Value::as_bool).unwrap_or(false) {
        cap.preload()?;
    }
    let cfg = service_config(ctx.graph, ctx.name(), "frames");
    let publisher = Rc::new(ctx.node.frame_publisher("frames", &cfg, 640 * 480)?);
    publisher.set_next_seq(cap.frames());
    let in_flight = Rc::new(InFlight {
        publisher: publisher.clone(),
        frames: RefCell::new(VecDeque::new()),
    });
    let keep_frames = ctx.recovering_run();
    if keep_frames {
        ctx.resend.borrow_mut().push(in_flight.clone());
    }
    let done = ctx.subscriber::<FinalStateMsg>("done")?.ok_or_else(|| {
        StageError::Protocol(
            "input `done` is not linked: between processes the capture must see the final \
             states come back to pace itself; add the link (\"sink.final\", \"capture.done\")"
                .into(),
        )
    })?;
    // The end of the stream, when a stage waits for it (a report lag): sent once, kept
    // for a restarted subscriber.
    let end = ctx
        .graph
        .links_from(ctx.name(), "end")
        .next()
        .map(|_| ctx.publisher_keeping::<EndMsg>("end", 1))
        .transpose()?;
    let waiter = Waiter::new()?;
    let _w1 = waiter.watch(&done)?;
    let _w2 = waiter.watch_shutdown(ctx.node)?;
    let _w3 = waiter.watch_recovery(ctx.node)?;
    ctx.ready()?;

    let mut sent = cap.frames(); // the next frame's number
    let mut finished = sent; // frames whose final state came back
    let mut dropped = 0u64;
    let ended = |what: &str| ProcessError::Interrupted {
        reason: ShutdownReason::Requested,
        what: what.to_string(),
    };
    let take = |m: &FinalStateMsg, finished: &mut u64, sent: u64, rec: &mut Recorder| {
        take_done(ctx, m, finished, sent, rec)?;
        in_flight.finished(*finished);
        Ok::<(), ProcessError>(())
    };
    // A decoded frame waits for room in the pipeline, so that decoding the next frame
    // overlaps the tracking of the last; a preloaded frame is taken (and stamped) only
    // once there is room.
    let preloaded = p.get("preload").and_then(Value::as_bool).unwrap_or(false);
    loop {
        // Each frame is one message for the stall check (the capture rarely waits).
        if let Some(b) = &ctx.beat {
            b.next_message()?;
        }
        let t_decode = monotonic_ns();
        let mut frame = if preloaded { None } else { cap.next_frame()? };
        if !preloaded && frame.is_none() {
            break;
        }
        let decode_ns = monotonic_ns().saturating_sub(t_decode);
        // Back-pressure: at most `window` frames in flight (realtime pacing drops instead).
        let t_wait = monotonic_ns();
        while pacing == Pacing::AsFastAsPossible && sent.saturating_sub(finished) >= window {
            let (m, _) = ctx
                .next(&done, &waiter, "a final state on `done`")?
                .ok_or_else(|| ended("a final state on `done`"))?;
            take(&m, &mut finished, sent, &mut rec)?;
        }
        while let Some(m) = done.receive()? {
            take(&m, &mut finished, sent, &mut rec)?;
        }
        let wait_ns = monotonic_ns().saturating_sub(t_wait);
        if preloaded {
            frame = cap.next_frame()?;
        }
        let Some(frame) = frame else {
            break;
        };
        if frame.header.seq < finished {
            // Finished by the process this one replaces (its copy was still in flight).
            sent = sent.max(frame.header.seq + 1);
            publisher.set_next_seq(sent);
            continue;
        }
        if sent.saturating_sub(finished) >= window {
            dropped += 1;
            continue;
        }
        let start = monotonic_ns();
        let meta = meta_of(&frame)?;
        let sample = publisher
            .loan(frame.frame.data.len())?
            .write_from_slice(&frame.frame.data)?;
        sample.send(meta)?;
        if keep_frames {
            in_flight.push(frame);
        }
        // Service time: decode + publish (the wait for room in between is not); the
        // trace slice starts at the decode.
        let publish_ns = monotonic_ns().saturating_sub(start);
        rec.record(
            "frame",
            sent,
            wait_ns,
            t_decode,
            t_decode + decode_ns + publish_ns,
        );
        sent += 1;
    }
    // The end of the input: say so, wait for every frame to come back, then end the run.
    if let Some(e) = &end {
        e.send(EndMsg {
            run_id: ctx.run.0,
            frames: sent,
        })?;
    }
    while finished < sent {
        let (m, _) = ctx
            .next(&done, &waiter, "the last final states")?
            .ok_or_else(|| ended("the last final states"))?;
        take(&m, &mut finished, sent, &mut rec)?;
    }
    if dropped > 0 {
        eprintln!(
            "warning: realtime pacing dropped {dropped} frame(s) the pipeline could not take"
        );
    }
    rec.set_frames(sent.max(finished));
    ctx.node.request_shutdown()?;
    Ok(rec)
}

/// One final state back on capture's `done`: they come in frame order; one sent again
/// after a restart (an older frame) is dropped.
fn take_done(
    ctx: &Ctx<'_>,
    msg: &FinalStateMsg,
    finished: &mut u64,
    sent: u64,
    rec: &mut Recorder,
) -> Result<(), ProcessError> {
    msg.validate(ctx.run.0).map_err(StageError::from)?;
    // No hop latency here: the capture reads `done` when it is about to decode, so the
    // age of a message says nothing about the transport.
    rec.count_received(1);
    let seq = msg.state.seq;
    if seq < *finished {
        return Ok(());
    }
    // A restarted capture may see frames its predecessor sent come back before it
    // reaches them itself.
    if seq != *finished || (seq >= sent && ctx.restart == 0) {
        return Err(StageError::Protocol(format!(
            "final state of frame {seq} came back when frame {finished} was expected \
             ({sent} frames sent)"
        ))
        .into());
    }
    *finished += 1;
    Ok(())
}
