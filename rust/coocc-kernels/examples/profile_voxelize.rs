//! Ad-hoc timing of voxelization on the docs/design.md §5 case (340k points, 0.2 m, 512×512×40):
//! `cargo run --release --example profile_voxelize`.
use coocc_kernels::voxelize::{voxelize, VoxelGrid, VoxelizeOptions, Voxelizer, Voxels};
use std::time::Instant;

// The allocator and options the Python module uses.
coocc_kernels::jemalloc_global_allocator!();

fn main() {
    let mut s = 7u64;
    let mut uniform = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    let n = 340_000;
    let mut pts = Vec::with_capacity(n * 5);
    for _ in 0..n {
        let r = 1.0 + 60.0 * uniform() * uniform();
        let th = uniform() * std::f64::consts::TAU;
        pts.extend([
            (r * th.cos()) as f32,
            (r * th.sin()) as f32,
            (-1.5 + 2.0 * uniform()) as f32,
            uniform() as f32,
            0.0,
        ]);
    }
    if let Ok(path) = std::env::var("POINTS_F32") {
        // Raw float32 (N, 5) points, e.g. written by numpy's tofile.
        let bytes = std::fs::read(path).unwrap();
        pts = bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
    }
    let grid = VoxelGrid::new([0.2; 3], [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]).unwrap();
    for _ in 0..3 {
        let t = Instant::now();
        let mut acc = 0u64;
        for p in pts.chunks_exact(5) {
            if let Some([x, y, z]) = grid.index_of(p) {
                acc = acc.wrapping_add((x * 512 + y) * 40 + z);
            }
        }
        let e1 = t.elapsed();
        let t = Instant::now();
        let keys: Vec<u64> = pts
            .chunks_exact(5)
            .map(|p| {
                grid.index_of(p)
                    .map_or(u64::MAX, |[x, y, z]| (x * 512 + y) * 40 + z)
            })
            .collect();
        println!(
            "index_of loop {e1:?} (acc {acc}), collect {:?} {}",
            t.elapsed(),
            keys.len()
        );
    }
    for (name, opts) in [
        ("dynamic", VoxelizeOptions::default()),
        (
            "hard",
            VoxelizeOptions {
                max_points_per_voxel: Some(10),
                max_voxels: Some(120_000),
                with_max: false,
            },
        ),
    ] {
        let mut best = f64::INFINITY;
        for _ in 0..7 {
            let t = Instant::now();
            std::hint::black_box(voxelize(&pts, 5, &grid, None, &opts).unwrap());
            best = best.min(t.elapsed().as_secs_f64() * 1e3);
        }
        println!("{name}: {best:.2} ms");
        let mut vox = Voxelizer::new(grid, opts).unwrap();
        let mut out = Voxels::default();
        let mut best = f64::INFINITY;
        for _ in 0..7 {
            let t = Instant::now();
            vox.run_into(&pts, 5, None, &mut out).unwrap();
            best = best.min(t.elapsed().as_secs_f64() * 1e3);
        }
        println!("{name}, reused Voxelizer: {best:.2} ms");
    }
}
