"""Typed stubs of the Rust extension module (kept honest by mypy.stubtest in the tests)."""

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

__all__ = [
    "__version__",
    "argsort_descending",
    "buffer_address",
    "knn_radius",
    "num_threads",
    "ray_samples",
    "raycast",
    "voxelize",
]

__version__: str

def voxelize(
    points: npt.NDArray[np.float32],
    voxel_size: Sequence[float],
    pc_range: Sequence[float],
    batch: npt.NDArray[np.int64] | None = None,
    max_points: int | None = None,
    max_voxels: int | None = None,
    with_max: bool = False,
) -> tuple[
    npt.NDArray[np.int64],
    npt.NDArray[np.int32],
    npt.NDArray[np.int32],
    npt.NDArray[np.int32],
    npt.NDArray[np.float32],
    npt.NDArray[np.float32] | None,
    npt.NDArray[np.float32] | None,
]: ...
def knn_radius(
    queries: npt.NDArray[np.float32],
    refs: npt.NDArray[np.float32],
    k: int,
    radius: float,
    query_batch: npt.NDArray[np.int64] | None = None,
    ref_batch: npt.NDArray[np.int64] | None = None,
    backend: str = "auto",
    cell_size: float | None = None,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float32]]: ...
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
) -> tuple[
    npt.NDArray[np.float32],
    npt.NDArray[np.float32],
    npt.NDArray[np.float32],
    npt.NDArray[np.float32],
    npt.NDArray[np.float32],
    npt.NDArray[np.float32],
    npt.NDArray[np.bool_] | None,
    npt.NDArray[np.float32] | None,
]: ...
def raycast(
    labels: npt.NDArray[np.uint8],
    origin: Sequence[float],
    voxel_size: Sequence[float],
    origins: npt.NDArray[np.float32],
    directions: npt.NDArray[np.float32],
    max_distance: float = ...,
) -> tuple[
    npt.NDArray[np.float32],
    npt.NDArray[np.uint8],
    npt.NDArray[np.int32],
    npt.NDArray[np.int8],
]: ...
def argsort_descending(values: npt.NDArray[np.float32]) -> npt.NDArray[np.int64]: ...
def buffer_address(arr: npt.NDArray[np.float32]) -> int: ...
def num_threads() -> int: ...
