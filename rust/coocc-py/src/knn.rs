//! Exact radius KNN.

use coocc_kernels::knn::{self as knn_core, Backend, KnnParams};
use numpy::{PyArrayDyn, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::arrays::{array, require_shape, slice_of};
use crate::errors::{detached, invalid};

#[pyclass(frozen, get_all, module = "coocc._native")]
pub(crate) struct KnnResult {
    indices: Py<PyArrayDyn<i64>>,
    distances: Py<PyArrayDyn<f32>>,
}

pub(crate) fn parse_backend(name: &str) -> PyResult<Backend> {
    Ok(match name {
        "auto" => Backend::Auto,
        "grid" => Backend::Grid,
        "kdtree" => Backend::KdTree,
        "bruteforce" => Backend::BruteForce,
        other => {
            return Err(invalid(format!(
                "argument 'backend': unknown backend {other:?}; choose 'auto', 'grid', 'kdtree' or 'bruteforce'"
            )))
        }
    })
}

/// Exact radius KNN: (Q, k) int64 indices and (Q, k) float32 distances.
#[pyfunction]
#[pyo3(signature = (queries, refs, k, radius, query_batch=None, ref_batch=None, backend="auto", cell_size=None))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn knn_radius<'py>(
    py: Python<'py>,
    queries: PyReadonlyArrayDyn<'py, f32>,
    refs: PyReadonlyArrayDyn<'py, f32>,
    k: usize,
    radius: f32,
    query_batch: Option<PyReadonlyArrayDyn<'py, i64>>,
    ref_batch: Option<PyReadonlyArrayDyn<'py, i64>>,
    backend: &str,
    cell_size: Option<f32>,
) -> PyResult<KnnResult> {
    let backend = parse_backend(backend)?;
    require_shape("queries", &queries, 2, &[3])?;
    require_shape("refs", &refs, 2, &[3])?;
    let q = slice_of("queries", &queries)?;
    let r = slice_of("refs", &refs)?;
    let mut batches = [None, None];
    for (slot, (name, arr)) in batches
        .iter_mut()
        .zip([("query_batch", &query_batch), ("ref_batch", &ref_batch)])
    {
        if let Some(a) = arr {
            require_shape(name, a, 1, &[])?;
            *slot = Some(slice_of(name, a)?);
        }
    }
    let [qb, rb] = batches;
    let params = KnnParams {
        k,
        radius,
        backend,
        cell_size,
    };
    let out = detached(py, || knn_core::knn_radius(q, r, qb, rb, &params))?;
    let nq = queries.shape()[0];
    Ok(KnnResult {
        indices: array(py, &[nq, k], out.indices)?,
        distances: array(py, &[nq, k], out.distances)?,
    })
}
