//! coocc-kernels: the geometry kernels of coocc as plain, rayon-parallel Rust.
//!
//! No Python here (the bindings live in `coocc-py`). Every entry point validates its
//! input and returns [`KernelError`] rather than panicking. Results never depend on the
//! number of threads.

pub mod alloc;
pub mod error;
pub mod knn;
pub mod lovasz;
mod output;
mod par;
pub mod pool;
pub mod raycast;
pub mod rays;
pub mod sort;
pub mod sparse;
pub mod voxelize;

pub use error::{KernelError, Result};
