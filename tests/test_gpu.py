"""CUDA tensors go to the torch twins and must give what the Rust kernels give.

Marked ``gpu``: skipped as a whole where there is no CUDA device (run with ``-m gpu``).
"""

import numpy as np
import pytest
import torch
from benchmarks import cases

from coocc.ops import knn_radius, ray_samples, voxelize

pytestmark = pytest.mark.gpu
CUDA = torch.device("cuda")


def test_knn_on_cuda_equals_rust():
    q, r = cases.knn_inputs(cases.KNN_CASES[0])
    ours = knn_radius(q, r, 2, 2.0)
    dev = knn_radius(torch.from_numpy(q).to(CUDA), torch.from_numpy(r).to(CUDA), 2, 2.0)
    assert dev.indices.device.type == "cuda"
    np.testing.assert_array_equal(dev.indices.cpu().numpy(), ours.indices)
    np.testing.assert_array_equal(dev.distances.cpu().numpy(), ours.distances)


def test_batched_float_knn_on_cuda_equals_rust():
    rng = np.random.default_rng(1)
    r = rng.uniform(-5, 5, (20_000, 3)).astype(np.float32)
    q = rng.uniform(-5, 5, (5_000, 3)).astype(np.float32)
    rb = rng.integers(0, 3, len(r)).astype(np.int64)
    qb = rng.integers(0, 3, len(q)).astype(np.int64)
    ours = knn_radius(q, r, 4, 0.7, query_batch=qb, ref_batch=rb)
    t = [torch.from_numpy(x).to(CUDA) for x in (q, r, qb, rb)]
    dev = knn_radius(t[0], t[1], 4, 0.7, query_batch=t[2], ref_batch=t[3])
    np.testing.assert_array_equal(dev.indices.cpu().numpy(), ours.indices)


def test_voxelize_on_cuda_equals_rust():
    pts = cases.lidar_sweeps(100_000)
    rng = [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]
    ours = voxelize(pts, 0.2, rng, max_points=10, max_voxels=20_000, with_max=True)
    dev = voxelize(
        torch.from_numpy(pts).to(CUDA), 0.2, rng, max_points=10, max_voxels=20_000, with_max=True
    )
    for field in ("point_voxel", "coords", "batch", "counts", "max", "voxels"):
        np.testing.assert_array_equal(getattr(dev, field).cpu().numpy(), getattr(ours, field))
    np.testing.assert_allclose(dev.mean.cpu().numpy(), ours.mean, rtol=1e-6, atol=1e-6)


def test_ray_samples_on_cuda_equal_rust():
    k, t = cases.nuscenes_like_rig()
    rng = [-50.0, -50.0, -5.0, 50.0, 50.0, 3.0]
    ours = ray_samples(k, t, (448, 800), pc_range=rng)
    dev = ray_samples(
        torch.from_numpy(k).to(CUDA), torch.from_numpy(t).to(CUDA), (448, 800), pc_range=rng
    )
    for field in ("points", "deltas", "directions", "grid"):
        np.testing.assert_allclose(
            getattr(dev, field).cpu().numpy(), getattr(ours, field), rtol=1e-5, atol=1e-5
        )
    assert (dev.valid.cpu().numpy() == ours.valid).mean() > 0.9999
