//! iceoryx2 limits derived from the graph: one publish-subscribe service per output
//! port, named `facetrack/<stage>/<port>`.
//!
//! | limit | derived as |
//! | --- | --- |
//! | subscribers | links leaving the port, + `external_subscribers` (default 2: the launcher's progress display and one standalone subscriber) on `FinalState` outputs, + on a `Frame` output the unfused CCA stages whose patch-warp it feeds (they read frame 0 to train) |
//! | publishers | 1, or 2 when the stage restarts on failure (the restarted process can open the service before the dead one is cleaned up) |
//! | loans | 2 for `Frame` (decode the next frame while the last is sent), else 1 |
//! | buffer | `Frame`: the stages downstream of the publisher (frames in flight), at least 2, and at least `min(delay, 8) + window + 1` (the capture's window, `validate::max_in_flight`) where a `landmarks` stage reads it (its frames wait there for their check); `Patch`: one per subscriber (each sees every requester's patch), at least 2; `State`: 2; `RefUpdate`: 3 (each subscriber sees one update per SFI per frame); `FinalState`: 8 (sinks writing to disk lag) |
//! | history | 1 for `State`, `RefUpdate` and `FinalState` (a subscriber that connects late gets the latest), else 0; but 0 for `FinalState` in a graph where a stage restarts: there its publishers keep the last `max_in_flight` + 1 and send them again, oldest first, when a restarted stage rejoins, and the history sample, delivered before them, would reach the new process out of order (with `max_in_flight` 2, a restarted stage between the sink and `capture.done` saw frame 51's final state before frame 50's and passed it on) |
//! | max slice length | `Frame` from `capture`: width·height·3 bytes when both params are given; else unknown (size from the opened video) |
//!
//! `InProcess` uses `buffer` as the channel capacity.

use std::collections::{HashMap, HashSet};

use crate::graph::catalogue::{Direction, MessageType};
use crate::graph::validate::{ResolvedLink, StageSource, ValidStage};
use crate::graph::Graph;

/// The limits of one service (one output port).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceLimits {
    /// iceoryx2 service name, `facetrack/<stage>/<port>`.
    pub service: String,
    /// Publishing stage.
    pub stage: String,
    /// Output port.
    pub port: String,
    /// Payload type.
    pub message: MessageType,
    /// Maximum subscribers.
    pub subscribers: usize,
    /// Maximum publishers.
    pub publishers: usize,
    /// Samples a publisher may hold loaned at once.
    pub loans: usize,
    /// Subscriber queue depth (also the in-process channel capacity).
    pub buffer: usize,
    /// Samples delivered to a late subscriber.
    pub history: usize,
    /// Largest payload slice in bytes, when known (`Frame` pixels).
    pub max_slice_len: Option<usize>,
}

/// The derived limits of a whole graph.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Limits {
    /// One entry per output port of every stage, in stage then port order.
    pub services: Vec<ServiceLimits>,
    /// iceoryx2 nodes: one per stage, plus the external subscribers, plus the
    /// orchestrator.
    pub max_nodes: usize,
}

impl Limits {
    /// The service of output `stage.port`.
    pub fn service(&self, stage: &str, port: &str) -> Option<&ServiceLimits> {
        self.services
            .iter()
            .find(|s| s.stage == stage && s.port == port)
    }

    /// The largest subscriber count over all services (a global iceoryx2 config value).
    pub fn max_subscribers(&self) -> usize {
        self.services
            .iter()
            .map(|s| s.subscribers)
            .max()
            .unwrap_or(0)
    }

    /// The largest publisher count over all services.
    pub fn max_publishers(&self) -> usize {
        self.services
            .iter()
            .map(|s| s.publishers)
            .max()
            .unwrap_or(0)
    }
}

/// Derives the limits; `Err((field, given, needed))` for an override below what the
/// graph needs.
pub(crate) fn derive(
    graph: &Graph,
    stages: &[ValidStage],
    links: &[ResolvedLink],
) -> Result<Limits, (String, usize, usize)> {
    let ov = graph.limits.clone().unwrap_or_default();
    let external = ov.external_subscribers.unwrap_or(2);
    // Where a stage restarts, the final states' publishers send their last ones again
    // in order (module documentation): no history.
    let recovering = stages.iter().any(|s| s.restart.restarts());
    let mut services = Vec::new();
    for stage in stages {
        for port in stage.ports.iter().filter(|p| p.direction == Direction::Out) {
            let fanout = links
                .iter()
                .filter(|l| l.from.stage == stage.name && l.from.port == port.name)
                .count();
            let subscribers = fanout
                + match port.message {
                    MessageType::FinalState => external,
                    MessageType::Frame => training_readers(&stage.name, &port.name, stages, links),
                    _ => 0,
                };
            let publishers = if stage.restart.restarts() { 2 } else { 1 };
            let (loans, buffer, history) = match port.message {
                MessageType::Frame => (
                    2,
                    downstream(&stage.name, links).max(2).max(check_queue(
                        &stage.name,
                        &port.name,
                        stages,
                        links,
                    )),
                    0,
                ),
                MessageType::Patch => (1, subscribers.max(2), 0),
                MessageType::State => (1, 2, 1),
                // Every CCA stage sees the updates of all three SFIs of a frame.
                MessageType::RefUpdate => (1, 3, 1),
                MessageType::FinalState => (1, 8, usize::from(!recovering)),
                // At most delay / every + 1 checks are outstanding; 16 is room for delays
                // of a few frames at every frame.
                MessageType::Check | MessageType::Observation => (1, 16, 0),
                // Sent once; kept for a subscriber that comes later (a restarted stage).
                MessageType::End => (1, 1, 1),
            };
            let max_slice_len = match (&stage.source, port.message) {
                (StageSource::Kind(k), MessageType::Frame) if k.name == "capture" => {
                    let w = stage.params.get("width").and_then(|v| v.as_int());
                    let h = stage.params.get("height").and_then(|v| v.as_int());
                    match (w, h) {
                        (Some(w), Some(h)) => usize::try_from(w)
                            .ok()
                            .zip(usize::try_from(h).ok())
                            .and_then(|(w, h)| w.checked_mul(h)?.checked_mul(3)),
                        _ => None,
                    }
                }
                _ => None,
            };
            services.push(ServiceLimits {
                service: format!("facetrack/{}/{}", stage.name, port.name),
                stage: stage.name.clone(),
                port: port.name.clone(),
                message: port.message,
                subscribers,
                publishers,
                loans,
                buffer,
                history,
                max_slice_len,
            });
        }
    }

    let need = |f: fn(&ServiceLimits) -> usize| services.iter().map(f).max().unwrap_or(0);
    let check = |name: &str, given: Option<usize>, needed: usize| match given {
        Some(g) if g < needed => Err((name.to_string(), g, needed)),
        _ => Ok(given),
    };
    let max_sub = check(
        "max_subscribers",
        ov.max_subscribers,
        need(|s| s.subscribers),
    )?;
    let max_pub = check("max_publishers", ov.max_publishers, need(|s| s.publishers))?;
    let loans = check("max_loans", ov.max_loans, 1)?;
    let buffer = check("buffer_size", ov.buffer_size, 1)?;
    let frame_bytes = check("max_frame_bytes", ov.max_frame_bytes, 1)?;
    for s in &mut services {
        if let Some(v) = max_sub {
            s.subscribers = v;
        }
        if let Some(v) = max_pub {
            s.publishers = v;
        }
        if let Some(v) = loans {
            s.loans = v;
        }
        if let Some(v) = buffer {
            s.buffer = v;
        }
        if let Some(v) = ov.history_size {
            s.history = v;
        }
        if let (Some(v), MessageType::Frame) = (frame_bytes, s.message) {
            s.max_slice_len = Some(v);
        }
    }
    let externals = if services
        .iter()
        .any(|s| s.message == MessageType::FinalState)
    {
        external
    } else {
        0
    };
    Ok(Limits {
        services,
        max_nodes: stages.len() + externals + 1,
    })
}

/// The unfused CCA stages that train on the frames of `stage.port`: those whose
/// `requests` go to a stage fed by that output.
fn training_readers(
    stage: &str,
    port: &str,
    stages: &[ValidStage],
    links: &[ResolvedLink],
) -> usize {
    let fed: HashSet<&str> = links
        .iter()
        .filter(|l| l.from.stage == stage && l.from.port == port)
        .map(|l| l.to.stage.as_str())
        .collect();
    stages
        .iter()
        .filter(|s| {
            matches!(&s.source, StageSource::Kind(k)
                if matches!(k.name, "pose-cca" | "upper-face-cca" | "mouth-cca"))
                && links.iter().any(|l| {
                    l.from.stage == s.name
                        && l.from.port == "requests"
                        && fed.contains(l.to.stage.as_str())
                })
        })
        .count()
}

/// The frames a `landmarks` stage fed by output `stage.port` needs in its queue: it takes
/// a frame only when that frame's check comes (src/pipeline/landmarks.rs), which is sent
/// when reference-update closes the frame; until the answer is due, `delay` frames
/// later, the capture may send its window ([`crate::graph::validate::max_in_flight`]) of
/// frames beyond the last closed one. So the newest `delay + window` frames always
/// include the checked one; one more for room. A `delay` over [`MAX_QUEUED_DELAY`]
/// counts as that many (the queue is in shared memory, a frame per place and
/// subscriber): the idle stage takes its frame at once, and only one kept from its work
/// that long would answer "not checked". 0 when no `landmarks` stage reads the output.
fn check_queue(stage: &str, port: &str, stages: &[ValidStage], links: &[ResolvedLink]) -> usize {
    let window = crate::graph::validate::max_in_flight(stages);
    links
        .iter()
        .filter(|l| l.from.stage == stage && l.from.port == port)
        .filter_map(|l| stages.iter().find(|s| s.name == l.to.stage))
        .filter(|s| s.kind_name() == "landmarks")
        .map(|s| (s.check_delay().min(MAX_QUEUED_DELAY) + window + 1) as usize)
        .max()
        .unwrap_or(0)
}

/// The longest correction delay a frame queue is sized for ([`check_queue`]).
pub const MAX_QUEUED_DELAY: u64 = 8;

/// The number of stages reachable from `stage` along links.
fn downstream(stage: &str, links: &[ResolvedLink]) -> usize {
    let mut succ: HashMap<&str, Vec<&str>> = HashMap::new();
    for l in links {
        succ.entry(l.from.stage.as_str())
            .or_default()
            .push(l.to.stage.as_str());
    }
    let mut seen: HashSet<&str> = HashSet::new();
    let mut stack = vec![stage];
    while let Some(n) = stack.pop() {
        for &m in succ.get(n).map(Vec::as_slice).unwrap_or(&[]) {
            if m != stage && seen.insert(m) {
                stack.push(m);
            }
        }
    }
    seen.len()
}
