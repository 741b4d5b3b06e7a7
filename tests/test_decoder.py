"""The cascade decoder: refined children where occupancy is likely, parents elsewhere."""

import pytest
import torch
import torch.nn.functional as F

from coocc.labels import IGNORE
from coocc.losses import children_ce
from coocc.models.decoder import OccupancyDecoder, upsample_nearest
from coocc.models.decoding import DecoderInputs

RANGE = (0.0, 0.0, 0.0, 8.0, 8.0, 4.0)


def _inputs(target=None, counts=None):  # type: ignore[no-untyped-def]
    return DecoderInputs(RANGE, refine_target=target, point_counts=counts)


def test_cascade_refines_only_the_chosen_voxels():
    torch.manual_seed(0)
    dec = OccupancyDecoder(8, 5, cascade_ratio=2, max_refine=3).eval()
    x = torch.randn(2, 8, 4, 4, 2)
    target = torch.zeros(2, 8, 8, 4, dtype=torch.long)
    target[1, 2:4, 6:8, 0:2] = 3  # GT occupancy inside coarse voxel (1, 1, 3, 0)
    with torch.no_grad():
        out = dec(x, _inputs(target))
    coarse, fine = out.coarse, out.logits
    assert coarse.shape == (2, 5, 4, 4, 2) and fine.shape == (2, 5, 8, 8, 4)
    parent = coarse.repeat_interleave(2, 2).repeat_interleave(2, 3).repeat_interleave(2, 4)
    changed = (fine != parent).any(dim=1)  # (B, X, Y, Z)
    per_coarse = changed.view(2, 4, 2, 4, 2, 2, 2).any(6).any(4).any(2)
    assert int(per_coarse.sum()) <= 3  # at most max_refine coarse voxels refined
    assert per_coarse[1, 1, 3, 0]  # the GT-occupied one is among them
    # Children of a refined voxel differ from each other (offsets enter the head).
    kids = fine[1, :, 2:4, 6:8, 0:2].reshape(5, -1)
    assert not torch.allclose(kids[:, 0], kids[:, -1])


@pytest.mark.parametrize("threshold", [0.5, 0.25, 0.1])
def test_inference_refines_the_coarse_voxels_above_the_threshold(threshold):
    """Without a target, exactly the coarse voxels whose predicted occupancy 1 − p(free)
    exceeds ``refine_threshold`` are refined."""
    torch.manual_seed(1)
    dec = OccupancyDecoder(8, 5, cascade_ratio=2, max_refine=None, refine_threshold=threshold)
    # Coarse logits whose occupancies run evenly from 0.03 to 0.97 over the 32 voxels
    # (class 0's logit log(4 (1 − q) / q) against four classes at 0).
    q = torch.linspace(0.03, 0.97, 32).view(1, 4, 4, 2)
    logits = torch.zeros(1, 5, 4, 4, 2)
    logits[:, 0] = torch.log(4 * (1 - q) / q)

    class Fixed(torch.nn.Module):
        def forward(self, feat):  # type: ignore[no-untyped-def]
            return logits

    dec.coarse_head = Fixed()
    with torch.no_grad():
        out = dec.eval()(torch.randn(1, 8, 4, 4, 2), _inputs())
    coarse, fine = out.coarse, out.logits
    assert torch.allclose(1.0 - coarse.softmax(1)[:, 0], q, atol=1e-5)
    parent = coarse.repeat_interleave(2, 2).repeat_interleave(2, 3).repeat_interleave(2, 4)
    changed = (fine != parent).any(dim=1).view(1, 4, 2, 4, 2, 2, 2).any(6).any(4).any(2)
    assert torch.equal(changed, q > threshold)


def test_gradients_reach_the_refine_head():
    dec = OccupancyDecoder(8, 5, cascade_ratio=2)
    x = torch.randn(1, 8, 4, 4, 2, requires_grad=True)
    target = torch.randint(0, 5, (1, 8, 8, 4))
    out = dec(x, _inputs(target))
    out.logits.square().mean().backward()
    assert all(p.grad is not None for p in dec.refine.parameters())
    assert x.grad.abs().sum() > 0


def test_upsample_nearest_copies_each_voxel_into_its_children():
    x = torch.randn(2, 3, 4, 5, 6)
    want = x.repeat_interleave(2, 2).repeat_interleave(2, 3).repeat_interleave(2, 4)
    assert torch.equal(upsample_nearest(x, 2), want)


def test_children_ce_equals_the_cross_entropy_of_the_upsampled_logits():
    torch.manual_seed(0)
    coarse = torch.randn(2, 5, 3, 4, 2, dtype=torch.float64)
    target = torch.randint(0, 5, (2, 6, 8, 4))
    target[target == 4] = IGNORE
    for weight in (None, torch.rand(5, dtype=torch.float64) + 0.1):
        a, b = coarse.clone().requires_grad_(), coarse.clone().requires_grad_()
        got = children_ce(a, target, 2, weight)
        want = F.cross_entropy(upsample_nearest(b, 2), target, weight=weight, ignore_index=IGNORE)
        torch.testing.assert_close(got, want)
        got.backward()
        want.backward()
        torch.testing.assert_close(a.grad, b.grad)


def test_trilinear_upsampling_is_grid_sample_at_the_children_centres():
    # The decoder reads its children's features from the upsampled volume; the former
    # per-batch grid_sample at the children's centres (border padding) is the reference.
    torch.manual_seed(1)
    feat = torch.randn(2, 3, 4, 5, 3, dtype=torch.float64)
    up = F.interpolate(feat, size=(8, 10, 6), mode="trilinear", align_corners=False)
    idx = torch.stack(torch.meshgrid(*(torch.arange(n) for n in (8, 10, 6)), indexing="ij"), -1)
    norm = (idx.to(torch.float64) + 0.5) / torch.tensor([8.0, 10.0, 6.0]) * 2 - 1
    grid = norm.flip(-1).reshape(1, 1, 1, -1, 3).expand(2, -1, -1, -1, -1)
    sampled = F.grid_sample(feat, grid, mode="bilinear", padding_mode="border", align_corners=False)
    torch.testing.assert_close(up.reshape(2, 3, -1), sampled.reshape(2, 3, -1))


def test_point_evidence_reaches_exactly_the_refined_children_that_hold_points():
    torch.manual_seed(0)
    dec = OccupancyDecoder(8, 5, cascade_ratio=2, max_refine=None, point_evidence=True).eval()
    x = torch.randn(1, 8, 4, 4, 2)
    target = torch.zeros(1, 8, 8, 4, dtype=torch.long)
    target[0, 2:4, 6:8, 0:2] = 3  # coarse voxel (1, 3, 0) is refined (GT occupancy)
    none = torch.zeros(1, 8, 8, 4, dtype=torch.int64)
    some = none.clone()
    some[0, 3, 7, 1] = 5  # a child of the refined voxel
    some[0, 0, 0, 0] = 5  # a child of a voxel that may or may not be refined
    with torch.no_grad():
        a = dec(x, _inputs(target, none))
        b = dec(x, _inputs(target, some))
    differs = (a.logits != b.logits).any(dim=1)[0]
    assert differs[3, 7, 1]  # the refined child with points sees them
    refined = (a.logits != upsample_nearest(a.coarse, 2)).any(dim=1)[0]
    expect = torch.zeros_like(differs)
    expect[3, 7, 1] = True
    expect[0, 0, 0] = bool(refined[0, 0, 0])
    assert torch.equal(differs, expect)  # nothing else changes
    torch.testing.assert_close(a.coarse, b.coarse)  # the coarse head reads no points
    with pytest.raises(ValueError, match="argument 'point_counts': required"):
        dec(x, _inputs(target))
