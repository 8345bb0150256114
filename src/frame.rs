//! Image frames as the tracker sees them: 8-bit gray or BGR pixels with any row stride.
//!
//! A [`FrameView`] borrows pixels from anywhere (a decoded video frame, a shared-memory
//! sample, an `image` buffer); a [`Frame`] owns them. Constructors check that the buffer
//! holds `stride * (height - 1) + width * channels` bytes, so a view can never be read out
//! of bounds, whatever a header claimed.

use thiserror::Error;

/// Pixel layout of a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum PixelFormat {
    /// One byte per pixel, luminance.
    Gray8,
    /// Three bytes per pixel in B, G, R order (OpenCV's default).
    Bgr8,
}

impl PixelFormat {
    /// Bytes per pixel.
    pub fn channels(self) -> usize {
        match self {
            PixelFormat::Gray8 => 1,
            PixelFormat::Bgr8 => 3,
        }
    }
}

/// Errors from building a frame over a buffer.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum FrameError {
    /// The buffer is smaller than the geometry needs.
    #[error("frame {width}x{height} ({format:?}, stride {stride}) needs {needed} bytes but the buffer has {got}")]
    TooSmall {
        /// Width in pixels.
        width: usize,
        /// Height in pixels.
        height: usize,
        /// Row stride in bytes.
        stride: usize,
        /// Pixel format.
        format: PixelFormat,
        /// Bytes the geometry needs.
        needed: usize,
        /// Bytes the buffer holds.
        got: usize,
    },
    /// The stride is shorter than one row of pixels, or a dimension is zero.
    #[error("bad frame geometry {width}x{height} with stride {stride} for {format:?}: stride must be >= width*channels and both dimensions > 0")]
    BadGeometry {
        /// Width in pixels.
        width: usize,
        /// Height in pixels.
        height: usize,
        /// Row stride in bytes.
        stride: usize,
        /// Pixel format.
        format: PixelFormat,
    },
}

/// Bytes needed for a frame of this geometry, or an error when the geometry is invalid.
pub fn required_len(
    width: usize,
    height: usize,
    stride: usize,
    format: PixelFormat,
) -> Result<usize, FrameError> {
    let row = width.checked_mul(format.channels());
    match row {
        Some(row) if width > 0 && height > 0 && stride >= row => stride
            .checked_mul(height - 1)
            .and_then(|v| v.checked_add(row))
            .ok_or(FrameError::BadGeometry {
                width,
                height,
                stride,
                format,
            }),
        _ => Err(FrameError::BadGeometry {
            width,
            height,
            stride,
            format,
        }),
    }
}

/// A borrowed frame.
#[derive(Debug, Clone, Copy)]
pub struct FrameView<'a> {
    width: usize,
    height: usize,
    stride: usize,
    format: PixelFormat,
    data: &'a [u8],
}

impl<'a> FrameView<'a> {
    /// A view over `data`, checked against the geometry.
    pub fn new(
        width: usize,
        height: usize,
        stride: usize,
        format: PixelFormat,
        data: &'a [u8],
    ) -> Result<Self, FrameError> {
        let needed = required_len(width, height, stride, format)?;
        if data.len() < needed {
            return Err(FrameError::TooSmall {
                width,
                height,
                stride,
                format,
                needed,
                got: data.len(),
            });
        }
        Ok(Self {
            width,
            height,
            stride,
            format,
            data,
        })
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }
    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }
    /// Row stride in bytes.
    pub fn stride(&self) -> usize {
        self.stride
    }
    /// Pixel format.
    pub fn format(&self) -> PixelFormat {
        self.format
    }
    /// The pixel bytes (at least `required_len` of them).
    pub fn data(&self) -> &'a [u8] {
        self.data
    }

    /// Luminance of pixel (x, y) in 0..=255 (BT.601 weights for BGR). Panics when out of
    /// range: callers index inside `width x height`.
    #[inline]
    pub fn luma(&self, x: usize, y: usize) -> f32 {
        match self.format {
            PixelFormat::Gray8 => self.data[y * self.stride + x] as f32,
            PixelFormat::Bgr8 => {
                let i = y * self.stride + 3 * x;
                0.114 * self.data[i] as f32
                    + 0.587 * self.data[i + 1] as f32
                    + 0.299 * self.data[i + 2] as f32
            }
        }
    }

    /// A packed copy of this frame, in its format (e.g. for another thread).
    pub fn to_owned_frame(&self) -> Frame {
        let row = self.width * self.format.channels();
        let mut data = Vec::with_capacity(row * self.height);
        for y in 0..self.height {
            data.extend_from_slice(&self.data[y * self.stride..y * self.stride + row]);
        }
        Frame {
            width: self.width,
            height: self.height,
            stride: row,
            format: self.format,
            data,
        }
    }

    /// A packed gray copy of this frame (stride = width).
    pub fn to_gray(&self) -> Frame {
        let mut out = vec![0u8; self.width * self.height];
        for y in 0..self.height {
            let row = &mut out[y * self.width..(y + 1) * self.width];
            match self.format {
                PixelFormat::Gray8 => {
                    row.copy_from_slice(&self.data[y * self.stride..y * self.stride + self.width])
                }
                PixelFormat::Bgr8 => {
                    for (x, px) in row.iter_mut().enumerate() {
                        *px = (self.luma(x, y) + 0.5).min(255.0) as u8;
                    }
                }
            }
        }
        Frame {
            width: self.width,
            height: self.height,
            stride: self.width,
            format: PixelFormat::Gray8,
            data: out,
        }
    }
}

/// An owned frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Row stride in bytes.
    pub stride: usize,
    /// Pixel format.
    pub format: PixelFormat,
    /// Pixel bytes, at least `required_len(width, height, stride, format)` of them.
    pub data: Vec<u8>,
}

impl Frame {
    /// A packed frame filled with `value`.
    pub fn filled(width: usize, height: usize, format: PixelFormat, value: u8) -> Self {
        let stride = width * format.channels();
        Self {
            width,
            height,
            stride,
            format,
            data: vec![value; stride * height],
        }
    }

    /// A checked view of this frame.
    pub fn view(&self) -> Result<FrameView<'_>, FrameError> {
        FrameView::new(
            self.width,
            self.height,
            self.stride,
            self.format,
            &self.data,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn view_rejects_short_buffers() {
        let data = vec![0u8; 10];
        let err = FrameView::new(4, 3, 4, PixelFormat::Gray8, &data).unwrap_err();
        assert_eq!(
            err,
            FrameError::TooSmall {
                width: 4,
                height: 3,
                stride: 4,
                format: PixelFormat::Gray8,
                needed: 12,
                got: 10
            }
        );
        assert!(FrameView::new(4, 3, 2, PixelFormat::Gray8, &data).is_err());
        assert!(FrameView::new(0, 3, 4, PixelFormat::Gray8, &data).is_err());
        // The last row needs no padding.
        let data = vec![0u8; 5 * 2 + 4];
        assert!(FrameView::new(4, 3, 5, PixelFormat::Gray8, &data).is_ok());
    }

    #[test]
    fn bgr_luma_and_gray_copy() {
        let f = Frame {
            width: 2,
            height: 1,
            stride: 8,
            format: PixelFormat::Bgr8,
            data: vec![255, 0, 0, 0, 0, 255, 9, 9],
        };
        let v = f.view().unwrap();
        assert!((v.luma(0, 0) - 0.114 * 255.0).abs() < 1e-3);
        assert!((v.luma(1, 0) - 0.299 * 255.0).abs() < 1e-3);
        let g = v.to_gray();
        assert_eq!(g.data, vec![29, 76]);
    }
}
