//! Errors on their way to Python: the kernels' two error kinds as exceptions, and the
//! GIL-free runner that turns a panic into RuntimeError.

use std::panic::{catch_unwind, AssertUnwindSafe};

use coocc_kernels::KernelError;
use pyo3::create_exception;
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;

create_exception!(
    _native,
    InvalidArgumentError,
    PyValueError,
    "An argument a kernel cannot work with (wrong shape, NaN, inverted range, ...)."
);
create_exception!(
    _native,
    RequestTooLargeError,
    PyValueError,
    "A valid request that would need more memory or index space than a kernel allows."
);

/// A kernel error on its way to Python. `From<KernelError> for PyErr` cannot be written
/// here (both types are foreign to this crate), so the conversion goes through this
/// local type, as polars' `PyPolarsErr` does.
pub(crate) struct PyKernelError(KernelError);

impl From<KernelError> for PyKernelError {
    fn from(e: KernelError) -> Self {
        Self(e)
    }
}

impl From<PyKernelError> for PyErr {
    fn from(e: PyKernelError) -> PyErr {
        let message = e.0.to_string();
        match e.0 {
            KernelError::InvalidArgument { .. } => InvalidArgumentError::new_err(message),
            KernelError::TooLarge { .. } => RequestTooLargeError::new_err(message),
        }
    }
}

pub(crate) fn invalid(message: String) -> PyErr {
    InvalidArgumentError::new_err(message)
}

/// Runs `f` with the GIL released; kernel errors become the exception of their kind and
/// a panic (a bug) becomes RuntimeError instead of aborting the interpreter.
pub(crate) fn detached<T: Send>(
    py: Python<'_>,
    f: impl FnOnce() -> coocc_kernels::Result<T> + Send,
) -> PyResult<T> {
    match py.detach(|| catch_unwind(AssertUnwindSafe(f))) {
        Ok(result) => Ok(result.map_err(PyKernelError::from)?),
        Err(panic) => {
            let msg = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            Err(PyRuntimeError::new_err(format!(
                "internal error in coocc kernel (please report): {msg}"
            )))
        }
    }
}
