//! Frustum pooling, the lift-splat sum without the depth × feature outer product.
//!
//! A camera branch lifts every feature pixel `p` of image `m` to `D` depth bins; frustum
//! point `k = (m·D + d)·HW + hw` carries `depth[k] · feat[m·HW + hw, :]` into voxel
//! `voxel[k]` (or nowhere, `-1`). The pooled volume is
//!
//! ```text
//! out[v, c] = Σ_{k : voxel[k] = v} depth[k] · feat[pixel(k), c]
//! ```
//!
//! As in BEVPoolv2 the points are sorted by voxel once per geometry ([`plan`]); each run
//! of equal voxels (an "interval") is summed by one task into its own output row, so the
//! (points × C) products are never stored and every sum runs in point-index order — the
//! same order as a sequential `index_add` over the points, on any number of threads.
//! The backward pass ([`backward`]) goes pixel by pixel: a pixel's `D` points are its
//! only contributions to its feature gradient, so again no two tasks write one value.

use std::ops::{AddAssign, Mul};

use rayon::prelude::*;

use crate::error::{KernelError, Result};
use crate::output::SharedMut;
use crate::sort::{sort_keys, SKIP};

/// The float types the pooling runs in (float32 for training, float64 for gradcheck).
pub trait PoolFloat:
    Copy + Send + Sync + Default + AddAssign + Mul<Output = Self> + 'static
{
}
impl PoolFloat for f32 {}
impl PoolFloat for f64 {}

/// The layout of the lifted frustum: `images` × `bins` × `pixels` points, `channels`
/// feature channels per pixel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FrustumShape {
    pub images: usize,
    pub bins: usize,
    pub pixels: usize,
    pub channels: usize,
}

impl FrustumShape {
    fn points(&self) -> usize {
        self.images * self.bins * self.pixels
    }

    /// The feature row (`m·HW + hw`) of frustum point `k`.
    #[inline]
    fn pixel_of(&self, k: usize) -> usize {
        (k / (self.bins * self.pixels)) * self.pixels + k % self.pixels
    }
}

/// The points that land in a voxel, sorted by `(voxel, point index)`, cut into runs of
/// one voxel each: run `i` is `order[starts[i]..starts[i + 1]]`, all in `voxels[i]`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PoolPlan {
    pub order: Vec<i64>,
    pub starts: Vec<i64>,
    pub voxels: Vec<i64>,
}

/// A borrowed [`PoolPlan`] (the bindings read one from numpy without a copy).
#[derive(Clone, Copy, Debug)]
pub struct PlanView<'a> {
    pub order: &'a [i64],
    pub starts: &'a [i64],
    pub voxels: &'a [i64],
}

impl PoolPlan {
    pub fn view(&self) -> PlanView<'_> {
        PlanView {
            order: &self.order,
            starts: &self.starts,
            voxels: &self.voxels,
        }
    }
}

/// Runs per parallel task: enough work to amortise a task, small enough to balance.
const RUNS_PER_TASK: usize = 256;
const PIXELS_PER_TASK: usize = 64;

/// Sorts the frustum points by the voxel they fall in (`-1`: none) and finds the runs.
pub fn plan(point_voxel: &[i64], n_voxels: usize) -> Result<PoolPlan> {
    if point_voxel.len() >= u32::MAX as usize {
        return Err(KernelError::too_large(
            "point_voxel",
            format!("{} points; at most 2^32 - 1", point_voxel.len()),
        ));
    }
    let bound = n_voxels as i64;
    let bad = point_voxel
        .par_iter()
        .position_any(|&v| v < -1 || v >= bound);
    if let Some(i) = bad {
        return Err(KernelError::invalid(
            "point_voxel",
            format!(
                "entry {i} is {}; voxel ids lie in [-1, {n_voxels})",
                point_voxel[i]
            ),
        ));
    }
    let keys: Vec<u64> = point_voxel
        .par_iter()
        .map(|&v| if v < 0 { SKIP } else { v as u64 })
        .collect();
    let sorted = sort_keys(&keys, n_voxels as u64);
    let n = sorted.keys.len();
    // A run starts where the key changes; each start is found independently.
    let starts: Vec<i64> = (0..=n)
        .into_par_iter()
        .filter(|&i| i == 0 || i == n || sorted.keys[i] != sorted.keys[i - 1])
        .map(|i| i as i64)
        .collect();
    let starts = if n == 0 { vec![0] } else { starts };
    let voxels = starts[..starts.len() - 1]
        .par_iter()
        .map(|&s| sorted.keys[s as usize] as i64)
        .collect();
    let order = sorted.order.par_iter().map(|&i| i as i64).collect();
    Ok(PoolPlan {
        order,
        starts,
        voxels,
    })
}

fn check_len(name: &'static str, len: usize, want: usize, what: &str) -> Result<()> {
    if len != want {
        return Err(KernelError::invalid(
            name,
            format!("{len} values; {what} needs {want}"),
        ));
    }
    Ok(())
}

/// Fails unless `plan` is a plan of `shape`'s points into `n_voxels` voxels: run bounds
/// rising from 0 to the order's length, points and voxels in range. A plan comes back
/// from Python, so it is checked rather than trusted.
fn check_plan(plan: PlanView<'_>, shape: FrustumShape, n_voxels: usize) -> Result<()> {
    let runs = plan.voxels.len();
    check_len(
        "starts",
        plan.starts.len(),
        runs + 1,
        "one more than the voxels",
    )?;
    if plan.starts[0] != 0 || plan.starts[runs] != plan.order.len() as i64 {
        return Err(KernelError::invalid(
            "starts",
            "must run from 0 to the length of 'order'",
        ));
    }
    if plan.starts.windows(2).any(|w| w[0] >= w[1]) {
        return Err(KernelError::invalid("starts", "must rise strictly"));
    }
    let points = shape.points() as i64;
    if plan.order.par_iter().any(|&k| k < 0 || k >= points) {
        return Err(KernelError::invalid(
            "order",
            format!("point indices lie in [0, {points})"),
        ));
    }
    let bound = n_voxels as i64;
    if plan.voxels.par_iter().any(|&v| v < 0 || v >= bound) {
        return Err(KernelError::invalid(
            "voxels",
            format!("voxel ids lie in [0, {n_voxels})"),
        ));
    }
    Ok(())
}

fn check_inputs<T>(depth: &[T], feat: &[T], shape: FrustumShape) -> Result<()> {
    check_len(
        "depth",
        depth.len(),
        shape.points(),
        "images × bins × pixels",
    )?;
    check_len(
        "feat",
        feat.len(),
        shape.images * shape.pixels * shape.channels,
        "images × pixels × channels",
    )
}

/// Fails unless `batches` splits `n_voxels` evenly.
fn voxels_per_batch(n_voxels: usize, batches: usize) -> Result<usize> {
    if batches == 0 || !n_voxels.is_multiple_of(batches) {
        return Err(KernelError::invalid(
            "batches",
            format!("{batches} does not divide the {n_voxels} voxels"),
        ));
    }
    Ok(n_voxels / batches)
}

/// The volume `out` (batches × C × n_voxels / batches, channel-first like a conv input)
/// of the frustum `depth` (images × bins × pixels) and `feat` (images × pixels × C)
/// pooled by `plan`; voxel `v` is cell `v % (n_voxels / batches)` of batch
/// `v / (n_voxels / batches)`.
pub fn forward<T: PoolFloat>(
    depth: &[T],
    feat: &[T],
    shape: FrustumShape,
    plan: PlanView<'_>,
    n_voxels: usize,
    batches: usize,
) -> Result<Vec<T>> {
    check_inputs(depth, feat, shape)?;
    check_plan(plan, shape, n_voxels)?;
    let cells = voxels_per_batch(n_voxels, batches)?;
    let c = shape.channels;
    let mut out = vec![T::default(); n_voxels * c];
    let dst = SharedMut(out.as_mut_ptr());
    let runs: Vec<usize> = (0..plan.voxels.len()).collect();
    runs.par_chunks(RUNS_PER_TASK).for_each(|chunk| {
        let mut acc = vec![T::default(); c];
        for &i in chunk {
            acc.fill(T::default());
            let (s, e) = (plan.starts[i] as usize, plan.starts[i + 1] as usize);
            for &k in &plan.order[s..e] {
                let w = depth[k as usize];
                let row = shape.pixel_of(k as usize) * c;
                for (a, &f) in acc.iter_mut().zip(&feat[row..row + c]) {
                    *a += w * f;
                }
            }
            let v = plan.voxels[i] as usize;
            let base = (v / cells) * c * cells + v % cells;
            for (j, &a) in acc.iter().enumerate() {
                // SAFETY: the runs have distinct voxels, so voxel v's cells are this task's.
                unsafe { dst.write(base + j * cells, a) };
            }
        }
    });
    Ok(out)
}

/// `grad` (batches × C × cells) as (batches · cells) × C rows, transposed in tiles.
fn voxel_rows<T: PoolFloat>(grad: &[T], c: usize, cells: usize) -> Vec<T> {
    const TILE: usize = 64;
    let mut rows = vec![T::default(); grad.len()];
    rows.par_chunks_mut(TILE * c.max(1))
        .enumerate()
        .for_each(|(t, block)| {
            let first = t * TILE; // voxel (b·cells + cell) of the block's first row
            for (r, row) in block.chunks_mut(c.max(1)).enumerate() {
                let v = first + r;
                let base = (v / cells) * c * cells + v % cells;
                for (j, x) in row.iter_mut().enumerate() {
                    *x = grad[base + j * cells];
                }
            }
        });
    rows
}

/// Gradients of [`forward`]'s output: `grad` (batches × C × n_voxels / batches) →
/// (∂/∂depth, ∂/∂feat) in the layouts of `depth` and `feat`.
pub fn backward<T: PoolFloat>(
    grad: &[T],
    depth: &[T],
    feat: &[T],
    shape: FrustumShape,
    point_voxel: &[i64],
    batches: usize,
) -> Result<(Vec<T>, Vec<T>)> {
    check_inputs(depth, feat, shape)?;
    if shape.channels == 0 || !grad.len().is_multiple_of(shape.channels) {
        return Err(KernelError::invalid(
            "grad",
            format!(
                "{} values; not a multiple of {} channels",
                grad.len(),
                shape.channels
            ),
        ));
    }
    let n_voxels = grad.len() / shape.channels;
    let cells = voxels_per_batch(n_voxels, batches)?;
    check_len(
        "point_voxel",
        point_voxel.len(),
        shape.points(),
        "images × bins × pixels",
    )?;
    let bound = n_voxels as i64;
    if point_voxel.par_iter().any(|&v| v < -1 || v >= bound) {
        return Err(KernelError::invalid(
            "point_voxel",
            format!("voxel ids lie in [-1, {n_voxels})"),
        ));
    }
    let FrustumShape {
        bins,
        pixels,
        channels: c,
        ..
    } = shape;
    // One voxel's gradient is read once per point in it: rows make those reads contiguous.
    let grad = voxel_rows(grad, c, cells);
    let mut grad_depth = vec![T::default(); depth.len()];
    let mut grad_feat = vec![T::default(); feat.len()];
    let gd = SharedMut(grad_depth.as_mut_ptr());
    grad_feat
        .par_chunks_mut(PIXELS_PER_TASK * c.max(1))
        .enumerate()
        .for_each(|(task, rows)| {
            for (r, gf) in rows.chunks_mut(c.max(1)).enumerate() {
                let p = task * PIXELS_PER_TASK + r; // the pixel m·HW + hw
                let (m, hw) = (p / pixels, p % pixels);
                let f = &feat[p * c..(p + 1) * c];
                for d in 0..bins {
                    let k = (m * bins + d) * pixels + hw;
                    let v = point_voxel[k];
                    if v < 0 {
                        continue;
                    }
                    let g = &grad[v as usize * c..(v as usize + 1) * c];
                    let mut dot = T::default();
                    for (&gi, &fi) in g.iter().zip(f) {
                        dot += gi * fi;
                    }
                    // SAFETY: point k belongs to pixel p only, which is this task's.
                    unsafe { gd.write(k, dot) };
                    let w = depth[k];
                    for (a, &gi) in gf.iter_mut().zip(g) {
                        *a += w * gi;
                    }
                }
            }
        });
    Ok((grad_depth, grad_feat))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    struct Case {
        shape: FrustumShape,
        depth: Vec<f64>,
        feat: Vec<f64>,
        voxel: Vec<i64>,
        batches: usize,
        cells: usize,
    }

    impl Case {
        fn n_voxels(&self) -> usize {
            self.batches * self.cells
        }

        /// Position of (voxel v, channel j) in the channel-first volume.
        fn at(&self, v: usize, j: usize) -> usize {
            ((v / self.cells) * self.shape.channels + j) * self.cells + v % self.cells
        }
    }

    fn random_case(seed: u64) -> Case {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let shape = FrustumShape {
            images: rng.random_range(1..4),
            bins: rng.random_range(1..6),
            pixels: rng.random_range(1..30),
            channels: rng.random_range(1..9),
        };
        let (batches, cells) = (rng.random_range(1..4), rng.random_range(1..12));
        let depth = (0..shape.points()).map(|_| rng.random::<f64>()).collect();
        let feat = (0..shape.images * shape.pixels * shape.channels)
            .map(|_| rng.random::<f64>() - 0.5)
            .collect();
        let voxel = (0..shape.points())
            .map(|_| rng.random_range(-1..(batches * cells) as i64))
            .collect();
        Case {
            shape,
            depth,
            feat,
            voxel,
            batches,
            cells,
        }
    }

    /// The outer product, summed point by point: the definition.
    fn naive_forward(t: &Case) -> Vec<f64> {
        let s = t.shape;
        let mut out = vec![0.0; t.n_voxels() * s.channels];
        for (k, &v) in t.voxel.iter().enumerate() {
            if v >= 0 {
                for c in 0..s.channels {
                    out[t.at(v as usize, c)] += t.depth[k] * t.feat[s.pixel_of(k) * s.channels + c];
                }
            }
        }
        out
    }

    #[test]
    fn forward_matches_the_outer_product_sum_bitwise() {
        for seed in 0..40 {
            let t = random_case(seed);
            let p = plan(&t.voxel, t.n_voxels()).unwrap();
            let out = forward(
                &t.depth,
                &t.feat,
                t.shape,
                p.view(),
                t.n_voxels(),
                t.batches,
            );
            assert_eq!(out.unwrap(), naive_forward(&t), "seed {seed}");
        }
    }

    #[test]
    fn backward_matches_the_adjoint() {
        // <forward(depth, feat), g> is linear in depth and in feat: its gradients are
        // the naive per-point sums.
        for seed in 0..40 {
            let t = random_case(seed);
            let s = t.shape;
            let mut rng = ChaCha8Rng::seed_from_u64(seed + 1000);
            let grad: Vec<f64> = (0..t.n_voxels() * s.channels)
                .map(|_| rng.random())
                .collect();
            let (gd, gf) = backward(&grad, &t.depth, &t.feat, s, &t.voxel, t.batches).unwrap();
            let mut want_gd = vec![0.0; t.depth.len()];
            let mut want_gf = vec![0.0; t.feat.len()];
            for (k, &v) in t.voxel.iter().enumerate() {
                if v < 0 {
                    continue;
                }
                let p = s.pixel_of(k);
                for c in 0..s.channels {
                    let g = grad[t.at(v as usize, c)];
                    want_gd[k] += g * t.feat[p * s.channels + c];
                    want_gf[p * s.channels + c] += t.depth[k] * g;
                }
            }
            for (a, b) in gd.iter().zip(&want_gd).chain(gf.iter().zip(&want_gf)) {
                assert!(
                    (a - b).abs() <= 1e-12 * (1.0 + b.abs()),
                    "seed {seed}: {a} vs {b}"
                );
            }
        }
    }

    #[test]
    fn plan_lists_each_kept_point_once_in_voxel_then_index_order() {
        let voxel = [3, -1, 0, 3, 0, -1, 2];
        let p = plan(&voxel, 4).unwrap();
        assert_eq!(p.order, vec![2, 4, 6, 0, 3]);
        assert_eq!(p.starts, vec![0, 2, 3, 5]);
        assert_eq!(p.voxels, vec![0, 2, 3]);
        let empty = plan(&[-1, -1], 4).unwrap();
        assert_eq!(
            (empty.order.len(), empty.starts, empty.voxels.len()),
            (0, vec![0], 0)
        );
    }

    #[test]
    fn bad_input_is_an_error_naming_the_argument() {
        assert_eq!(plan(&[0, 5], 4).unwrap_err().argument(), "point_voxel");
        let s = FrustumShape {
            images: 1,
            bins: 2,
            pixels: 1,
            channels: 1,
        };
        let p = plan(&[0, 1], 2).unwrap();
        let err = forward(&[1.0f32], &[1.0], s, p.view(), 2, 1).unwrap_err();
        assert_eq!(err.argument(), "depth");
        let err = forward(&[1.0f32, 1.0], &[1.0], s, p.view(), 2, 3).unwrap_err();
        assert_eq!(err.argument(), "batches");
        let mut broken = p.clone();
        broken.order[0] = 7;
        let err = forward(&[1.0f32, 1.0], &[1.0], s, broken.view(), 2, 1).unwrap_err();
        assert_eq!(err.argument(), "order");
        let err = backward(&[0.0f32; 2], &[1.0, 1.0], &[1.0], s, &[0, 9], 1).unwrap_err();
        assert_eq!(err.argument(), "point_voxel");
    }
}
