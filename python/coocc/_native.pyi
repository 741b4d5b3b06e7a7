"""Typed stubs of the Rust extension module (kept honest by mypy.stubtest in the tests)."""

from collections.abc import Sequence
from typing import Any, final

import numpy as np
import numpy.typing as npt

__all__ = [
    "ArgsortResult",
    "InvalidArgumentError",
    "KernelMapResult",
    "KnnResult",
    "LovaszResult",
    "PoolGradResult",
    "PoolPlanResult",
    "RaySamplesResult",
    "RaycastResult",
    "RequestTooLargeError",
    "VoxelizeResult",
    "Voxelizer",
    "__version__",
    "argsort_descending",
    "buffer_address",
    "frustum_pool",
    "frustum_pool_backward",
    "frustum_pool_plan",
    "knn_radius",
    "lovasz_weights",
    "num_threads",
    "ray_samples",
    "raycast",
    "raycast_traversed",
    "sparse_kernel_map",
    "voxelize",
]

__version__: str

class InvalidArgumentError(ValueError): ...
class RequestTooLargeError(ValueError): ...

@final
class VoxelizeResult:
    @property
    def point_voxel(self) -> npt.NDArray[np.int64]: ...
    @property
    def coords(self) -> npt.NDArray[np.int32]: ...
    @property
    def batch(self) -> npt.NDArray[np.int32]: ...
    @property
    def counts(self) -> npt.NDArray[np.int32]: ...
    @property
    def mean(self) -> npt.NDArray[np.float32]: ...
    @property
    def max(self) -> npt.NDArray[np.float32] | None: ...
    @property
    def voxels(self) -> npt.NDArray[np.float32] | None: ...
    @property
    def grid_shape(self) -> tuple[int, int, int]: ...

@final
class KnnResult:
    @property
    def indices(self) -> npt.NDArray[np.int64]: ...
    @property
    def distances(self) -> npt.NDArray[np.float32]: ...

@final
class RaySamplesResult:
    @property
    def depths(self) -> npt.NDArray[np.float32]: ...
    @property
    def points(self) -> npt.NDArray[np.float32]: ...
    @property
    def deltas(self) -> npt.NDArray[np.float32]: ...
    @property
    def directions(self) -> npt.NDArray[np.float32]: ...
    @property
    def depth_to_distance(self) -> npt.NDArray[np.float32]: ...
    @property
    def origins(self) -> npt.NDArray[np.float32]: ...
    @property
    def valid(self) -> npt.NDArray[np.bool_] | None: ...
    @property
    def grid(self) -> npt.NDArray[np.float32] | None: ...

@final
class RaycastResult:
    @property
    def distance(self) -> npt.NDArray[np.float32]: ...
    @property
    def label(self) -> npt.NDArray[np.uint8]: ...
    @property
    def voxel(self) -> npt.NDArray[np.int32]: ...
    @property
    def face(self) -> npt.NDArray[np.int8]: ...

@final
class ArgsortResult:
    @property
    def indices(self) -> npt.NDArray[np.int64]: ...

@final
class Voxelizer:
    def __new__(
        cls,
        voxel_size: Sequence[float],
        pc_range: Sequence[float],
        max_points: int | None = None,
        max_voxels: int | None = None,
        with_max: bool = False,
    ) -> Voxelizer: ...
    @property
    def grid_shape(self) -> tuple[int, int, int]: ...
    def __call__(
        self, points: npt.NDArray[np.float32], batch: npt.NDArray[np.int64] | None = None
    ) -> VoxelizeResult: ...

def voxelize(
    points: npt.NDArray[np.float32],
    voxel_size: Sequence[float],
    pc_range: Sequence[float],
    batch: npt.NDArray[np.int64] | None = None,
    max_points: int | None = None,
    max_voxels: int | None = None,
    with_max: bool = False,
) -> VoxelizeResult: ...
def knn_radius(
    queries: npt.NDArray[np.float32],
    refs: npt.NDArray[np.float32],
    k: int,
    radius: float,
    query_batch: npt.NDArray[np.int64] | None = None,
    ref_batch: npt.NDArray[np.int64] | None = None,
    backend: str = "auto",
    cell_size: float | None = None,
) -> KnnResult: ...
def ray_samples(
    intrinsics: npt.NDArray[np.float32],
    cam_to_lidar: npt.NDArray[np.float32],
    image_size: tuple[int, int],
    downsample: int,
    n_samples: int,
    near: float,
    far: float,
    post_transform: npt.NDArray[np.float32] | None = None,
    pc_range: Sequence[float] | None = None,
    with_grid: bool = False,
) -> RaySamplesResult: ...
def raycast(
    labels: npt.NDArray[np.uint8],
    grid_origin: Sequence[float],
    voxel_size: Sequence[float],
    origins: npt.NDArray[np.float32],
    directions: npt.NDArray[np.float32],
    max_distance: float = ...,
) -> RaycastResult: ...
def raycast_traversed(
    labels: npt.NDArray[np.uint8],
    grid_origin: Sequence[float],
    voxel_size: Sequence[float],
    origins: npt.NDArray[np.float32],
    directions: npt.NDArray[np.float32],
    max_distance: float = ...,
) -> npt.NDArray[np.uint8]: ...

@final
class KernelMapResult:
    @property
    def out_coords(self) -> npt.NDArray[np.int32]: ...
    @property
    def out_shape(self) -> tuple[int, int, int]: ...
    @property
    def in_rows(self) -> npt.NDArray[np.int64]: ...
    @property
    def out_rows(self) -> npt.NDArray[np.int64]: ...
    @property
    def starts(self) -> npt.NDArray[np.int64]: ...

@final
class LovaszResult:
    @property
    def weights(self) -> npt.NDArray[np.float32]: ...

def lovasz_weights(
    errors: npt.NDArray[np.float32], labels: npt.NDArray[np.int64]
) -> LovaszResult: ...
def argsort_descending(values: npt.NDArray[np.float32]) -> ArgsortResult: ...
def sparse_kernel_map(
    coords: npt.NDArray[np.int32],
    batch_size: int,
    spatial_shape: Sequence[int],
    kernel_size: Sequence[int],
    stride: Sequence[int],
    padding: Sequence[int],
    dilation: Sequence[int],
    subm: bool,
) -> KernelMapResult: ...

@final
class PoolPlanResult:
    @property
    def order(self) -> npt.NDArray[np.int64]: ...
    @property
    def starts(self) -> npt.NDArray[np.int64]: ...
    @property
    def voxels(self) -> npt.NDArray[np.int64]: ...

@final
class PoolGradResult:
    @property
    def depth(self) -> npt.NDArray[np.floating[Any]]: ...
    @property
    def feat(self) -> npt.NDArray[np.floating[Any]]: ...

def frustum_pool_plan(point_voxel: npt.NDArray[np.int64], n_voxels: int) -> PoolPlanResult: ...
def frustum_pool(
    depth: npt.NDArray[np.floating[Any]],
    feat: npt.NDArray[np.floating[Any]],
    order: npt.NDArray[np.int64],
    starts: npt.NDArray[np.int64],
    voxels: npt.NDArray[np.int64],
    n_voxels: int,
    batches: int,
) -> npt.NDArray[np.floating[Any]]: ...
def frustum_pool_backward(
    grad: npt.NDArray[np.floating[Any]],
    depth: npt.NDArray[np.floating[Any]],
    feat: npt.NDArray[np.floating[Any]],
    point_voxel: npt.NDArray[np.int64],
) -> PoolGradResult: ...
def buffer_address(arr: npt.NDArray[np.float32]) -> int: ...
def num_threads() -> int: ...
