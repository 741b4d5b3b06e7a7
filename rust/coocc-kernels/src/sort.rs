//! Deterministic parallel argsort of `u64` keys, shared by voxelization and the grid
//! KNN index. The result is the unique order by (key, index), so it cannot depend on
//! the number of threads.

use rayon::prelude::*;

use crate::alloc::{advised_vec, collect_advised};
use crate::output::SharedMut;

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
    let chunk = MIN_CHUNK.max(keys.len().div_ceil(rayon::current_num_threads().max(1)));
    // Keep the valid keys, packed as (key << 32 | index), in index order.
    let kept: Vec<usize> = keys
        .par_chunks(chunk)
        .map(|c| c.iter().filter(|&&k| k != SKIP).count())
        .collect();
    let total: usize = kept.iter().sum();
    let mut packed: Vec<u64> = advised_vec(total);
    {
        let out = SharedMut(packed.as_mut_ptr());
        let starts: Vec<usize> = kept
            .iter()
            .scan(0, |acc, &n| {
                let s = *acc;
                *acc += n;
                Some(s)
            })
            .collect();
        keys.par_chunks(chunk)
            .zip(starts.into_par_iter())
            .enumerate()
            .for_each(|(ci, (c, mut pos))| {
                for (j, &k) in c.iter().enumerate() {
                    if k != SKIP {
                        // SAFETY: chunk ci owns positions starts[ci]..starts[ci] + kept[ci].
                        unsafe { out.write(pos, (k << 32) | (ci * chunk + j) as u64) };
                        pos += 1;
                    }
                }
            });
        // SAFETY: all `total` slots were written.
        unsafe { packed.set_len(total) };
    }
    radix_sort_packed(&mut packed, key_bound);
    let order = collect_advised(packed.par_iter().map(|&v| v as u32));
    let keys = collect_advised(packed.par_iter().map(|&v| v >> 32));
    Sorted { order, keys }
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
    let key_bits = 64 - (key_bound - 1).leading_zeros();
    let chunk = MIN_CHUNK.max(total.div_ceil(rayon::current_num_threads().max(1)));
    let passes = key_bits.div_ceil(RADIX_BITS).max(1);
    let digit_bits = key_bits.div_ceil(passes);
    let mut scratch: Vec<u64> = advised_vec(total);
    // SAFETY: every slot is written by the first scatter before it is read.
    unsafe { scratch.set_len(total) };
    for pass in 0..passes {
        let shift = 32 + pass * digit_bits;
        radix_pass(packed, &mut scratch, shift, digit_bits, chunk);
        std::mem::swap(packed, &mut scratch);
    }
}

/// Largest digit of one radix pass (4096 buckets).
const RADIX_BITS: u32 = 12;

/// One stable counting pass on the digit at `shift`: `src` → `dst`.
fn radix_pass(src: &[u64], dst: &mut [u64], shift: u32, bits: u32, chunk: usize) {
    let buckets = 1usize << bits;
    let mask = (buckets - 1) as u64;
    let histograms: Vec<Vec<usize>> = src
        .par_chunks(chunk)
        .map(|c| {
            let mut h = vec![0usize; buckets];
            for &v in c {
                h[((v >> shift) & mask) as usize] += 1;
            }
            h
        })
        .collect();
    // Digit-major, chunk-minor offsets keep the pass stable.
    let mut offsets = vec![vec![0usize; buckets]; histograms.len()];
    let mut running = 0usize;
    for d in 0..buckets {
        for (c, h) in histograms.iter().enumerate() {
            offsets[c][d] = running;
            running += h[d];
        }
    }
    let out = SharedMut(dst.as_mut_ptr());
    src.par_chunks(chunk)
        .zip(offsets.into_par_iter())
        .for_each(|(c, mut off)| {
            for &v in c {
                let d = ((v >> shift) & mask) as usize;
                // SAFETY: the offset ranges of (digit, chunk) pairs are disjoint.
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
