//! AVX2 kernels of the two "inside" samplers (runs whose samples need no clamping), eight
//! patch pixels per step, chosen at run time when the CPU has AVX2.
//!
//! They compute exactly what the scalar samplers of the parent module compute, in the same
//! order: the positions are `((a0·s + a1·t) + a2)` in `f32` with separate multiplies and
//! adds (no FMA, like the scalar code, which is compiled without it), truncated to
//! integers as `as i32` truncates in range; the gray interpolation is the same integer
//! arithmetic and the BGR one the same `f32` luminance and interpolation. The unit tests
//! check that both paths give identical bits.
//!
//! The four taps of a pixel are read with 32-bit gathers (two bytes are used out of each
//! gray word, three out of each BGR word). Gather indices are clamped to the buffer, so
//! that the memory reads stay inside `data` even if a caller broke its invariant (the
//! result would be wrong, never out of bounds).

use std::arch::x86_64::*;

/// Writes the lanes of `v` to `dst[k..k + 8]`, or only to `dst[k..]` when fewer than
/// eight remain.
///
/// # Safety
///
/// AVX2, and `k < dst.len()`.
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn store(dst: &mut [f32], k: usize, v: __m256) {
    let left = dst.len() - k;
    let p = unsafe { dst.as_mut_ptr().add(k) };
    if left >= 8 {
        // SAFETY: k + 8 <= dst.len().
        unsafe { _mm256_storeu_ps(p, v) };
    } else {
        // Lane i is stored when i < left; masked-out lanes are never touched (no fault).
        let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        let mask = _mm256_cmpgt_epi32(_mm256_set1_epi32(left as i32), lanes);
        // SAFETY: the lanes stored are dst[k..dst.len()].
        unsafe { _mm256_maskstore_ps(p, mask, v) };
    }
}

/// Whether the AVX2 kernels can run on this CPU (detected once, then cached by `std`).
#[inline]
pub(super) fn available() -> bool {
    is_x86_feature_detected!("avx2")
}

/// Gray, fixed point: as `sample_run_gray_inside` (whose arguments these are, with the
/// template coordinates split into `cs`, `ct`), for all of `dst`. `cs` and `ct` hold
/// at least `dst.len() + 7` values (the template pads them), so that the last, partial
/// group of eight can be loaded whole; its lanes past `dst.len()` are computed (clamped
/// reads) but not stored. Returns `false`, having written nothing, when the padding is
/// missing or the frame is too small for its words.
///
/// # Safety
///
/// The CPU must support AVX2 ([`available`]). `data.len() + 8 <= i32::MAX` and
/// `stride <= data.len()` must hold (the caller checks both), so that the clamped gather
/// indices and offsets fit in `i32`.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn gray_inside(
    data: &[u8],
    stride: usize,
    cs: &[f32],
    ct: &[f32],
    au: [f32; 3],
    av: [f32; 3],
    dst: &mut [f32],
) -> bool {
    let n = dst.len();
    if cs.len().min(ct.len()) < n + 7 {
        return false;
    }
    // The largest index whose word and the word one row below lie inside `data`.
    let Some(limit) = data.len().checked_sub(stride + 4) else {
        return false;
    };
    let limit = _mm256_set1_epi32(limit as i32);
    let zero = _mm256_setzero_si256();
    let stride_v = _mm256_set1_epi32(stride as i32);
    let (u0, u1, u2) = (
        _mm256_set1_ps(au[0]),
        _mm256_set1_ps(au[1]),
        _mm256_set1_ps(au[2]),
    );
    let (v0, v1, v2) = (
        _mm256_set1_ps(av[0]),
        _mm256_set1_ps(av[1]),
        _mm256_set1_ps(av[2]),
    );
    let half = _mm256_set1_ps(0.5);
    let frac_bits = super::FRAC_BITS as i32;
    let mask = _mm256_set1_epi32((1 << frac_bits) - 1);
    let byte = _mm256_set1_epi32(0xff);
    let shift = _mm_cvtsi32_si128(frac_bits);
    let scale = _mm256_set1_ps(1.0 / (1u64 << (2 * frac_bits)) as f32);
    let base = data.as_ptr() as *const i32;
    let mut k = 0;
    while k < n {
        // SAFETY: k < n, so k + 8 <= n + 7 <= cs.len(), ct.len().
        let (s, t) = unsafe {
            (
                _mm256_loadu_ps(cs.as_ptr().add(k)),
                _mm256_loadu_ps(ct.as_ptr().add(k)),
            )
        };
        let uf = _mm256_add_ps(
            _mm256_add_ps(
                _mm256_add_ps(_mm256_mul_ps(u0, s), _mm256_mul_ps(u1, t)),
                u2,
            ),
            half,
        );
        let vf = _mm256_add_ps(
            _mm256_add_ps(
                _mm256_add_ps(_mm256_mul_ps(v0, s), _mm256_mul_ps(v1, t)),
                v2,
            ),
            half,
        );
        let u = _mm256_cvttps_epi32(uf);
        let v = _mm256_cvttps_epi32(vf);
        let (x0, y0) = (_mm256_sra_epi32(u, shift), _mm256_sra_epi32(v, shift));
        let (fx, fy) = (_mm256_and_si256(u, mask), _mm256_and_si256(v, mask));
        let idx = _mm256_add_epi32(_mm256_mullo_epi32(y0, stride_v), x0);
        let idx = _mm256_min_epi32(_mm256_max_epi32(idx, zero), limit);
        // SAFETY: 0 <= idx <= data.len() − stride − 4, so both 4-byte words (at idx and
        // idx + stride) lie inside `data`; gathers have no alignment requirement.
        let (top4, bot4) = unsafe {
            (
                _mm256_i32gather_epi32::<1>(base, idx),
                _mm256_i32gather_epi32::<1>(base, _mm256_add_epi32(idx, stride_v)),
            )
        };
        let p00 = _mm256_and_si256(top4, byte);
        let p01 = _mm256_and_si256(_mm256_srli_epi32::<8>(top4), byte);
        let p10 = _mm256_and_si256(bot4, byte);
        let p11 = _mm256_and_si256(_mm256_srli_epi32::<8>(bot4), byte);
        let top = _mm256_add_epi32(
            _mm256_sll_epi32(p00, shift),
            _mm256_mullo_epi32(_mm256_sub_epi32(p01, p00), fx),
        );
        let bot = _mm256_add_epi32(
            _mm256_sll_epi32(p10, shift),
            _mm256_mullo_epi32(_mm256_sub_epi32(p11, p10), fx),
        );
        let val = _mm256_add_epi32(
            _mm256_sll_epi32(top, shift),
            _mm256_mullo_epi32(_mm256_sub_epi32(bot, top), fy),
        );
        let out = _mm256_mul_ps(_mm256_cvtepi32_ps(val), scale);
        // SAFETY: store(dst, k, ..) writes only inside dst.
        unsafe { store(dst, k, out) };
        k += 8;
    }
    true
}

/// BGR, `f32`: as `sample_run_generic` for a run whose samples need no clamping (its
/// positions lie in `[0, w−1) x [0, h−1)`), for all of `dst`, padded as [`gray_inside`].
///
/// # Safety
///
/// As [`gray_inside`]: AVX2, `data.len() + 8 <= i32::MAX` and `stride <= data.len()`.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn bgr_inside(
    data: &[u8],
    stride: usize,
    cs: &[f32],
    ct: &[f32],
    au: [f32; 3],
    av: [f32; 3],
    dst: &mut [f32],
) -> bool {
    let n = dst.len();
    if cs.len().min(ct.len()) < n + 7 {
        return false;
    }
    // The largest index whose two words (at +0 and +3) and the two one row below lie
    // inside `data`.
    let Some(limit) = data.len().checked_sub(stride + 7) else {
        return false;
    };
    let limit = _mm256_set1_epi32(limit as i32);
    let zero = _mm256_setzero_si256();
    let stride_v = _mm256_set1_epi32(stride as i32);
    let three = _mm256_set1_epi32(3);
    let (u0, u1, u2) = (
        _mm256_set1_ps(au[0]),
        _mm256_set1_ps(au[1]),
        _mm256_set1_ps(au[2]),
    );
    let (v0, v1, v2) = (
        _mm256_set1_ps(av[0]),
        _mm256_set1_ps(av[1]),
        _mm256_set1_ps(av[2]),
    );
    let byte = _mm256_set1_epi32(0xff);
    let (wb, wg, wr) = (
        _mm256_set1_ps(0.114),
        _mm256_set1_ps(0.587),
        _mm256_set1_ps(0.299),
    );
    // The luminance of each word's first three bytes, as `FrameView::luma`:
    // (0.114·b + 0.587·g) + 0.299·r.
    let luma = |w: __m256i| {
        let b = _mm256_cvtepi32_ps(_mm256_and_si256(w, byte));
        let g = _mm256_cvtepi32_ps(_mm256_and_si256(_mm256_srli_epi32::<8>(w), byte));
        let r = _mm256_cvtepi32_ps(_mm256_and_si256(_mm256_srli_epi32::<16>(w), byte));
        _mm256_add_ps(
            _mm256_add_ps(_mm256_mul_ps(wb, b), _mm256_mul_ps(wg, g)),
            _mm256_mul_ps(wr, r),
        )
    };
    let base = data.as_ptr() as *const i32;
    let mut k = 0;
    while k < n {
        // SAFETY: k < n, so k + 8 <= n + 7 <= cs.len(), ct.len().
        let (s, t) = unsafe {
            (
                _mm256_loadu_ps(cs.as_ptr().add(k)),
                _mm256_loadu_ps(ct.as_ptr().add(k)),
            )
        };
        let uf = _mm256_add_ps(
            _mm256_add_ps(_mm256_mul_ps(u0, s), _mm256_mul_ps(u1, t)),
            u2,
        );
        let vf = _mm256_add_ps(
            _mm256_add_ps(_mm256_mul_ps(v0, s), _mm256_mul_ps(v1, t)),
            v2,
        );
        let x0 = _mm256_cvttps_epi32(uf);
        let y0 = _mm256_cvttps_epi32(vf);
        let fx = _mm256_sub_ps(uf, _mm256_cvtepi32_ps(x0));
        let fy = _mm256_sub_ps(vf, _mm256_cvtepi32_ps(y0));
        let idx = _mm256_add_epi32(
            _mm256_mullo_epi32(y0, stride_v),
            _mm256_mullo_epi32(x0, three),
        );
        let idx = _mm256_min_epi32(_mm256_max_epi32(idx, zero), limit);
        let idx_b = _mm256_add_epi32(idx, stride_v);
        // SAFETY: 0 <= idx <= data.len() − stride − 7, so the words at idx, idx + 3,
        // idx + stride and idx + stride + 3 lie inside `data`.
        let (w00, w01, w10, w11) = unsafe {
            (
                _mm256_i32gather_epi32::<1>(base, idx),
                _mm256_i32gather_epi32::<1>(base, _mm256_add_epi32(idx, three)),
                _mm256_i32gather_epi32::<1>(base, idx_b),
                _mm256_i32gather_epi32::<1>(base, _mm256_add_epi32(idx_b, three)),
            )
        };
        let (l00, l01, l10, l11) = (luma(w00), luma(w01), luma(w10), luma(w11));
        let top = _mm256_add_ps(l00, _mm256_mul_ps(_mm256_sub_ps(l01, l00), fx));
        let bot = _mm256_add_ps(l10, _mm256_mul_ps(_mm256_sub_ps(l11, l10), fx));
        let out = _mm256_add_ps(top, _mm256_mul_ps(_mm256_sub_ps(bot, top), fy));
        // SAFETY: store(dst, k, ..) writes only inside dst.
        unsafe { store(dst, k, out) };
        k += 8;
    }
    true
}

/// As `moments`' loop over whole groups of eight: lane `k` of `s` and `ss` accumulates
/// the values (and squares, in `f64`) of `x[k], x[k + 8], …` in order, exactly as the
/// scalar loop does; returns the eight partial sums of each and the values left over.
///
/// # Safety
///
/// The CPU must support AVX2 ([`available`]).
#[target_feature(enable = "avx2")]
pub(super) unsafe fn moment_lanes(x: &[f32]) -> ([f64; 8], [f64; 8], &[f32]) {
    let (chunks, rest) = x.as_chunks::<8>();
    let (mut s_lo, mut s_hi) = (_mm256_setzero_pd(), _mm256_setzero_pd());
    let (mut ss_lo, mut ss_hi) = (_mm256_setzero_pd(), _mm256_setzero_pd());
    for c in chunks {
        // SAFETY: `c` is eight f32 values.
        let v = unsafe { _mm256_loadu_ps(c.as_ptr()) };
        let lo = _mm256_cvtps_pd(_mm256_castps256_ps128(v));
        let hi = _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(v));
        s_lo = _mm256_add_pd(s_lo, lo);
        s_hi = _mm256_add_pd(s_hi, hi);
        ss_lo = _mm256_add_pd(ss_lo, _mm256_mul_pd(lo, lo));
        ss_hi = _mm256_add_pd(ss_hi, _mm256_mul_pd(hi, hi));
    }
    let (mut s, mut ss) = ([0.0f64; 8], [0.0f64; 8]);
    // SAFETY: each store writes four f64 into an eight-element array at offset 0 or 4.
    unsafe {
        _mm256_storeu_pd(s.as_mut_ptr(), s_lo);
        _mm256_storeu_pd(s.as_mut_ptr().add(4), s_hi);
        _mm256_storeu_pd(ss.as_mut_ptr(), ss_lo);
        _mm256_storeu_pd(ss.as_mut_ptr().add(4), ss_hi);
    }
    (s, ss, rest)
}
