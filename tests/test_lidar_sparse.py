"""The sparse LiDAR encoder: lands on the fused grid of every preset, trains every
parameter, marks the fused voxels it covers, and takes an empty sweep."""

import pytest
import torch
from benchmarks.batches import random_batch

from coocc.config import PRESETS, load_config
from coocc.models.coocc import CoOcc
from coocc.models.lidar_input import LidarPreprocessor
from coocc.models.lidar_sparse import SparseLidarBranch


def _voxels(cfg, pts, batch, b, *, training=False):  # type: ignore[no-untyped-def]
    """The model's LiDAR input of these points (its one voxelization)."""
    return LidarPreprocessor.from_config(cfg).train(training)(pts, batch, b)


def _points(cfg, n=4000, seed=0):
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor(cfg.grid.pc_range[:3])
    hi = torch.tensor(cfg.grid.pc_range[3:])
    xyz = lo + torch.rand(n, 3, generator=g) * (hi - lo)
    return torch.cat([xyz, torch.rand(n, 2, generator=g)], dim=1)


@pytest.mark.parametrize("name", [p for p in PRESETS if load_config(p).lidar.enabled])
def test_output_lands_on_the_fused_grid_of_every_preset(name):
    cfg = load_config(name, ["lidar.encoder=sparse", "lidar.base_channels=4"])
    branch = SparseLidarBranch.from_config(cfg).eval()
    stages = len(branch.stages)
    assert 2**stages == cfg.lidar_stride
    pts = _points(cfg)
    with torch.no_grad():
        volume, mask = branch(_voxels(cfg, pts, torch.zeros(len(pts), dtype=torch.int64), 1))
    assert volume.shape == (1, cfg.lidar.channels, *cfg.fused_shape)
    assert mask.shape == (1, *cfg.fused_shape) and bool(mask.any())
    # Features only where the encoder has output sites.
    assert not bool(volume.abs().sum(1)[~mask].any())


def test_encoder_trains_every_parameter_and_covers_the_lidar_voxels():
    torch.manual_seed(0)
    cfg = load_config("tiny-synth", ["lidar.encoder=sparse", "lidar.base_channels=8"])
    branch = SparseLidarBranch.from_config(cfg).train()
    pts = torch.cat([_points(cfg, seed=1), _points(cfg, seed=2)])
    batch = torch.arange(2).repeat_interleave(len(pts) // 2)
    volume, mask = branch(_voxels(cfg, pts, batch, 2, training=True))
    volume.square().mean().backward()
    missing = [n for n, p in branch.named_parameters() if p.grad is None]
    assert not missing, missing
    # Every fused voxel holding a point inside the range is covered.
    lo = torch.tensor(cfg.grid.pc_range[:3])
    idx = torch.floor((pts[:, :3] - lo) / cfg.fused_voxel_size).long()
    assert bool(mask[batch, idx[:, 0], idx[:, 1], idx[:, 2]].all())


def test_no_points_give_an_empty_volume():
    cfg = load_config("tiny-synth", ["lidar.encoder=sparse"])
    branch = SparseLidarBranch.from_config(cfg).eval()
    volume, mask = branch(_voxels(cfg, torch.zeros(0, 5), torch.zeros(0, dtype=torch.int64), 2))
    assert volume.shape == (2, cfg.lidar.channels, *cfg.fused_shape)
    assert not bool(volume.any()) and not bool(mask.any())


def test_fused_model_with_the_sparse_encoder_trains():
    torch.manual_seed(0)
    cfg = load_config("tiny-synth", ["lidar.encoder=sparse", "render.n_samples=8"])
    model = CoOcc(cfg).train()
    batch = random_batch(cfg, 1, (64, 112), n_points=5000)
    model.loss(model(batch), batch)["loss"].backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert not missing, missing
