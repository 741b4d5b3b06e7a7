//! The kernel map of a sparse 3D convolution.

use coocc_kernels::sparse::{self, ConvGeometry};
use numpy::{PyArrayDyn, PyReadonlyArrayDyn};
use pyo3::prelude::*;

use crate::arrays::{array, require_shape, slice_of};
use crate::errors::detached;

#[pyclass(frozen, get_all, module = "coocc._native")]
pub(crate) struct KernelMapResult {
    out_coords: Py<PyArrayDyn<i32>>,
    out_shape: (usize, usize, usize),
    in_rows: Py<PyArrayDyn<i64>>,
    out_rows: Py<PyArrayDyn<i64>>,
    starts: Py<PyArrayDyn<i64>>,
}

/// The kernel map of a sparse 3D convolution over `(N, 4)` int32 `(b, x, y, z)` sites.
#[pyfunction]
#[pyo3(signature = (coords, batch_size, spatial_shape, kernel_size, stride, padding, dilation, subm))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn sparse_kernel_map<'py>(
    py: Python<'py>,
    coords: PyReadonlyArrayDyn<'py, i32>,
    batch_size: usize,
    spatial_shape: [usize; 3],
    kernel_size: [usize; 3],
    stride: [usize; 3],
    padding: [usize; 3],
    dilation: [usize; 3],
    subm: bool,
) -> PyResult<KernelMapResult> {
    require_shape("coords", &coords, 2, &[4])?;
    let c = slice_of("coords", &coords)?;
    let geometry = ConvGeometry {
        kernel: kernel_size,
        stride,
        padding,
        dilation,
    };
    let m = detached(py, || {
        sparse::kernel_map(c, batch_size, spatial_shape, geometry, subm)
    })?;
    let [x, y, z] = m.out_shape;
    Ok(KernelMapResult {
        out_coords: array(py, &[m.out_coords.len() / 4, 4], m.out_coords)?,
        out_shape: (x, y, z),
        in_rows: array(py, &[m.in_rows.len()], m.in_rows)?,
        out_rows: array(py, &[m.out_rows.len()], m.out_rows)?,
        starts: array(py, &[m.starts.len()], m.starts)?,
    })
}
