//! LiDAR voxelization (dynamic and hard), following docs/design.md §3:
//! voxel `(i, j, k)` covers `[lo + idx·vs, lo + (idx+1)·vs)` per axis, indices in
//! `(x, y, z)` order. Voxels come out sorted by `(batch, x, y, z)`; points inside a voxel
//! are taken in their input order, so every output is independent of the thread count.

use rayon::prelude::*;

use crate::alloc::{advised_vec, filled};
use crate::error::{require_finite, require_rows, KernelError, Result};
use crate::output::{assume_written, rows_mut, uninit_slots, SharedMut};
use crate::sort::{radix_sort_packed, sort_keys, Sorted, SKIP};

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

    /// The `(batch, x, y, z)` key of every point, [`SKIP`] outside the grid: the same
    /// arithmetic as [`Self::index_of`], arranged in blocks of columns so that the
    /// compiler vectorises the divisions and comparisons.
    pub fn keys(&self, points: &[f32], num_features: usize, batch: Option<&[i64]>) -> Vec<u64> {
        self.keys_with(points, num_features, batch, |_, key| key)
    }

    /// [`Self::keys`], each passed through `emit(point index, key)` on the way out.
    fn keys_with<T: Copy + Default + Send>(
        &self,
        points: &[f32],
        num_features: usize,
        batch: Option<&[i64]>,
        emit: impl Fn(usize, u64) -> T + Sync,
    ) -> Vec<T> {
        const BLOCK: usize = 64;
        let cells = self.num_cells();
        let [_, dy, dz] = self.dims;
        let mut keys: Vec<T> = advised_vec(points.len() / num_features);
        // SAFETY: T is plain data and every slot is written below (the chunks cover
        // the whole vector) before anything reads it.
        unsafe { keys.set_len(points.len() / num_features) };
        keys.par_chunks_mut(BLOCK)
            .zip(points.par_chunks(BLOCK * num_features))
            .enumerate()
            .for_each(|(blk, (out, rows))| {
                let n = out.len();
                let mut idx = [[0i32; BLOCK]; 3];
                let mut inside = [true; BLOCK];
                let mut cols = [[0f32; BLOCK]; 3];
                for (j, row) in rows.chunks_exact(num_features).enumerate() {
                    cols[0][j] = row[0];
                    cols[1][j] = row[1];
                    cols[2][j] = row[2];
                }
                for a in 0..3 {
                    let (lo, size, dim) = (self.lo32[a], self.size32[a], self.dims64[a] as f32);
                    for j in 0..BLOCK {
                        let f = ((cols[a][j] - lo) / size).floor();
                        inside[j] &= f >= 0.0 && f < dim;
                        // Clamped into [0, dim) first, so the unchecked conversion (one
                        // vector instruction) is exact; outside points are masked anyway.
                        let clamped = f.max(0.0).min(dim - 1.0);
                        // SAFETY: `clamped` is finite and within [0, 2^24).
                        idx[a][j] = unsafe { clamped.to_int_unchecked::<i32>() };
                    }
                }
                for j in 0..n {
                    let i = blk * BLOCK + j;
                    let key = if inside[j] {
                        let b = batch.map_or(0, |b| b[i] as u64);
                        let [x, y, z] = [0, 1, 2].map(|a| idx[a][j] as u64);
                        b * cells + (x * dy + y) * dz + z
                    } else {
                        SKIP
                    };
                    out[j] = emit(i, key);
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
#[derive(Debug, Clone, PartialEq)]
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

/// The points inside the grid as `(rank << 32) | point index`, sorted: ranks order
/// voxels by `(batch, x, y, z)` and points of one voxel stay in input order.
///
/// When every key fits in 32 bits (always, without a large batch) the key itself is the
/// rank: keys and indices are packed in the same pass that computes them, and a parallel
/// LSD radix sort orders them; points outside the grid carry the key `key_bound` and
/// sort to the end, where they are cut off. Wider keys go through [`sort_keys`] and are
/// replaced by their rank among the distinct keys.
fn group_points(
    grid: &VoxelGrid,
    points: &[f32],
    f: usize,
    batch: Option<&[i64]>,
    key_bound: u64,
) -> Vec<u64> {
    if key_bound < u32::MAX as u64 {
        let mut packed = grid.keys_with(points, f, batch, |i, key| {
            let key = if key == SKIP { key_bound } else { key };
            (key << 32) | i as u64
        });
        radix_sort_packed(&mut packed, key_bound + 1);
        let inside = packed.partition_point(|&v| (v >> 32) < key_bound);
        packed.truncate(inside);
        return packed;
    }
    let keys = grid.keys(points, f, batch);
    let Sorted {
        order,
        keys: sorted,
    } = sort_keys(&keys, key_bound);
    let mut rank = 0u64;
    (0..order.len())
        .map(|pos| {
            if pos > 0 && sorted[pos] != sorted[pos - 1] {
                rank += 1;
            }
            (rank << 32) | order[pos] as u64
        })
        .collect()
}

/// Groups `points` (`(N, F)` row-major, xyz first) into voxels of `grid`.
// Feature loops index several parallel rows at once; indices read clearest.
#[allow(clippy::needless_range_loop)]
/// `batch` optionally gives a non-negative batch id per point.
pub fn voxelize(
    points: &[f32],
    num_features: usize,
    grid: &VoxelGrid,
    batch: Option<&[i64]>,
    options: &VoxelizeOptions,
) -> Result<Voxels> {
    if num_features < 3 {
        return Err(KernelError::invalid(
            "points",
            format!("need at least 3 columns (x, y, z), got {num_features}"),
        ));
    }
    let n = require_rows("points", points.len(), num_features)?;
    require_finite("points", points)?;
    if options.max_points_per_voxel == Some(0) {
        return Err(KernelError::invalid("max_points", "must be >= 1"));
    }
    if options.max_voxels == Some(0) {
        return Err(KernelError::invalid("max_voxels", "must be >= 1"));
    }
    if n >= u32::MAX as usize {
        return Err(KernelError::too_large(
            "points",
            format!("{n} points exceeds 2^32 - 1"),
        ));
    }
    let num_batches = match batch {
        None => 1u64,
        Some(b) => {
            if b.len() != n {
                return Err(KernelError::invalid(
                    "batch",
                    format!("length {} does not match the {n} points", b.len()),
                ));
            }
            if let Some(bad) = b.par_iter().find_first(|&&v| v < 0) {
                return Err(KernelError::invalid(
                    "batch",
                    format!("ids must be >= 0, got {bad}"),
                ));
            }
            b.par_iter().copied().max().map_or(1, |m| m as u64 + 1)
        }
    };
    let cells = grid.num_cells();
    let key_bound = cells
        .checked_mul(num_batches)
        .filter(|&kb| kb < SKIP)
        .ok_or_else(|| {
            KernelError::too_large("pc_range", "batch × grid cells overflows 64-bit keys")
        })?;

    let packed = group_points(grid, points, num_features, batch, key_bound);
    // The point index at a sorted position.
    let order = |pos: usize| packed[pos] as u32;

    // Segment boundaries of equal keys in sorted order.
    let mut starts: Vec<usize> = packed
        .par_iter()
        .enumerate()
        .with_min_len(1 << 14)
        .filter(|&(pos, &v)| pos == 0 || (v >> 32) != (packed[pos - 1] >> 32))
        .map(|(pos, _)| pos)
        .collect();
    let all_voxels = starts.len();
    starts.push(packed.len());

    // Voxel cap: keep the voxels whose first point index is smallest.
    let kept_voxels: Vec<usize> = match options.max_voxels {
        Some(cap) if cap < all_voxels => {
            let mut firsts: Vec<u32> = (0..all_voxels).map(|v| order(starts[v])).collect();
            let (_, nth, _) = firsts.select_nth_unstable(cap - 1);
            let threshold = *nth;
            (0..all_voxels)
                .filter(|&v| order(starts[v]) <= threshold)
                .collect()
        }
        _ => (0..all_voxels).collect(),
    };
    let m = kept_voxels.len();
    let cap = options.max_points_per_voxel.unwrap_or(usize::MAX);
    let with_max = options.with_max;
    let f = num_features;

    let mut point_voxel = filled(n, -1i64);
    let mut coords = filled(m * 3, 0i32);
    let mut batch_out = filled(m, 0i32);
    let mut counts = filled(m, 0i32);
    let mut mean = filled(m * f, 0f32);
    let mut max = options.with_max.then(|| filled(m * f, 0f32));
    // Written once in full below (points, then zero padding): no fill pass first.
    let mut padded: Option<Vec<f32>> = options.max_points_per_voxel.map(|p| advised_vec(m * p * f));

    let pad_width = options.max_points_per_voxel.map_or(0, |p| p * f);
    let max_rows = rows_mut(max.as_deref_mut(), f, m);
    let pad_rows = rows_mut(
        padded.as_mut().map(|v| uninit_slots(v, m * pad_width)),
        pad_width,
        m,
    );
    // Points scatter to their voxels' rows of `point_voxel`; all else is per voxel.
    let pv = SharedMut(point_voxel.as_mut_ptr());
    coords
        .par_chunks_mut(3)
        .zip(batch_out.par_iter_mut())
        .zip(counts.par_iter_mut())
        .zip(mean.par_chunks_mut(f))
        .zip(max_rows.into_par_iter().zip(pad_rows))
        .enumerate()
        .for_each_init(
            || (vec![0f64; f], vec![0f32; f]),
            |(sum, mx), (out_v, ((((c, b), count), mean_row), (max_row, pad_row)))| {
                let v = kept_voxels[out_v];
                let members = &packed[starts[v]..starts[v + 1]];
                let kept = &members[..members.len().min(cap)];
                // Decode from the first point rather than dividing the key (u64 division is slow).
                let first = kept[0] as u32 as usize;
                let [x, y, z] = grid.index_of_inside(&points[first * f..first * f + 3]);
                *b = batch.map_or(0, |b| b[first] as i32);
                c[0] = x as i32;
                c[1] = y as i32;
                c[2] = z as i32;
                *count = kept.len() as i32;
                sum.fill(0.0);
                mx.fill(f32::NEG_INFINITY);
                let mut pad_row = pad_row;
                for (slot, &packed_point) in kept.iter().enumerate() {
                    let pi = packed_point as u32;
                    let p = &points[pi as usize * f..(pi as usize + 1) * f];
                    for j in 0..f {
                        sum[j] += p[j] as f64;
                    }
                    if with_max {
                        for j in 0..f {
                            mx[j] = mx[j].max(p[j]);
                        }
                    }
                    // SAFETY: each point belongs to exactly one voxel.
                    unsafe { pv.write(pi as usize, out_v as i64) };
                    if let Some(row) = pad_row.as_deref_mut() {
                        for j in 0..f {
                            row[slot * f + j].write(p[j]);
                        }
                    }
                }
                if let Some(row) = pad_row {
                    for slot in &mut row[kept.len() * f..] {
                        slot.write(0.0);
                    }
                }
                for j in 0..f {
                    mean_row[j] = (sum[j] / kept.len() as f64) as f32;
                }
                if let Some(row) = max_row {
                    row.copy_from_slice(mx);
                }
            },
        );

    if let Some(pad) = padded.as_mut() {
        // SAFETY: every voxel wrote all of its `pad_width` slots above.
        unsafe { assume_written(pad, m * pad_width) };
    }
    Ok(Voxels {
        num_features: f,
        point_voxel,
        coords,
        batch: batch_out,
        counts,
        mean,
        max,
        padded,
    })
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
}
