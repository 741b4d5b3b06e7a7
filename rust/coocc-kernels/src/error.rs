//! The one error type of the kernels. Every fallible entry point validates its
//! arguments and returns `KernelError` instead of panicking, so that the bindings can
//! turn each failure into a Python exception that names the offending argument.

use thiserror::Error;

/// What went wrong, and with which argument.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum KernelError {
    /// An argument has a value the kernel cannot work with (NaN, non-positive size,
    /// inverted range, mismatched lengths, ...).
    #[error("argument '{name}': {message}")]
    InvalidArgument { name: &'static str, message: String },
    /// The request is valid but would need more memory or index space than allowed.
    #[error("argument '{name}': {message}")]
    TooLarge { name: &'static str, message: String },
}

impl KernelError {
    pub fn invalid(name: &'static str, message: impl Into<String>) -> Self {
        Self::InvalidArgument {
            name,
            message: message.into(),
        }
    }

    pub fn too_large(name: &'static str, message: impl Into<String>) -> Self {
        Self::TooLarge {
            name,
            message: message.into(),
        }
    }

    /// The argument the error is about.
    pub fn argument(&self) -> &'static str {
        match self {
            Self::InvalidArgument { name, .. } | Self::TooLarge { name, .. } => name,
        }
    }
}

pub type Result<T> = std::result::Result<T, KernelError>;

/// Fails with the index of the first non-finite value, checked in parallel.
pub(crate) fn require_finite(name: &'static str, values: &[f32]) -> Result<()> {
    use rayon::prelude::*;
    // Branch-free scan in chunks (vectorises); locate the culprit only on failure.
    let ok = values
        .par_chunks(1 << 14)
        .with_min_len(crate::par::min_len(values.len(), 1))
        .all(|c| c.iter().fold(true, |acc, v| acc & v.is_finite()));
    if ok {
        return Ok(());
    }
    let i = values.iter().position(|v| !v.is_finite()).unwrap_or(0);
    Err(KernelError::invalid(
        name,
        format!("value at flat index {i} is {} (must be finite)", values[i]),
    ))
}

/// Fails unless `len` is a multiple of `width` (rows of a flattened (n, width) array).
pub(crate) fn require_rows(name: &'static str, len: usize, width: usize) -> Result<usize> {
    if width == 0 || !len.is_multiple_of(width) {
        return Err(KernelError::invalid(
            name,
            format!("flat length {len} is not a multiple of the row width {width}"),
        ));
    }
    Ok(len / width)
}

/// Checks that `ids` has `n` entries, all >= 0, and returns their maximum (-1 when
/// empty), in one parallel pass.
pub(crate) fn require_batch_ids(name: &'static str, ids: &[i64], n: usize) -> Result<i64> {
    use rayon::prelude::*;
    if ids.len() != n {
        return Err(KernelError::invalid(
            name,
            format!("length {} does not match the {n} points", ids.len()),
        ));
    }
    let (lo, hi) = ids
        .par_chunks(1 << 14)
        .with_min_len(crate::par::min_len(n, 1))
        .map(|c| {
            c.iter()
                .fold((0i64, -1i64), |(l, h), &v| (l.min(v), h.max(v)))
        })
        .reduce(|| (0, -1), |x, y| (x.0.min(y.0), x.1.max(y.1)));
    if lo < 0 {
        let bad = ids.iter().find(|&&v| v < 0).copied().unwrap_or(lo);
        return Err(KernelError::invalid(
            name,
            format!("ids must be >= 0, got {bad}"),
        ));
    }
    Ok(hi)
}
