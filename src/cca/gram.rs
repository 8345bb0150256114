//! The linear algebra of the Gram route ([`super`]'s "How `fit` computes it"): the
//! blocked Gram product, the padded products, and the eigendecomposition of the Gram
//! matrix by tridiagonal reduction and an implicit QL iteration that records its Givens
//! rotations instead of accumulating the eigenvectors.

use super::*;

/// `rows · rowsᵀ` for a column-major matrix, as a blocked product over the lower
/// triangle (mirrored to the upper one at the end).
pub(super) fn gram_rows(a: &DMatrix<f64>) -> DMatrix<f64> {
    let (r, c) = a.shape();
    let mut k = DMatrix::<f64>::zeros(r, r);
    let blocks = r.div_ceil(GRAM_BLOCK).max(1);
    let block = r.div_ceil(blocks);
    let data = a.as_slice();
    let mut i0 = 0;
    while i0 < r {
        let b = block.min(r - i0);
        let end = i0 + b;
        // Rows i0..end of `a` (b × c), and rows 0..end of `a` transposed (c × end): its
        // element (j, i) is a[i, j].
        let lhs = DMatrixView::from_slice_with_strides(&data[i0..], b, c, 1, r);
        let rhs_t = DMatrixView::from_slice_with_strides(data, c, end, r, 1);
        gemm_into(&mut k.view_mut((i0, 0), (b, end)), &lhs, &rhs_t);
        i0 = end;
    }
    for j in 0..r {
        for i in 0..j {
            k[(i, j)] = k[(j, i)];
        }
    }
    k
}

/// A matrix view with arbitrary strides.
pub(super) type StridedView<'a> = DMatrixView<'a, f64, Dyn, Dyn>;

/// `y ← a · b`, where `a` and `b` may have any strides.
///
/// nalgebra 0.35's generic `gemm` fallback mishandles vectors whose row stride is not 1:
/// it reads and writes out of bounds (dimforge/nalgebra#1616). Its matrixmultiply path,
/// taken for dynamic matrices when every dimension is at least [`GEMM_MIN_WIDTH`], handles
/// any strides. So strided operands are passed straight through only when that holds, and
/// are copied to contiguous matrices otherwise (small products, where the copy is cheap).
pub(super) fn gemm_into(
    y: &mut nalgebra::DMatrixViewMut<'_, f64>,
    a: &StridedView<'_>,
    b: &StridedView<'_>,
) {
    let fast = [y.nrows(), y.ncols(), a.nrows(), a.ncols()]
        .iter()
        .all(|&d| d >= GEMM_MIN_WIDTH);
    if fast {
        y.gemm(1.0, a, b, 0.0);
    } else {
        let a = DMatrix::from_fn(a.nrows(), a.ncols(), |i, j| a[(i, j)]);
        let b = DMatrix::from_fn(b.nrows(), b.ncols(), |i, j| b[(i, j)]);
        y.gemm(1.0, &a, &b, 0.0);
    }
}

/// `a · b` with `b` zero-padded to at least [`GEMM_MIN_WIDTH`] columns, so that the fast
/// kernel is used for the usual `p` = 4..6; returns only the real columns.
pub(super) fn mul_padded(a: &StridedView<'_>, b: &DMatrix<f64>) -> DMatrix<f64> {
    let (k, p) = b.shape();
    let width = p.max(GEMM_MIN_WIDTH);
    let mut b_pad = DMatrix::<f64>::zeros(k, width);
    b_pad.columns_mut(0, p).copy_from(b);
    let b_view = DMatrixView::from_slice_with_strides(b_pad.as_slice(), k, width, 1, k);
    let mut out = DMatrix::<f64>::zeros(a.nrows(), width);
    gemm_into(&mut out.view_mut((0, 0), (a.nrows(), width)), a, &b_view);
    if width == p {
        out
    } else {
        out.columns(0, p).into_owned()
    }
}

/// A Givens rotation recorded by [`tridiagonal_ql`], acting on indices `i` and `i + 1`:
/// as a matrix it is `[[c, s], [−s, c]]` in those rows and columns.
#[derive(Debug, Clone, Copy)]
pub(super) struct Rotation {
    i: usize,
    c: f64,
    s: f64,
}

/// Eigenvalues of the symmetric tridiagonal matrix with diagonal `d` and off-diagonal
/// `off` (`off[i]` couples `i` and `i + 1`), by the implicit QL algorithm with shifts
/// (`tqli` of Numerical Recipes) and a deflation test that is relative to the
/// neighbouring diagonal entries or to `‖T‖`, whichever passes first. On return `d` holds the eigenvalues (unordered).
///
/// The eigenvector matrix `Z` (`T Z = Z Λ`) is not formed: it is the product
/// `R_1 R_2 ⋯ R_N` of the returned rotations, which [`apply_rotations_t`] and
/// [`apply_rotations`] apply to thin blocks. Forming `Z` would cost `O(m³)`; this costs
/// `O(m² · width)`. Returns `None` if an eigenvalue needs more than 64 iterations.
pub(super) fn tridiagonal_ql(d: &mut [f64], off: &[f64]) -> Option<Vec<Rotation>> {
    const MAX_ITER_PER_VALUE: usize = 64;
    let n = d.len();
    let mut e = vec![0.0f64; n];
    for (dst, &src) in e.iter_mut().zip(off) {
        *dst = src;
    }
    // An off-diagonal entry is negligible when it is tiny relative to its neighbours on
    // the diagonal, or tiny relative to ‖T‖. The second test matters for clusters of
    // eigenvalues at the rounding-noise level (a rank-deficient Gram matrix): there the
    // rotations keep injecting errors of size ε‖T‖ and a purely relative test never
    // passes. Dropping such an entry perturbs T by no more than its tridiagonalisation
    // already did.
    let t_norm = (0..n)
        .map(|i| d[i].abs() + e[i].abs() + if i > 0 { e[i - 1].abs() } else { 0.0 })
        .fold(0.0f64, f64::max);
    let absolute = f64::EPSILON * t_norm;
    let mut rotations = Vec::new();
    for l in 0..n {
        let mut iter = 0;
        loop {
            let mut m = l;
            while m + 1 < n {
                let dd = d[m].abs() + d[m + 1].abs();
                if e[m].abs() <= f64::EPSILON * dd || e[m].abs() <= absolute {
                    break;
                }
                m += 1;
            }
            if m == l {
                break;
            }
            iter += 1;
            if iter > MAX_ITER_PER_VALUE {
                return None;
            }
            let mut g = (d[l + 1] - d[l]) / (2.0 * e[l]);
            let mut r = g.hypot(1.0);
            g = d[m] - d[l] + e[l] / (g + if g >= 0.0 { r } else { -r });
            let (mut s, mut c, mut p) = (1.0f64, 1.0f64, 0.0f64);
            let mut underflow = false;
            for i in (l..m).rev() {
                let f = s * e[i];
                let b = c * e[i];
                r = f.hypot(g);
                e[i + 1] = r;
                if r == 0.0 {
                    // Rare: the bulge vanished; deflate and start this eigenvalue again.
                    d[i + 1] -= p;
                    e[m] = 0.0;
                    underflow = true;
                    break;
                }
                s = f / r;
                c = g / r;
                g = d[i + 1] - p;
                r = (d[i] - g) * s + 2.0 * c * b;
                p = s * r;
                d[i + 1] = g + p;
                g = c * r - b;
                rotations.push(Rotation { i, c, s });
            }
            if underflow {
                continue;
            }
            d[l] -= p;
            e[l] = g;
            e[m] = 0.0;
        }
    }
    Some(rotations)
}

/// `Y ← Zᵀ Y` for a row-major block `y` of `width` columns (see [`tridiagonal_ql`]).
pub(super) fn apply_rotations_t(rotations: &[Rotation], y: &mut [f64], width: usize) {
    for rot in rotations {
        let (head, tail) = y.split_at_mut((rot.i + 1) * width);
        let a = &mut head[rot.i * width..];
        for (u, v) in a.iter_mut().zip(&mut tail[..width]) {
            let (yu, yv) = (*u, *v);
            *u = rot.c * yu - rot.s * yv;
            *v = rot.s * yu + rot.c * yv;
        }
    }
}

/// `X ← Z X` for a row-major block `x` of `width` columns (see [`tridiagonal_ql`]).
pub(super) fn apply_rotations(rotations: &[Rotation], x: &mut [f64], width: usize) {
    for rot in rotations.iter().rev() {
        let (head, tail) = x.split_at_mut((rot.i + 1) * width);
        let a = &mut head[rot.i * width..];
        for (u, v) in a.iter_mut().zip(&mut tail[..width]) {
            let (xu, xv) = (*u, *v);
            *u = rot.c * xu + rot.s * xv;
            *v = -rot.s * xu + rot.c * xv;
        }
    }
}

/// Symmetric eigendecomposition of a Gram matrix `A Aᵀ` or `Aᵀ A`.
pub(super) struct GramEigen {
    /// Singular values of `A`, `√max(λ, 0)`, descending.
    pub(super) sv: Vec<f64>,
    /// `order[i]` is the eigenvector column of `sv[i]`.
    pub(super) order: Vec<usize>,
    /// Eigenvectors, one per column.
    pub(super) vectors: DMatrix<f64>,
}

/// Symmetric eigendecomposition of a Gram matrix (nalgebra's, eigenvectors included).
pub(super) fn gram_eigen(k: DMatrix<f64>) -> Result<GramEigen, CcaError> {
    let dim = k.nrows();
    let eig = SymmetricEigen::try_new(k, f64::EPSILON, max_iter(dim)).ok_or(
        CcaError::NumericalFailure {
            step: "eigendecomposition of the Gram matrix",
        },
    )?;
    let order = descending_order(eig.eigenvalues.as_slice());
    let sv: Vec<f64> = order
        .iter()
        .map(|&i| eig.eigenvalues[i].max(0.0).sqrt())
        .collect();
    Ok(GramEigen {
        sv,
        order,
        vectors: eig.eigenvectors,
    })
}
