//! LSS frustum pooling: the plan (points sorted by voxel) and the pooled sum with its
//! gradients, in float32 and float64.

use coocc_kernels::pool::{self as pool_core, FrustumShape, PlanView, PoolFloat};
use numpy::{Element, PyArrayDyn, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::arrays::{array, slice_of};
use crate::errors::{detached, invalid};

#[pyclass(frozen, get_all, module = "coocc._native")]
pub(crate) struct PoolPlanResult {
    order: Py<PyArrayDyn<i64>>,
    starts: Py<PyArrayDyn<i64>>,
    voxels: Py<PyArrayDyn<i64>>,
}

#[pyclass(frozen, get_all, module = "coocc._native")]
pub(crate) struct PoolGradResult {
    depth: Py<PyAny>,
    feat: Py<PyAny>,
}

/// A float array of either precision (the pooling runs in both).
#[derive(FromPyObject)]
pub(crate) enum Floats<'py> {
    F32(PyReadonlyArrayDyn<'py, f32>),
    F64(PyReadonlyArrayDyn<'py, f64>),
}

/// The frustum layout of `(M, D, HW)` depth and `(M, HW, C)` features, checked.
pub(crate) fn frustum_shape(depth: &[usize], feat: &[usize]) -> PyResult<FrustumShape> {
    if depth.len() != 3 || feat.len() != 3 || depth[0] != feat[0] || depth[2] != feat[1] {
        return Err(invalid(format!(
            "arguments 'depth', 'feat': expected shapes (M, D, HW) and (M, HW, C), got \
             {depth:?} and {feat:?}"
        )));
    }
    Ok(FrustumShape {
        images: depth[0],
        bins: depth[1],
        pixels: depth[2],
        channels: feat[2],
    })
}

/// Sorts frustum points by voxel (`-1`: outside) into runs of one voxel each.
#[pyfunction]
pub(crate) fn frustum_pool_plan<'py>(
    py: Python<'py>,
    point_voxel: PyReadonlyArrayDyn<'py, i64>,
    n_voxels: usize,
) -> PyResult<PoolPlanResult> {
    let v = slice_of("point_voxel", &point_voxel)?;
    let p = detached(py, || pool_core::plan(v, n_voxels))?;
    Ok(PoolPlanResult {
        order: array(py, &[p.order.len()], p.order)?,
        starts: array(py, &[p.starts.len()], p.starts)?,
        voxels: array(py, &[p.voxels.len()], p.voxels)?,
    })
}

pub(crate) fn pool_forward_typed<'py, T: PoolFloat + Element>(
    py: Python<'py>,
    depth: &PyReadonlyArrayDyn<'py, T>,
    feat: &PyReadonlyArrayDyn<'py, T>,
    plan: PlanView<'_>,
    n_voxels: usize,
    batches: usize,
) -> PyResult<Py<PyAny>> {
    let shape = frustum_shape(depth.shape(), feat.shape())?;
    let (d, f) = (slice_of("depth", depth)?, slice_of("feat", feat)?);
    let out = detached(py, || {
        pool_core::forward(d, f, shape, plan, n_voxels, batches)
    })?;
    let cells = n_voxels / batches.max(1);
    Ok(array(py, &[batches, shape.channels, cells], out)?.into_any())
}

/// `(batches, C, n_voxels / batches)`: the sum over each voxel's frustum points of
/// depth × feature, channel-first.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
pub(crate) fn frustum_pool<'py>(
    py: Python<'py>,
    depth: Floats<'py>,
    feat: Floats<'py>,
    order: PyReadonlyArrayDyn<'py, i64>,
    starts: PyReadonlyArrayDyn<'py, i64>,
    voxels: PyReadonlyArrayDyn<'py, i64>,
    n_voxels: usize,
    batches: usize,
) -> PyResult<Py<PyAny>> {
    let plan = PlanView {
        order: slice_of("order", &order)?,
        starts: slice_of("starts", &starts)?,
        voxels: slice_of("voxels", &voxels)?,
    };
    match (&depth, &feat) {
        (Floats::F32(d), Floats::F32(f)) => pool_forward_typed(py, d, f, plan, n_voxels, batches),
        (Floats::F64(d), Floats::F64(f)) => pool_forward_typed(py, d, f, plan, n_voxels, batches),
        _ => Err(invalid(
            "arguments 'depth', 'feat': must have the same dtype".into(),
        )),
    }
}

pub(crate) fn pool_backward_typed<'py, T: PoolFloat + Element>(
    py: Python<'py>,
    grad: &PyReadonlyArrayDyn<'py, T>,
    depth: &PyReadonlyArrayDyn<'py, T>,
    feat: &PyReadonlyArrayDyn<'py, T>,
    point_voxel: &[i64],
) -> PyResult<PoolGradResult> {
    let shape = frustum_shape(depth.shape(), feat.shape())?;
    let batches = grad.shape().first().copied().unwrap_or(0);
    let (g, d, f) = (
        slice_of("grad", grad)?,
        slice_of("depth", depth)?,
        slice_of("feat", feat)?,
    );
    let (gd, gf) = detached(py, || {
        pool_core::backward(g, d, f, shape, point_voxel, batches)
    })?;
    Ok(PoolGradResult {
        depth: array(py, depth.shape(), gd)?.into_any(),
        feat: array(py, feat.shape(), gf)?.into_any(),
    })
}

/// The gradients of [`frustum_pool`] for the `(batches, C, cells)` output gradient `grad`.
#[pyfunction]
pub(crate) fn frustum_pool_backward<'py>(
    py: Python<'py>,
    grad: Floats<'py>,
    depth: Floats<'py>,
    feat: Floats<'py>,
    point_voxel: PyReadonlyArrayDyn<'py, i64>,
) -> PyResult<PoolGradResult> {
    let v = slice_of("point_voxel", &point_voxel)?;
    match (&grad, &depth, &feat) {
        (Floats::F32(g), Floats::F32(d), Floats::F32(f)) => pool_backward_typed(py, g, d, f, v),
        (Floats::F64(g), Floats::F64(d), Floats::F64(f)) => pool_backward_typed(py, g, d, f, v),
        _ => Err(invalid(
            "arguments 'grad', 'depth', 'feat': must have the same dtype".into(),
        )),
    }
}
