"""Rendering regularisation: the reordered heads equal the direct form, compositing
equals a per-ray loop, and the losses see only what they should."""

import math

import numpy as np
import pytest
import torch
from benchmarks.cases import nuscenes_like_rig

from coocc.models.render import RenderHead, composite, depth_supervision_mask, render_losses
from coocc.ops import ray_samples


def test_first_layers_before_interpolation_equal_the_direct_form():
    torch.manual_seed(0)
    head = RenderHead(16, hidden=8)
    volume = torch.randn(2, 16, 10, 9, 6, dtype=torch.float64)
    grid = torch.rand(2, 50, 7, 3, dtype=torch.float64) * 2.4 - 1.2  # some outside
    head = head.double()
    reordered = head.sample_heads(volume, grid)
    direct = head.sample_heads_direct(volume, grid)
    assert reordered.shape == (2, 50, 7, 9)
    torch.testing.assert_close(reordered, direct, rtol=1e-10, atol=1e-10)


def test_compositing_equals_a_per_ray_loop():
    g = torch.Generator().manual_seed(1)
    sigma = torch.rand(3, 5, generator=g) * 2
    colour = torch.rand(3, 5, 3, generator=g)
    deltas = torch.rand(3, 5, generator=g) + 0.1
    depths = torch.cumsum(deltas, dim=1)
    out = composite(sigma, colour, deltas, depths)
    for r in range(3):
        t, c, d, o = 1.0, np.zeros(3), 0.0, 0.0
        for s in range(5):
            a = 1 - math.exp(-float(sigma[r, s]) * float(deltas[r, s]))
            w = t * a
            c += w * colour[r, s].numpy()
            d += w * float(depths[r, s])
            o += w
            t *= 1 - a
        np.testing.assert_allclose(out.colour[r].numpy(), c, rtol=1e-5)
        assert float(out.depth[r]) == pytest.approx(d, rel=1e-5)
        assert float(out.opacity[r]) == pytest.approx(o, rel=1e-5)


def test_forward_on_camera_rays_and_gradients():
    k, t = nuscenes_like_rig(2)
    rng = [-50.0, -50.0, -5.0, 50.0, 50.0, 3.0]
    rays = ray_samples(
        torch.from_numpy(k),
        torch.from_numpy(t),
        (224, 400),
        downsample=16,
        n_samples=24,
        near=2.0,
        far=58.0,
        pc_range=rng,
    )
    b = 1
    n, hd, wd, s = rays.deltas.shape
    grid = rays.grid.reshape(b, n * hd * wd, s, 3)
    head = RenderHead(8, hidden=8)
    volume = torch.randn(b, 8, 20, 20, 8, requires_grad=True)
    depth_z = rays.depths.expand(b, n * hd * wd, s)
    out = head(volume, grid, rays.deltas.reshape(b, -1, s), depth_z, rays.valid.reshape(b, -1, s))
    assert out.colour.shape == (1, n * hd * wd, 3)
    assert ((out.opacity >= 0) & (out.opacity <= 1 + 1e-6)).all()
    per_cam = {"colour": out.colour.reshape(n, hd * wd, 3), "depth": out.depth.reshape(n, -1)}
    image = torch.rand(n, 3, 224, 400)
    lidar_depth = torch.zeros(n, 224, 400)
    lidar_depth[:, 100:110, :50] = 10.0
    cams = {
        "intrinsics": torch.from_numpy(k),
        "post_transform": torch.eye(3).expand(n, 3, 3),
        "cam_to_lidar": torch.from_numpy(t),
    }
    bounds = {"pc_range": rng, "near": 2.0, "far": 58.0}
    assert depth_supervision_mask(lidar_depth, **cams, **bounds).any()
    losses = render_losses(
        per_cam["colour"], per_cam["depth"], (hd, wd), image, lidar_depth, **cams, **bounds
    )
    (losses["colour"] + losses["depth"]).backward()
    for name, p in head.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert volume.grad.abs().sum() > 0


def test_depth_loss_forms_equal_their_definitions():
    """L1 in metres (the paper) and the authors' MSE in frustum bins over the bin count:
    with D bins of Δ over [near, far], ((d − d_gt) / Δ / D)² = ((d − d_gt) / (far − near))²."""
    torch.manual_seed(0)
    hd, wd = 2, 3
    rendered = torch.rand(1, hd * wd, dtype=torch.float64) * 50 + 2
    colour = torch.full((1, hd * wd, 3), 0.5, dtype=torch.float64)
    image = torch.full((1, 3, hd, wd), 0.5, dtype=torch.float64)
    lidar = torch.rand(1, hd, wd, dtype=torch.float64) * 50 + 3
    lidar[0, 0, 0] = 0.0  # no return: not scored
    cams = {
        "intrinsics": torch.tensor([[[10.0, 0, 1.5], [0, 10.0, 1.0], [0, 0, 1]]]),
        "post_transform": torch.eye(3)[None],
        "cam_to_lidar": torch.eye(4)[None],
        "pc_range": [-100.0, -100.0, -5.0, 100.0, 100.0, 100.0],
        "near": 2.0,
        "far": 58.0,
    }
    have = lidar > 0
    err = rendered.reshape(1, hd, wd)[have] - lidar[have]
    l1 = render_losses(colour, rendered, (hd, wd), image, lidar, **cams)["depth"]
    assert float(l1) == pytest.approx(float(err.abs().mean()), rel=1e-12)
    bins, width = 112, 0.5  # the authors' nuScenes frustum: 2–58 m in 0.5 m bins
    authors = torch.nn.functional.mse_loss(
        (rendered.reshape(1, hd, wd)[have] / width) / bins, (lidar[have] / width) / bins
    )
    mse = render_losses(colour, rendered, (hd, wd), image, lidar, **cams, depth_loss="mse_bins")
    assert float(mse["depth"]) == pytest.approx(float(authors), rel=1e-12)
    with pytest.raises(ValueError, match="depth_loss"):
        render_losses(colour, rendered, (hd, wd), image, lidar, **cams, depth_loss="l2")


def test_render_depth_loss_option_reaches_the_head():
    from coocc.config import load_config

    cfg = load_config("tiny-synth", ["render.depth_loss=mse_bins"])
    head = RenderHead.from_config(cfg, 8)
    assert head.rays is not None and head.rays.depth_loss == "mse_bins"
    default = RenderHead.from_config(load_config("tiny-synth"), 8)
    assert default.rays is not None and default.rays.depth_loss == "l1"


def test_depth_loss_uses_only_pixels_with_lidar_depth():
    rendered = {"colour": torch.full((1, 4, 3), 0.5), "depth": torch.full((1, 4), 7.0)}
    image = torch.full((1, 3, 2, 2), 0.5)
    depth = torch.zeros(1, 2, 2)
    depth[0, 0, 0] = 7.0
    cams = {
        "intrinsics": torch.tensor([[[10.0, 0, 0.5], [0, 10.0, 0.5], [0, 0, 1]]]),
        "post_transform": torch.eye(3)[None],
        "cam_to_lidar": torch.eye(4)[None],
        "pc_range": [-50.0, -50.0, -5.0, 50.0, 50.0, 50.0],
        "near": 1.0,
        "far": 40.0,
    }
    losses = render_losses(rendered["colour"], rendered["depth"], (2, 2), image, depth, **cams)
    assert float(losses["colour"]) == 0.0 and float(losses["depth"]) == 0.0
    depth[0, 1, 1] = 9.0
    assert float(
        render_losses(rendered["colour"], rendered["depth"], (2, 2), image, depth, **cams)["depth"]
    ) == pytest.approx(1.0)
