//! Large buffers. A fresh allocation of tens of MB costs one page fault per 4 KiB on
//! first touch, which can cost as much as the kernel that fills it. On Linux we ask
//! for transparent huge pages (`MADV_HUGEPAGE`) before the first write, so that the
//! same buffer faults in 2 MiB steps.

use rayon::prelude::*;

/// Below this size the allocator's own reuse is good enough.
const ADVISE_MIN_BYTES: usize = 4 << 20;

/// An empty vector with room for `len` elements, advised for huge pages.
pub fn advised_vec<T>(len: usize) -> Vec<T> {
    let v: Vec<T> = Vec::with_capacity(len);
    let bytes = len * std::mem::size_of::<T>();
    #[cfg(target_os = "linux")]
    if bytes >= ADVISE_MIN_BYTES {
        let page = 4096usize;
        let start = v.as_ptr() as usize;
        let aligned = start.div_ceil(page) * page;
        let end = start + bytes;
        if end > aligned {
            // SAFETY: the range lies inside the allocation just made; MADV_HUGEPAGE is
            // a hint that never changes the contents, and failure is harmless.
            unsafe {
                libc::madvise(
                    aligned as *mut libc::c_void,
                    end - aligned,
                    libc::MADV_HUGEPAGE,
                );
            }
        }
    }
    let _ = bytes;
    v
}

/// `len` copies of `value`, written in parallel into an advised buffer (on the calling
/// thread when short: a fill is so cheap per element that it pays for a wake-up only
/// from a few hundred thousand elements on).
pub fn filled<T: Copy + Send + Sync>(len: usize, value: T) -> Vec<T> {
    let mut v = advised_vec(len);
    rayon::iter::repeat_n(value, len)
        .with_min_len(crate::par::min_len(len / 16, 1 << 12))
        .collect_into_vec(&mut v);
    v
}

/// Collects an indexed parallel iterator into an advised buffer (on the calling thread
/// when short).
pub fn collect_advised<T: Send, I: IndexedParallelIterator<Item = T>>(it: I) -> Vec<T> {
    let len = it.len();
    let mut v = advised_vec(len);
    it.with_min_len(crate::par::min_len(len, 1))
        .collect_into_vec(&mut v);
    v
}

/// jemalloc as the global allocator, configured for the kernels' large outputs.
///
/// By default jemalloc gives requests over 8 MiB a dedicated arena whose pages go back
/// to the OS at once, so every large kernel output would page-fault afresh on each call;
/// `oversize_threshold:0` lets them follow the normal decay and be reused. Expand this
/// once in a binary or cdylib that depends on `tikv-jemallocator` (the Python module,
/// the benchmarks, the examples).
#[macro_export]
macro_rules! jemalloc_global_allocator {
    () => {
        #[cfg(not(target_env = "msvc"))]
        #[global_allocator]
        static ALLOCATOR: tikv_jemallocator::Jemalloc = tikv_jemallocator::Jemalloc;

        /// jemalloc's options, read at its start-up (see the macro's documentation).
        #[cfg(not(target_env = "msvc"))]
        #[allow(non_upper_case_globals)]
        #[export_name = "_rjem_malloc_conf"]
        pub static malloc_conf: &[u8; 21] = b"oversize_threshold:0\0";
    };
}
