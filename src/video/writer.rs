//! Writing video: [`VideoWriter`] encodes frames of any stride with one of the
//! [`Codec`]s, into a partial file renamed into place when it is finished.

use super::*;

/// Video codecs the writer offers (all through OpenCV's FFmpeg backend).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Codec {
    /// FFV1, lossless: frames read back byte for byte. In `.avi` or `.mkv` (not `.mp4`).
    Ffv1,
    /// Motion JPEG, lossy, every frame a JPEG. In `.avi`.
    Mjpg,
    /// MPEG-4 Part 2, lossy and small. In `.mp4`.
    Mp4v,
}

impl Codec {
    /// The codec that suits a file name's extension: `.avi` and `.mkv` give the lossless
    /// [`Codec::Ffv1`], `.mp4`, `.m4v` and `.mov` give [`Codec::Mp4v`]; `None` otherwise.
    pub fn for_path(path: &Path) -> Option<Codec> {
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        match ext.as_str() {
            "avi" | "mkv" => Some(Codec::Ffv1),
            "mp4" | "m4v" | "mov" => Some(Codec::Mp4v),
            _ => None,
        }
    }

    /// The FourCC code OpenCV is given for this codec.
    pub fn fourcc(self) -> [u8; 4] {
        match self {
            Codec::Ffv1 => *b"FFV1",
            Codec::Mjpg => *b"MJPG",
            Codec::Mp4v => *b"mp4v",
        }
    }

    /// Whether every frame reads back exactly as written.
    pub fn is_lossless(self) -> bool {
        matches!(self, Codec::Ffv1)
    }

    /// File extensions this codec is known to work with.
    pub fn extensions(self) -> &'static [&'static str] {
        match self {
            Codec::Ffv1 => &["mkv", "avi"],
            Codec::Mjpg => &["avi", "mkv"],
            Codec::Mp4v => &["mp4", "m4v", "mov", "avi", "mkv"],
        }
    }

    fn fourcc_i32(self) -> i32 {
        i32::from_le_bytes(self.fourcc())
    }
}

impl fmt::Display for Codec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Codec::Ffv1 => "FFV1",
            Codec::Mjpg => "MJPG",
            Codec::Mp4v => "MPEG-4 (mp4v)",
        })
    }
}

/// A video file being encoded frame by frame.
///
/// The stream is always 8-bit colour: gray frames are written as BGR with equal
/// channels (so with [`Codec::Ffv1`] they still read back exactly, as gray or as BGR).
/// Frames go to a partial file beside the output ([`partial_path`]:
/// `.NAME.partial.EXT`), renamed to the output by [`VideoWriter::finish`]: a video under
/// its final name is always complete, and a run that dies leaves only the partial file.
/// Dropping the writer without `finish` closes the partial file and leaves it there.
pub struct VideoWriter {
    path: PathBuf,
    partial: PathBuf,
    codec: Codec,
    width: usize,
    height: usize,
    writer: videoio::VideoWriter,
    scratch: Vec<u8>,
    bgr: Mat,
    frames_written: u64,
}

impl fmt::Debug for VideoWriter {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("VideoWriter")
            .field("path", &self.path)
            .field("codec", &self.codec)
            .field("width", &self.width)
            .field("height", &self.height)
            .field("frames_written", &self.frames_written)
            .finish_non_exhaustive()
    }
}

impl VideoWriter {
    /// Creates (or overwrites) `path` for `width` x `height` frames at `fps`.
    ///
    /// The parent directory must exist. Width and height must be even (OpenCV's FFmpeg
    /// writer would otherwise crop the last column or row). Fails with
    /// [`VideoError::WriterOpen`] when the geometry or frame rate is invalid, the codec does not fit the container (FFV1 in
    /// `.mp4`), or OpenCV cannot open the writer.
    pub fn create(
        path: &Path,
        fps: f64,
        width: usize,
        height: usize,
        codec: Codec,
    ) -> Result<Self, VideoError> {
        let fail = |message: String| VideoError::WriterOpen {
            path: path.to_path_buf(),
            codec,
            message,
        };
        if width == 0 || height == 0 || to_i32(width).is_err() || to_i32(height).is_err() {
            return Err(fail(format!(
                "invalid frame size {width}x{height}: both must be between 1 and {}",
                i32::MAX
            )));
        }
        if !width.is_multiple_of(2) || !height.is_multiple_of(2) {
            // OpenCV's FFmpeg writer silently drops the last column or row of odd-sized
            // frames (`width &= -2` in cap_ffmpeg_impl.hpp): refuse rather than crop.
            return Err(fail(format!(
                "frame size {width}x{height} is odd; OpenCV's FFmpeg writer would silently \
                 crop it to {}x{}: crop or pad frames to an even width and height",
                width & !1,
                height & !1
            )));
        }
        if !(fps.is_finite() && fps > 0.0) {
            return Err(fail(format!(
                "invalid frame rate {fps}: give a positive number of frames per second"
            )));
        }
        let parent = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
        if !parent.is_dir() {
            return Err(fail(format!(
                "the directory {} does not exist; create it first",
                parent.display()
            )));
        }
        if path.is_dir() {
            return Err(fail("the path is a directory; give a file name".into()));
        }
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        if codec == Codec::Ffv1 && matches!(ext.as_deref(), Some("mp4" | "m4v" | "mov")) {
            return Err(fail(
                "FFmpeg cannot store FFV1 in an MP4/QuickTime container; use a .mkv or .avi file"
                    .into(),
            ));
        }
        let size = Size::new(width as i32, height as i32);
        let partial = partial_path(path);
        quiet_opencv();
        let writer = videoio::VideoWriter::new_with_backend(
            partial.as_os_str(),
            file_backend(),
            codec.fourcc_i32(),
            fps,
            size,
            true,
        )
        .map_err(|e| fail(format!("OpenCV error: {}", e.message)))?;
        let opened = writer
            .is_opened()
            .map_err(|e| fail(format!("OpenCV error: {}", e.message)))?;
        if !opened {
            return Err(fail(format!(
                "{} could not open a writer; check that the extension suits the codec \
                 (use one of .{}), that the directory is writable, and that this FFmpeg \
                 build has the {codec} encoder",
                backend_note(),
                codec.extensions().join(", .")
            )));
        }
        Ok(Self {
            path: path.to_path_buf(),
            partial,
            codec,
            width,
            height,
            writer,
            scratch: Vec::new(),
            bgr: Mat::default(),
            frames_written: 0,
        })
    }

    /// The output file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The codec in use.
    pub fn codec(&self) -> Codec {
        self.codec
    }

    /// Frames written so far.
    pub fn frames_written(&self) -> u64 {
        self.frames_written
    }

    /// Appends one frame: [`PixelFormat::Gray8`] or [`PixelFormat::Bgr8`], of the size
    /// the writer was created with, with any stride.
    pub fn write(&mut self, frame: FrameView<'_>) -> Result<(), VideoError> {
        if frame.width() != self.width || frame.height() != self.height {
            return Err(VideoError::SizeMismatch {
                path: self.path.clone(),
                frame: self.frames_written,
                expected_width: self.width,
                expected_height: self.height,
                width: frame.width(),
                height: frame.height(),
            });
        }
        let context = format!(
            "writing frame {} to {}",
            self.frames_written,
            self.path.display()
        );
        let mat = view_to_mat(&frame, &mut self.scratch)
            .map_err(|e| VideoError::opencv(context.clone(), e))?;
        let result = match frame.format() {
            PixelFormat::Bgr8 => self.writer.write(&mat),
            PixelFormat::Gray8 => {
                imgproc::cvt_color(&mat, &mut self.bgr, imgproc::COLOR_GRAY2BGR, 0)
                    .and_then(|()| self.writer.write(&self.bgr))
            }
        };
        result.map_err(|e| VideoError::opencv(context, e))?;
        self.frames_written += 1;
        Ok(())
    }

    /// Flushes and closes the file, and gives it its final name.
    pub fn finish(mut self) -> Result<(), VideoError> {
        let context = || format!("closing video {}", self.path.display());
        self.writer
            .release()
            .map_err(|e| VideoError::opencv(context(), e))?;
        if !self.partial.is_file() {
            return Err(VideoError::OpenCv {
                context: context(),
                message: "the writer left no file behind; check free disk space and permissions"
                    .into(),
            });
        }
        std::fs::rename(&self.partial, &self.path).map_err(|e| VideoError::OpenCv {
            context: context(),
            message: format!(
                "cannot rename the finished {} to it: {e}",
                self.partial.display()
            ),
        })
    }
}
