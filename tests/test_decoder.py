"""The cascade decoder: refined children where occupancy is likely, parents elsewhere."""

import torch

from coocc.models.decoder import OccupancyDecoder


def test_cascade_refines_only_the_chosen_voxels():
    torch.manual_seed(0)
    dec = OccupancyDecoder(8, 5, cascade_ratio=2, max_refine=3).eval()
    x = torch.randn(2, 8, 4, 4, 2)
    target = torch.zeros(2, 8, 8, 4, dtype=torch.long)
    target[1, 2:4, 6:8, 0:2] = 3  # GT occupancy inside coarse voxel (1, 1, 3, 0)
    with torch.no_grad():
        out = dec(x, target)
    coarse, fine = out["coarse"], out["logits"]
    assert coarse.shape == (2, 5, 4, 4, 2) and fine.shape == (2, 5, 8, 8, 4)
    parent = coarse.repeat_interleave(2, 2).repeat_interleave(2, 3).repeat_interleave(2, 4)
    changed = (fine != parent).any(dim=1)  # (B, X, Y, Z)
    per_coarse = changed.view(2, 4, 2, 4, 2, 2, 2).any(6).any(4).any(2)
    assert int(per_coarse.sum()) <= 3  # at most max_refine coarse voxels refined
    assert per_coarse[1, 1, 3, 0]  # the GT-occupied one is among them
    # Children of a refined voxel differ from each other (offsets enter the head).
    kids = fine[1, :, 2:4, 6:8, 0:2].reshape(5, -1)
    assert not torch.allclose(kids[:, 0], kids[:, -1])


def test_gradients_reach_the_refine_head():
    dec = OccupancyDecoder(8, 5, cascade_ratio=2)
    x = torch.randn(1, 8, 4, 4, 2, requires_grad=True)
    target = torch.randint(0, 5, (1, 8, 8, 4))
    out = dec(x, target)
    out["logits"].square().mean().backward()
    assert all(p.grad is not None for p in dec.refine.parameters())
    assert x.grad.abs().sum() > 0
