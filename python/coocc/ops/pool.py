"""Frustum pooling, the splat of lift-splat-shoot: ``coocc.ops.frustum_pool``.

The camera branch lifts feature pixel ``p`` of image ``m`` to ``D`` depth bins; frustum
point ``k = (m·D + d)·H·W + p`` carries ``depth[k] · feat[m, p, :]`` into voxel
``point_voxel[k]`` (``-1``: outside the grid). The pooled volume is

    out[v, c] = Σ_{k : point_voxel[k] = v} depth[k] · feat[m(k), p(k), c]

computed, as in BEVPoolv2, without the (points × C) tensor of products: the points are
sorted by voxel once per geometry (:func:`frustum_pool_plan`), then each voxel's run of
points is summed into its row. The native kernel sums in point order on any number of
threads (the order of a sequential ``index_add``); the torch twin, for CUDA tensors, is
a sparse (voxels × pixels) matrix of depth probabilities times the (pixels × C)
features. Both have a backward pass and run in float32 or float64.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Generic

import numpy as np
import torch

from coocc import _native
from coocc.ops import _arrays as arr
from coocc.ops._arrays import ArrayT
from coocc.ops._dispatch import dispatch, use_torch

# Points per step of the twin's depth gradient: bounds its (points × C) temporary.
_TWIN_CHUNK = 1 << 16


@dataclass(frozen=True)
class _Runs(Generic[ArrayT]):
    order: ArrayT
    starts: ArrayT
    voxels: ArrayT


@dataclass(frozen=True)
class PoolPlan(Generic[ArrayT]):
    """Frustum points sorted by voxel (numpy arrays or tensors, like the input).

    Attributes:
        point_voxel: (K,) int64 voxel of each frustum point, -1 for none.
        order: (K',) int64 the K' points inside the grid, by (voxel, point index).
        starts: (R + 1,) int64 run bounds: run r is ``order[starts[r]:starts[r + 1]]``.
        voxels: (R,) int64 the voxel of each run, rising.
        n_voxels: the number of voxels (rows of the pooled output).
    """

    point_voxel: ArrayT
    order: ArrayT
    starts: ArrayT
    voxels: ArrayT
    n_voxels: int


def frustum_pool_plan(
    point_voxel: ArrayT, n_voxels: int, *, engine: str = "auto"
) -> PoolPlan[ArrayT]:
    """(K,) int64 voxel ids in [-1, n_voxels) → the :class:`PoolPlan` of those points.

    Args:
        point_voxel: voxel of each frustum point (flattened (M, D, H, W)), -1 for none.
        n_voxels: the voxels of the output volume, >= 1.
        engine: "auto" (Rust for numpy/CPU tensors, torch for CUDA), "native" or "torch".
    """
    pv = arr.check_array("point_voxel", point_voxel, np.int64, (None,))
    n = arr.check_positive_int("n_voxels", n_voxels)
    if len(pv) and (int(pv.min()) < -1 or int(pv.max()) >= n):
        raise arr.InvalidArgumentError(
            f"argument 'point_voxel': voxel ids must lie in [-1, {n}), got "
            f"[{int(pv.min())}, {int(pv.max())}]"
        )
    runs: _Runs[ArrayT] = dispatch(
        _Runs,
        engine,
        {"point_voxel": pv},
        native=_native.frustum_pool_plan,
        twin=_plan_torch,
        n_voxels=n,
    )
    return PoolPlan(pv, runs.order, runs.starts, runs.voxels, n)  # type: ignore[arg-type]


def _plan_torch(point_voxel: torch.Tensor, n_voxels: int) -> _Runs[torch.Tensor]:
    """The torch twin of :func:`frustum_pool_plan`: a stable sort of the kept points."""
    kept = (point_voxel >= 0).nonzero().squeeze(1)
    keys, perm = torch.sort(point_voxel[kept], stable=True)
    voxels, counts = torch.unique_consecutive(keys, return_counts=True)
    starts = torch.cat([counts.new_zeros(1), counts.cumsum(0)])
    return _Runs(order=kept[perm], starts=starts, voxels=voxels)


def frustum_pool(
    depth: torch.Tensor,
    feat: torch.Tensor,
    plan: PoolPlan[torch.Tensor],
    *,
    batch_size: int = 1,
    engine: str = "auto",
) -> torch.Tensor:
    """Sum-pools the lifted frustum into voxels, differentiably in ``depth`` and ``feat``.

    Args:
        depth: (M, D, H, W) float32/float64 weight of each frustum point (the depth
            probabilities of M images over D bins).
        feat: (M, H, W, C) features of the pixels, same dtype.
        plan: :func:`frustum_pool_plan` of the points' voxels, flattened (M, D, H, W),
            as tensors on ``depth``'s device.
        batch_size: B, the batches the voxels split into: voxel v is cell
            ``v % (n_voxels / B)`` of batch ``v // (n_voxels / B)``.
        engine: "auto" (Rust for CPU tensors, the sparse-matrix twin for CUDA),
            "native" or "torch".

    Returns:
        (B, C, n_voxels / B) the pooled features, channel-first (a conv's input layout).
    """
    if not isinstance(depth, torch.Tensor) or not isinstance(feat, torch.Tensor):
        raise TypeError("arguments 'depth', 'feat': expected torch tensors")
    if depth.dtype not in (torch.float32, torch.float64) or feat.dtype != depth.dtype:
        raise TypeError(
            f"arguments 'depth', 'feat': expected float32 or float64 of one dtype, got "
            f"{depth.dtype} and {feat.dtype}"
        )
    if depth.dim() != 4 or feat.dim() != 4 or feat.shape[:3] != (depth.shape[0], *depth.shape[2:]):
        raise arr.InvalidArgumentError(
            "arguments 'depth', 'feat': expected shapes (M, D, H, W) and (M, H, W, C), got "
            f"{tuple(depth.shape)} and {tuple(feat.shape)}"
        )
    if not isinstance(plan, PoolPlan) or plan.point_voxel.shape != (depth.numel(),):
        raise arr.InvalidArgumentError(
            f"argument 'plan': expected the plan of {depth.numel()} frustum points"
        )
    b = arr.check_positive_int("batch_size", batch_size)
    if plan.n_voxels % b:
        raise arr.InvalidArgumentError(
            f"argument 'batch_size': {b} does not divide the plan's {plan.n_voxels} voxels"
        )
    twin = use_torch(engine, depth, feat, plan.point_voxel)
    out: torch.Tensor = _FrustumPool.apply(  # type: ignore[no-untyped-call]
        depth.contiguous(), feat.contiguous(), plan, b, twin
    )
    return out


class _FrustumPool(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx: Any,
        depth: torch.Tensor,
        feat: torch.Tensor,
        plan: PoolPlan[torch.Tensor],
        batch_size: int,
        twin: bool,
    ) -> torch.Tensor:
        ctx.save_for_backward(depth, feat)
        ctx.plan, ctx.twin = plan, twin
        m, d, h, w = depth.shape
        if twin:
            voxel, pixel = _points(depth, plan)
            matrix = _pooling_matrix(depth, plan, voxel, pixel)
            ctx.twin_state = (matrix, voxel, pixel)  # backward reuses them
            rows = matrix @ feat.view(m * h * w, -1)
            return rows.view(batch_size, -1, rows.shape[1]).transpose(1, 2).contiguous()
        raw = _native.frustum_pool(
            depth.detach().view(m, d, h * w).numpy(),
            feat.detach().view(m, h * w, -1).numpy(),
            plan.order.numpy(),
            plan.starts.numpy(),
            plan.voxels.numpy(),
            plan.n_voxels,
            batch_size,
        )
        return torch.from_numpy(raw)

    @staticmethod
    def backward(
        ctx: Any, grad: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, None, None, None]:
        depth, feat = ctx.saved_tensors
        plan: PoolPlan[torch.Tensor] = ctx.plan
        grad = grad.contiguous()
        m, d, h, w = depth.shape
        if ctx.twin:
            rows = grad.transpose(1, 2).reshape(-1, grad.shape[1])
            return (*_twin_backward(rows, depth, feat, plan, *ctx.twin_state), None, None, None)
        raw = _native.frustum_pool_backward(
            grad.numpy(),
            depth.detach().view(m, d, h * w).numpy(),
            feat.detach().view(m, h * w, -1).numpy(),
            plan.point_voxel.numpy(),
        )
        return (
            torch.from_numpy(raw.depth).view_as(depth),
            torch.from_numpy(raw.feat).view_as(feat),
            None,
            None,
            None,
        )


def _points(depth: torch.Tensor, plan: PoolPlan[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """(K',) the voxel and the pixel row (m·H·W + p) of each point of ``plan.order``."""
    _, d, h, w = depth.shape
    k = plan.order
    voxel = plan.point_voxel[k]
    pixel = (k // (d * h * w)) * (h * w) + k % (h * w)
    return voxel, pixel


def _pooling_matrix(
    depth: torch.Tensor, plan: PoolPlan[torch.Tensor], voxel: torch.Tensor, pixel: torch.Tensor
) -> torch.Tensor:
    """The sparse (n_voxels × M·H·W) matrix of the depth weights at the points' (voxel,
    pixel) of :func:`_points` (duplicates summed)."""
    m, _, h, w = depth.shape
    # In range by construction of the plan; opting out explicitly keeps torch quiet.
    with torch.sparse.check_sparse_tensor_invariants(enable=False):  # type: ignore[no-untyped-call]
        matrix = torch.sparse_coo_tensor(
            torch.stack([voxel, pixel]), depth.reshape(-1)[plan.order], (plan.n_voxels, m * h * w)
        )
    return matrix.coalesce()


def _twin_backward(
    grad: torch.Tensor,
    depth: torch.Tensor,
    feat: torch.Tensor,
    plan: PoolPlan[torch.Tensor],
    matrix: torch.Tensor,
    voxel: torch.Tensor,
    pixel: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(n_voxels, C) gradient rows → the gradients of depth and feat, from the forward's
    pooling matrix and point (voxel, pixel) pairs."""
    m, _, h, w = depth.shape
    grad_feat = (matrix.t() @ grad).view_as(feat)
    rows = feat.view(m * h * w, -1)
    grad_depth = torch.zeros(depth.numel(), dtype=depth.dtype, device=depth.device)
    for s in range(0, len(voxel), _TWIN_CHUNK):
        v, p = voxel[s : s + _TWIN_CHUNK], pixel[s : s + _TWIN_CHUNK]
        grad_depth[plan.order[s : s + _TWIN_CHUNK]] = (grad[v] * rows[p]).sum(dim=1)
    return grad_depth.view_as(depth), grad_feat
