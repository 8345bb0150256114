//! Lid occlusion of the eye openings (the eyeball and pupil surfaces of Candide-3.1.4+).
//!
//! In Candide-3 the eye opening is tiled by eyeball and pupil triangles whose vertices
//! (the eye corners, the lid lines and the pupil corners) do not move with `eyes_closed`,
//! except the lid lines themselves. When the lids close, the lid skin (in front) covers
//! the upper part of the opening: the eyeball pixels there show skin, which no warp of
//! the eyeball triangles can produce, so a G trained on frame 0 read them as gaze or
//! lid motion, and its estimate settled short of the truth.
//!
//! A template pixel of an eyeball triangle is *covered* at a state when its point on the
//! animated model (model frame, before pose) lies above its eye's upper lid line or below
//! its lower lid line. The tracker leaves covered pixels out of the training patches (at
//! each perturbed state), of the residual (at each iterate) and of the reference update
//! (at the frame's final state), so that training and tracking agree.

use nalgebra::Vector3;

use crate::model::{FaceModel, N_ANIM};
use crate::warp::Template;

/// Per eye: upper lid line and lower lid line (outer corner to inner corner) and the four
/// pupil corners (Candide-3 vertex indices).
const EYES: [([usize; 5], [usize; 5], [usize; 4]); 2] = [
    (
        [20, 97, 21, 105, 23],
        [20, 99, 22, 107, 23],
        [67, 68, 71, 72],
    ),
    (
        [53, 98, 54, 106, 56],
        [53, 100, 55, 108, 56],
        [69, 70, 73, 74],
    ),
];

/// Largest vertex index used in [`EYES`].
const MAX_VERTEX: usize = 108;

/// One template pixel of an eyeball triangle.
#[derive(Debug, Clone)]
struct EyePixel {
    /// Index in the patch.
    idx: usize,
    /// The triangle's vertices as indices into [`EyePixels::verts`].
    tri: [usize; 3],
    lambda: [f64; 3],
    eye: usize,
}

/// The eyeball-triangle pixels of one template, with what the lid test needs of the
/// person's geometry.
#[derive(Debug, Clone, Default)]
pub struct EyePixels {
    pixels: Vec<EyePixel>,
    /// Model vertices the test uses (lid lines and pupil corners of both eyes).
    verts: Vec<usize>,
    /// Their (x, y) on the person's neutral geometry.
    base: Vec<[f64; 2]>,
    /// Their (x, y) displacement per unit of each animation parameter.
    basis: Vec<[[f64; 2]; N_ANIM]>,
    /// Per eye: upper and lower lid lines as indices into `verts`.
    lines: [([usize; 5], [usize; 5]); 2],
    /// Per run of the template (in [`Template::runs`] order): whether it has eyeball pixels.
    runs: Vec<bool>,
}

/// The eye (0 or 1) whose opening triangle `tri` tiles, if it is one: all three vertices
/// on that eye's lid lines or pupil corners, at least one a pupil corner.
fn eye_of(tri: &[usize; 3]) -> Option<usize> {
    EYES.iter().position(|(up, lo, pupil)| {
        tri.iter().any(|v| pupil.contains(v))
            && tri
                .iter()
                .all(|v| up.contains(v) || lo.contains(v) || pupil.contains(v))
    })
}

impl EyePixels {
    /// The eyeball pixels of `template`, for the person's geometry `gs`
    /// ([`FaceModel::shape`]); none for a model without Candide-3's eyes.
    pub fn new(model: &FaceModel, gs: &[Vector3<f64>], template: &Template) -> Self {
        if model.wfm.vertices.len() <= MAX_VERTEX || gs.len() <= MAX_VERTEX {
            return Self::default();
        }
        let mut verts: Vec<usize> = EYES
            .iter()
            .flat_map(|(u, l, p)| u.iter().chain(l).chain(p).copied())
            .collect();
        verts.sort_unstable();
        verts.dedup();
        let local = |v: usize| verts.iter().position(|&w| w == v).unwrap_or(0);
        let faces = model.faces();
        let bary = template.barycentrics();
        let mut pixels = Vec::new();
        let mut runs = Vec::new();
        for (face, range) in template.runs() {
            let tri = faces[face];
            let eye = eye_of(&tri);
            runs.push(eye.is_some());
            if let Some(eye) = eye {
                pixels.extend(range.map(|idx| EyePixel {
                    idx,
                    tri: tri.map(local),
                    lambda: bary[idx].1,
                    eye,
                }));
            }
        }
        if pixels.is_empty() {
            return Self::default();
        }
        let base: Vec<[f64; 2]> = verts.iter().map(|&v| [gs[v].x, gs[v].y]).collect();
        let mut basis = vec![[[0.0; 2]; N_ANIM]; verts.len()];
        let mut out = vec![Vector3::zeros(); gs.len()];
        for u in 0..N_ANIM {
            let mut tau = [0.0; N_ANIM];
            tau[u] = 1.0;
            model.animate(gs, &tau, &mut out);
            for (b, &v) in basis.iter_mut().zip(&verts) {
                b[u] = [out[v].x - gs[v].x, out[v].y - gs[v].y];
            }
        }
        let lines = EYES.map(|(up, lo, _)| (up.map(local), lo.map(local)));
        Self {
            pixels,
            verts,
            base,
            basis,
            lines,
            runs,
        }
    }

    /// True when the template has no eyeball pixel.
    pub fn is_empty(&self) -> bool {
        self.pixels.is_empty()
    }

    /// Number of eyeball pixels.
    pub fn len(&self) -> usize {
        self.pixels.len()
    }

    /// Whether run `k` of the template (in [`Template::runs`] order) has eyeball pixels.
    pub fn run_has_eyes(&self, k: usize) -> bool {
        self.runs.get(k).copied().unwrap_or(false)
    }

    /// Calls `f(patch index)` for every eyeball pixel covered by the lids at the animation
    /// parameters `tau` (the state's entries 6..15).
    pub fn for_covered(&self, tau: &[f64], mut f: impl FnMut(usize)) {
        if self.pixels.is_empty() {
            return;
        }
        // The test's vertices on the animated model (model frame, before pose).
        let mut v = [[0.0f64; 2]; 32];
        let v = &mut v[..self.verts.len().min(32)];
        for ((p, b), d) in v.iter_mut().zip(&self.base).zip(&self.basis) {
            *p = *b;
            for (t, du) in tau.iter().zip(d) {
                p[0] += t * du[0];
                p[1] += t * du[1];
            }
        }
        // Per eye: over the middle of the eye (between the second and the fourth vertex of
        // each lid line), the lowest point of the upper line and the highest of the lower
        // one; a pixel there between them is seen (the common case: open eyes).
        let band = self.lines.map(|(up, lo)| {
            let span = |c: &[usize; 5]| {
                let (a, b) = (v[c[1]][0], v[c[3]][0]);
                (a.min(b), a.max(b))
            };
            let ((ua, ub), (la, lb)) = (span(&up), span(&lo));
            let top = up[1..4]
                .iter()
                .map(|&i| v[i][1])
                .fold(f64::INFINITY, f64::min);
            let bottom = lo[1..4]
                .iter()
                .map(|&i| v[i][1])
                .fold(f64::NEG_INFINITY, f64::max);
            (ua.max(la), ub.min(lb), bottom, top)
        });
        // Per eye and lid line: its four segments as (x0, x1, y at x0, slope).
        let segs = self
            .lines
            .map(|(up, lo)| [segments(&up, v), segments(&lo, v)]);
        for p in &self.pixels {
            let [a, b, c] = p.tri.map(|i| v[i]);
            let y = p.lambda[0] * a[1] + p.lambda[1] * b[1] + p.lambda[2] * c[1];
            let x = p.lambda[0] * a[0] + p.lambda[1] * b[0] + p.lambda[2] * c[0];
            let (x0, x1, bottom, top) = band[p.eye];
            if y > bottom && y < top && x >= x0 && x <= x1 {
                continue;
            }
            let [up, lo] = &segs[p.eye];
            let above = line_y(up, x).is_some_and(|yu| y > yu);
            let below = line_y(lo, x).is_some_and(|yl| y < yl);
            if above || below {
                f(p.idx);
            }
        }
    }
}

/// A lid line's segments (`chain`: indices into `v`), in chain order, as
/// (x0, x1, y at x0, slope); a segment of no width gets x1 < x0 (never matched).
fn segments(chain: &[usize; 5], v: &[[f64; 2]]) -> [(f64, f64, f64, f64); 4] {
    let mut s = [(0.0, -1.0, 0.0, 0.0); 4];
    for (o, w) in s.iter_mut().zip(chain.windows(2)) {
        let (p, q) = (v[w[0]], v[w[1]]);
        let (lo, hi) = if p[0] <= q[0] { (p, q) } else { (q, p) };
        if hi[0] > lo[0] {
            *o = (lo[0], hi[0], lo[1], (hi[1] - lo[1]) / (hi[0] - lo[0]));
        }
    }
    s
}

/// Height at `x` of a lid line given by its [`segments`] (None outside its extent).
fn line_y(segs: &[(f64, f64, f64, f64); 4], x: f64) -> Option<f64> {
    segs.iter()
        .find(|s| x >= s.0 && x <= s.1)
        .map(|s| s.2 + s.3 * (x - s.0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::warp::SfiSpec;

    fn covered(t: &EyePixels, tau: &[f64; N_ANIM]) -> usize {
        let mut n = 0;
        t.for_covered(tau, |_| n += 1);
        n
    }

    #[test]
    fn closing_lids_cover_more_of_the_eyes() {
        let model = FaceModel::load_default(None).expect("the Candide-3 model (../shared/models)");
        let gs = model.shape(&[]);
        let t = EyePixels::new(
            &model,
            &gs,
            &Template::new(&model, &SfiSpec::upper()).unwrap(),
        );
        assert!(t.len() > 100, "eyeball pixels: {}", t.len());
        let mouth = EyePixels::new(
            &model,
            &gs,
            &Template::new(&model, &SfiSpec::mouth()).unwrap(),
        );
        assert!(mouth.is_empty());
        let mut tau = [0.0; N_ANIM];
        let mut last = covered(&t, &tau);
        assert!(
            last < t.len() / 10,
            "open eyes: {last} of {} covered",
            t.len()
        );
        for ec in [0.2, 0.4, 0.6, 0.8, 1.0] {
            tau[6] = ec;
            let n = covered(&t, &tau);
            assert!(
                n > last,
                "eyes_closed {ec}: {n} covered, not more than {last}"
            );
            last = n;
        }
        assert!(
            last > t.len() / 3,
            "shut eyes: {last} of {} covered",
            t.len()
        );
    }
}
