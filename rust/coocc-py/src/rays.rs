//! Rays: the rendering head's ray-frustum samples and ray casting through label volumes.

use coocc_kernels::raycast::{self as raycast_core, LabelVolume};
use coocc_kernels::rays::{self as rays_core, RayConfig};
use numpy::{PyArrayDyn, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::arrays::{array, require_shape, slice_of};
use crate::errors::{detached, invalid};

#[pyclass(frozen, get_all, module = "coocc._native")]
pub(crate) struct RaySamplesResult {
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
pub(crate) struct RaycastResult {
    distance: Py<PyArrayDyn<f32>>,
    label: Py<PyArrayDyn<u8>>,
    voxel: Py<PyArrayDyn<i32>>,
    face: Py<PyArrayDyn<i8>>,
}

/// Ray samples for `(N, 3, 3)` intrinsics and `(N, 4, 4)` cam_to_lidar.
#[pyfunction]
#[pyo3(signature = (intrinsics, cam_to_lidar, image_size, downsample, n_samples, near, far, post_transform=None, pc_range=None, with_grid=false))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn ray_samples<'py>(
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
pub(crate) type VolumeAndRays<'a> = ([usize; 3], &'a [u8], &'a [f32], &'a [f32]);

pub(crate) fn volume_and_rays<'a>(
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
pub(crate) fn raycast<'py>(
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
pub(crate) fn raycast_traversed<'py>(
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
