//! Exact radius-bounded k-nearest-neighbour search (docs/design.md §3, `knn_radius`).
//!
//! For each query: the `k` refs with Euclidean distance `<= radius`, sorted by
//! `(distance, ref index)`; empty slots hold index −1 and distance +inf. With batch ids,
//! a query only matches refs of its own batch. Every backend returns exactly what
//! [`brute::search`] returns: distances are computed the one way [`distance`] does,
//! in f32, and ties are broken by the ref index.

pub mod brute;
pub mod grid;
pub mod kdtree;

use rayon::prelude::*;

use crate::alloc::filled;
use crate::error::{require_batch_ids, require_finite, require_rows, KernelError, Result};
use crate::output::SharedMut;
use crate::par;

/// Which search structure to use. All give identical results.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// Choose: the voxel grid for near-integer coordinates and a small radius,
    /// the KD-tree otherwise.
    Auto,
    /// Cells of a uniform grid, scanned ring by ring with exact per-cell bounds.
    Grid,
    /// kiddo's immutable KD-tree (one per batch element).
    KdTree,
    /// Every query against every ref of its batch: the reference, O(n·m).
    BruteForce,
}

/// `(Q, k)` neighbour indices (−1 when missing) and distances (+inf when missing).
#[derive(Debug, Clone, PartialEq)]
pub struct Neighbours {
    pub k: usize,
    pub indices: Vec<i64>,
    pub distances: Vec<f32>,
}

/// The validated inputs every backend works from.
pub struct Problem<'a> {
    pub queries: &'a [[f32; 3]],
    pub refs: &'a [[f32; 3]],
    pub query_batch: Option<&'a [i64]>,
    pub ref_batch: Option<&'a [i64]>,
    pub k: usize,
    pub radius: f32,
    /// What the read that validated the inputs also found: the number of batch
    /// elements, the refs' per-axis bounds, and whether every coordinate of both is
    /// within 1e-3 of an integer.
    pub(crate) batches: usize,
    pub(crate) ref_bounds: ([f64; 3], [f64; 3]),
    pub(crate) near_integer: bool,
}

/// The one definition of distance: f32, summed in x, y, z order, then sqrt.
#[inline(always)]
pub fn distance(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    squared_distance(a, b).sqrt()
}

/// The square that [`distance`] takes the root of.
#[inline(always)]
pub fn squared_distance(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    let dz = a[2] - b[2];
    dx * dx + dy * dy + dz * dz
}

/// A squared distance above which `sqrt` certainly exceeds `bound` (the root is
/// monotone; the small margin absorbs rounding), so the root need not be taken.
#[inline]
fn square_cutoff(bound: f32) -> f32 {
    (bound as f64 * bound as f64 * (1.0 + 1e-6)) as f32
}

/// A query's output row kept sorted by `(distance, index)`; holds at most `k`.
pub(crate) struct TopK<'a> {
    dist: &'a mut [f32],
    idx: &'a mut [i64],
    len: usize,
    radius: f32,
    /// `square_cutoff(self.bound())`, kept up to date.
    cutoff_sq: f32,
}

impl<'a> TopK<'a> {
    pub(crate) fn new(dist: &'a mut [f32], idx: &'a mut [i64], radius: f32) -> Self {
        dist.fill(f32::INFINITY);
        idx.fill(-1);
        Self {
            dist,
            idx,
            len: 0,
            radius,
            cutoff_sq: square_cutoff(radius),
        }
    }

    /// Offers a candidate by its squared distance: the root is only taken when it can
    /// matter, and the result is exactly that of `offer(d2.sqrt(), i)`.
    #[inline]
    pub(crate) fn offer_squared(&mut self, d2: f32, i: i64) {
        if d2 <= self.cutoff_sq {
            self.offer(d2.sqrt(), i);
        }
    }

    /// The largest distance a new candidate may have and still be kept.
    #[inline]
    pub(crate) fn bound(&self) -> f32 {
        if self.len == self.dist.len() {
            self.dist[self.len - 1]
        } else {
            self.radius
        }
    }

    #[inline]
    pub(crate) fn is_full(&self) -> bool {
        self.len == self.dist.len()
    }

    #[inline]
    pub(crate) fn offer(&mut self, d: f32, i: i64) {
        if d > self.radius {
            return;
        }
        let k = self.dist.len();
        if self.len == k {
            let (ld, li) = (self.dist[k - 1], self.idx[k - 1]);
            if d > ld || (d == ld && i >= li) {
                return;
            }
        } else {
            self.len += 1;
        }
        // Insertion from the back: shift larger entries one slot right.
        let mut pos = self.len - 1;
        while pos > 0 {
            let (pd, pi) = (self.dist[pos - 1], self.idx[pos - 1]);
            if pd < d || (pd == d && pi < i) {
                break;
            }
            self.dist[pos] = pd;
            self.idx[pos] = pi;
            pos -= 1;
        }
        self.dist[pos] = d;
        self.idx[pos] = i;
        if self.len == k {
            self.cutoff_sq = square_cutoff(self.dist[k - 1]);
        }
    }
}

/// Runs `per_query(q, topk)` for every query in parallel, writing the output rows.
pub(crate) fn for_each_query<F>(
    num_queries: usize,
    k: usize,
    radius: f32,
    per_query: F,
) -> Neighbours
where
    F: Fn(usize, &mut TopK) + Sync,
{
    let mut indices = filled(num_queries * k, -1i64);
    let mut distances = filled(num_queries * k, f32::INFINITY);
    distances
        .par_chunks_mut(k)
        .zip(indices.par_chunks_mut(k))
        .enumerate()
        .with_min_len(256)
        .for_each(|(q, (d, i))| {
            let mut top = TopK::new(d, i, radius);
            per_query(q, &mut top);
        });
    Neighbours {
        k,
        indices,
        distances,
    }
}

/// Like [`for_each_query`], visiting the queries in `order` (a permutation chosen for
/// memory locality); each result still lands in its query's row.
pub(crate) fn for_each_query_in_order<F>(
    order: &[u32],
    k: usize,
    radius: f32,
    per_query: F,
) -> Neighbours
where
    F: Fn(usize, &mut TopK) + Sync,
{
    let n = order.len();
    let mut indices = filled(n * k, -1i64);
    let mut distances = filled(n * k, f32::INFINITY);
    let (ip, dp) = (
        SharedMut(indices.as_mut_ptr()),
        SharedMut(distances.as_mut_ptr()),
    );
    order.par_chunks(256).for_each_init(
        || (vec![0f32; k], vec![0i64; k]),
        |(d, i), chunk| {
            for &q in chunk {
                let q = q as usize;
                let mut top = TopK::new(d, i, radius);
                per_query(q, &mut top);
                for j in 0..k {
                    // SAFETY: `order` is a permutation, so row q is written once.
                    unsafe {
                        dp.write(q * k + j, d[j]);
                        ip.write(q * k + j, i[j]);
                    }
                }
            }
        },
    );
    Neighbours {
        k,
        indices,
        distances,
    }
}

/// Refs grouped by batch id: `order[start[b]..start[b+1]]` are the refs of batch `b`,
/// in increasing index order.
pub(crate) struct BatchGroups {
    pub order: Vec<u32>,
    pub start: Vec<usize>,
}

impl BatchGroups {
    pub(crate) fn new(num_refs: usize, ref_batch: Option<&[i64]>, num_batches: usize) -> Self {
        match ref_batch {
            None => Self {
                order: (0..num_refs as u32).collect(),
                start: vec![0, num_refs],
            },
            Some(b) => {
                let mut start = vec![0usize; num_batches + 1];
                for &v in b {
                    start[v as usize + 1] += 1;
                }
                for i in 0..num_batches {
                    start[i + 1] += start[i];
                }
                let mut fill = start.clone();
                let mut order = vec![0u32; num_refs];
                for (i, &v) in b.iter().enumerate() {
                    order[fill[v as usize]] = i as u32;
                    fill[v as usize] += 1;
                }
                Self { order, start }
            }
        }
    }

    pub(crate) fn members(&self, batch: usize) -> &[u32] {
        if batch + 1 >= self.start.len() {
            return &[];
        }
        &self.order[self.start[batch]..self.start[batch + 1]]
    }
}

fn as_points<'a>(name: &'static str, flat: &'a [f32]) -> Result<&'a [[f32; 3]]> {
    let n = require_rows(name, flat.len(), 3)?;
    // SAFETY: [f32; 3] has the layout of three consecutive f32 and alignment of f32.
    Ok(unsafe { std::slice::from_raw_parts(flat.as_ptr() as *const [f32; 3], n) })
}

/// Everything the search needs to know about a point array, from one read of it.
#[derive(Debug, Clone, Copy)]
struct PointStats {
    finite: bool,
    near_integer: bool,
    lo: [f64; 3],
    hi: [f64; 3],
}

impl PointStats {
    const EMPTY: Self = Self {
        finite: true,
        near_integer: true,
        lo: [f64::INFINITY; 3],
        hi: [f64::NEG_INFINITY; 3],
    };

    fn merge(self, o: Self) -> Self {
        Self {
            finite: self.finite & o.finite,
            near_integer: self.near_integer & o.near_integer,
            lo: std::array::from_fn(|a| self.lo[a].min(o.lo[a])),
            hi: std::array::from_fn(|a| self.hi[a].max(o.hi[a])),
        }
    }
}

/// Finiteness, integrality and bounds of `points` in one pass: they were three passes
/// (three parallel regions) over the same memory.
fn point_stats(points: &[[f32; 3]]) -> PointStats {
    points
        .par_chunks(1 << 12)
        .with_min_len(par::min_len(points.len(), 1))
        .map(|c| {
            c.iter().fold(PointStats::EMPTY, |mut s, p| {
                for (a, &v) in p.iter().enumerate() {
                    // `&=` rather than `&&` keeps the loop free of branches.
                    s.finite &= v.is_finite();
                    s.near_integer &= (v - v.round_ties_even()).abs() <= 1e-3;
                    s.lo[a] = s.lo[a].min(v as f64);
                    s.hi[a] = s.hi[a].max(v as f64);
                }
                s
            })
        })
        .reduce(|| PointStats::EMPTY, PointStats::merge)
}

/// Checks batch ids and returns their maximum (−1 without ids).
fn check_batch(name: &'static str, ids: Option<&[i64]>, n: usize) -> Result<i64> {
    ids.map_or(Ok(-1), |b| require_batch_ids(name, b, n))
}

/// Number of batch elements implied by the ids (max + 1 over both arrays).
pub(crate) fn num_batches(p: &Problem) -> usize {
    p.batches
}

/// Checks the arguments of [`knn_radius`] and views the flat coordinates as points.
pub fn problem<'a>(
    queries: &'a [f32],
    refs: &'a [f32],
    query_batch: Option<&'a [i64]>,
    ref_batch: Option<&'a [i64]>,
    k: usize,
    radius: f32,
) -> Result<Problem<'a>> {
    if k == 0 {
        return Err(KernelError::invalid("k", "must be >= 1"));
    }
    if !(radius.is_finite() && radius > 0.0) {
        return Err(KernelError::invalid(
            "radius",
            format!("must be finite and > 0, got {radius}"),
        ));
    }
    let queries = as_points("queries", queries)?;
    let refs = as_points("refs", refs)?;
    let (q, r) = rayon::join(|| point_stats(queries), || point_stats(refs));
    if !q.finite {
        require_finite("queries", queries.as_flattened())?;
    }
    if !r.finite {
        require_finite("refs", refs.as_flattened())?;
    }
    if refs.len() >= u32::MAX as usize {
        return Err(KernelError::too_large("refs", "more than 2^32 - 1 refs"));
    }
    match (query_batch.is_some(), ref_batch.is_some()) {
        (true, false) => {
            return Err(KernelError::invalid(
                "ref_batch",
                "required when query_batch is given",
            ))
        }
        (false, true) => {
            return Err(KernelError::invalid(
                "query_batch",
                "required when ref_batch is given",
            ))
        }
        _ => {}
    }
    let max_query_batch = check_batch("query_batch", query_batch, queries.len())?;
    let max_ref_batch = check_batch("ref_batch", ref_batch, refs.len())?;
    Ok(Problem {
        queries,
        refs,
        query_batch,
        ref_batch,
        k,
        radius,
        batches: (max_query_batch.max(max_ref_batch).max(0) + 1) as usize,
        ref_bounds: (r.lo, r.hi),
        near_integer: q.near_integer && r.near_integer,
    })
}

/// What to search for: `k` neighbours within `radius`, with which backend.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KnnParams {
    pub k: usize,
    pub radius: f32,
    pub backend: Backend,
    /// Cell edge of the grid backend (default `radius / 2`, at least `radius / 8`).
    pub cell_size: Option<f32>,
}

impl KnnParams {
    pub fn new(k: usize, radius: f32, backend: Backend) -> Self {
        Self {
            k,
            radius,
            backend,
            cell_size: None,
        }
    }
}

/// Exact radius KNN. `queries` and `refs` are `(n, 3)` row-major; see the module docs.
pub fn knn_radius(
    queries: &[f32],
    refs: &[f32],
    query_batch: Option<&[i64]>,
    ref_batch: Option<&[i64]>,
    params: &KnnParams,
) -> Result<Neighbours> {
    par::in_pool(|| knn_radius_in_pool(queries, refs, query_batch, ref_batch, params))
}

fn knn_radius_in_pool(
    queries: &[f32],
    refs: &[f32],
    query_batch: Option<&[i64]>,
    ref_batch: Option<&[i64]>,
    params: &KnnParams,
) -> Result<Neighbours> {
    let KnnParams {
        k,
        radius,
        backend,
        cell_size,
    } = *params;
    let p = problem(queries, refs, query_batch, ref_batch, k, radius)?;
    let backend = match backend {
        Backend::Auto => {
            if radius <= 8.0 && p.near_integer {
                Backend::Grid
            } else {
                Backend::KdTree
            }
        }
        b => b,
    };
    Ok(match backend {
        Backend::Grid => grid::search(&p, cell_size)?,
        Backend::KdTree => kdtree::search(&p),
        Backend::BruteForce | Backend::Auto => brute::search(&p),
    })
}

#[cfg(test)]
pub(crate) mod test_support {
    /// Deterministic pseudo-random points; `integer` snaps them to a voxel grid.
    pub fn points(n: usize, extent: f32, integer: bool, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9E3779B97F4A7C15) | 1;
        (0..n * 3)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                let v = (s >> 40) as f32 / (1u64 << 24) as f32 * extent - extent / 3.0;
                if integer {
                    v.floor()
                } else {
                    v
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_arguments_are_named() {
        let q = [0.0f32; 3];
        let arg = |q: &[f32],
                   r: &[f32],
                   qb: Option<&[i64]>,
                   rb: Option<&[i64]>,
                   k: usize,
                   radius: f32| {
            knn_radius(q, r, qb, rb, &KnnParams::new(k, radius, Backend::Auto))
                .unwrap_err()
                .argument()
        };
        assert_eq!(arg(&q, &q, None, None, 0, 1.0), "k");
        assert_eq!(arg(&q, &q, None, None, 1, f32::NAN), "radius");
        assert_eq!(arg(&q, &q, None, None, 1, -1.0), "radius");
        assert_eq!(
            arg(&[0.0, f32::INFINITY, 0.0], &q, None, None, 1, 1.0),
            "queries"
        );
        assert_eq!(arg(&q, &[0.0; 4], None, None, 1, 1.0), "refs");
        assert_eq!(arg(&q, &q, Some(&[0]), None, 1, 1.0), "ref_batch");
        assert_eq!(
            arg(&q, &q, Some(&[0, 1]), Some(&[0]), 1, 1.0),
            "query_batch"
        );
        assert_eq!(arg(&q, &q, Some(&[0]), Some(&[-1]), 1, 1.0), "ref_batch");
        let params = KnnParams {
            cell_size: Some(0.01),
            ..KnnParams::new(1, 1.0, Backend::Grid)
        };
        let grid_cell = knn_radius(&q, &q, None, None, &params);
        assert_eq!(grid_cell.unwrap_err().argument(), "cell_size");
    }

    #[test]
    fn topk_orders_by_distance_then_index() {
        let mut d = [0f32; 3];
        let mut i = [0i64; 3];
        let mut t = TopK::new(&mut d, &mut i, 2.0);
        for (dd, ii) in [(1.0, 5), (2.0, 1), (1.0, 3), (0.5, 9), (2.5, 0), (1.0, 4)] {
            t.offer(dd, ii);
        }
        assert_eq!(i, [9, 3, 4]);
        assert_eq!(d, [0.5, 1.0, 1.0]);
    }
}
