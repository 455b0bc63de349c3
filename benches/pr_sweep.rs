//! `cargo bench --bench pr_sweep`: the exact PR sweep on 1e7 flat scores (and its parts: the
//! radix sort and the curve build), the binned sweep, and the per-row scan ("single" + recall@K
//! ranks) of a 2,760 × 27,592 matrix (VPR-Bench Nordland size).

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use ndarray::{Array1, Array2};
use std::hint::black_box;
use std::sync::atomic::AtomicBool;

use _core::pr::{
    binary_sweep, binary_sweep_binned, classify_matches, curve_from_sorted, key32, radix_sort, scan_rows, unkey32,
    GroundTruth,
};

mod common;
use common::stream;

fn flat(n: usize) -> (Array1<f32>, Array1<bool>) {
    let mut r = stream(1);
    let s = (0..n).map(|_| (r() >> 40) as f32 / (1u64 << 24) as f32).collect();
    let l = (0..n).map(|_| r() % 10 < 1).collect();
    (s, l)
}

fn bench_flat(c: &mut Criterion) {
    let n = 10_000_000;
    let (s, l) = flat(n);
    let mut g = c.benchmark_group("binary_1e7_f32");
    g.sample_size(10);
    g.throughput(Throughput::Elements(n as u64));
    g.bench_function("exact", |b| {
        b.iter(|| binary_sweep(black_box(s.view()), black_box(l.view()), true, &AtomicBool::new(false)).expect("valid"))
    });
    g.bench_function("binned_65536", |b| {
        b.iter(|| {
            binary_sweep_binned(black_box(s.view()), black_box(l.view()), true, 1 << 16, &AtomicBool::new(false))
                .expect("valid")
        })
    });
    let keys: Vec<u32> = s.iter().map(|&x| key32(x)).collect();
    g.bench_function("radix_sort_u32", |b| {
        b.iter_batched(|| keys.clone(), |mut k| radix_sort(&mut k), criterion::BatchSize::LargeInput)
    });
    let mut sorted = keys.clone();
    radix_sort(&mut sorted);
    let (pos, neg) = sorted.split_at(n / 10);
    g.bench_function("curve_from_sorted", |b| {
        b.iter(|| curve_from_sorted(black_box(pos), black_box(neg), pos.len() as u64, |k| f64::from(unkey32(k))))
    });
    g.finish();
}

fn bench_matrix(c: &mut Criterion) {
    let (nq, nd) = (2760usize, 27592usize);
    let mut r = stream(2);
    let s = Array2::from_shape_simple_fn((nq, nd), || (r() >> 40) as f32 / (1u64 << 24) as f32);
    // Nordland*-style ground truth: query i at database 10 i, ±1 frame
    let mut indptr = vec![0i64];
    let mut indices = Vec::new();
    for q in 0..nq {
        let c = 10 * q as i64;
        indices.extend((c - 1).max(0)..=(c + 1).min(nd as i64 - 1));
        indptr.push(indices.len() as i64);
    }
    let soft_ptr = vec![0i64; nq + 1];
    let gt = GroundTruth::new(nq, nd, &indptr, &indices, &soft_ptr, &[]).expect("valid");
    let mut g = c.benchmark_group("single_2760x27592_f32");
    g.sample_size(10);
    g.throughput(Throughput::Elements((nq * nd) as u64));
    g.bench_function("scan_rows+single_curve", |b| {
        b.iter(|| {
            let r = scan_rows(black_box(s.view()), Some(&gt), true, &AtomicBool::new(false)).expect("valid");
            classify_matches(&r.best_index, &r.best_score, &gt, true).expect("valid").single_curve(true)
        })
    });
    g.finish();
}

criterion_group!(benches, bench_flat, bench_matrix);
criterion_main!(benches);
