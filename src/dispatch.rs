//! The run-time choice between the AVX2 kernels (`warp::simd`, `cca::simd`) and their
//! scalar fallbacks: tests force the scalar path to compare both on one machine.

#[cfg(test)]
thread_local! {
    /// Tests set this to run the scalar code on an AVX2 machine.
    static FORCE_SCALAR: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Whether a test asked for the scalar code ([`with_scalar`]).
#[cfg(all(test, target_arch = "x86_64"))]
pub(crate) fn scalar_forced() -> bool {
    FORCE_SCALAR.with(|f| f.get())
}

/// Whether a test asked for the scalar code (never outside tests).
#[cfg(all(not(test), target_arch = "x86_64"))]
#[inline]
pub(crate) fn scalar_forced() -> bool {
    false
}

/// Runs `f` on the scalar code path (tests).
#[cfg(test)]
pub(crate) fn with_scalar<R>(f: impl FnOnce() -> R) -> R {
    FORCE_SCALAR.with(|c| c.set(true));
    let r = f();
    FORCE_SCALAR.with(|c| c.set(false));
    r
}
