"""GSFusion against a naive per-voxel loop; the fusion variants' shapes and gradients."""

import numpy as np
import pytest
import torch

from coocc.models.fusion import GSFusion, make_fusion


def sparse_volumes(seed, b=2, c=4, shape=(6, 5, 4), density=(0.3, 0.15)):
    g = torch.Generator().manual_seed(seed)
    cam = torch.randn(b, c, *shape, generator=g)
    lid = torch.randn(b, c, *shape, generator=g)
    cam = cam * (torch.rand(b, 1, *shape, generator=g) < density[0])
    lid = lid * (torch.rand(b, 1, *shape, generator=g) < density[1])
    return cam, lid


def naive_omega(fusion, cam, lid):
    """ω per LiDAR voxel by brute force over every camera voxel of the same sample."""
    gate = fusion.lidar_gate
    cam_idx = torch.nonzero(cam.abs().sum(1) > 0).tolist()
    lid_idx = torch.nonzero(lid.abs().sum(1) > 0).tolist()
    out = torch.zeros(lid.shape[0], lid.shape[2], lid.shape[3], lid.shape[4], cam.shape[1])
    for b, x, y, z in lid_idx:
        cands = []
        for row, (cb, cx, cy, cz) in enumerate(cam_idx):
            if cb != b:
                continue
            d = np.float32(
                np.sqrt(np.float64(np.float32((x - cx) ** 2 + (y - cy) ** 2 + (z - cz) ** 2)))
            )
            if d <= np.float32(gate.radius):
                cands.append((d, row))
        cands.sort()
        chosen = cands[: gate.k]
        feats = [
            cam[cam_idx[r][0], :, cam_idx[r][1], cam_idx[r][2], cam_idx[r][3]] for _, r in chosen
        ]
        feats += [torch.zeros(cam.shape[1])] * (gate.k - len(chosen))
        mask = torch.tensor([1.0] * len(chosen) + [0.0] * (gate.k - len(chosen)))
        w = gate.act(gate.linear(torch.cat([torch.cat(feats), mask])))
        out[b, x, y, z] = w if chosen else torch.zeros_like(w)
    return out.movedim(-1, 1)


@pytest.mark.parametrize("k", [1, 2, 3])
def test_gsfusion_equals_naive_loop(k):
    torch.manual_seed(k)
    cam, lid = sparse_volumes(k)
    fusion = GSFusion(4, k=k, radius=2.0, activation="sigmoid")
    omega = naive_omega(fusion, cam, lid)
    expected = fusion.reduce(torch.cat([cam, lid, lid * omega], dim=1))
    torch.testing.assert_close(fusion(cam, lid), expected, rtol=1e-5, atol=1e-6)


def test_no_neighbour_within_r_gives_zero_and_batches_never_mix():
    cam = torch.zeros(2, 3, 8, 8, 4)
    lid = torch.zeros(2, 3, 8, 8, 4)
    lid[0, :, 1, 1, 1] = 1.0  # a LiDAR voxel in sample 0 ...
    cam[1, :, 1, 1, 1] = 2.0  # ... whose only close camera voxel is in sample 1
    cam[0, :, 7, 7, 3] = 2.0  # sample 0's camera voxel is far away
    fusion = GSFusion(3, k=2, radius=2.0, activation="sigmoid")  # sigmoid(bias) would be > 0
    ids = torch.nonzero(lid.abs().sum(1) > 0)
    cam_ids = torch.nonzero(cam.abs().sum(1) > 0)
    omega = fusion.lidar_gate(cam, ids, cam_ids)
    assert torch.equal(omega, torch.zeros_like(omega))
    lid[1, :, 2, 1, 1] = 1.0  # sample 1's LiDAR voxel has a neighbour
    ids = torch.nonzero(lid.abs().sum(1) > 0)
    omega = fusion.lidar_gate(cam, ids, cam_ids)
    assert (omega[1] > 0).all() and torch.equal(omega[0], torch.zeros(3))


@pytest.mark.parametrize(
    ("kind", "two_way"),
    [("gsfusion", False), ("gsfusion", True), ("concat", False), ("weighted", False)],
)
def test_every_parameter_gets_a_gradient(kind, two_way):
    cam, lid = sparse_volumes(0, c=4, density=(0.6, 0.4))
    cam.requires_grad_(True)
    lid.requires_grad_(True)
    fusion = make_fusion(kind, 4, k=2, radius=2.0, two_way=two_way)
    out = fusion(cam, lid)
    assert out.shape == cam.shape
    out.square().mean().backward()
    for name, p in fusion.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert cam.grad.abs().sum() > 0 and lid.grad.abs().sum() > 0


def test_unknown_fusion_is_named():
    with pytest.raises(ValueError, match="'kind'"):
        make_fusion("attention", 4)
