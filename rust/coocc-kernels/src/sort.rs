//! Deterministic parallel argsort of `u64` keys, shared by voxelization and the grid
//! KNN index. The result is the unique order by (key, index), so it cannot depend on
//! the number of threads.

use rayon::prelude::*;

use crate::alloc::{advised_vec, collect_advised};
use crate::output::{assume_written, reserve_reused, uninit_slots, SharedMut};

/// Keys equal to this value are left out of the result (points outside a grid).
pub const SKIP: u64 = u64::MAX;

const MIN_CHUNK: usize = 1 << 15;

/// The kept indices in `(key, index)` order, and their keys in that order.
pub struct Sorted {
    pub order: Vec<u32>,
    pub keys: Vec<u64>,
}

/// Indices `i` with `keys[i] != SKIP`, ordered by `(keys[i], i)`.
pub fn argsort_keys(keys: &[u64], key_bound: u64) -> Vec<u32> {
    sort_keys(keys, key_bound).order
}

/// Like [`argsort_keys`], also returning the sorted keys.
///
/// `key_bound` is an exclusive upper bound of the kept keys. Keys of up to 32 bits are
/// packed with their index into one u64 and put through a parallel LSD radix sort
/// (stable passes of at most 12 bits: per-chunk histograms, then each chunk scatters
/// its elements in order), so the result is the same for any thread count. Wider keys
/// fall back to a comparison sort of (key, index) pairs.
pub fn sort_keys(keys: &[u64], key_bound: u64) -> Sorted {
    assert!(keys.len() < u32::MAX as usize, "sort_keys: too many keys");
    if keys.is_empty() || key_bound == 0 {
        return Sorted {
            order: Vec::new(),
            keys: Vec::new(),
        };
    }
    let key_bits = 64 - (key_bound - 1).leading_zeros();
    if key_bits > 32 {
        let mut pairs: Vec<(u64, u32)> = keys
            .par_iter()
            .enumerate()
            .filter(|(_, &k)| k != SKIP)
            .map(|(i, &k)| (k, i as u32))
            .collect();
        pairs.par_sort_unstable();
        let order = collect_advised(pairs.par_iter().map(|p| p.1));
        let keys = collect_advised(pairs.par_iter().map(|p| p.0));
        return Sorted { order, keys };
    }
    let n = keys.len();
    let chunk = chunk_len(n);
    let digits = Digits::for_bound(key_bound);
    let buckets = digits.buckets();
    let chunks = n.div_ceil(chunk);
    // Each chunk packs its valid keys as (key << 32 | index) at the start of its own
    // range, counting first digits as it goes: the sort's first pass reads them there.
    let mut packed: Vec<u64> = advised_vec(n);
    // SAFETY: plain data; only the first `kept[c]` slots of each chunk are read, and
    // those are written below.
    unsafe { packed.set_len(n) };
    let mut hist = vec![0u32; chunks * buckets];
    let mut kept = vec![0usize; chunks];
    keys.par_chunks(chunk)
        .zip(packed.par_chunks_mut(chunk))
        .zip(hist.par_chunks_mut(buckets))
        .zip(kept.par_iter_mut())
        .enumerate()
        .for_each(|(ci, (((ks, out), h), count))| {
            let mut w = 0;
            for (j, &k) in ks.iter().enumerate() {
                if k != SKIP {
                    let v = (k << 32) | (ci * chunk + j) as u64;
                    out[w] = v;
                    h[digits.first(v)] += 1;
                    w += 1;
                }
            }
            *count = w;
        });
    let mut spare = Vec::new();
    radix_sort_chunks(&mut packed, &mut spare, chunk, &kept, &hist, digits);
    drop(spare);
    let total = packed.len();
    let mut order: Vec<u32> = advised_vec(total);
    let mut sorted_keys: Vec<u64> = advised_vec(total);
    // One pass splits the packed values into both outputs.
    packed
        .par_chunks(MIN_CHUNK)
        .zip(uninit_slots(&mut order, total).par_chunks_mut(MIN_CHUNK))
        .zip(uninit_slots(&mut sorted_keys, total).par_chunks_mut(MIN_CHUNK))
        .for_each(|((src, o), k)| {
            for ((&v, o), k) in src.iter().zip(o).zip(k) {
                o.write(v as u32);
                k.write(v >> 32);
            }
        });
    // SAFETY: the chunks above cover all `total` slots of both.
    unsafe {
        assume_written(&mut order, total);
        assume_written(&mut sorted_keys, total);
    }
    Sorted {
        order,
        keys: sorted_keys,
    }
}

/// Elements per chunk of a parallel radix pass over `n` values: one chunk per thread,
/// and never so small that the per-chunk histograms outweigh the chunk.
pub(crate) fn chunk_len(n: usize) -> usize {
    MIN_CHUNK.max(n.div_ceil(rayon::current_num_threads().max(1)))
}

/// How the bits of keys below a bound split into LSD passes of at most [`RADIX_BITS`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Digits {
    pub(crate) passes: u32,
    pub(crate) bits: u32,
}

impl Digits {
    /// For keys `< key_bound` (at most 2^32), packed above a 32-bit payload.
    pub(crate) fn for_bound(key_bound: u64) -> Self {
        let key_bits = (64 - key_bound.saturating_sub(1).leading_zeros()).max(1);
        let passes = key_bits.div_ceil(RADIX_BITS);
        Self {
            passes,
            bits: key_bits.div_ceil(passes),
        }
    }

    pub(crate) fn buckets(self) -> usize {
        1 << self.bits
    }

    /// The first (least significant) digit of a packed `(key << 32) | payload` value.
    #[inline(always)]
    pub(crate) fn first(self, v: u64) -> usize {
        ((v >> 32) as usize) & (self.buckets() - 1)
    }
}

/// Stable LSD radix sort of packed `(key << 32) | payload` values that a parallel pass
/// left in chunks: chunk `c` holds its `kept[c]` values at `buf[c * chunk..]`, and
/// `hist[c * buckets..][d]` counts those whose first digit ([`Digits::first`]) is `d`.
/// The first pass scatters straight from the chunks (the producer counted for it), so
/// values it dropped are never copied. On return `buf` holds exactly the `Σ kept`
/// values in (key, chunk, position) order; `spare` is scratch, reused when big enough.
pub(crate) fn radix_sort_chunks(
    buf: &mut Vec<u64>,
    spare: &mut Vec<u64>,
    chunk: usize,
    kept: &[usize],
    hist: &[u32],
    digits: Digits,
) {
    let total: usize = kept.iter().sum();
    assert!(
        total < u32::MAX as usize,
        "radix_sort_chunks: too many values"
    );
    let buckets = digits.buckets();
    scratch_len(spare, total);
    {
        let sources: Vec<&[u64]> = kept
            .iter()
            .enumerate()
            .map(|(c, &k)| &buf[c * chunk..c * chunk + k])
            .collect();
        scatter(
            &sources,
            hist,
            buckets,
            &mut spare[..total],
            32,
            digits.bits,
        );
    }
    let pass_chunk = chunk_len(total);
    let mut in_spare = true;
    for pass in 1..digits.passes {
        let shift = 32 + pass * digits.bits;
        if in_spare {
            radix_pass(
                &spare[..total],
                &mut buf[..total],
                shift,
                digits.bits,
                pass_chunk,
            );
        } else {
            radix_pass(
                &buf[..total],
                &mut spare[..total],
                shift,
                digits.bits,
                pass_chunk,
            );
        }
        in_spare = !in_spare;
    }
    if in_spare {
        std::mem::swap(buf, spare);
    }
    buf.truncate(total);
}

/// Gives `v` length `len` without initialising new slots (it must have been written
/// before it is read), reusing its allocation when it is big enough.
pub(crate) fn scratch_len(v: &mut Vec<u64>, len: usize) {
    v.clear();
    reserve_reused(v, len);
    // SAFETY: u64 is plain data; callers write every slot they later read.
    unsafe { v.set_len(len) };
}

/// Per row of a row-major `(rows, cols)` matrix, the column indices by descending value;
/// equal values keep ascending index order (what a stable descending sort gives), and
/// `-0.0 == 0.0`. Values must be finite. Used by the Lovasz-softmax loss, which sorts every
/// voxel's error once per class.
pub fn argsort_rows_descending(values: &[f32], cols: usize) -> crate::Result<Vec<i64>> {
    crate::error::require_finite("values", values)?;
    if cols == 0 {
        return Ok(Vec::new());
    }
    if !values.len().is_multiple_of(cols) {
        return Err(crate::KernelError::invalid(
            "values",
            format!(
                "length {} is not a multiple of {cols} columns",
                values.len()
            ),
        ));
    }
    if cols >= u32::MAX as usize {
        return Err(crate::KernelError::too_large(
            "values",
            format!("{cols} columns (at most {})", u32::MAX - 1),
        ));
    }
    let mut out: Vec<i64> = advised_vec(values.len());
    for row in values.chunks(cols) {
        // Order-preserving map of f32 to u32 (sign flips the rest), inverted for descending.
        let keys: Vec<u64> = row
            .par_iter()
            .map(|&v| {
                let b = if v == 0.0 { 0u32 } else { v.to_bits() };
                let ordered = if b >> 31 == 1 { !b } else { b | 0x8000_0000 };
                u64::from(!ordered)
            })
            .collect();
        let order = argsort_keys(&keys, 1u64 << 32);
        out.par_extend(order.par_iter().map(|&i| i64::from(i)));
    }
    Ok(out)
}

/// Sorts `(key << 32) | index` values with `key < key_bound <= 2^32` by a parallel LSD
/// radix sort on the key bits. Stable, so equal keys keep their input order, and the
/// result does not depend on the thread count.
pub fn radix_sort_packed(packed: &mut Vec<u64>, key_bound: u64) {
    let total = packed.len();
    if total < 2 || key_bound <= 1 {
        return;
    }
    let digits = Digits::for_bound(key_bound);
    let chunk = chunk_len(total);
    let mut scratch: Vec<u64> = Vec::new();
    scratch_len(&mut scratch, total);
    for pass in 0..digits.passes {
        let shift = 32 + pass * digits.bits;
        radix_pass(packed, &mut scratch, shift, digits.bits, chunk);
        std::mem::swap(packed, &mut scratch);
    }
}

/// Largest digit of one radix pass (4096 buckets).
const RADIX_BITS: u32 = 12;

/// One stable counting pass on the digit at `shift`: `src` → `dst`.
fn radix_pass(src: &[u64], dst: &mut [u64], shift: u32, bits: u32, chunk: usize) {
    let buckets = 1usize << bits;
    let mask = (buckets - 1) as u64;
    let mut hist = vec![0u32; src.len().div_ceil(chunk) * buckets];
    src.par_chunks(chunk)
        .zip(hist.par_chunks_mut(buckets))
        .for_each(|(c, h)| {
            for &v in c {
                h[((v >> shift) & mask) as usize] += 1;
            }
        });
    let sources: Vec<&[u64]> = src.chunks(chunk).collect();
    scatter(&sources, &hist, buckets, dst, shift, bits);
}

/// Scatters each source, in order, by the digit at `shift` into `dst`, given the
/// sources' digit histograms (`hist[s * buckets..][d]`). Offsets run digit-major and
/// source-minor, so the pass is stable and its result independent of the sources'
/// sizes (and so of the thread count).
fn scatter(
    sources: &[&[u64]],
    hist: &[u32],
    buckets: usize,
    dst: &mut [u64],
    shift: u32,
    bits: u32,
) {
    let mask = (1u64 << bits) - 1;
    let mut offsets = vec![0usize; sources.len() * buckets];
    let mut running = 0usize;
    for d in 0..buckets {
        for s in 0..sources.len() {
            offsets[s * buckets + d] = running;
            running += hist[s * buckets + d] as usize;
        }
    }
    debug_assert_eq!(running, dst.len());
    let out = SharedMut(dst.as_mut_ptr());
    sources
        .par_iter()
        .zip(offsets.par_chunks_mut(buckets))
        .for_each(|(src, off)| {
            for &v in src.iter() {
                let d = ((v >> shift) & mask) as usize;
                // SAFETY: the offset ranges of (digit, source) pairs are disjoint.
                unsafe { out.write(off[d], v) };
                off[d] += 1;
            }
        });
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(keys: &[u64]) -> Vec<u32> {
        let mut idx: Vec<u32> = (0..keys.len() as u32)
            .filter(|&i| keys[i as usize] != SKIP)
            .collect();
        idx.sort_by_key(|&i| (keys[i as usize], i));
        idx
    }

    #[test]
    fn rows_descending_match_a_stable_sort() {
        let values = [
            0.5f32,
            -1.0,
            0.5,
            0.0,
            -0.0,
            3.0,
            f32::MIN_POSITIVE,
            -f32::MIN_POSITIVE, //
            1.0,
            1.0,
            1.0,
            1.0,
            2.0,
            -2.0,
            1e30,
            -1e30,
        ];
        let got = argsort_rows_descending(&values, 8).unwrap();
        for (r, row) in values.chunks(8).enumerate() {
            let mut idx: Vec<usize> = (0..8).collect();
            idx.sort_by(|&a, &b| row[b].partial_cmp(&row[a]).unwrap()); // stable
            let want: Vec<i64> = idx.iter().map(|&i| i as i64).collect();
            assert_eq!(&got[r * 8..(r + 1) * 8], &want[..], "row {r}");
        }
        assert!(argsort_rows_descending(&[1.0, f32::NAN], 2).is_err());
        assert!(argsort_rows_descending(&[1.0, 2.0, 3.0], 2).is_err());
        assert!(argsort_rows_descending(&[], 0).unwrap().is_empty());
    }

    #[test]
    fn matches_naive_sort_with_skips_and_duplicates() {
        let mut state = 12345u64;
        for &(n, bound) in &[
            (0usize, 10u64),
            (1, 1),
            (1000, 7),
            (100_000, 1 << 20),
            (70_000, 1 << 40),
            (5000, u64::MAX - 1),
        ] {
            let keys: Vec<u64> = (0..n)
                .map(|_| {
                    state = state
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    if state >> 60 == 0 {
                        SKIP
                    } else {
                        (state >> 11) % bound
                    }
                })
                .collect();
            assert_eq!(
                argsort_keys(&keys, bound),
                naive(&keys),
                "n={n} bound={bound}"
            );
        }
    }
}
