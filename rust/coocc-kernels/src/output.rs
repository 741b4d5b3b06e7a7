//! Writing kernel outputs from parallel loops.
//!
//! Where each parallel task owns a contiguous row of an output, the row is handed out
//! as a `&mut` slice (`par_chunks_mut`, [`rows_mut`]) and no `unsafe` is needed. Only
//! where a task writes positions that are not contiguous — a scatter through a
//! permutation or a counting sort — does it go through [`SharedMut`].

use std::mem::MaybeUninit;

/// A raw pointer that may cross threads, for scatter writes to disjoint positions.
#[derive(Clone, Copy)]
pub(crate) struct SharedMut<T>(pub *mut T);
// SAFETY: a `SharedMut` is only written through `write`, whose contract rules out two
// threads touching one position.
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

/// The first `len` slots of `v`'s spare capacity, to be written once each before
/// [`assume_written`]. `v` must be empty with capacity >= `len`.
pub(crate) fn uninit_slots<T>(v: &mut Vec<T>, len: usize) -> &mut [MaybeUninit<T>] {
    debug_assert!(v.is_empty() && v.capacity() >= len);
    &mut v.spare_capacity_mut()[..len]
}

/// `len` slots of `v` to be written once each before `v.set_len(len)`: `v` is emptied,
/// and its allocation kept when it holds `len` (a reused output), else replaced by an
/// advised one. `T` is plain data, so emptying drops nothing.
pub(crate) fn reuse_slots<T: Copy>(v: &mut Vec<T>, len: usize) -> &mut [MaybeUninit<T>] {
    v.clear();
    reserve_reused(v, len);
    &mut v.spare_capacity_mut()[..len]
}

/// Makes room for `len` elements in an empty `v`. A buffer that is being reused grows
/// with an eighth to spare, so that inputs of varying size (LiDAR frames) do not
/// reallocate on every larger call; a fresh one gets exactly `len`.
pub(crate) fn reserve_reused<T>(v: &mut Vec<T>, len: usize) {
    if v.capacity() < len {
        let cap = if v.capacity() == 0 {
            len
        } else {
            len + len / 8
        };
        *v = crate::alloc::advised_vec(cap);
    }
}

/// Marks the `len` slots handed out by [`uninit_slots`] as initialised.
///
/// # Safety
/// Every one of the `len` slots was written.
pub(crate) unsafe fn assume_written<T>(v: &mut Vec<T>, len: usize) {
    debug_assert!(v.capacity() >= len);
    unsafe { v.set_len(len) }
}

/// `rows` disjoint mutable rows of `width` elements of an optional buffer (all `None`
/// without one), to zip into a parallel loop beside the rows of the required outputs.
pub(crate) fn rows_mut<T>(
    buf: Option<&mut [T]>,
    width: usize,
    rows: usize,
) -> Vec<Option<&mut [T]>> {
    match buf {
        Some(b) if width > 0 => b.chunks_mut(width).map(Some).collect(),
        _ => (0..rows).map(|_| None).collect(),
    }
}
