//! `coocc._native`: thin pyo3 bindings over `coocc-kernels`.
//!
//! Inputs are borrowed zero-copy from C-contiguous numpy arrays; outputs are Rust
//! vectors handed to numpy without a copy. Every kernel runs with the GIL released,
//! and neither a kernel error nor a panic escapes as anything but a Python exception.

use std::panic::{catch_unwind, AssertUnwindSafe};

use coocc_kernels::knn::{self as knn_core, Backend, KnnParams};
use coocc_kernels::pool::{self as pool_core, FrustumShape, PlanView, PoolFloat};
use coocc_kernels::raycast::{self as raycast_core, LabelVolume};
use coocc_kernels::rays::{self as rays_core, RayConfig};
use coocc_kernels::sparse::{self, ConvGeometry};
use coocc_kernels::voxelize::{self as voxel, VoxelGrid, VoxelizeOptions};
use coocc_kernels::KernelError;
use numpy::ndarray::{ArrayD, IxDyn};
use numpy::{Element, IntoPyArray, PyArrayDyn, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::create_exception;
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;

// jemalloc keeps freed pages for reuse, so the large buffers a kernel allocates on every
// call do not page-fault afresh each time (glibc returns them to the OS at once).
coocc_kernels::jemalloc_global_allocator!();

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
struct PyKernelError(KernelError);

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

fn invalid(message: String) -> PyErr {
    InvalidArgumentError::new_err(message)
}

/// Runs `f` with the GIL released; kernel errors become the exception of their kind and
/// a panic (a bug) becomes RuntimeError instead of aborting the interpreter.
fn detached<T: Send>(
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

/// The contiguous buffer of `arr`, or ValueError naming the argument.
fn slice_of<'a, T: Element>(name: &str, arr: &'a PyReadonlyArrayDyn<'_, T>) -> PyResult<&'a [T]> {
    arr.as_slice().map_err(|_| {
        invalid(format!(
            "argument '{name}': array must be C-contiguous (use numpy.ascontiguousarray)"
        ))
    })
}

fn require_shape(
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

fn array<T: Element>(py: Python<'_>, shape: &[usize], data: Vec<T>) -> PyResult<Py<PyArrayDyn<T>>> {
    let a = ArrayD::from_shape_vec(IxDyn(shape), data)
        .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
    Ok(a.into_pyarray(py).unbind())
}

/// The named results of the kernels: each field is read by name on the Python side,
/// so two outputs of one shape and dtype cannot be swapped unnoticed.
#[pyclass(frozen, get_all, module = "coocc._native")]
struct VoxelizeResult {
    point_voxel: Py<PyArrayDyn<i64>>,
    coords: Py<PyArrayDyn<i32>>,
    batch: Py<PyArrayDyn<i32>>,
    counts: Py<PyArrayDyn<i32>>,
    mean: Py<PyArrayDyn<f32>>,
    max: Option<Py<PyArrayDyn<f32>>>,
    voxels: Option<Py<PyArrayDyn<f32>>>,
    grid_shape: (u64, u64, u64),
}

#[pyclass(frozen, get_all, module = "coocc._native")]
struct KnnResult {
    indices: Py<PyArrayDyn<i64>>,
    distances: Py<PyArrayDyn<f32>>,
}

#[pyclass(frozen, get_all, module = "coocc._native")]
struct RaySamplesResult {
    depths: Py<PyArrayDyn<f32>>,
    points: Py<PyArrayDyn<f32>>,
    deltas: Py<PyArrayDyn<f32>>,
    directions: Py<PyArrayDyn<f32>>,
    depth_to_distance: Py<PyArrayDyn<f32>>,
    origins: Py<PyArrayDyn<f32>>,
    valid: Option<Py<PyArrayDyn<bool>>>,
    grid: Option<Py<PyArrayDyn<f32>>>,
}

#[pyclass(frozen, get_all, module = "coocc._native")]
struct RaycastResult {
    distance: Py<PyArrayDyn<f32>>,
    label: Py<PyArrayDyn<u8>>,
    voxel: Py<PyArrayDyn<i32>>,
    face: Py<PyArrayDyn<i8>>,
}

#[pyclass(frozen, get_all, module = "coocc._native")]
struct ArgsortResult {
    indices: Py<PyArrayDyn<i64>>,
}

#[pyclass(frozen, get_all, module = "coocc._native")]
struct LovaszResult {
    weights: Py<PyArrayDyn<f32>>,
}

#[pyclass(frozen, get_all, module = "coocc._native")]
struct KernelMapResult {
    out_coords: Py<PyArrayDyn<i32>>,
    out_shape: (usize, usize, usize),
    in_rows: Py<PyArrayDyn<i64>>,
    out_rows: Py<PyArrayDyn<i64>>,
    starts: Py<PyArrayDyn<i64>>,
}

/// Flat `(N, F)` points, their row width F and the optional `(N,)` batch ids.
type PointsAndBatch<'a> = (&'a [f32], usize, Option<&'a [i64]>);

/// The `(N, F)` points of a voxelization as a flat slice with its row width, and the
/// optional `(N,)` batch ids.
fn points_and_batch<'a>(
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
fn voxelize<'py>(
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

// --- Reusable voxelization (`coocc.ops.Voxelizer`) ------------------------------------

use numpy::ndarray::ArrayViewMutD;
use numpy::PyArray;

/// Output sets a voxelizer keeps: with two, a loop that still holds the previous result
/// while it computes the next one reuses buffers on every call.
const KEPT_OUTPUT_SETS: usize = 2;

/// The outputs of one `Voxelizer` call, lent to numpy as the base object of that result's
/// arrays (views and tensors made from them keep those alive, and so this). While any of
/// them is alive the buffers are left alone; once only the voxelizer refers to the set, a
/// later call writes its next result into the same memory.
#[pyclass(module = "coocc._native")]
struct VoxelBuffers {
    voxels: voxel::Voxels,
}

/// Voxelization of one grid with fixed caps that keeps its buffers between calls.
#[pyclass(name = "Voxelizer", module = "coocc._native")]
struct PyVoxelizer {
    core: voxel::Voxelizer,
    sets: Vec<Py<VoxelBuffers>>,
}

/// `data` as a numpy array of `shape` whose base object is `base`, without a copy.
fn lend<T: Element>(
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
fn only_reference<T>(_py: Python<'_>, obj: &Py<T>) -> bool {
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

// --- end of reusable voxelization ------------------------------------------------------

fn parse_backend(name: &str) -> PyResult<Backend> {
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
fn knn_radius<'py>(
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

/// Ray samples for `(N, 3, 3)` intrinsics and `(N, 4, 4)` cam_to_lidar.
#[pyfunction]
#[pyo3(signature = (intrinsics, cam_to_lidar, image_size, downsample, n_samples, near, far, post_transform=None, pc_range=None, with_grid=false))]
#[allow(clippy::too_many_arguments)]
fn ray_samples<'py>(
    py: Python<'py>,
    intrinsics: PyReadonlyArrayDyn<'py, f32>,
    cam_to_lidar: PyReadonlyArrayDyn<'py, f32>,
    image_size: (usize, usize),
    downsample: usize,
    n_samples: usize,
    near: f32,
    far: f32,
    post_transform: Option<PyReadonlyArrayDyn<'py, f32>>,
    pc_range: Option<[f64; 6]>,
    with_grid: bool,
) -> PyResult<RaySamplesResult> {
    require_shape("intrinsics", &intrinsics, 3, &[3, 3])?;
    require_shape("cam_to_lidar", &cam_to_lidar, 3, &[4, 4])?;
    let k = slice_of("intrinsics", &intrinsics)?;
    let t = slice_of("cam_to_lidar", &cam_to_lidar)?;
    let post = match &post_transform {
        Some(p) => {
            require_shape("post_transform", p, 3, &[3, 3])?;
            Some(slice_of("post_transform", p)?)
        }
        None => None,
    };
    let cfg = RayConfig {
        image_hw: [image_size.0, image_size.1],
        downsample,
        n_samples,
        near,
        far,
        volume: pc_range,
        with_grid,
    };
    let out = detached(py, || rays_core::ray_samples(k, t, post, &cfg))?;
    let [n, h, w, s] = [
        out.num_cameras,
        out.rays_hw[0],
        out.rays_hw[1],
        out.n_samples,
    ];
    Ok(RaySamplesResult {
        depths: array(py, &[s], out.depths)?,
        points: array(py, &[n, h, w, s, 3], out.points)?,
        deltas: array(py, &[n, h, w, s], out.deltas)?,
        directions: array(py, &[n, h, w, 3], out.directions)?,
        depth_to_distance: array(py, &[n, h, w], out.depth_to_distance)?,
        origins: array(py, &[n, h, w, 3], out.origins)?,
        valid: out.valid.map(|v| array(py, &[n, h, w, s], v)).transpose()?,
        grid: out
            .grid
            .map(|g| array(py, &[n, h, w, s, 3], g))
            .transpose()?,
    })
}

/// The checked arguments of the ray kernels: the volume's dims and the label, origin and
/// direction slices.
type VolumeAndRays<'a> = ([usize; 3], &'a [u8], &'a [f32], &'a [f32]);

fn volume_and_rays<'a>(
    labels: &'a PyReadonlyArrayDyn<'_, u8>,
    origins: &'a PyReadonlyArrayDyn<'_, f32>,
    directions: &'a PyReadonlyArrayDyn<'_, f32>,
) -> PyResult<VolumeAndRays<'a>> {
    if labels.ndim() != 3 {
        return Err(invalid(format!(
            "argument 'labels': expected shape (X, Y, Z), got {:?}",
            labels.shape()
        )));
    }
    let dims = [labels.shape()[0], labels.shape()[1], labels.shape()[2]];
    require_shape("origins", origins, 2, &[3])?;
    require_shape("directions", directions, 2, &[3])?;
    Ok((
        dims,
        slice_of("labels", labels)?,
        slice_of("origins", origins)?,
        slice_of("directions", directions)?,
    ))
}

/// First solid voxel along each ray of an `(X, Y, Z)` uint8 label volume whose grid
/// starts at `grid_origin` with `voxel_size`.
#[pyfunction]
#[pyo3(signature = (labels, grid_origin, voxel_size, origins, directions, max_distance=f32::INFINITY))]
fn raycast<'py>(
    py: Python<'py>,
    labels: PyReadonlyArrayDyn<'py, u8>,
    grid_origin: [f64; 3],
    voxel_size: [f64; 3],
    origins: PyReadonlyArrayDyn<'py, f32>,
    directions: PyReadonlyArrayDyn<'py, f32>,
    max_distance: f32,
) -> PyResult<RaycastResult> {
    let (dims, l, o, d) = volume_and_rays(&labels, &origins, &directions)?;
    let hits = detached(py, || {
        let vol = LabelVolume::new(l, dims, grid_origin, voxel_size)?;
        raycast_core::raycast(&vol, o, d, max_distance)
    })?;
    let n = origins.shape()[0];
    Ok(RaycastResult {
        distance: array(py, &[n], hits.distance)?,
        label: array(py, &[n], hits.label)?,
        voxel: array(py, &[n, 3], hits.voxel)?,
        face: array(py, &[n], hits.face)?,
    })
}

/// Which voxels of an `(X, Y, Z)` uint8 label volume rays observe: (X, Y, Z) uint8 flags,
/// 1 for every voxel a ray passes through up to and including its first solid one.
#[pyfunction]
#[pyo3(signature = (labels, grid_origin, voxel_size, origins, directions, max_distance=f32::INFINITY))]
fn raycast_traversed<'py>(
    py: Python<'py>,
    labels: PyReadonlyArrayDyn<'py, u8>,
    grid_origin: [f64; 3],
    voxel_size: [f64; 3],
    origins: PyReadonlyArrayDyn<'py, f32>,
    directions: PyReadonlyArrayDyn<'py, f32>,
    max_distance: f32,
) -> PyResult<Py<PyArrayDyn<u8>>> {
    let (dims, l, o, d) = volume_and_rays(&labels, &origins, &directions)?;
    let seen = detached(py, || {
        let vol = LabelVolume::new(l, dims, grid_origin, voxel_size)?;
        raycast_core::traversed(&vol, o, d, max_distance)
    })?;
    array(py, &dims, seen)
}

/// Per row of a (R, N) float32 array, the column indices (int64) by descending value,
/// ties in ascending index order.
#[pyfunction]
fn argsort_descending<'py>(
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
fn lovasz_weights<'py>(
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

/// The kernel map of a sparse 3D convolution over `(N, 4)` int32 `(b, x, y, z)` sites.
#[pyfunction]
#[pyo3(signature = (coords, batch_size, spatial_shape, kernel_size, stride, padding, dilation, subm))]
#[allow(clippy::too_many_arguments)]
fn sparse_kernel_map<'py>(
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

#[pyclass(frozen, get_all, module = "coocc._native")]
struct PoolPlanResult {
    order: Py<PyArrayDyn<i64>>,
    starts: Py<PyArrayDyn<i64>>,
    voxels: Py<PyArrayDyn<i64>>,
}

#[pyclass(frozen, get_all, module = "coocc._native")]
struct PoolGradResult {
    depth: Py<PyAny>,
    feat: Py<PyAny>,
}

/// A float array of either precision (the pooling runs in both).
#[derive(FromPyObject)]
enum Floats<'py> {
    F32(PyReadonlyArrayDyn<'py, f32>),
    F64(PyReadonlyArrayDyn<'py, f64>),
}

/// The frustum layout of `(M, D, HW)` depth and `(M, HW, C)` features, checked.
fn frustum_shape(depth: &[usize], feat: &[usize]) -> PyResult<FrustumShape> {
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
fn frustum_pool_plan<'py>(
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

fn pool_forward_typed<'py, T: PoolFloat + Element>(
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
fn frustum_pool<'py>(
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

fn pool_backward_typed<'py, T: PoolFloat + Element>(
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
fn frustum_pool_backward<'py>(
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

/// Address of the buffer a kernel would read from `arr` (tests check it is the
/// caller's memory, i.e. that no copy was made on the way in).
#[pyfunction]
fn buffer_address(arr: PyReadonlyArrayDyn<'_, f32>) -> PyResult<usize> {
    Ok(slice_of("arr", &arr)?.as_ptr() as usize)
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
    m.add_class::<VoxelizeResult>()?;
    m.add_class::<PyVoxelizer>()?;
    m.add_class::<KnnResult>()?;
    m.add_class::<RaySamplesResult>()?;
    m.add_class::<RaycastResult>()?;
    m.add_class::<ArgsortResult>()?;
    m.add_class::<KernelMapResult>()?;
    m.add_class::<LovaszResult>()?;
    m.add_class::<PoolPlanResult>()?;
    m.add_class::<PoolGradResult>()?;
    m.add_function(wrap_pyfunction!(voxelize, m)?)?;
    m.add_function(wrap_pyfunction!(knn_radius, m)?)?;
    m.add_function(wrap_pyfunction!(ray_samples, m)?)?;
    m.add_function(wrap_pyfunction!(raycast, m)?)?;
    m.add_function(wrap_pyfunction!(raycast_traversed, m)?)?;
    m.add_function(wrap_pyfunction!(argsort_descending, m)?)?;
    m.add_function(wrap_pyfunction!(sparse_kernel_map, m)?)?;
    m.add_function(wrap_pyfunction!(lovasz_weights, m)?)?;
    m.add_function(wrap_pyfunction!(frustum_pool_plan, m)?)?;
    m.add_function(wrap_pyfunction!(frustum_pool, m)?)?;
    m.add_function(wrap_pyfunction!(frustum_pool_backward, m)?)?;
    m.add_function(wrap_pyfunction!(buffer_address, m)?)?;
    m.add_function(wrap_pyfunction!(num_threads, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
