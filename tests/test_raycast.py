"""raycast: the Rust DDA and its torch twin equal an exact brute-force reference (every
solid voxel's box against every ray) and agree with naive stepping along the ray."""

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from coocc.ops import raycast

RANGE = [-3.0, -2.0, -1.0, 3.0, 2.5, 0.75]
VS = [0.5, 0.5, 0.25]
DIMS = (12, 9, 7)


def random_volume(seed, density=0.08):
    rng = np.random.default_rng(seed)
    labels = rng.integers(1, 17, DIMS).astype(np.uint8)
    labels[rng.random(DIMS) > density] = 0
    return labels


def random_rays(seed, n):
    rng = np.random.default_rng(seed)
    o = rng.uniform([-5, -4, -1.5], [5, 4, 1.5], (n, 3)).astype(np.float32)
    d = rng.normal(size=(n, 3)).astype(np.float32)
    return o, d


def brute_force(labels, o, d, max_distance=np.inf):
    """Smallest entry distance over all solid voxel boxes (slab test), per ray."""
    lo = np.array(RANGE[:3])
    vs = np.array(VS)
    solid = np.argwhere(labels > 0)
    box_lo = lo + solid * vs
    box_hi = box_lo + vs
    out_t = np.full(len(o), np.inf)
    out_v = np.full((len(o), 3), -1)
    for i, (oi, di) in enumerate(zip(o.astype(np.float64), d.astype(np.float64), strict=True)):
        di = di / np.linalg.norm(di)
        with np.errstate(divide="ignore", invalid="ignore"):
            t0 = (box_lo - oi) / di
            t1 = (box_hi - oi) / di
        near = np.where(
            di == 0, np.where((oi >= box_lo) & (oi < box_hi), -np.inf, np.inf), np.minimum(t0, t1)
        )
        far = np.where(
            di == 0, np.where((oi >= box_lo) & (oi < box_hi), np.inf, -np.inf), np.maximum(t0, t1)
        )
        t_in = np.maximum(near.max(axis=1), 0.0)
        t_out = np.minimum(far.min(axis=1), max_distance)
        ok = t_in <= t_out
        if ok.any():
            j = np.argmin(np.where(ok, t_in, np.inf))
            out_t[i], out_v[i] = t_in[j], solid[j]
    return out_t, out_v


def both_engines(labels, o, d, **kw):
    a = raycast(labels, o, d, voxel_size=VS, pc_range=RANGE, **kw)
    b = raycast(
        torch.from_numpy(labels),
        torch.from_numpy(o),
        torch.from_numpy(d),
        voxel_size=VS,
        pc_range=RANGE,
        engine="torch",
        **kw,
    )
    return a, b


def assert_same(a, b):
    for field in ("distance", "label", "voxel", "face"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field).numpy(), err_msg=field)


@pytest.mark.parametrize("max_distance", [np.inf, 3.0])
def test_dda_equals_brute_force_and_twin(max_distance):
    labels = random_volume(0)
    o, d = random_rays(1, 3000)
    hits, twin = both_engines(labels, o, d, max_distance=max_distance)
    assert_same(hits, twin)
    t, v = brute_force(labels, o, d, max_distance)
    assert (hits.hit == np.isfinite(t)).all()
    np.testing.assert_allclose(hits.distance[hits.hit], t[np.isfinite(t)], rtol=1e-6, atol=1e-6)
    assert (hits.voxel[hits.hit] == v[np.isfinite(t)]).all(axis=1).mean() > 0.999
    lab = labels[tuple(hits.voxel[hits.hit].T)]
    np.testing.assert_array_equal(hits.label[hits.hit], lab)
    assert hits.hit.sum() > 150


def test_naive_stepping_finds_the_same_surfaces():
    labels = random_volume(2, density=0.15)
    o, d = random_rays(3, 500)
    hits = raycast(labels, o, d, voxel_size=VS, pc_range=RANGE)
    dn = d / np.linalg.norm(d, axis=1, keepdims=True)
    steps = np.arange(0, 20, 0.002)
    agree = 0
    for i in range(len(o)):
        p = o[i] + steps[:, None] * dn[i]
        idx = np.floor((p - np.array(RANGE[:3])) / np.array(VS)).astype(int)
        inside = ((idx >= 0) & (idx < np.array(DIMS))).all(1)
        solid = np.zeros(len(p), bool)
        solid[inside] = labels[tuple(idx[inside].T)] > 0
        first = np.argmax(solid) if solid.any() else -1
        if first < 0:
            agree += not hits.hit[i]
        else:
            agree += hits.hit[i] and abs(steps[first] - hits.distance[i]) <= 0.003
    assert agree >= 0.99 * len(o)


def test_faces_normals_and_inside_origin():
    labels = np.zeros(DIMS, np.uint8)
    labels[6, 4, 3] = 9
    centre = np.array(RANGE[:3]) + (np.array([6, 4, 3]) + 0.5) * np.array(VS)
    dirs = np.array(
        [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], np.float32
    )
    origins = (centre - 2.0 * dirs).astype(np.float32)
    hits, twin = both_engines(labels, origins, dirs)
    assert hits.face.tolist() == [0, 1, 2, 3, 4, 5]
    assert (hits.label == 9).all()
    assert_same(hits, twin)
    inside = raycast(
        labels, centre[None].astype(np.float32), dirs[:1], voxel_size=VS, pc_range=RANGE
    )
    assert inside.distance.tolist() == [0.0] and inside.face.tolist() == [-1]


def test_bad_input_names_the_argument():
    labels = random_volume(0)
    o, d = random_rays(0, 4)
    args = dict(voxel_size=VS, pc_range=RANGE)
    with pytest.raises(TypeError, match="'labels'"):
        raycast(labels.astype(np.int32), o, d, **args)
    with pytest.raises(ValueError, match="'labels'"):
        raycast(labels[:, :, :-1].copy(), o, d, **args)
    bad = d.copy()
    bad[1] = 0
    for engine in ("native", "torch"):
        with pytest.raises(ValueError, match="'directions'"):
            raycast(labels, o, bad, engine=engine, **args)
    with pytest.raises(ValueError, match="'directions'"):
        raycast(labels, o, d[:3].copy(), **args)
    nan = o.copy()
    nan[0, 0] = np.nan
    with pytest.raises(ValueError, match="'origins'"):
        raycast(labels, nan, d, **args)
    with pytest.raises(ValueError, match="'max_distance'"):
        raycast(labels, o, d, max_distance=0.0, **args)


@given(
    seed=st.integers(0, 10_000),
    density=st.floats(0.0, 0.6),
    n=st.integers(0, 60),
    axis_aligned=st.booleans(),
)
def test_property_twin_equals_native_and_brute_force(seed, density, n, axis_aligned):
    labels = random_volume(seed, density)
    o, d = random_rays(seed + 1, n)
    if axis_aligned and n:
        d[:, np.random.default_rng(seed).integers(0, 3)] = 0
        d[(d == 0).all(1)] = [1, 0, 0]
    hits, twin = both_engines(labels, o, d)
    assert_same(hits, twin)
    t, _ = brute_force(labels, o, d)
    np.testing.assert_allclose(hits.distance, t.astype(np.float32), rtol=1e-6, atol=1e-6)
