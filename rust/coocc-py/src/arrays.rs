//! numpy arrays in and out: borrowed C-contiguous buffers with their shapes checked, and
//! Rust vectors handed to numpy without a copy.

use numpy::ndarray::{ArrayD, IxDyn};
use numpy::{Element, IntoPyArray, PyArrayDyn, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;

use crate::errors::invalid;

/// The contiguous buffer of `arr`, or ValueError naming the argument.
pub(crate) fn slice_of<'a, T: Element>(
    name: &str,
    arr: &'a PyReadonlyArrayDyn<'_, T>,
) -> PyResult<&'a [T]> {
    arr.as_slice().map_err(|_| {
        invalid(format!(
            "argument '{name}': array must be C-contiguous (use numpy.ascontiguousarray)"
        ))
    })
}

pub(crate) fn require_shape(
    name: &str,
    arr: &PyReadonlyArrayDyn<'_, impl Element>,
    ndim: usize,
    last: &[usize],
) -> PyResult<()> {
    let shape = arr.shape();
    if shape.len() != ndim || shape[ndim - last.len()..] != *last {
        let want: Vec<String> = (0..ndim - last.len())
            .map(|_| "n".to_string())
            .chain(last.iter().map(|d| d.to_string()))
            .collect();
        return Err(invalid(format!(
            "argument '{name}': expected shape ({}), got {shape:?}",
            want.join(", ")
        )));
    }
    Ok(())
}

pub(crate) fn array<T: Element>(
    py: Python<'_>,
    shape: &[usize],
    data: Vec<T>,
) -> PyResult<Py<PyArrayDyn<T>>> {
    let a = ArrayD::from_shape_vec(IxDyn(shape), data)
        .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
    Ok(a.into_pyarray(py).unbind())
}
