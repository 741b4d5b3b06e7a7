//! Standalone KNN benchmarks: grid vs kiddo KD-tree vs brute force, 10k to 2M refs.
//! `cargo bench -p coocc-kernels` (criterion; HTML-free, results under target/criterion).
//!
//! Refs are distinct voxel coordinates filling a quarter of a 4:4:1 grid (the GSFusion
//! case: camera voxels), queries a tenth as many, k = 2, radius 2 voxels.

use std::hint::black_box;
use std::time::Duration;

use coocc_kernels::knn::{knn_radius, Backend, KnnParams};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use rand::seq::index::sample;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

// The allocator and options the Python module uses.
coocc_kernels::jemalloc_global_allocator!();

/// `n` distinct cells of an `(4s, 4s, s)` grid holding `4n` cells, sorted like `nonzero`.
fn voxels(n: usize, seed: u64) -> Vec<f32> {
    let cells = 4 * n;
    let s = ((cells as f64 / 16.0).cbrt().ceil() as usize).max(1);
    let dims = [4 * s, 4 * s, s];
    let total = dims[0] * dims[1] * dims[2];
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut picked = sample(&mut rng, total, n).into_vec();
    picked.sort_unstable();
    picked
        .into_iter()
        .flat_map(|c| {
            [
                (c / (dims[1] * dims[2])) as f32,
                ((c / dims[2]) % dims[1]) as f32,
                (c % dims[2]) as f32,
            ]
        })
        .collect()
}

fn bench_knn(c: &mut Criterion) {
    let mut group = c.benchmark_group("knn_radius k=2 r=2 voxel grid");
    group
        .sample_size(10)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(2));
    for n_refs in [10_000usize, 100_000, 1_000_000, 2_000_000] {
        let refs = voxels(n_refs, 1);
        let queries = voxels(n_refs / 10, 2);
        group.throughput(Throughput::Elements((n_refs / 10) as u64));
        let mut backends = vec![("grid", Backend::Grid), ("kdtree", Backend::KdTree)];
        if n_refs <= 10_000 {
            backends.push(("bruteforce", Backend::BruteForce));
        }
        for (name, backend) in backends {
            let params = KnnParams::new(2, 2.0, backend);
            group.bench_with_input(BenchmarkId::new(name, n_refs), &n_refs, |b, _| {
                b.iter(|| black_box(knn_radius(&queries, &refs, None, None, &params).unwrap()))
            });
        }
    }
    group.finish();
}

criterion_group!(benches, bench_knn);
criterion_main!(benches);
