//! LiDAR voxelization (dynamic and hard), following docs/design.md §3:
//! voxel `(i, j, k)` covers `[lo + idx·vs, lo + (idx+1)·vs)` per axis, indices in
//! `(x, y, z)` order. Voxels come out sorted by `(batch, x, y, z)`; points inside a voxel
//! are taken in their input order, so every output is independent of the thread count.
//!
//! One call makes four passes over the data, each parallel over chunks:
//! 1. per point: the voxel key, packed with the point index, kept only for points inside
//!    the grid (and counted by the radix sort's first digit on the way);
//! 2. a stable LSD radix sort of those packed values on the key bits the grid needs;
//! 3. per chunk of the sorted values: how many voxels start there (with a voxel cap, two
//!    more light passes find the cap's first-point threshold and the kept voxels);
//! 4. per chunk: the voxels' rows of every output, written once each, in order, and the
//!    voxel of every point inside (points outside got theirs in pass 1).
//!
//! [`Voxelizer`] keeps every buffer of a call (its scratch and, through
//! [`Voxelizer::run_into`], the outputs) for the next one.

use std::mem::MaybeUninit;

use rayon::prelude::*;

use crate::error::{require_batch_ids, require_finite, require_rows, KernelError, Result};
use crate::output::{reuse_slots, SharedMut};
use crate::par;
use crate::sort::{chunk_len, radix_sort_chunks, scratch_len, sort_keys, Digits, Sorted, SKIP};

/// Rows of points whose voxel indices are computed together, so that the compiler
/// vectorises the divisions and comparisons.
const BLOCK: usize = 64;

/// A regular voxel grid over an axis-aligned range.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VoxelGrid {
    pub lo: [f64; 3],
    pub voxel_size: [f64; 3],
    /// Number of voxels per axis, `round((hi - lo) / voxel_size)`.
    pub dims: [u64; 3],
    /// The same in the forms the per-point index needs (f32 arithmetic, f64 bounds).
    lo32: [f32; 3],
    size32: [f32; 3],
    dims64: [f64; 3],
}

impl VoxelGrid {
    /// `pc_range` is `[x_lo, y_lo, z_lo, x_hi, y_hi, z_hi]`.
    pub fn new(voxel_size: [f64; 3], pc_range: [f64; 6]) -> Result<Self> {
        if voxel_size.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
            return Err(KernelError::invalid(
                "voxel_size",
                format!("every entry must be finite and > 0, got {voxel_size:?}"),
            ));
        }
        if pc_range.iter().any(|v| !v.is_finite()) {
            return Err(KernelError::invalid(
                "pc_range",
                format!("every entry must be finite, got {pc_range:?}"),
            ));
        }
        let mut dims = [0u64; 3];
        for a in 0..3 {
            let extent = pc_range[a + 3] - pc_range[a];
            if extent <= 0.0 {
                return Err(KernelError::invalid(
                    "pc_range",
                    format!(
                        "axis {a}: upper bound {} must exceed lower bound {}",
                        pc_range[a + 3],
                        pc_range[a]
                    ),
                ));
            }
            let n = (extent / voxel_size[a]).round();
            if n < 1.0 {
                return Err(KernelError::invalid(
                    "voxel_size",
                    format!(
                        "axis {a}: voxel size {} exceeds the range extent {extent}",
                        voxel_size[a]
                    ),
                ));
            }
            // Indices stay exact in f32 arithmetic below 2^24.
            if n > (1u64 << 24) as f64 {
                return Err(KernelError::too_large(
                    "voxel_size",
                    format!("axis {a}: {n} voxels per axis exceeds 2^24"),
                ));
            }
            dims[a] = n as u64;
        }
        // Keys of (batch, x, y, z) are u64: keep a wide margin for the batch factor.
        if dims[0]
            .checked_mul(dims[1])
            .and_then(|v| v.checked_mul(dims[2]))
            .is_none_or(|cells| cells >= 1 << 62)
        {
            return Err(KernelError::too_large(
                "voxel_size",
                format!("a grid of {dims:?} voxels has more than 2^62 cells"),
            ));
        }
        Ok(Self {
            lo: [pc_range[0], pc_range[1], pc_range[2]],
            voxel_size,
            dims,
            lo32: [pc_range[0] as f32, pc_range[1] as f32, pc_range[2] as f32],
            size32: voxel_size.map(|v| v as f32),
            dims64: dims.map(|d| d as f64),
        })
    }

    /// Voxel index of a point, or `None` outside the grid. Computed as
    /// `floor((p − lo) / vs)` in f32, as the field's voxelizers (mmcv, spconv) do, so that
    /// the same points land in the same voxels; a point on a face goes to the voxel above.
    #[inline]
    pub fn index_of(&self, p: &[f32]) -> Option<[u64; 3]> {
        let mut out = [0u64; 3];
        let mut inside = true;
        for a in 0..3 {
            let f = ((p[a] - self.lo32[a]) / self.size32[a]).floor();
            inside &= f >= 0.0 && (f as f64) < self.dims64[a];
            // Signed conversion is one instruction; the value is checked above.
            out[a] = f as i64 as u64;
        }
        inside.then_some(out)
    }

    /// Voxel indices of the up to [`BLOCK`] rows of `rows` (`f` columns each), and which
    /// rows are inside the grid: [`Self::index_of`]'s arithmetic, arranged by column.
    /// Non-finite coordinates come out as outside.
    #[inline(always)]
    fn block_indices(&self, rows: &[f32], f: usize) -> ([[i32; BLOCK]; 3], [bool; BLOCK]) {
        let mut idx = [[0i32; BLOCK]; 3];
        let mut inside = [true; BLOCK];
        let mut cols = [[0f32; BLOCK]; 3];
        for (j, row) in rows.chunks_exact(f).enumerate() {
            cols[0][j] = row[0];
            cols[1][j] = row[1];
            cols[2][j] = row[2];
        }
        for a in 0..3 {
            let (lo, size, dim) = (self.lo32[a], self.size32[a], self.dims64[a] as f32);
            for j in 0..BLOCK {
                let f = ((cols[a][j] - lo) / size).floor();
                inside[j] &= f >= 0.0 && f < dim;
                // Clamped into [0, dim) first (NaN becomes 0), so the unchecked conversion
                // (one vector instruction) is exact; outside points are masked anyway.
                let clamped = f.max(0.0).min(dim - 1.0);
                // SAFETY: `clamped` is finite and within [0, 2^24).
                idx[a][j] = unsafe { clamped.to_int_unchecked::<i32>() };
            }
        }
        (idx, inside)
    }

    /// The `(batch, x, y, z)` key of the voxel with indices `idx` in batch `b`.
    #[inline(always)]
    fn key(&self, b: u64, idx: [i32; 3]) -> u64 {
        let [_, dy, dz] = self.dims;
        let [x, y, z] = idx.map(|v| v as u64);
        b * self.num_cells() + (x * dy + y) * dz + z
    }

    /// The `(batch, x, y, z)` key of every point, [`SKIP`] outside the grid.
    pub fn keys(&self, points: &[f32], num_features: usize, batch: Option<&[i64]>) -> Vec<u64> {
        let f = num_features;
        let n = points.len() / f;
        let mut keys = vec![0u64; n];
        keys.par_chunks_mut(BLOCK)
            .zip(points.par_chunks(BLOCK * f))
            .enumerate()
            .with_min_len(par::min_len(n, 16))
            .for_each(|(blk, (out, rows))| {
                let (idx, inside) = self.block_indices(rows, f);
                for (j, k) in out.iter_mut().enumerate() {
                    let i = blk * BLOCK + j;
                    *k = if inside[j] {
                        let b = batch.map_or(0, |b| b[i] as u64);
                        self.key(b, [idx[0][j], idx[1][j], idx[2][j]])
                    } else {
                        SKIP
                    };
                }
            });
        keys
    }

    /// [`Self::index_of`] for a point known to be inside the grid (no range checks).
    #[inline]
    fn index_of_inside(&self, p: &[f32]) -> [u64; 3] {
        std::array::from_fn(|a| {
            let f = ((p[a] - self.lo32[a]) / self.size32[a]).floor();
            let clamped = f.max(0.0).min(self.dims64[a] as f32 - 1.0);
            // SAFETY: finite and within [0, 2^24).
            unsafe { clamped.to_int_unchecked::<i32>() as u64 }
        })
    }

    pub fn num_cells(&self) -> u64 {
        self.dims[0] * self.dims[1] * self.dims[2]
    }
}

/// Caps of the hard (padded) mode, as in the field's `HardSimpleVFE` input.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct VoxelizeOptions {
    /// Keep at most this many points per voxel (the first ones in input order) and
    /// produce the padded `(M, max_points, F)` array.
    pub max_points_per_voxel: Option<usize>,
    /// Keep at most this many voxels: those whose first point comes earliest.
    pub max_voxels: Option<usize>,
    /// Also compute the per-voxel maximum of every feature.
    pub with_max: bool,
}

/// Result of [`voxelize`]. `M` voxels, `N` points, `F` features.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Voxels {
    pub num_features: usize,
    /// `(N,)` voxel of each point, −1 outside the range or dropped by a cap.
    pub point_voxel: Vec<i64>,
    /// `(M, 3)` voxel indices `(x, y, z)`.
    pub coords: Vec<i32>,
    /// `(M,)` batch id of each voxel.
    pub batch: Vec<i32>,
    /// `(M,)` number of (kept) points per voxel.
    pub counts: Vec<i32>,
    /// `(M, F)` mean of the kept points' features.
    pub mean: Vec<f32>,
    /// `(M, F)` maximum of the kept points' features, when requested.
    pub max: Option<Vec<f32>>,
    /// `(M, max_points, F)` kept points, zero padded, in hard mode.
    pub padded: Option<Vec<f32>>,
}

/// Groups `points` (`(N, F)` row-major, xyz first) into voxels of `grid`; `batch`
/// optionally gives a non-negative batch id per point. The one-shot form of
/// [`Voxelizer`], with the same result.
pub fn voxelize(
    points: &[f32],
    num_features: usize,
    grid: &VoxelGrid,
    batch: Option<&[i64]>,
    options: &VoxelizeOptions,
) -> Result<Voxels> {
    Voxelizer::new(*grid, *options)?.run(points, num_features, batch)
}

/// Voxelization of one grid and one set of options, keeping its buffers between calls:
/// the sort's scratch here, the outputs in the [`Voxels`] passed to [`Self::run_into`]
/// (the field's `PointToVoxel` keeps both too). A call whose buffers are big enough
/// allocates nothing and touches no fresh page. Results equal [`voxelize`]'s exactly.
#[derive(Debug, Clone)]
pub struct Voxelizer {
    grid: VoxelGrid,
    options: VoxelizeOptions,
    scratch: Scratch,
}

/// The buffers of one call that are not outputs.
#[derive(Debug, Clone, Default)]
struct Scratch {
    /// Packed `(key << 32) | point` values: per chunk of points at first, then all the
    /// points inside the grid in sorted order.
    packed: Vec<u64>,
    /// The radix sort's other buffer.
    spare: Vec<u64>,
    /// Per chunk of points: first-digit histogram and number of points inside.
    hist: Vec<u32>,
    kept: Vec<usize>,
    /// With a voxel cap: 1 at the first point of every voxel, 0 elsewhere (`(N,)`).
    firsts: Vec<u8>,
}

impl Voxelizer {
    pub fn new(grid: VoxelGrid, options: VoxelizeOptions) -> Result<Self> {
        if options.max_points_per_voxel == Some(0) {
            return Err(KernelError::invalid("max_points", "must be >= 1"));
        }
        if options.max_voxels == Some(0) {
            return Err(KernelError::invalid("max_voxels", "must be >= 1"));
        }
        Ok(Self {
            grid,
            options,
            scratch: Scratch::default(),
        })
    }

    pub fn grid(&self) -> &VoxelGrid {
        &self.grid
    }

    pub fn options(&self) -> &VoxelizeOptions {
        &self.options
    }

    /// Voxelizes into fresh outputs.
    pub fn run(
        &mut self,
        points: &[f32],
        num_features: usize,
        batch: Option<&[i64]>,
    ) -> Result<Voxels> {
        let mut out = Voxels::default();
        self.run_into(points, num_features, batch, &mut out)?;
        Ok(out)
    }

    /// Voxelizes `points` (`(N, F)` row-major, xyz first; `batch` an optional
    /// non-negative id per point) into `out`, whose vectors are reused: their contents
    /// are replaced, and their allocations kept when big enough. On error `out` is left
    /// valid but unspecified.
    pub fn run_into(
        &mut self,
        points: &[f32],
        num_features: usize,
        batch: Option<&[i64]>,
        out: &mut Voxels,
    ) -> Result<()> {
        let f = num_features;
        if f < 3 {
            return Err(KernelError::invalid(
                "points",
                format!("need at least 3 columns (x, y, z), got {f}"),
            ));
        }
        let n = require_rows("points", points.len(), f)?;
        if n >= u32::MAX as usize {
            return Err(KernelError::too_large(
                "points",
                format!("{n} points exceeds 2^32 - 1"),
            ));
        }
        // Non-finite points are reported before anything about the other arguments.
        let after_points = |e: KernelError| require_finite("points", points).and(Err(e));
        let num_batches = match batch {
            None => 1,
            Some(b) => batch_count(b, n).or_else(after_points)?,
        };
        let key_bound = self
            .grid
            .num_cells()
            .checked_mul(num_batches)
            .filter(|&kb| kb < SKIP)
            .ok_or_else(|| {
                KernelError::too_large("pc_range", "batch × grid cells overflows 64-bit keys")
            })
            .or_else(after_points)?;
        par::in_pool(|| self.run_checked(points, f, batch, key_bound, out))
    }

    fn run_checked(
        &mut self,
        points: &[f32],
        f: usize,
        batch: Option<&[i64]>,
        key_bound: u64,
        out: &mut Voxels,
    ) -> Result<()> {
        let n = points.len() / f;
        let grid = &self.grid;
        let sc = &mut self.scratch;
        let capped = self.options.max_voxels.is_some();
        if capped {
            sc.firsts.clear();
            sc.firsts.resize(n, 0);
        }
        let point_voxel = reuse_slots(&mut out.point_voxel, n);
        // Passes 1 and 2: the points inside, sorted by (key, index) into `sc.packed`.
        if key_bound < u32::MAX as u64 {
            group_narrow(grid, sc, points, f, batch, key_bound, point_voxel)?;
        } else {
            group_wide(grid, sc, points, f, batch, key_bound, point_voxel)?;
        }
        let pv = SharedMut(point_voxel.as_mut_ptr() as *mut i64);
        let sorted = &sc.packed[..];
        let n_in = sorted.len();
        let threads = rayon::current_num_threads().max(1);
        let pchunk = (1usize << 14).max(n_in.div_ceil(4 * threads));
        let pchunks = n_in.div_ceil(pchunk);

        // Pass 3: voxels starting in each chunk (a voxel belongs to the chunk of its first
        // sorted position), and with a cap the flag at each voxel's first point.
        let flags = capped.then_some(SharedMut(sc.firsts.as_mut_ptr()));
        let mut starts: Vec<usize> = Vec::with_capacity(pchunks);
        (0..pchunks)
            .into_par_iter()
            .map(|c| {
                let (lo, hi) = (c * pchunk, ((c + 1) * pchunk).min(n_in));
                let mut count = 0;
                for p in lo..hi {
                    if p == 0 || sorted[p] >> 32 != sorted[p - 1] >> 32 {
                        count += 1;
                        if let Some(fl) = flags {
                            // SAFETY: a point is the first of at most one voxel.
                            unsafe { fl.write(sorted[p] as u32 as usize, 1) };
                        }
                    }
                }
                count
            })
            .collect_into_vec(&mut starts);
        let all_voxels: usize = starts.iter().sum();

        // Voxel cap: keep the voxels whose first point is among the `cap` earliest.
        let (threshold, rows) = match self.options.max_voxels {
            Some(cap) if cap < all_voxels => {
                let t = nth_set(&sc.firsts, cap);
                let mut rows = Vec::with_capacity(pchunks);
                (0..pchunks)
                    .into_par_iter()
                    .map(|c| {
                        let (lo, hi) = (c * pchunk, ((c + 1) * pchunk).min(n_in));
                        (lo..hi)
                            .filter(|&p| {
                                (p == 0 || sorted[p] >> 32 != sorted[p - 1] >> 32)
                                    && sorted[p] as u32 as usize <= t
                            })
                            .count()
                    })
                    .collect_into_vec(&mut rows);
                (t, rows)
            }
            _ => (usize::MAX, starts),
        };
        let m: usize = rows.iter().sum();
        let width = self.options.max_points_per_voxel.map_or(0, |p| p * f);

        let mut max_buf = if self.options.with_max {
            Some(out.max.take().unwrap_or_default())
        } else {
            None
        };
        let mut pad_buf = if width > 0 {
            Some(out.padded.take().unwrap_or_default())
        } else {
            None
        };
        out.max = None;
        out.padded = None;
        {
            let mut rest = RowsOut {
                coords: reuse_slots(&mut out.coords, m * 3),
                batch: reuse_slots(&mut out.batch, m),
                counts: reuse_slots(&mut out.counts, m),
                mean: reuse_slots(&mut out.mean, m * f),
                max: max_buf.as_mut().map(|v| reuse_slots(v, m * f)),
                padded: pad_buf.as_mut().map(|v| reuse_slots(v, m * width)),
            };
            let mut parts = Vec::with_capacity(pchunks);
            let mut row0 = 0;
            for (c, &r) in rows.iter().enumerate() {
                parts.push((c, row0, rest.split_off(r, f, width)));
                row0 += r;
            }
            // Pass 4: every voxel's rows, and `point_voxel` of every point inside.
            let ctx = Reduce {
                grid,
                points,
                f,
                batch,
                sorted,
                pchunk,
                threshold,
                cap: self.options.max_points_per_voxel.unwrap_or(usize::MAX),
                width,
                with_max: self.options.with_max,
                pv,
            };
            parts.into_par_iter().for_each(|(c, row0, rows)| match f {
                3 => ctx.chunk::<Fixed<3>>(c, row0, rows),
                4 => ctx.chunk::<Fixed<4>>(c, row0, rows),
                5 => ctx.chunk::<Fixed<5>>(c, row0, rows),
                6 => ctx.chunk::<Fixed<6>>(c, row0, rows),
                _ => ctx.chunk::<Dynamic>(c, row0, rows),
            });
        }
        // SAFETY: passes 1 and 4 wrote every point's slot (outside points in the first,
        // the others in the second), and every chunk asserted that it wrote all its rows.
        unsafe {
            out.point_voxel.set_len(n);
            out.coords.set_len(m * 3);
            out.batch.set_len(m);
            out.counts.set_len(m);
            out.mean.set_len(m * f);
            if let Some(v) = max_buf.as_mut() {
                v.set_len(m * f);
            }
            if let Some(v) = pad_buf.as_mut() {
                v.set_len(m * width);
            }
        }
        out.max = max_buf;
        out.padded = pad_buf;
        out.num_features = f;
        Ok(())
    }
}

/// Number of batch elements (max id + 1, at least 1) of valid ids.
fn batch_count(b: &[i64], n: usize) -> Result<u64> {
    Ok(require_batch_ids("batch", b, n)?.max(0) as u64 + 1)
}

/// Passes 1 and 2 for keys below 2^32 (every grid without a large batch): one pass packs
/// the points inside as `(key << 32) | index`, each chunk at the start of its own range,
/// writes −1 for the points outside, checks finiteness and counts the first radix digit;
/// the radix sort then runs on the key bits the grid needs, over the points inside only.
fn group_narrow(
    grid: &VoxelGrid,
    sc: &mut Scratch,
    points: &[f32],
    f: usize,
    batch: Option<&[i64]>,
    key_bound: u64,
    point_voxel: &mut [MaybeUninit<i64>],
) -> Result<()> {
    let n = points.len() / f;
    let chunk = chunk_len(n);
    let chunks = n.div_ceil(chunk);
    let digits = Digits::for_bound(key_bound);
    let buckets = digits.buckets();
    scratch_len(&mut sc.packed, n);
    sc.hist.clear();
    sc.hist.resize(chunks * buckets, 0);
    sc.kept.clear();
    sc.kept.resize(chunks, 0);
    let mut finite = vec![true; chunks];
    points
        .par_chunks(chunk * f)
        .zip(sc.packed.par_chunks_mut(chunk))
        .zip(point_voxel.par_chunks_mut(chunk))
        .zip(sc.hist.par_chunks_mut(buckets))
        .zip(sc.kept.par_iter_mut().zip(finite.par_iter_mut()))
        .enumerate()
        .for_each(|(ci, ((((rows, packed), pv), h), (kept, ok)))| {
            let mut w = 0;
            for (bi, block) in rows.chunks(BLOCK * f).enumerate() {
                // Branch-free, so it vectorises; a NaN row is outside below anyway.
                *ok &= block.iter().fold(true, |acc, v| acc & v.is_finite());
                let (idx, inside) = grid.block_indices(block, f);
                for j in 0..block.len() / f {
                    let local = bi * BLOCK + j;
                    if inside[j] {
                        let i = ci * chunk + local;
                        let b = batch.map_or(0, |b| b[i] as u64);
                        let v = (grid.key(b, [idx[0][j], idx[1][j], idx[2][j]]) << 32) | i as u64;
                        packed[w] = v;
                        h[digits.first(v)] += 1;
                        w += 1;
                    } else {
                        pv[local].write(-1);
                    }
                }
            }
            *kept = w;
        });
    if finite.contains(&false) {
        require_finite("points", points)?;
    }
    radix_sort_chunks(
        &mut sc.packed,
        &mut sc.spare,
        chunk,
        &sc.kept,
        &sc.hist,
        digits,
    );
    Ok(())
}

/// Passes 1 and 2 for keys of 32 bits or more (a large batch): a comparison sort of the
/// keys, each replaced by its rank among the distinct keys so that it fits 32 bits.
fn group_wide(
    grid: &VoxelGrid,
    sc: &mut Scratch,
    points: &[f32],
    f: usize,
    batch: Option<&[i64]>,
    key_bound: u64,
    point_voxel: &mut [MaybeUninit<i64>],
) -> Result<()> {
    require_finite("points", points)?;
    let keys = grid.keys(points, f, batch);
    keys.par_chunks(1 << 14)
        .zip(point_voxel.par_chunks_mut(1 << 14))
        .with_min_len(par::min_len(keys.len(), 1))
        .for_each(|(k, pv)| {
            for (k, pv) in k.iter().zip(pv) {
                if *k == SKIP {
                    pv.write(-1);
                }
            }
        });
    let Sorted {
        order,
        keys: sorted,
    } = sort_keys(&keys, key_bound);
    sc.packed.clear();
    let mut rank = 0u64;
    sc.packed.extend((0..order.len()).map(|pos| {
        if pos > 0 && sorted[pos] != sorted[pos - 1] {
            rank += 1;
        }
        (rank << 32) | order[pos] as u64
    }));
    Ok(())
}

/// The index of the `nth` (from 1) nonzero byte of `flags`, which has at least `nth`.
fn nth_set(flags: &[u8], nth: usize) -> usize {
    const CHUNK: usize = 1 << 16;
    let mut counts = Vec::new();
    flags
        .par_chunks(CHUNK)
        .with_min_len(par::min_len(flags.len(), 1))
        .map(|c| c.iter().filter(|&&b| b != 0).count())
        .collect_into_vec(&mut counts);
    let mut before = 0;
    for (ci, &k) in counts.iter().enumerate() {
        if before + k >= nth {
            let mut need = nth - before;
            for (j, &b) in flags[ci * CHUNK..].iter().enumerate() {
                if b != 0 {
                    need -= 1;
                    if need == 0 {
                        return ci * CHUNK + j;
                    }
                }
            }
        }
        before += k;
    }
    unreachable!("nth_set: fewer than {nth} flags")
}

/// The output rows of a run of voxels, not yet written.
struct RowsOut<'a> {
    coords: &'a mut [MaybeUninit<i32>],
    batch: &'a mut [MaybeUninit<i32>],
    counts: &'a mut [MaybeUninit<i32>],
    mean: &'a mut [MaybeUninit<f32>],
    max: Option<&'a mut [MaybeUninit<f32>]>,
    padded: Option<&'a mut [MaybeUninit<f32>]>,
}

impl<'a> RowsOut<'a> {
    /// The first `rows` rows, leaving the rest in `self`.
    fn split_off(&mut self, rows: usize, f: usize, width: usize) -> RowsOut<'a> {
        fn head<'a, T>(rest: &mut &'a mut [T], len: usize) -> &'a mut [T] {
            let (h, t) = std::mem::take(rest).split_at_mut(len);
            *rest = t;
            h
        }
        RowsOut {
            coords: head(&mut self.coords, rows * 3),
            batch: head(&mut self.batch, rows),
            counts: head(&mut self.counts, rows),
            mean: head(&mut self.mean, rows * f),
            max: self.max.as_mut().map(|r| head(r, rows * f)),
            padded: self.padded.as_mut().map(|r| head(r, rows * width)),
        }
    }
}

/// Per-voxel sums (f64, in member order) and maxima of the features.
trait Accumulator {
    fn new(f: usize) -> Self;
    fn clear(&mut self);
    fn add(&mut self, p: &[f32]);
    fn add_max(&mut self, p: &[f32]);
    fn mean_into(&self, n: usize, out: &mut [MaybeUninit<f32>]);
    fn max_into(&self, out: &mut [MaybeUninit<f32>]);
}

/// The common feature counts, with the accumulators in registers.
struct Fixed<const F: usize> {
    sum: [f64; F],
    max: [f32; F],
}

impl<const F: usize> Accumulator for Fixed<F> {
    fn new(_: usize) -> Self {
        Self {
            sum: [0.0; F],
            max: [f32::NEG_INFINITY; F],
        }
    }
    #[inline(always)]
    fn clear(&mut self) {
        *self = Self::new(F);
    }
    #[inline(always)]
    fn add(&mut self, p: &[f32]) {
        for (s, &v) in self.sum.iter_mut().zip(&p[..F]) {
            *s += v as f64;
        }
    }
    #[inline(always)]
    fn add_max(&mut self, p: &[f32]) {
        for (m, &v) in self.max.iter_mut().zip(&p[..F]) {
            *m = m.max(v);
        }
    }
    #[inline(always)]
    fn mean_into(&self, n: usize, out: &mut [MaybeUninit<f32>]) {
        for (o, &s) in out[..F].iter_mut().zip(&self.sum) {
            o.write((s / n as f64) as f32);
        }
    }
    #[inline(always)]
    fn max_into(&self, out: &mut [MaybeUninit<f32>]) {
        for (o, &m) in out[..F].iter_mut().zip(&self.max) {
            o.write(m);
        }
    }
}

/// Any number of features.
struct Dynamic {
    sum: Vec<f64>,
    max: Vec<f32>,
}

impl Accumulator for Dynamic {
    fn new(f: usize) -> Self {
        Self {
            sum: vec![0.0; f],
            max: vec![f32::NEG_INFINITY; f],
        }
    }
    fn clear(&mut self) {
        self.sum.fill(0.0);
        self.max.fill(f32::NEG_INFINITY);
    }
    fn add(&mut self, p: &[f32]) {
        for (s, &v) in self.sum.iter_mut().zip(p) {
            *s += v as f64;
        }
    }
    fn add_max(&mut self, p: &[f32]) {
        for (m, &v) in self.max.iter_mut().zip(p) {
            *m = m.max(v);
        }
    }
    fn mean_into(&self, n: usize, out: &mut [MaybeUninit<f32>]) {
        for (o, &s) in out.iter_mut().zip(&self.sum) {
            o.write((s / n as f64) as f32);
        }
    }
    fn max_into(&self, out: &mut [MaybeUninit<f32>]) {
        for (o, &m) in out.iter_mut().zip(&self.max) {
            o.write(m);
        }
    }
}

/// How far ahead (in sorted positions) pass 4 asks for the points it will read.
const PREFETCH_AHEAD: usize = 16;

/// A hint that `p` is about to be accessed (a no-op off x86-64).
#[inline(always)]
fn prefetch<T>(p: *const T) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        // SAFETY: a prefetch never faults and has no visible effect, whatever the address.
        unsafe { _mm_prefetch::<_MM_HINT_T0>(p as *const i8) }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

/// What pass 4 reads, shared by its chunks.
struct Reduce<'a> {
    grid: &'a VoxelGrid,
    points: &'a [f32],
    f: usize,
    batch: Option<&'a [i64]>,
    /// The points inside, `(key << 32) | index` in sorted order.
    sorted: &'a [u64],
    pchunk: usize,
    /// Voxels whose first point index exceeds this are dropped.
    threshold: usize,
    /// Points kept per voxel.
    cap: usize,
    /// Slots per padded row (`max_points × F`), 0 without padding.
    width: usize,
    with_max: bool,
    pv: SharedMut<i64>,
}

impl Reduce<'_> {
    /// Writes the rows of the voxels that start in sorted chunk `c` (rows `row0..`), and
    /// `point_voxel` of all their points. Points are read in sorted order, which is
    /// random in memory for points in random order: they are prefetched ahead.
    fn chunk<A: Accumulator>(&self, c: usize, row0: usize, mut out: RowsOut<'_>) {
        let (f, w, sorted) = (self.f, self.width, self.sorted);
        let n_in = sorted.len();
        let (lo, hi) = (c * self.pchunk, ((c + 1) * self.pchunk).min(n_in));
        let key = |p: usize| sorted[p] >> 32;
        let point = |v: u64| v as u32 as usize;
        let mut acc = A::new(f);
        let mut p = lo;
        if lo > 0 {
            // The voxel running into this chunk belongs to the previous one.
            let prev = key(lo - 1);
            while p < hi && key(p) == prev {
                p += 1;
            }
        }
        let mut r = 0;
        while p < hi {
            let s = p;
            let k = key(s);
            let mut e = s + 1;
            while e < n_in && key(e) == k {
                e += 1;
            }
            p = e;
            let first = point(sorted[s]);
            if first > self.threshold {
                for &v in &sorted[s..e] {
                    // SAFETY: each point is in one voxel, handled by one chunk.
                    unsafe { self.pv.write(point(v), -1) };
                }
                continue;
            }
            let kept = (e - s).min(self.cap);
            let row = (row0 + r) as i64;
            acc.clear();
            let mut pad = out
                .padded
                .as_deref_mut()
                .map(|pd| &mut pd[r * w..(r + 1) * w]);
            for (slot, pos) in (s..s + kept).enumerate() {
                if let Some(&ahead) = sorted.get(pos + PREFETCH_AHEAD) {
                    let i = point(ahead);
                    prefetch(self.points[i * f..].as_ptr());
                    prefetch(self.pv.0.wrapping_add(i));
                }
                let i = point(sorted[pos]);
                let pt = &self.points[i * f..(i + 1) * f];
                acc.add(pt);
                if self.with_max {
                    acc.add_max(pt);
                }
                // SAFETY: as above.
                unsafe { self.pv.write(i, row) };
                if let Some(pad) = pad.as_deref_mut() {
                    for (o, &v) in pad[slot * f..(slot + 1) * f].iter_mut().zip(pt) {
                        o.write(v);
                    }
                }
            }
            for &v in &sorted[s + kept..e] {
                // SAFETY: as above.
                unsafe { self.pv.write(point(v), -1) };
            }
            if let Some(pad) = pad {
                for o in &mut pad[kept * f..] {
                    o.write(0.0);
                }
            }
            // Decoded from the first point rather than by dividing the key.
            let [x, y, z] = self
                .grid
                .index_of_inside(&self.points[first * f..first * f + 3]);
            out.coords[r * 3].write(x as i32);
            out.coords[r * 3 + 1].write(y as i32);
            out.coords[r * 3 + 2].write(z as i32);
            out.batch[r].write(self.batch.map_or(0, |b| b[first] as i32));
            out.counts[r].write(kept as i32);
            acc.mean_into(kept, &mut out.mean[r * f..(r + 1) * f]);
            if let Some(mx) = out.max.as_deref_mut() {
                acc.max_into(&mut mx[r * f..(r + 1) * f]);
            }
            r += 1;
        }
        // Pass 3 counted the same voxels; the outputs' lengths rely on it.
        assert_eq!(r, out.counts.len(), "voxelize: chunk {c} row count");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Per-point loop with a BTreeMap: the obvious implementation.
    fn naive(
        points: &[f32],
        f: usize,
        grid: &VoxelGrid,
        cap: usize,
    ) -> Vec<([i32; 3], Vec<usize>)> {
        let mut map: std::collections::BTreeMap<[u64; 3], Vec<usize>> = Default::default();
        for i in 0..points.len() / f {
            if let Some(idx) = grid.index_of(&points[i * f..i * f + 3]) {
                let e = map.entry(idx).or_default();
                if e.len() < cap {
                    e.push(i);
                }
            }
        }
        map.into_iter()
            .map(|(k, v)| ([k[0] as i32, k[1] as i32, k[2] as i32], v))
            .collect()
    }

    fn lcg_points(n: usize, f: usize, seed: u64) -> Vec<f32> {
        let mut s = seed;
        (0..n * f)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 12.0 - 6.0
            })
            .collect()
    }

    #[test]
    fn dynamic_and_hard_match_naive_grouping() {
        let grid = VoxelGrid::new([0.5, 0.5, 0.25], [-5.0, -5.0, -2.0, 5.0, 5.0, 2.0]).unwrap();
        assert_eq!(grid.dims, [20, 20, 16]);
        let f = 4;
        let pts = lcg_points(20_000, f, 7);
        for cap in [usize::MAX, 3] {
            let opts = VoxelizeOptions {
                max_points_per_voxel: (cap != usize::MAX).then_some(cap),
                max_voxels: None,
                with_max: true,
            };
            let vox = voxelize(&pts, f, &grid, None, &opts).unwrap();
            let expect = naive(&pts, f, &grid, cap);
            assert_eq!(vox.counts.len(), expect.len());
            for (v, (c, members)) in expect.iter().enumerate() {
                assert_eq!(&vox.coords[v * 3..v * 3 + 3], c);
                assert_eq!(vox.counts[v] as usize, members.len());
                for j in 0..f {
                    let s: f64 = members.iter().map(|&i| pts[i * f + j] as f64).sum();
                    assert_eq!(vox.mean[v * f + j], (s / members.len() as f64) as f32);
                }
                for &i in members {
                    assert_eq!(vox.point_voxel[i], v as i64);
                }
            }
            let inside: usize = expect.iter().map(|e| e.1.len()).sum();
            assert_eq!(vox.point_voxel.iter().filter(|&&v| v >= 0).count(), inside);
        }
    }

    #[test]
    fn voxel_cap_keeps_earliest_voxels() {
        let grid = VoxelGrid::new([1.0; 3], [0.0, 0.0, 0.0, 4.0, 4.0, 4.0]).unwrap();
        // Voxels first seen in the order (3,3,3), (0,0,0), (1,1,1).
        let pts = [
            3.5f32, 3.5, 3.5, 0.5, 0.5, 0.5, 1.5, 1.5, 1.5, 0.2, 0.2, 0.2,
        ];
        let opts = VoxelizeOptions {
            max_points_per_voxel: Some(4),
            max_voxels: Some(2),
            with_max: false,
        };
        let vox = voxelize(&pts, 3, &grid, None, &opts).unwrap();
        assert_eq!(vox.coords, vec![0, 0, 0, 3, 3, 3]);
        assert_eq!(vox.point_voxel, vec![1, 0, -1, 0]);
        assert_eq!(vox.counts, vec![2, 1]);
    }

    #[test]
    fn face_points_go_to_the_upper_voxel_and_bad_input_is_named() {
        let grid = VoxelGrid::new([0.2; 3], [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]).unwrap();
        assert_eq!(grid.dims, [512, 512, 40]);
        assert_eq!(grid.index_of(&[-51.2, -51.2, -5.0]), Some([0, 0, 0]));
        assert_eq!(grid.index_of(&[51.2, 0.0, 0.0]), None);
        let quarter = VoxelGrid::new([0.25, 0.5, 1.0], [-4.0, -4.0, -2.0, 4.0, 4.0, 2.0]).unwrap();
        assert_eq!(quarter.index_of(&[-3.75, 0.5, 1.0]), Some([1, 9, 3]));
        assert_eq!(quarter.index_of(&[-4.0, 3.5, -2.0]), Some([0, 15, 0]));
        let err = voxelize(
            &[f32::NAN, 0.0, 0.0],
            3,
            &grid,
            None,
            &VoxelizeOptions::default(),
        )
        .unwrap_err();
        assert_eq!(err.argument(), "points");
        assert_eq!(
            VoxelGrid::new([0.0, 1.0, 1.0], [0.0; 6])
                .unwrap_err()
                .argument(),
            "voxel_size"
        );
        assert_eq!(
            VoxelGrid::new([1.0; 3], [0.0, 0.0, 0.0, -1.0, 1.0, 1.0])
                .unwrap_err()
                .argument(),
            "pc_range"
        );
    }

    /// The obvious grouping with batch ids and both caps: a BTreeMap over
    /// `(batch, x, y, z)`, voxels kept by the order of their first point.
    fn naive_batched(
        points: &[f32],
        f: usize,
        grid: &VoxelGrid,
        batch: Option<&[i64]>,
        opts: &VoxelizeOptions,
    ) -> Voxels {
        let cap = opts.max_points_per_voxel.unwrap_or(usize::MAX);
        let n = points.len() / f;
        let mut map: std::collections::BTreeMap<(i64, [u64; 3]), Vec<usize>> = Default::default();
        for i in 0..n {
            if let Some(idx) = grid.index_of(&points[i * f..i * f + 3]) {
                map.entry((batch.map_or(0, |b| b[i]), idx))
                    .or_default()
                    .push(i);
            }
        }
        let mut firsts: Vec<usize> = map.values().map(|m| m[0]).collect();
        firsts.sort_unstable();
        let limit = opts.max_voxels.map_or(usize::MAX, |c| {
            firsts
                .get(c.saturating_sub(1))
                .copied()
                .unwrap_or(usize::MAX)
        });
        let mut out = Voxels {
            num_features: f,
            point_voxel: vec![-1; n],
            max: opts.with_max.then(Vec::new),
            padded: opts.max_points_per_voxel.map(|_| Vec::new()),
            ..Voxels::default()
        };
        for ((b, idx), members) in map {
            if members[0] > limit {
                continue;
            }
            let kept = &members[..members.len().min(cap)];
            let v = out.counts.len() as i64;
            out.coords.extend(idx.map(|c| c as i32));
            out.batch.push(b as i32);
            out.counts.push(kept.len() as i32);
            for j in 0..f {
                let s: f64 = kept.iter().map(|&i| points[i * f + j] as f64).sum();
                out.mean.push((s / kept.len() as f64) as f32);
                if let Some(mx) = out.max.as_mut() {
                    mx.push(
                        kept.iter()
                            .map(|&i| points[i * f + j])
                            .fold(f32::NEG_INFINITY, f32::max),
                    );
                }
            }
            if let (Some(pad), Some(mp)) = (out.padded.as_mut(), opts.max_points_per_voxel) {
                for slot in 0..mp {
                    match kept.get(slot) {
                        Some(&i) => pad.extend_from_slice(&points[i * f..(i + 1) * f]),
                        None => pad.extend(std::iter::repeat_n(0.0, f)),
                    }
                }
            }
            for &i in kept {
                out.point_voxel[i] = v;
            }
        }
        out
    }

    fn all_options() -> Vec<VoxelizeOptions> {
        let mut v = vec![];
        for max_points in [None, Some(1), Some(3)] {
            for max_voxels in [None, Some(1), Some(40), Some(1 << 30)] {
                v.push(VoxelizeOptions {
                    max_points_per_voxel: max_points,
                    max_voxels,
                    with_max: max_voxels.is_none(),
                });
            }
        }
        v
    }

    #[test]
    fn every_mode_matches_naive_with_batches_and_feature_counts() {
        let grid = VoxelGrid::new([0.5, 0.5, 0.25], [-5.0, -5.0, -2.0, 5.0, 5.0, 2.0]).unwrap();
        for f in [3, 4, 5, 6, 9] {
            let pts = lcg_points(3000, f, f as u64);
            let batch: Vec<i64> = (0..3000).map(|i| (i * 7 % 3) as i64).collect();
            for opts in all_options() {
                for b in [None, Some(&batch[..])] {
                    let got = voxelize(&pts, f, &grid, b, &opts).unwrap();
                    assert_eq!(
                        got,
                        naive_batched(&pts, f, &grid, b, &opts),
                        "f={f} {opts:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn keys_of_32_bits_or_more_take_the_wide_path_with_the_same_result() {
        let grid = VoxelGrid::new([0.5, 0.5, 0.25], [-5.0, -5.0, -2.0, 5.0, 5.0, 2.0]).unwrap();
        let pts = lcg_points(2000, 4, 3);
        // 6400 cells × 700 001 batches > 2^32: keys are ranked, not radix sorted.
        let wide: Vec<i64> = (0..2000).map(|i| [0, 700_000, 5][i % 3]).collect();
        let narrow: Vec<i64> = (0..2000).map(|i| [0, 2, 1][i % 3]).collect();
        for opts in all_options() {
            let a = voxelize(&pts, 4, &grid, Some(&wide), &opts).unwrap();
            assert_eq!(a, naive_batched(&pts, 4, &grid, Some(&wide), &opts));
            // Same grouping and order as ids 0 < 5 < 700 000 relabelled 0 < 1 < 2.
            let b = voxelize(&pts, 4, &grid, Some(&narrow), &opts).unwrap();
            assert_eq!(a.point_voxel, b.point_voxel);
            assert_eq!(
                (&a.coords, &a.mean, &a.padded),
                (&b.coords, &b.mean, &b.padded)
            );
        }
    }

    #[test]
    fn a_reused_voxelizer_equals_the_one_shot_call() {
        let grid = VoxelGrid::new([0.25, 0.25, 0.5], [-5.0, -5.0, -2.0, 5.0, 5.0, 2.0]).unwrap();
        for opts in all_options() {
            let mut vox = Voxelizer::new(grid, opts).unwrap();
            let mut out = Voxels::default();
            // Growing, shrinking, empty and batched inputs through the same buffers.
            for (i, n) in [5000usize, 300, 0, 70_000, 1, 12_000]
                .into_iter()
                .enumerate()
            {
                let f = [4, 5, 3][i % 3];
                let pts = lcg_points(n, f, 11 + i as u64);
                let batch: Vec<i64> = (0..n).map(|j| (j % 2) as i64).collect();
                let b = (i % 2 == 1).then_some(&batch[..]);
                vox.run_into(&pts, f, b, &mut out).unwrap();
                assert_eq!(
                    out,
                    voxelize(&pts, f, &grid, b, &opts).unwrap(),
                    "{opts:?} n={n}"
                );
            }
        }
    }

    #[test]
    fn results_do_not_depend_on_the_thread_count() {
        let grid = VoxelGrid::new([0.1, 0.1, 0.2], [-5.0, -5.0, -2.0, 5.0, 5.0, 2.0]).unwrap();
        // Enough points for several chunks in every pass, in random order.
        let pts = lcg_points(150_000, 5, 9);
        let batch: Vec<i64> = (0..150_000).map(|j| (j % 3) as i64).collect();
        for opts in all_options() {
            let run = |threads: usize| {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                pool.install(|| voxelize(&pts, 5, &grid, Some(&batch), &opts).unwrap())
            };
            let one = run(1);
            assert_eq!(one, run(3), "{opts:?}");
            assert_eq!(one, naive_batched(&pts, 5, &grid, Some(&batch), &opts));
        }
    }

    #[test]
    fn arguments_are_checked_in_order() {
        let grid = VoxelGrid::new([1.0; 3], [0.0, 0.0, 0.0, 4.0, 4.0, 4.0]).unwrap();
        let opts = VoxelizeOptions::default();
        let bad_points = [f32::NAN, 0.0, 0.0];
        // A non-finite point is reported before a bad batch id.
        let err = voxelize(&bad_points, 3, &grid, Some(&[-1]), &opts).unwrap_err();
        assert_eq!(err.argument(), "points");
        let err = voxelize(&[0.0; 3], 3, &grid, Some(&[-1]), &opts).unwrap_err();
        assert_eq!(err.argument(), "batch");
        let err = voxelize(&[0.0; 3], 3, &grid, Some(&[0, 1]), &opts).unwrap_err();
        assert_eq!(err.argument(), "batch");
        let err = voxelize(&[0.0; 3], 3, &grid, Some(&[i64::MAX]), &opts).unwrap_err();
        assert_eq!(err.argument(), "pc_range");
        let zero = VoxelizeOptions {
            max_points_per_voxel: Some(0),
            ..opts
        };
        assert_eq!(
            Voxelizer::new(grid, zero).unwrap_err().argument(),
            "max_points"
        );
        assert_eq!(
            voxelize(&[0.0; 4], 4, &grid, None, &opts).unwrap().counts,
            vec![1]
        );
        assert_eq!(
            voxelize(&[0.0; 4], 2, &grid, None, &opts)
                .unwrap_err()
                .argument(),
            "points"
        );
    }
}
