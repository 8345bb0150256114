//! Video and still-image I/O through OpenCV (`videoio`, `imgcodecs`, `imgproc`).
//!
//! [`VideoReader`] decodes a clip frame by frame into packed [`Frame`]s, either BGR
//! ([`VideoReader::read_bgr`]) or gray ([`VideoReader::read_gray`]). [`VideoWriter`]
//! encodes [`FrameView`]s of any stride; [`Codec::Ffv1`] is lossless, so a written clip
//! reads back byte for byte. [`read_image`] and [`write_image`] do the same for stills.
//!
//! Files are opened through OpenCV's FFmpeg backend (when this OpenCV build has it, as
//! Debian's does), so what can be read is what FFmpeg can demux and decode. Every error
//! names the file, and the frame index where one is involved, and says what to try.
//! Nothing here panics on bad input: damaged, truncated or empty files give an error or
//! a shorter clip.

pub mod detect;
pub mod overlay;
mod writer;

pub use writer::{Codec, VideoWriter};

use std::fmt;
use std::path::{Path, PathBuf};

use opencv::core::{self, Mat, Size, Vec3b};
use opencv::prelude::*;
use opencv::{imgcodecs, imgproc, videoio};

use crate::frame::{Frame, FrameView, PixelFormat};

/// Makes OpenCV log errors only, once per process, unless `OPENCV_LOG_LEVEL` is set: its
/// warnings repeat what facetrack reports itself, or are noise (reading past the last
/// file of an image sequence, which is how a sequence ends, warns on every run). Called
/// by every entry point here that reaches OpenCV.
pub fn quiet_opencv() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        if std::env::var_os("OPENCV_LOG_LEVEL").is_none() {
            // Only fails if OpenCV's logger is missing; its warnings then stay.
            let _ = core::set_log_level(core::LogLevel::LOG_LEVEL_ERROR);
        }
    });
}

/// Errors from reading or writing video files and images.
#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    /// The file does not exist.
    #[error("{}: no such file; check the path (facetrack's sample media are fetched by tools/fetch-samples)", path.display())]
    NotFound {
        /// The path that was asked for.
        path: PathBuf,
    },
    /// The file exists but OpenCV could not open it as a video.
    #[error("{}: cannot open as a video: {hint}", path.display())]
    OpenFailed {
        /// The file.
        path: PathBuf,
        /// What is likely wrong and what to do about it.
        hint: String,
    },
    /// The file opened as a video but not a single frame could be decoded from it.
    #[error("{}: the video opened but no frame could be decoded from it; the file is probably truncated or damaged, or its codec is not supported by this FFmpeg build: re-encode it (for example to H.264 MP4 or FFV1 MKV)", path.display())]
    NoFrames {
        /// The file.
        path: PathBuf,
    },
    /// Decoding or converting a frame failed.
    #[error("{}: frame {frame}: {message}", path.display())]
    Decode {
        /// The file.
        path: PathBuf,
        /// Index of the frame that failed (0-based).
        frame: u64,
        /// What went wrong.
        message: String,
    },
    /// OpenCV could not create a video writer.
    #[error("{}: cannot write a {codec} video: {message}", path.display())]
    WriterOpen {
        /// The output file.
        path: PathBuf,
        /// The codec asked for.
        codec: Codec,
        /// What went wrong and what to do about it.
        message: String,
    },
    /// A frame handed to the writer does not have the size the writer was created with.
    #[error("{}: frame {frame} is {width}x{height} but the video was created as {expected_width}x{expected_height}; resize or crop frames to the declared size, or create the writer with this size", path.display())]
    SizeMismatch {
        /// The output file.
        path: PathBuf,
        /// Index of the rejected frame (0-based, counting frames written so far).
        frame: u64,
        /// Width the writer was created with.
        expected_width: usize,
        /// Height the writer was created with.
        expected_height: usize,
        /// Width of the rejected frame.
        width: usize,
        /// Height of the rejected frame.
        height: usize,
    },
    /// Reading or writing a still image failed.
    #[error("{}: {message}", path.display())]
    Image {
        /// The image file.
        path: PathBuf,
        /// What went wrong and what to do about it.
        message: String,
    },
    /// Any other OpenCV failure.
    #[error("{context}: OpenCV error: {message}")]
    OpenCv {
        /// What was being done, naming the file.
        context: String,
        /// OpenCV's own message.
        message: String,
    },
}

impl VideoError {
    fn opencv(context: impl Into<String>, err: opencv::Error) -> Self {
        VideoError::OpenCv {
            context: context.into(),
            message: err.message,
        }
    }
}

/// What a video container says about its stream.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct VideoInfo {
    /// Frame width in pixels, as OpenCV reports it (after any automatic rotation).
    pub width: usize,
    /// Frame height in pixels, as OpenCV reports it.
    pub height: usize,
    /// Frames per second; 0 when the container does not say.
    pub fps: f64,
    /// Number of frames the container claims. It may be wrong (it is an estimate for
    /// some containers, and damaged files decode fewer): count decoded frames when it
    /// matters.
    pub frame_count: Option<u64>,
}

/// The OpenCV backend used for files: FFmpeg when this OpenCV build has it.
fn file_backend() -> i32 {
    match videoio::has_backend(videoio::VideoCaptureAPIs::CAP_FFMPEG) {
        Ok(true) => videoio::CAP_FFMPEG,
        _ => videoio::CAP_ANY,
    }
}

fn backend_note() -> &'static str {
    if file_backend() == videoio::CAP_FFMPEG {
        "OpenCV's FFmpeg backend"
    } else {
        "OpenCV (this build has no FFmpeg backend: install an OpenCV built with FFmpeg, such as Debian's libopencv-dev)"
    }
}

/// The index N of a camera path `/dev/videoN`.
pub fn camera_index(path: &str) -> Option<i32> {
    path.strip_prefix("/dev/video")?.parse().ok()
}

/// File `i` of a `printf` image-sequence pattern (`%d` or `%0Nd`, once); `None` for any
/// other pattern.
pub fn pattern_file(pattern: &str, i: u64) -> Option<String> {
    let at = pattern.find('%')?;
    let rest = &pattern[at + 1..];
    let d = rest.find('d')?;
    let spec = &rest[..d];
    let tail = &rest[d + 1..];
    if tail.contains('%') {
        return None;
    }
    let width: usize = match spec {
        "" => 0,
        s if s.starts_with('0') && s.len() > 1 => s[1..].parse().ok()?,
        _ => return None,
    };
    Some(format!("{}{i:0width$}{tail}", &pattern[..at]))
}

/// A video file, image sequence or camera being decoded frame by frame.
pub struct VideoReader {
    path: PathBuf,
    cap: videoio::VideoCapture,
    info: VideoInfo,
    /// The last decoded frame, as OpenCV returned it.
    raw: Mat,
    /// Scratch for depth and colour conversions.
    tmp: Mat,
    conv: Mat,
    frames_read: u64,
    ended: bool,
}

impl fmt::Debug for VideoReader {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("VideoReader")
            .field("path", &self.path)
            .field("info", &self.info)
            .field("frames_read", &self.frames_read)
            .field("ended", &self.ended)
            .finish_non_exhaustive()
    }
}

impl VideoReader {
    /// Whether this reads a camera (`/dev/videoN`), whose frames cannot be read again.
    pub fn is_camera(&self) -> bool {
        camera_index(&self.path.display().to_string()).is_some()
    }

    /// Opens a video file.
    ///
    /// A missing file gives [`VideoError::NotFound`]; a file OpenCV cannot open (not a
    /// video, an unsupported container or codec, empty) gives [`VideoError::OpenFailed`].
    /// A file that opens but holds no decodable frame is only found out at the first
    /// read, which then gives [`VideoError::NoFrames`].
    pub fn open(path: &Path) -> Result<Self, VideoError> {
        quiet_opencv();
        let shown = path.display().to_string();
        if let Some(index) = camera_index(&shown) {
            return Self::open_camera(path, index, None);
        }
        if shown.contains('%') {
            return Self::open_sequence(path);
        }
        let meta = match std::fs::metadata(path) {
            Ok(m) => m,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(VideoError::NotFound {
                    path: path.to_path_buf(),
                })
            }
            Err(e) => {
                return Err(VideoError::OpenFailed {
                    path: path.to_path_buf(),
                    hint: format!("cannot read the file ({e}); check its permissions"),
                })
            }
        };
        if meta.is_dir() {
            return Err(VideoError::OpenFailed {
                path: path.to_path_buf(),
                hint: "it is a directory; give the path of a video file".into(),
            });
        }
        if meta.len() == 0 {
            return Err(VideoError::OpenFailed {
                path: path.to_path_buf(),
                hint: "the file is empty (0 bytes); fetch or copy it again".into(),
            });
        }
        let ctx = || format!("opening video {}", path.display());
        let cap = videoio::VideoCapture::from_file(path.as_os_str(), file_backend())
            .map_err(|e| VideoError::opencv(ctx(), e))?;
        Self::from_capture(path, cap)
    }

    /// Opens an image sequence: a `printf` pattern such as `frames/%05d.jpg`, numbered
    /// from 0 or 1 (OpenCV's image-sequence reader).
    fn open_sequence(path: &Path) -> Result<Self, VideoError> {
        let shown = path.display().to_string();
        let first = [0u64, 1]
            .into_iter()
            .filter_map(|i| pattern_file(&shown, i))
            .find(|f| Path::new(f).is_file());
        if first.is_none() {
            return Err(VideoError::OpenFailed {
                path: path.to_path_buf(),
                hint: match pattern_file(&shown, 0) {
                    Some(f0) => format!(
                        "an image sequence, but neither {f0} nor {} exists; the numbering \
                         must start at 0 or 1",
                        pattern_file(&shown, 1).unwrap_or_default()
                    ),
                    None => "a `%` in the name is read as an image sequence pattern, and \
                             this one is not `%d` or `%0Nd` (e.g. frames/%05d.jpg)"
                        .into(),
                },
            });
        }
        let ctx = || format!("opening image sequence {shown}");
        let cap = videoio::VideoCapture::from_file(path.as_os_str(), videoio::CAP_IMAGES)
            .map_err(|e| VideoError::opencv(ctx(), e))?;
        Self::from_capture(path, cap)
    }

    /// Opens V4L2 camera `/dev/video<index>`, asking for `size` (width, height, fps) when
    /// given.
    pub fn open_camera(
        path: &Path,
        index: i32,
        size: Option<(usize, usize, f64)>,
    ) -> Result<Self, VideoError> {
        quiet_opencv();
        if !path.exists() {
            return Err(VideoError::OpenFailed {
                path: path.to_path_buf(),
                hint: "no such camera device; connect a camera, or list them with `ls \
                       /dev/video*` (or `v4l2-ctl --list-devices`)"
                    .into(),
            });
        }
        let ctx = || format!("opening camera {}", path.display());
        let mut cap = videoio::VideoCapture::new(index, videoio::CAP_V4L2)
            .map_err(|e| VideoError::opencv(ctx(), e))?;
        if let Some((w, h, fps)) = size {
            for (id, v) in [
                (videoio::CAP_PROP_FRAME_WIDTH, w as f64),
                (videoio::CAP_PROP_FRAME_HEIGHT, h as f64),
                (videoio::CAP_PROP_FPS, fps),
            ] {
                if v > 0.0 {
                    cap.set(id, v).map_err(|e| VideoError::opencv(ctx(), e))?;
                }
            }
        }
        Self::from_capture(path, cap)
    }

    fn from_capture(path: &Path, cap: videoio::VideoCapture) -> Result<Self, VideoError> {
        let ctx = || format!("opening video {}", path.display());
        let opened = cap.is_opened().map_err(|e| VideoError::opencv(ctx(), e))?;
        if !opened {
            return Err(VideoError::OpenFailed {
                path: path.to_path_buf(),
                hint: format!(
                    "{} could not open it: the container or codec is not one this FFmpeg build \
                     supports, or the file is damaged or truncated (its index may be missing); \
                     check it with `ffprobe`, or re-encode it (for example to H.264 MP4 or FFV1 MKV)",
                    backend_note()
                ),
            });
        }
        let prop = |id: i32| cap.get(id).map_err(|e| VideoError::opencv(ctx(), e));
        let dim = |v: f64| {
            if v.is_finite() && v > 0.0 {
                v.round() as usize
            } else {
                0
            }
        };
        let width = dim(prop(videoio::CAP_PROP_FRAME_WIDTH)?);
        let height = dim(prop(videoio::CAP_PROP_FRAME_HEIGHT)?);
        let fps = prop(videoio::CAP_PROP_FPS)?;
        let fps = if fps.is_finite() && fps > 0.0 {
            fps
        } else {
            0.0
        };
        let count = prop(videoio::CAP_PROP_FRAME_COUNT)?;
        let frame_count = if count.is_finite() && count >= 1.0 {
            Some(count.round() as u64)
        } else {
            None
        };
        Ok(Self {
            path: path.to_path_buf(),
            cap,
            info: VideoInfo {
                width,
                height,
                fps,
                frame_count,
            },
            raw: Mat::default(),
            tmp: Mat::default(),
            conv: Mat::default(),
            frames_read: 0,
            ended: false,
        })
    }

    /// The file this reader decodes.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// What the container says about the stream.
    pub fn info(&self) -> &VideoInfo {
        &self.info
    }

    /// Number of frames returned so far; also the index of the next frame.
    pub fn frames_read(&self) -> u64 {
        self.frames_read
    }

    /// The next frame as a packed [`PixelFormat::Bgr8`] frame (gray and BGRA input are
    /// converted), or `Ok(None)` at the end of the clip.
    pub fn read_bgr(&mut self) -> Result<Option<Frame>, VideoError> {
        self.read_as(PixelFormat::Bgr8)
    }

    /// The next frame as a packed [`PixelFormat::Gray8`] frame (OpenCV's BT.601
    /// `cvtColor` luma), or `Ok(None)` at the end of the clip.
    pub fn read_gray(&mut self) -> Result<Option<Frame>, VideoError> {
        self.read_as(PixelFormat::Gray8)
    }

    /// Skips up to `n` frames without converting them; returns how many were skipped
    /// (fewer at the end of the clip).
    pub fn skip(&mut self, n: u64) -> Result<u64, VideoError> {
        let mut done = 0;
        while done < n && self.grab_next()? {
            self.frames_read += 1;
            done += 1;
        }
        Ok(done)
    }

    /// An iterator over the remaining frames as BGR; it ends after the last frame or
    /// after the first error.
    pub fn bgr_frames(&mut self) -> Frames<'_> {
        Frames {
            reader: self,
            format: PixelFormat::Bgr8,
            failed: false,
        }
    }

    /// An iterator over the remaining frames as gray; it ends after the last frame or
    /// after the first error.
    pub fn gray_frames(&mut self) -> Frames<'_> {
        Frames {
            reader: self,
            format: PixelFormat::Gray8,
            failed: false,
        }
    }

    fn decode_err(&self, message: impl Into<String>) -> VideoError {
        VideoError::Decode {
            path: self.path.clone(),
            frame: self.frames_read,
            message: message.into(),
        }
    }

    /// Decodes the next frame into `self.raw`; false at the end of the clip.
    fn grab_next(&mut self) -> Result<bool, VideoError> {
        if !self.ended {
            let ok = match self.cap.read(&mut self.raw) {
                Ok(ok) => ok,
                Err(e) => {
                    self.ended = true;
                    return Err(self.decode_err(format!(
                        "OpenCV failed to decode it ({}); the file may be damaged: re-encode it",
                        e.message
                    )));
                }
            };
            if ok && !self.raw.empty() {
                return Ok(true);
            }
            self.ended = true;
        }
        if self.frames_read == 0 {
            Err(VideoError::NoFrames {
                path: self.path.clone(),
            })
        } else {
            Ok(false)
        }
    }

    fn read_as(&mut self, format: PixelFormat) -> Result<Option<Frame>, VideoError> {
        if !self.grab_next()? {
            return Ok(None);
        }
        // The frame is consumed even when converting it fails, so the count moves on
        // either way and later errors name the right frame.
        let frame = self.convert(format);
        self.frames_read += 1;
        frame.map(Some)
    }

    /// Converts `self.raw` to a packed 8-bit frame of `format`.
    fn convert(&mut self, format: PixelFormat) -> Result<Frame, VideoError> {
        let depth = self.raw.depth();
        let channels = self.raw.channels();
        let src = match depth {
            core::CV_8U => &self.raw,
            core::CV_16U => {
                self.raw
                    .convert_to(&mut self.tmp, core::CV_8U, 1.0 / 256.0, 0.0)
                    .map_err(|e| self.decode_err(format!("16-bit to 8-bit: {}", e.message)))?;
                &self.tmp
            }
            _ => {
                return Err(self.decode_err(format!(
                    "unsupported pixel depth (OpenCV depth code {depth}); only 8- and 16-bit \
                     frames are handled: re-encode the clip to an 8-bit format"
                )))
            }
        };
        let code = match (channels, format) {
            (1, PixelFormat::Gray8) | (3, PixelFormat::Bgr8) => None,
            (1, PixelFormat::Bgr8) => Some(imgproc::COLOR_GRAY2BGR),
            (3, PixelFormat::Gray8) => Some(imgproc::COLOR_BGR2GRAY),
            (4, PixelFormat::Bgr8) => Some(imgproc::COLOR_BGRA2BGR),
            (4, PixelFormat::Gray8) => Some(imgproc::COLOR_BGRA2GRAY),
            _ => {
                return Err(self.decode_err(format!(
                    "unsupported channel count {channels}; expected 1 (gray), 3 (BGR) or 4 (BGRA)"
                )))
            }
        };
        let mat = match code {
            None => src,
            Some(code) => {
                imgproc::cvt_color(src, &mut self.conv, code, 0)
                    .map_err(|e| self.decode_err(format!("colour conversion: {}", e.message)))?;
                &self.conv
            }
        };
        mat_to_frame(mat, format).map_err(|message| self.decode_err(message))
    }
}

/// Iterator over the remaining frames of a [`VideoReader`], made by
/// [`VideoReader::bgr_frames`] or [`VideoReader::gray_frames`].
#[derive(Debug)]
pub struct Frames<'a> {
    reader: &'a mut VideoReader,
    format: PixelFormat,
    failed: bool,
}

impl Iterator for Frames<'_> {
    type Item = Result<Frame, VideoError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        match self.reader.read_as(self.format) {
            Ok(Some(f)) => Some(Ok(f)),
            Ok(None) => None,
            Err(e) => {
                self.failed = true;
                Some(Err(e))
            }
        }
    }
}

/// Copies an 8-bit, 1- or 3-channel `Mat` into a packed frame.
fn mat_to_frame(mat: &Mat, format: PixelFormat) -> Result<Frame, String> {
    let ch = format.channels();
    if mat.depth() != core::CV_8U || mat.channels() as usize != ch {
        return Err(format!(
            "internal: expected an 8-bit {ch}-channel image, got depth {} with {} channels",
            mat.depth(),
            mat.channels()
        ));
    }
    let (width, height) = (mat.cols(), mat.rows());
    if width <= 0 || height <= 0 {
        return Err(format!("decoded an empty {width}x{height} image"));
    }
    let (width, height) = (width as usize, height as usize);
    let row = width * ch;
    let mut data = Vec::with_capacity(row * height);
    if mat.is_continuous() {
        let bytes = mat.data_bytes().map_err(|e| e.message)?;
        data.extend_from_slice(bytes.get(..row * height).ok_or("short image buffer")?);
    } else {
        for y in 0..height {
            let r = mat.row(y as i32).map_err(|e| e.message)?;
            let bytes = r.data_bytes().map_err(|e| e.message)?;
            data.extend_from_slice(bytes.get(..row).ok_or("short image row")?);
        }
    }
    Ok(Frame {
        width,
        height,
        stride: row,
        format,
        data,
    })
}

/// Wraps a frame view as a `Mat` without copying when it is packed; otherwise packs it
/// into `scratch` first.
fn view_to_mat<'a>(
    frame: &FrameView<'a>,
    scratch: &'a mut Vec<u8>,
) -> opencv::Result<opencv::boxed_ref::BoxedRef<'a, Mat>> {
    let (w, h) = (frame.width(), frame.height());
    let row = w * frame.format().channels();
    let data = frame.data();
    let packed: &'a [u8] = if frame.stride() == row {
        &data[..row * h]
    } else {
        scratch.clear();
        scratch.reserve(row * h);
        for y in 0..h {
            let start = y * frame.stride();
            scratch.extend_from_slice(&data[start..start + row]);
        }
        scratch
    };
    let (rows, cols) = (to_i32(h)?, to_i32(w)?);
    match frame.format() {
        PixelFormat::Gray8 => Mat::new_rows_cols_with_bytes::<u8>(rows, cols, packed),
        PixelFormat::Bgr8 => Mat::new_rows_cols_with_bytes::<Vec3b>(rows, cols, packed),
    }
}

fn to_i32(v: usize) -> opencv::Result<i32> {
    i32::try_from(v)
        .map_err(|_| opencv::Error::new(core::StsOutOfRange, format!("{v} is too large")))
}

/// Where [`VideoWriter`] writes until it is finished: `DIR/.NAME.partial.EXT` for
/// `DIR/NAME.EXT` (the extension kept, as it chooses the container).
pub fn partial_path(path: &Path) -> PathBuf {
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let name = match path.extension() {
        Some(ext) => format!(".{stem}.partial.{}", ext.to_string_lossy()),
        None => format!(".{stem}.partial"),
    };
    path.with_file_name(name)
}

/// Reads a still image (JPEG, PNG, PPM/PGM, BMP, ... whatever OpenCV's imgcodecs
/// decodes) as a packed [`PixelFormat::Bgr8`] frame.
pub fn read_image(path: &Path) -> Result<Frame, VideoError> {
    match std::fs::metadata(path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(VideoError::NotFound {
                path: path.to_path_buf(),
            })
        }
        Err(e) => {
            return Err(VideoError::Image {
                path: path.to_path_buf(),
                message: format!("cannot read the file ({e}); check its permissions"),
            })
        }
        Ok(m) if !m.is_file() => {
            return Err(VideoError::Image {
                path: path.to_path_buf(),
                message: "not a regular file; give the path of an image".into(),
            })
        }
        Ok(_) => {}
    }
    let image_err = |message: String| VideoError::Image {
        path: path.to_path_buf(),
        message,
    };
    quiet_opencv();
    let mat = imgcodecs::imread(path.as_os_str(), imgcodecs::IMREAD_COLOR)
        .map_err(|e| image_err(format!("OpenCV failed to read it: {}", e.message)))?;
    if mat.empty() {
        return Err(image_err(
            "OpenCV could not decode it as an image; use JPEG, PNG or PPM, and check that the \
             file is complete"
                .into(),
        ));
    }
    mat_to_frame(&mat, PixelFormat::Bgr8).map_err(image_err)
}

/// Writes a gray or BGR frame as an image; the format follows the extension (use
/// `.png`, which is lossless). The parent directory must exist.
pub fn write_image(path: &Path, frame: FrameView<'_>) -> Result<(), VideoError> {
    let image_err = |message: String| VideoError::Image {
        path: path.to_path_buf(),
        message,
    };
    let parent = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    if !parent.is_dir() {
        return Err(image_err(format!(
            "the directory {} does not exist; create it first",
            parent.display()
        )));
    }
    quiet_opencv();
    let can = imgcodecs::have_image_writer(path.as_os_str()).unwrap_or(false);
    if !can {
        return Err(image_err(
            "OpenCV has no image writer for this extension; use .png".into(),
        ));
    }
    let mut scratch = Vec::new();
    let mat = view_to_mat(&frame, &mut scratch)
        .map_err(|e| image_err(format!("OpenCV error: {}", e.message)))?;
    let ok = imgcodecs::imwrite(path.as_os_str(), &mat, &core::Vector::new())
        .map_err(|e| image_err(format!("OpenCV failed to write it: {}", e.message)))?;
    if !ok {
        return Err(image_err(
            "OpenCV could not write the image; check that the directory is writable and the \
             disk is not full"
                .into(),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::io::samples_dir;

    fn sample(name: &str) -> PathBuf {
        let p = samples_dir().join(name);
        assert!(
            p.is_file(),
            "{} is missing: run tools/fetch-samples (or set FACETRACK_SAMPLES)",
            p.display()
        );
        p
    }

    /// A fresh, empty scratch directory for one test.
    fn scratch_dir(test: &str) -> PathBuf {
        let dir =
            std::env::temp_dir().join(format!("facetrack-video-{}-{test}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("create scratch dir");
        dir
    }

    #[test]
    fn image_sequence_patterns_and_camera_paths() {
        assert_eq!(
            pattern_file("f/%05d.jpg", 7).as_deref(),
            Some("f/00007.jpg")
        );
        assert_eq!(pattern_file("f/%d.png", 12).as_deref(), Some("f/12.png"));
        assert_eq!(pattern_file("f/%s.png", 1), None);
        assert_eq!(pattern_file("f/%d_%d.png", 1), None);
        assert_eq!(camera_index("/dev/video0"), Some(0));
        assert_eq!(camera_index("/dev/video12"), Some(12));
        assert_eq!(camera_index("/dev/videox"), None);
        assert_eq!(camera_index("clip.mp4"), None);
    }

    #[test]
    fn an_image_sequence_reads_back_frame_by_frame() {
        let dir = scratch_dir("sequence");
        let frames: Vec<Frame> = (0..3)
            .map(|i| Frame {
                width: 64,
                height: 48,
                stride: 64,
                format: PixelFormat::Gray8,
                data: noise(i + 1, 64 * 48),
            })
            .collect();
        for (i, f) in frames.iter().enumerate() {
            write_image(&dir.join(format!("{:05}.png", i + 1)), f.view().unwrap()).unwrap();
        }
        let mut r = VideoReader::open(&dir.join("%05d.png")).unwrap();
        for f in &frames {
            let g = r.read_gray().unwrap().expect("a frame");
            assert_eq!(g.data, f.data, "PNG is lossless");
        }
        assert!(r.read_gray().unwrap().is_none());
        // A pattern matching nothing says what it looked for.
        let e = VideoReader::open(&dir.join("none_%03d.jpg"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("none_000.jpg") && e.contains("none_001.jpg"),
            "{e}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_missing_camera_is_one_clear_error() {
        let e = VideoReader::open(Path::new("/dev/video97"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("/dev/video97") && e.contains("no such camera device"),
            "{e}"
        );
    }

    /// Deterministic xorshift noise.
    fn noise(seed: u64, len: usize) -> Vec<u8> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..len)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                (s >> 32) as u8
            })
            .collect()
    }

    fn count_frames(path: &Path) -> (VideoInfo, u64) {
        let mut r = VideoReader::open(path).expect("open");
        let info = r.info().clone();
        while let Some(f) = r.read_bgr().expect("read") {
            assert_eq!(f.format, PixelFormat::Bgr8);
            assert_eq!((f.width, f.height), (info.width, info.height));
            assert_eq!(f.stride, 3 * f.width);
            assert_eq!(f.data.len(), f.stride * f.height);
        }
        assert_eq!(r.read_bgr().expect("read past end"), None);
        (info, r.frames_read())
    }

    #[test]
    fn single_face_mp4() {
        let path = sample("single_face.mp4");
        let (info, n) = count_frames(&path);
        assert_eq!((info.width, info.height), (640, 360));
        assert!((info.fps - 30.0).abs() < 1e-6, "fps {}", info.fps);
        assert_eq!(info.frame_count, Some(72));
        assert_eq!(n, 72);
    }

    #[test]
    fn gray_matches_bgr_luma() {
        let path = sample("single_face.mp4");
        let mut bgr = VideoReader::open(&path).expect("open");
        let mut gray = VideoReader::open(&path).expect("open");
        assert_eq!(bgr.skip(10).expect("skip"), 10);
        assert_eq!(gray.skip(10).expect("skip"), 10);
        let b = bgr.read_bgr().expect("read").expect("frame 10");
        let g = gray.read_gray().expect("read").expect("frame 10");
        assert_eq!(g.format, PixelFormat::Gray8);
        assert_eq!((g.width, g.height, g.stride), (640, 360, 640));
        let ours = b.view().expect("view").to_gray();
        let worst = ours
            .data
            .iter()
            .zip(&g.data)
            .map(|(a, b)| (*a as i32 - *b as i32).abs())
            .max()
            .expect("pixels");
        assert!(worst <= 1, "gray differs from BT.601 luma by {worst}");
        assert_eq!(gray.frames_read(), 11);
    }

    #[test]
    fn other_clips_frame_counts() {
        // (name, width, height, fps, container's claim, frames decoded)
        let clips = [
            ("Megamind.avi", 720, 528, 23.976, Some(270), 270),
            (
                "face_noface.mov",
                960,
                540,
                26.397925458890526,
                Some(169),
                169,
            ),
            (
                "noface_face.mov",
                960,
                540,
                26.494922174023987,
                Some(169),
                169,
            ),
            // The container claims 98 frames; FFmpeg decodes 95.
            ("no_face.mp4", 960, 540, 23.67164648529643, Some(98), 95),
        ];
        for (name, w, h, fps, claim, decoded) in clips {
            let (info, n) = count_frames(&sample(name));
            assert_eq!((info.width, info.height), (w, h), "{name}");
            assert!((info.fps - fps).abs() < 1e-6, "{name}: fps {}", info.fps);
            assert_eq!(info.frame_count, claim, "{name}");
            assert_eq!(n, decoded, "{name}");
        }
    }

    #[test]
    fn iterator_reads_all_frames() {
        let mut r = VideoReader::open(&sample("Megamind.avi")).expect("open");
        let mut n = 0;
        for f in r.gray_frames() {
            let f = f.expect("frame");
            assert_eq!(
                (f.width, f.height, f.format),
                (720, 528, PixelFormat::Gray8)
            );
            n += 1;
        }
        assert_eq!(n, 270);
    }

    #[test]
    fn missing_file_is_not_found() {
        let path = scratch_dir("missing").join("nope.mp4");
        let err = VideoReader::open(&path).unwrap_err();
        assert!(
            matches!(&err, VideoError::NotFound { path: p } if *p == path),
            "{err:?}"
        );
        assert!(err.to_string().contains("nope.mp4"), "{err}");
        let err = read_image(&path).unwrap_err();
        assert!(matches!(err, VideoError::NotFound { .. }), "{err:?}");
    }

    #[test]
    fn random_bytes_fail_to_open() {
        let path = scratch_dir("random").join("noise.mp4");
        std::fs::write(&path, noise(7, 64 * 1024)).expect("write");
        let err = VideoReader::open(&path).unwrap_err();
        assert!(matches!(err, VideoError::OpenFailed { .. }), "{err:?}");
        let msg = err.to_string();
        assert!(msg.contains("noise.mp4") && msg.contains("FFmpeg"), "{msg}");
    }

    #[test]
    fn empty_file_fails_to_open() {
        let path = scratch_dir("empty").join("empty.mp4");
        std::fs::write(&path, b"").expect("write");
        let err = VideoReader::open(&path).unwrap_err();
        assert!(matches!(err, VideoError::OpenFailed { .. }), "{err:?}");
        assert!(err.to_string().contains("empty"), "{err}");
        let err = read_image(&path).unwrap_err();
        assert!(matches!(err, VideoError::Image { .. }), "{err:?}");
    }

    #[test]
    fn directory_fails_to_open() {
        let dir = scratch_dir("dir");
        let err = VideoReader::open(&dir).unwrap_err();
        assert!(matches!(err, VideoError::OpenFailed { .. }), "{err:?}");
    }

    #[test]
    fn truncated_mp4() {
        let bytes = std::fs::read(sample("single_face.mp4")).expect("read sample");
        let path = scratch_dir("truncated").join("truncated.mp4");
        std::fs::write(&path, &bytes[..20 * 1024]).expect("write");
        // The MP4 index (moov) of this clip is at the end of the file, so a 20 KB prefix
        // cannot be opened at all.
        let err = VideoReader::open(&path).unwrap_err();
        assert!(matches!(err, VideoError::OpenFailed { .. }), "{err:?}");
    }

    #[test]
    fn video_without_frames_gives_no_frames() {
        // An AVI with a header and no frame opens, then fails at the first read.
        let path = scratch_dir("zero").join("zero.avi");
        VideoWriter::create(&path, 10.0, 32, 24, Codec::Ffv1)
            .expect("create")
            .finish()
            .expect("finish");
        let mut r = VideoReader::open(&path).expect("open a frameless AVI");
        assert_eq!((r.info().width, r.info().height), (32, 24));
        for _ in 0..2 {
            let err = r.read_bgr().unwrap_err();
            assert!(matches!(err, VideoError::NoFrames { .. }), "{err:?}");
            assert!(err.to_string().contains("zero.avi"), "{err}");
        }
        // Likewise the first 20,000 bytes of Megamind.avi: the header, but no whole frame.
        let bytes = std::fs::read(sample("Megamind.avi")).expect("read sample");
        let path = scratch_dir("zero-mm").join("head.avi");
        std::fs::write(&path, &bytes[..20_000]).expect("write");
        let mut r = VideoReader::open(&path).expect("open");
        assert_eq!(r.info().frame_count, Some(270));
        let err = r.read_gray().unwrap_err();
        assert!(matches!(err, VideoError::NoFrames { .. }), "{err:?}");
    }

    #[test]
    fn truncated_avi_reads_fewer_frames() {
        let bytes = std::fs::read(sample("Megamind.avi")).expect("read sample");
        let path = scratch_dir("truncated-avi").join("truncated.avi");
        std::fs::write(&path, &bytes[..bytes.len() / 2]).expect("write");
        let mut r = VideoReader::open(&path).expect("open half an AVI");
        let mut n = 0u64;
        loop {
            match r.read_bgr() {
                Ok(Some(_)) => n += 1,
                Ok(None) => break,
                Err(e) => panic!("unexpected error after {n} frames: {e}"),
            }
        }
        assert!(n > 0 && n < 270, "{n} frames");
    }

    #[test]
    fn codec_for_path() {
        assert_eq!(Codec::for_path(Path::new("a/b.mkv")), Some(Codec::Ffv1));
        assert_eq!(Codec::for_path(Path::new("b.AVI")), Some(Codec::Ffv1));
        assert_eq!(Codec::for_path(Path::new("b.mp4")), Some(Codec::Mp4v));
        assert_eq!(Codec::for_path(Path::new("b.png")), None);
        assert_eq!(Codec::for_path(Path::new("noext")), None);
    }

    /// Writes `n` noise frames (alternately gray and BGR, the BGR ones with padded rows)
    /// and returns what each should read back as in BGR.
    fn write_noise(path: &Path, codec: Codec, w: usize, h: usize, n: usize) -> Vec<Frame> {
        let mut wr = VideoWriter::create(path, 25.0, w, h, codec).expect("create writer");
        let mut expected = Vec::new();
        for i in 0..n {
            if i % 2 == 0 {
                let data = noise(i as u64, w * h);
                let v = FrameView::new(w, h, w, PixelFormat::Gray8, &data).expect("view");
                wr.write(v).expect("write gray");
                let bgr: Vec<u8> = data.iter().flat_map(|&g| [g, g, g]).collect();
                expected.push(Frame {
                    width: w,
                    height: h,
                    stride: 3 * w,
                    format: PixelFormat::Bgr8,
                    data: bgr,
                });
            } else {
                let stride = 3 * w + 5;
                let data = noise(i as u64, stride * h);
                let v = FrameView::new(w, h, stride, PixelFormat::Bgr8, &data).expect("view");
                wr.write(v).expect("write bgr");
                let packed: Vec<u8> = (0..h)
                    .flat_map(|y| data[y * stride..y * stride + 3 * w].iter().copied())
                    .collect();
                expected.push(Frame {
                    width: w,
                    height: h,
                    stride: 3 * w,
                    format: PixelFormat::Bgr8,
                    data: packed,
                });
            }
        }
        assert_eq!(wr.frames_written(), n as u64);
        wr.finish().expect("finish");
        expected
    }

    #[test]
    fn ffv1_round_trip_is_lossless() {
        let dir = scratch_dir("ffv1");
        for ext in ["avi", "mkv"] {
            let path = dir.join(format!("noise.{ext}"));
            let (w, h) = (64, 48);
            let expected = write_noise(&path, Codec::Ffv1, w, h, 6);
            let mut r = VideoReader::open(&path).expect("open");
            assert_eq!((r.info().width, r.info().height), (w, h));
            for (i, want) in expected.iter().enumerate() {
                let got = r.read_bgr().expect("read").expect("frame");
                assert!(got == *want, "{ext}: frame {i} differs");
            }
            assert_eq!(r.read_bgr().expect("end"), None);
            // Gray frames also read back exactly as gray.
            let mut r = VideoReader::open(&path).expect("open");
            let g = r.read_gray().expect("read").expect("frame 0");
            assert_eq!(g.data, noise(0, w * h), "{ext}: gray frame 0");
        }
    }

    #[test]
    fn mjpg_and_mp4v_round_trip_approximately() {
        let dir = scratch_dir("lossy");
        let (w, h) = (96, 64);
        // Smooth content: lossy codecs are judged on what they are for.
        let smooth: Vec<u8> = (0..h)
            .flat_map(|y| (0..w).flat_map(move |x| [(2 * x) as u8, (3 * y) as u8, (x + y) as u8]))
            .collect();
        for (codec, name) in [(Codec::Mjpg, "smooth.avi"), (Codec::Mp4v, "smooth.mp4")] {
            let path = dir.join(name);
            let mut wr = VideoWriter::create(&path, 30.0, w, h, codec).expect("create");
            let v = FrameView::new(w, h, 3 * w, PixelFormat::Bgr8, &smooth).expect("view");
            for _ in 0..5 {
                wr.write(v).expect("write");
            }
            wr.finish().expect("finish");
            let mut r = VideoReader::open(&path).expect("open");
            let mut n = 0;
            while let Some(f) = r.read_bgr().expect("read") {
                let mean = f
                    .data
                    .iter()
                    .zip(&smooth)
                    .map(|(a, b)| (*a as f64 - *b as f64).abs())
                    .sum::<f64>()
                    / smooth.len() as f64;
                assert!(mean < 6.0, "{codec}: frame {n} mean abs error {mean}");
                n += 1;
            }
            assert_eq!(n, 5, "{codec}");
        }
    }

    #[test]
    fn every_documented_container_works() {
        let dir = scratch_dir("containers");
        for codec in [Codec::Ffv1, Codec::Mjpg, Codec::Mp4v] {
            for ext in codec.extensions() {
                for (w, h) in [(48, 32), (38, 22)] {
                    let path = dir.join(format!("{codec:?}-{w}x{h}.{ext}"));
                    let expected = write_noise(&path, codec, w, h, 4);
                    let mut r = VideoReader::open(&path).expect("open");
                    assert_eq!(
                        (r.info().width, r.info().height),
                        (w, h),
                        "{}",
                        path.display()
                    );
                    let mut n = 0;
                    while let Some(f) = r.read_bgr().expect("read") {
                        if codec.is_lossless() {
                            assert!(f == expected[n], "{}: frame {n}", path.display());
                        }
                        n += 1;
                    }
                    assert_eq!(n, 4, "{}", path.display());
                }
            }
        }
    }

    #[test]
    fn reader_and_writer_are_send() {
        fn send<T: Send>() {}
        send::<VideoReader>();
        send::<VideoWriter>();
        send::<VideoError>();
    }

    #[test]
    fn a_video_gets_its_name_only_when_finished() {
        let dir = scratch_dir("partial");
        let path = dir.join("clip.mkv");
        let partial = partial_path(&path);
        assert_eq!(partial, dir.join(".clip.partial.mkv"));
        assert_eq!(
            partial_path(Path::new("out/run/overlay.mp4")),
            Path::new("out/run/.overlay.partial.mp4")
        );
        let mut wr = VideoWriter::create(&path, 10.0, 32, 24, Codec::Ffv1).expect("create");
        for v in [10u8, 200] {
            let f = Frame::filled(32, 24, PixelFormat::Gray8, v);
            wr.write(f.view().expect("view")).expect("write");
        }
        assert!(!path.exists(), "no final name before finish");
        assert!(partial.is_file(), "frames go to the partial file");
        wr.finish().expect("finish");
        assert!(!partial.exists(), "renamed");
        let mut r = VideoReader::open(&path).expect("open");
        assert_eq!(r.read_gray().expect("read").expect("frame 0").data[0], 10);
        assert_eq!(r.read_gray().expect("read").expect("frame 1").data[0], 200);
        assert!(r.read_gray().expect("read").is_none());
        // A writer dropped unfinished (a run that fails) leaves only the partial file.
        let path2 = dir.join("dropped.mkv");
        let mut wr = VideoWriter::create(&path2, 10.0, 32, 24, Codec::Ffv1).expect("create");
        let f = Frame::filled(32, 24, PixelFormat::Gray8, 1);
        wr.write(f.view().expect("view")).expect("write");
        drop(wr);
        assert!(!path2.exists() && partial_path(&path2).is_file());
    }

    #[test]
    fn wrong_frame_size_is_rejected() {
        let path = scratch_dir("size").join("size.mkv");
        let mut wr = VideoWriter::create(&path, 10.0, 32, 24, Codec::Ffv1).expect("create");
        let f = Frame::filled(32, 23, PixelFormat::Gray8, 7);
        let err = wr.write(f.view().expect("view")).unwrap_err();
        assert!(
            matches!(
                err,
                VideoError::SizeMismatch {
                    frame: 0,
                    expected_width: 32,
                    expected_height: 24,
                    width: 32,
                    height: 23,
                    ..
                }
            ),
            "{err:?}"
        );
        assert!(err.to_string().contains("size.mkv"), "{err}");
        wr.finish().expect("finish");
    }

    #[test]
    fn writer_open_errors() {
        let dir = scratch_dir("writer-open");
        let err = VideoWriter::create(&dir.join("no/such/dir/out.mkv"), 10.0, 32, 24, Codec::Ffv1)
            .unwrap_err();
        assert!(matches!(err, VideoError::WriterOpen { .. }), "{err:?}");
        assert!(err.to_string().contains("does not exist"), "{err}");
        let err = VideoWriter::create(&dir.join("out.mp4"), 10.0, 32, 24, Codec::Ffv1).unwrap_err();
        assert!(matches!(err, VideoError::WriterOpen { .. }), "{err:?}");
        let err = VideoWriter::create(&dir.join("out.mkv"), 0.0, 32, 24, Codec::Ffv1).unwrap_err();
        assert!(matches!(err, VideoError::WriterOpen { .. }), "{err:?}");
        let err = VideoWriter::create(&dir.join("out.mkv"), 10.0, 0, 24, Codec::Ffv1).unwrap_err();
        assert!(matches!(err, VideoError::WriterOpen { .. }), "{err:?}");
        // Odd sizes would be cropped by OpenCV: refused.
        let err = VideoWriter::create(&dir.join("out.mkv"), 10.0, 37, 24, Codec::Ffv1).unwrap_err();
        assert!(err.to_string().contains("odd"), "{err}");
        let err = VideoWriter::create(&dir.join("out.avi"), 10.0, 38, 21, Codec::Mjpg).unwrap_err();
        assert!(matches!(err, VideoError::WriterOpen { .. }), "{err:?}");
        let err = VideoWriter::create(&dir.join("out.nosuchformat"), 10.0, 32, 24, Codec::Ffv1)
            .unwrap_err();
        assert!(matches!(err, VideoError::WriterOpen { .. }), "{err:?}");
    }

    #[test]
    fn still_images() {
        // einstein.jpg is a one-component (gray) JPEG: it comes back as BGR with equal
        // channels.
        let e = read_image(&sample("einstein.jpg")).expect("einstein.jpg");
        assert_eq!(
            (e.width, e.height, e.format, e.stride),
            (817, 1024, PixelFormat::Bgr8, 3 * 817)
        );
        assert!(e.data.chunks_exact(3).all(|p| p[0] == p[1] && p[1] == p[2]));
        let t = read_image(&sample("takeo.ppm")).expect("takeo.ppm");
        assert_eq!((t.width, t.height, t.format), (150, 225, PixelFormat::Bgr8));
        // PPM stores RGB: the first pixel's bytes come back reversed.
        let raw = std::fs::read(sample("takeo.ppm")).expect("read takeo.ppm");
        let header_end = b"P6 150 225 255\n".len();
        assert_eq!(&raw[..header_end], b"P6 150 225 255\n");
        assert_eq!(
            t.data[..3],
            [raw[header_end + 2], raw[header_end + 1], raw[header_end]]
        );
        let b = read_image(&sample("breakingbad.jpg")).expect("breakingbad.jpg");
        assert_eq!((b.width, b.height), (1920, 1080));
        assert_eq!(t.data.len(), t.width * t.height * 3);
    }

    #[test]
    fn png_round_trip() {
        let dir = scratch_dir("png");
        let (w, h) = (33, 17);
        let stride = 3 * w + 3;
        let data = noise(3, stride * h);
        let v = FrameView::new(w, h, stride, PixelFormat::Bgr8, &data).expect("view");
        let path = dir.join("noise.png");
        write_image(&path, v).expect("write png");
        let back = read_image(&path).expect("read png");
        let packed: Vec<u8> = (0..h)
            .flat_map(|y| data[y * stride..y * stride + 3 * w].iter().copied())
            .collect();
        assert_eq!((back.width, back.height), (w, h));
        assert!(back.data == packed, "PNG is not lossless");
        let gray = noise(4, w * h);
        let g = FrameView::new(w, h, w, PixelFormat::Gray8, &gray).expect("view");
        let gpath = dir.join("gray.png");
        write_image(&gpath, g).expect("write gray png");
        let back = read_image(&gpath).expect("read gray png");
        let want: Vec<u8> = gray.iter().flat_map(|&v| [v, v, v]).collect();
        assert!(back.data == want, "gray PNG is not lossless");
        let err = write_image(&dir.join("missing/x.png"), g).unwrap_err();
        assert!(matches!(err, VideoError::Image { .. }), "{err:?}");
        let err = write_image(&dir.join("x.nosuchformat"), g).unwrap_err();
        assert!(matches!(err, VideoError::Image { .. }), "{err:?}");
    }
}
