"""voxelize: Rust and the torch twin equal a per-point loop."""

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from coocc.ops import grid_shape, voxelize
from tests.reference import voxelize_loop

RANGE = [-4.0, -4.0, -2.0, 4.0, 4.0, 2.0]
VS = [0.25, 0.5, 1.0]


def check_against_loop(points, vs, rng, batch=None, max_points=None, max_voxels=None):
    expect, dims = voxelize_loop(points, vs, rng, batch, max_points, max_voxels)
    for engine in ("native", "torch"):
        v = voxelize(
            points,
            vs,
            rng,
            batch=batch,
            max_points=max_points,
            max_voxels=max_voxels,
            with_max=True,
            engine=engine,
        )
        assert v.grid_shape == tuple(dims)
        m = len(expect)
        assert v.coords.shape == (m, 3), engine
        np.testing.assert_array_equal(
            v.coords, np.array([e["coords"] for e in expect]).reshape(-1, 3)
        )
        np.testing.assert_array_equal(v.batch, [e["batch"] for e in expect])
        np.testing.assert_array_equal(v.counts, [len(e["members"]) for e in expect])
        if m:
            np.testing.assert_array_equal(v.mean, np.stack([e["mean"] for e in expect]))
            np.testing.assert_array_equal(v.max, np.stack([e["max"] for e in expect]))
        point_voxel = np.full(len(points), -1)
        for j, e in enumerate(expect):
            point_voxel[e["members"]] = j
        np.testing.assert_array_equal(v.point_voxel, point_voxel, err_msg=engine)
        if max_points is not None:
            assert v.voxels.shape == (m, max_points, points.shape[1])
            for j, e in enumerate(expect):
                n = len(e["members"])
                np.testing.assert_array_equal(v.voxels[j, :n], points[e["members"]])
                assert (v.voxels[j, n:] == 0).all()
        else:
            assert v.voxels is None


def random_points(seed, n, f=4):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-5, 5, (n, f)).astype(np.float32)
    pts[:, 2] /= 2
    return pts


def test_dynamic_mode_matches_loop():
    check_against_loop(random_points(0, 3000), VS, RANGE)


@pytest.mark.parametrize(("max_points", "max_voxels"), [(3, None), (1, 50), (5, 10_000), (None, 7)])
def test_hard_mode_caps_match_loop(max_points, max_voxels):
    check_against_loop(
        random_points(1, 2000, 5), VS, RANGE, max_points=max_points, max_voxels=max_voxels
    )


def test_points_exactly_on_voxel_faces_go_to_the_upper_voxel():
    # Faces at lo + i * vs, exactly representable for these sizes.
    faces = np.array(
        [
            [-4.0, -4.0, -2.0, 1],
            [-3.75, 0.5, 1.0, 2],
            [0.0, 0.0, 0.0, 3],
            [3.75, 3.5, 1.0, 4],
            [4.0, 0.0, 0.0, 5],
            [0.0, -4.5, 0.0, 6],
            [0.0, 0.0, 2.0, 7],
        ],
        np.float32,
    )
    v = voxelize(faces, VS, RANGE)
    assert v.coords.tolist() == [[0, 0, 0], [1, 9, 3], [16, 8, 2], [31, 15, 3]]
    assert v.point_voxel.tolist() == [0, 1, 2, 3, -1, -1, -1]
    check_against_loop(faces, VS, RANGE)


def test_all_points_identical_and_one_point_and_empty():
    same = np.tile(np.array([[0.1, 0.2, 0.3, 7.0]], np.float32), (500, 1))
    check_against_loop(same, VS, RANGE, max_points=10)
    check_against_loop(same[:1], VS, RANGE)
    empty = np.zeros((0, 4), np.float32)
    v = voxelize(empty, VS, RANGE, max_points=4)
    assert v.coords.shape == (0, 3) and v.voxels.shape == (0, 4, 4)
    check_against_loop(empty, VS, RANGE)


def test_batches_never_share_a_voxel():
    pts = random_points(2, 1500)
    batch = np.random.default_rng(2).integers(0, 3, len(pts)).astype(np.int64)
    check_against_loop(pts, VS, RANGE, batch=batch, max_points=4, max_voxels=200)
    v = voxelize(pts, VS, RANGE, batch=batch)
    inside = v.point_voxel >= 0
    assert (v.batch[v.point_voxel[inside]] == batch[inside]).all()


def test_tensor_input_gives_tensors_and_grid_shape_is_derived():
    pts = torch.from_numpy(random_points(3, 100))
    v = voxelize(pts, 0.5, RANGE)
    assert isinstance(v.coords, torch.Tensor) and v.coords.dtype == torch.int32
    assert v.grid_shape == (16, 16, 8)
    assert grid_shape([0.2] * 3, [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]) == (512, 512, 40)
    assert grid_shape([0.5] * 3, [-50, -50, -5, 50, 50, 3]) == (200, 200, 16)


grid_points = arrays(
    np.float32,
    st.tuples(st.integers(0, 80), st.just(4)),
    elements=st.floats(-5, 5, width=32, allow_nan=False)
    | st.sampled_from([-4.0, -3.75, -2.0, 0.0, 0.5, 2.0, 3.75, 4.0]),
)


@given(
    pts=grid_points,
    max_points=st.none() | st.integers(1, 4),
    max_voxels=st.none() | st.integers(1, 20),
)
def test_property_native_and_twin_equal_loop(pts, max_points, max_voxels):
    check_against_loop(pts, VS, RANGE, max_points=max_points, max_voxels=max_voxels)
