"""``optim.global_batch``: the per-rank micro-batch and accumulation it implies, its errors,
and that an accumulated step is the step of the whole batch at once."""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from torch import nn

from coocc.config import ConfigError, OptimConfig, load_config
from coocc.data.batch import Batch
from coocc.synth.presets import preset
from coocc.synth.sample import make_sample
from coocc.synth.writers import write_nuscenes
from coocc.training import trainer as trainer_module
from coocc.training.run_dir import read_jsonl
from coocc.training.trainer import Trainer, batch_plan

# A camera-only model small enough for a step in about a second on two cores.
FAST = [
    "lidar.enabled=false",
    "render.enabled=false",
    "camera.image_size=[48,80]",
    "camera.channels=8",
    "camera.fpn_channels=16",
    "decoder.channels=8",
    "loss.class_weights=none",
    "optim.epochs=1",
    "optim.milestones=[]",
]


@pytest.mark.parametrize(
    ("global_batch", "world", "batch_size", "plan"),
    [
        (8, 1, 1, (1, 8)),
        (8, 1, 2, (2, 4)),
        (8, 1, 8, (8, 1)),
        (8, 1, 16, (8, 1)),  # batch_size only caps: never more than the rank's share
        (8, 2, 1, (1, 4)),
        (8, 2, 4, (4, 1)),
        (8, 2, 64, (4, 1)),
        (8, 8, 1, (1, 1)),  # the paper: 8 GPUs × 1
        (8, 8, 4, (1, 1)),
        (16, 8, 1, (1, 2)),
    ],
)
def test_plan_of_a_global_batch(global_batch: int, world: int, batch_size: int, plan: tuple):
    o = OptimConfig(global_batch=global_batch, batch_size=batch_size)
    assert batch_plan(o, world) == plan


def test_plan_against_its_definition():
    """Over a grid of settings: a plan is returned exactly when the global batch splits
    into whole micro-batches, and then covers the global batch with the largest allowed
    micro-batch."""
    for g, world, bs in itertools.product(range(1, 25), (1, 2, 3, 8), range(1, 10)):
        o = OptimConfig(global_batch=g, batch_size=bs)
        per_rank = g / world
        micro = min(bs, per_rank)
        feasible = per_rank.is_integer() and per_rank >= 1 and (per_rank / micro).is_integer()
        if not feasible:
            with pytest.raises(ConfigError, match=r"^optim\.global_batch: "):
                batch_plan(o, world)
            continue
        m, acc = batch_plan(o, world)
        assert m * acc * world == g and m == micro and m <= bs, (g, world, bs)


def test_without_global_batch_the_plan_is_the_old_one():
    assert batch_plan(OptimConfig(batch_size=4, accumulate=3), 1) == (4, 3)
    assert batch_plan(OptimConfig(batch_size=4, accumulate=3), 2) == (2, 3)
    assert batch_plan(OptimConfig(batch_size=8), 8) == (1, 1)
    with pytest.raises(ConfigError, match=r"^optim\.batch_size: 4 is not divisible by 8"):
        batch_plan(OptimConfig(batch_size=4), 8)


def test_global_batch_errors_name_the_key():
    with pytest.raises(ConfigError, match=r"optim\.global_batch: 6 samples .* 4 ranks"):
        batch_plan(OptimConfig(global_batch=6), 4)
    with pytest.raises(ConfigError, match=r"optim\.global_batch: 2 samples .* 8 ranks"):
        batch_plan(OptimConfig(global_batch=2), 8)
    with pytest.raises(ConfigError, match=r"optim\.global_batch: 12 .* 6 samples per rank.*4"):
        batch_plan(OptimConfig(global_batch=12, batch_size=4), 2)
    with pytest.raises(ConfigError, match=r"optim\.accumulate"):
        load_config("tiny-synth", ["optim.global_batch=8", "optim.accumulate=2"])
    with pytest.raises(ConfigError, match=r"optim\.global_batch"):
        load_config("tiny-synth", ["optim.global_batch=0"])


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    cfg = preset("nusc-tiny", sweeps=1)
    write_nuscenes(root, [make_sample(s, cfg) for s in (1, 2, 3)], split="train")
    return root


def _trainer(data: Path, out: Path, *overrides: str) -> Trainer:
    cfg = load_config("tiny-synth", [*FAST, *overrides])
    return Trainer(cfg, data, out, val_split=None, device="cpu", progress=False)


def test_trainer_reads_the_plan_everywhere(data: Path, tmp_path: Path):
    with _trainer(data, tmp_path / "a", "optim.global_batch=4", "optim.batch_size=2") as t:
        assert (t.micro_batch, t.accumulate) == (2, 2)
        assert t.sampler.batch_size == t.loader.batch_size == 2
        # 3 samples: 2 micro-batches (2 + 1), one optimiser step.
        assert t.sampler.batches_per_epoch() == 2 and t.steps_per_epoch == 1
    with _trainer(data, tmp_path / "b", "optim.global_batch=2", "optim.batch_size=1") as t:
        assert (t.micro_batch, t.accumulate) == (1, 2)
        assert t.sampler.batches_per_epoch() == 3 and t.steps_per_epoch == 2
    with _trainer(data, tmp_path / "c", "optim.batch_size=1", "optim.accumulate=3") as t:
        assert (t.micro_batch, t.accumulate, t.steps_per_epoch) == (1, 3, 1)
    with pytest.raises(ConfigError, match=r"optim\.global_batch: 3 .* optim\.batch_size 2"):
        _trainer(data, tmp_path / "d", "optim.global_batch=3", "optim.batch_size=2")
    _trainer(data, tmp_path / "d", "optim.batch_size=2").close()  # the folder was released


def _without_batchnorm(model: nn.Module) -> None:
    """Replaces every BatchNorm by the identity (in place)."""
    for module in list(model.modules()):
        for name, child in list(module.named_children()):
            if isinstance(child, nn.modules.batchnorm._BatchNorm):
                setattr(module, name, nn.Identity())
    assert not any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in model.modules())


def _per_sample_loss(outputs, batch) -> dict[str, torch.Tensor]:
    """A loss that is the mean over the batch of per-sample terms (fine and coarse
    logits, depth logits), so it can be split over micro-batches exactly."""
    per = (
        outputs.logits.float().square().flatten(1).mean(1)
        + outputs.coarse_logits.float().square().flatten(1).mean(1)
        + outputs.depth_logits.float().logsumexp(2).flatten(1).mean(1)
    )
    return {"loss_per_sample": per.mean(), "loss": per.mean()}


@pytest.fixture
def float64(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Models built in float64 and batches cast to it on their way to the device."""
    to_device = trainer_module.to_device

    def to_device64(batch: Batch, device: torch.device) -> Batch:
        out = to_device(batch, device)
        for k, v in out.items():
            if isinstance(v, torch.Tensor) and v.is_floating_point():
                out[k] = v.double()  # type: ignore[literal-required]
        return out

    monkeypatch.setattr(trainer_module, "to_device", to_device64)
    default = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(default)


def _one_step(data: Path, out: Path, *overrides: str) -> tuple[dict, dict, float]:
    """(parameters before, after, the logged loss) of one SGD step of the trainer."""
    t = _trainer(data, out, "train.max_steps=1", "optim.grad_clip=1e9", "decoder.max_refine=null",
                 *overrides)  # fmt: skip
    _without_batchnorm(t.model)
    t.model.loss = _per_sample_loss  # type: ignore[method-assign]
    t.optimizer = torch.optim.SGD(t.model.parameters(), lr=0.5)
    before = {k: v.detach().clone() for k, v in t.model.named_parameters()}
    t.fit()
    after = {k: v.detach() for k, v in t.model.named_parameters()}
    (record,) = [r for r in read_jsonl(out / "metrics.jsonl") if "loss" in r]
    return before, after, record["loss"]


@pytest.mark.slow  # the accumulation plan itself is tested in make test
def test_accumulated_step_equals_the_whole_batch_step(
    data: Path, tmp_path: Path, float64: None
) -> None:
    """global_batch 2 in micro-batches of 1 (accumulation 2) takes the step that
    batch_size 2 takes on the same two samples.

    An honest comparison needs a model whose batch-2 forward is two batch-1 forwards:
    BatchNorm's batch statistics and the occupancy loss (Lovász, weighted mean CE over
    the batch's voxels) couple the samples, so this test replaces BatchNorm with the
    identity and the loss with a mean of per-sample terms. What remains under test is the
    trainer: the same samples in the step, gradients accumulated over the micro-batches
    and each scaled by 1 / accumulate, one optimiser step at the window's end, and the
    logged loss. Plain SGD (and no clipping) is used because Adam's first step is
    ≈ lr·sign(g) and would hide a wrong gradient scale; float64 because in float32 the
    two runs sum their gradients in different orders (a bias's gradient is a sum over
    the whole volume), which leaves a difference in the fourth digit.
    """
    init, whole, loss_whole = _one_step(data, tmp_path / "whole", "optim.batch_size=2")
    init2, accum, loss_accum = _one_step(
        data, tmp_path / "accum", "optim.global_batch=2", "optim.batch_size=1"
    )
    _, single, _ = _one_step(data, tmp_path / "single", "optim.batch_size=1")
    assert init.keys() == whole.keys() == accum.keys() and len(init) > 50
    assert all(v.dtype == torch.float64 for v in whole.values())
    for k in init:
        torch.testing.assert_close(init2[k], init[k], rtol=0, atol=0)  # the same start
    moved = torch.cat([(whole[k] - init[k]).flatten() for k in init])
    assert moved.norm() > 1e-3
    for k in init:
        torch.testing.assert_close(accum[k], whole[k], rtol=1e-9, atol=1e-12, msg=k)
    assert loss_accum == pytest.approx(loss_whole, rel=1e-6)
    # The check can fail: one sample's step (no accumulation) is a different step.
    other = torch.cat([(single[k] - whole[k]).flatten() for k in init])
    assert other.norm() > 0.01 * moved.norm()
