"""Voxelizer: the reusable form equals the one-shot voxelize, call after call."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from coocc.ops import InvalidArgumentError, Voxelizer, voxelize

RANGE = [-4.0, -4.0, -2.0, 4.0, 4.0, 2.0]
VS = [0.25, 0.5, 1.0]
FIELDS = ("point_voxel", "coords", "batch", "counts", "mean", "max", "voxels")
CAPS = [
    {},
    {"with_max": True},
    {"max_points": 3},
    {"max_points": 1, "max_voxels": 50},
    {"max_points": 5, "max_voxels": 10_000, "with_max": True},
    {"max_voxels": 7},
]


def random_points(seed, n, f=4):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-5, 5, (n, f)).astype(np.float32)
    pts[:, 2] /= 2
    return pts


def assert_same(got, want):
    assert got.grid_shape == want.grid_shape
    for name in FIELDS:
        a, b = getattr(got, name), getattr(want, name)
        if b is None:
            assert a is None, name
            continue
        assert type(a) is type(b), name
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=name)
        assert a.dtype == b.dtype and a.shape == b.shape, name


@pytest.mark.parametrize("caps", CAPS)
def test_reused_calls_equal_one_shot_calls(caps):
    vox = Voxelizer(VS, RANGE, **caps)
    assert vox.grid_shape == (32, 16, 4)
    # Growing, shrinking and empty inputs, other feature counts, batches, tensors.
    for i, (n, f) in enumerate([(3000, 4), (200, 5), (0, 4), (20_000, 3), (1, 4), (5000, 6)]):
        pts = random_points(i, n, f)
        batch = np.random.default_rng(i).integers(0, 3, n).astype(np.int64) if i % 2 else None
        assert_same(vox(pts, batch=batch), voxelize(pts, VS, RANGE, batch=batch, **caps))
        tp = torch.from_numpy(pts)
        tb = None if batch is None else torch.from_numpy(batch)
        assert_same(vox(tp, batch=tb), voxelize(tp, VS, RANGE, batch=tb, **caps))


def test_a_held_result_is_never_overwritten_and_a_released_one_is_reused():
    caps = {"max_points": 4, "max_voxels": 300}
    vox = Voxelizer(VS, RANGE, **caps)
    a_pts, b_pts = random_points(1, 4000), random_points(2, 2500)
    want_a, want_b = voxelize(a_pts, VS, RANGE, **caps), voxelize(b_pts, VS, RANGE, **caps)
    first = vox(a_pts)
    address = first.voxels.ctypes.data
    held = vox(b_pts)  # `first` is alive: other buffers
    assert held.voxels.ctypes.data != address
    assert_same(first, want_a)
    # Writing into a result and letting it go must not leak into a later one.
    first.voxels[:] = 7.0
    first.counts[:] = 0
    del first
    again = vox(a_pts)
    assert again.voxels.ctypes.data == address
    assert_same(again, want_a)
    # A view keeps the buffers of its result busy.
    view = again.voxels[::2]
    del again
    third = vox(a_pts)
    assert third.voxels.ctypes.data != address
    assert_same(third, want_a)
    np.testing.assert_array_equal(view, want_a.voxels[::2])
    assert_same(held, want_b)


def test_tensors_hold_their_buffers_too():
    vox = Voxelizer(VS, RANGE)
    first = vox(torch.from_numpy(random_points(3, 3000)))
    mean = first.mean.clone()
    vox(torch.from_numpy(random_points(4, 3000)))
    assert torch.equal(first.mean, mean)


def test_arguments_are_checked_like_voxelize():
    with pytest.raises(InvalidArgumentError, match="'max_points'"):
        Voxelizer(VS, RANGE, max_points=0)
    with pytest.raises(InvalidArgumentError, match="'pc_range'"):
        Voxelizer(VS, [0, 0, 0, -1, 1, 1])
    with pytest.raises(ValueError, match="'voxel_size'"):
        Voxelizer(1e-4, [-1e3, -1e3, -1e3, 1e3, 1e3, 1e3])
    vox = Voxelizer(VS, RANGE, max_points=2)
    with pytest.raises(TypeError, match="'points'"):
        vox(np.zeros((4, 4)))
    with pytest.raises(InvalidArgumentError, match="'points'"):
        vox(np.zeros((4, 2), np.float32))
    with pytest.raises(InvalidArgumentError, match="'points'"):
        vox(np.full((4, 4), np.nan, np.float32))
    with pytest.raises(InvalidArgumentError, match="'batch'"):
        vox(np.zeros((4, 4), np.float32), batch=np.array([0, 1, -1, 0]))
    with pytest.raises(TypeError, match="'batch'"):
        vox(np.zeros((4, 4), np.float32), batch=torch.zeros(4, dtype=torch.int64))
    # The torch twin keeps no buffers but gives the same result.
    pts = random_points(5, 500)
    assert_same(vox(pts, engine="torch"), vox(pts))


grid_points = arrays(
    np.float32,
    st.tuples(st.integers(0, 80), st.just(4)),
    elements=st.floats(-5, 5, width=32, allow_nan=False)
    | st.sampled_from([-4.0, -3.75, -2.0, 0.0, 0.5, 2.0, 3.75, 4.0]),
)


@settings(max_examples=60, deadline=None)
@given(
    first=grid_points,
    second=grid_points,
    max_points=st.none() | st.integers(1, 4),
    max_voxels=st.none() | st.integers(1, 20),
    with_max=st.booleans(),
)
def test_property_reuse_equals_one_shot(first, second, max_points, max_voxels, with_max):
    caps = {"max_points": max_points, "max_voxels": max_voxels, "with_max": with_max}
    vox = Voxelizer(VS, RANGE, **caps)
    kept = vox(first)
    for pts in (second, first, second):
        assert_same(vox(pts), voxelize(pts, VS, RANGE, **caps))
    assert_same(kept, voxelize(first, VS, RANGE, **caps))
