//! Uniform-grid search. Refs are counting-sorted into cubic cells of side `s`
//! (default `radius / 2`: one voxel for the usual r = 2 voxels). A query visits the cells
//! ring by ring (Chebyshev distance from its own cell), skips every cell whose exact
//! distance to the query exceeds the current k-th distance, and stops at the first ring
//! that cannot hold anything closer. The cell table is dense when that is cheap and a
//! sorted key list otherwise, so a huge sparse range never allocates a huge table.

use rayon::prelude::*;

use super::{distance, for_each_query, num_batches, Neighbours, Problem};
use crate::error::{KernelError, Result};
use crate::sort::argsort_keys;

/// The largest ring count: cells may not be smaller than radius / 8.
const MAX_RINGS: usize = 9;
const SPAN: usize = 2 * MAX_RINGS + 1;
/// Relative slack when pruning by bounds, covering f32 rounding of distances.
const SLACK: f64 = 1e-5;
/// A dense table may use at most this many cells per ref (plus a fixed allowance).
const DENSE_CELLS_PER_REF: u64 = 16;
const DENSE_MAX_CELLS: u64 = 1 << 28;

enum CellTable {
    /// `start[key]..start[key + 1]` in the sorted refs.
    Dense { start: Vec<u32> },
    /// Non-empty cells only: `keys[j]` spans `start[j]..start[j + 1]`.
    Sparse { keys: Vec<u64>, start: Vec<u32> },
}

impl CellTable {
    #[inline]
    fn range(&self, key: u64) -> std::ops::Range<usize> {
        match self {
            Self::Dense { start } => start[key as usize] as usize..start[key as usize + 1] as usize,
            Self::Sparse { keys, start } => match keys.binary_search(&key) {
                Ok(j) => start[j] as usize..start[j + 1] as usize,
                Err(_) => 0..0,
            },
        }
    }
}

struct Grid {
    origin: [f64; 3],
    cell: f64,
    dims: [i64; 3],
    table: CellTable,
    /// Refs in (cell key, index) order, and their original indices.
    points: Vec<[f32; 3]>,
    index: Vec<u32>,
}

impl Grid {
    fn build(p: &Problem, cell: f64, batches: u64) -> Result<Self> {
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for r in p.refs {
            for a in 0..3 {
                lo[a] = lo[a].min(r[a] as f64);
                hi[a] = hi[a].max(r[a] as f64);
            }
        }
        // Refs on integer coordinates sit at cell centres when cell == 1.
        let origin = [lo[0] - cell / 2.0, lo[1] - cell / 2.0, lo[2] - cell / 2.0];
        let mut dims = [0i64; 3];
        for a in 0..3 {
            dims[a] = ((hi[a] - origin[a]) / cell).floor() as i64 + 1;
        }
        let key_bound = (dims[0] as u64)
            .checked_mul(dims[1] as u64)
            .and_then(|v| v.checked_mul(dims[2] as u64))
            .and_then(|v| v.checked_mul(batches))
            .filter(|&v| v < u64::MAX / 2)
            .ok_or_else(|| {
                KernelError::too_large(
                    "radius",
                    format!("the refs span {dims:?} cells of size {cell}; use the kdtree backend"),
                )
            })?;
        let keys: Vec<u64> = p
            .refs
            .par_iter()
            .enumerate()
            .map(|(i, r)| {
                let b = p.ref_batch.map_or(0, |b| b[i] as u64);
                let c = cell_of(r, &origin, cell);
                key_of(b, [c[0] as u64, c[1] as u64, c[2] as u64], &dims)
            })
            .collect();
        let order = argsort_keys(&keys, key_bound);
        let points: Vec<[f32; 3]> = order.par_iter().map(|&i| p.refs[i as usize]).collect();
        let sorted_keys: Vec<u64> = order.par_iter().map(|&i| keys[i as usize]).collect();
        let n = p.refs.len() as u64;
        let table =
            if key_bound <= DENSE_MAX_CELLS && key_bound <= DENSE_CELLS_PER_REF * n + (1 << 16) {
                let mut start = vec![0u32; key_bound as usize + 1];
                // start[key] = first sorted position whose key >= key.
                let mut next = 0usize;
                for (pos, &k) in sorted_keys.iter().enumerate() {
                    while next <= k as usize {
                        start[next] = pos as u32;
                        next += 1;
                    }
                }
                for s in &mut start[next..] {
                    *s = sorted_keys.len() as u32;
                }
                CellTable::Dense { start }
            } else {
                let mut ks = Vec::new();
                let mut start = Vec::new();
                for (pos, &k) in sorted_keys.iter().enumerate() {
                    if pos == 0 || k != sorted_keys[pos - 1] {
                        ks.push(k);
                        start.push(pos as u32);
                    }
                }
                start.push(sorted_keys.len() as u32);
                CellTable::Sparse { keys: ks, start }
            };
        Ok(Self {
            origin,
            cell,
            dims,
            table,
            points,
            index: order,
        })
    }
}

#[inline]
fn cell_of(r: &[f32; 3], origin: &[f64; 3], cell: f64) -> [i64; 3] {
    // Clamped so that adding a ring offset can never overflow.
    let f = |a: usize| (((r[a] as f64 - origin[a]) / cell).floor()).clamp(-1e15, 1e15) as i64;
    [f(0), f(1), f(2)]
}

#[inline]
fn key_of(b: u64, c: [u64; 3], dims: &[i64; 3]) -> u64 {
    ((b * dims[0] as u64 + c[0]) * dims[1] as u64 + c[1]) * dims[2] as u64 + c[2]
}

/// Cell offsets within `rings` rings, ordered by ring; `ring_start[m]` indexes ring m.
fn ring_offsets(rings: usize) -> (Vec<[i64; 3]>, Vec<usize>) {
    let m = rings as i64;
    let mut all: Vec<[i64; 3]> = Vec::new();
    for dx in -m..=m {
        for dy in -m..=m {
            for dz in -m..=m {
                all.push([dx, dy, dz]);
            }
        }
    }
    let ring = |o: &[i64; 3]| o.iter().map(|v| v.abs()).max().unwrap_or(0) as usize;
    all.sort_by_key(|o| (ring(o), *o));
    let mut ring_start = vec![0usize; rings + 2];
    for o in &all {
        ring_start[ring(o) + 1] += 1;
    }
    for i in 0..=rings {
        ring_start[i + 1] += ring_start[i];
    }
    (all, ring_start)
}

/// Grid search; `cell_size` defaults to `radius / 2` and must be at least `radius / 8`.
pub fn search(p: &Problem, cell_size: Option<f32>) -> Result<Neighbours> {
    let radius = p.radius as f64;
    let cell = match cell_size {
        None => radius / 2.0,
        Some(c) if c.is_finite() && c as f64 >= radius / 8.0 => c as f64,
        Some(c) => {
            return Err(KernelError::invalid(
                "cell_size",
                format!(
                    "must be finite and >= radius / 8 = {}, got {c}",
                    radius / 8.0
                ),
            ))
        }
    };
    if p.refs.is_empty() || p.queries.is_empty() {
        return Ok(for_each_query(p.queries.len(), p.k, p.radius, |_, _| {}));
    }
    let batches = num_batches(p) as u64;
    let grid = Grid::build(p, cell, batches)?;
    let rings = ((radius / cell).ceil() as usize + 1).min(MAX_RINGS);
    let (offsets, ring_start) = ring_offsets(rings);
    let slack_abs = cell * 1e-6;

    Ok(for_each_query(p.queries.len(), p.k, p.radius, |q, top| {
        let query = &p.queries[q];
        let b = p.query_batch.map_or(0, |b| b[q] as u64);
        if b >= batches {
            return;
        }
        let c = cell_of(query, &grid.origin, grid.cell);
        // Squared distance from the query to the slab of cell c+d, per axis.
        let mut gap = [[f64::INFINITY; SPAN]; 3];
        for a in 0..3 {
            let qa = query[a] as f64;
            for (slot, d) in (-(rings as i64)..=rings as i64).enumerate() {
                let ci = c[a] + d;
                if ci < 0 || ci >= grid.dims[a] {
                    continue;
                }
                let lo = grid.origin[a] + ci as f64 * grid.cell;
                let hi = lo + grid.cell;
                let g = (lo - qa).max(qa - hi).max(0.0);
                gap[a][slot] = g * g;
            }
        }
        let limit = |bound: f32| {
            let b = bound as f64 * (1.0 + SLACK) + slack_abs;
            b * b
        };
        let mut bound2 = limit(top.bound());
        let r = rings as i64;
        for m in 0..=rings {
            if m >= 1 {
                let ring_min = (m - 1) as f64 * grid.cell;
                if ring_min * ring_min > bound2 {
                    break;
                }
            }
            for o in &offsets[ring_start[m]..ring_start[m + 1]] {
                let (sx, sy, sz) = (
                    (o[0] + r) as usize,
                    (o[1] + r) as usize,
                    (o[2] + r) as usize,
                );
                let lb2 = gap[0][sx] + gap[1][sy] + gap[2][sz];
                if lb2 > bound2 {
                    continue;
                }
                let cc = [
                    (c[0] + o[0]) as u64,
                    (c[1] + o[1]) as u64,
                    (c[2] + o[2]) as u64,
                ];
                for j in grid.table.range(key_of(b, cc, &grid.dims)) {
                    top.offer(distance(query, &grid.points[j]), grid.index[j] as i64);
                }
                if top.is_full() {
                    bound2 = limit(top.bound());
                }
            }
        }
    }))
}

#[cfg(test)]
mod tests {
    use super::super::{brute, knn_radius, problem, test_support::points, Backend, KnnParams};
    use super::*;

    #[test]
    fn ring_offsets_cover_the_cube_in_ring_order() {
        let (o, rs) = ring_offsets(2);
        assert_eq!(o.len(), 125);
        assert_eq!(rs, vec![0, 1, 27, 125]);
    }

    #[test]
    fn equals_brute_force_on_grids_and_floats() {
        for (integer, radius, k) in [
            (true, 2.0f32, 2usize),
            (true, 1.0, 6),
            (false, 1.5, 4),
            (false, 0.7, 1),
        ] {
            let refs = points(3000, 20.0, integer, 1);
            let queries = points(700, 24.0, integer, 2);
            let p = problem(&queries, &refs, None, None, k, radius).unwrap();
            let expect = brute::search(&p);
            for cell in [None, Some(radius), Some(radius / 4.0)] {
                assert_eq!(
                    search(&p, cell).unwrap(),
                    expect,
                    "integer={integer} r={radius} cell={cell:?}"
                );
            }
            for backend in [Backend::KdTree, Backend::Auto] {
                assert_eq!(
                    knn_radius(
                        &queries,
                        &refs,
                        None,
                        None,
                        &KnnParams::new(k, radius, backend)
                    )
                    .unwrap(),
                    expect
                );
            }
        }
    }

    #[test]
    fn identical_points_and_batches() {
        let refs = vec![1.0f32; 3 * 500];
        let queries = vec![1.0f32, 1.0, 1.0, 1.0, 1.0, 2.0, 5.0, 5.0, 5.0];
        let rb: Vec<i64> = (0..500).map(|i| (i % 3) as i64).collect();
        let qb = vec![2i64, 1, 0];
        for backend in [Backend::Grid, Backend::KdTree, Backend::BruteForce] {
            let out = knn_radius(
                &queries,
                &refs,
                Some(&qb),
                Some(&rb),
                &KnnParams::new(3, 1.0, backend),
            )
            .unwrap();
            assert_eq!(&out.indices[..3], &[2, 5, 8], "{backend:?}");
            assert_eq!(&out.indices[3..6], &[1, 4, 7], "{backend:?}");
            assert_eq!(&out.distances[3..6], &[1.0, 1.0, 1.0]);
            assert_eq!(&out.indices[6..], &[-1, -1, -1]);
        }
    }

    #[test]
    fn sparse_table_for_far_apart_refs() {
        let refs = vec![0.0f32, 0.0, 0.0, 1e6, 1e6, 1e6, 1.0, 0.0, 0.0];
        let queries = vec![0.5f32, 0.0, 0.0, 1e6, 1e6, 1e6 - 2.0];
        let p = problem(&queries, &refs, None, None, 2, 2.0).unwrap();
        assert_eq!(search(&p, None).unwrap(), brute::search(&p));
    }
}
