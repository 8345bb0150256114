//! Fixed-size typed messages over iceoryx2: [`Publisher`] / [`Subscriber`] for any
//! `#[repr(C)]` `ZeroCopySend + Copy` type, each paired with an event service.

use super::*;

/// A fixed-size message for [`Publisher`] / [`Subscriber`]: `#[repr(C)]`, no pointers,
/// `#[derive(ZeroCopySend)]` (ideally with a stable `#[type_name(..)]`).
pub trait Message: ZeroCopySend + Copy + fmt::Debug + 'static {}

impl<T: ZeroCopySend + Copy + fmt::Debug + 'static> Message for T {}

/// Publishes fixed-size messages of one output port; see [`IpcNode::publisher`].
pub struct Publisher<T: Message> {
    pub(super) service: String,
    pub(super) publisher: RawPublisher<ipc::Service, T, ()>,
    pub(super) notifier: Notifier<ipc::Service>,
    /// The last `keep` messages sent, for [`Publisher::resend`].
    pub(super) kept: RefCell<std::collections::VecDeque<T>>,
    pub(super) keep: Cell<usize>,
}

impl<T: Message> fmt::Debug for Publisher<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Publisher")
            .field("service", &self.service)
            .finish_non_exhaustive()
    }
}

impl<T: Message> Publisher<T> {
    /// The service name.
    pub fn service(&self) -> &str {
        &self.service
    }

    /// Connects subscribers that appeared since the last send and hands them the
    /// history. iceoryx2 does this only on the publisher side, at each send or here: a
    /// publisher that goes quiet should call it when it wakes up (e.g. on a deadline).
    pub fn update_connections(&self) -> Result<(), IpcError> {
        self.publisher
            .update_connections()
            .map_err(|e| IpcError::Send {
                service: self.service.clone(),
                reason: format!("{e:?}"),
            })
    }

    /// Keeps the last `n` messages sent, to send them again with [`Publisher::resend`]
    /// (0, the default: none).
    pub fn keep_last(&self, n: usize) {
        self.keep.set(n);
        let mut kept = self.kept.borrow_mut();
        while kept.len() > n {
            kept.pop_front();
        }
    }

    /// Sends the kept messages again, oldest first (after a peer restarted: the dead
    /// process may have taken them without answering); returns how many. Receivers drop
    /// what they already had.
    pub fn resend(&self) -> Result<usize, IpcError> {
        self.update_connections()?;
        let kept: Vec<T> = self.kept.borrow().iter().copied().collect();
        for v in &kept {
            self.send_only(*v)?;
        }
        Ok(kept.len())
    }

    /// Sends `value` to every subscriber, then wakes them.
    pub fn send(&self, value: T) -> Result<(), IpcError> {
        let keep = self.keep.get();
        if keep > 0 {
            let mut kept = self.kept.borrow_mut();
            if kept.len() == keep {
                kept.pop_front();
            }
            kept.push_back(value);
        }
        self.send_only(value)
    }

    fn send_only(&self, value: T) -> Result<(), IpcError> {
        self.publisher
            .send_copy(value)
            .map_err(|e| IpcError::Send {
                service: self.service.clone(),
                reason: format!("{e:?}"),
            })?;
        self.notifier
            .notify()
            .map(|_| ())
            .map_err(|e| IpcError::Notify {
                service: self.service.clone(),
                reason: format!("{e:?}"),
            })
    }
}

/// Receives the fixed-size messages of one service; see [`IpcNode::subscriber`].
pub struct Subscriber<T: Message> {
    pub(super) service: String,
    pub(super) subscriber: RawSubscriber<ipc::Service, T, ()>,
    pub(super) listener: Listener<ipc::Service>,
    pub(super) input: InputId,
}

impl<T: Message> fmt::Debug for Subscriber<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Subscriber")
            .field("service", &self.service)
            .finish_non_exhaustive()
    }
}

impl<T: Message> Subscriber<T> {
    /// The service name.
    pub fn service(&self) -> &str {
        &self.service
    }

    /// The next queued message (copied out), or `None`. Receive until `None` after a
    /// wake-up: the event is consumed only then.
    pub fn receive(&self) -> Result<Option<T>, IpcError> {
        receive_draining(&self.listener, &self.service, || {
            Ok(self
                .subscriber
                .receive()
                .map_err(|e| receive_error(&self.service, e))?
                .map(|s| *s.payload()))
        })
    }

    /// Whether a message is queued, without taking it or consuming its notification (a
    /// look at the shared memory, for a bounded spin before parking).
    pub fn has_samples(&self) -> Result<bool, IpcError> {
        self.subscriber
            .has_samples()
            .map_err(|e| receive_error(&self.service, e))
    }

    /// The newest queued message, dropping older ones.
    pub fn latest(&self) -> Result<Option<T>, IpcError> {
        let mut last = None;
        while let Some(v) = self.receive()? {
            last = Some(v);
        }
        Ok(last)
    }
}
