//! The two hosts of a [`Stage`](super::stage::Stage): [`serve_ipc`] runs one as its own
//! process over iceoryx2, [`thread_body`] as a thread of the in-process runner over
//! crossbeam channels. Both build the stage from the graph, deliver every input message
//! to [`DynStage::on_message`] and carry what it sends; neither knows what the stage does.

use std::collections::HashMap;
use std::rc::Rc;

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
    /// The frames handled from this link (what peers send again is dropped).
    seen: Seen,
}

/// The frame numbers handled from one link, so that a message a peer sends again after a
/// restart is dropped, and only such a one. Every frame up to `floor` was handled (or
/// came before this process's first, in a process that started with the run); those
/// above it that were handled out of order are in `above`.
///
/// Messages of a link come in frame order, except after a restart: a process started
/// again without a checkpoint (the sink) can get frame 51 as it is sent, then the
/// rejoining peers' copies of 45..51, among them 50, which went to the process it
/// replaces and was never handled. Taken as "older than the newest, so seen", frame 50
/// was dropped and the run waited for it for ever.
#[derive(Debug)]
struct Seen {
    floor: Option<u64>,
    above: std::collections::BTreeSet<u64>,
    /// The process started with the run: its messages come in order from its first.
    fresh: bool,
}

impl Seen {
    /// Frames handled out of order kept at most: older ones count as handled (a frame
    /// that far behind is one sent again; the run holds a few frames in flight).
    const KEPT: usize = 256;

    /// From the checkpoint of the process before (`floor`, `None` without one); `fresh`:
    /// this process started with the run.
    fn new(floor: Option<u64>, fresh: bool) -> Self {
        Self {
            floor,
            above: Default::default(),
            fresh,
        }
    }

    /// Whether frame `seq` was handled.
    fn has(&self, seq: u64) -> bool {
        self.floor.is_some_and(|f| seq <= f) || self.above.contains(&seq)
    }

    /// Frame `seq` is handled.
    fn add(&mut self, seq: u64) {
        // A process that started with the run: its first message sets the floor.
        if self.floor.is_none() && self.fresh {
            self.floor = Some(seq);
            return;
        }
        if self.has(seq) {
            return;
        }
        self.above.insert(seq);
        while let Some(next) = self.floor.map(|f| f + 1) {
            if !self.above.remove(&next) {
                break;
            }
            self.floor = Some(next);
        }
        while self.above.len() > Self::KEPT {
            let oldest = self.above.pop_first().expect("not empty");
            self.floor = Some(self.floor.map_or(oldest, |f| f.max(oldest)));
        }
    }

    /// What the checkpoint keeps: every frame up to it was handled. Frames handled out
    /// of order above it are not kept, so a process taking over inside such a gap (a
    /// restart during a restart's catch-up) may be handed one of them again: a repeat
    /// rather than a loss.
    fn floor(&self) -> Option<u64> {
        self.floor
    }

    /// The newest frame handled.
    fn newest(&self) -> Option<u64> {
        self.floor.max(self.above.last().copied())
    }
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
    /// End-to-end latencies recorded by the stage, for the profile.
    e2e: Vec<u64>,
}

impl Emit for IpcOutputs {
    fn emit(&mut self, port: &'static str, msg: Outbound) -> Result<(), StageError> {
        self.held.push((port, msg));
        Ok(())
    }

    fn end_to_end(&mut self, ns: u64) {
        self.e2e.push(ns);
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
    apply_nice(ctx.name(), stage.nice());
    let mut links = Vec::new();
    let mut subs = Vec::new();
    for p in spec.ports.iter().filter(|p| p.direction == Direction::In) {
        for l in ctx.graph.links_to(ctx.name(), p.name) {
            let name = ctx.link_name(&l.from.stage, p.name);
            let cfg = super::process::service_config(ctx.graph, &l.from.stage, &l.from.port);
            let service = ctx
                .graph
                .service_port(&l.from.stage, &l.from.port, ctx.name());
            let sub = match p.message {
                MessageType::Frame => {
                    Sub::Frames(ctx.frame_subscriber_of(&l.from.stage, &l.from.port)?)
                }
                MessageType::State => {
                    Sub::State(ctx.node.subscriber(&l.from.stage, &service, &cfg)?)
                }
                MessageType::FinalState => {
                    Sub::Final(ctx.node.subscriber(&l.from.stage, &service, &cfg)?)
                }
                MessageType::Check => {
                    Sub::Check(ctx.node.subscriber(&l.from.stage, &service, &cfg)?)
                }
                MessageType::Observation => {
                    Sub::Observation(ctx.node.subscriber(&l.from.stage, &service, &cfg)?)
                }
                m => return Err(unsupported(spec, p.name, Direction::In, m).into()),
            };
            subs.push(sub);
            links.push(Link {
                port: p.name,
                name,
                seen: Seen::new(None, ctx.restart == 0),
            });
        }
    }
    let mut outs = IpcOutputs {
        pubs: HashMap::new(),
        held: Vec::new(),
        e2e: Vec::new(),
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
                    l.seen = Seen::new(v, false);
                }
                println!("restored the checkpoint of the process before");
            }
        }
        ckpt = Some(Checkpoint::create(&path, 8 * (links.len() + 1) + room)?);
    }

    let w = Waiter::new()?;
    let mut watches = Vec::new();
    for (sub, link) in subs.iter().zip(&links) {
        if !stage.wakes_on(link.port) {
            continue;
        }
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
    ctx.ready()?;
    let dedupe = ctx.recovering_run();
    let mut waited = monotonic_ns();
    let mut ending = false;
    loop {
        // One message per link per round, so that no input starves another.
        let mut got = false;
        for i in 0..links.len() {
            if !stage.takes(links[i].port) {
                continue;
            }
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
                let last: Vec<Option<u64>> = links.iter().map(|l| l.seen.floor()).collect();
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
        .filter_map(|l| l.seen.newest())
        .max()
        .map_or(0, |s| s + 1);
    rec.set_frames(stage.frames_done().unwrap_or(frames));
    Ok(rec)
}

/// A message taken off a link, owned (a frame: the shared-memory sample itself).
enum Got {
    Frame(super::ipc::Frame),
    State(StateMsg),
    Final(Box<FinalStateMsg>),
    Check(CheckMsg),
    Observation(ObservationMsg),
}

/// Takes and handles one message of link `l`; `Some(seq)` when one was taken.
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
    // Take the next message of the link; check it (the frame subscriber checks frame
    // headers itself; an observation is checked where it is read).
    let got = match sub {
        Sub::Frames(s) => s.receive()?.map(Got::Frame),
        Sub::State(s) => s.receive()?.map(Got::State),
        Sub::Final(s) => s.receive()?.map(|m| Got::Final(Box::new(m))),
        Sub::Check(s) => s.receive()?.map(Got::Check),
        Sub::Observation(s) => s.receive()?.map(Got::Observation),
    };
    let Some(got) = got else {
        return Ok(None);
    };
    rec.count_received(1);
    let run = ctx.run.0;
    let (msg, lineage) = match &got {
        Got::Frame(f) => (Message::Frame(f), None),
        Got::State(m) => {
            m.validate(run).map_err(StageError::from)?;
            (Message::State(m), Some(&m.lineage))
        }
        Got::Final(m) => {
            m.validate(run).map_err(StageError::from)?;
            (Message::Final(m), Some(&m.state.lineage))
        }
        Got::Check(m) => {
            m.validate(run).map_err(StageError::from)?;
            (Message::Check(m), None)
        }
        Got::Observation(m) => (Message::Observation(m), None),
    };
    if let Some(h) = lineage.and_then(super::process::hop_ns) {
        rec.record_hop(&l.name, h);
    }
    let seq = msg.seq();
    // Sent again by a peer that rejoined, and handled already: dropped.
    if !(dedupe && l.seen.has(seq)) {
        let start = monotonic_ns();
        stage.on_message(
            Inbound {
                port: l.port,
                message: msg,
            },
            &mut Outputs::new(spec, outs),
        )?;
        let done = monotonic_ns();
        for ns in outs.e2e.drain(..) {
            rec.record_e2e(ns, done);
        }
        rec.record(l.port, seq, start.saturating_sub(waited), start, done);
    }
    l.seen.add(seq);
    Ok(Some(seq))
}

// ---------------------------------------------------------------------------------------
// In one process
// ---------------------------------------------------------------------------------------

/// The outputs of a hosted thread.
struct ThreadOutputs<'p> {
    ports: &'p Ports,
    /// End-to-end latencies recorded by the stage, for the profile.
    e2e: Vec<u64>,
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

    fn end_to_end(&mut self, ns: u64) {
        self.e2e.push(ns);
    }
}

/// Lowers the hosting thread's priority by the stage's [`super::stage::Stage::nice`]; a
/// failure is said on stderr (as `info:`, never the stage's error) and the stage runs on.
fn apply_nice(stage: &str, nice: i32) {
    if let Err(e) = super::stage::lower_priority(nice) {
        eprintln!("info: stage `{stage}`: cannot lower its CPU priority by {nice}: {e}");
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
    Box::new(move |mut ports: Ports, mut st: Stats| {
        apply_nice(&ports.stage, stage.nice());
        let stage_err = |name: &str, source| PipelineError::Stage {
            stage: name.to_string(),
            source,
        };
        // One message to the stage, its outputs onto the channels.
        let mut handle = |ports: &Ports, port: &'static str, message: Message<'_>| {
            let t = monotonic_ns();
            let mut emit = ThreadOutputs {
                ports,
                e2e: Vec::new(),
            };
            stage
                .on_message(
                    Inbound { port, message },
                    &mut Outputs::new(spec, &mut emit),
                )
                .map_err(|e| stage_err(&ports.stage, e))?;
            let done = monotonic_ns();
            for ns in emit.e2e {
                st.rec.record_e2e(ns, done);
            }
            st.record(port, message.seq(), t);
            Ok::<(), PipelineError>(())
        };
        if let Some((f, inputs)) = &frame0 {
            for port in inputs {
                handle(&ports, port, Message::Frame(f))?;
            }
        }
        // Each linked input: its port, its channel and the name of its link(s).
        type Input = (
            &'static str,
            crossbeam_channel::Receiver<Msg>,
            std::sync::Arc<str>,
        );
        let mut inputs: Vec<Input> = Vec::new();
        for p in spec.ports.iter().filter(|p| p.direction == Direction::In) {
            if matches!(p.message, MessageType::Patch | MessageType::RefUpdate) {
                return Err(PipelineError::Stage {
                    stage: ports.stage.clone(),
                    source: unsupported(spec, p.name, Direction::In, p.message),
                });
            }
            if let Some(rx) = ports.take_receiver(p.name) {
                inputs.push((p.name, rx, ports.link_name(p.name)));
            }
        }
        while !inputs.is_empty() {
            let mut sel = crossbeam_channel::Select::new();
            for (_, rx, _) in &inputs {
                sel.recv(rx);
            }
            let op = super::inprocess::metered_wait(|| sel.select());
            let i = op.index();
            let Ok(msg) = op.recv(&inputs[i].1) else {
                inputs.swap_remove(i);
                continue;
            };
            super::inprocess::meter_message(Some(&msg), &inputs[i].2);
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
            handle(&ports, inputs[i].0, message)?;
        }
        stage.finish().map_err(|e| stage_err(&ports.stage, e))?;
        if let Some(n) = stage.frames_done() {
            st.rec.set_frames(n);
        }
        Ok(st)
    })
}

#[cfg(test)]
mod tests {
    use super::Seen;

    #[test]
    fn a_restarted_sink_handles_the_older_frame_that_comes_after_a_newer_one() {
        // Started again without a checkpoint: frame 51 comes as it is sent, then the
        // rejoining reference-update's copies of 45..51. Only 51 was handled; 50 went to
        // the dead process and must be handled now.
        let mut s = Seen::new(None, false);
        assert!(!s.has(51));
        s.add(51);
        let handled: Vec<u64> = (45..=51)
            .filter(|&seq| {
                let new = !s.has(seq);
                s.add(seq);
                new
            })
            .collect();
        assert_eq!(handled, vec![45, 46, 47, 48, 49, 50]);
        assert_eq!(s.newest(), Some(51));
        // The copies again (a second recovery): all handled already.
        assert!((45..=51).all(|seq| s.has(seq)));
    }

    #[test]
    fn frames_up_to_the_checkpoint_are_handled_and_the_floor_follows_the_gaps_filled() {
        let mut s = Seen::new(Some(49), false);
        assert!(s.has(0) && s.has(49) && !s.has(50));
        s.add(51);
        assert_eq!(s.floor(), Some(49), "50 is still missing");
        assert!(!s.has(50) && s.has(51));
        s.add(50);
        assert_eq!(s.floor(), Some(51));
        assert!(s.above.is_empty());
        assert_eq!(s.newest(), Some(51));
    }

    #[test]
    fn a_process_started_with_the_run_takes_its_first_frame_as_the_floor() {
        let mut s = Seen::new(None, true);
        assert_eq!(s.newest(), None);
        s.add(0);
        s.add(1);
        assert!(s.has(0) && s.has(1) && !s.has(2));
        assert_eq!(s.floor(), Some(1));
        // A peer restarted and sends 0 and 1 again: dropped.
        assert!(s.has(0));
    }

    #[test]
    fn frames_handled_out_of_order_are_kept_up_to_a_bound() {
        // Every other frame, so that no gap is ever filled.
        let mut s = Seen::new(None, false);
        let n = Seen::KEPT as u64 + 10;
        for k in 1..=n {
            s.add(2 * k);
        }
        assert_eq!(s.above.len(), Seen::KEPT);
        assert_eq!(s.floor(), Some(20));
        // Frame 19 never came; that far behind it counts as handled. 21 does not.
        assert!(s.has(19) && !s.has(21) && s.has(22));
        assert_eq!(s.newest(), Some(2 * n));
        // Gaps filled in order catch the floor up.
        let mut s = Seen::new(None, false);
        for seq in 1..=n {
            s.add(seq);
        }
        assert!(s.above.is_empty());
        assert_eq!(s.floor(), Some(n));
    }
}
