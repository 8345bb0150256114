//! The capture stage's logic ([`Capture`]): a video decoded into gray frames with
//! sequence numbers and capture timestamps, independent of the transport.

use super::*;

/// How the capture stage paces frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pacing {
    /// The next frame as soon as the pipeline takes it.
    AsFastAsPossible,
    /// At the file's frame rate (frames are never dropped in process).
    Realtime,
}

/// The capture stage: decodes a video into gray frames with sequence numbers and
/// capture timestamps.
#[derive(Debug)]
pub struct Capture {
    reader: VideoReader,
    run_id: u64,
    seq: u64,
    max_frames: Option<u64>,
    pacing: Pacing,
    start: Option<Instant>,
    preloaded: Option<std::collections::VecDeque<Frame>>,
}

impl Capture {
    /// Opens `input`; at most `max_frames` frames (frame 0 included) will be produced.
    pub fn open(
        input: &Path,
        run_id: u64,
        max_frames: Option<u64>,
        pacing: Pacing,
    ) -> Result<Self, StageError> {
        Self::open_sized(input, run_id, max_frames, pacing, None)
    }

    /// [`Capture::open`]; a camera (`/dev/videoN`) is asked for `size` (width, height,
    /// fps) when given.
    pub fn open_sized(
        input: &Path,
        run_id: u64,
        max_frames: Option<u64>,
        pacing: Pacing,
        size: Option<(usize, usize, f64)>,
    ) -> Result<Self, StageError> {
        let reader = match crate::video::camera_index(&input.display().to_string()) {
            Some(i) => VideoReader::open_camera(input, i, size)?,
            None => VideoReader::open(input)?,
        };
        Ok(Self {
            reader,
            run_id,
            seq: 0,
            max_frames,
            pacing,
            start: None,
            preloaded: None,
        })
    }

    /// Decodes every frame (up to `max_frames`) now, so that [`Capture::next_frame`]
    /// then hands them out without decoding: benchmarks time the pipeline, not the
    /// decoder. Capture times are taken when a frame is handed out. Returns the count.
    pub fn preload(&mut self) -> Result<usize, StageError> {
        let mut frames = std::collections::VecDeque::new();
        while self.max_frames.is_none_or(|m| (frames.len() as u64) < m) {
            match self.reader.read_gray()? {
                Some(f) => frames.push_back(f),
                None => break,
            }
        }
        let n = frames.len();
        self.preloaded = Some(frames);
        Ok(n)
    }

    /// The next frame, `None` at the end of the input (or after `max_frames`).
    pub fn next_frame(&mut self) -> Result<Option<FrameRef>, StageError> {
        if self.max_frames.is_some_and(|m| self.seq >= m) {
            return Ok(None);
        }
        if self.pacing == Pacing::Realtime {
            let fps = self.reader.info().fps;
            let start = *self.start.get_or_insert_with(Instant::now);
            if fps > 0.0 {
                let due = start + Duration::from_secs_f64(self.seq as f64 / fps);
                if let Some(wait) = due.checked_duration_since(Instant::now()) {
                    std::thread::sleep(wait);
                }
            }
        }
        let next = match self.preloaded.as_mut() {
            Some(frames) => frames.pop_front(),
            None => self.reader.read_gray()?,
        };
        let Some(frame) = next else {
            return Ok(None);
        };
        let f = FrameRef::new(
            self.run_id,
            self.seq,
            crate::pipeline::messages::monotonic_ns(),
            frame,
        );
        self.seq += 1;
        Ok(Some(f))
    }

    /// Skips the first `n` frames (a restarted capture resumes where the run is): a file
    /// is decoded up to frame `n`, so the frames that follow are exactly the ones the
    /// first process would have sent; a camera is live, its next frame becomes frame `n`.
    /// Returns the frames skipped (fewer when the input ends first).
    pub fn skip(&mut self, n: u64) -> Result<u64, StageError> {
        if self.reader.is_camera() {
            self.seq = n;
            return Ok(n);
        }
        while self.seq < n {
            if self.reader.read_gray()?.is_none() {
                break;
            }
            self.seq += 1;
        }
        Ok(self.seq)
    }

    /// The run the frames belong to.
    pub fn run_id(&self) -> u64 {
        self.run_id
    }

    /// Whether [`Capture::preload`] was called.
    pub fn is_preloaded(&self) -> bool {
        self.preloaded.is_some()
    }

    /// Frames produced so far.
    pub fn frames(&self) -> u64 {
        self.seq
    }
}
