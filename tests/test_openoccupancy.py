"""The OpenOccupancy decoder: 3D ResNet and FPN3D shapes, the head's refinement rules
(children, top-k, unrefined = free), the camera projection against a per-point
reference, and a whole model with it training every parameter."""

import numpy as np
import pytest
import torch
from benchmarks.batches import random_batch

from coocc.config import load_config
from coocc.models.coocc import CoOcc
from coocc.models.openoccupancy import (
    FREE,
    CameraGeometry,
    FPN3d,
    OccupancyHead,
    ResNet3d,
    _children,
    group_norm,
    project_to_images,
)

RANGE = (-8.0, -8.0, -2.0, 8.0, 8.0, 2.0)


def test_resnet3d_and_fpn3d_shapes():
    enc = ResNet3d(4, (8, 16, 32, 64), blocks=2)
    levels = enc(torch.randn(1, 4, 10, 10, 3))
    assert [tuple(x.shape[1:]) for x in levels] == [
        (8, 10, 10, 3), (16, 5, 5, 2), (32, 3, 3, 1), (64, 2, 2, 1)
    ]  # fmt: skip
    assert sum(isinstance(m, torch.nn.Module) for m in enc.stages[1]) == 2
    outs = FPN3d((8, 16, 32, 64), 12)(levels)
    assert [tuple(o.shape[1:]) for o in outs] == [(12, *x.shape[2:]) for x in levels]


def test_group_norm_keeps_several_channels_per_group():
    """A one-channel group on (N, C) features would output only the bias (it caused a
    constant fine head in tiny configs); the authors' widths keep their 16 groups."""
    for c in (4, 8, 16, 32, 48, 64, 128):
        assert c // group_norm(c).num_groups >= 4
    assert group_norm(64).num_groups == group_norm(128).num_groups == 16
    x = torch.randn(50, 8)
    with torch.no_grad():
        assert float(group_norm(8)(x).std(dim=0).min()) > 0.5


def test_children_match_a_loop():
    parents = torch.tensor([[0, 1, 2, 0], [1, 0, 0, 3]])
    got = _children(parents, 2).tolist()
    want = [
        [b, x * 2 + i, y * 2 + j, z * 2 + k]
        for b, x, y, z in parents.tolist()
        for i in range(2)
        for j in range(2)
        for k in range(2)
    ]
    assert got == want


def _camera(h=48, w=64):
    k = torch.tensor([[40.0, 0, 31.5], [0, 40.0, 23.5], [0, 0, 1]])
    # Camera looking along +x of the LiDAR frame (OpenCV: z forward, x right, y down).
    rot = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    t = torch.eye(4)
    t[:3, :3] = rot
    t[:3, 3] = torch.tensor([0.5, 0.2, 1.0])
    post = torch.diag(torch.tensor([0.5, 0.5, 1.0]))
    return CameraGeometry(k[None, None], post[None, None], t[None, None], (h // 2, w // 2))


def test_projection_matches_a_per_point_reference():
    geo = _camera()
    pts = torch.tensor([[5.0, 0.0, 0.0], [3.0, 1.0, -0.5], [-2.0, 0.0, 0.0], [4.0, 30.0, 0]])
    norm, inside = project_to_images(pts, geo, 0)
    k, post, t = (a[0, 0].double().numpy() for a in (geo.intrinsics, geo.post_transform,
                                                     geo.cam_to_lidar))  # fmt: skip
    h, w = geo.image_size
    for i, p in enumerate(pts.double().numpy()):
        cam = np.linalg.inv(t) @ np.append(p, 1.0)
        u, v, z = post @ k @ cam[:3]
        u, v = u / z, v / z
        xn, yn = (2 * u + 1) / w - 1, (2 * v + 1) / h - 1
        want_inside = cam[2] > 1e-3 and abs(xn) <= 1 and abs(yn) <= 1
        assert bool(inside[0, i]) == want_inside
        if cam[2] > 1e-3:
            np.testing.assert_allclose(norm[0, i].double().numpy(), [xn, yn], atol=1e-5)


def test_image_sampling_lands_on_the_lss_pixel_convention():
    """A feature map whose value is the pixel u of each stride-s cell centre (the LSS
    frustum's j·s + (s−1)/2) read back at a projected point gives that point's pixel u."""
    s, hf, wf = 4, 6, 8
    h, w = hf * s, wf * s
    u_centres = torch.arange(wf, dtype=torch.float32) * s + (s - 1) / 2
    fmap = u_centres.expand(1, 1, hf, wf).clone()
    k = torch.tensor([[20.0, 0, 15.5], [0, 20.0, 11.5], [0, 0, 1]])
    rot = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    t = torch.eye(4)
    t[:3, :3] = rot
    geo = CameraGeometry(k[None, None], torch.eye(3)[None, None], t[None, None], (h, w))
    pts = torch.tensor([[6.0, y, 0.0] for y in (-2.0, -1.0, 0.0, 0.7, 2.0)])
    norm, inside = project_to_images(pts, geo, 0)
    assert bool(inside.all())
    got = torch.nn.functional.grid_sample(fmap, norm[:, :, None], align_corners=False)[0, 0, :, 0]
    u = (k @ (rot.T @ pts.T)).T
    np.testing.assert_allclose(got.numpy(), (u[:, 0] / u[:, 2]).numpy(), atol=1e-4)


def _head(topk=0, image_channels=0):
    torch.manual_seed(0)
    return OccupancyHead(16, 2, 5, cascade_ratio=2, image_channels=image_channels, fine_topk=topk)


def test_unrefined_children_are_free_and_refined_ones_carry_point_logits():
    head = _head().eval()
    levels = [torch.randn(1, 16, 4, 4, 2), torch.randn(1, 16, 2, 2, 1)]
    out = head(levels, RANGE)
    occupied = out.coarse.argmax(1) != FREE
    assert 0 < int(occupied.sum()) < occupied.numel()  # both cases present
    fine_pred = out.logits.argmax(1)  # (1, 8, 8, 4)
    parent_free = ~occupied.repeat_interleave(2, 1).repeat_interleave(2, 2).repeat_interleave(2, 3)
    assert bool((fine_pred[parent_free] == FREE).all())
    assert out.point_index is not None and out.point_logits is not None
    assert out.point_index.shape[0] == 8 * int(occupied.sum())
    at = out.logits.permute(0, 2, 3, 4, 1)[tuple(out.point_index.T)]
    torch.testing.assert_close(at, out.point_logits)


def test_training_refines_at_most_topk_coarse_voxels():
    head = _head(topk=3).train()
    out = head([torch.randn(1, 16, 4, 4, 2), torch.randn(1, 16, 2, 2, 1)], RANGE)
    assert out.point_index is not None
    assert out.point_index.shape[0] == 3 * 8


def test_image_head_needs_the_camera_features():
    head = _head(image_channels=6).eval()
    with pytest.raises(ValueError, match="image_features"):
        head([torch.randn(1, 16, 4, 4, 2), torch.randn(1, 16, 2, 2, 1)], RANGE)


@pytest.mark.parametrize("branch", ["fused", "lidar"])
def test_model_with_openoccupancy_decoder_trains_every_parameter(branch):
    torch.manual_seed(0)
    overrides = [
        "decoder.kind=openoccupancy", "decoder.stage_channels=[16,32,64,64]",
        "decoder.fpn_channels=32", "decoder.fine_topk=2000", "loss.sem_scal=1",
        "loss.geo_scal=1", "loss.normalise=true", "render.n_samples=8",
    ]  # fmt: skip
    if branch == "lidar":
        overrides.append("camera.enabled=false")
    cfg = load_config("tiny-synth", overrides)
    model = CoOcc(cfg).train()
    batch = random_batch(cfg, 1, (64, 112), n_points=5000)
    out = model(batch)
    assert out.logits.shape == (1, cfg.grid.num_classes + 1, *cfg.grid.occ_shape)
    assert out.decoded.point_logits is not None and out.decoded.point_logits.shape[0] > 0
    terms = model.loss(out, batch)
    assert {"loss_coarse_ce", "loss_ce", "loss_coarse_lovasz", "loss_lovasz"} <= set(terms)
    # loss.normalise: each occupancy / depth term adds 1 to the total (terms returned raw)
    normalised = [k for k in terms if k != "loss" and "render" not in k]
    rendering = sum(float(v.detach()) for k, v in terms.items() if "render" in k)
    total = float(terms["loss"].detach())
    assert total == pytest.approx(len(normalised) + rendering, rel=1e-5)
    terms["loss"].backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert not missing, missing
    assert (model.decoder.head.image_in is not None) == (branch == "fused")
