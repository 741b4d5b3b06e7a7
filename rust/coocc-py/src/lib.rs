//! `coocc._native`: thin pyo3 bindings over `coocc-kernels`.
//!
//! Inputs are borrowed zero-copy from C-contiguous numpy arrays; outputs are Rust
//! vectors handed to numpy without a copy. Every kernel runs with the GIL released,
//! and neither a kernel error nor a panic escapes as anything but a Python exception.

mod arrays;
mod errors;
mod knn;
mod lovasz;
mod pool;
mod rays;
mod sparse;
mod voxelize;

use numpy::PyReadonlyArrayDyn;
use pyo3::prelude::*;

use crate::errors::{InvalidArgumentError, RequestTooLargeError};

// jemalloc keeps freed pages for reuse, so the large buffers a kernel allocates on every
// call do not page-fault afresh each time (glibc returns them to the OS at once).
coocc_kernels::jemalloc_global_allocator!();

/// Address of the buffer a kernel would read from `arr` (tests check it is the
/// caller's memory, i.e. that no copy was made on the way in).
#[pyfunction]
fn buffer_address(arr: PyReadonlyArrayDyn<'_, f32>) -> PyResult<usize> {
    Ok(arrays::slice_of("arr", &arr)?.as_ptr() as usize)
}

/// Number of threads the kernels run on (RAYON_NUM_THREADS, else the core count).
#[pyfunction]
fn num_threads() -> usize {
    rayon::current_num_threads()
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add(
        "InvalidArgumentError",
        m.py().get_type::<InvalidArgumentError>(),
    )?;
    m.add(
        "RequestTooLargeError",
        m.py().get_type::<RequestTooLargeError>(),
    )?;
    m.add_class::<voxelize::VoxelizeResult>()?;
    m.add_class::<voxelize::PyVoxelizer>()?;
    m.add_class::<knn::KnnResult>()?;
    m.add_class::<rays::RaySamplesResult>()?;
    m.add_class::<rays::RaycastResult>()?;
    m.add_class::<lovasz::ArgsortResult>()?;
    m.add_class::<sparse::KernelMapResult>()?;
    m.add_class::<lovasz::LovaszResult>()?;
    m.add_class::<pool::PoolPlanResult>()?;
    m.add_class::<pool::PoolGradResult>()?;
    m.add_function(wrap_pyfunction!(voxelize::voxelize, m)?)?;
    m.add_function(wrap_pyfunction!(knn::knn_radius, m)?)?;
    m.add_function(wrap_pyfunction!(rays::ray_samples, m)?)?;
    m.add_function(wrap_pyfunction!(rays::raycast, m)?)?;
    m.add_function(wrap_pyfunction!(rays::raycast_traversed, m)?)?;
    m.add_function(wrap_pyfunction!(lovasz::argsort_descending, m)?)?;
    m.add_function(wrap_pyfunction!(sparse::sparse_kernel_map, m)?)?;
    m.add_function(wrap_pyfunction!(lovasz::lovasz_weights, m)?)?;
    m.add_function(wrap_pyfunction!(pool::frustum_pool_plan, m)?)?;
    m.add_function(wrap_pyfunction!(pool::frustum_pool, m)?)?;
    m.add_function(wrap_pyfunction!(pool::frustum_pool_backward, m)?)?;
    m.add_function(wrap_pyfunction!(buffer_address, m)?)?;
    m.add_function(wrap_pyfunction!(num_threads, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
