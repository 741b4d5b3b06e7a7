"""The LSS splat: frustum pooling against the outer-product splat it replaced, in one
process (part of ``make bench``; ``python -m benchmarks.kernels --only lss``).

Inputs: six cameras of the nuScenes-like rig, depth bins 2–58 m by 0.5 m (D = 112),
C = 128, stride 16, the fused grid (100×100×8 at 1 m); the paper's 896×1600 images
(56×100 features) and 256×704 (16×44). Each row is one forward+backward from the depth
probabilities, context and frustum points to the volume's gradient, plan included (the
geometry changes with every augmented sample). Peak memory is the resident memory one
forward+backward adds, measured in a fresh process.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from benchmarks import cases, memory
from coocc.models.lss import depth_values, frustum_points, splat
from coocc.ops.voxelize import grid_shape

if TYPE_CHECKING:
    from benchmarks.harness import Report

RANGE = (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0)
VOXEL = 1.0
DEPTH_BINS = (2.0, 58.0, 0.5)
CHANNELS = 128
STRIDE = 16
# (name, image height, width, scale of the 1600×900 images, rows cropped off the top)
SETTINGS = {"896x1600": (896, 1600, 1.0, 4.0), "256x704": (256, 704, 0.44, 140.0)}


def outer_product_splat(
    prob: torch.Tensor,
    context: torch.Tensor,
    points: torch.Tensor,
    voxel_size: float,
    pc_range: tuple[float, ...],
) -> torch.Tensor:
    """The view transform's splat before frustum pooling, kept as the reference: the
    (M, D, C, Hf, Wf) products, their (B, N, D, Hf, Wf, C) view, the kept points' copy
    and one ``index_add`` into the (B, C, X, Y, Z) volume. Arguments as
    :func:`coocc.models.lss.splat`."""
    b, n = points.shape[:2]
    lifted = prob[:, :, None] * context[:, None]
    features = lifted.view(b, n, *lifted.shape[1:]).permute(0, 1, 2, 4, 5, 3)
    c = features.shape[-1]
    dims = grid_shape([voxel_size] * 3, pc_range)
    lo = torch.tensor(pc_range[:3], dtype=torch.float32)
    idx = torch.floor((points - lo) / voxel_size).to(torch.int64)
    inside = ((idx >= 0) & (idx < torch.tensor(dims))).all(dim=-1)
    batch = torch.arange(b).view(b, *([1] * (idx.dim() - 2))).expand(idx.shape[:-1])
    flat = ((batch * dims[0] + idx[..., 0]) * dims[1] + idx[..., 1]) * dims[2] + idx[..., 2]
    out = torch.zeros(b * dims[0] * dims[1] * dims[2], c, dtype=features.dtype)
    out.index_add_(0, flat[inside], features[inside])
    return out.view(b, *dims, c).permute(0, 4, 1, 2, 3).contiguous()


IMPLS = {"frustum_pool": splat, "outer product": outer_product_splat}


def inputs(setting: str, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """prob (6, D, Hf, Wf), context (6, C, Hf, Wf) (both requiring grad), frustum points
    (1, 6, D, Hf, Wf, 3) of ``setting`` and the gradient (1, C, X, Y, Z) of the volume
    (what the decoder would send back)."""
    h, w, scale, crop = SETTINGS[setting]
    k, t = cases.nuscenes_like_rig(6)
    post = torch.tensor([[scale, 0, 0], [0, scale, -crop], [0, 0, 1]]).expand(1, 6, 3, 3)
    depths = depth_values(DEPTH_BINS, torch.device("cpu"))
    hf, wf = h // STRIDE, w // STRIDE
    points = frustum_points(
        torch.from_numpy(k)[None], post, torch.from_numpy(t)[None], (hf, wf), STRIDE, depths
    )
    g = torch.Generator().manual_seed(seed)
    prob = torch.randn(6, len(depths), hf, wf, generator=g).softmax(1).requires_grad_()
    context = torch.randn(6, CHANNELS, hf, wf, generator=g).requires_grad_()
    upstream = torch.randn(1, CHANNELS, *grid_shape([VOXEL] * 3, RANGE), generator=g)
    return prob, context, points, upstream


def step(
    impl: str,
    prob: torch.Tensor,
    context: torch.Tensor,
    points: torch.Tensor,
    upstream: torch.Tensor,
) -> None:
    """One forward+backward of ``impl``."""
    IMPLS[impl](prob, context, points, VOXEL, RANGE).backward(upstream)


_MEMORY_PROBE = """
import sys
from benchmarks.lss import inputs, step
from benchmarks.memory import report, reset_peak
setting, impl = sys.argv[1:]
args = inputs(setting)
before = reset_peak()
step(impl, *args)
report(before)
"""


def bench_lss(report: Report, repeat: int, quick: bool) -> None:
    from benchmarks.harness import Row, median_ms

    for setting in ("256x704",) if quick else ("256x704", "896x1600"):
        prob, context, points, upstream = inputs(setting)
        vol = splat(prob, context, points, VOXEL, RANGE)
        ref = outer_product_splat(prob, context, points, VOXEL, RANGE)
        agrees = "equal (1e-5)" if torch.allclose(vol, ref, rtol=1e-5, atol=1e-5) else "DIFFERS"
        reps = max(1, repeat // (5 if setting == "896x1600" else 1))
        times = {
            impl: median_ms(lambda i=impl, a=(prob, context, points, upstream): step(i, *a), reps)
            for impl in IMPLS
        }
        peaks = {impl: memory.probe(_MEMORY_PROBE, setting, impl) for impl in IMPLS}
        case = f"{setting}, 6 cams, D=112, C=128"
        ours, peer = times["frustum_pool"], times["outer product"]
        report.add(Row("lss splat fwd+bwd", case, "coocc frustum_pool", ours, 1.0, "reference"))
        report.add(
            Row("lss splat fwd+bwd", case, "outer product + index_add", peer, peer / ours, agrees)
        )
        mem_ratio = peaks["outer product"] / max(peaks["frustum_pool"], 1.0)
        job = "lss splat fwd+bwd memory"
        report.add(Row(job, case, "coocc peak RSS added (MB)", peaks["frustum_pool"], 1.0))
        report.add(
            Row(job, case, "outer product peak RSS added (MB)", peaks["outer product"], mem_ratio)
        )
        report.targets.append(
            {
                "target": f"lss {setting}: fwd+bwd >= 2x the outer product",
                "value": peer / ours,
                "met": peer / ours >= 2,
            }
        )
        report.targets.append(
            {
                "target": f"lss {setting}: >= 8x less peak memory",
                "value": mem_ratio,
                "met": mem_ratio >= 8,
            }
        )
