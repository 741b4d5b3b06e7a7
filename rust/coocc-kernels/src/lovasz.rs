//! The weights of the Lovasz-softmax loss, one class per task.
//!
//! For class `c` with errors `e_i = |[t_i = c] − p_ic|`, sorted in stable descending
//! order, the loss is `Σ_k e_(k) · (J_k − J_(k−1))` with the Jaccard loss after `k`
//! elements `J_k = 1 − (gts − f_k) / (gts + k − f_k)` (`f_k`: foreground among the first
//! `k`, `gts`: all foreground). Writing each step back at its element's position gives
//! weights `g` with `loss_c = Σ_i e_i · g_i` — the gradient of the loss in `e`, so the
//! sort never enters autograd. Each row is sorted on one thread (rows run in parallel),
//! so the result cannot depend on the thread count.

use rayon::prelude::*;

use crate::error::{require_finite, KernelError, Result};

const DIGIT_BITS: u32 = 11;

/// Order-preserving map of a float to u32 (with `-0.0 == 0.0`), inverted: ascending
/// keys are descending values.
#[inline]
fn descending_key(v: f32) -> u32 {
    let b = if v == 0.0 { 0u32 } else { v.to_bits() };
    let ordered = if b >> 31 == 1 { !b } else { b | 0x8000_0000 };
    !ordered
}

/// Stable LSD radix sort of `(key << 32) | index` values by key; a pass whose digit is
/// the same for every value is skipped.
fn radix_sort(values: &mut Vec<u64>, scratch: &mut Vec<u64>) {
    let buckets = 1usize << DIGIT_BITS;
    let mut counts = vec![0usize; buckets];
    scratch.resize(values.len(), 0);
    let mut shift = 32;
    while shift < 64 {
        counts.fill(0);
        for &v in values.iter() {
            counts[((v >> shift) as usize) & (buckets - 1)] += 1;
        }
        if counts.contains(&values.len()) {
            shift += DIGIT_BITS;
            continue;
        }
        let mut start = 0;
        for n in counts.iter_mut() {
            let here = *n;
            *n = start;
            start += here;
        }
        for &v in values.iter() {
            let d = ((v >> shift) as usize) & (buckets - 1);
            scratch[counts[d]] = v;
            counts[d] += 1;
        }
        std::mem::swap(values, scratch);
        shift += DIGIT_BITS;
    }
}

/// `errors` (classes × N, row-major, finite) and `labels` (N, in `0..classes`) → the
/// (classes × N) weights described in the module docs.
pub fn lovasz_weights(errors: &[f32], labels: &[i64], classes: usize) -> Result<Vec<f32>> {
    let n = labels.len();
    if errors.len() != classes * n {
        return Err(KernelError::invalid(
            "errors",
            format!(
                "{} values; {classes} classes × {n} labels needs {}",
                errors.len(),
                classes * n
            ),
        ));
    }
    if n >= u32::MAX as usize {
        return Err(KernelError::too_large(
            "labels",
            format!("{n} labels; at most 2^32 - 1"),
        ));
    }
    require_finite("errors", errors)?;
    if let Some(i) = labels
        .par_iter()
        .position_any(|&t| t < 0 || t as usize >= classes)
    {
        return Err(KernelError::invalid(
            "labels",
            format!("label {} at {i}; labels lie in [0, {classes})", labels[i]),
        ));
    }
    let mut out = vec![0.0f32; errors.len()];
    if n == 0 {
        return Ok(out);
    }
    out.par_chunks_mut(n).enumerate().for_each(|(c, weights)| {
        let row = &errors[c * n..(c + 1) * n];
        let mut order: Vec<u64> = row
            .iter()
            .enumerate()
            .map(|(i, &e)| (u64::from(descending_key(e)) << 32) | i as u64)
            .collect();
        radix_sort(&mut order, &mut Vec::new());
        let gts = labels.iter().filter(|&&t| t as usize == c).count() as f64;
        let (mut seen, mut previous) = (0.0f64, 0.0f64);
        for (k, &v) in order.iter().enumerate() {
            let i = (v & 0xffff_ffff) as usize;
            if labels[i] as usize == c {
                seen += 1.0;
            }
            let jaccard = 1.0 - (gts - seen) / (gts + (k + 1) as f64 - seen);
            weights[i] = (jaccard - previous) as f32;
            previous = jaccard;
        }
    });
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// The definition: a stable descending sort by comparison, then the Jaccard steps.
    fn naive(errors: &[f32], labels: &[i64], classes: usize) -> Vec<f64> {
        let n = labels.len();
        let mut out = vec![0.0; classes * n];
        for c in 0..classes {
            let row = &errors[c * n..(c + 1) * n];
            let mut idx: Vec<usize> = (0..n).collect();
            idx.sort_by(|&a, &b| row[b].partial_cmp(&row[a]).unwrap()); // stable
            let gts = labels.iter().filter(|&&t| t as usize == c).count() as f64;
            let (mut seen, mut prev) = (0.0, 0.0);
            for (k, &i) in idx.iter().enumerate() {
                seen += f64::from(u8::from(labels[i] as usize == c));
                let j = 1.0 - (gts - seen) / (gts + (k + 1) as f64 - seen);
                out[c * n + i] = j - prev;
                prev = j;
            }
        }
        out
    }

    #[test]
    fn weights_match_the_definition_with_ties() {
        for seed in 0..20 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let (classes, n) = (rng.random_range(1..6), rng.random_range(0..300));
            let labels: Vec<i64> = (0..n)
                .map(|_| rng.random_range(0..classes as i64))
                .collect();
            // Coarse values force ties, which the stable order must break by index.
            let errors: Vec<f32> = (0..classes * n)
                .map(|_| f32::from(rng.random_range(0u8..8)) / 7.0)
                .collect();
            let got = lovasz_weights(&errors, &labels, classes).unwrap();
            for (a, b) in got.iter().zip(naive(&errors, &labels, classes)) {
                assert!((f64::from(*a) - b).abs() < 1e-6, "seed {seed}: {a} vs {b}");
            }
        }
    }

    #[test]
    fn bad_input_is_an_error_naming_the_argument() {
        assert_eq!(
            lovasz_weights(&[0.5; 3], &[0, 1], 2)
                .unwrap_err()
                .argument(),
            "errors"
        );
        assert_eq!(
            lovasz_weights(&[0.5; 4], &[0, 2], 2)
                .unwrap_err()
                .argument(),
            "labels"
        );
        let nan = [0.5, f32::NAN, 0.5, 0.5];
        assert_eq!(
            lovasz_weights(&nan, &[0, 1], 2).unwrap_err().argument(),
            "errors"
        );
    }
}
