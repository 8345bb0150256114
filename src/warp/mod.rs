//! Shape-free image patches (SFIs) by piecewise affine warping: `x = W(g(b), Y)`.
//!
//! Each SFI is a fixed raster laid over the 2D frontal projection of the neutral Candide
//! model (base vertices, `τ_a = 0`, no shape units): template pixel `(i, j)` of a `w x h`
//! SFI sits at the model point `(x0 + (i + ½)·(x1 − x0)/w, y1 − (j + ½)·(y1 − y0)/h)` of the
//! SFI's model-space rectangle. A template pixel belongs to the patch when that point lies
//! inside a triangle of the mesh (the last such triangle in file order wins, so that the
//! eyeball and pupil surfaces added in Candide-3.1.4 cover the eye openings). For each
//! patch pixel its triangle and barycentric coordinates `λ` are computed once; the warp then
//! maps it to the image point `Σ λ_i p_i(b)` of the projected vertices and samples the
//! frame's luminance there bilinearly. Per triangle the map is affine, so the warp computes
//! six coefficients per triangle and four multiply-adds per pixel.
//!
//! The three SFIs of the paper, with their rectangles (model units) and covered features:
//! - `pose`, 96x72: x ∈ [−0.61, 0.61], y ∈ [−0.86, 0.70]: the whole face from the chin
//!   to the upper forehead (hair line excluded);
//! - `upper`, 86x28: x ∈ [−0.56, 0.56], y ∈ [0.06, 0.46]: eyebrows and eyes;
//! - `mouth`, 88x42: x ∈ [−0.40, 0.40], y ∈ [−0.74, −0.32]: lips, mouth corners and the
//!   upper chin (room for the jaw drop).
//!
//! Samples that fall outside the frame take the nearest edge pixel and are counted in
//! [`WarpStats::outside`]; nothing is ever read out of bounds.
//!
//! On x86-64 CPUs with AVX2 (detected at run time) the runs that lie inside the frame are
//! sampled eight pixels at a time, and the patch moments too, with the same arithmetic as
//! the scalar code: the results are identical bits on any CPU.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::frame::{FrameView, PixelFormat};
use crate::model::FaceModel;

#[cfg(target_arch = "x86_64")]
mod simd;

/// Errors building or applying a warp.
#[derive(Debug, Error)]
pub enum WarpError {
    /// The SFI specification is unusable.
    #[error("SFI `{name}`: {message}")]
    BadSpec {
        /// SFI name.
        name: String,
        /// What is wrong.
        message: String,
    },
    /// Output buffer or vertex list of the wrong length.
    #[error("warp `{name}`: {what} has length {got}, expected {expected}")]
    Length {
        /// SFI name.
        name: String,
        /// Which buffer.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Actual length.
        got: usize,
    },
}

/// Which part of the face an SFI covers, and its raster.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SfiSpec {
    /// Name (`pose`, `upper`, `mouth`).
    pub name: String,
    /// Raster width in pixels.
    pub width: usize,
    /// Raster height in pixels.
    pub height: usize,
    /// Model-space rectangle `[x0, x1, y0, y1]` of the neutral frontal model.
    pub region: [f64; 4],
}

impl SfiSpec {
    /// The paper's SFI_1 (pose, 96x72).
    pub fn pose() -> Self {
        Self {
            name: "pose".into(),
            width: 96,
            height: 72,
            region: [-0.61, 0.61, -0.86, 0.70],
        }
    }
    /// The paper's SFI_2 (eyebrows and eyes, 86x28).
    pub fn upper() -> Self {
        Self {
            name: "upper".into(),
            width: 86,
            height: 28,
            region: [-0.56, 0.56, 0.06, 0.46],
        }
    }
    /// The paper's SFI_3 (mouth, 88x42).
    pub fn mouth() -> Self {
        Self {
            name: "mouth".into(),
            width: 88,
            height: 42,
            region: [-0.40, 0.40, -0.74, -0.32],
        }
    }
}

/// Photometric normalisation of a patch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Normalisation {
    /// Raw brightness (0..255), as in the paper.
    Raw,
    /// Zero mean, unit variance over the patch.
    ZeroMeanUnitVar,
}

/// Per-warp counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WarpStats {
    /// Samples that fell outside the frame (clamped to the edge).
    pub outside: usize,
}

/// A run of patch pixels that share one triangle.
#[derive(Debug, Clone)]
struct TriRun {
    face: usize,
    tri: [usize; 3],
    /// Template-to-barycentric affine map: λ_b = m[0]·s + m[1]·t + m[2],
    /// λ_c = m[3]·s + m[4]·t + m[5], λ_a = 1 − λ_b − λ_c, with (s, t) the pixel index.
    m: [f64; 6],
    start: usize,
    end: usize,
}

/// A precomputed SFI template: which pixels, which triangles, which barycentrics.
#[derive(Debug, Clone)]
pub struct Template {
    spec: SfiSpec,
    runs: Vec<TriRun>,
    /// Template pixel coordinates (i, j) of each patch pixel, grouped by triangle.
    coords: Vec<[f32; 2]>,
    /// The same coordinates split into two arrays (i, then j), for the AVX2 samplers,
    /// each followed by [`PAD`] zeros so that a run's last group of eight loads whole.
    cs: Vec<f32>,
    ct: Vec<f32>,
    /// For each raster pixel, its patch index or `u32::MAX`.
    mask: Vec<u32>,
}

impl Template {
    /// Builds the template of `spec` over `model`'s neutral frontal projection.
    pub fn new(model: &FaceModel, spec: &SfiSpec) -> Result<Self, WarpError> {
        let bad = |m: &str| WarpError::BadSpec {
            name: spec.name.clone(),
            message: m.to_string(),
        };
        let [x0, x1, y0, y1] = spec.region;
        if spec.width == 0 || spec.height == 0 || spec.width * spec.height > 1 << 22 {
            return Err(bad("width and height must be between 1 and 2048x2048"));
        }
        if !(x1 > x0 && y1 > y0) || spec.region.iter().any(|v| !v.is_finite()) {
            return Err(bad(
                "region must be [x0, x1, y0, y1] with x1 > x0 and y1 > y0",
            ));
        }
        let (w, h) = (spec.width, spec.height);
        let sx = (x1 - x0) / w as f64;
        let sy = (y1 - y0) / h as f64;
        // Template-space vertex positions (pixel index units): s = (x - x0)/sx - 1/2.
        let tv: Vec<[f64; 2]> = model
            .wfm
            .vertices
            .iter()
            .map(|v| [(v[0] - x0) / sx - 0.5, (y1 - v[1]) / sy - 0.5])
            .collect();
        let faces = model.faces();
        let mut owner = vec![u32::MAX; w * h];
        for (fi, f) in faces.iter().enumerate() {
            let [a, b, c] = f.map(|i| tv[i]);
            let det = (b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1]);
            if det.abs() < 1e-12 {
                continue;
            }
            let lo_s = a[0].min(b[0]).min(c[0]).floor().max(0.0) as usize;
            let hi_s = (a[0].max(b[0]).max(c[0]).ceil().max(0.0) as usize).min(w - 1);
            let lo_t = a[1].min(b[1]).min(c[1]).floor().max(0.0) as usize;
            let hi_t = (a[1].max(b[1]).max(c[1]).ceil().max(0.0) as usize).min(h - 1);
            for t in lo_t..=hi_t {
                for s in lo_s..=hi_s {
                    let (ps, pt) = (s as f64, t as f64);
                    let lb = ((ps - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (pt - a[1])) / det;
                    let lc = ((b[0] - a[0]) * (pt - a[1]) - (ps - a[0]) * (b[1] - a[1])) / det;
                    let la = 1.0 - lb - lc;
                    let eps = -1e-9;
                    if la >= eps && lb >= eps && lc >= eps {
                        owner[t * w + s] = fi as u32;
                    }
                }
            }
        }
        let mut runs = Vec::new();
        let mut coords = Vec::new();
        let mut mask = vec![u32::MAX; w * h];
        for (fi, f) in faces.iter().enumerate() {
            let start = coords.len();
            for (k, o) in owner.iter().enumerate() {
                if *o == fi as u32 {
                    mask[k] = coords.len() as u32;
                    coords.push([(k % w) as f32, (k / w) as f32]);
                }
            }
            if coords.len() > start {
                let [a, b, c] = f.map(|i| tv[i]);
                let det = (b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1]);
                // λb = ((s-a0)(c1-a1) - (c0-a0)(t-a1))/det ; λc = ((b0-a0)(t-a1) - (s-a0)(b1-a1))/det
                let m = [
                    (c[1] - a[1]) / det,
                    -(c[0] - a[0]) / det,
                    (-a[0] * (c[1] - a[1]) + (c[0] - a[0]) * a[1]) / det,
                    -(b[1] - a[1]) / det,
                    (b[0] - a[0]) / det,
                    (-(b[0] - a[0]) * a[1] + a[0] * (b[1] - a[1])) / det,
                ];
                runs.push(TriRun {
                    face: fi,
                    tri: *f,
                    m,
                    start,
                    end: coords.len(),
                });
            }
        }
        if coords.is_empty() {
            return Err(bad("the region covers no triangle of the model"));
        }
        Ok(Self {
            spec: spec.clone(),
            runs,
            cs: coords.iter().map(|c| c[0]).chain([0.0; PAD]).collect(),
            ct: coords.iter().map(|c| c[1]).chain([0.0; PAD]).collect(),
            coords,
            mask,
        })
    }

    /// The specification.
    pub fn spec(&self) -> &SfiSpec {
        &self.spec
    }

    /// Number of patch pixels (the length of a patch vector).
    pub fn len(&self) -> usize {
        self.coords.len()
    }

    /// True when the template has no pixel (never for a built template).
    pub fn is_empty(&self) -> bool {
        self.coords.is_empty()
    }

    /// Triangles (by file index order of appearance) that the patch uses.
    pub fn triangles(&self) -> Vec<[usize; 3]> {
        self.runs.iter().map(|r| r.tri).collect()
    }

    /// `(face index, start, end)` of each run of patch pixels that share one triangle.
    pub fn runs(&self) -> impl Iterator<Item = (usize, std::ops::Range<usize>)> + '_ {
        self.runs.iter().map(|r| (r.face, r.start..r.end))
    }

    /// Raster-to-patch index map (`u32::MAX` where the raster has no patch pixel).
    pub fn mask(&self) -> &[u32] {
        &self.mask
    }

    /// Template pixel `(i, j)` of each patch pixel.
    pub fn coords(&self) -> &[[f32; 2]] {
        &self.coords
    }

    /// Barycentric coordinates and triangle of every patch pixel (for tests and rendering).
    pub fn barycentrics(&self) -> Vec<([usize; 3], [f64; 3])> {
        let mut out = Vec::with_capacity(self.len());
        for r in &self.runs {
            for c in &self.coords[r.start..r.end] {
                let (s, t) = (c[0] as f64, c[1] as f64);
                let lb = r.m[0] * s + r.m[1] * t + r.m[2];
                let lc = r.m[3] * s + r.m[4] * t + r.m[5];
                out.push((r.tri, [1.0 - lb - lc, lb, lc]));
            }
        }
        out
    }

    /// Warps `frame` under the projected vertices `pts` (image pixels, all 113) into
    /// `out` (length [`Template::len`]), with the chosen normalisation.
    pub fn warp(
        &self,
        frame: &FrameView<'_>,
        pts: &[[f64; 2]],
        norm: Normalisation,
        out: &mut [f32],
    ) -> Result<WarpStats, WarpError> {
        let stats = self.warp_raw(frame, pts, out)?;
        if norm == Normalisation::ZeroMeanUnitVar {
            normalise(out);
        }
        Ok(stats)
    }

    /// Warps into `out` and returns the residual `normalise(x) − x_ref` in place, in one
    /// pass after the sampling (the tracker's hot path).
    pub fn warp_residual(
        &self,
        frame: &FrameView<'_>,
        pts: &[[f64; 2]],
        norm: Normalisation,
        x_ref: &[f32],
        out: &mut [f32],
    ) -> Result<WarpStats, WarpError> {
        if x_ref.len() != self.len() {
            return Err(WarpError::Length {
                name: self.spec.name.clone(),
                what: "reference patch",
                expected: self.len(),
                got: x_ref.len(),
            });
        }
        let stats = self.warp_raw(frame, pts, out)?;
        let (m, i) = match norm {
            Normalisation::Raw => (0.0, 1.0),
            Normalisation::ZeroMeanUnitVar => moments(out),
        };
        for (x, r) in out.iter_mut().zip(x_ref) {
            *x = (*x - m) * i - r;
        }
        Ok(stats)
    }

    /// Warps raw luminance (no normalisation) into `out`.
    pub fn warp_raw(
        &self,
        frame: &FrameView<'_>,
        pts: &[[f64; 2]],
        out: &mut [f32],
    ) -> Result<WarpStats, WarpError> {
        if out.len() != self.len() {
            return Err(WarpError::Length {
                name: self.spec.name.clone(),
                what: "output patch",
                expected: self.len(),
                got: out.len(),
            });
        }
        let needed = self.runs.iter().flat_map(|r| r.tri).max().unwrap_or(0) + 1;
        if pts.len() < needed {
            return Err(WarpError::Length {
                name: self.spec.name.clone(),
                what: "projected vertices",
                expected: needed,
                got: pts.len(),
            });
        }
        let mut stats = WarpStats::default();
        let (w, h) = (frame.width() as f64, frame.height() as f64);
        // The AVX2 samplers index the frame with i32 and read whole 32-bit words.
        let simd = simd_available() && frame.data().len() < (i32::MAX as usize) - 8;
        for r in &self.runs {
            let [a, b, c] = r.tri.map(|i| pts[i]);
            // u = a + λb (b - a) + λc (c - a) with λ affine in (s, t).
            let du = [b[0] - a[0], c[0] - a[0]];
            let dv = [b[1] - a[1], c[1] - a[1]];
            let au = [
                (du[0] * r.m[0] + du[1] * r.m[3]) as f32,
                (du[0] * r.m[1] + du[1] * r.m[4]) as f32,
                (a[0] + du[0] * r.m[2] + du[1] * r.m[5]) as f32,
            ];
            let av = [
                (dv[0] * r.m[0] + dv[1] * r.m[3]) as f32,
                (dv[0] * r.m[1] + dv[1] * r.m[4]) as f32,
                (a[1] + dv[0] * r.m[2] + dv[1] * r.m[5]) as f32,
            ];
            let range = r.start..r.end;
            let dst = &mut out[range.clone()];
            // The run's pixels lie inside the image triangle: when its three corners are
            // at least one pixel inside the frame, no sample needs clamping.
            let inside = |p: [f64; 2]| {
                p[0] >= 1e-3 && p[1] >= 1e-3 && p[0] < w - 1.0 - 1e-3 && p[1] < h - 1.0 - 1e-3
            };
            let safe = inside(a) && inside(b) && inside(c);
            // The AVX2 samplers read 32-bit words where the scalar ones read bytes: one
            // more row of margin at the bottom keeps those words inside the frame.
            let simd = simd && safe && a[1].max(b[1]).max(c[1]) < h - 2.0;
            let coords = Coords {
                pairs: &self.coords[range.clone()],
                s: &self.cs[range.start..],
                t: &self.ct[range.start..],
            };
            stats.outside += match frame.format() {
                PixelFormat::Gray8 if safe => {
                    sample_run_gray_inside(frame, coords, au, av, simd, dst);
                    0
                }
                PixelFormat::Gray8 => sample_run_gray(frame, coords.pairs, au, av, dst),
                PixelFormat::Bgr8 if simd => {
                    sample_run_bgr_inside(frame, coords, au, av, dst);
                    0
                }
                PixelFormat::Bgr8 => sample_run_generic(frame, coords.pairs, au, av, dst),
            };
        }
        Ok(stats)
    }
}

/// Zero mean, unit variance in place (a constant patch becomes all zeros).
pub fn normalise(x: &mut [f32]) {
    let (m, i) = moments(x);
    for v in x.iter_mut() {
        *v = (*v - m) * i;
    }
}

/// The mean and the inverse standard deviation of `x` (0 for a constant or empty patch).
pub fn moments(x: &[f32]) -> (f32, f32) {
    let n = x.len() as f64;
    if n == 0.0 {
        return (0.0, 0.0);
    }
    // One pass for both moments, in f64 over 8 lanes (patch values are 0..255, so the
    // single-pass variance loses nothing measurable at these sizes).
    let (s, ss, rest) = moment_lanes(x);
    let mut sum: f64 = s.iter().sum();
    let mut sum2: f64 = ss.iter().sum();
    for v in rest {
        sum += *v as f64;
        sum2 += (*v as f64) * (*v as f64);
    }
    let mean = sum / n;
    let var = (sum2 / n - mean * mean).max(0.0);
    let inv = if var > 1e-12 { 1.0 / var.sqrt() } else { 0.0 };
    (mean as f32, inv as f32)
}

/// The eight lane sums of values and of squares of `moments` (lane `k` takes
/// `x[k], x[k + 8], …` in order) and the values after the last whole group of eight.
fn moment_lanes(x: &[f32]) -> ([f64; 8], [f64; 8], &[f32]) {
    #[cfg(target_arch = "x86_64")]
    if simd_available() {
        // SAFETY: the CPU has AVX2.
        return unsafe { simd::moment_lanes(x) };
    }
    let (mut s, mut ss) = ([0.0f64; 8], [0.0f64; 8]);
    let (chunks, rest) = x.as_chunks::<8>();
    for c in chunks {
        for k in 0..8 {
            let v = c[k] as f64;
            s[k] += v;
            ss[k] += v * v;
        }
    }
    (s, ss, rest)
}

#[inline]
fn clamp_coord(u: f32, max: f32, outside: &mut usize) -> f32 {
    // NaN (a vertex behind the camera) also lands here.
    if u >= 0.0 && u <= max {
        u
    } else {
        *outside += 1;
        if u > max {
            max
        } else {
            0.0
        }
    }
}

/// Sub-pixel resolution of the fast sampler: positions are quantised to 1/1024 pixel.
const FRAC_BITS: u32 = 10;

/// Zeros after the template's split coordinates (see [`Template`]'s `cs`, `ct`).
const PAD: usize = 8;

/// The template coordinates of one run: its pairs, and the split coordinates from the
/// run's start to the end of the padded arrays.
#[derive(Clone, Copy)]
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
struct Coords<'a> {
    pairs: &'a [[f32; 2]],
    s: &'a [f32],
    t: &'a [f32],
}

/// Whether the AVX2 samplers can run (x86-64 CPUs with AVX2, detected at run time).
#[inline]
fn simd_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        simd::available() && !crate::dispatch::scalar_forced()
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Bilinear sampling of a run whose samples are all inside `[0, w−1) x [0, h−1)`, in
/// fixed point (positions to 1/1024 pixel, exact integer interpolation of the 8-bit taps).
/// With `simd` (AVX2 available, the run one more row above the frame's bottom, the frame
/// indexable by i32) eight pixels at a time, with identical results.
fn sample_run_gray_inside(
    frame: &FrameView<'_>,
    coords: Coords<'_>,
    au: [f32; 3],
    av: [f32; 3],
    simd: bool,
    dst: &mut [f32],
) {
    let data = frame.data();
    let stride = frame.stride();
    let one = (1i32 << FRAC_BITS) as f32;
    let mask = (1i32 << FRAC_BITS) - 1;
    let scale = 1.0 / (1u64 << (2 * FRAC_BITS)) as f32;
    let (au, av) = (au.map(|a| a * one), av.map(|a| a * one));
    // SAFETY: `simd` is only true when the CPU has AVX2 and data.len() + 8 < i32::MAX
    // (see `warp_raw`); a gray view has stride <= data.len() unless it is one row high,
    // and then `simd` is false (the run must lie above row h − 2).
    #[cfg(target_arch = "x86_64")]
    if simd && unsafe { simd::gray_inside(data, stride, coords.s, coords.t, au, av, dst) } {
        return;
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = simd;
    for (c, o) in coords.pairs.iter().zip(dst.iter_mut()) {
        // Positive (the caller checked), so adding ½ and truncating rounds to nearest.
        let u = (au[0] * c[0] + au[1] * c[1] + au[2] + 0.5) as i32;
        let v = (av[0] * c[0] + av[1] * c[1] + av[2] + 0.5) as i32;
        let (x0, y0) = ((u >> FRAC_BITS) as usize, (v >> FRAC_BITS) as usize);
        let (fx, fy) = (u & mask, v & mask);
        let i = y0 * stride + x0;
        debug_assert!(i + stride + 1 < data.len());
        // SAFETY: the caller checked that the run's three image corners lie in
        // [1e-3, w−1) x [1e-3, h−1); every sample is a convex combination of them, so
        // 0 <= x0 < w−1 and 0 <= y0 < h−1, hence i + stride + 1 <= (h−1)·stride + w − 1,
        // which is below data.len() (FrameView guarantees (h−1)·stride + w bytes).
        let (p00, p01, p10, p11) = unsafe {
            (
                *data.get_unchecked(i) as i32,
                *data.get_unchecked(i + 1) as i32,
                *data.get_unchecked(i + stride) as i32,
                *data.get_unchecked(i + stride + 1) as i32,
            )
        };
        // At most 255·2^20 < 2^31: no overflow.
        let top = (p00 << FRAC_BITS) + (p01 - p00) * fx;
        let bot = (p10 << FRAC_BITS) + (p11 - p10) * fx;
        *o = ((top << FRAC_BITS) + (bot - top) * fy) as f32 * scale;
    }
}

/// A BGR run whose samples are all inside `[0, w−1) x [0, h−1)` (and one more row above
/// the bottom), on a CPU with AVX2: eight pixels at a time, with the results of
/// [`sample_run_generic`] (which it falls back to if the AVX2 kernel declines).
fn sample_run_bgr_inside(
    frame: &FrameView<'_>,
    coords: Coords<'_>,
    au: [f32; 3],
    av: [f32; 3],
    dst: &mut [f32],
) {
    // SAFETY: the caller only comes here when the CPU has AVX2 and
    // data.len() + 8 < i32::MAX (see `warp_raw`); a BGR view of at least two rows has
    // stride <= data.len().
    #[cfg(target_arch = "x86_64")]
    if unsafe {
        simd::bgr_inside(
            frame.data(),
            frame.stride(),
            coords.s,
            coords.t,
            au,
            av,
            dst,
        )
    } {
        return;
    }
    sample_run_generic(frame, coords.pairs, au, av, dst);
}

fn sample_run_gray(
    frame: &FrameView<'_>,
    coords: &[[f32; 2]],
    au: [f32; 3],
    av: [f32; 3],
    dst: &mut [f32],
) -> usize {
    let data = frame.data();
    let stride = frame.stride();
    let wmax = (frame.width() - 1) as f32;
    let hmax = (frame.height() - 1) as f32;
    let (w1, h1) = (frame.width() - 1, frame.height() - 1);
    let mut outside = 0usize;
    for (c, o) in coords.iter().zip(dst.iter_mut()) {
        let mut flag = 0usize;
        let u = clamp_coord(au[0] * c[0] + au[1] * c[1] + au[2], wmax, &mut flag);
        let v = clamp_coord(av[0] * c[0] + av[1] * c[1] + av[2], hmax, &mut flag);
        outside += (flag > 0) as usize;
        let x0 = u as usize;
        let y0 = v as usize;
        let fx = u - x0 as f32;
        let fy = v - y0 as f32;
        let x1 = (x0 + 1).min(w1);
        let y1 = (y0 + 1).min(h1);
        let r0 = y0 * stride;
        let r1 = y1 * stride;
        // In bounds: x0, x1 <= width-1 and y0, y1 <= height-1, and the view guarantees
        // (height-1)*stride + width bytes.
        let p00 = data[r0 + x0] as f32;
        let p01 = data[r0 + x1] as f32;
        let p10 = data[r1 + x0] as f32;
        let p11 = data[r1 + x1] as f32;
        let top = p00 + (p01 - p00) * fx;
        let bot = p10 + (p11 - p10) * fx;
        *o = top + (bot - top) * fy;
    }
    outside
}

fn sample_run_generic(
    frame: &FrameView<'_>,
    coords: &[[f32; 2]],
    au: [f32; 3],
    av: [f32; 3],
    dst: &mut [f32],
) -> usize {
    let wmax = (frame.width() - 1) as f32;
    let hmax = (frame.height() - 1) as f32;
    let (w1, h1) = (frame.width() - 1, frame.height() - 1);
    let mut outside = 0usize;
    for (c, o) in coords.iter().zip(dst.iter_mut()) {
        let mut flag = 0usize;
        let u = clamp_coord(au[0] * c[0] + au[1] * c[1] + au[2], wmax, &mut flag);
        let v = clamp_coord(av[0] * c[0] + av[1] * c[1] + av[2], hmax, &mut flag);
        outside += (flag > 0) as usize;
        let x0 = u as usize;
        let y0 = v as usize;
        let fx = u - x0 as f32;
        let fy = v - y0 as f32;
        let x1 = (x0 + 1).min(w1);
        let y1 = (y0 + 1).min(h1);
        let top = frame.luma(x0, y0) + (frame.luma(x1, y0) - frame.luma(x0, y0)) * fx;
        let bot = frame.luma(x0, y1) + (frame.luma(x1, y1) - frame.luma(x0, y1)) * fx;
        *o = top + (bot - top) * fy;
    }
    outside
}

/// The three SFI templates of the tracker, built once per model.
#[derive(Debug, Clone)]
pub struct Templates {
    /// In the order given (default: pose, upper, mouth).
    pub sfis: Vec<Template>,
}

impl Templates {
    /// Builds one template per spec.
    pub fn new(model: &FaceModel, specs: &[SfiSpec]) -> Result<Self, WarpError> {
        Ok(Self {
            sfis: specs
                .iter()
                .map(|s| Template::new(model, s))
                .collect::<Result<_, _>>()?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::Frame;
    use crate::model::{Camera, N_POSE, N_STATE, N_VERTICES};

    fn model() -> FaceModel {
        FaceModel::load_default(None).unwrap()
    }

    #[test]
    fn templates_cover_their_features() {
        let m = model();
        let pose = Template::new(&m, &SfiSpec::pose()).unwrap();
        let upper = Template::new(&m, &SfiSpec::upper()).unwrap();
        let mouth = Template::new(&m, &SfiSpec::mouth()).unwrap();
        // Most of each raster is covered by the mesh.
        assert!(pose.len() > 5500 && pose.len() <= 96 * 72, "{}", pose.len());
        assert!(
            upper.len() > 2200 && upper.len() <= 86 * 28,
            "{}",
            upper.len()
        );
        assert!(
            mouth.len() > 3500 && mouth.len() <= 88 * 42,
            "{}",
            mouth.len()
        );
        let uses = |t: &Template, v: usize| t.triangles().iter().any(|f| f.contains(&v));
        // Pupils (67, 69), eyebrows (16, 49) in the upper SFI; lips (7, 8, 31, 64) in the mouth.
        for v in [67, 69, 16, 49, 21, 54] {
            assert!(uses(&upper, v), "upper SFI misses vertex {v}");
        }
        for v in [7, 8, 31, 64, 87] {
            assert!(uses(&mouth, v), "mouth SFI misses vertex {v}");
        }
        // Barycentrics sum to 1 and are non-negative.
        for (_, l) in pose.barycentrics() {
            assert!((l[0] + l[1] + l[2] - 1.0).abs() < 1e-9);
            assert!(l.iter().all(|&x| x > -1e-6));
        }
    }

    #[test]
    fn warp_samples_at_the_barycentric_image_point() {
        // Every patch pixel must equal the bilinear interpolation of the frame at
        // Σ λ_i p_i, computed independently here in f64.
        let m = model();
        let t = Template::new(&m, &SfiSpec::pose()).unwrap();
        let (w, h) = (320usize, 240usize);
        let mut f = Frame::filled(w, h, PixelFormat::Gray8, 0);
        for y in 0..h {
            for x in 0..w {
                f.data[y * w + x] = ((x * 7 + y * 13) % 251) as u8;
            }
        }
        let gs = m.shape(&[]);
        let cam = Camera::for_image(w, h);
        let mut b = [0.0; N_STATE];
        b[1] = 0.2;
        b[5] = 5.0;
        let mut pts = vec![[0.0; 2]; N_VERTICES];
        m.project(&gs, &b, &cam, &mut pts);
        let mut out = vec![0.0f32; t.len()];
        let st = t
            .warp(&f.view().unwrap(), &pts, Normalisation::Raw, &mut out)
            .unwrap();
        assert_eq!(st.outside, 0);
        let view = f.view().unwrap();
        for (k, (tri, l)) in t.barycentrics().iter().enumerate().step_by(97) {
            let u: f64 = (0..3).map(|i| l[i] * pts[tri[i]][0]).sum();
            let v: f64 = (0..3).map(|i| l[i] * pts[tri[i]][1]).sum();
            let (x0, y0) = (u.floor() as usize, v.floor() as usize);
            let (fx, fy) = (u - x0 as f64, v - y0 as f64);
            let p = |x: usize, y: usize| view.luma(x, y) as f64;
            let want = (1.0 - fy) * ((1.0 - fx) * p(x0, y0) + fx * p(x0 + 1, y0))
                + fy * ((1.0 - fx) * p(x0, y0 + 1) + fx * p(x0 + 1, y0 + 1));
            // Positions are rounded to 1/1024 px: the error is at most (|gx| + |gy|)/2048,
            // with gradients up to 250 levels/px where the pattern wraps.
            assert!(
                (out[k] as f64 - want).abs() < 0.25,
                "pixel {k}: {} vs {want}",
                out[k]
            );
        }
    }

    #[test]
    fn gray_and_bgr_agree_and_any_stride() {
        let m = model();
        let t = Template::new(&m, &SfiSpec::mouth()).unwrap();
        let (w, h) = (200usize, 150usize);
        let stride = 3 * w + 7;
        let mut bgr = vec![0u8; stride * h];
        let mut gray = vec![0u8; (w + 3) * h];
        let mut s = 12345u64;
        for y in 0..h {
            for x in 0..w {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let g = (s >> 56) as u8;
                bgr[y * stride + 3 * x..y * stride + 3 * x + 3].copy_from_slice(&[g, g, g]);
                gray[y * (w + 3) + x] = g;
            }
        }
        let fb = FrameView::new(w, h, stride, PixelFormat::Bgr8, &bgr).unwrap();
        let fg = FrameView::new(w, h, w + 3, PixelFormat::Gray8, &gray).unwrap();
        let gs = m.shape(&[]);
        let cam = Camera::for_image(w, h);
        let mut b = [0.0; N_STATE];
        b[5] = 3.0;
        let mut pts = vec![[0.0; 2]; N_VERTICES];
        m.project(&gs, &b, &cam, &mut pts);
        let mut o1 = vec![0.0f32; t.len()];
        let mut o2 = vec![0.0f32; t.len()];
        t.warp(&fb, &pts, Normalisation::Raw, &mut o1).unwrap();
        t.warp(&fg, &pts, Normalisation::Raw, &mut o2).unwrap();
        for (a, b) in o1.iter().zip(&o2) {
            // The gray fast path rounds positions to 1/1024 px: the error is at most
            // (|gx| + |gy|)/2048 with noise gradients up to 255 levels/px.
            assert!((a - b).abs() < 0.26, "{a} vs {b}");
        }
    }

    /// Random frames (gray and colour BGR, padded strides) and poses from centred to
    /// partly outside the frame: the AVX2 samplers (where the CPU has them) and the scalar
    /// ones give identical bits and identical outside counts.
    #[test]
    fn simd_and_scalar_samplers_agree_bit_for_bit() {
        let m = model();
        let templates =
            Templates::new(&m, &[SfiSpec::pose(), SfiSpec::upper(), SfiSpec::mouth()]).unwrap();
        let (w, h) = (160usize, 120usize);
        let mut rng = 0x1234_5678u64;
        let mut next = || {
            rng = rng
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (rng >> 33) as u32
        };
        let gstride = w + 5;
        let cstride = 3 * w + 2;
        // The buffers are exactly as long as the views need, so reads past the last
        // pixel would be caught by the bounds of the slice.
        let gray: Vec<u8> = (0..gstride * (h - 1) + w).map(|_| next() as u8).collect();
        let bgr: Vec<u8> = (0..cstride * (h - 1) + 3 * w)
            .map(|_| next() as u8)
            .collect();
        let fg = FrameView::new(w, h, gstride, PixelFormat::Gray8, &gray).unwrap();
        let fb = FrameView::new(w, h, cstride, PixelFormat::Bgr8, &bgr).unwrap();
        let gs = m.shape(&[]);
        let cam = Camera::for_image(w, h);
        let mut pts = vec![[0.0; 2]; N_VERTICES];
        for trial in 0..40 {
            let mut b = [0.0; N_STATE];
            let mut r = |amp: f64| amp * ((next() as f64 / u32::MAX as f64) * 2.0 - 1.0);
            b[0] = r(0.3);
            b[1] = r(0.6);
            b[2] = r(0.3);
            // Later trials move the face towards and across the frame's edges.
            b[3] = r(0.2 + 0.03 * trial as f64);
            b[4] = r(0.2 + 0.03 * trial as f64);
            b[5] = 2.5 + r(0.8);
            for v in b[N_POSE..].iter_mut() {
                *v = r(0.8);
            }
            m.project(&gs, &b, &cam, &mut pts);
            for t in &templates.sfis {
                for f in [&fg, &fb] {
                    let mut fast = vec![0.0f32; t.len()];
                    let mut slow = vec![0.0f32; t.len()];
                    let sf = t.warp_raw(f, &pts, &mut fast).unwrap();
                    let ss =
                        crate::dispatch::with_scalar(|| t.warp_raw(f, &pts, &mut slow)).unwrap();
                    assert_eq!(sf, ss, "trial {trial}");
                    for (k, (a, b)) in fast.iter().zip(&slow).enumerate() {
                        assert_eq!(
                            a.to_bits(),
                            b.to_bits(),
                            "trial {trial}, {:?}, pixel {k}: {a} vs {b}",
                            f.format()
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn outside_samples_are_clamped_and_counted() {
        let m = model();
        let t = Template::new(&m, &SfiSpec::upper()).unwrap();
        let f = Frame::filled(64, 48, PixelFormat::Gray8, 77);
        let gs = m.shape(&[]);
        let cam = Camera::for_image(64, 48);
        let mut b = [0.0; N_STATE];
        b[3] = 100.0; // far to the right of the frame
        b[5] = 3.0;
        let mut pts = vec![[0.0; 2]; N_VERTICES];
        m.project(&gs, &b, &cam, &mut pts);
        let mut out = vec![0.0f32; t.len()];
        let st = t
            .warp(&f.view().unwrap(), &pts, Normalisation::Raw, &mut out)
            .unwrap();
        assert_eq!(st.outside, t.len());
        assert!(out.iter().all(|&v| v == 77.0));
        // NaN vertices (behind the camera) are clamped too, never read out of bounds.
        let nan = vec![[f64::NAN; 2]; N_VERTICES];
        let st = t
            .warp(&f.view().unwrap(), &nan, Normalisation::Raw, &mut out)
            .unwrap();
        assert_eq!(st.outside, t.len());
        assert!(t
            .warp(&f.view().unwrap(), &pts[..10], Normalisation::Raw, &mut out)
            .is_err());
        assert!(t
            .warp(&f.view().unwrap(), &pts, Normalisation::Raw, &mut out[1..])
            .is_err());
    }

    #[test]
    fn simd_and_scalar_moments_agree_bit_for_bit() {
        let mut rng = 99u64;
        for n in [0usize, 1, 7, 8, 9, 100, 2408, 5896] {
            let x: Vec<f32> = (0..n)
                .map(|_| {
                    rng = rng
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    (rng >> 40) as f32 / 65536.0
                })
                .collect();
            let bits = |(s, ss, rest): ([f64; 8], [f64; 8], &[f32])| {
                (s.map(f64::to_bits), ss.map(f64::to_bits), rest.len())
            };
            let fast = bits(moment_lanes(&x));
            let slow = bits(crate::dispatch::with_scalar(|| moment_lanes(&x)));
            assert_eq!(fast, slow, "n = {n}");
        }
    }

    #[test]
    fn normalisation_is_zero_mean_unit_variance() {
        let mut x = vec![1.0f32, 2.0, 3.0, 4.0];
        normalise(&mut x);
        let mean: f32 = x.iter().sum::<f32>() / 4.0;
        let var: f32 = x.iter().map(|v| v * v).sum::<f32>() / 4.0;
        assert!(mean.abs() < 1e-6 && (var - 1.0).abs() < 1e-5);
        let mut c = vec![5.0f32; 3];
        normalise(&mut c);
        assert_eq!(c, vec![0.0; 3]);
    }
}
