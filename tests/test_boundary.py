"""The boundary between Python and the kernels: bad input raises errors that name the
argument (in the Python layer and, for direct callers, in the native module), nothing is
copied on the way in, results do not depend on the thread count, and the stubs match."""

import json
import os
import subprocess
import sys
import textwrap
from typing import Any

import numpy as np
import pytest
import torch

from coocc import _native
from coocc.ops import _arrays, knn_radius, ray_samples, voxelize

PTS = np.zeros((4, 3), np.float32)
RANGE = [-1.0, -1.0, -1.0, 1.0, 1.0, 1.0]
K = np.array([[[100, 0, 32], [0, 100, 24], [0, 0, 1]]], np.float32)
T = np.eye(4, dtype=np.float32)[None]


def nan_points():
    p = PTS.copy()
    p[2, 1] = np.nan
    return p


KNN_BAD = [
    (dict(queries=PTS.astype(np.float64)), TypeError, "queries"),
    (dict(refs=np.zeros((4, 2), np.float32)), ValueError, "refs"),
    (dict(queries=np.zeros((2, 4, 3), np.float32)), ValueError, "queries"),
    (dict(queries=np.zeros((4, 6), np.float32)[:, ::2]), ValueError, "queries"),
    (dict(refs=nan_points()), ValueError, "refs"),
    (dict(queries=np.full((1, 3), np.inf, np.float32)), ValueError, "queries"),
    (dict(k=0), ValueError, "k"),
    (dict(k=2.5), TypeError, "k"),
    (dict(radius=0.0), ValueError, "radius"),
    (dict(radius=float("nan")), ValueError, "radius"),
    (dict(radius=-1.0), ValueError, "radius"),
    (dict(query_batch=np.zeros(4, np.int64)), ValueError, "ref_batch"),
    (
        dict(query_batch=np.zeros(3, np.int64), ref_batch=np.zeros(4, np.int64)),
        ValueError,
        "query_batch",
    ),
    (
        dict(query_batch=np.zeros(4, np.int32), ref_batch=np.zeros(4, np.int64)),
        TypeError,
        "query_batch",
    ),
    (
        dict(query_batch=np.zeros(4, np.int64), ref_batch=-np.ones(4, np.int64)),
        ValueError,
        "ref_batch",
    ),
    (dict(backend="octree"), ValueError, "backend"),
    (dict(engine="cuda"), ValueError, "engine"),
    (dict(backend="grid", cell_size=0.01), ValueError, "cell_size"),
    (dict(refs=torch.zeros(4, 3)), TypeError, "refs"),
    (dict(queries=[[0.0, 0.0, 0.0]]), TypeError, "queries"),
]


@pytest.mark.parametrize(("override", "exc", "name"), KNN_BAD)
def test_knn_bad_input_names_the_argument(override, exc, name):
    args = dict(queries=PTS, refs=PTS, k=2, radius=1.0) | override
    with pytest.raises(exc, match=f"'{name}'"):
        knn_radius(**args)


VOX_BAD = [
    (dict(points=PTS.astype(np.float16)), TypeError, "points"),
    (dict(points=np.zeros((4, 2), np.float32)), ValueError, "points"),
    (dict(points=np.zeros(12, np.float32)), ValueError, "points"),
    (dict(points=nan_points()), ValueError, "points"),
    (dict(points=np.asfortranarray(np.zeros((4, 4), np.float32))), ValueError, "points"),
    (dict(voxel_size=[0.1, 0.0, 0.1]), ValueError, "voxel_size"),
    (dict(voxel_size=[0.1, 0.1]), ValueError, "voxel_size"),
    (dict(voxel_size=[0.1, float("nan"), 0.1]), ValueError, "voxel_size"),
    (dict(pc_range=[1, -1, -1, -1, 1, 1]), ValueError, "pc_range"),
    (dict(pc_range=[0, 0, 0, 1, 1]), ValueError, "pc_range"),
    (dict(max_points=0), ValueError, "max_points"),
    (dict(max_voxels=-3), ValueError, "max_voxels"),
    (dict(batch=np.zeros(3, np.int64)), ValueError, "batch"),
    (dict(batch=np.full(4, -1, np.int64)), ValueError, "batch"),
]


@pytest.mark.parametrize(("override", "exc", "name"), VOX_BAD)
def test_voxelize_bad_input_names_the_argument(override, exc, name):
    args = dict(points=PTS, voxel_size=[0.5, 0.5, 0.5], pc_range=RANGE) | override
    points = args.pop("points")
    for engine in ("native", "torch"):
        with pytest.raises(exc, match=f"'{name}'"):
            voxelize(points, engine=engine, **args)


RAY_BAD = [
    (dict(intrinsics=K.astype(np.float64)), TypeError, "intrinsics"),
    (dict(intrinsics=np.zeros((1, 3, 3), np.float32)), ValueError, "intrinsics"),
    (dict(intrinsics=np.full((1, 3, 3), np.nan, np.float32)), ValueError, "intrinsics"),
    (dict(cam_to_lidar=np.eye(4, dtype=np.float32)[None] * 2), ValueError, "cam_to_lidar"),
    (dict(cam_to_lidar=np.zeros((2, 4, 4), np.float32)), ValueError, "cam_to_lidar"),
    (dict(image_size=(8, 64)), ValueError, "image_size"),
    (dict(image_size=(48,)), ValueError, "image_size"),
    (dict(downsample=0), ValueError, "downsample"),
    (dict(n_samples=1), ValueError, "n_samples"),
    (dict(near=-1.0), ValueError, "near"),
    (dict(far=0.5), ValueError, "far"),
    (dict(pc_range=[0, 0, 0, 0, 1, 1]), ValueError, "pc_range"),
    (dict(post_transform=np.zeros((1, 3, 3), np.float32)), ValueError, "post_transform"),
]


@pytest.mark.parametrize(("override", "exc", "name"), RAY_BAD)
def test_ray_samples_bad_input_names_the_argument(override, exc, name):
    args = dict(intrinsics=K, cam_to_lidar=T, image_size=(48, 64), n_samples=4, near=1.0, far=5.0)
    args |= override
    for engine in ("native", "torch"):
        with pytest.raises(exc, match=f"'{name}'"):
            ray_samples(engine=engine, **args)


def test_native_module_validates_on_its_own():
    """Direct callers of coocc._native get the same named errors from Rust."""
    with pytest.raises(ValueError, match="'refs'"):
        _native.knn_radius(PTS, nan_points(), 2, 1.0)
    with pytest.raises(ValueError, match="'radius'"):
        _native.knn_radius(PTS, PTS, 2, -1.0)
    with pytest.raises(ValueError, match="'queries'"):
        _native.knn_radius(np.zeros((6, 4), np.float32)[:, :3], PTS, 2, 1.0)
    with pytest.raises(ValueError, match="'voxel_size'"):
        _native.voxelize(PTS, [0.0, 1.0, 1.0], RANGE)
    with pytest.raises(ValueError, match="'pc_range'"):
        _native.voxelize(PTS, [1.0, 1.0, 1.0], [0, 0, 0, -1, 1, 1])
    with pytest.raises(ValueError, match="'points'"):
        _native.voxelize(nan_points(), [1.0, 1.0, 1.0], RANGE)
    with pytest.raises(ValueError, match="'intrinsics'"):
        _native.ray_samples(np.zeros((1, 3, 3), np.float32), T, (48, 64), 16, 4, 1.0, 5.0)
    with pytest.raises(ValueError, match="'backend'"):
        _native.knn_radius(PTS, PTS, 2, 1.0, backend="nope")
    with pytest.raises(TypeError):
        _native.knn_radius(PTS.astype(np.float64), PTS, 2, 1.0)


def test_huge_sparse_range_does_not_allocate_a_dense_grid():
    """Two refs 10^6 voxels apart per axis: 10^18 cells; the grid must stay sparse."""
    refs = np.array([[0, 0, 0], [1e6, 1e6, 1e6], [1, 0, 0]], np.float32)
    q = np.array([[0.5, 0, 0], [1e6, 1e6, 1e6 - 2]], np.float32)
    res = knn_radius(q, refs, 2, 2.0, backend="grid")
    assert res.indices.tolist() == [[0, 2], [1, -1]]
    # Voxelization sorts keys instead of allocating the grid: 8e15 cells are fine...
    one = np.array([[0.0, 0.0, 0.0]], np.float32)
    v = voxelize(one, 1e-2, [-1e3, -1e3, -1e3, 1e3, 1e3, 1e3])
    assert v.grid_shape == (200_000,) * 3 and v.coords.tolist() == [[100_000] * 3]
    # ...but a grid whose keys would overflow is refused, by both paths.
    for engine in ("native", "torch"):
        with pytest.raises(ValueError, match="'voxel_size'"):
            voxelize(one, 1e-4, [-1e3, -1e3, -1e3, 1e3, 1e3, 1e3], engine=engine)
    with pytest.raises(ValueError, match="'voxel_size'"):
        _native.voxelize(one, [1e-4] * 3, [-1e3, -1e3, -1e3, 1e3, 1e3, 1e3])


def test_contiguous_inputs_reach_rust_without_a_copy():
    arr = np.random.default_rng(0).random((1000, 3), dtype=np.float32)
    assert _native.buffer_address(arr) == arr.ctypes.data
    tensor = torch.from_numpy(arr.copy())
    view = _arrays.to_numpy(tensor)
    assert _native.buffer_address(view) == tensor.data_ptr()
    # The public path hands the caller's buffer on unchanged.
    checked = _arrays.check_array("points", tensor, np.float32, (None, 3))
    assert _native.buffer_address(_arrays.to_numpy(checked)) == tensor.data_ptr()
    # Outputs are handed to Python without a copy, so they are writeable and own no view.
    res = knn_radius(arr, arr, 2, 0.1)
    assert res.indices.flags.writeable and res.indices.flags.c_contiguous


RUN_ALL = textwrap.dedent(
    """
    import hashlib, json, numpy as np
    from coocc import _native
    from coocc.ops import knn_radius, voxelize, ray_samples
    rng = np.random.default_rng(0)
    pts = rng.uniform(-20, 20, (200_000, 4)).astype(np.float32)
    h = hashlib.sha256()
    v = voxelize(pts, [0.2, 0.2, 0.2], [-20, -20, -5, 20, 20, 5], max_points=5, max_voxels=50_000)
    for a in (v.point_voxel, v.coords, v.counts, v.mean, v.voxels):
        h.update(a.tobytes())
    refs = np.unique(np.floor(pts[:, :3] * 2), axis=0).astype(np.float32)
    for backend in ("grid", "kdtree"):
        r = knn_radius(refs[::3].copy(), refs, 4, 2.0, backend=backend)
        h.update(r.indices.tobytes()); h.update(r.distances.tobytes())
    k = np.array([[[400, 0, 320], [0, 400, 240], [0, 0, 1]]] * 3, np.float32)
    t = np.tile(np.eye(4, dtype=np.float32), (3, 1, 1))
    s = ray_samples(k, t, (480, 640), downsample=8, pc_range=[-50, -50, -5, 50, 50, 3])
    h.update(s.points.tobytes()); h.update(s.grid.tobytes())
    from coocc.ops import raycast
    lab = (rng.random((64, 64, 16)) < 0.05).astype(np.uint8) * 3
    o = rng.uniform(-8, 8, (50_000, 3)).astype(np.float32)
    d = rng.normal(size=(50_000, 3)).astype(np.float32)
    c = raycast(lab, o, d, voxel_size=0.25, pc_range=[-8, -8, -2, 8, 8, 2])
    h.update(c.distance.tobytes()); h.update(c.voxel.tobytes()); h.update(c.face.tobytes())
    from coocc.ops import kernel_map
    sites = np.unique(rng.integers(0, [2, 60, 60, 12], (40_000, 4)), axis=0).astype(np.int32)
    for subm, stride in ((True, 1), (False, 2)):
        m = kernel_map(sites, 2, (60, 60, 12), kernel_size=3, stride=stride, padding=1, subm=subm)
        for a in (m.out_coords, m.in_rows, m.out_rows, m.starts):
            h.update(a.tobytes())
    print(json.dumps({"threads": _native.num_threads(), "digest": h.hexdigest()}))
    """
)


def outputs_per_thread_count(script: str, counts: tuple[int, ...] = (1, 2, 3)) -> dict[int, Any]:
    """The JSON ``script`` prints, run in a fresh process per rayon thread count (a pool is
    sized once per process); the script reports ``threads``, checked here."""
    outputs = {}
    for n in counts:
        env = dict(os.environ, RAYON_NUM_THREADS=str(n))
        out = subprocess.run(
            [sys.executable, "-c", script], env=env, check=True, capture_output=True, text=True
        )
        info = json.loads(out.stdout)
        assert info["threads"] == n
        outputs[n] = info
    return outputs


def test_results_do_not_depend_on_the_thread_count():
    digests = {n: info["digest"] for n, info in outputs_per_thread_count(RUN_ALL).items()}
    assert len(set(digests.values())) == 1, digests


def test_stubs_match_the_native_module():
    out = subprocess.run(
        [sys.executable, "-m", "mypy.stubtest", "coocc._native"], capture_output=True, text=True
    )
    assert out.returncode == 0, out.stdout + out.stderr
