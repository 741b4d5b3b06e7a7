//! Voxelization: the one-shot `voxelize` and the `Voxelizer` that keeps its buffers
//! between calls, lending them to numpy.

use coocc_kernels::voxelize::{self as voxel, VoxelGrid, VoxelizeOptions};
use numpy::ndarray::{ArrayViewMutD, IxDyn};
use numpy::{Element, PyArray, PyArrayDyn, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;

use crate::arrays::{array, require_shape, slice_of};
use crate::errors::{detached, invalid, PyKernelError};

/// The named result of a voxelization: each field is read by name on the Python side,
/// so two outputs of one shape and dtype cannot be swapped unnoticed.
#[pyclass(frozen, get_all, module = "coocc._native")]
pub(crate) struct VoxelizeResult {
    point_voxel: Py<PyArrayDyn<i64>>,
    coords: Py<PyArrayDyn<i32>>,
    batch: Py<PyArrayDyn<i32>>,
    counts: Py<PyArrayDyn<i32>>,
    mean: Py<PyArrayDyn<f32>>,
    max: Option<Py<PyArrayDyn<f32>>>,
    voxels: Option<Py<PyArrayDyn<f32>>>,
    grid_shape: (u64, u64, u64),
}

/// Flat `(N, F)` points, their row width F and the optional `(N,)` batch ids.
pub(crate) type PointsAndBatch<'a> = (&'a [f32], usize, Option<&'a [i64]>);

/// The `(N, F)` points of a voxelization as a flat slice with its row width, and the
/// optional `(N,)` batch ids.
pub(crate) fn points_and_batch<'a>(
    points: &'a PyReadonlyArrayDyn<'_, f32>,
    batch: Option<&'a PyReadonlyArrayDyn<'_, i64>>,
) -> PyResult<PointsAndBatch<'a>> {
    if points.ndim() != 2 {
        return Err(invalid(format!(
            "argument 'points': expected shape (n, f), got {:?}",
            points.shape()
        )));
    }
    let pts = slice_of("points", points)?;
    let b = match batch {
        Some(b) => {
            require_shape("batch", b, 1, &[])?;
            Some(slice_of("batch", b)?)
        }
        None => None,
    };
    Ok((pts, points.shape()[1], b))
}

/// Voxelize `(N, F)` float32 points.
#[pyfunction]
#[pyo3(signature = (points, voxel_size, pc_range, batch=None, max_points=None, max_voxels=None, with_max=false))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn voxelize<'py>(
    py: Python<'py>,
    points: PyReadonlyArrayDyn<'py, f32>,
    voxel_size: [f64; 3],
    pc_range: [f64; 6],
    batch: Option<PyReadonlyArrayDyn<'py, i64>>,
    max_points: Option<usize>,
    max_voxels: Option<usize>,
    with_max: bool,
) -> PyResult<VoxelizeResult> {
    let (pts, f, b) = points_and_batch(&points, batch.as_ref())?;
    let options = VoxelizeOptions {
        max_points_per_voxel: max_points,
        max_voxels,
        with_max,
    };
    let (v, dims) = detached(py, || {
        let grid = VoxelGrid::new(voxel_size, pc_range)?;
        Ok((voxel::voxelize(pts, f, &grid, b, &options)?, grid.dims))
    })?;
    let m = v.counts.len();
    Ok(VoxelizeResult {
        point_voxel: array(py, &[v.point_voxel.len()], v.point_voxel)?,
        coords: array(py, &[m, 3], v.coords)?,
        batch: array(py, &[m], v.batch)?,
        counts: array(py, &[m], v.counts)?,
        mean: array(py, &[m, f], v.mean)?,
        max: v.max.map(|x| array(py, &[m, f], x)).transpose()?,
        voxels: v
            .padded
            .map(|x| array(py, &[m, max_points.unwrap_or(0), f], x))
            .transpose()?,
        grid_shape: (dims[0], dims[1], dims[2]),
    })
}

/// Output sets a voxelizer keeps: with two, a loop that still holds the previous result
/// while it computes the next one reuses buffers on every call.
pub(crate) const KEPT_OUTPUT_SETS: usize = 2;

/// The outputs of one `Voxelizer` call, lent to numpy as the base object of that result's
/// arrays (views and tensors made from them keep those alive, and so this). While any of
/// them is alive the buffers are left alone; once only the voxelizer refers to the set, a
/// later call writes its next result into the same memory.
#[pyclass(module = "coocc._native")]
pub(crate) struct VoxelBuffers {
    voxels: voxel::Voxels,
}

/// Voxelization of one grid with fixed caps that keeps its buffers between calls.
#[pyclass(name = "Voxelizer", module = "coocc._native")]
pub(crate) struct PyVoxelizer {
    core: voxel::Voxelizer,
    sets: Vec<Py<VoxelBuffers>>,
}

/// `data` as a numpy array of `shape` whose base object is `base`, without a copy.
pub(crate) fn lend<T: Element>(
    base: &Bound<'_, PyAny>,
    shape: &[usize],
    data: &mut [T],
) -> PyResult<Py<PyArrayDyn<T>>> {
    let view = ArrayViewMutD::from_shape(IxDyn(shape), data)
        .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
    // SAFETY: `base` owns `data` and the array keeps `base` alive; the data is written
    // again only when no array refers to `base` any more (see `VoxelBuffers`).
    Ok(unsafe { PyArray::borrow_from_array(&view, base.clone()) }.unbind())
}

/// Whether `obj` is free: nothing but the reference passed in refers to it.
pub(crate) fn only_reference<T>(_py: Python<'_>, obj: &Py<T>) -> bool {
    // SAFETY: `obj` is alive, and holding `Python` means the GIL is held.
    unsafe { pyo3::ffi::Py_REFCNT(obj.as_ptr()) == 1 }
}

#[pymethods]
impl PyVoxelizer {
    #[new]
    #[pyo3(signature = (voxel_size, pc_range, max_points=None, max_voxels=None, with_max=false))]
    fn new(
        voxel_size: [f64; 3],
        pc_range: [f64; 6],
        max_points: Option<usize>,
        max_voxels: Option<usize>,
        with_max: bool,
    ) -> PyResult<Self> {
        let options = VoxelizeOptions {
            max_points_per_voxel: max_points,
            max_voxels,
            with_max,
        };
        let grid = VoxelGrid::new(voxel_size, pc_range).map_err(PyKernelError::from)?;
        let core = voxel::Voxelizer::new(grid, options).map_err(PyKernelError::from)?;
        Ok(Self {
            core,
            sets: Vec::new(),
        })
    }

    #[getter]
    fn grid_shape(&self) -> (u64, u64, u64) {
        let d = self.core.grid().dims;
        (d[0], d[1], d[2])
    }

    /// Voxelize `(N, F)` float32 points; the result equals `voxelize`'s with the same
    /// grid and caps.
    #[pyo3(signature = (points, batch=None))]
    fn __call__<'py>(
        &mut self,
        py: Python<'py>,
        points: PyReadonlyArrayDyn<'py, f32>,
        batch: Option<PyReadonlyArrayDyn<'py, i64>>,
    ) -> PyResult<VoxelizeResult> {
        let (pts, f, b) = points_and_batch(&points, batch.as_ref())?;
        let set = match self.sets.iter().position(|s| only_reference(py, s)) {
            Some(i) => self.sets[i].clone_ref(py),
            None => {
                if self.sets.len() >= KEPT_OUTPUT_SETS {
                    self.sets.remove(0);
                }
                let s = Py::new(
                    py,
                    VoxelBuffers {
                        voxels: voxel::Voxels::default(),
                    },
                )?;
                self.sets.push(s.clone_ref(py));
                s
            }
        };
        let mut out = std::mem::take(&mut set.borrow_mut(py).voxels);
        let core = &mut self.core;
        let result = detached(py, || core.run_into(pts, f, b, &mut out));
        let mut guard = set.borrow_mut(py);
        guard.voxels = out;
        result?;
        let base = set.bind(py).clone().into_any();
        let v = &mut guard.voxels;
        let m = v.counts.len();
        let mp = self.core.options().max_points_per_voxel.unwrap_or(0);
        let dims = self.core.grid().dims;
        Ok(VoxelizeResult {
            point_voxel: lend(&base, &[v.point_voxel.len()], &mut v.point_voxel)?,
            coords: lend(&base, &[m, 3], &mut v.coords)?,
            batch: lend(&base, &[m], &mut v.batch)?,
            counts: lend(&base, &[m], &mut v.counts)?,
            mean: lend(&base, &[m, f], &mut v.mean)?,
            max: v
                .max
                .as_mut()
                .map(|x| lend(&base, &[m, f], x))
                .transpose()?,
            voxels: v
                .padded
                .as_mut()
                .map(|x| lend(&base, &[m, mp, f], x))
                .transpose()?,
            grid_shape: (dims[0], dims[1], dims[2]),
        })
    }
}
