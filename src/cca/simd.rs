//! AVX2 kernel of [`super::LinearMap::apply_unchecked`]: several rows of `Gᵀ` against one
//! residual in one pass, chosen at run time when the CPU has AVX2.
//!
//! Each row keeps exactly the arithmetic of the scalar `dot_f32`: 16 `f32` lanes, lane
//! `l` accumulating `g[16q + l]·r[16q + l]` in order (a multiply, then an add: no FMA),
//! flushed into the row's `f64` total every [`DOT_FLUSH`] elements by the same sum, and
//! the elements after the last whole group of 16 added in `f64`. So the results are
//! identical bits (tested); the gain is that the residual is read once for up to six
//! rows and that the lanes are eight wide.

use std::arch::x86_64::*;

use super::{DOT_FLUSH, DOT_LANES};

/// Whether the AVX2 kernel can run on this CPU (detected once, then cached by `std`).
#[inline]
pub(super) fn available() -> bool {
    is_x86_feature_detected!("avx2")
}

/// `out[j] = dot_f32(rows[j], r)` for `R` rows of `r.len()` values.
///
/// # Safety
///
/// The CPU must support AVX2 ([`available`]) and every row must have `r.len()` values.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn dot_rows<const R: usize>(rows: [&[f32]; R], r: &[f32]) -> [f64; R] {
    const { assert!(DOT_LANES == 16 && DOT_FLUSH.is_multiple_of(DOT_LANES)) };
    let n = r.len();
    let groups = n / DOT_LANES;
    let per_flush = DOT_FLUSH / DOT_LANES;
    let mut total = [0.0f64; R];
    let mut q0 = 0;
    while q0 < groups {
        let q1 = (q0 + per_flush).min(groups);
        let mut acc = [[_mm256_setzero_ps(); 2]; R];
        for q in q0..q1 {
            let i = q * DOT_LANES;
            // SAFETY: i + 16 <= groups·16 <= n = r.len() = rows[j].len().
            unsafe {
                let r0 = _mm256_loadu_ps(r.as_ptr().add(i));
                let r1 = _mm256_loadu_ps(r.as_ptr().add(i + 8));
                for (a, row) in acc.iter_mut().zip(&rows) {
                    let g0 = _mm256_loadu_ps(row.as_ptr().add(i));
                    let g1 = _mm256_loadu_ps(row.as_ptr().add(i + 8));
                    a[0] = _mm256_add_ps(a[0], _mm256_mul_ps(g0, r0));
                    a[1] = _mm256_add_ps(a[1], _mm256_mul_ps(g1, r1));
                }
            }
        }
        for (t, a) in total.iter_mut().zip(&acc) {
            let mut lanes = [0.0f32; DOT_LANES];
            // SAFETY: two stores of eight f32 into a 16-element array.
            unsafe {
                _mm256_storeu_ps(lanes.as_mut_ptr(), a[0]);
                _mm256_storeu_ps(lanes.as_mut_ptr().add(8), a[1]);
            }
            *t += lanes.iter().map(|&v| f64::from(v)).sum::<f64>();
        }
        q0 = q1;
    }
    for (t, row) in total.iter_mut().zip(&rows) {
        for (&x, &y) in row[groups * DOT_LANES..]
            .iter()
            .zip(&r[groups * DOT_LANES..])
        {
            *t += f64::from(x) * f64::from(y);
        }
    }
    total
}
