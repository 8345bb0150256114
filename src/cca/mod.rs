//! Canonical correlation analysis (CCA) by Weenink's method: the tracker's linear update.
//!
//! # What is learnt
//!
//! Training gives `m` samples. Row `k` of `Q1` (`m × n`) is the patch residual
//! `x_k − x_ref` of sample `k` (`n` pixels), and row `k` of `Q2` (`m × p`) is the state
//! correction wanted for that sample. [`fit`] returns a [`LinearMap`] holding the `n × p`
//! matrix `G` of eq. (5) of Ybáñez Zepeda, Davoine & Charbit ("Linear tracking of pose and
//! facial features", §3.2), so that a residual row `r` (`1 × n`) gives the correction
//! `r · G` (`1 × p`) ([`LinearMap::apply`]).
//!
//! # The math (Weenink 2003)
//!
//! Let `A1`, `A2` be `Q1`, `Q2` with the column means taken off. With the thin SVDs
//! `A1 = U1 D1 V1ᵀ` and `A2 = U2 D2 V2ᵀ` (negligible singular values dropped, see
//! [`CcaOptions`]) and `U1ᵀ U2 = U D Vᵀ`, the canonical basis vectors are
//! `W1 = V1 D1⁻¹ U` and `W2 = V2 D2⁻¹ V`; the canonical variates `A1 W1 = U1 U` and
//! `A2 W2 = U2 V` have orthonormal columns, and their pairwise correlations are the
//! diagonal of `D` ([`LinearMap::correlations`], in descending order). The paper observes
//! `ρ ≈ 1` and so takes `A1 W1 ≈ A2 W2`, which gives `A2 ≈ A1 G` with
//!
//! ```text
//! G = V1 D1⁻¹ U Vᵀ D2 V2ᵀ        (n × p)
//! ```
//!
//! For comparison, least squares is `A1⁺ A2 = V1 D1⁻¹ U D Vᵀ D2 V2ᵀ`: CCA replaces `D` by
//! the identity, i.e. it divides the prediction along each canonical direction by that
//! direction's correlation. Two consequences worth knowing:
//!
//! * If `A1` keeps rank `m − 1` (more pixels than samples and no truncation), `U1` spans
//!   the whole centred sample space, every correlation is 1 and `G` *is* the
//!   minimum-norm least-squares solution. Truncating `A1` ([`CcaOptions::max_rank`],
//!   [`CcaOptions::energy`], [`CcaOptions::rel_tol`]) is then the only regularisation.
//! * Canonical pairs whose correlation is at most [`MIN_CORRELATION`] are left out of `G`:
//!   their directions are not determined by the data, and least squares would give them
//!   (almost) zero weight anyway. They are still reported in `correlations`.
//!
//! # Sign convention
//!
//! `G` maps a residual to the *correction to apply*: the tracker does `b ← b + r·G`
//! (eq. 7). Nothing here flips signs, so the caller builds `Q2` as exactly the correction
//! it wants to get back. If training sample `k` renders the model at `b0 + Δb_k` and
//! records `r_k = x(b0 + Δb_k) − x_ref`, the correction that undoes the perturbation is
//! `−Δb_k`, so that is the row to put in `Q2`.
//!
//! [`LinearMap::apply`] is eq. (5) verbatim: like the paper it has no constant term, which
//! assumes the training residuals and corrections average to (nearly) zero, as they do
//! for perturbations spread symmetrically around `b0`. The exact affine predictor for the
//! training data would be `mean(Q2) + (r − mean(Q1))·G`.
//!
//! # How [`fit`] computes it: the Gram route
//!
//! With `n` = 6912 pixels and `m` ≈ 300 samples, an SVD of `A1` costs about a second in
//! nalgebra. [`fit`] instead forms the `m × m` Gram matrix `K = A1 A1ᵀ` (one blocked
//! matrix product, only the lower triangle) and its symmetric eigendecomposition
//! `K = U1 D1² U1ᵀ`. Then `V1 D1⁻¹ = A1ᵀ U1 D1⁻²`, so
//!
//! ```text
//! G = A1ᵀ · (U1 D1⁻² U Vᵀ D2 V2ᵀ)
//! ```
//!
//! and the only large product left is `n × m` times `m × p`. `A2` is only `m × p`, so its
//! SVD is cheap.
//!
//! The eigenvectors `U1` are never formed: `K` is reduced to tridiagonal form
//! `K = Q T Qᵀ` (nalgebra), `T = Z Λ Zᵀ` is diagonalised by an implicit QL iteration that
//! records its Givens rotations instead of accumulating `Z` (that accumulation, `O(m³)`,
//! is most of the cost of a full symmetric eigendecomposition), and the rotations are
//! applied to the thin blocks that need them: `U1ᵀ U2` is a selection of rows of
//! `Zᵀ Qᵀ U2`, and `U1 X` is `Q Z X` for `X` padded with zero rows. For `m = 317`,
//! `n = 6912`, `p = 6` the fit takes about 40 ms on one core, half of it the Gram product.
//!
//! When `n < m` the `n × n` Gram matrix `A1ᵀ A1 = V1 D1² V1ᵀ` is used instead (with
//! nalgebra's full symmetric eigendecomposition), with `U1 = A1 V1 D1⁻¹`.
//!
//! **Numerical caveat.** Forming `K` squares the condition number. The eigenvalues of `K`
//! come out with an absolute error of about `ε·‖K‖ = ε·d1_max²`, so singular values
//! below roughly `√ε · d1_max ≈ 1.5e-8 · d1_max` (a few times more after summing over
//! thousands of pixels) are rounding noise, and component `i` carries a relative error
//! of about `ε·(d1_max / d1_i)²`. Since `G` contains `D1⁻¹`, a kept noise component would
//! blow `G` up. That is why the components are truncated at `rel_tol · d1_max` and why the
//! default `rel_tol = 1e-6` is safe: it sits well above the noise floor, and at that
//! threshold the smallest kept components are still accurate to about `1e-4` (and to
//! `1e-10` or better for the condition numbers of real patch data, which are in the
//! hundreds or thousands). [`fit`] never truncates below [`GRAM_REL_TOL_FLOOR`],
//! whatever `rel_tol` says. [`fit_svd_reference`] computes the literal formula with SVDs
//! and has no such floor beyond the usual `ε · max(m, n)`.
//!
//! Inputs are scaled by a power of two (exact) when their magnitude is extreme, so
//! neither `K` nor any later product can overflow; the result is unaffected.
//!
//! # Cost of applying
//!
//! `G` is stored transposed in `f32` (`p` rows of `n`), so [`LinearMap::apply_unchecked`]
//! is `p` contiguous dot products, accumulated in 16 independent `f32` lanes that the
//! compiler vectorises, flushed into `f64` every 1024 elements. On x86-64 CPUs with AVX2
//! (detected at run time) up to six rows go through one pass over the residual, with the
//! same lanes and flushes, so the results are the same bits.

use nalgebra::linalg::SymmetricTridiagonal;
use nalgebra::{DMatrix, DMatrixView, Dyn, SymmetricEigen, SVD};
use serde::{Deserialize, Serialize};

#[cfg(target_arch = "x86_64")]
mod gram;
mod simd;

use gram::{
    apply_rotations, apply_rotations_t, gram_eigen, gram_rows, mul_padded, tridiagonal_ql,
    GramEigen,
};

/// The lowest relative singular-value tolerance that [`fit`] (the Gram route) uses.
///
/// Below about `√ε · d1_max` the singular values recovered from the Gram matrix are
/// rounding noise (see the module documentation); `fit` uses
/// `max(rel_tol, GRAM_REL_TOL_FLOOR)`.
pub const GRAM_REL_TOL_FLOOR: f64 = 1e-7;

/// Canonical pairs with a correlation at or below this are left out of `G`.
///
/// Their directions are arbitrary (any unit vector in a null space would do), so keeping
/// them would make `G` depend on rounding. They are still listed in
/// [`LinearMap::correlations`].
pub const MIN_CORRELATION: f64 = 1e-10;

/// Rows of `A1` per block of the Gram product (the actual block size is balanced so that
/// no block is tiny).
const GRAM_BLOCK: usize = 64;

/// nalgebra 0.35's `gemm` calls its fast kernel (matrixmultiply, which handles any
/// strides) only when every dimension is at least this; see [`gemm_into`].
const GEMM_MIN_WIDTH: usize = 6;

/// Elements per `f32` partial sum in [`LinearMap::apply_unchecked`] before it is added
/// into the `f64` total.
const DOT_FLUSH: usize = 1024;

/// Independent `f32` accumulators in [`LinearMap::apply_unchecked`].
const DOT_LANES: usize = 16;

/// Options for [`fit`] and [`fit_svd_reference`]: how much of `A1`'s spectrum to keep.
///
/// The components of `A1` kept are the largest ones satisfying *all* of: singular value
/// `> rel_tol · d1_max`, at most `max_rank` of them, and no more than the smallest
/// number whose squared singular values reach `energy` of the total. `A2` (the state
/// corrections) is truncated by `rel_tol` only.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct CcaOptions {
    /// Keep singular directions with `d > rel_tol · d_max` (for `A1` and `A2`).
    ///
    /// Must be finite and in `[0, 1)`. [`fit`] raises it to at least
    /// [`GRAM_REL_TOL_FLOOR`]; both routes raise it to at least `ε · max(rows, cols)`.
    pub rel_tol: f64,
    /// Keep at most this many components of `A1` (`None`: no limit). Must be ≥ 1.
    pub max_rank: Option<usize>,
    /// Keep the smallest number of components of `A1` whose squared singular values add
    /// up to at least this fraction of `‖A1‖²_F` (`None`: no limit). Must be in `(0, 1]`.
    pub energy: Option<f64>,
}

impl Default for CcaOptions {
    /// `rel_tol = 1e-6`, no rank limit, no energy limit.
    fn default() -> Self {
        Self {
            rel_tol: 1e-6,
            max_rank: None,
            energy: None,
        }
    }
}

impl CcaOptions {
    /// Checks that the options are usable; [`fit`] and [`fit_svd_reference`] call this.
    pub fn validate(&self) -> Result<(), CcaError> {
        if !(self.rel_tol.is_finite() && (0.0..1.0).contains(&self.rel_tol)) {
            return Err(CcaError::InvalidOptions {
                reason: format!(
                    "rel_tol is {} but must be finite and in [0, 1) (the default 1e-6 suits most data)",
                    self.rel_tol
                ),
            });
        }
        if self.max_rank == Some(0) {
            return Err(CcaError::InvalidOptions {
                reason: "max_rank is 0; use None for no limit or at least 1".to_string(),
            });
        }
        if let Some(e) = self.energy {
            if !(e > 0.0 && e <= 1.0) {
                return Err(CcaError::InvalidOptions {
                    reason: format!(
                        "energy is {e} but must be in (0, 1], e.g. 0.99; use None for no limit"
                    ),
                });
            }
        }
        Ok(())
    }
}

/// What went wrong in [`fit`], [`fit_svd_reference`] or [`LinearMap::apply`].
#[derive(Debug, Clone, thiserror::Error)]
pub enum CcaError {
    /// `Q1` and `Q2` do not have the same number of rows.
    #[error(
        "Q1 has {q1_rows} rows but Q2 has {q2_rows}: both need one row per training sample, \
         in the same order"
    )]
    ShapeMismatch {
        /// Rows of `Q1`.
        q1_rows: usize,
        /// Rows of `Q2`.
        q2_rows: usize,
    },
    /// `Q1` or `Q2` has no columns.
    #[error(
        "{matrix} has no columns: Q1 needs one column per pixel and Q2 one per state \
         parameter"
    )]
    EmptyInput {
        /// `"Q1"` or `"Q2"`.
        matrix: &'static str,
    },
    /// Fewer than 2 training samples.
    #[error(
        "only {got} training sample(s), but CCA needs at least {needed} (centring uses up \
         one); generate more training perturbations"
    )]
    TooFewSamples {
        /// Number of rows given.
        got: usize,
        /// Minimum number of rows.
        needed: usize,
    },
    /// A NaN or infinite entry; `row`, `col` is the first one in row-major order.
    #[error(
        "{matrix} has a non-finite value ({value}) at row {row}, column {col}: training \
         sample {row} is broken; check how its patch or state correction was produced"
    )]
    NonFinite {
        /// `"Q1"` or `"Q2"`.
        matrix: &'static str,
        /// Row (training sample) of the first offending entry.
        row: usize,
        /// Column of the first offending entry.
        col: usize,
        /// The offending value.
        value: f64,
    },
    /// `A1` or `A2` has rank 0: every training row is the same (within tolerance).
    #[error(
        "{matrix} has rank 0 after centring (all rows equal to within rel_tol {rel_tol:e}): \
         the training samples carry no variation; check that the perturbations really \
         change the {what}"
    )]
    Degenerate {
        /// `"Q1"` or `"Q2"`.
        matrix: &'static str,
        /// What that matrix holds, for the message.
        what: &'static str,
        /// The relative tolerance in force.
        rel_tol: f64,
    },
    /// A slice passed to [`LinearMap::apply`] (or the map's own table) has the wrong length.
    #[error(
        "{what} has length {got} but the linear map needs {expected}; use the same patch \
         size and state layout as in training"
    )]
    LengthMismatch {
        /// Which slice.
        what: &'static str,
        /// Length required.
        expected: usize,
        /// Length given.
        got: usize,
    },
    /// [`CcaOptions`] out of range.
    #[error("invalid CCA options: {reason}")]
    InvalidOptions {
        /// What is wrong and what to use instead.
        reason: String,
    },
    /// A decomposition did not converge, or the result is not representable.
    #[error(
        "numerical failure in {step}; the training data may contain extreme outliers or \
         wildly different scales: rescale it, or raise rel_tol / set max_rank"
    )]
    NumericalFailure {
        /// The step that failed.
        step: &'static str,
    },
}

/// The learnt linear update `correction = r · G` (see the module documentation).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LinearMap {
    /// `n`: length of a residual row (pixels).
    pub n_inputs: usize,
    /// `p`: length of a correction (state parameters).
    pub n_outputs: usize,
    /// `Gᵀ` in row-major order: `gt[j * n_inputs + i] = G[i][j]` (`p` rows of `n`).
    pub gt: Vec<f32>,
    /// Number of components of `A1` kept.
    pub rank: usize,
    /// Canonical correlations, descending (`min(rank, rank of A2)` of them).
    pub correlations: Vec<f64>,
}

impl LinearMap {
    /// Checks that the stored table is consistent with `n_inputs` and `n_outputs` (useful
    /// after deserialising a map). [`LinearMap::apply`] checks this too.
    pub fn validate(&self) -> Result<(), CcaError> {
        let expected =
            self.n_inputs
                .checked_mul(self.n_outputs)
                .ok_or(CcaError::LengthMismatch {
                    what: "coefficient table gt",
                    expected: usize::MAX,
                    got: self.gt.len(),
                })?;
        if self.gt.len() != expected {
            return Err(CcaError::LengthMismatch {
                what: "coefficient table gt",
                expected,
                got: self.gt.len(),
            });
        }
        Ok(())
    }

    /// Computes `out[j] = Σ_i r[i] · G[i][j]` (eq. 5 of the paper), checking lengths.
    ///
    /// `r` must have `n_inputs` entries and `out` `n_outputs`; otherwise
    /// [`CcaError::LengthMismatch`] is returned and `out` is untouched.
    pub fn apply(&self, r: &[f32], out: &mut [f64]) -> Result<(), CcaError> {
        self.check_lengths(r, out)?;
        self.apply_unchecked(r, out);
        Ok(())
    }

    /// Hot-path version of [`LinearMap::apply`]: lengths are only checked by
    /// `debug_assert!`.
    ///
    /// With wrong lengths in a release build it does not panic or read out of bounds, but
    /// the result is meaningless (the shorter length wins).
    pub fn apply_unchecked(&self, r: &[f32], out: &mut [f64]) {
        debug_assert_eq!(r.len(), self.n_inputs, "residual length");
        debug_assert_eq!(out.len(), self.n_outputs, "output length");
        debug_assert_eq!(
            self.gt.len(),
            self.n_inputs * self.n_outputs,
            "table length"
        );
        let n = self.n_inputs;
        if n == 0 {
            out.fill(0.0);
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if simd::available()
            && !crate::dispatch::scalar_forced()
            && r.len() == n
            && out.len() == self.n_outputs
            && self.gt.len() == n * self.n_outputs
        {
            // SAFETY: the CPU has AVX2 and every row of `gt` has n = r.len() values.
            unsafe { self.apply_avx2(r, out) };
            return;
        }
        for (row, o) in self.gt.chunks_exact(n).zip(out.iter_mut()) {
            *o = dot_f32(row, r);
        }
    }

    /// [`LinearMap::apply_unchecked`] through [`simd::dot_rows`], up to six rows per pass
    /// over the residual.
    ///
    /// # Safety
    ///
    /// AVX2, `r.len() == n_inputs`, `gt.len() == n_inputs · out.len()`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn apply_avx2(&self, r: &[f32], out: &mut [f64]) {
        let n = r.len();
        let mut rows = self.gt.chunks_exact(n);
        let mut row = || rows.next().unwrap_or(&[]);
        for o in out.chunks_mut(6) {
            // SAFETY: AVX2, and each row has n values (the caller's lengths).
            unsafe {
                match o.len() {
                    6 => o.copy_from_slice(&simd::dot_rows(
                        [row(), row(), row(), row(), row(), row()],
                        r,
                    )),
                    5 => o.copy_from_slice(&simd::dot_rows([row(), row(), row(), row(), row()], r)),
                    4 => o.copy_from_slice(&simd::dot_rows([row(), row(), row(), row()], r)),
                    3 => o.copy_from_slice(&simd::dot_rows([row(), row(), row()], r)),
                    2 => o.copy_from_slice(&simd::dot_rows([row(), row()], r)),
                    _ => o.copy_from_slice(&simd::dot_rows([row()], r)),
                }
            }
        }
    }

    fn check_lengths(&self, r: &[f32], out: &[f64]) -> Result<(), CcaError> {
        self.validate()?;
        if r.len() != self.n_inputs {
            return Err(CcaError::LengthMismatch {
                what: "residual r",
                expected: self.n_inputs,
                got: r.len(),
            });
        }
        if out.len() != self.n_outputs {
            return Err(CcaError::LengthMismatch {
                what: "output slice",
                expected: self.n_outputs,
                got: out.len(),
            });
        }
        Ok(())
    }
}

/// `Σ a[i]·b[i]` over the common length: 16 independent `f32` lanes (vectorised by the
/// compiler), each partial sum of [`DOT_FLUSH`] elements added into an `f64` total.
#[inline]
fn dot_f32(a: &[f32], b: &[f32]) -> f64 {
    let len = a.len().min(b.len());
    let (a, b) = (&a[..len], &b[..len]);
    let (a_chunks, a_rest) = a.as_chunks::<DOT_LANES>();
    let (b_chunks, b_rest) = b.as_chunks::<DOT_LANES>();
    let mut total = 0.0f64;
    let per_flush = DOT_FLUSH / DOT_LANES;
    for (ab, bb) in a_chunks.chunks(per_flush).zip(b_chunks.chunks(per_flush)) {
        let mut acc = [0.0f32; DOT_LANES];
        for (x, y) in ab.iter().zip(bb) {
            for ((s, &xv), &yv) in acc.iter_mut().zip(x).zip(y) {
                *s += xv * yv;
            }
        }
        total += acc.iter().map(|&v| f64::from(v)).sum::<f64>();
    }
    for (&x, &y) in a_rest.iter().zip(b_rest) {
        total += f64::from(x) * f64::from(y);
    }
    total
}

/// Learns the linear map by Weenink's CCA through the Gram matrix (see the module
/// documentation).
///
/// `q1` is `m × n` (one patch residual per row), `q2` is `m × p` (the wanted correction
/// for each row). Needs `m ≥ 2`, `n ≥ 1`, `p ≥ 1` and finite entries.
pub fn fit(q1: &DMatrix<f64>, q2: &DMatrix<f64>, opts: &CcaOptions) -> Result<LinearMap, CcaError> {
    fit_f64(q1, q2, opts)?.into_linear_map()
}

/// Learns the same map by the literal formula, with nalgebra SVDs (of `A1ᵀ`, which is
/// faster than of `A1`). Much slower than [`fit`]; for tests and as a benchmark baseline.
pub fn fit_svd_reference(
    q1: &DMatrix<f64>,
    q2: &DMatrix<f64>,
    opts: &CcaOptions,
) -> Result<LinearMap, CcaError> {
    fit_svd_reference_f64(q1, q2, opts)?.into_linear_map()
}

/// A fit in `f64`, before conversion to a [`LinearMap`].
#[derive(Debug, Clone)]
struct Fit {
    /// `G`, `n × p`, in original units.
    g: DMatrix<f64>,
    rank: usize,
    correlations: Vec<f64>,
}

impl Fit {
    fn into_linear_map(self) -> Result<LinearMap, CcaError> {
        let (n, p) = self.g.shape();
        // `g` is column-major n × p, which is Gᵀ in row-major order.
        let gt: Vec<f32> = self.g.as_slice().iter().map(|&x| x as f32).collect();
        if gt.iter().any(|x| !x.is_finite()) {
            return Err(CcaError::NumericalFailure {
                step: "conversion of G to f32 (coefficients beyond f32 range)",
            });
        }
        Ok(LinearMap {
            n_inputs: n,
            n_outputs: p,
            gt,
            rank: self.rank,
            correlations: self.correlations,
        })
    }
}

/// A centred (and possibly power-of-two scaled) copy of an input matrix.
struct Centred {
    /// `scale · (q − mean)`.
    a: DMatrix<f64>,
    /// A power of two.
    scale: f64,
}

/// Checks shapes, sizes and finiteness of the inputs, then centres them.
fn prepare(q1: &DMatrix<f64>, q2: &DMatrix<f64>) -> Result<(Centred, Centred), CcaError> {
    if q1.nrows() != q2.nrows() {
        return Err(CcaError::ShapeMismatch {
            q1_rows: q1.nrows(),
            q2_rows: q2.nrows(),
        });
    }
    if q1.nrows() < 2 {
        return Err(CcaError::TooFewSamples {
            got: q1.nrows(),
            needed: 2,
        });
    }
    if q1.ncols() == 0 {
        return Err(CcaError::EmptyInput { matrix: "Q1" });
    }
    if q2.ncols() == 0 {
        return Err(CcaError::EmptyInput { matrix: "Q2" });
    }
    let max1 = max_abs_finite(q1, "Q1")?;
    let max2 = max_abs_finite(q2, "Q2")?;
    Ok((centre(q1, max1), centre(q2, max2)))
}

/// Largest `|q[i][j]|`, or the first non-finite entry (row-major order) as an error.
fn max_abs_finite(q: &DMatrix<f64>, matrix: &'static str) -> Result<f64, CcaError> {
    // Eight independent lanes, branch-free, so the scan vectorises.
    let (chunks, rest) = q.as_slice().as_chunks::<8>();
    let mut lane_max = [0.0f64; 8];
    let mut bad = false;
    for chunk in chunks {
        for (mx, &x) in lane_max.iter_mut().zip(chunk) {
            let a = x.abs();
            bad |= !a.is_finite();
            *mx = if a > *mx { a } else { *mx };
        }
    }
    for &x in rest {
        let a = x.abs();
        bad |= !a.is_finite();
        lane_max[0] = if a > lane_max[0] { a } else { lane_max[0] };
    }
    if !bad {
        return Ok(lane_max.iter().fold(0.0, |acc: f64, &v| acc.max(v)));
    }
    for row in 0..q.nrows() {
        for col in 0..q.ncols() {
            let value = q[(row, col)];
            if !value.is_finite() {
                return Err(CcaError::NonFinite {
                    matrix,
                    row,
                    col,
                    value,
                });
            }
        }
    }
    Err(CcaError::NumericalFailure {
        step: "finiteness check",
    })
}

/// Power of two bringing `max_abs` near 1 when it is extreme, else 1 (no change).
fn power_of_two_scale(max_abs: f64) -> f64 {
    const LIMIT: f64 = 1.2676506002282294e30; // 2^100
    if max_abs > LIMIT || (max_abs > 0.0 && max_abs < 1.0 / LIMIT) {
        let e = max_abs.log2().floor().clamp(-1000.0, 1000.0) as i32;
        2.0f64.powi(-e)
    } else {
        1.0
    }
}

/// Column-centres `q` (two-pass mean, so a large common offset costs no accuracy).
fn centre(q: &DMatrix<f64>, max_abs: f64) -> Centred {
    let scale = power_of_two_scale(max_abs);
    let m = q.nrows();
    let mut a = q.clone();
    if scale != 1.0 {
        a *= scale;
    }
    let inv_m = 1.0 / m as f64;
    for col in a.as_mut_slice().chunks_exact_mut(m) {
        let mu = sum_lanes(col) * inv_m;
        for x in col.iter_mut() {
            *x -= mu;
        }
        // Second pass: the mean of what is left corrects the rounding of the first.
        let correction = sum_lanes(col) * inv_m;
        for x in col.iter_mut() {
            *x -= correction;
        }
    }
    Centred { a, scale }
}

/// `Σ x` with four independent accumulators (vectorisable).
fn sum_lanes(x: &[f64]) -> f64 {
    let (chunks, rest) = x.as_chunks::<4>();
    let mut acc = [0.0f64; 4];
    for chunk in chunks {
        for (a, &v) in acc.iter_mut().zip(chunk) {
            *a += v;
        }
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + rest.iter().sum::<f64>()
}

/// Iteration cap for nalgebra's decompositions (they typically need ~2 per dimension).
fn max_iter(dim: usize) -> usize {
    100 * dim + 1000
}

/// Indices of `v` ordered by descending value.
fn descending_order(v: &[f64]) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..v.len()).collect();
    idx.sort_by(|&i, &j| v[j].total_cmp(&v[i]));
    idx
}

/// How many of the descending singular values `sv` to keep (0 means rank 0).
fn select_rank(sv: &[f64], rel_tol: f64, max_rank: Option<usize>, energy: Option<f64>) -> usize {
    let Some(&d_max) = sv.first() else {
        return 0;
    };
    if d_max.is_nan() || d_max <= 0.0 {
        return 0;
    }
    let threshold = rel_tol * d_max;
    let mut rank = sv.iter().take_while(|&&d| d > threshold).count();
    if let Some(fraction) = energy {
        let total: f64 = sv.iter().map(|d| d * d).sum();
        let target = fraction * total;
        let mut acc = 0.0;
        let mut k = 0;
        for d in sv {
            if acc >= target {
                break;
            }
            acc += d * d;
            k += 1;
        }
        rank = rank.min(k.max(1));
    }
    if let Some(limit) = max_rank {
        rank = rank.min(limit);
    }
    rank
}

/// Tolerance for an SVD of a `rows × cols` matrix: the usual numerical-rank floor.
fn svd_tol(rel_tol: f64, rows: usize, cols: usize) -> f64 {
    rel_tol.max(f64::EPSILON * rows.max(cols) as f64)
}

/// Thin, truncated SVD of the (small) centred `A2`: `(U2 (m × r2), d2, V2 (p × r2))`.
fn factor_a2(a2: &DMatrix<f64>, rel_tol: f64) -> Result<A2Factors, CcaError> {
    let (m, p) = a2.shape();
    let tol = svd_tol(rel_tol, m, p);
    let svd = SVD::try_new(a2.clone(), true, true, f64::EPSILON, max_iter(m.min(p)))
        .ok_or(CcaError::NumericalFailure { step: "SVD of A2" })?;
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(CcaError::NumericalFailure { step: "SVD of A2" });
    };
    let order = descending_order(svd.singular_values.as_slice());
    let sv: Vec<f64> = order.iter().map(|&i| svd.singular_values[i]).collect();
    let r2 = select_rank(&sv, tol, None, None);
    if r2 == 0 {
        return Err(CcaError::Degenerate {
            matrix: "Q2",
            what: "state",
            rel_tol: tol,
        });
    }
    let keep = &order[..r2];
    let u2 = u.select_columns(keep);
    let v2 = v_t.select_rows(keep).transpose();
    Ok(A2Factors {
        u2,
        d2: sv[..r2].to_vec(),
        v2,
    })
}

/// The truncated thin SVD `A2 = U2 D2 V2ᵀ`.
struct A2Factors {
    /// `m × r2`.
    u2: DMatrix<f64>,
    /// `r2` singular values, descending.
    d2: Vec<f64>,
    /// `p × r2`.
    v2: DMatrix<f64>,
}

/// The part shared by both routes: from `C = U1ᵀ U2` (`r1 × r2`) and `A2`'s factors, the
/// canonical correlations and `T = U Vᵀ D2 V2ᵀ` (`r1 × p`), so that `G = V1 D1⁻¹ T`.
fn canonical_core(c: DMatrix<f64>, f2: &A2Factors) -> Result<(Vec<f64>, DMatrix<f64>), CcaError> {
    let k = c.nrows().min(c.ncols());
    let svd = SVD::try_new(c, true, true, f64::EPSILON, max_iter(k)).ok_or(
        CcaError::NumericalFailure {
            step: "SVD of U1ᵀU2",
        },
    )?;
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(CcaError::NumericalFailure {
            step: "SVD of U1ᵀU2",
        });
    };
    let order = descending_order(svd.singular_values.as_slice());
    let correlations: Vec<f64> = order
        .iter()
        .map(|&i| svd.singular_values[i].clamp(0.0, 1.0))
        .collect();
    let used = correlations
        .iter()
        .take_while(|&&rho| rho > MIN_CORRELATION)
        .count();
    let keep = &order[..used];
    // Vᵀ D2 V2ᵀ restricted to the used pairs: (used × r2) · (r2 × p).
    let mut vt_d2 = v_t.select_rows(keep);
    for (mut col, &d) in vt_d2.column_iter_mut().zip(&f2.d2) {
        col *= d;
    }
    let t = u.select_columns(keep) * (vt_d2 * f2.v2.transpose());
    Ok((correlations, t))
}

/// Assembles the result in original units: `G = G_scaled · s1 / s2`.
fn finish(
    g_scaled: DMatrix<f64>,
    c1: &Centred,
    c2: &Centred,
    rank: usize,
    correlations: Vec<f64>,
) -> Fit {
    Fit {
        g: g_scaled * (c1.scale / c2.scale),
        rank,
        correlations,
    }
}

/// The Gram route in `f64`.
fn fit_f64(q1: &DMatrix<f64>, q2: &DMatrix<f64>, opts: &CcaOptions) -> Result<Fit, CcaError> {
    opts.validate()?;
    let (c1, c2) = prepare(q1, q2)?;
    let (m, n) = c1.a.shape();
    let tol1 = svd_tol(opts.rel_tol.max(GRAM_REL_TOL_FLOOR), m, n);
    let degenerate = CcaError::Degenerate {
        matrix: "Q1",
        what: "patch",
        rel_tol: tol1,
    };
    let f2 = factor_a2(&c2.a, opts.rel_tol)?;
    let a1 = &c1.a;
    let (g, r1, correlations) = if m <= n {
        // K = A1 A1ᵀ = Q T Qᵀ (tridiagonal T = Z Λ Zᵀ), so the eigenvectors are Q Z.
        // With Y = (Q Z)ᵀ U2, U1ᵀ U2 is the kept rows of Y, and
        // G = A1ᵀ · Q Z X with X = (D1⁻² T) placed in the kept rows (zero elsewhere).
        let (q, diag, off) = SymmetricTridiagonal::new(gram_rows(a1)).unpack();
        let mut d: Vec<f64> = diag.iter().copied().collect();
        let rotations =
            tridiagonal_ql(&mut d, off.as_slice()).ok_or(CcaError::NumericalFailure {
                step: "eigendecomposition of the Gram matrix",
            })?;
        let order = descending_order(&d);
        let sv: Vec<f64> = order.iter().map(|&i| d[i].max(0.0).sqrt()).collect();
        let r1 = select_rank(&sv, tol1, opts.max_rank, opts.energy);
        if r1 == 0 {
            return Err(degenerate);
        }
        let keep = &order[..r1];
        let r2 = f2.u2.ncols();
        // Y = Zᵀ Qᵀ U2, stored row-major (m rows of r2) for the rotations.
        let qt_u2 = q.tr_mul(&f2.u2);
        let mut y = qt_u2.transpose().as_slice().to_vec();
        apply_rotations_t(&rotations, &mut y, r2);
        let c = DMatrix::from_fn(r1, r2, |i, j| y[keep[i] * r2 + j]);
        let (correlations, t) = canonical_core(c, &f2)?;
        let p = t.ncols();
        let mut x = vec![0.0f64; m * p];
        for (i, &k) in keep.iter().enumerate() {
            let inv_d2 = 1.0 / (sv[i] * sv[i]);
            for j in 0..p {
                x[k * p + j] = t[(i, j)] * inv_d2;
            }
        }
        apply_rotations(&rotations, &mut x, p);
        let zx = DMatrix::from_row_slice(m, p, &x);
        let mm = q * zx; // m × p
        let a1_t = DMatrixView::from_slice_with_strides(a1.as_slice(), n, m, m, 1);
        (mul_padded(&a1_t, &mm), r1, correlations)
    } else {
        // K = A1ᵀ A1 = V1 D1² V1ᵀ;  U1 = A1 V1 D1⁻¹;  G = V1 D1⁻¹ T.
        let GramEigen { sv, order, vectors } = gram_eigen(gram_rows(&a1.transpose()))?;
        let r1 = select_rank(&sv, tol1, opts.max_rank, opts.energy);
        if r1 == 0 {
            return Err(degenerate);
        }
        let mut v1_dinv = vectors.select_columns(&order[..r1]);
        for (mut col, &d) in v1_dinv.column_iter_mut().zip(&sv[..r1]) {
            col /= d;
        }
        let u1 = a1 * &v1_dinv;
        let (correlations, t) = canonical_core(u1.tr_mul(&f2.u2), &f2)?;
        (v1_dinv * t, r1, correlations)
    };
    Ok(finish(g, &c1, &c2, r1, correlations))
}

/// The literal formula with an SVD of `A1ᵀ`, in `f64`.
fn fit_svd_reference_f64(
    q1: &DMatrix<f64>,
    q2: &DMatrix<f64>,
    opts: &CcaOptions,
) -> Result<Fit, CcaError> {
    opts.validate()?;
    let (c1, c2) = prepare(q1, q2)?;
    let (m, n) = c1.a.shape();
    let tol1 = svd_tol(opts.rel_tol, m, n);
    let f2 = factor_a2(&c2.a, opts.rel_tol)?;
    // A1ᵀ = V1 D1 U1ᵀ.
    let svd = SVD::try_new(
        c1.a.transpose(),
        true,
        true,
        f64::EPSILON,
        max_iter(m.min(n)),
    )
    .ok_or(CcaError::NumericalFailure {
        step: "SVD of A1ᵀ"
    })?;
    let (Some(v1), Some(u1_t)) = (svd.u, svd.v_t) else {
        return Err(CcaError::NumericalFailure {
            step: "SVD of A1ᵀ"
        });
    };
    let order = descending_order(svd.singular_values.as_slice());
    let sv: Vec<f64> = order.iter().map(|&i| svd.singular_values[i]).collect();
    let r1 = select_rank(&sv, tol1, opts.max_rank, opts.energy);
    if r1 == 0 {
        return Err(CcaError::Degenerate {
            matrix: "Q1",
            what: "patch",
            rel_tol: tol1,
        });
    }
    let keep = &order[..r1];
    let u1 = u1_t.select_rows(keep).transpose();
    let mut v1_dinv = v1.select_columns(keep);
    for (mut col, &d) in v1_dinv.column_iter_mut().zip(&sv[..r1]) {
        col /= d;
    }
    let (correlations, t) = canonical_core(u1.tr_mul(&f2.u2), &f2)?;
    Ok(finish(v1_dinv * t, &c1, &c2, r1, correlations))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The crate's generator, with Gaussian matrices.
    struct Rng(crate::rng::SplitMix64);

    impl Rng {
        fn seeded(seed: u64) -> Self {
            Self(crate::rng::SplitMix64::new(seed))
        }

        fn gauss(&mut self) -> f64 {
            self.0.gauss()
        }

        fn matrix(&mut self, rows: usize, cols: usize) -> DMatrix<f64> {
            DMatrix::from_fn(rows, cols, |_, _| self.gauss())
        }
    }

    fn centred(q: &DMatrix<f64>) -> DMatrix<f64> {
        let mean = q.row_mean();
        DMatrix::from_fn(q.nrows(), q.ncols(), |i, j| q[(i, j)] - mean[j])
    }

    fn rel_fro(a: &DMatrix<f64>, b: &DMatrix<f64>) -> f64 {
        (a - b).norm() / b.norm()
    }

    /// `G` (`n × p`) of a [`LinearMap`], in f64.
    fn g_of(map: &LinearMap) -> DMatrix<f64> {
        DMatrix::from_fn(map.n_inputs, map.n_outputs, |i, j| {
            f64::from(map.gt[j * map.n_inputs + i])
        })
    }

    /// Adds the same random row to every row (a common offset the centring must remove).
    fn add_offset(q: &mut DMatrix<f64>, rng: &mut Rng, size: f64) {
        for j in 0..q.ncols() {
            let o = size * rng.gauss();
            q.column_mut(j).add_scalar_mut(o);
        }
    }

    /// Singular values of the centred matrix, descending.
    fn centred_singular_values(q: &DMatrix<f64>) -> Vec<f64> {
        let mut sv: Vec<f64> = centred(q).singular_values().iter().copied().collect();
        sv.sort_by(|a, b| b.total_cmp(a));
        sv
    }

    fn opts() -> CcaOptions {
        CcaOptions::default()
    }

    // 1. A known linear relation is recovered, on the training set and on held-out data.
    #[test]
    fn known_linear_relation_is_recovered() {
        let mut rng = Rng::seeded(1);
        let (m, n, p, r) = (120, 400, 4, 30);
        let rr = rng.matrix(r, n);
        let b = rr.transpose() * rng.matrix(r, p); // in Q1's row space
        let offset1: Vec<f64> = (0..n).map(|_| 3.0 * rng.gauss()).collect();
        let offset2 = [1.0, -2.0, 0.5, 4.0];
        let sample = |rng: &mut Rng, rows: usize| {
            let mut q1 = rng.matrix(rows, r) * &rr + rng.matrix(rows, n) * 1e-10;
            let q2_lin = &q1 * &b; // exact relation for the residual part
            for (mut col, &o) in q1.column_iter_mut().zip(&offset1) {
                col.add_scalar_mut(o);
            }
            let mut q2 = q2_lin;
            // Q2 = (Q1 − offset1)·B + offset2, an affine relation.
            for (mut col, &o) in q2.column_iter_mut().zip(&offset2) {
                col.add_scalar_mut(o);
            }
            (q1, q2)
        };
        let (q1, q2) = sample(&mut rng, m);
        let fit = fit_f64(&q1, &q2, &opts()).expect("fit");
        assert_eq!(fit.rank, r, "the 1e-10 noise directions must be truncated");
        let (a1, a2) = (centred(&q1), centred(&q2));
        let err = rel_fro(&(&a1 * &fit.g), &a2);
        assert!(err < 1e-8, "training prediction error {err:e}");
        for &rho in &fit.correlations {
            assert!((rho - 1.0).abs() < 1e-9, "correlation {rho}");
        }

        // Held-out samples from the same distribution, relative to the training means:
        // mean(Q2) + (q − mean(Q1))·G.
        let (mean1, mean2) = (q1.row_mean(), q2.row_mean());
        let (t1, t2) = sample(&mut rng, 50);
        let r_held = DMatrix::from_fn(50, n, |i, j| t1[(i, j)] - mean1[j]);
        let mut pred = &r_held * &fit.g;
        for (mut col, &mu) in pred.column_iter_mut().zip(mean2.iter()) {
            col.add_scalar_mut(mu);
        }
        let err = rel_fro(&pred, &t2);
        assert!(err < 1e-7, "held-out prediction error {err:e}");

        // The same through the f32 map.
        let map = fit.into_linear_map().expect("map");
        let mut pred = DMatrix::<f64>::zeros(50, p);
        let mut out = vec![0.0; p];
        for i in 0..50 {
            let row: Vec<f32> = r_held.row(i).iter().map(|&x| x as f32).collect();
            map.apply(&row, &mut out).expect("apply");
            for j in 0..p {
                pred[(i, j)] = out[j] + mean2[j];
            }
        }
        let err = rel_fro(&pred, &t2);
        assert!(
            err < 1e-4,
            "held-out prediction error through f32 map {err:e}"
        );
    }

    fn assert_routes_agree(q1: &DMatrix<f64>, q2: &DMatrix<f64>, o: &CcaOptions, what: &str) {
        let gram = fit_f64(q1, q2, o).expect("fit");
        let svd = fit_svd_reference_f64(q1, q2, o).expect("reference");
        assert_eq!(gram.rank, svd.rank, "{what}: rank");
        let err = rel_fro(&gram.g, &svd.g);
        assert!(err < 1e-8, "{what}: relative difference of G {err:e}");
        assert_eq!(gram.correlations.len(), svd.correlations.len(), "{what}");
        for (a, b) in gram.correlations.iter().zip(&svd.correlations) {
            assert!((a - b).abs() < 1e-9, "{what}: correlations {a} vs {b}");
        }
    }

    // 2. The Gram route and the literal SVD formula give the same G.
    #[test]
    fn gram_route_matches_svd_reference() {
        let mut rng = Rng::seeded(2);
        // Full rank, m < n.
        let mut q1 = rng.matrix(60, 200);
        add_offset(&mut q1, &mut rng, 5.0);
        let q2 = rng.matrix(60, 5);
        assert_routes_agree(&q1, &q2, &opts(), "full rank");
        let fit = fit_f64(&q1, &q2, &opts()).expect("fit");
        assert_eq!(fit.rank, 59);
        let limited = CcaOptions {
            max_rank: Some(20),
            ..opts()
        };
        assert_routes_agree(&q1, &q2, &limited, "full rank, max_rank 20");

        // Rank deficient (rank 12), m < n, random Q2 (correlations well below 1).
        let mut q1 = rng.matrix(60, 12) * rng.matrix(12, 200);
        add_offset(&mut q1, &mut rng, 5.0);
        let mut q2 = rng.matrix(60, 5);
        add_offset(&mut q2, &mut rng, 1.0);
        assert_routes_agree(&q1, &q2, &opts(), "rank deficient");
        let fit = fit_f64(&q1, &q2, &opts()).expect("fit");
        assert_eq!(fit.rank, 12);
        assert!(fit.correlations[4] < 0.9, "{:?}", fit.correlations);

        // More samples than pixels (n < m: the n × n Gram matrix is used).
        let q1 = rng.matrix(150, 40);
        let q2 = &q1 * rng.matrix(40, 4) + rng.matrix(150, 4) * 0.5;
        assert_routes_agree(&q1, &q2, &opts(), "n < m");
        let energy = CcaOptions {
            energy: Some(0.8),
            ..opts()
        };
        assert_routes_agree(&q1, &q2, &energy, "n < m, energy 0.8");

        // p larger than the rank of Q1.
        let q1 = rng.matrix(30, 3) * rng.matrix(3, 50);
        let q2 = rng.matrix(30, 6);
        assert_routes_agree(&q1, &q2, &opts(), "p > rank");
        let fit = fit_f64(&q1, &q2, &opts()).expect("fit");
        assert_eq!((fit.rank, fit.correlations.len()), (3, 3));
    }

    // 3. Small cases worked out by hand.
    //
    // Case A (m = 4 > n = 2, so the n × n Gram route is used):
    //   Q1 = [1 0; −1 0; 0 1; 0 −1] + (10, −3) on every row, q2 = (2, 0, −1, −1) + 5.
    //   Centring removes the offsets: A1's columns c1 = (1, −1, 0, 0) and c2 = (0, 0, 1, −1)
    //   are orthogonal with norm √2, so A1 = U1 D1 V1ᵀ with U1 = [c1/√2, c2/√2],
    //   D1 = √2·I, V1 = I. A2 = (2, 0, −1, −1)ᵀ has norm √6: U2 = A2/√6, D2 = √6, V2 = 1.
    //   U1ᵀU2 = (c1·A2, c2·A2)/(√2·√6) = (2, 0)/√12 = (1/√3, 0)ᵀ, whose SVD is
    //   U = (1, 0)ᵀ, D = 1/√3, V = 1. So the canonical correlation is 1/√3 and
    //   G = V1 D1⁻¹ U Vᵀ D2 V2ᵀ = (1/√2)·(1, 0)ᵀ·√6 = (√3, 0)ᵀ.
    //   (Least squares would give (1, 0)ᵀ: CCA divides by the correlation.)
    //
    // Case B (m = 3 ≤ n = 3, so the m × m Gram route is used; A1 has rank 1):
    //   Q1 = [1 0 0; −1 0 0; 0 0 0], q2 = (1, 0, −1); both are already centred.
    //   A1 = u·√2·e1ᵀ with u = (1, −1, 0)/√2; A2 = (1, 0, −1)ᵀ = U2·√2 with
    //   U2 = (1, 0, −1)/√2. U1ᵀU2 = u·U2 = 1/2: correlation 1/2, U = V = 1.
    //   G = e1·(1/√2)·1·√2·1 = e1 = (1, 0, 0)ᵀ (least squares: (1/2, 0, 0)ᵀ).
    #[test]
    fn hand_computed_cases() {
        let q1 = DMatrix::from_row_slice(4, 2, &[11.0, -3.0, 9.0, -3.0, 10.0, -2.0, 10.0, -4.0]);
        let q2 = DMatrix::from_column_slice(4, 1, &[7.0, 5.0, 4.0, 4.0]);
        let s3 = 3.0f64.sqrt();
        for fit in [
            fit_f64(&q1, &q2, &opts()).expect("fit"),
            fit_svd_reference_f64(&q1, &q2, &opts()).expect("reference"),
        ] {
            assert_eq!(fit.rank, 2);
            assert!((fit.g[(0, 0)] - s3).abs() < 1e-12, "{}", fit.g);
            assert!(fit.g[(1, 0)].abs() < 1e-12, "{}", fit.g);
            assert_eq!(fit.correlations.len(), 1);
            assert!((fit.correlations[0] - 1.0 / s3).abs() < 1e-12);
        }
        let map = fit(&q1, &q2, &opts()).expect("fit");
        assert_eq!((map.n_inputs, map.n_outputs), (2, 1));
        assert_eq!(map.gt, vec![s3 as f32, 0.0]);

        let q1 = DMatrix::from_row_slice(3, 3, &[1.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let q2 = DMatrix::from_column_slice(3, 1, &[1.0, 0.0, -1.0]);
        for fit in [
            fit_f64(&q1, &q2, &opts()).expect("fit"),
            fit_svd_reference_f64(&q1, &q2, &opts()).expect("reference"),
        ] {
            assert_eq!(fit.rank, 1);
            let expected = DMatrix::from_column_slice(3, 1, &[1.0, 0.0, 0.0]);
            assert!((&fit.g - expected).norm() < 1e-12, "{}", fit.g);
            assert!((fit.correlations[0] - 0.5).abs() < 1e-12);
        }
    }

    // 4. Canonical correlations.
    #[test]
    fn correlations_are_one_for_linear_and_small_for_independent_data() {
        let mut rng = Rng::seeded(4);
        // Exact linear relation, more samples than pixels.
        let q1 = rng.matrix(100, 30);
        let q2 = &q1 * rng.matrix(30, 4);
        let map = fit(&q1, &q2, &opts()).expect("fit");
        assert_eq!(map.correlations.len(), 4);
        for &rho in &map.correlations {
            assert!((rho - 1.0).abs() < 1e-9, "{:?}", map.correlations);
        }
        // Exact linear relation, rank-deficient Q1 with fewer samples than pixels.
        let q1 = rng.matrix(50, 10) * rng.matrix(10, 80);
        let q2 = &q1 * rng.matrix(80, 3);
        let map = fit(&q1, &q2, &opts()).expect("fit");
        for &rho in &map.correlations {
            assert!((rho - 1.0).abs() < 1e-9, "{:?}", map.correlations);
        }
        // Independent noise with m ≫ n: correlations ~ (√n + √p)/√m ≈ 0.09.
        let q1 = rng.matrix(2000, 5);
        let q2 = rng.matrix(2000, 3);
        let map = fit(&q1, &q2, &opts()).expect("fit");
        assert_eq!(map.correlations.len(), 3);
        for &rho in &map.correlations {
            assert!(rho > 0.0 && rho < 0.15, "{:?}", map.correlations);
        }
        // Independent noise but more pixels than samples and no truncation: A1 spans the
        // whole centred sample space, so the correlations are trivially 1.
        let q1 = rng.matrix(40, 100);
        let q2 = rng.matrix(40, 3);
        let map = fit(&q1, &q2, &opts()).expect("fit");
        for &rho in &map.correlations {
            assert!((rho - 1.0).abs() < 1e-9, "{:?}", map.correlations);
        }
        // ... which truncation undoes.
        let limited = CcaOptions {
            max_rank: Some(5),
            ..opts()
        };
        let map = fit(&q1, &q2, &limited).expect("fit");
        assert!(map.correlations[0] < 0.9, "{:?}", map.correlations);
    }

    /// A unit vector orthogonal to the columns of `basis`.
    fn orthogonal_unit(basis: &DMatrix<f64>, rng: &mut Rng) -> DMatrix<f64> {
        let q = basis.clone().qr().q();
        let mut x = rng.matrix(basis.nrows(), 1);
        for _ in 0..2 {
            x -= &q * (q.transpose() * &x);
        }
        let norm = x.norm();
        x / norm
    }

    // 5. Truncation.
    #[test]
    fn negligible_directions_are_truncated() {
        let mut rng = Rng::seeded(5);
        let (m, n, r) = (50, 80, 20);
        let l = rng.matrix(m, r);
        let rr = rng.matrix(r, n);
        let q1 = &l * &rr;
        let q2 = rng.matrix(m, 4);
        // u ⊥ (1, columns of L) so u stays centred and ⊥ A1's column space; v ⊥ rows of R.
        let mut l1 = DMatrix::from_element(m, r + 1, 1.0);
        l1.columns_mut(1, r).copy_from(&l);
        let u = orthogonal_unit(&l1, &mut rng);
        let v = orthogonal_unit(&rr.transpose(), &mut rng);
        let d_max = centred_singular_values(&q1)[0];
        let q1_tiny = &q1 + &u * v.transpose() * (1e-12 * d_max);

        let base = fit_f64(&q1, &q2, &opts()).expect("fit");
        let tiny = fit_f64(&q1_tiny, &q2, &opts()).expect("fit");
        assert_eq!((base.rank, tiny.rank), (r, r));
        let err = rel_fro(&tiny.g, &base.g);
        assert!(err < 1e-8, "tiny direction changed G by {err:e}");
        // Asking for rel_tol 0 does not take fit below its Gram noise floor.
        let zero_tol = CcaOptions {
            rel_tol: 0.0,
            ..opts()
        };
        assert_eq!(fit_f64(&q1_tiny, &q2, &zero_tol).expect("fit").rank, r);
        let reference = fit_svd_reference_f64(&q1_tiny, &q2, &opts()).expect("reference");
        assert_eq!(reference.rank, r);
        assert!(rel_fro(&reference.g, &base.g) < 1e-8);
        // Without truncation the tiny direction is kept and dominates G: the test above
        // would see it.
        let keep_all = CcaOptions {
            rel_tol: 1e-15,
            ..opts()
        };
        let untruncated = fit_svd_reference_f64(&q1_tiny, &q2, &keep_all).expect("reference");
        assert_eq!(untruncated.rank, r + 1);
        assert!(untruncated.g.norm() > 1e6 * base.g.norm());
    }

    #[test]
    fn max_rank_and_energy_reduce_rank() {
        let mut rng = Rng::seeded(6);
        let q1 = rng.matrix(60, 200);
        let q2 = rng.matrix(60, 5);
        let sv = centred_singular_values(&q1);
        let total: f64 = sv.iter().map(|d| d * d).sum();
        let mut acc = 0.0;
        let expected_energy_rank = 1 + sv
            .iter()
            .position(|d| {
                acc += d * d;
                acc >= 0.5 * total
            })
            .expect("reaches half");
        assert!(expected_energy_rank > 5 && expected_energy_rank < 59);
        for route in [fit, fit_svd_reference] {
            assert_eq!(route(&q1, &q2, &opts()).expect("fit").rank, 59);
            let o = CcaOptions {
                max_rank: Some(7),
                ..opts()
            };
            assert_eq!(route(&q1, &q2, &o).expect("fit").rank, 7);
            let o = CcaOptions {
                energy: Some(0.5),
                ..opts()
            };
            assert_eq!(route(&q1, &q2, &o).expect("fit").rank, expected_energy_rank);
            let o = CcaOptions {
                energy: Some(0.5),
                max_rank: Some(3),
                ..opts()
            };
            assert_eq!(route(&q1, &q2, &o).expect("fit").rank, 3);
            let o = CcaOptions {
                rel_tol: 0.5,
                ..opts()
            };
            let expected = sv.iter().filter(|&&d| d > 0.5 * sv[0]).count();
            assert_eq!(route(&q1, &q2, &o).expect("fit").rank, expected);
        }
    }

    #[test]
    fn extreme_scales_do_not_overflow() {
        let mut rng = Rng::seeded(7);
        let q1 = rng.matrix(40, 90);
        let q2 = rng.matrix(40, 4);
        let base = fit_f64(&q1, &q2, &opts()).expect("fit");
        let big = fit_f64(&(&q1 * 1e200), &(&q2 * 1e-100), &opts()).expect("fit");
        let err = rel_fro(&(&big.g * 1e300), &base.g);
        assert!(err < 1e-10, "scaled fit differs by {err:e}");
        let small = fit_f64(&(&q1 * 1e-200), &q2, &opts()).expect("fit");
        let err = rel_fro(&(&small.g * 1e-200), &base.g);
        assert!(err < 1e-10, "scaled fit differs by {err:e}");
    }

    // 6. Errors.
    #[test]
    fn bad_inputs_are_reported() {
        let mut rng = Rng::seeded(8);
        for route in [fit, fit_svd_reference] {
            let e = route(&rng.matrix(5, 3), &rng.matrix(4, 2), &opts()).unwrap_err();
            assert!(
                matches!(
                    e,
                    CcaError::ShapeMismatch {
                        q1_rows: 5,
                        q2_rows: 4
                    }
                ),
                "{e:?}"
            );
            for m in [0, 1] {
                let e = route(&rng.matrix(m, 3), &rng.matrix(m, 2), &opts()).unwrap_err();
                assert!(matches!(e, CcaError::TooFewSamples { got, needed: 2 } if got == m));
            }
            let e = route(&rng.matrix(5, 0), &rng.matrix(5, 2), &opts()).unwrap_err();
            assert!(matches!(e, CcaError::EmptyInput { matrix: "Q1" }), "{e:?}");
            let e = route(&rng.matrix(5, 3), &rng.matrix(5, 0), &opts()).unwrap_err();
            assert!(matches!(e, CcaError::EmptyInput { matrix: "Q2" }), "{e:?}");

            let mut q1 = rng.matrix(10, 6);
            q1[(5, 1)] = f64::NAN;
            q1[(3, 4)] = f64::NAN;
            let e = route(&q1, &rng.matrix(10, 2), &opts()).unwrap_err();
            assert!(
                matches!(
                    e,
                    CcaError::NonFinite {
                        matrix: "Q1",
                        row: 3,
                        col: 4,
                        ..
                    }
                ),
                "{e:?}"
            );
            assert!(e.to_string().contains("row 3, column 4"), "{e}");
            let mut q2 = rng.matrix(10, 2);
            q2[(7, 0)] = f64::INFINITY;
            let e = route(&rng.matrix(10, 6), &q2, &opts()).unwrap_err();
            assert!(
                matches!(
                    e,
                    CcaError::NonFinite {
                        matrix: "Q2",
                        row: 7,
                        col: 0,
                        ..
                    }
                ),
                "{e:?}"
            );

            let constant = DMatrix::from_fn(10, 6, |_, j| j as f64);
            let e = route(&constant, &rng.matrix(10, 2), &opts()).unwrap_err();
            assert!(
                matches!(e, CcaError::Degenerate { matrix: "Q1", .. }),
                "{e:?}"
            );
            let constant = DMatrix::from_element(10, 2, 0.1);
            let e = route(&rng.matrix(10, 6), &constant, &opts()).unwrap_err();
            assert!(
                matches!(e, CcaError::Degenerate { matrix: "Q2", .. }),
                "{e:?}"
            );

            for bad in [
                CcaOptions {
                    rel_tol: -1.0,
                    ..opts()
                },
                CcaOptions {
                    rel_tol: f64::NAN,
                    ..opts()
                },
                CcaOptions {
                    rel_tol: 1.0,
                    ..opts()
                },
                CcaOptions {
                    max_rank: Some(0),
                    ..opts()
                },
                CcaOptions {
                    energy: Some(0.0),
                    ..opts()
                },
                CcaOptions {
                    energy: Some(1.5),
                    ..opts()
                },
            ] {
                let e = route(&rng.matrix(10, 6), &rng.matrix(10, 2), &bad).unwrap_err();
                assert!(
                    matches!(e, CcaError::InvalidOptions { .. }),
                    "{bad:?}: {e:?}"
                );
            }
        }
        // A constant column of Q2 is dropped, not an error: its output is then zero.
        let q1 = rng.matrix(20, 30);
        let mut q2 = rng.matrix(20, 3);
        q2.column_mut(1).fill(0.3);
        let map = fit(&q1, &q2, &opts()).expect("fit");
        assert!(
            map.gt[30..60].iter().all(|&g| g.abs() < 1e-6),
            "{:?}",
            &map.gt[30..60]
        );
    }

    #[test]
    fn apply_checks_lengths() {
        let mut rng = Rng::seeded(9);
        let map = fit(&rng.matrix(20, 30), &rng.matrix(20, 3), &opts()).expect("fit");
        let mut out = [0.0; 3];
        let e = map.apply(&[0.0; 29], &mut out).unwrap_err();
        assert!(
            matches!(
                e,
                CcaError::LengthMismatch {
                    expected: 30,
                    got: 29,
                    ..
                }
            ),
            "{e:?}"
        );
        let e = map.apply(&[0.0; 30], &mut [0.0; 4]).unwrap_err();
        assert!(
            matches!(
                e,
                CcaError::LengthMismatch {
                    expected: 3,
                    got: 4,
                    ..
                }
            ),
            "{e:?}"
        );
        let e = map.apply(&[0.0; 31], &mut out).unwrap_err();
        assert!(matches!(e, CcaError::LengthMismatch { .. }), "{e:?}");
        assert!(e.to_string().contains("residual r has length 31"), "{e}");
        assert!(map.apply(&[0.0; 30], &mut out).is_ok());
        let mut broken = map.clone();
        broken.gt.pop();
        assert!(broken.validate().is_err());
        let e = broken.apply(&[0.0; 30], &mut out).unwrap_err();
        assert!(
            matches!(
                e,
                CcaError::LengthMismatch {
                    expected: 90,
                    got: 89,
                    ..
                }
            ),
            "{e:?}"
        );
        // apply_unchecked with wrong lengths must not panic in release (only debug_assert).
        if !cfg!(debug_assertions) {
            broken.apply_unchecked(&[0.0; 7], &mut out);
        }
    }

    // 7. apply, apply_unchecked and a naive f64 loop agree.
    #[test]
    fn apply_matches_naive_loop() {
        let mut rng = Rng::seeded(10);
        for &(n, p) in &[
            (1, 1),
            (7, 4),
            (16, 5),
            (1003, 6),
            (2500, 5),
            (6912, 6),
            (2049, 7),
            (3568, 3),
            (40, 2),
        ] {
            let gt: Vec<f32> = (0..n * p).map(|_| rng.gauss() as f32).collect();
            let map = LinearMap {
                n_inputs: n,
                n_outputs: p,
                gt,
                rank: 1,
                correlations: vec![1.0],
            };
            let r: Vec<f32> = (0..n).map(|_| rng.gauss() as f32).collect();
            let mut checked = vec![0.0; p];
            let mut unchecked = vec![0.0; p];
            map.apply(&r, &mut checked).expect("apply");
            map.apply_unchecked(&r, &mut unchecked);
            for j in 0..p {
                let row = &map.gt[j * n..(j + 1) * n];
                let naive: f64 = row
                    .iter()
                    .zip(&r)
                    .map(|(&g, &x)| f64::from(g) * f64::from(x))
                    .sum();
                let scale: f64 = row
                    .iter()
                    .zip(&r)
                    .map(|(&g, &x)| f64::from(g * x).abs())
                    .sum();
                assert_eq!(checked[j], unchecked[j]);
                // The AVX2 path (where the CPU has it) and the scalar one: identical bits.
                let mut scalar = vec![0.0; p];
                crate::dispatch::with_scalar(|| map.apply_unchecked(&r, &mut scalar));
                assert_eq!(scalar[j].to_bits(), unchecked[j].to_bits(), "n={n} j={j}");
                let tol = 1e-6 * scale;
                assert!(
                    (checked[j] - naive).abs() <= tol,
                    "n={n} j={j}: {} vs {naive}",
                    checked[j]
                );
            }
        }
        // A 2 × 2 case by hand: G = [1 3; 2 4], r = (3, 4) → (3 + 8, 9 + 16).
        let map = LinearMap {
            n_inputs: 2,
            n_outputs: 2,
            gt: vec![1.0, 2.0, 3.0, 4.0],
            rank: 2,
            correlations: vec![],
        };
        let mut out = [0.0; 2];
        map.apply(&[3.0, 4.0], &mut out).expect("apply");
        assert_eq!(out, [11.0, 25.0]);
    }

    #[test]
    fn map_reproduces_f64_fit() {
        let mut rng = Rng::seeded(11);
        let q1 = rng.matrix(40, 70);
        let q2 = rng.matrix(40, 5);
        let fit = fit_f64(&q1, &q2, &opts()).expect("fit");
        let map = fit.clone().into_linear_map().expect("map");
        assert!(rel_fro(&g_of(&map), &fit.g) < 1e-7);
        let a1 = centred(&q1);
        let expected = &a1 * &fit.g;
        let mut out = vec![0.0; 5];
        for i in 0..40 {
            let row: Vec<f32> = a1.row(i).iter().map(|&x| x as f32).collect();
            map.apply(&row, &mut out).expect("apply");
            for j in 0..5 {
                assert!((out[j] - expected[(i, j)]).abs() < 1e-4 * (1.0 + expected[(i, j)].abs()));
            }
        }
    }

    #[test]
    fn tridiagonal_ql_diagonalises() {
        let mut rng = Rng::seeded(12);
        let n = 60;
        let mut d: Vec<f64> = (0..n).map(|_| rng.gauss()).collect();
        let mut off: Vec<f64> = (0..n - 1).map(|_| rng.gauss()).collect();
        off[10] = 0.0; // a split
        d[30] = d[31]; // a repeated diagonal
        off[40] = 1e-300;
        let t = DMatrix::from_fn(n, n, |i, j| {
            if i == j {
                d[i]
            } else if i + 1 == j {
                off[i]
            } else if j + 1 == i {
                off[j]
            } else {
                0.0
            }
        });
        let mut values = d.clone();
        let rotations = tridiagonal_ql(&mut values, &off).expect("converges");
        let mut expected: Vec<f64> = t.symmetric_eigenvalues().iter().copied().collect();
        expected.sort_by(f64::total_cmp);
        let mut got = values.clone();
        got.sort_by(f64::total_cmp);
        for (a, b) in got.iter().zip(&expected) {
            assert!((a - b).abs() < 1e-12 * t.norm(), "{a} vs {b}");
        }
        // Z Λ Zᵀ X = T X and Z Zᵀ X = X for a random block X.
        let width = 3;
        let x = rng.matrix(n, width);
        let mut y = x.transpose().as_slice().to_vec(); // row-major
        apply_rotations_t(&rotations, &mut y, width);
        let mut round_trip = y.clone();
        apply_rotations(&rotations, &mut round_trip, width);
        for (i, lambda) in values.iter().enumerate() {
            for v in &mut y[i * width..(i + 1) * width] {
                *v *= lambda;
            }
        }
        apply_rotations(&rotations, &mut y, width);
        let zlzx = DMatrix::from_row_slice(n, width, &y);
        assert!(rel_fro(&zlzx, &(&t * &x)) < 1e-12);
        assert!(rel_fro(&DMatrix::from_row_slice(n, width, &round_trip), &x) < 1e-13);
    }

    #[test]
    fn tridiagonal_ql_handles_rank_deficient_gram_matrices() {
        let mut rng = Rng::seeded(13);
        // Tridiagonalised Gram matrices with clusters of eigenvalues at the noise level
        // (the case a purely relative deflation test cannot finish), plus a graded one.
        let mut cases = Vec::new();
        for &(m, n, r) in &[(40usize, 90usize, 5usize), (60, 200, 30), (25, 25, 24)] {
            let a = centred(&(rng.matrix(m, r) * rng.matrix(r, n)));
            cases.push(gram_rows(&a));
        }
        let graded = DMatrix::from_fn(30, 30, |i, j| {
            let g = 10f64.powi(-(i.min(j) as i32) / 2);
            if i == j {
                g * 2.0
            } else if i.abs_diff(j) == 1 {
                g
            } else {
                0.0
            }
        });
        cases.push(graded);
        for k in cases {
            let dim = k.nrows();
            let (q, diag, off) = SymmetricTridiagonal::new(k.clone()).unpack();
            let mut values: Vec<f64> = diag.iter().copied().collect();
            let rotations = tridiagonal_ql(&mut values, off.as_slice()).expect("converges");
            // (Q Z) Λ (Q Z)ᵀ X = K X.
            let x = rng.matrix(dim, 4);
            let mut y = q.tr_mul(&x).transpose().as_slice().to_vec();
            apply_rotations_t(&rotations, &mut y, 4);
            for (i, lambda) in values.iter().enumerate() {
                for v in &mut y[i * 4..(i + 1) * 4] {
                    *v *= lambda;
                }
            }
            apply_rotations(&rotations, &mut y, 4);
            let kx = q * DMatrix::from_row_slice(dim, 4, &y);
            let err = (&kx - &k * &x).norm() / (k.norm() * x.norm());
            assert!(err < 1e-14, "dim {dim}: {err:e}");
            let mut expected: Vec<f64> = k.symmetric_eigenvalues().iter().copied().collect();
            expected.sort_by(f64::total_cmp);
            values.sort_by(f64::total_cmp);
            for (a, b) in values.iter().zip(&expected) {
                assert!((a - b).abs() < 1e-13 * k.norm(), "{a} vs {b}");
            }
        }
    }

    #[test]
    fn strided_products_are_right_for_small_and_large_shapes() {
        let mut rng = Rng::seeded(14);
        for &(r, c) in &[
            (1usize, 1usize),
            (2, 7),
            (5, 5),
            (6, 6),
            (7, 3),
            (65, 40),
            (130, 9),
        ] {
            let a = rng.matrix(r, c);
            let k = gram_rows(&a);
            assert!(
                (&k - &a * a.transpose()).norm() <= 1e-13 * (1.0 + k.norm()),
                "{r}×{c}"
            );
            for p in [1, 5, 6, 8] {
                let b = rng.matrix(r, p);
                let a_t = DMatrixView::from_slice_with_strides(a.as_slice(), c, r, r, 1);
                let got = mul_padded(&a_t, &b);
                let want = a.transpose() * &b;
                assert!(
                    (&got - &want).norm() <= 1e-13 * (1.0 + want.norm()),
                    "{r}×{c}·{p}"
                );
            }
        }
    }

    #[test]
    fn options_round_trip_default() {
        let o = CcaOptions::default();
        assert_eq!(o.rel_tol, 1e-6);
        assert_eq!((o.max_rank, o.energy), (None, None));
        assert!(o.validate().is_ok());
    }
}
