//! The `patch-warp` stage process: answers each CCA stage's request with its SFI warped
//! from the frame in shared memory, read in place.

use super::*;

pub(super) fn patch_warp(ctx: &Ctx<'_>, mut rec: Recorder) -> Result<Recorder, ProcessError> {
    let frames = ctx.frames("frames")?;
    let requests = ctx.subscribers::<StateMsg>("requests")?;
    // Each requester gets its patches on a service of its own (`ValidGraph::service_port`):
    // a patch reaches only the stage that asked. Stages linked to `patches` that ask for
    // none (a program watching them) get every patch on the port's own service.
    let mut answer = Vec::new();
    for (from, _) in &requests {
        let linked = ctx
            .graph
            .links_from(ctx.name(), "patches")
            .any(|l| l.to.stage == *from);
        answer.push(if linked {
            Some(ctx.answer_publisher::<PatchMsg>("patches", from)?)
        } else {
            None
        });
    }
    let every = if ctx
        .graph
        .links_from(ctx.name(), "patches")
        .any(|l| !ctx.graph.asks(ctx.name(), "patches", &l.to.stage))
    {
        Some(ctx.publisher::<PatchMsg>("patches")?)
    } else {
        None
    };
    let sfis: Vec<usize> = requests
        .iter()
        .map(|(from, _)| {
            ctx.graph
                .stage(from)
                .and_then(|s| sfi_of_kind(s.kind_name()))
                .unwrap_or(0)
        })
        .collect();
    let links: Vec<String> = requests
        .iter()
        .map(|(from, _)| ctx.link_name(from, "requests"))
        .collect();
    let w_frames = Waiter::new()?;
    let _f1 = w_frames.watch(&frames)?;
    let _f2 = w_frames.watch_shutdown(ctx.node)?;
    let _f3 = w_frames.watch_recovery(ctx.node)?;
    let w_req = Waiter::new()?;
    let mut _watches = Vec::new();
    for (_, s) in &requests {
        _watches.push(w_req.watch(s)?);
    }
    _watches.push(w_req.watch_shutdown(ctx.node)?);
    _watches.push(w_req.watch_recovery(ctx.node)?);
    ctx.ready()?;

    let kept = ctx.kept_person()?;
    let Some((mut held, _)) = ctx.next(&frames, &w_frames, "frame 0")? else {
        return Ok(rec);
    };
    rec.count_received(1);
    let f0 = match kept {
        Some(p) => p,
        None => {
            // A restarted process that did not keep the person yet: frame 0 is still in
            // flight (the capture keeps it), wait for it.
            while held.seq() != 0 {
                drop(held);
                held = must(ctx.next(&frames, &w_frames, "frame 0")?, "frame 0")?.0;
                rec.count_received(1);
            }
            ctx.person(&held)?
        }
    };
    let mut pw = PatchWarp::new(
        &f0.model,
        f0.person.as_ref(),
        TrackerConfig::default(),
        ctx.run.0,
    )?;
    if let Some(a) = ctx.acquisitions() {
        pw = pw.with_acquisitions(a);
    }
    let mut out = PatchMsg::zeroed();
    let mut stale = 0u64;
    'serve: loop {
        let t_wait = monotonic_ns();
        let mut any = false;
        for (i, (_, sub)) in requests.iter().enumerate() {
            while let Some(req) = sub.receive()? {
                any = true;
                let start = monotonic_ns();
                rec.count_received(1);
                let sent = req.lineage[LINEAGE_REQUEST];
                if sent > 0 {
                    rec.record_hop(&links[i], start.saturating_sub(sent));
                }
                if req.seq < held.seq() {
                    // A request sent again after a restart, for a frame every stage is
                    // past: nobody waits for its answer.
                    stale += 1;
                    continue;
                }
                // Frames come in order and requests never go back in time: keep the
                // newest frame only.
                while held.seq() < req.seq {
                    drop(held);
                    let Some((f, _)) =
                        ctx.next(&frames, &w_frames, &format!("frame {}", req.seq))?
                    else {
                        break 'serve;
                    };
                    rec.count_received(1);
                    held = f;
                }
                let header = pw.warp_into(sfis[i], &req, &held, &mut out.values)?;
                out.header = header;
                for p in answer[i].iter().chain(every.iter()) {
                    p.send(*out)?;
                }
                rec.record(
                    "request",
                    req.seq,
                    start.saturating_sub(t_wait),
                    start,
                    monotonic_ns(),
                );
            }
        }
        if any {
            continue;
        }
        let pending = || {
            for (_, sub) in &requests {
                if sub.pending()? {
                    return Ok(true);
                }
            }
            Ok(false)
        };
        if spin(ctx.spin, pending)? {
            continue;
        }
        match ctx.park(&w_req)? {
            Wake::Ready(_) | Wake::Deadline => {}
            Wake::Recovery => ctx.on_recovery()?,
            Wake::Shutdown(ShutdownReason::Requested) => break,
            Wake::Shutdown(reason) => {
                return Err(ProcessError::Interrupted {
                    reason,
                    what: "a patch request".into(),
                })
            }
        }
    }
    if stale > 0 {
        println!(
            "dropped {stale} request(s) for frames already closed (sent again after a restart)"
        );
    }
    Ok(rec)
}
