//! Uniform-grid search. Refs are counting-sorted into cubic cells of side `s`
//! (default `radius / 2`: one voxel for the usual r = 2 voxels). A query visits the cells
//! ring by ring (Chebyshev distance from its own cell), skips every cell whose exact
//! distance to the query exceeds the current k-th distance, and stops at the first ring
//! that cannot hold anything closer. The cell table is dense when that is cheap and a
//! sorted key list otherwise, so a huge sparse range never allocates a huge table.

use std::borrow::Cow;

use rayon::prelude::*;

use super::{
    for_each_query, for_each_query_in_order, num_batches, squared_distance, Neighbours, Problem,
    TopK,
};
use crate::alloc::{advised_vec, collect_advised};
use crate::error::{KernelError, Result};
use crate::output::{assume_written, uninit_slots, SharedMut};
use crate::par;
use crate::sort::{argsort_keys, sort_keys, Sorted};

/// Relative slack when pruning by bounds, covering f32 rounding of distances.
const SLACK: f64 = 1e-5;
/// A dense table may use at most this many cells per ref (plus a fixed allowance).
const DENSE_CELLS_PER_REF: u64 = 16;
const DENSE_MAX_CELLS: u64 = 1 << 28;

/// Where each cell's refs are in the sorted order.
trait CellTable: Sync {
    fn range(&self, key: u64) -> std::ops::Range<usize>;
}

/// `start[key]..start[key + 1]`, for every key.
struct DenseTable {
    start: Vec<u32>,
}

/// Non-empty cells only: `keys[j]` spans `start[j]..start[j + 1]`.
struct SparseTable {
    keys: Vec<u64>,
    start: Vec<u32>,
}

impl CellTable for DenseTable {
    #[inline(always)]
    fn range(&self, key: u64) -> std::ops::Range<usize> {
        // SAFETY-free fast path: keys come from in-range cells, so key + 1 <= key_bound.
        self.start[key as usize] as usize..self.start[key as usize + 1] as usize
    }
}

impl CellTable for SparseTable {
    #[inline]
    fn range(&self, key: u64) -> std::ops::Range<usize> {
        match self.keys.binary_search(&key) {
            Ok(j) => self.start[j] as usize..self.start[j + 1] as usize,
            Err(_) => 0..0,
        }
    }
}

enum Table {
    Dense(DenseTable),
    Sparse(SparseTable),
}

struct Grid<'a> {
    origin: [f64; 3],
    cell: f64,
    inv_cell: f64,
    dims: [i64; 3],
    table: Table,
    /// Refs in (cell key, index) order, and their original indices (`None` when the
    /// refs were already in that order).
    points: Cow<'a, [[f32; 3]]>,
    index: Option<Vec<u32>>,
    /// Every ref sits exactly on its cell's centre (voxel coordinates with cell = 1).
    at_centres: bool,
}

/// `key(i)` for every `i < n`, and from the same pass whether the keys are
/// non-decreasing and whether every flag `key(i).1` is set.
fn keys_of(n: usize, key: impl Fn(usize) -> (u64, bool) + Sync) -> (Vec<u64>, bool, bool) {
    const CHUNK: usize = 4096;
    let mut keys: Vec<u64> = advised_vec(n);
    let mut parts: Vec<(bool, bool, u64, u64)> = Vec::new();
    uninit_slots(&mut keys, n)
        .par_chunks_mut(CHUNK)
        .enumerate()
        .with_min_len(par::min_len(n, 1))
        .map(|(ci, out)| {
            let (mut flags, mut sorted, mut prev) = (true, true, 0u64);
            for (j, slot) in out.iter_mut().enumerate() {
                let (k, flag) = key(ci * CHUNK + j);
                flags &= flag;
                sorted &= prev <= k;
                prev = k;
                slot.write(k);
            }
            (flags, sorted, key(ci * CHUNK).0, prev)
        })
        .collect_into_vec(&mut parts);
    // SAFETY: the chunks cover all `n` slots.
    unsafe { assume_written(&mut keys, n) };
    let flags = parts.iter().all(|p| p.0);
    let sorted = parts.iter().all(|p| p.1) && parts.windows(2).all(|w| w[0].3 <= w[1].2);
    (keys, sorted, flags)
}

impl<'a> Grid<'a> {
    /// `pad` empty cells are added around the refs' box, so that queries inside it can
    /// visit every offset without bounds checks.
    fn build(p: &Problem<'a>, cell: f64, batches: u64, pad: i64) -> Result<Self> {
        let (lo, hi) = p.ref_bounds;
        // Refs on integer coordinates sit at cell centres when cell == 1.
        let margin = cell / 2.0 + pad as f64 * cell;
        let origin = [lo[0] - margin, lo[1] - margin, lo[2] - margin];
        let inv_cell = 1.0 / cell;
        let mut dims = [0i64; 3];
        for a in 0..3 {
            dims[a] = ((hi[a] - origin[a]) * inv_cell).floor() as i64 + 1 + pad;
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
        // Cell keys, and from the same pass whether they are sorted and whether every ref
        // sits on its cell's centre.
        let (keys, sorted, at_centres) = keys_of(p.refs.len(), |i| {
            let r = &p.refs[i];
            let b = p.ref_batch.map_or(0, |b| b[i] as u64);
            let t = [0, 1, 2].map(|a| (r[a] as f64 - origin[a]) * inv_cell);
            let c = t.map(|v| v.floor());
            let centred = (0..3).all(|a| t[a] - c[a] == 0.5);
            (key_of(b, c.map(|v| v as i64 as u64), &dims), centred)
        });
        let (points, index, sorted_keys) = if sorted {
            (Cow::Borrowed(p.refs), None, keys)
        } else {
            let Sorted {
                order,
                keys: sorted_keys,
            } = sort_keys(&keys, key_bound);
            drop(keys);
            let points = collect_advised(order.par_iter().map(|&i| p.refs[i as usize]));
            (Cow::Owned(points), Some(order), sorted_keys)
        };
        let n = p.refs.len();
        let table = if key_bound <= DENSE_MAX_CELLS
            && key_bound <= DENSE_CELLS_PER_REF * n as u64 + (1 << 16)
        {
            Table::Dense(DenseTable {
                start: dense_starts(&sorted_keys, key_bound as usize),
            })
        } else {
            let mut ks = Vec::new();
            let mut start = Vec::new();
            for (pos, &k) in sorted_keys.iter().enumerate() {
                if pos == 0 || k != sorted_keys[pos - 1] {
                    ks.push(k);
                    start.push(pos as u32);
                }
            }
            start.push(n as u32);
            Table::Sparse(SparseTable { keys: ks, start })
        };
        Ok(Self {
            at_centres,
            origin,
            cell,
            inv_cell,
            dims,
            table,
            points,
            index,
        })
    }
}

/// `start[key]` = first sorted position whose key is `>= key`, for every key up to
/// `key_bound` (inclusive), written in parallel: each position fills the keys between
/// its predecessor's key and its own.
fn dense_starts(sorted_keys: &[u64], key_bound: usize) -> Vec<u32> {
    let n = sorted_keys.len();
    let mut start: Vec<u32> = advised_vec(key_bound + 1);
    let out = SharedMut(start.as_mut_ptr());
    sorted_keys
        .par_iter()
        .enumerate()
        .with_min_len(par::min_len(n, 4096))
        .for_each(|(pos, &k)| {
            let from = if pos == 0 {
                0
            } else {
                sorted_keys[pos - 1] as usize + 1
            };
            for key in from..=k as usize {
                // SAFETY: the ranges (prev_key, key] of different positions are disjoint.
                unsafe { out.write(key, pos as u32) };
            }
        });
    let last = sorted_keys.last().map_or(0, |&k| k as usize + 1);
    // SAFETY: the tail [last, key_bound] is written only here.
    (last..key_bound + 1)
        .into_par_iter()
        .with_min_len(par::min_len(key_bound + 1 - last, 1 << 16))
        .for_each(|key| unsafe { out.write(key, n as u32) });
    // SAFETY: every slot 0..=key_bound was written exactly once above.
    unsafe { start.set_len(key_bound + 1) };
    start
}

// max/min compile to two instructions; `clamp` adds an assertion and NaN handling that
// finite inputs do not need, and it showed in the profile.
#[allow(clippy::manual_clamp)]
#[inline]
fn cell_of(r: &[f32; 3], origin: &[f64; 3], inv_cell: f64) -> [i64; 3] {
    // Clamped so that adding a ring offset can never overflow.
    let f = |a: usize| {
        ((r[a] as f64 - origin[a]) * inv_cell)
            .floor()
            .max(-1e15)
            .min(1e15) as i64
    };
    [f(0), f(1), f(2)]
}

#[inline]
fn key_of(b: u64, c: [u64; 3], dims: &[i64; 3]) -> u64 {
    ((b * dims[0] as u64 + c[0]) * dims[1] as u64 + c[1]) * dims[2] as u64 + c[2]
}

/// Cell offsets `o` ordered by the distance (in cells) from the centre of cell 0 to the
/// box of cell `o`, `sqrt(Σ max(|o_a| − ½, 0)²)`, keeping those up to `reach` cells.
///
/// For a query at distance `e` (in cells) from its cell's centre, every point of cell `o`
/// is at least `(that distance − e)` cells away (triangle inequality). The bound grows
/// along the list, so a scan can stop at the first offset that exceeds the current k-th
/// distance; for voxel coordinates (`e = 0`) the bound is exact.
fn ordered_offsets(reach: f64) -> Vec<([i64; 3], f64)> {
    offsets_by(reach, |o| {
        o.iter()
            .map(|v| (v.abs() as f64 - 0.5).max(0.0).powi(2))
            .sum::<f64>()
            .sqrt()
    })
}

/// Cell offsets ordered by centre-to-centre distance `|o|`: when every ref sits on its
/// cell's centre, a ref in cell `o` is at least `|o| − e` cells from the query — a
/// tighter bound, so far fewer cells are visited.
fn centre_offsets(reach: f64) -> Vec<([i64; 3], f64)> {
    offsets_by(reach, |o| {
        o.iter().map(|v| (*v as f64).powi(2)).sum::<f64>().sqrt()
    })
}

fn offsets_by(reach: f64, dist: impl Fn(&[i64; 3]) -> f64) -> Vec<([i64; 3], f64)> {
    let m = (reach + 0.5).floor() as i64 + 1;
    let mut all = Vec::new();
    for dx in -m..=m {
        for dy in -m..=m {
            for dz in -m..=m {
                let o = [dx, dy, dz];
                let d = dist(&o);
                if d <= reach + 1e-9 {
                    all.push((o, d));
                }
            }
        }
    }
    all.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
    all
}

/// The largest |component| of any offset: how far a scan can step from its cell.
fn max_offset(offsets: &[([i64; 3], f64)]) -> i64 {
    offsets
        .iter()
        .flat_map(|(o, _)| o.iter().map(|v| v.abs()))
        .max()
        .unwrap_or(0)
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
    // Any match is within radius + (largest offset from a cell centre) of that centre.
    let reach = radius / cell + 3f64.sqrt() / 2.0;
    let offsets = ordered_offsets(reach);
    let grid = Grid::build(p, cell, batches, max_offset(&offsets))?;
    let offsets = if grid.at_centres {
        centre_offsets(reach)
    } else {
        offsets
    };

    match &grid.table {
        Table::Dense(t) => Ok(scan(p, &grid, t, &offsets, batches)),
        Table::Sparse(t) => Ok(scan(p, &grid, t, &offsets, batches)),
    }
}

/// Runs every query against the grid (monomorphised per table kind).
fn scan<T: CellTable>(
    p: &Problem,
    grid: &Grid,
    table: &T,
    offsets: &[([i64; 3], f64)],
    batches: u64,
) -> Neighbours {
    let slack_abs = grid.cell * 1e-6;
    let [_, d1, d2] = grid.dims;
    // Key step of each offset, valid whenever the offset cell is inside the grid.
    let steps: Vec<(i64, f64, [i64; 3])> = offsets
        .iter()
        .map(|(o, c)| ((o[0] * d1 + o[1]) * d2 + o[2], *c, *o))
        .collect();
    let reach = max_offset(offsets);

    let run = |q: usize, top: &mut TopK| {
        let query = &p.queries[q];
        let b = p.query_batch.map_or(0, |b| b[q] as u64);
        if b >= batches {
            return;
        }
        let c = cell_of(query, &grid.origin, grid.inv_cell);
        let mut e2 = 0.0;
        for a in 0..3 {
            let centre = grid.origin[a] + (c[a] as f64 + 0.5) * grid.cell;
            e2 += (query[a] as f64 - centre).powi(2);
        }
        let e = e2.sqrt() * grid.inv_cell;
        let limit = |bound: f32| (bound as f64 * (1.0 + SLACK) + slack_abs) * grid.inv_cell;
        let mut bound = limit(top.bound());
        // Away from the grid's faces no offset can leave it: skip the per-axis checks.
        let interior = (0..3).all(|a| c[a] >= reach && c[a] + reach < grid.dims[a]);
        let base = if interior {
            key_of(b, c.map(|v| v as u64), &grid.dims) as i64
        } else {
            0
        };
        for &(step, centre_dist, o) in &steps {
            if centre_dist - e > bound {
                break;
            }
            let key = if interior {
                (base + step) as u64
            } else {
                let cc = [c[0] + o[0], c[1] + o[1], c[2] + o[2]];
                if (0..3).any(|a| cc[a] < 0 || cc[a] >= grid.dims[a]) {
                    continue;
                }
                key_of(b, cc.map(|v| v as u64), &grid.dims)
            };
            for j in table.range(key) {
                let index = grid.index.as_ref().map_or(j, |ix| ix[j] as usize);
                top.offer_squared(squared_distance(query, &grid.points[j]), index as i64);
            }
            if top.is_full() {
                bound = limit(top.bound());
            }
        }
    };

    // Visit queries in cell order so that neighbouring queries share cache lines (the
    // common case, voxel coordinates from `nonzero` or `voxelize`, is that order).
    let (query_cells, sorted, _) = keys_of(p.queries.len(), |q| {
        let b = p.query_batch.map_or(0, |b| b[q] as u64).min(batches);
        let c = cell_of(&p.queries[q], &grid.origin, grid.inv_cell);
        let cc = [0, 1, 2].map(|a| c[a].clamp(0, grid.dims[a] - 1) as u64);
        (key_of(b, cc, &grid.dims), true)
    });
    if sorted {
        drop(query_cells);
        return for_each_query(p.queries.len(), p.k, p.radius, run);
    }
    let visit = argsort_keys(&query_cells, key_of(batches + 1, [0; 3], &grid.dims));
    drop(query_cells);
    for_each_query_in_order(&visit, p.k, p.radius, run)
}

#[cfg(test)]
mod tests {
    use super::super::{brute, knn_radius, problem, test_support::points, Backend, KnnParams};
    use super::*;

    #[test]
    fn offsets_are_ordered_by_centre_distance() {
        let o = ordered_offsets(1.0);
        // The centre cell, its 6 faces (0.5), 12 edges (0.71) and 8 corners (0.87).
        assert_eq!(o.len(), 27);
        assert_eq!(o[0], ([0, 0, 0], 0.0));
        assert!(o.windows(2).all(|w| w[0].1 <= w[1].1));
        assert_eq!(ordered_offsets(1.5).len(), 27 + 6);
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
    fn large_inputs_in_any_order_and_thread_count_match_the_kdtree() {
        // Big enough that every pass splits, sorted (the pipeline's order) and not.
        let mut refs = points(80_000, 60.0, true, 3);
        let queries = points(20_000, 60.0, true, 4);
        let mut rows: Vec<[f32; 3]> = refs.chunks(3).map(|c| [c[0], c[1], c[2]]).collect();
        rows.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let sorted: Vec<f32> = rows.concat();
        for refs in [std::mem::take(&mut refs), sorted] {
            let p = problem(&queries, &refs, None, None, 2, 2.0).unwrap();
            let expect = super::super::kdtree::search(&p);
            for threads in [1, 3] {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                let got = pool.install(|| {
                    knn_radius(
                        &queries,
                        &refs,
                        None,
                        None,
                        &KnnParams::new(2, 2.0, Backend::Grid),
                    )
                });
                assert_eq!(got.unwrap(), expect, "threads={threads}");
            }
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
