"""Scoring several test-time conditions in one pass (``score_conditions``): equal to
scoring each alone, the images encoded once for the conditions that leave them as they
are, and the one-entry memo (``LastResult``) that makes it so."""

from __future__ import annotations

import pytest
import torch

from coocc.config import load_config
from coocc.data.build import open_dataset
from coocc.evaluation import (
    CLEAN,
    PerturbationError,
    ablated,
    degraded,
    gated,
    miscalibrated,
    score_conditions,
    score_model,
)
from coocc.models.camera import CameraBranch, reusing_image_features
from coocc.models.coocc import CoOcc
from coocc.models.tensor_memo import TensorMemo
from coocc.synth.presets import preset
from coocc.synth.sample import make_sample
from coocc.synth.writers import write_nuscenes
from tests.test_training import FAST

# Calibration and LiDAR conditions keep the images; darkness and the image ablation
# change them; the gate changes only the decoder.
CONDITIONS = (
    CLEAN,
    miscalibrated(2.0, 10.0),
    degraded("points=0.5"),
    degraded("dark=0.3"),
    ablated("images"),
    ablated("lidar"),
    gated(0.2),
)
CHANGED_IMAGES = 2  # dark, ablate:images


@pytest.fixture(scope="module")
def scored(tmp_path_factory: pytest.TempPathFactory) -> tuple:
    root = tmp_path_factory.mktemp("nusc")
    samples = [make_sample(40 + i, preset("nusc-tiny", sweeps=1)) for i in range(2)]
    write_nuscenes(root, samples, split="train")
    cfg = load_config("tiny-synth", FAST)
    torch.manual_seed(0)
    model = CoOcc(cfg).eval()
    ds = open_dataset(root, "train", cfg, train=False)
    return cfg, model, ds


def _count_encodings(model: CoOcc) -> tuple[list[int], torch.utils.hooks.RemovableHandle]:
    calls = [0]

    def hook(*_: object) -> None:
        calls[0] += 1

    return calls, model.camera.encoder.register_forward_hook(hook)


def _record_logits(model: CoOcc) -> tuple[list[torch.Tensor], torch.utils.hooks.RemovableHandle]:
    seen: list[torch.Tensor] = []

    def hook(_m: object, _a: object, out: object) -> None:
        seen.append(out.logits.clone())  # type: ignore[attr-defined]

    return seen, model.register_forward_hook(hook)


def test_one_pass_equals_each_condition_alone_and_encodes_kept_images_once(scored) -> None:
    cfg, model, ds = scored
    cpu = torch.device("cpu")
    calls, counting = _count_encodings(model)
    logits, recording = _record_logits(model)
    try:
        together = score_conditions(model, ds, cfg, cpu, CONDITIONS, seed=3)
        in_one_pass, by_sample = calls[0], list(logits)
        calls[0] = 0
        logits.clear()
        alone = [score_model(model, ds, cfg, cpu, c, seed=3) for c in CONDITIONS]
    finally:
        counting.remove()
        recording.remove()
    assert [s.to_json() for s in together] == [s.to_json() for s in alone]
    # The model's every output, bit for bit: one pass runs sample by sample, each under
    # every condition; alone, condition by condition.
    n, m = len(ds), len(CONDITIONS)
    for i in range(n):
        for j in range(m):
            torch.testing.assert_close(by_sample[i * m + j], logits[j * n + i], rtol=0, atol=0)
    # The conditions change the output (the equality above is not of constants).
    assert not torch.equal(by_sample[0], by_sample[1]) and not torch.equal(
        by_sample[0], by_sample[3]
    )
    # Alone, every condition encodes every sample; in one pass, each sample's images once
    # and each changed version of them once.
    assert calls[0] == m * n
    assert in_one_pass == (1 + CHANGED_IMAGES) * n
    assert model.camera._reuse is None and not model.training


def test_a_condition_that_cannot_apply_is_refused_before_any_scoring(scored) -> None:
    _, _, ds = scored
    cfg = load_config("tiny-synth", [*FAST, "camera.enabled=false"])
    model = CoOcc(cfg)
    outputs, recording = _record_logits(model)
    try:
        with pytest.raises(PerturbationError, match=r"dark=0\.3"):
            score_conditions(model, ds, cfg, torch.device("cpu"), [CLEAN, degraded("dark=0.3")])
    finally:
        recording.remove()
    assert outputs == []  # nothing ran, not even the clean condition before it


def test_the_memo_is_used_only_in_eval_without_grad() -> None:
    cfg = load_config("tiny-synth", FAST)
    model = CoOcc(cfg)
    branch = model.camera
    assert isinstance(branch, CameraBranch)
    images = torch.rand(1, 2, 3, 48, 80)
    calls, handle = _count_encodings(model)
    try:
        with reusing_image_features(model):
            branch.train()
            with torch.no_grad():
                branch._encode(images), branch._encode(images)
            assert calls[0] == 2  # training: no reuse (batch norm, augmentation)
            branch.eval()
            branch._encode(images), branch._encode(images)
            assert calls[0] == 4  # with grad: no reuse (the graph would be shared)
            with torch.no_grad():
                first = branch._encode(images)
                assert branch._encode(images.clone()) is first
                assert branch._encode(images * 0.5) is not first
            assert calls[0] == 6
    finally:
        handle.remove()
    assert branch._reuse is None


def test_the_memo_hits_the_same_or_equal_tensors_and_misses_changed_ones() -> None:
    memo: TensorMemo[str] = TensorMemo()
    a, b = torch.arange(6.0).view(2, 3), torch.ones(2)
    assert memo.get((a, b)) is None
    memo.put((a, b), "value", extra=(4, 5))
    assert memo.get((a, b), (4, 5)) == "value"
    assert memo.get((a.clone(), b.clone()), (4, 5)) == "value"  # equal copies
    assert memo.get((a, b), (4, 6)) is None  # another extra
    assert memo.get((a.double(), b), (4, 5)) is None  # another dtype
    assert memo.get((a.t(), b), (4, 5)) is None  # another shape
    assert memo.get((a + 1, b), (4, 5)) is None  # other values
    a.add_(0.0)  # the same values, but written in place: the version counter moved
    assert memo.get((a, b), (4, 5)) is None
    values: TensorMemo[torch.Tensor] = TensorMemo()
    out = values.put((b,), torch.zeros(3))
    assert values.get((b,)) is out
    out.add_(1.0)  # a caller changed the kept value: it no longer stands for b
    assert values.get((b,)) is None


def test_the_memo_keeps_its_capacity_oldest_first_and_clears() -> None:
    memo: TensorMemo[int] = TensorMemo(capacity=2)
    keys = [torch.full((2,), float(i)) for i in range(3)]
    for i, k in enumerate(keys):
        memo.put((k,), i)
    assert memo.get((keys[0],)) is None and memo.get((keys[1],)) == 1
    assert memo.get((keys[2],)) == 2
    memo.clear()
    assert memo.get((keys[2],)) is None
    with pytest.raises(ValueError, match="capacity"):
        TensorMemo(0)
