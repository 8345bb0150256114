//! Shared-memory transport between the pipeline's processes, on iceoryx2 0.10.
//!
//! Every stage runs as its own process with one [`IpcNode`]. Outputs are iceoryx2
//! publish-subscribe services named `facetrack/<run_id>/<stage>/<port>` (see
//! [`service_name`]), each paired with an iceoryx2 event service of the same name so that
//! subscribers sleep until data arrives:
//!
//! - frames: [`FramePublisher`] / [`FrameSubscriber`], a `[u8]` slice service whose iceoryx2
//!   *user header* is a [`FrameHeader`]. The producer loans a sample
//!   ([`FramePublisher::loan`]), writes the pixels once (decode straight into it), and sends;
//!   receivers get a borrowed view of the shared memory ([`Frame`]), never a copy, and
//!   validate every header ([`validate_frame`]) before handing it out.
//! - small fixed-size messages: [`Publisher`] / [`Subscriber`] for any `#[repr(C)]`
//!   `ZeroCopySend + Copy` type.
//! - waiting: [`Waiter`], an iceoryx2 `WaitSet` that wakes when any watched input has data,
//!   a deadline passes, the run's shutdown event fires ([`IpcNode::request_shutdown`]) or
//!   the process gets SIGINT/SIGTERM. No polling: an idle stage uses no CPU.
//! - limits: [`ServiceConfig`] (derived by the graph module) is applied to every service.
//! - start-up hygiene: [`IpcNode::new`] removes the resources of dead nodes explicitly
//!   ([`cleanup_dead_nodes`]) and reports how many it removed.
//!
//! Two runs with different [`RunId`]s share nothing: all their names differ, and a frame
//! header carrying another run's id is rejected.

use std::cell::{Cell, RefCell};
use std::collections::HashMap;
use std::fmt;
use std::mem::MaybeUninit;
use std::str::FromStr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::config::Config;
use iceoryx2::node::{Node, NodeBuilder, NodeState};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher as RawPublisher;
use iceoryx2::port::subscriber::Subscriber as RawSubscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::{
    ipc, AllocationStrategy, CallbackProgression, NodeName, ServiceName, WaitSet,
    WaitSetAttachmentId, WaitSetBuilder, WaitSetGuard, ZeroCopySend,
};
use iceoryx2::sample::Sample;
use iceoryx2::sample_mut::SampleMut;
use iceoryx2::sample_mut_uninit::SampleMutUninit;
use iceoryx2::waitset::WaitSetRunResult;
use serde::{Deserialize, Serialize};

/// The first segment of every service and node name.
pub const NAME_PREFIX: &str = "facetrack";

/// The stage name used for run-wide control services (the shutdown event).
pub const CONTROL_STAGE: &str = "control";

/// The identity of one pipeline run; rendered as 16 lowercase hex digits in every name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct RunId(pub u64);

impl RunId {
    /// A fresh id from the monotonic clock, the wall clock and the process id (unique on
    /// one machine for practical purposes).
    pub fn generate() -> Self {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let wall = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(0);
        let mut x = wall
            ^ monotonic_ns().rotate_left(17)
            ^ (u64::from(std::process::id()) << 40)
            ^ COUNTER
                .fetch_add(1, Ordering::Relaxed)
                .wrapping_mul(0x9E37_79B9_7F4A_7C15);
        // splitmix64 finaliser: spreads nearby inputs over all bits
        x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        RunId(x ^ (x >> 31))
    }
}

impl fmt::Display for RunId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:016x}", self.0)
    }
}

impl FromStr for RunId {
    type Err = IpcError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        u64::from_str_radix(s.trim_start_matches("0x"), 16)
            .map(RunId)
            .map_err(|e| IpcError::InvalidName {
                what: "run id",
                name: s.to_string(),
                reason: format!("{e}; expected up to 16 hex digits"),
            })
    }
}

/// Nanoseconds of `CLOCK_MONOTONIC`, the clock of [`FrameHeader::t_capture_ns`]
/// (comparable across the processes of one machine).
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec and CLOCK_MONOTONIC is always available
    // on Linux; clock_gettime writes only into `ts`.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    debug_assert_eq!(rc, 0);
    (ts.tv_sec as u64)
        .wrapping_mul(1_000_000_000)
        .wrapping_add(ts.tv_nsec as u64)
}

/// The error of a failed receive (or look) on `service`.
fn receive_error(service: &str, e: impl fmt::Debug) -> IpcError {
    IpcError::Receive {
        service: service.to_string(),
        reason: format!("{e:?}"),
    }
}

fn check_segment(what: &'static str, s: &str) -> Result<(), IpcError> {
    let bad = |reason: &str| IpcError::InvalidName {
        what,
        name: s.to_string(),
        reason: reason.to_string(),
    };
    if s.is_empty() {
        return Err(bad("it is empty"));
    }
    if s.len() > 64 {
        return Err(bad("it is longer than 64 characters"));
    }
    if !s
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'))
    {
        return Err(bad("use only ASCII letters, digits, '_', '-' and '.'"));
    }
    Ok(())
}

/// The service name of output `stage.port` in run `run`: `facetrack/<run_id>/<stage>/<port>`.
///
/// Stage and port must be non-empty and use only ASCII letters, digits, `_`, `-`, `.`.
pub fn service_name(run: RunId, stage: &str, port: &str) -> Result<String, IpcError> {
    check_segment("stage", stage)?;
    check_segment("port", port)?;
    Ok(format!("{NAME_PREFIX}/{run}/{stage}/{port}"))
}

fn to_service_name(name: &str) -> Result<ServiceName, IpcError> {
    ServiceName::new(name).map_err(|e| IpcError::InvalidName {
        what: "service",
        name: name.to_string(),
        reason: format!("iceoryx2 rejects it ({e:?})"),
    })
}

/// The errors of the transport. Each names the service concerned and what to do.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum IpcError {
    /// A run id, stage, port or service name is not valid.
    #[error("invalid {what} name {name:?}: {reason}")]
    InvalidName {
        /// What the name is for.
        what: &'static str,
        /// The name given.
        name: String,
        /// Why it is rejected.
        reason: String,
    },
    /// The iceoryx2 node could not be created.
    #[error("could not create iceoryx2 node {name:?}: {reason}; check that /dev/shm and /tmp/iceoryx2 are writable and not full")]
    Node {
        /// Node name.
        name: String,
        /// The iceoryx2 error.
        reason: String,
    },
    /// Listing or removing dead nodes failed.
    #[error("could not list or clean up dead iceoryx2 nodes: {reason}; check the permissions of /tmp/iceoryx2 and /dev/shm")]
    Cleanup {
        /// The iceoryx2 error.
        reason: String,
    },
    /// A service could not be opened or created.
    #[error("could not open or create service {service:?}: {reason}; {hint}")]
    Service {
        /// Service name.
        service: String,
        /// The iceoryx2 error.
        reason: String,
        /// What to do.
        hint: String,
    },
    /// A port (publisher, subscriber, notifier, listener) could not be created.
    #[error("could not create a {port} on service {service:?}: {reason}; {hint}")]
    Port {
        /// Service name.
        service: String,
        /// Kind of port.
        port: &'static str,
        /// The iceoryx2 error.
        reason: String,
        /// What to do.
        hint: String,
    },
    /// A sample could not be loaned.
    #[error("could not loan a {len}-byte sample on service {service:?}: {reason}; {hint}")]
    Loan {
        /// Service name.
        service: String,
        /// Requested payload length in bytes (elements for typed services).
        len: usize,
        /// The iceoryx2 error.
        reason: String,
        /// What to do.
        hint: String,
    },
    /// A sample could not be sent.
    #[error("could not send on service {service:?}: {reason}; check that the subscribers are alive (restart the stage)")]
    Send {
        /// Service name.
        service: String,
        /// The iceoryx2 error.
        reason: String,
    },
    /// A sample could not be received.
    #[error("could not receive on service {service:?}: {reason}; the publisher may have died, restart the stage")]
    Receive {
        /// Service name.
        service: String,
        /// The iceoryx2 error.
        reason: String,
    },
    /// The listeners of a service could not be notified.
    #[error("could not notify the listeners of service {service:?}: {reason}")]
    Notify {
        /// Service name.
        service: String,
        /// The iceoryx2 error.
        reason: String,
    },
    /// A frame about to be sent is not valid.
    #[error("refusing to send an invalid frame on service {service:?}: {rejection}; fix the frame geometry")]
    InvalidFrame {
        /// Service name.
        service: String,
        /// What is wrong.
        rejection: FrameRejection,
    },
    /// A payload slice given to a loan has the wrong length.
    #[error("payload for service {service:?} has {got} bytes but the loan has {expected}; loan the right length")]
    LengthMismatch {
        /// Service name.
        service: String,
        /// Loaned length.
        expected: usize,
        /// Given length.
        got: usize,
    },
    /// The WaitSet failed.
    #[error("could not wait for events: {reason}")]
    Wait {
        /// The iceoryx2 error.
        reason: String,
    },
}

fn hint_for(reason: &str, cfg: &ServiceConfig) -> String {
    let r = reason;
    if r.contains("ExceedsMaxSupportedPublishers") || r.contains("AmountOfPublishers") {
        format!("the service allows max_publishers={} publishers and they are in use; raise max_publishers in the pipeline limits, or stop the process still holding one (dead processes are cleaned at start-up)", cfg.max_publishers)
    } else if r.contains("ExceedsMaxSupportedSubscribers") || r.contains("AmountOfSubscribers") {
        format!("the service allows max_subscribers={} subscribers and they are in use; raise max_subscribers in the pipeline limits", cfg.max_subscribers)
    } else if r.contains("ExceedsMaxSupportedNotifiers")
        || r.contains("ExceedsMaxSupportedListeners")
    {
        "the paired event service is full; raise max_publishers/max_subscribers in the pipeline limits".to_string()
    } else if r.contains("ExceedsMaxNumberOfNodes") || r.contains("AmountOfNodes") {
        format!(
            "the service allows max_nodes={} processes; raise max_nodes in the pipeline limits",
            cfg.max_nodes
        )
    } else if r.contains("IncompatibleTypes") {
        "another process created it with a different message type; build every stage from the same source".to_string()
    } else if r.contains("DoesNotSupport") || r.contains("Incompatible") {
        "it was created by another process with smaller limits or other settings; derive every process's limits from the same pipeline.ron".to_string()
    } else if r.contains("ExceedsMaxLoans") {
        format!(
            "all max_loans={} loans are held; send or drop a sample first, or raise max_loans",
            cfg.max_loans
        )
    } else if r.contains("OutOfMemory") {
        "shared memory is exhausted; free /dev/shm or lower the buffer sizes".to_string()
    } else if r.contains("Corrupted") || r.contains("HangsInCreation") {
        "a crashed process left it half-made; run the dead-node cleanup (IpcNode::new does) or remove the stale files in /tmp/iceoryx2 and /dev/shm".to_string()
    } else {
        "see the iceoryx2 error".to_string()
    }
}

/// The iceoryx2 limits of one service, as derived by the graph module.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ServiceConfig {
    /// Publishers the service accepts (also the notifiers of its event service).
    pub max_publishers: usize,
    /// Subscribers the service accepts (also the listeners of its event service).
    pub max_subscribers: usize,
    /// Samples one publisher may hold loaned at once.
    pub max_loans: usize,
    /// Subscriber queue depth.
    pub buffer_size: usize,
    /// Samples delivered to a late subscriber (must be <= `buffer_size`).
    pub history: usize,
    /// Nodes (processes) that may open the service.
    pub max_nodes: usize,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        ServiceConfig {
            max_publishers: 2,
            max_subscribers: 8,
            max_loans: 2,
            buffer_size: 2,
            history: 0,
            max_nodes: 16,
        }
    }
}

/// What [`cleanup_dead_nodes`] found and did.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct CleanupReport {
    /// Dead nodes whose resources were removed.
    pub removed: usize,
    /// Their names (`facetrack/RUN/STAGE`, or `node ID (killed while starting, no
    /// details)` for a node killed before it had written its details).
    pub removed_names: Vec<String>,
    /// Dead nodes that could not be removed (permissions, or another process cleaning).
    pub failed: usize,
    /// Their names and iceoryx2's reason.
    pub failed_names: Vec<String>,
    /// Live nodes seen.
    pub alive: usize,
}

/// Lists the iceoryx2 nodes of `config` and removes the stale resources of the dead ones
/// (processes that died without cleaning up, e.g. after SIGKILL).
///
/// A node killed while it was starting (between creating a service or port tag file and
/// finalising it) leaves a tag that iceoryx2 0.10 never lists, so its own clean-up fails
/// with `InternalError` on that node forever. Such unfinished tags of a dead node are
/// removed here first (`remove_unfinished_tags`).
pub fn cleanup_dead_nodes(config: &Config) -> Result<CleanupReport, IpcError> {
    use iceoryx2::node::NodeView;
    let mut report = CleanupReport::default();
    // A node's name is read once: a failed removal may already have deleted its details.
    let mut names: HashMap<u128, String> = HashMap::new();
    // A node killed in the middle of an operation on a service can fail its first removal
    // (iceoryx2 reports an internal error while the service is being touched by the
    // living): dead nodes that fail are tried again, up to three passes.
    for pass in 0..3 {
        let mut dead = Vec::new();
        let mut alive = 0;
        Node::<ipc::Service>::list(config, |state| {
            match state {
                NodeState::Dead(view) => dead.push(view),
                NodeState::Alive(_) => alive += 1,
                NodeState::Inaccessible(_) | NodeState::Undefined(_) => {}
            }
            CallbackProgression::Continue
        })
        .map_err(|e| IpcError::Cleanup {
            reason: format!("{e:?}"),
        })?;
        report.alive = alive;
        report.failed = 0;
        report.failed_names.clear();
        if dead.is_empty() {
            break;
        }
        if pass > 0 {
            std::thread::sleep(Duration::from_millis(100));
        }
        for view in dead {
            let id = view.id().value();
            let name = names
                .entry(id)
                .or_insert_with(|| {
                    view.details()
                        .as_ref()
                        .map(|d| d.name().as_str().to_string())
                        .unwrap_or_default()
                })
                .clone();
            // Before iceoryx2's removal, which may delete the details (and with them
            // the node's configuration) and then fail on such a tag.
            let unfinished = remove_unfinished_tags(config, id);
            if unfinished > 0 {
                tracing::debug!(node = %format!("{id:x}"), unfinished, "removed unfinished tags");
            }
            match view.blocking_remove_stale_resources(Duration::from_millis(500)) {
                Ok(()) => {
                    report.removed += 1;
                    report.removed_names.push(if name.is_empty() {
                        format!("node {id:x} (killed while starting, no details)")
                    } else {
                        name
                    });
                }
                Err(e) => {
                    report.failed += 1;
                    report.failed_names.push(if name.is_empty() {
                        format!("node {id:x} without details, killed while starting ({e:?})")
                    } else {
                        format!("{name} ({e:?})")
                    });
                }
            }
        }
        if report.failed == 0 {
            break;
        }
    }
    report.removed_names.sort();
    Ok(report)
}

/// Removes the service and port tags of the dead node `id` that iceoryx2 0.10 never
/// lists because their creation was not finalised (the file still has its owner-write
/// bit: a finalised tag is read-only); returns how many. Only tag files inside that
/// node's own directory are touched, and only for a node iceoryx2 reported dead.
fn remove_unfinished_tags(config: &Config, id: u128) -> usize {
    use std::os::unix::fs::PermissionsExt;
    let dir = std::path::Path::new(&config.global.node_dir().to_string()).join(id.to_string());
    let suffixes = [
        config.global.node.service_tag_suffix.to_string(),
        config.global.node.port_tag_suffix.to_string(),
    ];
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return 0;
    };
    let mut removed = 0;
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Ok(meta) = e.metadata() else { continue };
        let unfinished = meta.is_file() && meta.permissions().mode() & 0o200 != 0;
        if unfinished
            && suffixes.iter().any(|s| name.ends_with(s.as_str()))
            && std::fs::remove_file(e.path()).is_ok()
        {
            removed += 1;
        }
    }
    removed
}

/// The names of the iceoryx2 nodes (alive or dead) of run `run`: empty once every process
/// of the run has ended cleanly.
pub fn nodes_of_run(run: RunId) -> Result<Vec<String>, IpcError> {
    Ok(node_states_of_run(run)?
        .into_iter()
        .map(|(name, _)| name)
        .collect())
}

/// The iceoryx2 nodes of run `run` with whether each is alive (`false`: dead, its
/// process gone, its resources waiting for a clean-up).
pub fn node_states_of_run(run: RunId) -> Result<Vec<(String, bool)>, IpcError> {
    use iceoryx2::node::NodeView;
    let prefix = format!("{NAME_PREFIX}/{run}/");
    let mut names = Vec::new();
    Node::<ipc::Service>::list(&default_config(), |state| {
        let (details, alive) = match &state {
            NodeState::Alive(v) => (v.details().clone(), true),
            NodeState::Dead(v) => (v.details().clone(), false),
            NodeState::Inaccessible(_) | NodeState::Undefined(_) => (None, false),
        };
        if let Some(d) = details {
            let name = d.name().as_str().to_string();
            if name.starts_with(&prefix) {
                names.push((name, alive));
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| IpcError::Cleanup {
        reason: format!("{e:?}"),
    })?;
    Ok(names)
}

/// The iceoryx2 configuration used by [`IpcNode::new`]: the global one, with the
/// implicit dead-node cleanup at node creation turned off (it is done explicitly, so that
/// its result can be reported).
pub fn default_config() -> Config {
    let mut config = Config::global_config().clone();
    config.global.node.cleanup_dead_nodes_on_creation = false;
    config
}

/// One process's connection to the transport: an iceoryx2 node named
/// `facetrack/<run_id>/<stage>`, plus the run's shutdown event.
pub struct IpcNode {
    node: Node<ipc::Service>,
    run: RunId,
    stage: String,
    startup_cleanup: CleanupReport,
    shutdown_service: String,
    shutdown_notifier: Notifier<ipc::Service>,
    shutdown_listener: Listener<ipc::Service>,
    recovery_service: String,
    recovery_notifier: Notifier<ipc::Service>,
    recovery_listener: Listener<ipc::Service>,
}

impl fmt::Debug for IpcNode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("IpcNode")
            .field("run", &self.run)
            .field("stage", &self.stage)
            .field("startup_cleanup", &self.startup_cleanup)
            .finish_non_exhaustive()
    }
}

impl IpcNode {
    /// Cleans up dead nodes, then creates the node of `stage` in run `run` with
    /// [`default_config`]. `max_nodes` bounds the processes of the run (the graph's
    /// `max_nodes`) and sizes the run-wide shutdown event.
    pub fn new(run: RunId, stage: &str, max_nodes: usize) -> Result<Self, IpcError> {
        Self::with_config(run, stage, max_nodes, &default_config())
    }

    /// As [`IpcNode::new`] with an explicit iceoryx2 configuration (tests use their own
    /// `global.prefix` to be isolated from everything else on the machine).
    pub fn with_config(
        run: RunId,
        stage: &str,
        max_nodes: usize,
        config: &Config,
    ) -> Result<Self, IpcError> {
        check_segment("stage", stage)?;
        let startup_cleanup = cleanup_dead_nodes(config)?;
        let name = format!("{NAME_PREFIX}/{run}/{stage}");
        let node_name = NodeName::new(&name).map_err(|e| IpcError::InvalidName {
            what: "node",
            name: name.clone(),
            reason: format!("iceoryx2 rejects it ({e:?})"),
        })?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .config(config)
            .create::<ipc::Service>()
            .map_err(|e| IpcError::Node {
                name: name.clone(),
                reason: format!("{e:?}"),
            })?;
        let shutdown_service = service_name(run, CONTROL_STAGE, "shutdown")?;
        let max_nodes = max_nodes.max(1);
        let cfg = ServiceConfig {
            max_publishers: max_nodes,
            max_subscribers: max_nodes,
            max_nodes,
            ..ServiceConfig::default()
        };
        let event = open_event(&node, &shutdown_service, &cfg)?;
        let shutdown_notifier = event
            .notifier_builder()
            .create()
            .map_err(|e| port_error(&shutdown_service, "notifier", format!("{e:?}"), &cfg))?;
        let shutdown_listener = event
            .listener_builder()
            .create()
            .map_err(|e| port_error(&shutdown_service, "listener", format!("{e:?}"), &cfg))?;
        let recovery_service = service_name(run, CONTROL_STAGE, "recovery")?;
        let event = open_event(&node, &recovery_service, &cfg)?;
        let recovery_notifier = event
            .notifier_builder()
            .create()
            .map_err(|e| port_error(&recovery_service, "notifier", format!("{e:?}"), &cfg))?;
        let recovery_listener = event
            .listener_builder()
            .create()
            .map_err(|e| port_error(&recovery_service, "listener", format!("{e:?}"), &cfg))?;
        Ok(IpcNode {
            node,
            run,
            stage: stage.to_string(),
            startup_cleanup,
            shutdown_service,
            shutdown_notifier,
            shutdown_listener,
            recovery_service,
            recovery_notifier,
            recovery_listener,
        })
    }

    /// The run this node belongs to.
    pub fn run_id(&self) -> RunId {
        self.run
    }

    /// The stage this node runs.
    pub fn stage(&self) -> &str {
        &self.stage
    }

    /// What the dead-node cleanup at start-up removed.
    pub fn startup_cleanup(&self) -> &CleanupReport {
        &self.startup_cleanup
    }

    /// Runs the dead-node cleanup again (e.g. after a peer crashed).
    pub fn cleanup_dead_nodes(&self) -> Result<CleanupReport, IpcError> {
        cleanup_dead_nodes(self.node.config())
    }

    /// The underlying iceoryx2 node (for raw services such as the baseline benchmark).
    pub fn raw(&self) -> &Node<ipc::Service> {
        &self.node
    }

    /// Wakes every [`Waiter`] of the run that watches the shutdown event
    /// ([`Waiter::watch_shutdown`]), in every process of the run including this one.
    pub fn request_shutdown(&self) -> Result<(), IpcError> {
        self.shutdown_notifier
            .notify()
            .map(|_| ())
            .map_err(|e| IpcError::Notify {
                service: self.shutdown_service.clone(),
                reason: format!("{e:?}"),
            })
    }

    /// Tells every stage of the run that a restarted stage has rejoined: each one then
    /// sends its last messages again ([`Publisher::resend`]) so that whatever the dead
    /// process had taken and not answered reaches its successor ([`Wake::Recovery`]).
    pub fn request_recovery(&self) -> Result<(), IpcError> {
        self.recovery_notifier
            .notify()
            .map(|_| ())
            .map_err(|e| IpcError::Notify {
                service: self.recovery_service.clone(),
                reason: format!("{e:?}"),
            })
    }

    /// Consumes the pending recovery notifications; whether there was one.
    pub fn take_recovery(&self) -> Result<bool, IpcError> {
        let mut any = false;
        self.recovery_listener
            .try_wait(|_| any = true)
            .map_err(|e| receive_error(&self.recovery_service, e))?;
        Ok(any)
    }

    /// Creates the frame publisher of this stage's output `port`. `initial_max_len` is the
    /// expected largest frame in bytes (e.g. width·height·3, or the first frame's size);
    /// larger frames still work (the shared memory grows by powers of two).
    pub fn frame_publisher(
        &self,
        port: &str,
        cfg: &ServiceConfig,
        initial_max_len: usize,
    ) -> Result<FramePublisher, IpcError> {
        let service = service_name(self.run, &self.stage, port)?;
        let factory = open_frame_service(&self.node, &service, cfg)?;
        let publisher = factory
            .publisher_builder()
            .initial_max_slice_len(initial_max_len.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(cfg.max_loans.max(1))
            .create()
            .map_err(|e| port_error(&service, "publisher", format!("{e:?}"), cfg))?;
        let notifier = open_event(&self.node, &service, cfg)?
            .notifier_builder()
            .create()
            .map_err(|e| port_error(&service, "notifier", format!("{e:?}"), cfg))?;
        Ok(FramePublisher {
            service,
            run: self.run,
            publisher,
            notifier,
            seq: Cell::new(0),
            cfg: *cfg,
        })
    }

    /// Subscribes to the frames of output `stage.port` of this node's run.
    pub fn frame_subscriber(
        &self,
        stage: &str,
        port: &str,
        cfg: &ServiceConfig,
    ) -> Result<FrameSubscriber, IpcError> {
        let service = service_name(self.run, stage, port)?;
        let factory = open_frame_service(&self.node, &service, cfg)?;
        let subscriber = factory
            .subscriber_builder()
            .buffer_size(cfg.buffer_size.max(1))
            .create()
            .map_err(|e| port_error(&service, "subscriber", format!("{e:?}"), cfg))?;
        let listener = open_event(&self.node, &service, cfg)?
            .listener_builder()
            .create()
            .map_err(|e| port_error(&service, "listener", format!("{e:?}"), cfg))?;
        Ok(FrameSubscriber {
            service,
            run: self.run,
            subscriber,
            listener,
            input: InputId::next(),
            rejected: Cell::new(0),
            last_rejection: RefCell::new(None),
        })
    }

    /// Creates the publisher of this stage's typed output `port`.
    pub fn publisher<T: Message>(
        &self,
        port: &str,
        cfg: &ServiceConfig,
    ) -> Result<Publisher<T>, IpcError> {
        let service = service_name(self.run, &self.stage, port)?;
        let factory = open_typed_service::<T>(&self.node, &service, cfg)?;
        let publisher = factory
            .publisher_builder()
            .max_loaned_samples(cfg.max_loans.max(1))
            .create()
            .map_err(|e| port_error(&service, "publisher", format!("{e:?}"), cfg))?;
        let notifier = open_event(&self.node, &service, cfg)?
            .notifier_builder()
            .create()
            .map_err(|e| port_error(&service, "notifier", format!("{e:?}"), cfg))?;
        Ok(Publisher {
            service,
            publisher,
            notifier,
            kept: RefCell::new(std::collections::VecDeque::new()),
            keep: Cell::new(0),
        })
    }

    /// Subscribes to the typed output `stage.port` of this node's run.
    pub fn subscriber<T: Message>(
        &self,
        stage: &str,
        port: &str,
        cfg: &ServiceConfig,
    ) -> Result<Subscriber<T>, IpcError> {
        let service = service_name(self.run, stage, port)?;
        let factory = open_typed_service::<T>(&self.node, &service, cfg)?;
        let subscriber = factory
            .subscriber_builder()
            .buffer_size(cfg.buffer_size.max(1))
            .create()
            .map_err(|e| port_error(&service, "subscriber", format!("{e:?}"), cfg))?;
        let listener = open_event(&self.node, &service, cfg)?
            .listener_builder()
            .create()
            .map_err(|e| port_error(&service, "listener", format!("{e:?}"), cfg))?;
        Ok(Subscriber {
            service,
            subscriber,
            listener,
            input: InputId::next(),
        })
    }
}

fn port_error(service: &str, port: &'static str, reason: String, cfg: &ServiceConfig) -> IpcError {
    let hint = hint_for(&reason, cfg);
    IpcError::Port {
        service: service.to_string(),
        port,
        reason,
        hint,
    }
}

fn service_error(service: &str, reason: String, cfg: &ServiceConfig) -> IpcError {
    let hint = hint_for(&reason, cfg);
    IpcError::Service {
        service: service.to_string(),
        reason,
        hint,
    }
}

type FrameFactory = iceoryx2::service::port_factory::publish_subscribe::PortFactory<
    ipc::Service,
    [u8],
    FrameHeader,
>;
type TypedFactory<T> =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>;
type EventFactory = iceoryx2::service::port_factory::event::PortFactory<ipc::Service>;

/// Opens (or creates) the frame service `service` with the limits of `cfg`. Public so
/// that tests and tools can reach the raw iceoryx2 service.
pub fn open_frame_service(
    node: &Node<ipc::Service>,
    service: &str,
    cfg: &ServiceConfig,
) -> Result<FrameFactory, IpcError> {
    node.service_builder(&to_service_name(service)?)
        .publish_subscribe::<[u8]>()
        .user_header::<FrameHeader>()
        .max_publishers(cfg.max_publishers.max(1))
        .max_subscribers(cfg.max_subscribers.max(1))
        .subscriber_max_buffer_size(cfg.buffer_size.max(1))
        .history_size(cfg.history)
        .max_nodes(cfg.max_nodes.max(1))
        .open_or_create()
        .map_err(|e| service_error(service, format!("{e:?}"), cfg))
}

fn open_typed_service<T: Message>(
    node: &Node<ipc::Service>,
    service: &str,
    cfg: &ServiceConfig,
) -> Result<TypedFactory<T>, IpcError> {
    node.service_builder(&to_service_name(service)?)
        .publish_subscribe::<T>()
        .max_publishers(cfg.max_publishers.max(1))
        .max_subscribers(cfg.max_subscribers.max(1))
        .subscriber_max_buffer_size(cfg.buffer_size.max(1))
        .history_size(cfg.history)
        .max_nodes(cfg.max_nodes.max(1))
        .open_or_create()
        .map_err(|e| service_error(service, format!("{e:?}"), cfg))
}

/// Opens (or creates) the event service paired with `service` (same name, event pattern).
fn open_event(
    node: &Node<ipc::Service>,
    service: &str,
    cfg: &ServiceConfig,
) -> Result<EventFactory, IpcError> {
    node.service_builder(&to_service_name(service)?)
        .event()
        .max_notifiers(cfg.max_publishers.max(1))
        .max_listeners(cfg.max_subscribers.max(1))
        .max_nodes(cfg.max_nodes.max(1))
        .open_or_create()
        .map_err(|e| service_error(service, format!("{e:?}"), cfg))
}

mod frames;
mod typed;
mod wait;
pub use frames::*;
pub use typed::*;
pub use wait::*;

#[cfg(test)]
mod tests {
    use super::*;
    use iceoryx2::prelude::{FileName, SemanticString};
    use std::io::{BufRead, BufReader};
    use std::process::{Command, Stdio};

    /// A small state message for the typed tests.
    #[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
    #[repr(C)]
    #[type_name("facetrack::pipeline::ipc::tests::TestState")]
    struct TestState {
        seq: u64,
        pose: [f32; 6],
    }

    const CHILD_ENV: &str = "FACETRACK_IPC_TEST_CHILD";

    fn node(run: RunId, stage: &str) -> IpcNode {
        IpcNode::new(run, stage, 16).expect("node")
    }

    /// The /dev/shm mapping of this process that contains `ptr`, if any.
    fn shm_mapping_of(ptr: *const u8) -> Option<String> {
        let addr = ptr as usize;
        let maps = std::fs::read_to_string("/proc/self/maps").ok()?;
        maps.lines().find_map(|line| {
            let mut it = line.split_whitespace();
            let range = it.next()?;
            let path = it.nth(4)?;
            let (a, b) = range.split_once('-')?;
            let (a, b) = (
                usize::from_str_radix(a, 16).ok()?,
                usize::from_str_radix(b, 16).ok()?,
            );
            (a <= addr && addr < b && path.starts_with("/dev/shm/")).then(|| path.to_string())
        })
    }

    /// CPU time of the calling thread (user + system), from /proc (USER_HZ = 100).
    fn thread_cpu() -> Duration {
        let stat = std::fs::read_to_string("/proc/thread-self/stat").expect("stat");
        let rest = &stat[stat.rfind(')').expect("comm") + 2..];
        let f: Vec<&str> = rest.split_whitespace().collect();
        let ticks: u64 = f[11].parse::<u64>().unwrap() + f[12].parse::<u64>().unwrap();
        Duration::from_millis(ticks * 10)
    }

    #[test]
    fn names_and_run_ids() {
        let run = RunId(0xab);
        assert_eq!(
            service_name(run, "capture", "frames").unwrap(),
            "facetrack/00000000000000ab/capture/frames"
        );
        assert_eq!(run.to_string().parse::<RunId>().unwrap(), run);
        assert!(service_name(run, "a/b", "x").is_err());
        assert!(service_name(run, "", "x").is_err());
        assert!("zz".parse::<RunId>().is_err());
        assert_ne!(RunId::generate(), RunId::generate());
    }

    #[test]
    fn frame_round_trip_is_zero_copy_and_grows() {
        let run = RunId::generate();
        let n = node(run, "capture");
        let cfg = ServiceConfig::default();
        let sub = n.frame_subscriber("capture", "frames", &cfg).unwrap();
        let publ = n.frame_publisher("frames", &cfg, 320 * 240).unwrap();

        // 320x240 gray, then 1280x720 BGR (beyond the initial size: the segment grows).
        for (w, h, fmt) in [
            (320u32, 240u32, PixelFormat::Gray8),
            (1280, 720, PixelFormat::Bgr8),
        ] {
            let meta = FrameMeta::packed(w, h, fmt);
            let mut loan = publ.loan(meta.len()).unwrap();
            let loan_ptr = loan.as_mut_ptr() as usize;
            assert!(shm_mapping_of(loan_ptr as *const u8).is_some());
            for (i, b) in loan.payload_mut().iter_mut().enumerate() {
                b.write((i % 251) as u8);
            }
            // SAFETY: every byte was written by the loop above.
            let sample = unsafe { loan.assume_init() };
            let seq = sample.send(meta).unwrap();

            let frame = sub.receive().unwrap().expect("a frame");
            assert_eq!(frame.seq(), seq);
            assert_eq!((frame.width(), frame.height(), frame.format()), (w, h, fmt));
            assert_eq!(frame.bytes().len(), meta.len());
            assert!(frame
                .bytes()
                .iter()
                .enumerate()
                .all(|(i, &b)| b == (i % 251) as u8));
            assert_eq!(
                frame.row(1).unwrap()[0],
                ((meta.stride as usize) % 251) as u8
            );
            // The subscriber reads the shared-memory segment itself, not a local copy.
            let seg = shm_mapping_of(frame.bytes().as_ptr());
            assert!(seg.is_some(), "received slice is not in /dev/shm");
            let heap = Box::new([0u8; 16]);
            assert!(shm_mapping_of(heap.as_ptr()).is_none());
            assert_eq!(frame.header().run_id, run.0);
            assert_eq!(frame.header().payload_len, meta.len() as u64);
        }
        assert!(sub.receive().unwrap().is_none());
        assert_eq!(sub.rejected(), 0);
    }

    #[test]
    fn bad_headers_are_rejected_and_counted() {
        let run = RunId::generate();
        let n = node(run, "capture");
        let cfg = ServiceConfig {
            buffer_size: 16,
            ..ServiceConfig::default()
        };
        let sub = n.frame_subscriber("capture", "frames", &cfg).unwrap();
        let name = service_name(run, "capture", "frames").unwrap();
        // A hand-built publisher that writes whatever header it likes.
        let raw = open_frame_service(n.raw(), &name, &cfg)
            .unwrap()
            .publisher_builder()
            .initial_max_slice_len(64)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(2)
            .create()
            .unwrap();
        let good = FrameHeader {
            run_id: run.0,
            seq: 0,
            t_capture_ns: 1,
            width: 4,
            height: 4,
            stride: 4,
            format: PixelFormat::Gray8.code(),
            payload_len: 16,
        };
        let bad = [
            FrameHeader {
                run_id: run.0 ^ 1,
                ..good
            },
            FrameHeader {
                payload_len: 17,
                ..good
            },
            FrameHeader { format: 99, ..good },
            FrameHeader { width: 0, ..good },
            FrameHeader { stride: 3, ..good },
            FrameHeader { height: 5, ..good },
            FrameHeader {
                width: u32::MAX,
                height: u32::MAX,
                stride: u32::MAX,
                format: PixelFormat::Bgr8.code(),
                ..good
            },
        ];
        for (i, h) in bad.iter().chain(std::iter::once(&good)).enumerate() {
            let mut s = raw.loan_slice_uninit(16).unwrap();
            *s.user_header_mut() = FrameHeader {
                seq: i as u64,
                ..*h
            };
            s.write_from_fn(|_| 7).send().unwrap();
        }
        let frame = sub.receive().unwrap().expect("the good frame");
        assert_eq!(frame.seq(), bad.len() as u64);
        assert_eq!(sub.rejected(), bad.len() as u64);
        assert!(matches!(
            sub.last_rejection(),
            Some(FrameRejection::BadSize { .. })
        ));
        drop(frame);
        assert!(sub.receive().unwrap().is_none());

        // Each rejection reason individually, straight through the validator.
        let expect = |h: &FrameHeader, len: usize| validate_frame(h, len, run);
        assert!(matches!(
            expect(&bad[0], 16),
            Err(FrameRejection::RunIdMismatch { .. })
        ));
        assert!(matches!(
            expect(&bad[1], 16),
            Err(FrameRejection::PayloadLenMismatch { .. })
        ));
        assert_eq!(expect(&bad[2], 16), Err(FrameRejection::UnknownFormat(99)));
        assert!(matches!(
            expect(&bad[3], 16),
            Err(FrameRejection::BadSize { .. })
        ));
        assert!(matches!(
            expect(&bad[4], 16),
            Err(FrameRejection::StrideTooSmall { .. })
        ));
        assert!(matches!(
            expect(&bad[5], 16),
            Err(FrameRejection::TooShort { .. })
        ));
        assert!(matches!(
            expect(&bad[6], 16),
            Err(FrameRejection::BadSize { .. })
        ));
        let huge_stride = FrameHeader {
            stride: u32::MAX,
            height: 2,
            ..good
        };
        assert!(matches!(
            expect(&huge_stride, 16),
            Err(FrameRejection::TooShort { .. })
        ));
        assert_eq!(expect(&good, 16), Ok(PixelFormat::Gray8));
    }

    #[test]
    fn publisher_refuses_invalid_frames() {
        let run = RunId::generate();
        let n = node(run, "capture");
        let publ = n
            .frame_publisher("frames", &ServiceConfig::default(), 100)
            .unwrap();
        let meta = FrameMeta {
            stride: 11,
            ..FrameMeta::packed(10, 10, PixelFormat::Gray8)
        };
        let err = publ.loan(100).unwrap().zeroed().send(meta).unwrap_err();
        assert!(matches!(err, IpcError::InvalidFrame { .. }), "{err}");
        assert!(err.to_string().contains(publ.service()));
        let err = publ
            .loan(10)
            .unwrap()
            .write_from_slice(&[0; 9])
            .unwrap_err();
        assert!(matches!(err, IpcError::LengthMismatch { .. }));
    }

    #[test]
    fn runs_are_isolated() {
        let (a, b) = (RunId::generate(), RunId::generate());
        let na = node(a, "capture");
        let nb = node(b, "capture");
        let cfg = ServiceConfig::default();
        let sub_a = na.frame_subscriber("capture", "frames", &cfg).unwrap();
        let sub_b = nb.frame_subscriber("capture", "frames", &cfg).unwrap();
        let state_b = nb
            .subscriber::<TestState>("capture", "state", &cfg)
            .unwrap();
        let pub_a = na.frame_publisher("frames", &cfg, 16).unwrap();
        let state_a = na.publisher::<TestState>("state", &cfg).unwrap();
        assert_ne!(pub_a.service(), sub_b.service());

        let waiter_b = Waiter::new().unwrap();
        let _w1 = waiter_b.watch(&sub_b).unwrap();
        let _w2 = waiter_b.watch(&state_b).unwrap();
        let _w3 = waiter_b.watch_shutdown(&nb).unwrap();
        assert!(matches!(waiter_b.wait(None).unwrap(), Wake::Ready(_))); // initial check

        pub_a
            .loan(16)
            .unwrap()
            .zeroed()
            .send(FrameMeta::packed(4, 4, PixelFormat::Gray8))
            .unwrap();
        state_a
            .send(TestState {
                seq: 1,
                pose: [0.0; 6],
            })
            .unwrap();
        na.request_shutdown().unwrap();

        assert!(sub_a.receive().unwrap().is_some());
        assert!(sub_b.receive().unwrap().is_none());
        assert!(state_b.receive().unwrap().is_none());
        // Neither run A's data nor its shutdown wakes run B.
        assert_eq!(
            waiter_b.wait(Some(Duration::from_millis(200))).unwrap(),
            Wake::Deadline
        );
    }

    #[test]
    fn typed_messages_with_history_and_waiter() {
        let run = RunId::generate();
        let n = node(run, "tracker");
        let cfg = ServiceConfig {
            history: 1,
            ..ServiceConfig::default()
        };
        let publ = n.publisher::<TestState>("state", &cfg).unwrap();
        let msg = |seq| TestState {
            seq,
            pose: [seq as f32; 6],
        };
        publ.send(msg(1)).unwrap();
        // A late subscriber gets the history (delivered by the publisher's next send or
        // update_connections); the first wait reports it.
        let sub = n.subscriber::<TestState>("tracker", "state", &cfg).unwrap();
        publ.update_connections().unwrap();
        let waiter = Waiter::new().unwrap();
        let _w = waiter.watch(&sub).unwrap();
        match waiter.wait(Some(Duration::from_secs(1))).unwrap() {
            Wake::Ready(r) => assert!(r.contains(&sub)),
            other => panic!("{other:?}"),
        }
        assert_eq!(sub.receive().unwrap(), Some(msg(1)));
        assert_eq!(sub.receive().unwrap(), None);
        assert_eq!(
            waiter.wait(Some(Duration::from_millis(50))).unwrap(),
            Wake::Deadline
        );
        publ.send(msg(2)).unwrap();
        publ.send(msg(3)).unwrap();
        assert!(matches!(
            waiter.wait(Some(Duration::from_secs(1))).unwrap(),
            Wake::Ready(_)
        ));
        assert_eq!(sub.latest().unwrap(), Some(msg(3)));
    }

    #[test]
    fn idle_waiter_uses_no_cpu_and_wakes_on_data() {
        let run = RunId::generate();
        let n = node(run, "fit");
        let cfg = ServiceConfig::default();
        let sub = n.frame_subscriber("capture", "frames", &cfg).unwrap();
        let state = n.subscriber::<TestState>("tracker", "state", &cfg).unwrap();
        let waiter = Waiter::new().unwrap();
        let _w1 = waiter.watch(&sub).unwrap();
        let _w2 = waiter.watch(&state).unwrap();
        let _w3 = waiter.watch_shutdown(&n).unwrap();
        assert!(matches!(waiter.wait(None).unwrap(), Wake::Ready(_)));
        assert!(sub.receive().unwrap().is_none());
        assert!(state.receive().unwrap().is_none());

        let cpu0 = thread_cpu();
        let t0 = Instant::now();
        let wake = waiter
            .wait_until(Some(t0 + Duration::from_secs(2)))
            .unwrap();
        let (elapsed, cpu) = (t0.elapsed(), thread_cpu() - cpu0);
        assert_eq!(wake, Wake::Deadline);
        assert!(elapsed >= Duration::from_secs(2));
        eprintln!("idle wait: {cpu:?} CPU over {elapsed:?}");
        assert!(
            cpu.as_secs_f64() < 0.01 * elapsed.as_secs_f64(),
            "idle wait used {cpu:?} CPU over {elapsed:?}"
        );

        // Another thread (its own node, as another process would) publishes after 100 ms.
        let producer = std::thread::spawn(move || {
            let n = IpcNode::new(run, "capture", 16).unwrap();
            let publ = n.frame_publisher("frames", &cfg, 16).unwrap();
            std::thread::sleep(Duration::from_millis(100));
            publ.loan(16)
                .unwrap()
                .zeroed()
                .send(FrameMeta::packed(4, 4, PixelFormat::Gray8))
                .unwrap();
            std::thread::sleep(Duration::from_millis(300));
        });
        let t0 = Instant::now();
        let mut got = false;
        while !got && t0.elapsed() < Duration::from_secs(5) {
            match waiter.wait(Some(Duration::from_secs(5))).unwrap() {
                Wake::Ready(r) => {
                    if r.contains(&sub) {
                        got = sub.receive().unwrap().is_some();
                    }
                    while state.receive().unwrap().is_some() {}
                }
                other => panic!("{other:?}"),
            }
        }
        assert!(got, "no frame within 5 s");
        producer.join().unwrap();
    }

    #[test]
    fn shutdown_request_wakes_waiters() {
        let run = RunId::generate();
        let n = node(run, "sink");
        let sub = n
            .subscriber::<TestState>("tracker", "state", &ServiceConfig::default())
            .unwrap();
        let waiter = Waiter::new().unwrap();
        let _w = waiter.watch(&sub).unwrap();
        let _s = waiter.watch_shutdown(&n).unwrap();
        let _ = waiter.wait(None).unwrap(); // initial readiness
        let t = std::thread::spawn(move || {
            let other = IpcNode::new(run, "orchestrator", 16).unwrap();
            std::thread::sleep(Duration::from_millis(100));
            other.request_shutdown().unwrap();
        });
        assert_eq!(
            waiter.wait(Some(Duration::from_secs(5))).unwrap(),
            Wake::Shutdown(ShutdownReason::Requested)
        );
        // Latched.
        assert_eq!(
            waiter.wait(Some(Duration::ZERO)).unwrap(),
            Wake::Shutdown(ShutdownReason::Requested)
        );
        t.join().unwrap();
    }

    #[test]
    fn limits_are_honoured() {
        let run = RunId::generate();
        let n = node(run, "capture");
        let cfg = ServiceConfig {
            max_publishers: 2,
            ..ServiceConfig::default()
        };
        let _p1 = n.frame_publisher("frames", &cfg, 16).unwrap();
        let _p2 = n.frame_publisher("frames", &cfg, 16).unwrap();
        let err = n.frame_publisher("frames", &cfg, 16).unwrap_err();
        let text = err.to_string();
        assert!(
            matches!(
                err,
                IpcError::Port {
                    port: "publisher",
                    ..
                }
            ),
            "{text}"
        );
        assert!(text.contains("max_publishers=2"), "{text}");
        assert!(text.contains(&service_name(run, "capture", "frames").unwrap()));

        // Loans: max_loans = 1 allows one outstanding sample.
        let one = ServiceConfig {
            max_loans: 1,
            ..ServiceConfig::default()
        };
        let p = n.frame_publisher("loans", &one, 16).unwrap();
        let held = p.loan(16).unwrap();
        let err = p.loan(16).unwrap_err();
        assert!(matches!(err, IpcError::Loan { .. }), "{err}");
        drop(held);
        assert!(p.loan(16).is_ok());

        // Subscribers.
        let two = ServiceConfig {
            max_subscribers: 2,
            ..ServiceConfig::default()
        };
        let _s1 = n.subscriber::<TestState>("capture", "subs", &two).unwrap();
        let _s2 = n.subscriber::<TestState>("capture", "subs", &two).unwrap();
        let err = n
            .subscriber::<TestState>("capture", "subs", &two)
            .unwrap_err();
        assert!(err.to_string().contains("max_subscribers=2"), "{err}");
    }

    fn isolated_config(tag: &str) -> Config {
        let mut config = default_config();
        config.global.prefix = FileName::new(tag.as_bytes()).expect("prefix");
        config
    }

    /// Not a test by itself: the child process of `dead_nodes_are_cleaned_after_sigkill`.
    #[test]
    #[ignore = "child process helper, run by dead_nodes_are_cleaned_after_sigkill"]
    fn sigkill_child() {
        let Ok(arg) = std::env::var(CHILD_ENV) else {
            return;
        };
        let (run, prefix) = arg.split_once(':').expect("run:prefix");
        let run: RunId = run.parse().unwrap();
        let n = IpcNode::with_config(run, "capture", 4, &isolated_config(prefix)).unwrap();
        let cfg = ServiceConfig {
            max_publishers: 1,
            ..ServiceConfig::default()
        };
        let publ = n.frame_publisher("frames", &cfg, 16).unwrap();
        publ.loan(16)
            .unwrap()
            .zeroed()
            .send(FrameMeta::packed(4, 4, PixelFormat::Gray8))
            .unwrap();
        println!("READY");
        use std::io::Write;
        std::io::stdout().flush().unwrap();
        std::thread::sleep(Duration::from_secs(60));
    }

    /// Starts `sigkill_child` for `run` under `prefix`, waits until it is ready and kills
    /// it with SIGKILL.
    fn killed_child(run: RunId, prefix: &str) {
        let mut child = Command::new(std::env::current_exe().unwrap())
            .args([
                "--exact",
                "pipeline::ipc::tests::sigkill_child",
                "--ignored",
                "--nocapture",
                "--test-threads=1",
            ])
            .env(CHILD_ENV, format!("{run}:{prefix}"))
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
        let ready = lines.any(|l| l.map(|l| l.trim_end().ends_with("READY")).unwrap_or(false));
        assert!(ready, "child never became ready");
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
    }

    /// Removes the 16-byte global-management file iceoryx2 keeps per prefix.
    fn remove_prefix_files(prefix: &str) {
        if let Ok(dir) = std::fs::read_dir("/dev/shm") {
            for entry in dir.flatten() {
                if entry.file_name().to_string_lossy().starts_with(prefix) {
                    let _ = std::fs::remove_file(entry.path());
                }
            }
        }
    }

    #[test]
    fn a_node_killed_while_creating_a_tag_is_cleaned_too() {
        use std::os::unix::fs::OpenOptionsExt;
        let run = RunId::generate();
        let prefix = format!("ftu{:08x}", run.0 as u32);
        killed_child(run, &prefix);
        let config = isolated_config(&prefix);
        // What a SIGKILL between creating a tag and finalising it leaves: an empty tag
        // file with its owner-write bit (iceoryx2 lists only finalised, read-only tags,
        // so its own clean-up of this node fails with InternalError, every time).
        let mut ids = Vec::new();
        Node::<ipc::Service>::list(&config, |state| {
            if let NodeState::Dead(v) = state {
                ids.push(iceoryx2::node::NodeView::id(&v).value());
            }
            CallbackProgression::Continue
        })
        .unwrap();
        assert_eq!(ids.len(), 1, "the killed child's node");
        let dir =
            std::path::Path::new(&config.global.node_dir().to_string()).join(ids[0].to_string());
        let tag = dir.join(format!(
            "{prefix}0123456789abcdef0123456789abcdef01234567.service_tag"
        ));
        std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .open(&tag)
            .unwrap();
        let n = IpcNode::with_config(run, "capture", 4, &config).unwrap();
        let report = n.startup_cleanup();
        assert_eq!((report.removed, report.failed), (1, 0), "{report:?}");
        assert!(!dir.exists(), "{} is gone", dir.display());
        drop(n);
        remove_prefix_files(&prefix);
    }

    #[test]
    fn dead_nodes_are_cleaned_after_sigkill() {
        let run = RunId::generate();
        let prefix = format!("ftk{:08x}", run.0 as u32);
        killed_child(run, &prefix);

        let config = isolated_config(&prefix);
        let n = IpcNode::with_config(run, "capture", 4, &config).unwrap();
        let report = n.startup_cleanup();
        assert_eq!(report.removed, 1, "{report:?}");
        assert_eq!(report.failed, 0, "{report:?}");
        // The dead publisher's slot is free again: max_publishers = 1 accepts a new one.
        let cfg = ServiceConfig {
            max_publishers: 1,
            ..ServiceConfig::default()
        };
        n.frame_publisher("frames", &cfg, 16)
            .expect("the restarted stage can publish again");
        assert_eq!(n.cleanup_dead_nodes().unwrap().removed, 0);
        drop(n);
        remove_prefix_files(&prefix);
    }
}
