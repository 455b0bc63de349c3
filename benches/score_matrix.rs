//! `cargo bench --bench score_matrix`: the SSIM score matrix per kernel flavour and thread
//! count, 100 queries × 400 database maps of 64 × 64, Gaussian window.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use ndarray::Array2;
use std::hint::black_box;

use _core::ssim::{score_matrix_into_isa, Isa, SsimParams};

mod common;

fn bench(c: &mut Criterion) {
    let q = common::random_maps(100, 64, 64, 1);
    let db = common::random_maps(400, 64, 64, 2);
    let p = SsimParams::default();
    let mut g = c.benchmark_group("score_matrix_100x400_64x64");
    g.sample_size(10);
    g.throughput(Throughput::Elements(100 * 400));
    for isa in [Isa::Avx512, Isa::Avx2, Isa::Portable] {
        if !isa.supported() {
            continue;
        }
        for threads in [1usize, 0] {
            let t = if threads == 0 { None } else { Some(threads) };
            let label = format!("{}-{}", isa.name(), t.map_or("all".to_string(), |n| n.to_string()));
            g.bench_function(BenchmarkId::from_parameter(label), |b| {
                let mut out = Array2::<f32>::zeros((100, 400));
                b.iter(|| {
                    score_matrix_into_isa(
                        black_box(q.view()),
                        black_box(db.view()),
                        &p,
                        t,
                        out.view_mut(),
                        &mut || true,
                        isa,
                    )
                    .expect("valid input");
                });
            });
        }
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
