"""Frustum pooling (coocc.ops.frustum_pool) against the outer-product splat it replaces,
forward and backward, on both engines."""

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from coocc.ops import InvalidArgumentError, frustum_pool, frustum_pool_plan

ENGINES = ["native", "torch"]


def outer_product_splat(
    depth: torch.Tensor, feat: torch.Tensor, point_voxel: torch.Tensor, n_voxels: int, b: int = 1
) -> torch.Tensor:
    """The definition: the (M, D, H, W, C) products of depth (M, D, H, W) and feat
    (M, H, W, C), one index_add over the kept points, as (B, C, n_voxels / B)."""
    lifted = depth[..., None] * feat[:, None]
    kept = point_voxel >= 0
    out = torch.zeros(n_voxels, feat.shape[-1], dtype=feat.dtype)
    out = out.index_add(0, point_voxel[kept], lifted.reshape(-1, feat.shape[-1])[kept])
    return out.view(b, n_voxels // b, -1).transpose(1, 2)


def random_frustum(seed: int, dtype: torch.dtype = torch.float32, *, m=3, d=5, h=4, w=6, c=7):
    """Inputs of a pooling: voxel ids with many repeats and ~20 % points outside."""
    g = torch.Generator().manual_seed(seed)
    n_voxels = 40
    depth = torch.rand(m, d, h, w, generator=g, dtype=dtype).softmax(1)
    feat = torch.randn(m, h, w, c, generator=g, dtype=dtype)
    point_voxel = torch.randint(-10, n_voxels, (m * d * h * w,), generator=g)
    point_voxel[point_voxel < 0] = -1
    return depth, feat, point_voxel, n_voxels


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize(("seed", "batch_size"), [(0, 1), (1, 2), (2, 4), (3, 1)])
def test_volume_and_gradients_equal_the_outer_product_splat(engine, seed, batch_size):
    depth, feat, point_voxel, n_voxels = random_frustum(seed)
    plan = frustum_pool_plan(point_voxel, n_voxels, engine=engine)
    a = (depth.clone().requires_grad_(), feat.clone().requires_grad_())
    b = (depth.clone().requires_grad_(), feat.clone().requires_grad_())
    out = frustum_pool(*a, plan, batch_size=batch_size, engine=engine)
    want = outer_product_splat(*b, point_voxel, n_voxels, batch_size)
    torch.testing.assert_close(out, want, rtol=1e-5, atol=1e-5)
    upstream = torch.randn_like(want)
    (out * upstream).sum().backward()
    (want * upstream).sum().backward()
    for x, y in zip(a, b, strict=True):
        torch.testing.assert_close(x.grad, y.grad, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("engine", ENGINES)
def test_gradcheck_in_float64(engine):
    depth, feat, point_voxel, n_voxels = random_frustum(7, torch.float64, m=2, d=3, h=2, w=3, c=4)
    plan = frustum_pool_plan(point_voxel, n_voxels, engine=engine)
    inputs = (depth.requires_grad_(), feat.requires_grad_())

    def pool(x, y):
        return frustum_pool(x, y, plan, batch_size=2, engine=engine)

    assert torch.autograd.gradcheck(pool, inputs)


def test_native_sums_in_point_order_like_a_sequential_index_add():
    depth, feat, point_voxel, n_voxels = random_frustum(3)
    plan = frustum_pool_plan(point_voxel, n_voxels)
    out = frustum_pool(depth, feat, plan, engine="native")
    assert torch.equal(out, outer_product_splat(depth, feat, point_voxel, n_voxels))


@given(
    st.lists(st.integers(-1, 11), min_size=0, max_size=200),
    st.sampled_from(["numpy", "tensor"]),
)
def test_plans_of_both_engines_are_the_stable_sort_by_voxel(ids, kind):
    pv = np.asarray(ids, dtype=np.int64)
    x = pv if kind == "numpy" else torch.from_numpy(pv)
    native = frustum_pool_plan(x, 12, engine="native")
    twin = frustum_pool_plan(x, 12, engine="torch")
    kept = np.flatnonzero(pv >= 0)
    order = kept[np.argsort(pv[kept], kind="stable")]
    voxels, counts = np.unique(pv[order], return_counts=True)
    for plan in (native, twin):
        assert type(plan.order) is type(x)
        np.testing.assert_array_equal(np.asarray(plan.order), order)
        np.testing.assert_array_equal(np.asarray(plan.voxels), voxels)
        np.testing.assert_array_equal(np.asarray(plan.starts), np.r_[0, np.cumsum(counts)])


def test_points_outside_every_voxel_pool_to_zeros_and_get_zero_gradients():
    depth, feat, point_voxel, n_voxels = random_frustum(1)
    plan = frustum_pool_plan(torch.full_like(point_voxel, -1), n_voxels)
    depth.requires_grad_()
    out = frustum_pool(depth, feat, plan)
    assert out.shape == (1, feat.shape[-1], n_voxels) and not out.any()
    out.sum().backward()
    assert not depth.grad.any()


def test_bad_input_is_one_clear_error():
    depth, feat, point_voxel, n_voxels = random_frustum(2)
    with pytest.raises(InvalidArgumentError, match=r"'point_voxel'.*\[-1, 40\)"):
        frustum_pool_plan(point_voxel + 5, n_voxels)
    with pytest.raises(TypeError, match="'point_voxel'"):
        frustum_pool_plan(point_voxel.int(), n_voxels)
    plan = frustum_pool_plan(point_voxel, n_voxels)
    with pytest.raises(TypeError, match="one dtype"):
        frustum_pool(depth, feat.double(), plan)
    with pytest.raises(InvalidArgumentError, match="'depth', 'feat'"):
        frustum_pool(depth, feat[:, :2], plan)
    with pytest.raises(InvalidArgumentError, match="'plan'"):
        frustum_pool(depth[:2], feat[:2], plan)
    with pytest.raises(InvalidArgumentError, match="'batch_size'"):
        frustum_pool(depth, feat, plan, batch_size=3)
