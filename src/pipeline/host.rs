//! The two hosts of a [`Stage`](super::stage::Stage): [`serve_ipc`] runs one as its own
//! process over iceoryx2, [`thread_body`] as a thread of the in-process runner over
//! crossbeam channels. Both build the stage from the graph, deliver every input message
//! to [`DynStage::on_message`] and carry what it sends; neither knows what the stage does.

use std::collections::HashMap;
use std::rc::Rc;
use std::time::Instant;

use super::inprocess::{Body, Msg, PipelineError, Ports, Stats};
use super::ipc::{FrameSubscriber, Publisher, ShutdownReason, Subscriber, Waiter, Wake};
use super::messages::{monotonic_ns, CheckMsg, FinalStateMsg, ObservationMsg, StateMsg};
use super::process::{Ctx, ProcessError};
use super::profile::Recorder;
use super::recovery::{self, Checkpoint};
use super::stage::{
    decode_checkpoint, encode_checkpoint, BoxedStage, Emit, Inbound, Message, Outbound, Outputs,
};
use super::stages::StageError;
use crate::graph::catalogue::{Direction, KindSpec, MessageType};

/// The `Check` and `Observation` messages an output keeps for a peer's restart: the
/// services' queue (`graph::limits`).
pub(super) const CHECKS_KEPT: usize = 16;

/// The kind's spec of a validated stage of a registered kind.
fn spec_of(stage: &crate::graph::ValidStage) -> Result<&'static KindSpec, StageError> {
    match &stage.source {
        crate::graph::StageSource::Kind(k) => Ok(k),
        crate::graph::StageSource::Exec(p) => Err(StageError::Protocol(format!(
            "stage `{}` is the program {}, not a registered kind",
            stage.name,
            p.display()
        ))),
    }
}

fn unsupported(spec: &KindSpec, port: &str, dir: Direction, m: MessageType) -> StageError {
    StageError::Protocol(format!(
        "kind `{}`: {dir} `{port}` carries {m}; a hosted stage's ports carry Frame (inputs \
         only), State, FinalState, Check or Observation",
        spec.name
    ))
}

// ---------------------------------------------------------------------------------------
// Between processes
// ---------------------------------------------------------------------------------------

/// One input link of a hosted process.
enum Sub {
    Frames(FrameSubscriber),
    State(Subscriber<StateMsg>),
    Final(Subscriber<FinalStateMsg>),
    Check(Subscriber<CheckMsg>),
    Observation(Subscriber<ObservationMsg>),
}

struct Link {
    port: &'static str,
    name: String,
    /// The last frame handled from this link (what peers send again is dropped).
    last: Option<u64>,
}

/// One output of a hosted process.
enum Pub {
    State(Rc<Publisher<StateMsg>>),
    Final(Rc<Publisher<FinalStateMsg>>),
    Check(Rc<Publisher<CheckMsg>>),
    Observation(Rc<Publisher<ObservationMsg>>),
}

/// The outputs of a hosted process (the linked ones). What a message makes the stage send
/// is held until the checkpoint after it is written ([`IpcOutputs::flush`]): a process
/// killed in between has sent nothing its successor will not send again.
struct IpcOutputs {
    pubs: HashMap<&'static str, Pub>,
    held: Vec<(&'static str, Outbound)>,
}

impl Emit for IpcOutputs {
    fn emit(&mut self, port: &'static str, msg: Outbound) -> Result<(), StageError> {
        self.held.push((port, msg));
        Ok(())
    }
}

impl IpcOutputs {
    /// Sends what is held.
    fn flush(&mut self) -> Result<(), StageError> {
        for (port, msg) in self.held.drain(..) {
            let sent = match (self.pubs.get(port), msg) {
                // The spec checked the port; an unlinked output has no publisher.
                (None, _) => Ok(()),
                (Some(Pub::State(p)), Outbound::State(m)) => p.send(m),
                (Some(Pub::Final(p)), Outbound::Final(m)) => p.send(*m),
                (Some(Pub::Check(p)), Outbound::Check(m)) => p.send(m),
                (Some(Pub::Observation(p)), Outbound::Observation(m)) => p.send(m),
                (Some(_), m) => {
                    return Err(StageError::Protocol(format!(
                        "output `{port}`: a {} message on a port of another type",
                        m.message_type()
                    )))
                }
            };
            sent.map_err(|e| StageError::Protocol(format!("output `{port}`: {e}")))?;
        }
        Ok(())
    }
}

/// Runs the registered-kind stage `stage` as this process, until the run's shutdown.
pub(super) fn serve_ipc(
    ctx: &Ctx<'_>,
    mut rec: Recorder,
    mut stage: BoxedStage,
) -> Result<Recorder, ProcessError> {
    let spec = spec_of(ctx.stage)?;
    let mut links = Vec::new();
    let mut subs = Vec::new();
    for p in spec.ports.iter().filter(|p| p.direction == Direction::In) {
        for l in ctx.graph.links_to(ctx.name(), p.name) {
            let name = ctx.link_name(&l.from.stage, p.name);
            let cfg = super::process::service_config(ctx.graph, &l.from.stage, &l.from.port);
            let sub = match p.message {
                MessageType::Frame => {
                    Sub::Frames(ctx.frame_subscriber_of(&l.from.stage, &l.from.port)?)
                }
                MessageType::State => {
                    Sub::State(ctx.node.subscriber(&l.from.stage, &l.from.port, &cfg)?)
                }
                MessageType::FinalState => {
                    Sub::Final(ctx.node.subscriber(&l.from.stage, &l.from.port, &cfg)?)
                }
                MessageType::Check => {
                    Sub::Check(ctx.node.subscriber(&l.from.stage, &l.from.port, &cfg)?)
                }
                MessageType::Observation => {
                    Sub::Observation(ctx.node.subscriber(&l.from.stage, &l.from.port, &cfg)?)
                }
                m => return Err(unsupported(spec, p.name, Direction::In, m).into()),
            };
            subs.push(sub);
            links.push(Link {
                port: p.name,
                name,
                last: None,
            });
        }
    }
    let mut outs = IpcOutputs {
        pubs: HashMap::new(),
        held: Vec::new(),
    };
    let keep = ctx.keep_finals();
    for p in spec.ports.iter().filter(|p| p.direction == Direction::Out) {
        if ctx.graph.links_from(ctx.name(), p.name).next().is_none() {
            continue;
        }
        let publisher = match p.message {
            MessageType::State => Pub::State(ctx.publisher_keeping(p.name, keep)?),
            MessageType::FinalState => Pub::Final(ctx.publisher_keeping(p.name, keep)?),
            // Checks and answers can be outstanding for `delay` frames: keep a queue's worth.
            MessageType::Check => Pub::Check(ctx.publisher_keeping(p.name, CHECKS_KEPT)?),
            MessageType::Observation => {
                Pub::Observation(ctx.publisher_keeping(p.name, CHECKS_KEPT)?)
            }
            m => return Err(unsupported(spec, p.name, Direction::Out, m).into()),
        };
        outs.pubs.insert(p.name, publisher);
    }

    // A restarted process takes the last checkpoint back.
    let room = stage.snapshot_room();
    let mut ckpt = None;
    // Messages handled, over this stage's processes: the checkpoint's slot order.
    let mut written = 0u64;
    if let Some(dir) = ctx
        .run_dir
        .as_ref()
        .filter(|_| ctx.restartable() && room > 0)
    {
        let path = recovery::checkpoint_path(dir, ctx.name());
        if ctx.restart > 0 {
            if let Some((n, bytes)) = Checkpoint::read(&path)? {
                written = n;
                let (last, own) = decode_checkpoint(&bytes, links.len()).ok_or_else(|| {
                    StageError::Protocol(format!(
                        "{}: the checkpoint is of another graph; stop the run and start it again",
                        path.display()
                    ))
                })?;
                stage.restore(own)?;
                for (l, v) in links.iter_mut().zip(last) {
                    l.last = v;
                }
                println!("restored the checkpoint of the process before");
            }
        }
        ckpt = Some(Checkpoint::create(&path, 8 * (links.len() + 1) + room)?);
    }

    let w = Waiter::new()?;
    let mut watches = Vec::new();
    for sub in &subs {
        watches.push(match sub {
            Sub::Frames(s) => w.watch(s)?,
            Sub::State(s) => w.watch(s)?,
            Sub::Final(s) => w.watch(s)?,
            Sub::Check(s) => w.watch(s)?,
            Sub::Observation(s) => w.watch(s)?,
        });
    }
    let _shutdown = w.watch_shutdown(ctx.node)?;
    let _recovery = w.watch_recovery(ctx.node)?;
    ctx.ready();
    let dedupe = ctx.recovering_run();
    let mut waited = monotonic_ns();
    let mut ending = false;
    loop {
        // One message per link per round, so that no input starves another.
        let mut got = false;
        for i in 0..links.len() {
            let handled = take_one(
                ctx,
                &subs[i],
                &mut links[i],
                stage.as_mut(),
                spec,
                &mut outs,
                dedupe,
                &mut rec,
                waited,
            )?;
            if handled.is_none() {
                continue;
            }
            got = true;
            written += 1;
            waited = monotonic_ns();
            // The state after this message, for a process that takes over; then what it
            // made the stage send.
            if let Some(c) = ckpt.as_mut() {
                let last: Vec<Option<u64>> = links.iter().map(|l| l.last).collect();
                c.write(written, &encode_checkpoint(&last, &stage.snapshot()))?;
            }
            outs.flush()?;
        }
        if got {
            continue;
        }
        if ending {
            break;
        }
        match ctx.park(&w)? {
            Wake::Ready(_) | Wake::Deadline => {}
            Wake::Recovery => ctx.on_recovery()?,
            // What is queued is still handled, then the stage finishes.
            Wake::Shutdown(ShutdownReason::Requested) => ending = true,
            Wake::Shutdown(reason) => {
                return Err(ProcessError::Interrupted {
                    reason,
                    what: "the next message".into(),
                })
            }
        }
    }
    drop(watches);
    stage.finish()?;
    let frames = links
        .iter()
        .filter_map(|l| l.last)
        .max()
        .map_or(0, |s| s + 1);
    rec.set_frames(frames);
    Ok(rec)
}

/// Takes and handles one message of link `l`; `Some(seq)` when one was handled.
#[allow(clippy::too_many_arguments)]
fn take_one(
    ctx: &Ctx<'_>,
    sub: &Sub,
    l: &mut Link,
    stage: &mut dyn super::stage::DynStage,
    spec: &'static KindSpec,
    outs: &mut IpcOutputs,
    dedupe: bool,
    rec: &mut Recorder,
    waited: u64,
) -> Result<Option<u64>, ProcessError> {
    let run = ctx.run.0;
    let fresh = |last: Option<u64>, seq: u64| !(dedupe && last.is_some_and(|s| seq <= s));
    let mut deliver = |msg: Message<'_>, rec: &mut Recorder| -> Result<(), ProcessError> {
        let start = monotonic_ns();
        let mut out = Outputs::new(spec, outs);
        stage.on_message(
            Inbound {
                port: l.port,
                message: msg,
            },
            &mut out,
        )?;
        rec.record(
            l.port,
            msg.seq(),
            start.saturating_sub(waited),
            start,
            monotonic_ns(),
        );
        Ok(())
    };
    let seq = match sub {
        Sub::Frames(s) => {
            let Some(f) = s.receive()? else {
                return Ok(None);
            };
            rec.count_received(1);
            let seq = f.seq();
            if fresh(l.last, seq) {
                deliver(Message::Frame(&f), rec)?;
            }
            seq
        }
        Sub::State(s) => {
            let Some(m) = s.receive()? else {
                return Ok(None);
            };
            rec.count_received(1);
            m.validate(run).map_err(StageError::from)?;
            if let Some(h) = super::process::hop_ns(&m.lineage) {
                rec.record_hop(&l.name, h);
            }
            if fresh(l.last, m.seq) {
                deliver(Message::State(&m), rec)?;
            }
            m.seq
        }
        Sub::Final(s) => {
            let Some(m) = s.receive()? else {
                return Ok(None);
            };
            rec.count_received(1);
            m.validate(run).map_err(StageError::from)?;
            if let Some(h) = super::process::hop_ns(&m.state.lineage) {
                rec.record_hop(&l.name, h);
            }
            if fresh(l.last, m.state.seq) {
                deliver(Message::Final(&m), rec)?;
            }
            m.state.seq
        }
        Sub::Check(s) => {
            let Some(m) = s.receive()? else {
                return Ok(None);
            };
            rec.count_received(1);
            m.validate(run).map_err(StageError::from)?;
            if fresh(l.last, m.seq) {
                deliver(Message::Check(&m), rec)?;
            }
            m.seq
        }
        Sub::Observation(s) => {
            let Some(m) = s.receive()? else {
                return Ok(None);
            };
            rec.count_received(1);
            if fresh(l.last, m.seq) {
                deliver(Message::Observation(&m), rec)?;
            }
            m.seq
        }
    };
    l.last = Some(l.last.map_or(seq, |s| s.max(seq)));
    Ok(Some(seq))
}

// ---------------------------------------------------------------------------------------
// In one process
// ---------------------------------------------------------------------------------------

/// The outputs of a hosted thread.
struct ThreadOutputs<'p> {
    ports: &'p Ports,
}

impl Emit for ThreadOutputs<'_> {
    fn emit(&mut self, port: &'static str, msg: Outbound) -> Result<(), StageError> {
        let m = match msg {
            Outbound::State(s) => Msg::State(s),
            Outbound::Final(f) => Msg::Final(f),
            Outbound::Check(c) => Msg::Check(c),
            Outbound::Observation(o) => Msg::Observation(o),
        };
        // A receiving stage that has ended takes nothing (the answer of a check never
        // due, at the end of the run), as between processes.
        self.ports.send_to_live(port, m);
        Ok(())
    }
}

/// The thread of the registered-kind stage `stage` in the in-process runner: it handles
/// the messages of all its inputs as they arrive and finishes when every input ended.
///
/// `frame0`: the frame the runner read before the threads started (it trains the CCA
/// stages; the capture thread sends the frames after it), with the inputs it is handed
/// to first.
pub(super) fn thread_body(
    spec: &'static KindSpec,
    mut stage: BoxedStage,
    frame0: Option<(super::stages::FrameRef, Vec<&'static str>)>,
) -> Body {
    Box::new(move |mut ports: Ports| {
        let mut st = Stats::default();
        let stage_err = |name: &str, source| PipelineError::Stage {
            stage: name.to_string(),
            source,
        };
        if let Some((f, inputs)) = &frame0 {
            for port in inputs {
                let t = Instant::now();
                let mut emit = ThreadOutputs { ports: &ports };
                let r = stage.on_message(
                    Inbound {
                        port,
                        message: Message::Frame(f),
                    },
                    &mut Outputs::new(spec, &mut emit),
                );
                r.map_err(|e| stage_err(&ports.stage, e))?;
                st.record(t);
            }
        }
        let mut inputs: Vec<(&'static str, crossbeam_channel::Receiver<Msg>)> = Vec::new();
        for p in spec.ports.iter().filter(|p| p.direction == Direction::In) {
            if matches!(p.message, MessageType::Patch | MessageType::RefUpdate) {
                return Err(PipelineError::Stage {
                    stage: ports.stage.clone(),
                    source: unsupported(spec, p.name, Direction::In, p.message),
                });
            }
            if let Some(rx) = ports.take_receiver(p.name) {
                inputs.push((p.name, rx));
            }
        }
        while !inputs.is_empty() {
            let mut sel = crossbeam_channel::Select::new();
            for (_, rx) in &inputs {
                sel.recv(rx);
            }
            let op = sel.select();
            let i = op.index();
            let Ok(msg) = op.recv(&inputs[i].1) else {
                inputs.swap_remove(i);
                continue;
            };
            let t = Instant::now();
            let message = match &msg {
                Msg::Frame(f) => Message::Frame(f),
                Msg::State(s) => Message::State(s),
                Msg::Final(f) => Message::Final(f),
                Msg::Check(c) => Message::Check(c),
                Msg::Observation(o) => Message::Observation(o),
                other => {
                    return Err(stage_err(
                        &ports.stage,
                        StageError::Protocol(format!("`{}`: unexpected {other:?}", inputs[i].0)),
                    ))
                }
            };
            let mut emit = ThreadOutputs { ports: &ports };
            let r = {
                let mut out = Outputs::new(spec, &mut emit);
                stage.on_message(
                    Inbound {
                        port: inputs[i].0,
                        message,
                    },
                    &mut out,
                )
            };
            r.map_err(|e| stage_err(&ports.stage, e))?;
            st.record(t);
        }
        stage.finish().map_err(|e| stage_err(&ports.stage, e))?;
        Ok(st)
    })
}
