//! 68-point facial landmarks: inference of dlib's shape predictor (an ensemble of
//! regression trees, Kazemi & Sullivan 2014) in Rust, from dlib's own model file.
//!
//! [`ShapePredictor::load`] reads a dlib `.dat` (format in [`dat`]); by default Debian's
//! `libdlib-data` file [`DEFAULT_PATH`], overridden by the environment variable
//! [`PATH_ENV`] or a `--landmarks PATH` flag ([`model_path`]). A loaded predictor is
//! immutable (`Send + Sync`): load it once and call [`ShapePredictor::predict`] from any
//! thread, on any frame, as often as needed.
//!
//! One prediction, as dlib computes it: the shape starts at the model's mean shape in the
//! unit box; each cascade level reads its feature pixels (an anchor landmark plus a delta,
//! the delta turned and scaled by the similarity from the mean shape to the current shape,
//! mapped from the unit box to the image box, rounded to the nearest pixel, the grey value
//! `(r + g + b) / 3` or 0 outside the image), walks each tree on pixel differences against
//! its thresholds and adds the leaf's vector to the shape. The points are the final shape
//! mapped to the box. Agreement with dlib (dlib-bin 20.0) is tested in
//! `tests/landmarks.rs` against `tests/data/dlib_landmarks.csv`
//! (written by `tools/dlib_reference.py`).

pub mod cache;
pub mod dat;
mod leaves;

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use thiserror::Error;

use crate::frame::{FrameView, PixelFormat};

/// Where Debian 12's package `libdlib-data` installs dlib's 68-point model.
pub const DEFAULT_PATH: &str = "/usr/share/dlib/shape_predictor_68_face_landmarks.dat";

/// Environment variable that overrides [`DEFAULT_PATH`].
pub const PATH_ENV: &str = "FACETRACK_LANDMARKS";

/// The model file to use: `flag` if given, else `$FACETRACK_LANDMARKS` if set and not
/// empty, else [`DEFAULT_PATH`].
pub fn model_path(flag: Option<&Path>) -> PathBuf {
    if let Some(p) = flag {
        return p.to_path_buf();
    }
    match std::env::var_os(PATH_ENV) {
        Some(v) if !v.is_empty() => PathBuf::from(v),
        _ => PathBuf::from(DEFAULT_PATH),
    }
}

/// The predictor of [`model_path`]`(None)`, loaded once per process and shared (the
/// initialisation and every re-acquisition use it). A failed load is not remembered: the
/// next call tries again.
pub fn shared() -> Result<Arc<ShapePredictor>, LandmarkError> {
    static LOADED: Mutex<Vec<(PathBuf, Arc<ShapePredictor>)>> = Mutex::new(Vec::new());
    let path = model_path(None);
    let mut loaded = LOADED.lock().unwrap_or_else(|e| e.into_inner());
    if let Some((_, sp)) = loaded.iter().find(|(p, _)| *p == path) {
        return Ok(sp.clone());
    }
    let sp = Arc::new(ShapePredictor::load(&path)?);
    loaded.push((path, sp.clone()));
    Ok(sp)
}

/// Starts loading [`shared`]'s predictor on a background thread, so that reading the
/// model (0.3 s to parse the 99.7 MB `.dat`, 11 ms to map its cached copy here) overlaps with what the caller does meanwhile (opening
/// the video, decoding frame 0, its face search); the next [`shared`] call waits for it
/// and then returns the same predictor. A failed load is not kept: that call loads again
/// and reports the error.
pub fn prefetch() {
    std::thread::spawn(|| {
        let _ = shared();
    });
}

/// Errors of the landmarker.
#[derive(Debug, Error)]
pub enum LandmarkError {
    /// The model file cannot be read.
    #[error(
        "{}: cannot read the 68-point landmark model ({source}); install the Debian package \
         libdlib-data (tools/setup does), or name the file with --landmarks PATH or \
         {PATH_ENV}=PATH", path.display()
    )]
    Missing {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// The model file is damaged or not a dlib shape predictor.
    #[error(
        "{}: byte {offset}: expected {expected}; this is not an intact dlib shape predictor \
         (reinstall the Debian package libdlib-data, or fetch the model again)", path.display()
    )]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// Byte offset of the bad value.
        offset: usize,
        /// What should have been there.
        expected: String,
    },
    /// The box to predict in is not a finite box of positive size.
    #[error("landmark box {0:?} must be finite with right > left and bottom > top")]
    BadBox(LandmarkBox),
}

/// The image box a prediction runs in, pixels, with dlib's rectangle convention: the
/// unit box's (0, 0) is (`left`, `top`) and its (1, 1) is (`right`, `bottom`), so that a
/// dlib `rectangle(l, t, r, b)` covering `r − l + 1` pixels is `LandmarkBox { left: l, .. }`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LandmarkBox {
    /// x of the unit box's left edge.
    pub left: f64,
    /// y of the unit box's top edge.
    pub top: f64,
    /// x of the unit box's right edge.
    pub right: f64,
    /// y of the unit box's bottom edge.
    pub bottom: f64,
}

impl LandmarkBox {
    /// Width of the unit box in pixels (`right − left`).
    pub fn width(&self) -> f64 {
        self.right - self.left
    }

    /// Height of the unit box in pixels (`bottom − top`).
    pub fn height(&self) -> f64 {
        self.bottom - self.top
    }

    /// The box of a Haar face detection `[x, y, width, height]`
    /// ([`crate::fit::auto::Detection::face`]) mapped to the box dlib's HOG detector gives
    /// the same face, which the model was trained on: same centre moved down by
    /// [`HAAR_DY`] of the width, width scaled by [`HAAR_SCALE`] (measured in
    /// `tests/landmarks.rs`, docs/landmarks.md).
    pub fn from_haar(face: [f64; 4]) -> Self {
        let [x, y, w, h] = face;
        let (cx, cy) = (x + w / 2.0, y + h / 2.0 + HAAR_DY * w);
        let half = HAAR_SCALE * w / 2.0;
        Self {
            left: cx - half,
            top: cy - half,
            right: cx + half,
            bottom: cy + half,
        }
    }

    fn valid(&self) -> bool {
        [self.left, self.top, self.right, self.bottom]
            .iter()
            .all(|v| v.is_finite())
            && self.right > self.left
            && self.bottom > self.top
    }
}

/// Width of dlib's HOG box over the width of OpenCV's Haar `alt2` box of the same face.
pub const HAAR_SCALE: f64 = 0.87;

/// Centre of dlib's HOG box below the Haar box's centre, in Haar box widths.
pub const HAAR_DY: f64 = 0.095;

/// One split node: go left when `pixel[a] − pixel[b] > thresh`.
#[derive(Debug, Clone, Copy)]
struct Split {
    a: u32,
    b: u32,
    thresh: f32,
}

/// A full binary tree: splits in breadth-first order; its `splits + 1` leaf vectors of
/// the shape's length lie back to back in the predictor's [`leaves::LeafStore`], from
/// value `leaves` on.
#[derive(Debug, Clone)]
struct Tree {
    splits: Vec<Split>,
    leaves: usize,
}

/// One cascade level: its feature pixels and its trees.
#[derive(Debug, Clone)]
struct Cascade {
    anchors: Vec<u32>,
    deltas: Vec<[f32; 2]>,
    trees: Vec<Tree>,
}

/// dlib's shape predictor, loaded from its `.dat`.
#[derive(Debug, Clone)]
pub struct ShapePredictor {
    /// Mean shape in the unit box, x0 y0 x1 y1 ….
    mean: Vec<f32>,
    cascades: Vec<Cascade>,
    /// Every tree's leaf vectors (the loaders checked that each tree's lie inside).
    leaves: leaves::LeafStore,
    /// Whether [`ShapePredictor::predict`] gives up the core between cascade levels
    /// ([`ShapePredictor::yielding`]).
    yielding: bool,
}

impl ShapePredictor {
    /// Reads a dlib shape predictor file, or the binary copy an earlier load of the same
    /// unchanged file left in the cache directory ([`cache`]; the same numbers, mapped
    /// into memory and read in place: 11 ms against 0.3 s of parsing here), writing that copy
    /// when there is none.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, LandmarkError> {
        Self::load_cached(path.as_ref(), cache::cache_dir().as_deref()).map(|(sp, _)| sp)
    }

    /// [`ShapePredictor::load`] with the cache directory `cache_dir` (`None`: no cache);
    /// also says where the predictor came from.
    pub fn load_cached(
        path: &Path,
        cache_dir: Option<&Path>,
    ) -> Result<(Self, cache::Loaded), LandmarkError> {
        let missing = |source| LandmarkError::Missing {
            path: path.to_path_buf(),
            source,
        };
        // The identity of the file read, from the open file itself.
        let mut file = std::fs::File::open(path).map_err(missing)?;
        let meta = file.metadata().map_err(missing)?;
        let src = cache::Source::of(&meta);
        let copy = cache_dir.map(|d| cache::copy_path(d, path));
        if let Some(c) = &copy {
            if let Ok(sp) = cache::read(c, src) {
                return Ok((sp, cache::Loaded::FromCopy));
            }
        }
        let mut bytes = Vec::with_capacity(meta.len() as usize);
        std::io::Read::read_to_end(&mut file, &mut bytes).map_err(missing)?;
        let sp = Self::from_bytes(&bytes, path)?;
        let mut loaded = cache::Loaded::Parsed {
            copy_written: false,
        };
        if let Some(c) = &copy {
            // A cache that cannot be written only costs the next load its time.
            match cache::write(c, &sp, src) {
                Ok(()) => loaded = cache::Loaded::Parsed { copy_written: true },
                Err(e) => tracing::debug!("landmark model cache {}: {e}", c.display()),
            }
        }
        Ok((sp, loaded))
    }

    /// Parses the bytes of a shape predictor file; `path` names it in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Self, LandmarkError> {
        dat::parse(bytes, path)
    }

    /// This predictor with its leaves copied onto huge pages (2 MB; 65 MB copied once: 8–10
    /// ms, up to 0.2 s when the mapped copy's pages are first touched): a prediction from
    /// a cold cache, as a drift-correction check between two others, took 0.91–1.18 ms
    /// against 1.24–1.66 ms read from the 4 KB pages of the mapped copy (docs/landmarks.md,
    /// "Huge pages"). The same numbers, so the same points.
    /// For a process that predicts all along (the `landmarks` stage), not for a run's
    /// start-up. An error when the kernel gives no huge pages (the caller keeps this one).
    pub fn on_huge_pages(&self) -> std::io::Result<Self> {
        Ok(Self {
            mean: self.mean.clone(),
            cascades: self.cascades.clone(),
            leaves: self.leaves.on_huge_pages()?,
            yielding: self.yielding,
        })
    }

    /// This predictor, giving up its core (`sched_yield`) between the cascade's levels
    /// when `on`: for predictions beside a pipeline that keeps every core busy (the
    /// `landmarks` stage beside the tracking chain). A chain process that yielded its
    /// core while it polled for a message, or was woken, then gets it back within one
    /// level's work (~70 µs) rather than after the prediction's time slice. The points
    /// are the same; a prediction takes longer in wall time (a check's p50 2.0 ms
    /// against 1.1 ms in the pipeline) and costs the chain's frames less (docs/speed.md,
    /// "The checks give up the core between levels").
    pub fn yielding(mut self, on: bool) -> Self {
        self.yielding = on;
        self
    }

    /// Number of landmarks per shape (68 for the iBUG model).
    pub fn num_parts(&self) -> usize {
        self.mean.len() / 2
    }

    /// Number of cascade levels and trees in all (15 and 7500 for dlib's 68-point model).
    pub fn size(&self) -> (usize, usize) {
        let trees = self.cascades.iter().map(|c| c.trees.len()).sum();
        (self.cascades.len(), trees)
    }

    /// The square box in which the model's mean shape best fits `points` (least-squares
    /// similarity, its scale and the points' centroid): the box a detector of the kind the
    /// model was trained on would have given these landmarks. Points that are not finite
    /// are left out (with the mean shape's same points), so a partial set works too: the
    /// 46 points a Candide mesh gives ([`crate::track::correct::expected_landmarks`]).
    /// With [`ShapePredictor::predict_refined`] it moves a rough box (a Haar box, the
    /// tracked mesh's) to where the model expects it.
    pub fn box_around(&self, points: &[[f64; 2]]) -> LandmarkBox {
        let (mut mean, mut pts) = (Vec::new(), Vec::new());
        for (m, p) in self.mean.chunks_exact(2).zip(points) {
            if p[0].is_finite() && p[1].is_finite() {
                mean.extend_from_slice(m);
                pts.extend([p[0] as f32, p[1] as f32]);
            }
        }
        let m = similarity(&mean, &pts);
        let scale = (m[0] as f64).hypot(m[2] as f64);
        let n = (pts.len() / 2).max(1) as f64;
        let c = |v: &mut dyn Iterator<Item = f64>| v.sum::<f64>() / n;
        let (px, py) = (
            c(&mut pts.iter().step_by(2).map(|&v| v as f64)),
            c(&mut pts.iter().skip(1).step_by(2).map(|&v| v as f64)),
        );
        let (mx, my) = (
            c(&mut mean.iter().step_by(2).map(|&v| v as f64)),
            c(&mut mean.iter().skip(1).step_by(2).map(|&v| v as f64)),
        );
        LandmarkBox {
            left: px - scale * mx,
            top: py - scale * my,
            right: px - scale * mx + scale,
            bottom: py - scale * my + scale,
        }
    }

    /// [`ShapePredictor::predict`] in `bx`, then `rounds` times again in the
    /// [`ShapePredictor::box_around`] the last points; the points and the last box used.
    pub fn predict_refined(
        &self,
        frame: &FrameView<'_>,
        bx: &LandmarkBox,
        rounds: usize,
    ) -> Result<(Vec<[f64; 2]>, LandmarkBox), LandmarkError> {
        let mut bx = *bx;
        let mut pts = self.predict(frame, &bx)?;
        for _ in 0..rounds {
            bx = self.box_around(&pts);
            pts = self.predict(frame, &bx)?;
        }
        Ok((pts, bx))
    }

    /// The landmarks of the face in `bx` of `frame`, 0-based pixel coordinates (dlib rounds
    /// them to integers; these are not rounded).
    pub fn predict(
        &self,
        frame: &FrameView<'_>,
        bx: &LandmarkBox,
    ) -> Result<Vec<[f64; 2]>, LandmarkError> {
        if !bx.valid() {
            return Err(LandmarkError::BadBox(*bx));
        }
        let n = self.mean.len();
        let mut shape = self.mean.clone();
        let mut pixels: Vec<f32> = Vec::new();
        let mut leaves: Vec<&[f32]> = Vec::new();
        let store = self.leaves.as_slice();
        for (i, level) in self.cascades.iter().enumerate() {
            if self.yielding && i > 0 {
                std::thread::yield_now();
            }
            let m = similarity(&self.mean, &shape);
            pixels.clear();
            pixels.extend(level.anchors.iter().zip(&level.deltas).map(|(&k, d)| {
                let k = k as usize;
                let ux = m[0] * d[0] + m[1] * d[1] + shape[2 * k];
                let uy = m[2] * d[0] + m[3] * d[1] + shape[2 * k + 1];
                let x = (bx.width() * ux as f64 + bx.left + 0.5).floor();
                let y = (bx.height() * uy as f64 + bx.top + 0.5).floor();
                grey(frame, x, y)
            }));
            // Every tree's leaf first (they depend on the pixels only), then their sum in
            // tree order, the next leaves fetched ahead: the leaves (65 MB in all) come from
            // memory, and one at a time the wait for each dominates (docs/landmarks.md).
            leaves.clear();
            leaves.extend(level.trees.iter().map(|t| {
                let at = t.leaves + t.leaf(&pixels) * n;
                &store[at..at + n]
            }));
            for (j, leaf) in leaves.iter().enumerate() {
                if let Some(ahead) = leaves.get(j + PREFETCH_AHEAD) {
                    prefetch_leaf(ahead);
                }
                for (s, l) in shape.iter_mut().zip(leaf.iter()) {
                    *s += *l;
                }
            }
        }
        Ok(shape
            .chunks_exact(2)
            .map(|p| {
                [
                    bx.width() * p[0] as f64 + bx.left,
                    bx.height() * p[1] as f64 + bx.top,
                ]
            })
            .collect())
    }
}

/// How many trees ahead [`ShapePredictor::predict`] fetches a leaf (measured,
/// docs/landmarks.md).
const PREFETCH_AHEAD: usize = 4;

/// Asks the CPU to bring `values` into its cache (a hint: no effect on any result).
#[inline]
fn prefetch_leaf(values: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    for line in values.chunks(16) {
        // SAFETY: a prefetch reads nothing and cannot fault; the pointer is in bounds.
        unsafe {
            std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(
                line.as_ptr().cast(),
            )
        };
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = values;
}

impl Tree {
    /// Index of the leaf the feature pixel values lead to.
    fn leaf(&self, pixels: &[f32]) -> usize {
        let mut i = 0;
        while i < self.splits.len() {
            let s = self.splits[i];
            // The parser checked every index against the level's pixel count.
            i = if pixels[s.a as usize] - pixels[s.b as usize] > s.thresh {
                2 * i + 1
            } else {
                2 * i + 2
            };
        }
        i - self.splits.len()
    }
}

/// The 2x2 part (row order) of the least-squares similarity transform from shape `from`
/// to shape `to` (Umeyama; in 2D its scaled rotation has the closed form below), computed
/// in f64 from the f32 points and rounded to f32 as dlib does.
fn similarity(from: &[f32], to: &[f32]) -> [f32; 4] {
    let n = (from.len() / 2) as f64;
    let mean = |s: &[f32]| {
        let (mut x, mut y) = (0.0f64, 0.0f64);
        for p in s.chunks_exact(2) {
            x += p[0] as f64;
            y += p[1] as f64;
        }
        (x / n, y / n)
    };
    let (fx, fy) = mean(from);
    let (tx, ty) = mean(to);
    let (mut sigma, mut c00, mut c01, mut c10, mut c11) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for (f, t) in from.chunks_exact(2).zip(to.chunks_exact(2)) {
        let (ax, ay) = (f[0] as f64 - fx, f[1] as f64 - fy);
        let (bx, by) = (t[0] as f64 - tx, t[1] as f64 - ty);
        sigma += ax * ax + ay * ay;
        c00 += bx * ax;
        c01 += bx * ay;
        c10 += by * ax;
        c11 += by * ay;
    }
    if sigma == 0.0 {
        return [1.0, 0.0, 0.0, 1.0];
    }
    let a = (c00 + c11) / sigma;
    let b = (c10 - c01) / sigma;
    [a as f32, -b as f32, b as f32, a as f32]
}

/// dlib's grey value of the pixel at integer `(x, y)`: `(b + g + r) / 3` (integer
/// division) for colour, the value for grey, 0 outside the frame.
fn grey(frame: &FrameView<'_>, x: f64, y: f64) -> f32 {
    if x < 0.0 || y < 0.0 || x >= frame.width() as f64 || y >= frame.height() as f64 {
        return 0.0;
    }
    let (x, y) = (x as usize, y as usize);
    let data = frame.data();
    match frame.format() {
        PixelFormat::Gray8 => data[y * frame.stride() + x] as f32,
        PixelFormat::Bgr8 => {
            let i = y * frame.stride() + 3 * x;
            ((data[i] as u32 + data[i + 1] as u32 + data[i + 2] as u32) / 3) as f32
        }
    }
}
