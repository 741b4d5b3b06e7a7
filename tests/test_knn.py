"""knn_radius: every backend and the torch twin equal brute force, exactly."""

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from coocc.ops import knn_radius
from tests.reference import knn_brute_force

BACKENDS = ["grid", "kdtree", "bruteforce", "auto"]


def all_results(q, r, k, radius, qb=None, rb=None):
    """Results from every Rust backend and from the torch twin."""
    out = {
        b: knn_radius(q, r, k, radius, query_batch=qb, ref_batch=rb, backend=b) for b in BACKENDS
    }
    tq, tr = torch.from_numpy(q), torch.from_numpy(r)
    tb = [None if x is None else torch.from_numpy(x) for x in (qb, rb)]
    t = knn_radius(tq, tr, k, radius, query_batch=tb[0], ref_batch=tb[1], engine="torch")
    out["torch"] = type(t)(t.indices.numpy(), t.distances.numpy())
    return out


def assert_all_equal_reference(q, r, k, radius, qb=None, rb=None):
    idx, dist = knn_brute_force(q, r, k, radius, qb, rb)
    for name, res in all_results(q, r, k, radius, qb, rb).items():
        np.testing.assert_array_equal(res.indices, idx, err_msg=name)
        np.testing.assert_array_equal(res.distances, dist, err_msg=name)


def voxel_coords(rng, n, dims):
    """Distinct integer voxel coordinates inside dims, as float32 (the GSFusion case)."""
    flat = rng.choice(int(np.prod(dims)), size=n, replace=False)
    return np.stack(np.unravel_index(flat, dims), axis=1).astype(np.float32)


@pytest.mark.parametrize("k", [1, 2, 5])
def test_integer_voxel_grid_with_massive_duplicate_axis_values(k):
    rng = np.random.default_rng(k)
    refs = voxel_coords(rng, 1500, (20, 20, 6))
    queries = voxel_coords(rng, 300, (22, 22, 6)) - 1
    assert_all_equal_reference(queries, refs, k, 2.0)


def test_neighbours_exactly_at_the_radius_are_included():
    refs = np.array([[2, 0, 0], [0, 2, 0], [0, 0, -2], [2, 0.001, 0], [1, 1, 1]], np.float32)
    q = np.zeros((1, 3), np.float32)
    for res in all_results(q, refs, 5, 2.0).values():
        assert res.indices[0].tolist() == [4, 0, 1, 2, -1]
        assert res.distances[0, 1] == 2.0
        assert np.isinf(res.distances[0, 4])


def test_all_points_identical_ties_break_by_index():
    refs = np.full((400, 3), 3.25, np.float32)
    q = np.full((3, 3), 3.25, np.float32)
    for res in all_results(q, refs, 4, 0.5).values():
        assert (res.indices == np.arange(4)).all()
        assert (res.distances == 0).all()


def test_negative_coordinates_and_float_points():
    rng = np.random.default_rng(3)
    refs = (rng.standard_normal((2000, 3)) * 4 - 10).astype(np.float32)
    q = (rng.standard_normal((400, 3)) * 4 - 10).astype(np.float32)
    assert_all_equal_reference(q, refs, 6, 1.3)


def test_one_point_and_empty_inputs():
    one = np.array([[1.0, -2.0, 3.0]], np.float32)
    empty = np.zeros((0, 3), np.float32)
    assert_all_equal_reference(one, one, 3, 1.0)
    for res in all_results(one, empty, 2, 1.0).values():
        assert res.indices.tolist() == [[-1, -1]]
    for res in all_results(empty, one, 2, 1.0).values():
        assert res.indices.shape == (0, 2) and res.distances.shape == (0, 2)


def test_batches_never_match_across_elements():
    rng = np.random.default_rng(5)
    refs = voxel_coords(rng, 800, (10, 10, 10))
    q = voxel_coords(rng, 300, (10, 10, 10))
    rb = rng.integers(0, 3, len(refs)).astype(np.int64)
    qb = rng.integers(0, 4, len(q)).astype(np.int64)  # batch 3 has no refs
    assert_all_equal_reference(q, refs, 3, 2.0, qb, rb)
    res = knn_radius(q, refs, 3, 2.0, query_batch=qb, ref_batch=rb)
    hit = res.indices >= 0
    assert (rb[res.indices[hit]] == np.repeat(qb, 3).reshape(-1, 3)[hit]).all()
    assert (res.indices[qb == 3] == -1).all()


def test_grid_cell_size_does_not_change_results():
    rng = np.random.default_rng(9)
    refs = rng.uniform(-5, 5, (3000, 3)).astype(np.float32)
    q = rng.uniform(-6, 6, (500, 3)).astype(np.float32)
    base = knn_radius(q, refs, 4, 0.8, backend="bruteforce")
    for cell in (0.1, 0.4, 0.8, 3.0):
        res = knn_radius(q, refs, 4, 0.8, backend="grid", cell_size=cell)
        np.testing.assert_array_equal(res.indices, base.indices)


def test_tensor_in_tensor_out():
    q = torch.zeros((2, 3))
    r = torch.tensor([[0.0, 0, 1], [0, 0, 3]])
    res = knn_radius(q, r, 2, 1.5)
    assert isinstance(res.indices, torch.Tensor) and res.indices.dtype == torch.int64
    assert res.indices.tolist() == [[0, -1], [0, -1]]
    assert res.mask.tolist() == [[True, False], [True, False]]


coords = arrays(
    np.float32,
    st.tuples(st.integers(0, 60), st.just(3)),
    elements=st.integers(-6, 6).map(float),
)
float_coords = arrays(
    np.float32,
    st.tuples(st.integers(0, 60), st.just(3)),
    elements=st.floats(-4, 4, width=32, allow_nan=False),
)


@given(
    q=coords | float_coords,
    r=coords | float_coords,
    k=st.integers(1, 5),
    radius=st.sampled_from([0.5, 1.0, 1.5, 2.0, np.sqrt(2.0), 3.0]),
)
def test_property_every_backend_equals_brute_force(q, r, k, radius):
    assert_all_equal_reference(q, r, k, float(radius))


@given(
    pts=coords,
    b=st.integers(1, 3),
    k=st.integers(1, 4),
    data=st.data(),
)
def test_property_batched_equals_per_batch_brute_force(pts, b, k, data):
    n = len(pts)
    rb = np.array(data.draw(st.lists(st.integers(0, b - 1), min_size=n, max_size=n)), np.int64)
    qb = rb[::-1].copy()
    q = pts[::-1].copy()
    assert_all_equal_reference(q, pts, k, 2.0, qb, rb)
