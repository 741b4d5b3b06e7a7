//! The Lovasz-softmax loss's kernels: the per-row descending sort and the weights.

use numpy::{PyArrayDyn, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::arrays::{array, slice_of};
use crate::errors::{detached, invalid};

#[pyclass(frozen, get_all, module = "coocc._native")]
pub(crate) struct ArgsortResult {
    indices: Py<PyArrayDyn<i64>>,
}

#[pyclass(frozen, get_all, module = "coocc._native")]
pub(crate) struct LovaszResult {
    weights: Py<PyArrayDyn<f32>>,
}

/// Per row of a (R, N) float32 array, the column indices (int64) by descending value,
/// ties in ascending index order.
#[pyfunction]
pub(crate) fn argsort_descending<'py>(
    py: Python<'py>,
    values: PyReadonlyArrayDyn<'py, f32>,
) -> PyResult<ArgsortResult> {
    if values.ndim() != 2 {
        return Err(invalid(format!(
            "argument 'values': expected shape (R, N), got {:?}",
            values.shape()
        )));
    }
    let (rows, cols) = (values.shape()[0], values.shape()[1]);
    let v = slice_of("values", &values)?;
    let order = detached(py, || coocc_kernels::sort::argsort_rows_descending(v, cols))?;
    Ok(ArgsortResult {
        indices: array(py, &[rows, cols], order)?,
    })
}

/// Lovasz-softmax weights of `(C, N)` float32 errors and `(N,)` int64 labels in `0..C`.
#[pyfunction]
pub(crate) fn lovasz_weights<'py>(
    py: Python<'py>,
    errors: PyReadonlyArrayDyn<'py, f32>,
    labels: PyReadonlyArrayDyn<'py, i64>,
) -> PyResult<LovaszResult> {
    if errors.ndim() != 2 || labels.ndim() != 1 || errors.shape()[1] != labels.shape()[0] {
        return Err(invalid(format!(
            "arguments 'errors', 'labels': expected shapes (C, N) and (N,), got {:?} and {:?}",
            errors.shape(),
            labels.shape()
        )));
    }
    let classes = errors.shape()[0];
    let (e, t) = (slice_of("errors", &errors)?, slice_of("labels", &labels)?);
    let w = detached(py, || coocc_kernels::lovasz::lovasz_weights(e, t, classes))?;
    Ok(LovaszResult {
        weights: array(py, errors.shape(), w)?,
    })
}
