//! Deterministic parallel argsort of `u64` keys, shared by voxelization and the grid
//! KNN index. The result is the unique order by (key, index), so it cannot depend on
//! the number of threads.

use rayon::prelude::*;

use crate::alloc::{advised_vec, collect_advised};

/// Keys equal to this value are left out of the result (points outside a grid).
pub const SKIP: u64 = u64::MAX;

const BUCKET_BITS: u32 = 12;
const MIN_CHUNK: usize = 1 << 15;

/// A raw pointer that may cross threads; every use writes disjoint positions.
#[derive(Clone, Copy)]
pub(crate) struct SharedMut<T>(pub *mut T);
unsafe impl<T> Send for SharedMut<T> {}
unsafe impl<T> Sync for SharedMut<T> {}
impl<T> SharedMut<T> {
    /// # Safety
    /// `i` is in bounds and no other thread writes position `i` concurrently.
    #[inline]
    pub(crate) unsafe fn write(self, i: usize, value: T) {
        unsafe { self.0.add(i).write(value) }
    }
}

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
/// `key_bound` is an exclusive upper bound of the kept keys. Runs as one parallel
/// counting pass on the high bits of the key (which preserves index order inside each
/// bucket) followed by independent sorts of the buckets.
pub fn sort_keys(keys: &[u64], key_bound: u64) -> Sorted {
    assert!(keys.len() < u32::MAX as usize, "sort_keys: too many keys");
    let n = keys.len();
    if n == 0 || key_bound == 0 {
        return Sorted {
            order: Vec::new(),
            keys: Vec::new(),
        };
    }
    let key_bits = 64 - (key_bound - 1).leading_zeros();
    let shift = key_bits.saturating_sub(BUCKET_BITS);
    if shift > 32 {
        // Key space too wide to pack (key low bits, index) into one u64.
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
    let n_buckets = (((key_bound - 1) >> shift) + 1) as usize;
    let chunk = MIN_CHUNK.max(n.div_ceil(4 * rayon::current_num_threads().max(1)));

    // Per-chunk histograms of the bucket ids.
    let histograms: Vec<Vec<u32>> = keys
        .par_chunks(chunk)
        .map(|c| {
            let mut h = vec![0u32; n_buckets];
            for &k in c {
                if k != SKIP {
                    h[(k >> shift) as usize] += 1;
                }
            }
            h
        })
        .collect();
    // Bucket starts, then each chunk's first slot inside each bucket.
    let mut bucket_start = vec![0usize; n_buckets + 1];
    for b in 0..n_buckets {
        let total: usize = histograms.iter().map(|h| h[b] as usize).sum();
        bucket_start[b + 1] = bucket_start[b] + total;
    }
    let kept = bucket_start[n_buckets];
    let mut chunk_offsets: Vec<Vec<usize>> = Vec::with_capacity(histograms.len());
    let mut running = bucket_start[..n_buckets].to_vec();
    for h in &histograms {
        chunk_offsets.push(running.clone());
        for b in 0..n_buckets {
            running[b] += h[b] as usize;
        }
    }

    let low_mask = if shift == 0 { 0 } else { (1u64 << shift) - 1 };
    let mut packed: Vec<u64> = advised_vec(kept);
    let out = SharedMut(packed.as_mut_ptr());
    keys.par_chunks(chunk)
        .zip(chunk_offsets.into_par_iter())
        .enumerate()
        .for_each(|(ci, (c, mut offsets))| {
            let base = ci * chunk;
            for (j, &k) in c.iter().enumerate() {
                if k != SKIP {
                    let b = (k >> shift) as usize;
                    // SAFETY: the offsets of different chunks and buckets are disjoint
                    // ranges of `packed` (within its capacity), from the same histograms.
                    unsafe { out.write(offsets[b], ((k & low_mask) << 32) | (base + j) as u64) };
                    offsets[b] += 1;
                }
            }
        });
    // SAFETY: every one of the `kept` slots was written above.
    unsafe { packed.set_len(kept) };

    // Sort each bucket by (low key bits, index), then unpack order and keys.
    let mut order: Vec<u32> = advised_vec(kept);
    let mut sorted_keys: Vec<u64> = advised_vec(kept);
    // SAFETY: u32/u64 have no invalid bit patterns; every slot is written below.
    unsafe {
        order.set_len(kept);
        sorted_keys.set_len(kept);
    }
    let mut jobs = Vec::with_capacity(n_buckets);
    let (mut rest_p, mut rest_o, mut rest_k) =
        (&mut packed[..], &mut order[..], &mut sorted_keys[..]);
    for b in 0..n_buckets {
        let len = bucket_start[b + 1] - bucket_start[b];
        let (p, tp) = rest_p.split_at_mut(len);
        let (o, to) = rest_o.split_at_mut(len);
        let (k, tk) = rest_k.split_at_mut(len);
        jobs.push((b as u64, p, o, k));
        (rest_p, rest_o, rest_k) = (tp, to, tk);
    }
    jobs.into_par_iter()
        .with_min_len(8)
        .for_each(|(b, p, o, k)| {
            p.sort_unstable();
            for ((v, oi), ki) in p.iter().zip(o.iter_mut()).zip(k.iter_mut()) {
                *oi = *v as u32;
                *ki = (b << shift) | (v >> 32);
            }
        });
    Sorted {
        order,
        keys: sorted_keys,
    }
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
