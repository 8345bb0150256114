//! Benchmarks of the CCA fit (Gram/eigen route vs the literal SVD formula) and of the
//! per-iteration update, at the tracker's real size: m = 317 samples, n = 6912 pixels,
//! p = 6 state parameters. Run with `cargo bench --bench cca`.

use std::hint::black_box;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use facetrack::cca::{fit, fit_svd_reference, CcaOptions};
use nalgebra::DMatrix;

const M: usize = 317;
const N: usize = 6912;
const P: usize = 6;

/// Deterministic uniform values in [−0.5, 0.5) (splitmix64).
fn random_matrix(rows: usize, cols: usize, seed: u64) -> DMatrix<f64> {
    let mut state = seed;
    DMatrix::from_fn(rows, cols, |_, _| {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    })
}

fn bench_fit(c: &mut Criterion) {
    let q1 = random_matrix(M, N, 1);
    let q2 = random_matrix(M, P, 2);
    let opts = CcaOptions::default();
    let mut group = c.benchmark_group("cca_fit_m317_n6912_p6");
    group
        .sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(3));
    group.bench_function("fit", |b| {
        b.iter(|| fit(black_box(&q1), black_box(&q2), &opts).expect("fit"))
    });
    group.measurement_time(Duration::from_secs(15));
    group.bench_function("fit_svd_reference", |b| {
        b.iter(|| fit_svd_reference(black_box(&q1), black_box(&q2), &opts).expect("fit"))
    });
    group.finish();
}

fn bench_apply(c: &mut Criterion) {
    let q1 = random_matrix(M, N, 3);
    let q2 = random_matrix(M, P, 4);
    let map = fit(&q1, &q2, &CcaOptions::default()).expect("fit");
    let r: Vec<f32> = random_matrix(1, N, 5).iter().map(|&x| x as f32).collect();
    let mut out = [0.0f64; P];
    c.bench_function("apply_unchecked_n6912_p6", |b| {
        b.iter(|| {
            map.apply_unchecked(black_box(&r), &mut out);
            black_box(out[0])
        })
    });
}

criterion_group!(benches, bench_fit, bench_apply);
criterion_main!(benches);
