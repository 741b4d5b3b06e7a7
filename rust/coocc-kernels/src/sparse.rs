//! Kernel maps (rulebooks) of sparse 3D convolution.
//!
//! Sites are `(b, x, y, z)` rows of int32 (coocc's axis order; spconv's is
//! `(b, z, y, x)`). For every kernel offset `k = (kx·KY + ky)·KZ + kz` the map lists the
//! (input row, output row) pairs the convolution multiplies by that offset's weight:
//!
//! - regular (strided) convolution: output site `o` reads input `i = o·stride − padding +
//!   k·dilation` per axis; the output sites are every `o` some input reaches, inside the
//!   output shape `⌊(s + 2p − d(K − 1) − 1) / stride⌋ + 1`, sorted by `(b, x, y, z)`;
//! - submanifold convolution: the output sites are the input sites, and output `o` reads
//!   input `o + (k − ⌊K/2⌋)·dilation` (odd kernels, stride 1).
//!
//! Within an offset the pairs are in ascending order of the output row (submanifold) or
//! of the input row (regular), so the map never depends on the thread count. A regular
//! map is built from its (output key, offset, input row) candidates: a radix sort by
//! output key finds the outputs in order, a counting sort by offset groups the pairs.

use rayon::prelude::*;

use crate::error::{require_rows, KernelError, Result};
use crate::output::SharedMut;
use crate::sort::{sort_keys, Sorted};

/// Kernel size, stride, padding and dilation per axis (x, y, z).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvGeometry {
    pub kernel: [usize; 3],
    pub stride: [usize; 3],
    pub padding: [usize; 3],
    pub dilation: [usize; 3],
}

/// The rulebook of one convolution over one set of input sites.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct KernelMap {
    /// (M, 4) output sites, row-major (for submanifold maps: a copy of the input sites).
    pub out_coords: Vec<i32>,
    /// The output grid's shape (x, y, z).
    pub out_shape: [usize; 3],
    /// Input row of every pair, offsets concatenated in order.
    pub in_rows: Vec<i64>,
    /// Output row of every pair.
    pub out_rows: Vec<i64>,
    /// (K + 1,) pairs of offset k are `starts[k]..starts[k + 1]`.
    pub starts: Vec<i64>,
}

/// Packs `(b, x, y, z)` of a grid of `shape` with `batch` samples into one key.
#[derive(Clone, Copy)]
struct Packer {
    shape: [u64; 3],
}

impl Packer {
    fn new(batch: usize, shape: [usize; 3], name: &'static str) -> Result<Self> {
        let total = [batch, shape[0], shape[1], shape[2]]
            .iter()
            .try_fold(1u64, |acc, &d| acc.checked_mul(d as u64))
            .filter(|&t| t < i64::MAX as u64);
        if total.is_none() {
            return Err(KernelError::too_large(
                name,
                format!("batch {batch} × shape {shape:?} sites do not fit a 64-bit key"),
            ));
        }
        Ok(Self {
            shape: shape.map(|d| d as u64),
        })
    }

    #[inline]
    fn pack(&self, b: u64, p: [u64; 3]) -> u64 {
        ((b * self.shape[0] + p[0]) * self.shape[1] + p[1]) * self.shape[2] + p[2]
    }

    #[inline]
    fn unpack(&self, key: u64) -> [i32; 4] {
        let z = key % self.shape[2];
        let rest = key / self.shape[2];
        let y = rest % self.shape[1];
        let rest = rest / self.shape[1];
        let x = rest % self.shape[0];
        [(rest / self.shape[0]) as i32, x as i32, y as i32, z as i32]
    }
}

fn check_geometry(g: &ConvGeometry, subm: bool) -> Result<()> {
    for (name, v, min) in [
        ("kernel_size", g.kernel, 1),
        ("stride", g.stride, 1),
        ("dilation", g.dilation, 1),
    ] {
        if v.iter().any(|&e| e < min) {
            return Err(KernelError::invalid(
                name,
                format!("every entry must be >= {min}, got {v:?}"),
            ));
        }
    }
    if subm {
        if g.kernel.iter().any(|k| k % 2 == 0) {
            return Err(KernelError::invalid(
                "kernel_size",
                format!(
                    "a submanifold convolution needs odd sizes, got {:?}",
                    g.kernel
                ),
            ));
        }
        if g.stride != [1, 1, 1] {
            return Err(KernelError::invalid(
                "stride",
                format!("a submanifold convolution has stride 1, got {:?}", g.stride),
            ));
        }
    }
    Ok(())
}

/// Validated sites as packed keys; every coordinate inside the batch and the shape.
fn site_keys(coords: &[i32], batch: usize, shape: [usize; 3], packer: Packer) -> Result<Vec<u64>> {
    let n = require_rows("coords", coords.len(), 4)?;
    let bounds = [batch, shape[0], shape[1], shape[2]];
    let bad = coords
        .par_chunks(4)
        .position_first(|r| r.iter().zip(bounds).any(|(&v, b)| v < 0 || v as usize >= b));
    if let Some(i) = bad {
        let r = &coords[4 * i..4 * i + 4];
        return Err(KernelError::invalid(
            "coords",
            format!("row {i} is {r:?}, outside batch {batch} × shape {shape:?} (b, x, y, z)"),
        ));
    }
    let mut keys = vec![0u64; n];
    keys.par_iter_mut()
        .zip(coords.par_chunks(4))
        .for_each(|(k, r)| {
            *k = packer.pack(r[0] as u64, [r[1] as u64, r[2] as u64, r[3] as u64]);
        });
    Ok(keys)
}

/// (key, row) of every site sorted by key; two rows of one site are an error naming the
/// earliest row that repeats an earlier one, and that earlier row.
fn sorted_sites(keys: &[u64]) -> Result<Vec<(u64, u32)>> {
    if keys.len() > u32::MAX as usize {
        return Err(KernelError::too_large(
            "coords",
            format!("{} sites exceed 2^32 rows", keys.len()),
        ));
    }
    // pdqsort: sites from voxelize come sorted, which it finds in one pass.
    let mut sorted: Vec<(u64, u32)> = keys
        .iter()
        .enumerate()
        .map(|(r, &k)| (k, r as u32))
        .collect();
    sorted.par_sort_unstable();
    let repeat = sorted
        .par_windows(2)
        .filter(|w| w[0].0 == w[1].0)
        .map(|w| (w[1].1, w[0].1))
        .min();
    if let Some((later, earlier)) = repeat {
        return Err(KernelError::invalid(
            "coords",
            format!("rows {earlier} and {later} are the same site"),
        ));
    }
    Ok(sorted)
}

/// Per-axis kernel offsets in the order of the offset index `(kx·KY + ky)·KZ + kz`.
fn offsets(kernel: [usize; 3]) -> Vec<[usize; 3]> {
    let mut out = Vec::with_capacity(kernel.iter().product());
    for kx in 0..kernel[0] {
        for ky in 0..kernel[1] {
            for kz in 0..kernel[2] {
                out.push([kx, ky, kz]);
            }
        }
    }
    out
}

/// Concatenates per-offset pair lists into the map's flat arrays.
fn concat(per_offset: Vec<(Vec<i64>, Vec<i64>)>) -> (Vec<i64>, Vec<i64>, Vec<i64>) {
    let mut starts = Vec::with_capacity(per_offset.len() + 1);
    starts.push(0i64);
    let total: usize = per_offset.iter().map(|(a, _)| a.len()).sum();
    let (mut ins, mut outs) = (Vec::with_capacity(total), Vec::with_capacity(total));
    for (i, o) in per_offset {
        ins.extend_from_slice(&i);
        outs.extend_from_slice(&o);
        starts.push(ins.len() as i64);
    }
    (ins, outs, starts)
}

/// The kernel map of a convolution over `coords` ((N, 4) rows, `batch` samples, grid
/// `shape`); `subm` selects a submanifold convolution.
pub fn kernel_map(
    coords: &[i32],
    batch: usize,
    shape: [usize; 3],
    geometry: ConvGeometry,
    subm: bool,
) -> Result<KernelMap> {
    check_geometry(&geometry, subm)?;
    if batch == 0 || shape.contains(&0) {
        return Err(KernelError::invalid(
            "spatial_shape",
            format!("batch {batch} and shape {shape:?} must be positive"),
        ));
    }
    let packer = Packer::new(batch, shape, "spatial_shape")?;
    let keys = site_keys(coords, batch, shape, packer)?;
    let sorted = sorted_sites(&keys)?;
    let ConvGeometry {
        kernel,
        stride,
        padding,
        dilation,
    } = geometry;
    let offs = offsets(kernel);
    if subm {
        let n = keys.len();
        let in_key_order = sorted
            .iter()
            .enumerate()
            .all(|(i, &(_, row))| row as usize == i);
        let per_offset = offs
            .par_iter()
            .map(|k| {
                let d: [i64; 3] = std::array::from_fn(|a| {
                    (k[a] as i64 - (kernel[a] / 2) as i64) * dilation[a] as i64
                });
                let delta = (d[0] * shape[1] as i64 + d[1]) * shape[2] as i64 + d[2];
                // Walk the sites in key order: their neighbours' keys (key + delta) rise with
                // them, so one forward pointer finds every neighbour.
                let (mut ins, mut outs) = (Vec::with_capacity(n), Vec::with_capacity(n));
                // Rows already in key order (voxelize's output) give pairs in row order as
                // they are found; otherwise they are found per row and gathered in order.
                let mut matched = if in_key_order {
                    Vec::new()
                } else {
                    vec![u32::MAX; n]
                };
                let mut j = 0usize;
                for &(key, row) in &sorted {
                    let r = &coords[4 * row as usize..4 * row as usize + 4];
                    let inside = (0..3).all(|a| {
                        let v = r[a + 1] as i64 + d[a];
                        v >= 0 && v < shape[a] as i64
                    });
                    if !inside {
                        continue;
                    }
                    let target = (key as i64 + delta) as u64;
                    while j < n && sorted[j].0 < target {
                        j += 1;
                    }
                    if j < n && sorted[j].0 == target {
                        if in_key_order {
                            ins.push(sorted[j].1 as i64);
                            outs.push(row as i64);
                        } else {
                            matched[row as usize] = sorted[j].1;
                        }
                    }
                }
                for (row, &m) in matched.iter().enumerate() {
                    if m != u32::MAX {
                        ins.push(m as i64);
                        outs.push(row as i64);
                    }
                }
                (ins, outs)
            })
            .collect();
        let (in_rows, out_rows, starts) = concat(per_offset);
        return Ok(KernelMap {
            out_coords: coords.to_vec(),
            out_shape: shape,
            in_rows,
            out_rows,
            starts,
        });
    }
    let mut out_shape = [0usize; 3];
    for a in 0..3 {
        let reach =
            shape[a] as i64 + 2 * padding[a] as i64 - (dilation[a] * (kernel[a] - 1)) as i64 - 1;
        if reach < 0 {
            return Err(KernelError::invalid(
                "kernel_size",
                format!("axis {a}: the dilated kernel is larger than the padded input"),
            ));
        }
        out_shape[a] = reach as usize / stride[a] + 1;
    }
    let out_packer = Packer::new(batch, out_shape, "spatial_shape")?;
    let out_bound = out_packer.pack(batch as u64, [0; 3]);
    let axes = AxisTaps {
        kernel,
        stride,
        padding,
        dilation,
        out_shape,
    };
    // Every (output site, offset, input row) the convolution multiplies, in input-row
    // order: per chunk of rows, each row's per-axis taps multiplied out.
    let threads = rayon::current_num_threads().max(1);
    let rows_per_chunk = (1usize << 12).max(keys.len().div_ceil(4 * threads));
    let parts: Vec<Candidates> = coords
        .par_chunks(4 * rows_per_chunk)
        .enumerate()
        .map(|(c, chunk)| axes.candidates(chunk, c * rows_per_chunk, out_packer))
        .collect();
    let total: usize = parts.iter().map(|p| p.keys.len()).sum();
    if total >= u32::MAX as usize {
        return Err(KernelError::too_large(
            "coords",
            format!("{total} (input, output) pairs exceed 2^32"),
        ));
    }
    let mut cand_keys = Vec::with_capacity(total);
    for p in &parts {
        cand_keys.extend_from_slice(&p.keys);
    }
    // Sorted by (output key, candidate index): equal outputs are adjacent, and the
    // distinct keys in order are the output sites.
    let Sorted {
        order,
        keys: sorted_keys,
    } = sort_keys(&cand_keys, out_bound);
    drop(cand_keys);
    let mut out_keys = Vec::new();
    let mut out_row = vec![0u32; total];
    for (p, (&cand, &key)) in order.iter().zip(&sorted_keys).enumerate() {
        if p == 0 || key != sorted_keys[p - 1] {
            out_keys.push(key);
        }
        out_row[cand as usize] = (out_keys.len() - 1) as u32;
    }
    drop((order, sorted_keys));
    // Pairs grouped by offset, each offset's in input-row order: a stable counting sort
    // of the candidates by offset, one histogram per part.
    let n_offsets = offs.len();
    let mut hist = vec![0usize; parts.len() * n_offsets];
    hist.par_chunks_mut(n_offsets)
        .zip(parts.par_iter())
        .for_each(|(h, p)| {
            for &k in &p.offsets {
                h[k as usize] += 1;
            }
        });
    let mut starts = Vec::with_capacity(n_offsets + 1);
    let mut at = 0usize;
    for k in 0..n_offsets {
        starts.push(at as i64);
        for c in 0..parts.len() {
            let count = hist[c * n_offsets + k];
            hist[c * n_offsets + k] = at;
            at += count;
        }
    }
    starts.push(at as i64);
    let mut in_rows: Vec<i64> = Vec::with_capacity(total);
    let mut out_rows: Vec<i64> = Vec::with_capacity(total);
    let (ins, outs) = (
        SharedMut(in_rows.as_mut_ptr()),
        SharedMut(out_rows.as_mut_ptr()),
    );
    let mut first = 0usize;
    let bases: Vec<usize> = parts
        .iter()
        .map(|p| {
            let b = first;
            first += p.keys.len();
            b
        })
        .collect();
    hist.par_chunks_mut(n_offsets)
        .zip(parts.par_iter().zip(&bases))
        .for_each(|(next, (p, &base))| {
            for (j, (&k, &row)) in p.offsets.iter().zip(&p.rows).enumerate() {
                let slot = &mut next[k as usize];
                // SAFETY: the prefix sums give every candidate its own slot below `total`.
                unsafe {
                    ins.write(*slot, row as i64);
                    outs.write(*slot, out_row[base + j] as i64);
                }
                *slot += 1;
            }
        });
    // SAFETY: the counting sort wrote each of the `total` slots once.
    unsafe {
        in_rows.set_len(total);
        out_rows.set_len(total);
    }
    let mut out_coords = vec![0i32; out_keys.len() * 4];
    out_coords
        .par_chunks_mut(4)
        .zip(out_keys.par_iter())
        .for_each(|(c, &key)| c.copy_from_slice(&out_packer.unpack(key)));
    Ok(KernelMap {
        out_coords,
        out_shape,
        in_rows,
        out_rows,
        starts,
    })
}

/// A regular convolution's geometry, seen from its inputs.
struct AxisTaps {
    kernel: [usize; 3],
    stride: [usize; 3],
    padding: [usize; 3],
    dilation: [usize; 3],
    out_shape: [usize; 3],
}

/// The (output key, offset, input row) candidates of a chunk of input rows.
struct Candidates {
    keys: Vec<u64>,
    offsets: Vec<u32>,
    rows: Vec<u32>,
}

impl AxisTaps {
    /// Along axis `a`, the (kernel tap, output coordinate) pairs input coordinate `x`
    /// reaches: `o·stride − padding + k·dilation = x`, `o` inside the output.
    fn taps(&self, a: usize, x: i64, out: &mut Vec<(usize, u64)>) {
        out.clear();
        for k in 0..self.kernel[a] {
            let num = x + self.padding[a] as i64 - (k * self.dilation[a]) as i64;
            if num < 0 || num % self.stride[a] as i64 != 0 {
                continue;
            }
            let o = (num / self.stride[a] as i64) as usize;
            if o < self.out_shape[a] {
                out.push((k, o as u64));
            }
        }
    }

    /// The candidates of `coords` ((rows, 4), the first being row `row0`), in row order.
    fn candidates(&self, coords: &[i32], row0: usize, packer: Packer) -> Candidates {
        let rows = coords.len() / 4;
        let mut c = Candidates {
            keys: Vec::with_capacity(rows * 4),
            offsets: Vec::with_capacity(rows * 4),
            rows: Vec::with_capacity(rows * 4),
        };
        let mut taps: [Vec<(usize, u64)>; 3] = Default::default();
        let (ky, kz) = (self.kernel[1], self.kernel[2]);
        for (i, r) in coords.chunks_exact(4).enumerate() {
            for (a, t) in taps.iter_mut().enumerate() {
                self.taps(a, r[a + 1] as i64, t);
            }
            let b = r[0] as u64;
            for &(kx, x) in &taps[0] {
                for &(kyy, y) in &taps[1] {
                    for &(kzz, z) in &taps[2] {
                        c.keys.push(packer.pack(b, [x, y, z]));
                        c.offsets.push(((kx * ky + kyy) * kz + kzz) as u32);
                        c.rows.push((row0 + i) as u32);
                    }
                }
            }
        }
        c
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn geom(k: usize, s: usize, p: usize) -> ConvGeometry {
        ConvGeometry {
            kernel: [k; 3],
            stride: [s; 3],
            padding: [p; 3],
            dilation: [1; 3],
        }
    }

    /// Every (input, output, offset) triple by brute force over all pairs of sites.
    fn brute(coords: &[i32], g: ConvGeometry, out: &[i32], subm: bool) -> Vec<(usize, i64, i64)> {
        let offs = offsets(g.kernel);
        let mut v = Vec::new();
        for (k, off) in offs.iter().enumerate() {
            for (o, oc) in out.chunks(4).enumerate() {
                for (i, ic) in coords.chunks(4).enumerate() {
                    if ic[0] != oc[0] {
                        continue;
                    }
                    let hit = (0..3).all(|a| {
                        let want = if subm {
                            oc[a + 1] as i64 + off[a] as i64 - (g.kernel[a] / 2) as i64
                        } else {
                            oc[a + 1] as i64 * g.stride[a] as i64 - g.padding[a] as i64
                                + off[a] as i64
                        };
                        want == ic[a + 1] as i64
                    });
                    if hit {
                        v.push((k, i as i64, o as i64));
                    }
                }
            }
        }
        v.sort();
        v
    }

    fn triples(m: &KernelMap) -> Vec<(usize, i64, i64)> {
        let mut v = Vec::new();
        for k in 0..m.starts.len() - 1 {
            for p in m.starts[k] as usize..m.starts[k + 1] as usize {
                v.push((k, m.in_rows[p], m.out_rows[p]));
            }
        }
        v.sort();
        v
    }

    fn sites() -> Vec<i32> {
        vec![
            0, 0, 0, 0, 0, 1, 0, 0, 0, 4, 3, 2, 1, 0, 0, 0, 1, 2, 2, 1, 0, 4, 4, 2, 1, 3, 3, 2,
        ]
    }

    #[test]
    fn submanifold_map_matches_brute_force() {
        let c = sites();
        let m = kernel_map(&c, 2, [5, 5, 3], geom(3, 1, 1), true).unwrap();
        assert_eq!(m.out_coords, c);
        assert_eq!(triples(&m), brute(&c, geom(3, 1, 1), &c, true));
    }

    #[test]
    fn strided_map_matches_brute_force() {
        let c = sites();
        for (k, s, p) in [(3, 2, 1), (2, 2, 0), (3, 1, 0), (1, 1, 0)] {
            let g = geom(k, s, p);
            let m = kernel_map(&c, 2, [5, 5, 3], g, false).unwrap();
            let keys: Vec<_> = m.out_coords.chunks(4).map(|r| r.to_vec()).collect();
            let mut sorted = keys.clone();
            sorted.sort();
            sorted.dedup();
            assert_eq!(keys, sorted, "outputs sorted and unique");
            assert_eq!(
                triples(&m),
                brute(&c, g, &m.out_coords, false),
                "{k} {s} {p}"
            );
        }
    }

    #[test]
    fn bad_input_names_the_argument() {
        let e = kernel_map(&[0, 5, 0, 0], 1, [5, 5, 3], geom(3, 1, 1), true).unwrap_err();
        assert_eq!(e.argument(), "coords");
        let e =
            kernel_map(&[0, 1, 0, 0, 0, 1, 0, 0], 1, [5, 5, 3], geom(3, 1, 1), true).unwrap_err();
        assert!(e.to_string().contains("same site"));
        let e = kernel_map(&[0, 1, 0, 0], 1, [5, 5, 3], geom(2, 1, 1), true).unwrap_err();
        assert_eq!(e.argument(), "kernel_size");
        let e = kernel_map(
            &[0, 0, 0, 0],
            1 << 20,
            [1 << 20, 1 << 20, 1 << 20],
            geom(3, 1, 1),
            true,
        )
        .unwrap_err();
        assert!(matches!(e, KernelError::TooLarge { .. }));
    }
}
