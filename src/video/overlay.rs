//! The overlay video: every frame with the Candide-3 mesh drawn at the tracked state, the
//! frame number and the status (green `tracked`, yellow `init` and `reacquired`, red
//! `lost`). Written with OpenCV's VideoWriter: `.mp4` as MPEG-4, `.avi` / `.mkv` as
//! Motion JPEG (an overlay needs no lossless codec).

use std::path::{Path, PathBuf};

use opencv::core::{Point, Scalar, Vec3b};
use opencv::imgproc;
use opencv::prelude::*;

use super::{Codec, VideoError, VideoWriter};
use crate::frame::{FrameView, PixelFormat};
use crate::io::states_csv::Status;

/// An overlay video being written.
pub struct Overlay {
    writer: VideoWriter,
    edges: Vec<[usize; 2]>,
    buf: Vec<u8>,
    width: usize,
    height: usize,
    path: PathBuf,
}

impl std::fmt::Debug for Overlay {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Overlay")
            .field("path", &self.path)
            .finish_non_exhaustive()
    }
}

/// The BGR colour of a status.
fn colour(status: Status) -> Scalar {
    match status {
        Status::Tracked | Status::Gt => Scalar::new(60.0, 220.0, 60.0, 0.0),
        Status::Init | Status::Reacquired => Scalar::new(40.0, 220.0, 240.0, 0.0),
        // Orange: the landmarks moved the mesh.
        Status::Corrected => Scalar::new(0.0, 140.0, 255.0, 0.0),
        Status::Lost => Scalar::new(40.0, 40.0, 230.0, 0.0),
    }
}

/// The distinct edges of `faces` (each triangle's three sides, once).
pub fn mesh_edges(faces: &[[usize; 3]]) -> Vec<[usize; 2]> {
    let mut e: Vec<[usize; 2]> = faces
        .iter()
        .flat_map(|f| [[f[0], f[1]], [f[1], f[2]], [f[2], f[0]]])
        .map(|[a, b]| [a.min(b), a.max(b)])
        .collect();
    e.sort_unstable();
    e.dedup();
    e
}

fn cv(path: &Path) -> impl Fn(opencv::Error) -> VideoError + '_ {
    move |e| VideoError::Decode {
        path: path.to_path_buf(),
        frame: 0,
        message: format!("drawing the overlay: {}", e.message),
    }
}

impl Overlay {
    /// Creates `path` for `width`×`height` frames at `fps`, drawing the mesh of `faces`.
    pub fn create(
        path: &Path,
        fps: f64,
        width: usize,
        height: usize,
        faces: &[[usize; 3]],
    ) -> Result<Self, VideoError> {
        let codec = match Codec::for_path(path) {
            Some(Codec::Mp4v) => Codec::Mp4v,
            _ => Codec::Mjpg,
        };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| VideoError::WriterOpen {
                path: path.to_path_buf(),
                codec,
                message: format!("cannot create its folder: {e}"),
            })?;
        }
        Ok(Self {
            writer: VideoWriter::create(path, fps, width, height, codec)?,
            edges: mesh_edges(faces),
            buf: vec![0; width * height * 3],
            width,
            height,
            path: path.to_path_buf(),
        })
    }

    /// Writes `frame` with the mesh at `vertices` (image pixels; non-finite vertices are
    /// skipped), `seq` and `status`.
    pub fn write(
        &mut self,
        frame: &FrameView<'_>,
        vertices: &[[f64; 2]],
        status: Status,
        seq: u64,
    ) -> Result<(), VideoError> {
        if frame.width() != self.width || frame.height() != self.height {
            return Err(VideoError::Decode {
                path: self.path.clone(),
                frame: seq,
                message: format!(
                    "frame of {}x{} for an overlay of {}x{}",
                    frame.width(),
                    frame.height(),
                    self.width,
                    self.height
                ),
            });
        }
        // The frame as packed BGR.
        let (w, data) = (self.width, frame.data());
        for y in 0..self.height {
            let row = &data[y * frame.stride()..];
            let out = &mut self.buf[y * w * 3..(y + 1) * w * 3];
            match frame.format() {
                PixelFormat::Gray8 => {
                    for (o, &g) in out.chunks_exact_mut(3).zip(&row[..w]) {
                        o.fill(g);
                    }
                }
                PixelFormat::Bgr8 => out.copy_from_slice(&row[..w * 3]),
            }
        }
        let path = self.path.clone();
        {
            let (rows, cols) = (self.height as i32, self.width as i32);
            let mut mat = Mat::new_rows_cols_with_bytes_mut::<Vec3b>(rows, cols, &mut self.buf)
                .map_err(cv(&path))?;
            let c = colour(status);
            let pt = |v: &[f64; 2]| {
                (v[0].is_finite() && v[1].is_finite() && v[0].abs() < 1e6 && v[1].abs() < 1e6)
                    .then(|| Point::new(v[0].round() as i32, v[1].round() as i32))
            };
            for [a, b] in &self.edges {
                if let (Some(p), Some(q)) =
                    (vertices.get(*a).and_then(pt), vertices.get(*b).and_then(pt))
                {
                    imgproc::line(&mut mat, p, q, c, 1, imgproc::LINE_AA, 0).map_err(cv(&path))?;
                }
            }
            let text = format!("frame {seq}  {}", status.as_str());
            for (thickness, shade) in [(3, Scalar::all(0.0)), (1, c)] {
                imgproc::put_text(
                    &mut mat,
                    &text,
                    Point::new(8, 22),
                    imgproc::FONT_HERSHEY_SIMPLEX,
                    0.6,
                    shade,
                    thickness,
                    imgproc::LINE_AA,
                    false,
                )
                .map_err(cv(&path))?;
            }
        }
        let view =
            FrameView::new(w, self.height, w * 3, PixelFormat::Bgr8, &self.buf).map_err(|e| {
                VideoError::Decode {
                    path: path.clone(),
                    frame: seq,
                    message: e.to_string(),
                }
            })?;
        self.writer.write(view)
    }

    /// Closes the file; returns its path.
    pub fn finish(self) -> Result<PathBuf, VideoError> {
        self.writer.finish()?;
        Ok(self.path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_triangle_side_is_drawn_once() {
        // Two triangles sharing the side 1–2: five distinct edges.
        let e = mesh_edges(&[[0, 1, 2], [2, 1, 3]]);
        assert_eq!(e, vec![[0, 1], [0, 2], [1, 2], [1, 3], [2, 3]]);
    }
}
