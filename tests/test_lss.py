"""LSS view transform: frustum geometry and voxel pooling against naive references."""

import numpy as np
import torch
from benchmarks.cases import nuscenes_like_rig

from coocc.models.lss import LSSViewTransform, depth_values, frustum_points, splat


def test_frustum_points_project_back_to_their_pixel_at_their_depth():
    k, t = nuscenes_like_rig(2)
    ki, ti = torch.from_numpy(k)[None], torch.from_numpy(t)[None]
    post = torch.tensor([[0.5, 0, -3.0], [0, 0.5, 1.0], [0, 0, 1]]).expand(1, 2, 3, 3)
    depths = depth_values((2.0, 10.0, 2.0), torch.device("cpu"))
    assert depths.tolist() == [3.0, 5.0, 7.0, 9.0]
    pts = frustum_points(ki, post, ti, (3, 5), 16, depths)  # (1, 2, 4, 3, 5, 3)
    for c in range(2):
        l2c = np.linalg.inv(t[c].astype(np.float64))
        cam = pts[0, c].double().numpy() @ l2c[:3, :3].T + l2c[:3, 3]
        np.testing.assert_allclose(
            cam[..., 2], np.broadcast_to(depths.numpy()[:, None, None], cam.shape[:-1]), rtol=1e-5
        )
        uvw = cam @ (post[0, c].double().numpy() @ k[c].astype(np.float64)).T
        uv = uvw[..., :2] / uvw[..., 2:]
        u_expect = np.arange(5) * 16 + 7.5
        v_expect = np.arange(3) * 16 + 7.5
        np.testing.assert_allclose(uv[..., 0], np.broadcast_to(u_expect, uv.shape[:-1]), atol=1e-3)
        np.testing.assert_allclose(
            uv[..., 1], np.broadcast_to(v_expect[:, None], uv.shape[:-1]), atol=1e-3
        )


def test_splat_equals_a_loop():
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(2, 1, 4, 3, 3, 3, generator=g) * 12 - 6  # some outside [-5, 5)
    prob = torch.rand(2, 4, 3, 3, generator=g)
    context = torch.randn(2, 5, 3, 3, generator=g)
    vol = splat(prob, context, pts, 1.0, (-5.0, -5.0, -5.0, 5.0, 5.0, 5.0))
    expect = torch.zeros(2, 5, 10, 10, 10)
    for b in range(2):
        for d, h, w in np.ndindex(4, 3, 3):
            i = torch.floor(pts[b, 0, d, h, w] + 5).long()
            if ((i >= 0) & (i < 10)).all():
                expect[b, :, i[0], i[1], i[2]] += prob[b, d, h, w] * context[b, :, h, w]
    torch.testing.assert_close(vol, expect)


def test_view_transform_shapes_and_gradients():
    k, t = nuscenes_like_rig(2)
    lss = LSSViewTransform(
        in_channels=16,
        channels=8,
        depth_bins=(2.0, 30.0, 1.0),
        stride=16,
        voxel_size=1.0,
        pc_range=(-30.0, -30.0, -3.0, 30.0, 30.0, 3.0),
    )
    feats = torch.randn(1, 2, 16, 8, 12, requires_grad=True)
    post = torch.eye(3).expand(1, 2, 3, 3) * torch.tensor([0.1, 0.1, 1.0])[:, None]
    vol, logits = lss(feats, torch.from_numpy(k)[None], post, torch.from_numpy(t)[None])
    assert vol.shape == (1, 8, 60, 60, 6) and logits.shape == (1, 2, 28, 8, 12)
    assert (vol.abs().sum(1) > 0).sum() > 50
    vol.square().mean().backward()
    assert feats.grad.abs().sum() > 0
    for name, p in lss.named_parameters():
        assert p.grad is not None, name


def test_a_fixed_rig_reuses_its_pooling_plan_and_a_new_one_replans():
    k, t = nuscenes_like_rig(2)
    lss = LSSViewTransform(
        in_channels=8,
        channels=4,
        depth_bins=(2.0, 30.0, 2.0),
        stride=16,
        voxel_size=1.0,
        pc_range=(-30.0, -30.0, -3.0, 30.0, 30.0, 3.0),
    ).eval()
    feats = torch.randn(1, 2, 8, 4, 6)
    ki, ti = torch.from_numpy(k)[None], torch.from_numpy(t)[None]
    post = torch.eye(3).expand(1, 2, 3, 3) * torch.tensor([0.05, 0.05, 1.0])[:, None]
    with torch.no_grad():
        first, _ = lss(feats, ki, post, ti)
        kept = lss._last_plan.get((ki, post, ti), (4, 6))
        assert kept is not None
        again, _ = lss(feats, ki, post.clone(), ti)
        assert lss._last_plan.get((ki, post, ti), (4, 6)) is kept and torch.equal(first, again)
        moved = post.clone()
        moved[..., 0, 2] = 10.0  # a crop: other pixels, other voxels
        shifted, _ = lss(feats, ki, moved, ti)
        now = lss._last_plan.get((ki, moved, ti), (4, 6))
        assert now is not None and now[0] is not kept[0] and not torch.equal(first, shifted)
        assert lss._last_plan.get((ki, post, ti), (4, 6)) is None  # one rig kept
        pts = frustum_points(ki, moved, ti, (4, 6), 16, depth_values((2.0, 30.0, 2.0), "cpu"))
        logits, context = lss.depthnet(feats.flatten(0, 1))
        want = splat(logits.softmax(1), context, pts, 1.0, lss.pc_range)
        torch.testing.assert_close(shifted, want)
