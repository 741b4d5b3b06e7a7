//! When a pass runs in parallel, and where a kernel's passes run.
//!
//! A thread outside rayon's pool (the Python caller) that starts a parallel pass hands
//! it to a worker and sleeps until it is done: two thread wake-ups per pass, which on a
//! call of a millisecond and a dozen passes cost as much as the work. [`in_pool`] moves
//! a whole kernel onto a worker once, so its passes fork and join inside the pool, and
//! [`min_len`] keeps short passes in one piece on the thread that runs them.

/// Passes over fewer items than this run on the current thread: splitting them would
/// wake another worker for less work than the wake-up costs.
pub(crate) const SEQUENTIAL_BELOW: usize = 1 << 14;

/// The `with_min_len` of a pass over `len` items that splits down to `grain` items:
/// `usize::MAX` (never split) for a short pass.
#[inline]
pub(crate) fn min_len(len: usize, grain: usize) -> usize {
    if len < SEQUENTIAL_BELOW {
        usize::MAX
    } else {
        grain.max(1)
    }
}

/// Runs `f` on a worker of the current rayon pool (at once when already on one), so
/// that the caller waits for the pool once per kernel rather than once per pass.
pub(crate) fn in_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_thread_index().is_some() {
        f()
    } else {
        rayon::scope(|_| f())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn in_pool_runs_on_a_worker() {
        assert!(in_pool(|| rayon::current_thread_index().is_some()));
        assert_eq!(min_len(10, 4), usize::MAX);
        assert_eq!(min_len(1 << 20, 0), 1);
    }
}
