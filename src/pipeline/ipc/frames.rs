//! Frames over iceoryx2: a `[u8]` slice service whose user header is a [`FrameHeader`],
//! written once into a loaned sample ([`FramePublisher`]) and read in place, its header
//! checked on receipt ([`FrameSubscriber`], [`validate_frame`]).

use super::*;

/// Largest accepted frame side in pixels (as `pipeline::messages::MAX_FRAME_SIDE`).
pub const MAX_FRAME_SIDE: u32 = 16384;

/// Pixel layouts a frame may carry ([`FrameHeader::format`] codes: 1 gray, 3 BGR, the
/// wire codes of `pipeline::messages`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[repr(u32)]
pub enum PixelFormat {
    /// One byte per pixel.
    Gray8 = 1,
    /// Three bytes per pixel, blue first (OpenCV's order).
    Bgr8 = 3,
}

impl PixelFormat {
    /// Bytes per pixel.
    pub fn channels(self) -> u32 {
        match self {
            PixelFormat::Gray8 => 1,
            PixelFormat::Bgr8 => 3,
        }
    }

    /// The header code.
    pub fn code(self) -> u32 {
        self as u32
    }

    /// The format of a header code, if known.
    pub fn from_code(code: u32) -> Option<Self> {
        match code {
            1 => Some(PixelFormat::Gray8),
            3 => Some(PixelFormat::Bgr8),
            _ => None,
        }
    }
}

/// The iceoryx2 user header of every frame sample ([`crate::pipeline::messages::FrameHeader`]).
/// Written by [`FramePublisher`], checked by every receiver ([`validate_frame`]): never
/// trusted.
pub use crate::pipeline::messages::FrameHeader;

/// Why a received frame was rejected (or an outgoing one refused).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FrameRejection {
    /// The header's run id is not this run's.
    #[error("run id {got:016x} is not this run's {expected:016x}")]
    RunIdMismatch {
        /// This run.
        expected: u64,
        /// In the header.
        got: u64,
    },
    /// `payload_len` differs from the slice length.
    #[error("payload_len {header} differs from the sample's {actual} bytes")]
    PayloadLenMismatch {
        /// In the header.
        header: u64,
        /// Actual slice length.
        actual: u64,
    },
    /// Unknown pixel format code.
    #[error("unknown pixel format code {0}")]
    UnknownFormat(u32),
    /// Zero width or height, or a side above [`MAX_FRAME_SIDE`].
    #[error("frame size {width}x{height} is outside 1..={MAX_FRAME_SIDE}")]
    BadSize {
        /// Width.
        width: u32,
        /// Height.
        height: u32,
    },
    /// A row does not fit in the stride.
    #[error("stride {stride} is below width {width} x {channels} channels")]
    StrideTooSmall {
        /// Stride.
        stride: u32,
        /// Width.
        width: u32,
        /// Channels.
        channels: u32,
    },
    /// The pixels would extend past the payload.
    #[error("{width}x{height} with stride {stride} needs {needed} bytes but the payload has {payload_len}")]
    TooShort {
        /// Width.
        width: u32,
        /// Height.
        height: u32,
        /// Stride.
        stride: u32,
        /// Bytes needed, `stride*(height-1) + width*channels`.
        needed: u64,
        /// Payload length.
        payload_len: u64,
    },
}

/// Checks a frame header against its slice length and the expected run; returns the
/// format. Never panics, whatever the header holds.
pub fn validate_frame(
    header: &FrameHeader,
    slice_len: usize,
    run: RunId,
) -> Result<PixelFormat, FrameRejection> {
    if header.run_id != run.0 {
        return Err(FrameRejection::RunIdMismatch {
            expected: run.0,
            got: header.run_id,
        });
    }
    let actual = slice_len as u64;
    if header.payload_len != actual {
        return Err(FrameRejection::PayloadLenMismatch {
            header: header.payload_len,
            actual,
        });
    }
    let format = PixelFormat::from_code(header.format)
        .ok_or(FrameRejection::UnknownFormat(header.format))?;
    let (w, h, stride) = (header.width, header.height, header.stride);
    if w == 0 || h == 0 || w > MAX_FRAME_SIDE || h > MAX_FRAME_SIDE {
        return Err(FrameRejection::BadSize {
            width: w,
            height: h,
        });
    }
    let channels = format.channels();
    let row = u64::from(w) * u64::from(channels);
    if u64::from(stride) < row {
        return Err(FrameRejection::StrideTooSmall {
            stride,
            width: w,
            channels,
        });
    }
    // u32*u32 + u32*u32 fits in u64: no overflow possible.
    let needed = u64::from(stride) * u64::from(h - 1) + row;
    if needed > header.payload_len {
        return Err(FrameRejection::TooShort {
            width: w,
            height: h,
            stride,
            needed,
            payload_len: header.payload_len,
        });
    }
    Ok(format)
}

/// What the producer tells about a frame when sending it; run id, sequence number and
/// payload length are filled in by [`FramePublisher`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct FrameMeta {
    /// Capture time, `CLOCK_MONOTONIC` nanoseconds ([`monotonic_ns`]).
    pub t_capture_ns: u64,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Bytes from one row to the next.
    pub stride: u32,
    /// Pixel layout.
    pub format: PixelFormat,
}

impl FrameMeta {
    /// Tightly packed rows (`stride = width * channels`), captured now.
    pub fn packed(width: u32, height: u32, format: PixelFormat) -> Self {
        FrameMeta {
            t_capture_ns: monotonic_ns(),
            width,
            height,
            stride: width.saturating_mul(format.channels()),
            format,
        }
    }

    /// Payload bytes of a packed frame of this geometry (`stride * height`).
    pub fn len(&self) -> usize {
        self.stride as usize * self.height as usize
    }

    /// Whether the frame has no bytes.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Publishes frames of one output port; see [`IpcNode::frame_publisher`].
pub struct FramePublisher {
    pub(super) service: String,
    pub(super) run: RunId,
    pub(super) publisher: RawPublisher<ipc::Service, [u8], FrameHeader>,
    pub(super) notifier: Notifier<ipc::Service>,
    pub(super) seq: Cell<u64>,
    pub(super) cfg: ServiceConfig,
}

impl fmt::Debug for FramePublisher {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("FramePublisher")
            .field("service", &self.service)
            .field("seq", &self.seq.get())
            .finish_non_exhaustive()
    }
}

impl FramePublisher {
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

    /// The sequence number the next frame gets (0 at creation).
    pub fn next_seq(&self) -> u64 {
        self.seq.get()
    }

    /// Numbers the next frame `seq` (a restarted capture resumes at the first frame the
    /// run has not finished; a frame sent again keeps its number). Later frames count on
    /// from it.
    pub fn set_next_seq(&self, seq: u64) {
        self.seq.set(seq);
    }

    /// Loans `len` bytes of shared memory for the next frame. Write them once (decode
    /// straight into them), then [`FrameSampleMut::send`].
    pub fn loan(&self, len: usize) -> Result<FrameLoan<'_>, IpcError> {
        let sample = self.publisher.loan_slice_uninit(len).map_err(|e| {
            let reason = format!("{e:?}");
            IpcError::Loan {
                service: self.service.clone(),
                len,
                hint: hint_for(&reason, &self.cfg),
                reason,
            }
        })?;
        Ok(FrameLoan {
            publisher: self,
            sample,
        })
    }

    fn send_sample(
        &self,
        mut sample: SampleMut<ipc::Service, [u8], FrameHeader>,
        meta: FrameMeta,
    ) -> Result<u64, IpcError> {
        let seq = self.seq.get();
        let header = FrameHeader {
            run_id: self.run.0,
            seq,
            t_capture_ns: meta.t_capture_ns,
            width: meta.width,
            height: meta.height,
            stride: meta.stride,
            format: meta.format.code(),
            payload_len: sample.payload().len() as u64,
        };
        validate_frame(&header, sample.payload().len(), self.run).map_err(|rejection| {
            IpcError::InvalidFrame {
                service: self.service.clone(),
                rejection,
            }
        })?;
        *sample.user_header_mut() = header;
        sample.send().map_err(|e| IpcError::Send {
            service: self.service.clone(),
            reason: format!("{e:?}"),
        })?;
        self.seq.set(seq + 1);
        self.notify()?;
        Ok(seq)
    }

    fn notify(&self) -> Result<(), IpcError> {
        self.notifier
            .notify()
            .map(|_| ())
            .map_err(|e| IpcError::Notify {
                service: self.service.clone(),
                reason: format!("{e:?}"),
            })
    }
}

/// A loaned, not yet written frame sample in shared memory.
pub struct FrameLoan<'p> {
    publisher: &'p FramePublisher,
    pub(super) sample: SampleMutUninit<ipc::Service, [MaybeUninit<u8>], FrameHeader>,
}

impl fmt::Debug for FrameLoan<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("FrameLoan")
            .field("service", &self.publisher.service)
            .field("len", &self.len())
            .finish()
    }
}

impl<'p> FrameLoan<'p> {
    /// Payload length in bytes.
    pub fn len(&self) -> usize {
        self.sample.payload().len()
    }

    /// Whether the payload is empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The uninitialised payload, to be written in place.
    pub fn payload_mut(&mut self) -> &mut [MaybeUninit<u8>] {
        self.sample.payload_mut()
    }

    /// Start of the payload, for decoders that write through a raw pointer (e.g. an
    /// OpenCV `Mat` over external data); then [`FrameLoan::assume_init`].
    pub fn as_mut_ptr(&mut self) -> *mut u8 {
        self.sample.payload_mut().as_mut_ptr().cast()
    }

    /// Copies `bytes` into the sample (one memcpy; for producers that cannot write in
    /// place). Fails when the lengths differ.
    pub fn write_from_slice(self, bytes: &[u8]) -> Result<FrameSampleMut<'p>, IpcError> {
        if bytes.len() != self.len() {
            return Err(IpcError::LengthMismatch {
                service: self.publisher.service.clone(),
                expected: self.len(),
                got: bytes.len(),
            });
        }
        Ok(FrameSampleMut {
            publisher: self.publisher,
            sample: self.sample.write_from_slice(bytes),
        })
    }

    /// Zero-fills the sample, then it is writable as `&mut [u8]`.
    pub fn zeroed(self) -> FrameSampleMut<'p> {
        FrameSampleMut {
            publisher: self.publisher,
            sample: self.sample.write_from_fn(|_| 0u8),
        }
    }

    /// Declares the payload written.
    ///
    /// # Safety
    ///
    /// Every byte of the payload must have been written (through [`FrameLoan::payload_mut`]
    /// or [`FrameLoan::as_mut_ptr`]).
    pub unsafe fn assume_init(self) -> FrameSampleMut<'p> {
        FrameSampleMut {
            publisher: self.publisher,
            // SAFETY: the caller guarantees that every payload byte is initialised, which is
            // the contract of iceoryx2's `assume_init`.
            sample: unsafe { self.sample.assume_init() },
        }
    }
}

/// A written frame sample, ready to send.
pub struct FrameSampleMut<'p> {
    publisher: &'p FramePublisher,
    pub(super) sample: SampleMut<ipc::Service, [u8], FrameHeader>,
}

impl fmt::Debug for FrameSampleMut<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("FrameSampleMut")
            .field("service", &self.publisher.service)
            .field("len", &self.sample.payload().len())
            .finish()
    }
}

impl FrameSampleMut<'_> {
    /// The payload.
    pub fn payload(&self) -> &[u8] {
        self.sample.payload()
    }

    /// The payload, writable.
    pub fn payload_mut(&mut self) -> &mut [u8] {
        self.sample.payload_mut()
    }

    /// Validates `meta` against the payload, writes the header and sends the sample to
    /// every subscriber, then wakes them. Returns the frame's sequence number.
    pub fn send(self, meta: FrameMeta) -> Result<u64, IpcError> {
        self.publisher.send_sample(self.sample, meta)
    }
}

/// Identifies one watched input of a [`Waiter`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct InputId(u64);

impl InputId {
    pub(super) fn next() -> Self {
        static NEXT: AtomicU64 = AtomicU64::new(1);
        InputId(NEXT.fetch_add(1, Ordering::Relaxed))
    }
}

/// Receives the frames of one service; see [`IpcNode::frame_subscriber`].
pub struct FrameSubscriber {
    pub(super) service: String,
    pub(super) run: RunId,
    pub(super) subscriber: RawSubscriber<ipc::Service, [u8], FrameHeader>,
    pub(super) listener: Listener<ipc::Service>,
    pub(super) input: InputId,
    pub(super) rejected: Cell<u64>,
    pub(super) last_rejection: RefCell<Option<FrameRejection>>,
}

impl fmt::Debug for FrameSubscriber {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("FrameSubscriber")
            .field("service", &self.service)
            .field("rejected", &self.rejected.get())
            .finish_non_exhaustive()
    }
}

impl FrameSubscriber {
    /// The service name.
    pub fn service(&self) -> &str {
        &self.service
    }

    /// The next valid frame, or `None` when none is queued. Invalid frames are dropped and
    /// counted ([`FrameSubscriber::rejected`]). Receive until `None` after a wake-up: the
    /// event is consumed only then.
    pub fn receive(&self) -> Result<Option<Frame>, IpcError> {
        receive_draining(&self.listener, &self.service, || loop {
            let Some(sample) = self
                .subscriber
                .receive()
                .map_err(|e| receive_error(&self.service, e))?
            else {
                return Ok(None);
            };
            match validate_frame(sample.user_header(), sample.payload().len(), self.run) {
                Ok(format) => return Ok(Some(Frame { sample, format })),
                Err(rejection) => {
                    self.rejected.set(self.rejected.get() + 1);
                    *self.last_rejection.borrow_mut() = Some(rejection);
                }
            }
        })
    }

    /// Whether a frame is queued, without taking it or consuming its notification (a
    /// look at the shared memory, for a bounded spin before parking).
    pub fn has_samples(&self) -> Result<bool, IpcError> {
        self.subscriber
            .has_samples()
            .map_err(|e| receive_error(&self.service, e))
    }

    /// The newest valid queued frame, dropping older ones (`None` when none is queued).
    pub fn latest(&self) -> Result<Option<Frame>, IpcError> {
        let mut last = None;
        while let Some(f) = self.receive()? {
            last = Some(f);
        }
        Ok(last)
    }

    /// Frames rejected so far.
    pub fn rejected(&self) -> u64 {
        self.rejected.get()
    }

    /// Why the last frame was rejected.
    pub fn last_rejection(&self) -> Option<FrameRejection> {
        self.last_rejection.borrow().clone()
    }
}

/// The next item `take` finds (`None`: nothing queued). When nothing is queued, the
/// pending notifications are consumed and `take` looks once more: a sample sent after
/// the drain comes with a new notification, so no wake-up is lost.
pub(super) fn receive_draining<T>(
    listener: &Listener<ipc::Service>,
    service: &str,
    mut take: impl FnMut() -> Result<Option<T>, IpcError>,
) -> Result<Option<T>, IpcError> {
    if let Some(v) = take()? {
        return Ok(Some(v));
    }
    drain(listener, service)?;
    take()
}

pub(super) fn drain(listener: &Listener<ipc::Service>, service: &str) -> Result<(), IpcError> {
    listener
        .try_wait(|_| {})
        .map(|_| ())
        .map_err(|e| receive_error(service, e))
}

/// A received, validated frame: a borrowed view of the shared memory (no copy). Dropping
/// it returns the memory to the publisher.
pub struct Frame {
    pub(super) sample: Sample<ipc::Service, [u8], FrameHeader>,
    pub(super) format: PixelFormat,
}

impl fmt::Debug for Frame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Frame")
            .field("header", self.header())
            .finish_non_exhaustive()
    }
}

impl Frame {
    /// The (validated) header.
    pub fn header(&self) -> &FrameHeader {
        self.sample.user_header()
    }

    /// The pixels, in shared memory.
    pub fn bytes(&self) -> &[u8] {
        self.sample.payload()
    }

    /// The pixel format.
    pub fn format(&self) -> PixelFormat {
        self.format
    }

    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.header().width
    }

    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.header().height
    }

    /// Bytes from one row to the next.
    pub fn stride(&self) -> u32 {
        self.header().stride
    }

    /// Sequence number.
    pub fn seq(&self) -> u64 {
        self.header().seq
    }

    /// Row `y` (`width * channels` bytes), `None` past the last row.
    pub fn row(&self, y: u32) -> Option<&[u8]> {
        if y >= self.height() {
            return None;
        }
        let start = y as usize * self.stride() as usize;
        let len = self.width() as usize * self.format.channels() as usize;
        self.bytes().get(start..start + len)
    }
}
