//! Ad-hoc timing of the grid KNN on the docs/design.md §5 cases: `cargo run --release --example profile_knn`.
use coocc_kernels::knn::{knn_radius, Backend, KnnParams};
use std::time::Instant;

// The allocator and options the Python module uses.
coocc_kernels::jemalloc_global_allocator!();

fn main() {
    let mut s = 1u64;
    let mut rnd = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        s
    };
    let cases = [
        ([100u64, 100, 8], 60_000usize, 15_000usize),
        ([512, 512, 40], 2_100_000, 200_000),
    ];
    let only_small = std::env::var("SMALL").is_ok();
    for (dims, nr, nq) in cases.into_iter().take(if only_small { 1 } else { 2 }) {
        let cells = dims[0] * dims[1] * dims[2];
        let mut pick = |n: usize| {
            let mut taken = vec![false; cells as usize];
            let mut out = Vec::with_capacity(n * 3);
            while out.len() < n * 3 {
                let c = rnd() % cells;
                if !taken[c as usize] {
                    taken[c as usize] = true;
                    out.extend([
                        (c / (dims[1] * dims[2])) as f32,
                        ((c / dims[2]) % dims[1]) as f32,
                        (c % dims[2]) as f32,
                    ]);
                }
            }
            out
        };
        let sorted = |mut v: Vec<f32>| {
            let mut rows: Vec<[f32; 3]> = v.chunks(3).map(|c| [c[0], c[1], c[2]]).collect();
            rows.sort_by(|a, b| a.partial_cmp(b).unwrap());
            v.clear();
            v.extend(rows.iter().flatten());
            v
        };
        let (refs, queries) = if std::env::var("SORTED").is_ok() {
            (sorted(pick(nr)), sorted(pick(nq)))
        } else {
            (pick(nr), pick(nq))
        };
        for backend in [Backend::Grid, Backend::KdTree]
            .into_iter()
            .take(if only_small { 1 } else { 2 })
        {
            let p = KnnParams::new(2, 2.0, backend);
            let mut best = f64::INFINITY;
            for _ in 0..5 {
                let t = Instant::now();
                let out =
                    rayon::scope(|_| knn_radius(&queries[..3], &refs, None, None, &p).unwrap());
                std::hint::black_box(out);
                best = best.min(t.elapsed().as_secs_f64() * 1e3);
            }
            let mut best_all = f64::INFINITY;
            for _ in 0..5 {
                let t = Instant::now();
                let out = if std::env::var("SCOPE").is_ok() {
                    rayon::scope(|_| knn_radius(&queries, &refs, None, None, &p).unwrap())
                } else {
                    knn_radius(&queries, &refs, None, None, &p).unwrap()
                };
                std::hint::black_box(out);
                best_all = best_all.min(t.elapsed().as_secs_f64() * 1e3);
            }
            let faults = || {
                let mut u: libc::rusage = unsafe { std::mem::zeroed() };
                unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) };
                u.ru_minflt
            };
            let f0 = faults();
            for _ in 0..10 {
                std::hint::black_box(knn_radius(&queries, &refs, None, None, &p).unwrap());
            }
            let per_call = (faults() - f0) as f64 / 10.0;
            println!("{dims:?} {backend:?}: build-ish {best:.2} ms, total {best_all:.2} ms, {per_call:.0} page faults per call");
        }
    }
}
