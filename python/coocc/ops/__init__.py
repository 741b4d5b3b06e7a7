"""Geometry kernels: Rust (rayon) for numpy arrays and CPU tensors, torch twins with the
same semantics for CUDA tensors (``engine="torch"`` forces the twin anywhere).

- :func:`voxelize` — LiDAR voxelization, dynamic (mean/max) and hard (padded); its
  reusable form :class:`Voxelizer` keeps the buffers between calls.
- :func:`knn_radius` — exact radius-bounded KNN (grid, KD-tree, brute force).
- :func:`ray_samples` — pixel-centre ray samples for volume rendering, and
  :func:`sample_volume`, the trilinear lookup of a (B, C, X, Y, Z) volume at them.
- :func:`raycast` — first solid voxel along rays through a label volume (DDA), for
  the synthetic sensors; :func:`traversed`, the voxels rays observe (numpy only).
- :func:`argsort_descending` — row-wise descending argsort (radix).
- :func:`lovasz_weights` — the Lovasz-softmax loss's per-element weights (its gradient).
- :func:`kernel_map` — the rulebook of a sparse 3D convolution (:mod:`coocc.sparse`).
- :func:`frustum_pool` — the lift-splat sum of depth × feature per voxel, without the
  outer product, on the :func:`frustum_pool_plan` of the frustum's voxels.

Every op validates its arguments before it picks an engine, so both engines raise the
same errors: ``TypeError`` for a wrong type or dtype, :class:`InvalidArgumentError` for
a value the kernels cannot work with and :class:`RequestTooLargeError` for a valid
request beyond the kernels' index space (both ``ValueError``), each naming the argument.
"""

from coocc.ops._arrays import InvalidArgumentError, RequestTooLargeError
from coocc.ops.knn import Neighbours, knn_radius
from coocc.ops.lovasz import lovasz_weights
from coocc.ops.pool import PoolPlan, frustum_pool, frustum_pool_plan
from coocc.ops.raycast import RayHits, raycast, traversed
from coocc.ops.rays import RaySamples, ray_samples, sample_volume
from coocc.ops.sort import argsort_descending
from coocc.ops.sparse_map import KernelMap, kernel_map
from coocc.ops.voxelize import Voxelizer, Voxels, grid_shape, voxelize

__all__ = [
    "InvalidArgumentError",
    "KernelMap",
    "Neighbours",
    "PoolPlan",
    "RayHits",
    "RaySamples",
    "RequestTooLargeError",
    "Voxelizer",
    "Voxels",
    "argsort_descending",
    "frustum_pool",
    "frustum_pool_plan",
    "grid_shape",
    "kernel_map",
    "knn_radius",
    "lovasz_weights",
    "ray_samples",
    "raycast",
    "sample_volume",
    "traversed",
    "voxelize",
]
