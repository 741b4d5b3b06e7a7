"""The model composes its parts through their contracts: any decoder (light, OpenOccupancy)
takes DecoderInputs, gives DecoderOutputs and owns its loss; the LiDAR input is voxelized
once, before both LiDAR encoders; CoOcc never asks which decoder it holds."""

from __future__ import annotations

import ast
import inspect

import pytest
import torch
from benchmarks.batches import random_batch

from coocc.config import load_config
from coocc.losses import OccupancyTerms
from coocc.models import coocc as coocc_module
from coocc.models import lidar, lidar_sparse
from coocc.models.coocc import CoOcc
from coocc.models.decoding import DecoderInputs, DecoderOutputs

FAST = ["camera.backbone=resnet18", "camera.image_size=[48,80]"]


@pytest.mark.parametrize(
    "decoder",
    [["decoder.kind=light"], ["decoder.kind=openoccupancy", "decoder.sample_from_image=false"]],
)
def test_every_decoder_keeps_the_contract(decoder: list[str]) -> None:
    cfg = load_config("tiny-synth", [*FAST, *decoder])
    torch.manual_seed(0)
    model = CoOcc(cfg).train()
    batch = random_batch(cfg, 1, (48, 80), n_points=2000, seed=2)
    fused = torch.randn(1, cfg.camera.channels, *cfg.fused_shape)
    target = batch["occupancy"].long()
    out = model.decoder(model.adapt(fused), DecoderInputs(cfg.grid.pc_range, refine_target=target))
    assert isinstance(out, DecoderOutputs)
    assert out.logits.shape == (1, cfg.grid.num_classes + 1, *cfg.grid.occ_shape)
    assert out.coarse.shape == (1, cfg.grid.num_classes + 1, *cfg.fused_shape)
    groups = model.decoder.loss(out, target, None, OccupancyTerms())
    terms = {k: v for g in groups for k, v in g.items()}
    assert terms and all(k.startswith("loss_") and torch.isfinite(v) for k, v in terms.items())
    sum(terms.values()).backward()
    assert any(p.grad is not None for p in model.decoder.parameters())


def _calls(fn: object) -> list[ast.Call]:
    tree = ast.parse(inspect.cleandoc("\n" + inspect.getsource(fn)))  # type: ignore[arg-type]
    return [n for n in ast.walk(tree) if isinstance(n, ast.Call)]


def test_the_model_does_not_ask_which_decoder_it_holds() -> None:
    for method in (coocc_module.CoOcc.forward, coocc_module.CoOcc.loss):
        checks = [c for c in _calls(method) if getattr(c.func, "id", None) == "isinstance"]
        assert not checks, method.__name__


def test_the_lidar_encoders_do_not_voxelize() -> None:
    for module in (lidar, lidar_sparse):
        called = {getattr(c.func, "id", getattr(c.func, "attr", "")) for c in _calls(module)}
        assert not called & {"voxelize", "hard_voxels"}, module.__name__
