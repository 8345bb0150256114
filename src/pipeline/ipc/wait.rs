//! Waiting on inputs: [`Waiter`], an iceoryx2 `WaitSet` over the watched inputs, the
//! run's shutdown and recovery events and a deadline.

use super::*;

/// An input a [`Waiter`] can watch: a subscriber with its paired event listener.
pub trait Waitable {
    /// The listener of the paired event service.
    fn listener(&self) -> &Listener<ipc::Service>;
    /// The id reported in [`Ready`].
    fn input_id(&self) -> InputId;
}

impl Waitable for FrameSubscriber {
    fn listener(&self) -> &Listener<ipc::Service> {
        &self.listener
    }
    fn input_id(&self) -> InputId {
        self.input
    }
}

impl<T: Message> Waitable for Subscriber<T> {
    fn listener(&self) -> &Listener<ipc::Service> {
        &self.listener
    }
    fn input_id(&self) -> InputId {
        self.input
    }
}

/// Why a [`Waiter`] reports shutdown. Once seen, every later wait reports it again.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ShutdownReason {
    /// [`IpcNode::request_shutdown`] was called somewhere in the run.
    Requested,
    /// SIGTERM.
    Terminate,
    /// SIGINT, or another signal interrupted the wait.
    Interrupt,
}

/// The inputs that have data (or pending notifications) after a wake-up.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Ready(Vec<InputId>);

impl Ready {
    /// Whether `input` is among them.
    pub fn contains<W: Waitable>(&self, input: &W) -> bool {
        self.0.contains(&input.input_id())
    }

    /// Their ids.
    pub fn ids(&self) -> &[InputId] {
        &self.0
    }
}

/// What ended a [`Waiter::wait_until`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Wake {
    /// Some inputs have data: receive from each until `None`.
    Ready(Ready),
    /// The deadline passed with nothing to do.
    Deadline,
    /// The run is shutting down.
    Shutdown(ShutdownReason),
    /// A restarted stage rejoined the run ([`IpcNode::request_recovery`]): consume it
    /// with [`IpcNode::take_recovery`] and send the last messages again.
    Recovery,
}

#[derive(Debug, Clone, Copy)]
pub(super) enum Slot {
    Input(InputId),
    Shutdown,
    Recovery,
}

/// Sleeps until any watched input has data, a deadline passes or shutdown is requested
/// (iceoryx2 `WaitSet`; no polling).
///
/// Attach inputs with [`Waiter::watch`] (keep the returned [`Watch`] alive), then loop
/// on [`Waiter::wait_until`]; after [`Wake::Ready`], receive from each ready input until
/// it returns `None`.
pub struct Waiter {
    pub(super) waitset: WaitSet<ipc::Service>,
    pub(super) slots: RefCell<HashMap<WaitSetAttachmentId<ipc::Service>, Slot>>,
    pub(super) fresh: RefCell<Vec<InputId>>,
    pub(super) shutdown: Cell<Option<ShutdownReason>>,
}

impl fmt::Debug for Waiter {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Waiter")
            .field("attachments", &self.slots.borrow().len())
            .field("shutdown", &self.shutdown.get())
            .finish_non_exhaustive()
    }
}

/// Keeps an input attached to its [`Waiter`]; dropping it detaches the input.
pub struct Watch<'w, 'a> {
    pub(super) waiter: &'w Waiter,
    pub(super) id: WaitSetAttachmentId<ipc::Service>,
    pub(super) _guard: WaitSetGuard<'w, 'a, ipc::Service>,
}

impl fmt::Debug for Watch<'_, '_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Watch").field("id", &self.id).finish()
    }
}

impl Drop for Watch<'_, '_> {
    fn drop(&mut self) {
        self.waiter.slots.borrow_mut().remove(&self.id);
    }
}

impl Waiter {
    /// An empty waiter. SIGINT/SIGTERM end its waits ([`ShutdownReason`]).
    pub fn new() -> Result<Self, IpcError> {
        let waitset = WaitSetBuilder::new()
            .create::<ipc::Service>()
            .map_err(|e| IpcError::Wait {
                reason: format!(
                    "cannot create the WaitSet ({e:?}); the process may be out of file descriptors"
                ),
            })?;
        Ok(Waiter {
            waitset,
            slots: RefCell::new(HashMap::new()),
            fresh: RefCell::new(Vec::new()),
            shutdown: Cell::new(None),
        })
    }

    fn attach<'w, 'a>(
        &'w self,
        listener: &'a Listener<ipc::Service>,
        slot: Slot,
    ) -> Result<Watch<'w, 'a>, IpcError> {
        let guard = self
            .waitset
            .attach_notification(listener)
            .map_err(|e| IpcError::Wait {
                reason: format!("cannot attach an input to the WaitSet ({e:?})"),
            })?;
        let id = WaitSetAttachmentId::from_guard(&guard);
        self.slots.borrow_mut().insert(id.clone(), slot);
        Ok(Watch {
            waiter: self,
            id,
            _guard: guard,
        })
    }

    /// Watches `input`. The next wait reports it as ready once, so that samples queued
    /// before the watch (history) are not missed.
    pub fn watch<'w, 'a, W: Waitable>(&'w self, input: &'a W) -> Result<Watch<'w, 'a>, IpcError> {
        let watch = self.attach(input.listener(), Slot::Input(input.input_id()))?;
        self.fresh.borrow_mut().push(input.input_id());
        Ok(watch)
    }

    /// Watches the run's shutdown event ([`IpcNode::request_shutdown`]).
    pub fn watch_shutdown<'w, 'a>(&'w self, node: &'a IpcNode) -> Result<Watch<'w, 'a>, IpcError> {
        self.attach(&node.shutdown_listener, Slot::Shutdown)
    }

    /// Watches the run's recovery event ([`IpcNode::request_recovery`]); a wait then ends
    /// with [`Wake::Recovery`] until [`IpcNode::take_recovery`] consumed it.
    pub fn watch_recovery<'w, 'a>(&'w self, node: &'a IpcNode) -> Result<Watch<'w, 'a>, IpcError> {
        self.attach(&node.recovery_listener, Slot::Recovery)
    }

    /// Waits at most `timeout` (`None`: without limit).
    pub fn wait(&self, timeout: Option<Duration>) -> Result<Wake, IpcError> {
        self.wait_until(timeout.and_then(|t| Instant::now().checked_add(t)))
    }

    /// Waits until an input is ready, `deadline` passes (`None`: never) or shutdown.
    pub fn wait_until(&self, deadline: Option<Instant>) -> Result<Wake, IpcError> {
        if let Some(reason) = self.shutdown.get() {
            return Ok(Wake::Shutdown(reason));
        }
        let fresh = std::mem::take(&mut *self.fresh.borrow_mut());
        if !fresh.is_empty() {
            return Ok(Wake::Ready(Ready(fresh)));
        }
        loop {
            let timeout = match deadline {
                None => Duration::MAX,
                Some(d) => {
                    let now = Instant::now();
                    if now >= d {
                        return Ok(Wake::Deadline);
                    }
                    d - now
                }
            };
            let mut ready = Vec::new();
            let mut shutdown = false;
            let mut recovery = false;
            let result = {
                let slots = self.slots.borrow();
                self.waitset
                    .wait_and_process_once_with_timeout(
                        |id| {
                            match slots.get(&id) {
                                Some(Slot::Input(i)) if !ready.contains(i) => ready.push(*i),
                                Some(Slot::Shutdown) => shutdown = true,
                                Some(Slot::Recovery) => recovery = true,
                                Some(Slot::Input(_)) | None => {}
                            }
                            CallbackProgression::Continue
                        },
                        timeout,
                    )
                    .map_err(|e| IpcError::Wait {
                        reason: format!("{e:?}; attach at least one input (or the shutdown event) before waiting"),
                    })?
            };
            let reason = match result {
                WaitSetRunResult::TerminationRequest => Some(ShutdownReason::Terminate),
                WaitSetRunResult::Interrupt => Some(ShutdownReason::Interrupt),
                WaitSetRunResult::StopRequest | WaitSetRunResult::AllEventsHandled => {
                    shutdown.then_some(ShutdownReason::Requested)
                }
            };
            if let Some(reason) = reason {
                self.shutdown.set(Some(reason));
                return Ok(Wake::Shutdown(reason));
            }
            if !ready.is_empty() {
                return Ok(Wake::Ready(Ready(ready)));
            }
            if recovery {
                return Ok(Wake::Recovery);
            }
        }
    }
}
