//! `cargo bench --bench seqslam`: SeqSLAM's trajectory search on a 3,576 × 3,576 enhanced
//! difference matrix (ds 10, five velocities), its contrast enhancement, the uint8 difference
//! matrix of 3,576 × 3,576 patch-normalised 64 × 32 images, and the exact network-flow
//! dynamic programme on 3,576 × 3,576 costs with fan-out K = 5.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use ndarray::{Array2, Array3};
use std::hint::black_box;

use _core::flow::flow_match;
use _core::seqslam::{enhance_contrast, sad_matrix, search, velocities, SearchParams};

const N: usize = 3576;

mod common;
use common::uniform;

fn matrix(q: usize, d: usize, seed: u64) -> Array2<f32> {
    let mut r = uniform(seed);
    Array2::from_shape_fn((q, d), |_| r())
}

fn bench_search(c: &mut Criterion) {
    let mut dd = matrix(N, N, 1);
    enhance_contrast(dd.view_mut(), 10, None).expect("valid");
    let p = SearchParams { velocities: velocities(10, 0.8, 1.2, None).expect("valid"), ..SearchParams::default() };
    let mut g = c.benchmark_group("seqslam_3576");
    g.sample_size(10);
    g.throughput(Throughput::Elements((N * N) as u64));
    g.bench_function("search_ds10_v5", |b| {
        b.iter(|| search(black_box(dd.view()), &p, None, None, &mut || true).expect("valid"))
    });
    let mut scores = Array2::<f32>::zeros((N, N));
    g.bench_function("search_ds10_v5_with_scores", |b| {
        b.iter(|| search(black_box(dd.view()), &p, None, Some(scores.view_mut()), &mut || true).expect("valid"))
    });
    let raw = matrix(N, N, 2);
    g.bench_function("enhance_r10", |b| {
        b.iter_batched_ref(
            || raw.clone(),
            |m| enhance_contrast(m.view_mut(), 10, None).expect("valid"),
            criterion::BatchSize::LargeInput,
        )
    });
    let cost = matrix(N, N, 3).mapv(|v| 1.0 / (0.05 + v));
    g.bench_function("flow_k5", |b| {
        b.iter(|| flow_match(black_box(cost.view()), 5, 4.0, &mut || true).expect("valid"))
    });
    g.finish();
}

fn bench_sad(c: &mut Criterion) {
    let mut r = uniform(4);
    let imgs = Array3::from_shape_fn((N, 32, 64), |_| 124 + (r() * 7.0) as u8);
    let mut g = c.benchmark_group("sad_3576_64x32");
    g.sample_size(10);
    g.throughput(Throughput::Elements((N * N) as u64));
    g.bench_function("u8", |b| {
        b.iter(|| sad_matrix(black_box(imgs.view()), black_box(imgs.view()), None).expect("valid"))
    });
    g.finish();
}

criterion_group!(benches, bench_search, bench_sad);
criterion_main!(benches);
