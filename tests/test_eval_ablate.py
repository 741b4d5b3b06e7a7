"""Test-time ablations (``coocc eval --ablate images|cameras|lidar``): each takes one input
away from every batch the model sees, as specified, and ``coocc eval`` reports the
ablated scores beside the normal ones (and under ``"ablate"`` in its JSON). An ablation
of an input the model has no branch for is a one-line error."""

from __future__ import annotations

import json
import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from benchmarks.batches import random_batch
from click.testing import CliRunner
from torch import nn

from coocc.cli import main
from coocc.config import CoOccConfig, dump_config, load_config
from coocc.data.batch import Batch
from coocc.data.build import open_dataset
from coocc.evaluation import (
    ABLATIONS,
    Ablation,
    PerturbationError,
    ablated,
    camera_derangement,
    score_model,
)
from coocc.models.coocc import CoOcc
from coocc.models.image_encoding import IMAGENET_MEAN, ImageEncoding
from coocc.training import checkpoint as ckpt
from tests.test_output_paths import one_line_error, write_checkpoint, write_dataset
from tests.test_training import FAST

CALIBRATION = ("intrinsics", "post_transform", "projection", "cam_to_lidar")


def _cfg(*extra: str) -> CoOccConfig:
    return load_config("tiny-synth", [*FAST, *extra])


@pytest.fixture(scope="module")
def batch() -> Batch:
    """Two samples of the nuScenes-like rig (6 cameras), random images and points."""
    return random_batch(_cfg(), 2, (48, 80), n_points=600, seed=1)


@pytest.fixture(scope="module")
def nusc(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("nusc"))


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Untrained checkpoints of the fused, camera-only and LiDAR-only test models."""
    folder = tmp_path_factory.mktemp("ckpts")
    out = {"fused": write_checkpoint(folder / "fused.pt")}
    for name, off in (("camera", "lidar.enabled=false"), ("lidar", "camera.enabled=false")):
        cfg = _cfg(off)
        ckpt.save_atomic(
            {"model": CoOcc(cfg).state_dict(), "config": dump_config(cfg)}, folder / f"{name}.pt"
        )
        out[name] = folder / f"{name}.pt"
    return out


def _ablate(batch: Batch, kind: str, seed: int = 0) -> Batch:
    return Ablation(kind, seed).apply(batch, np.random.default_rng(0))  # type: ignore[arg-type]


def _copy(batch: Batch) -> dict[str, object]:
    return {k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def _unchanged(before: dict[str, object], batch: Batch) -> None:
    for key, value in before.items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(batch[key], value), key  # type: ignore[literal-required]


def test_images_ablation_gives_every_camera_the_mean_image(batch: Batch) -> None:
    before = _copy(batch)
    out = _ablate(batch, "images")
    assert out["images"].shape == batch["images"].shape and out["images"].dtype == torch.float32
    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    assert (out["images"] == mean).all() and (batch["images"] != mean).any()
    # The network sees nothing: ImageNet-normalised, the mean image is exactly zero.
    assert (ImageEncoding("imagenet")(out["images"]) == 0).all()
    for key in (*CALIBRATION, "points", "points_batch", "depth", "occupancy"):
        assert torch.equal(out[key], batch[key]), key  # type: ignore[literal-required]
    _unchanged(before, batch)


def test_derangement_has_no_fixed_point_and_follows_its_seed() -> None:
    for n in range(2, 8):
        for seed in range(20):
            perm = camera_derangement(n, seed)
            assert sorted(perm.tolist()) == list(range(n))
            assert (perm != np.arange(n)).all()
            np.testing.assert_array_equal(camera_derangement(n, seed), perm)
    # Seeded, not one fixed choice: both derangements of 3 cameras occur.
    assert {tuple(camera_derangement(3, seed)) for seed in range(20)} == {(1, 2, 0), (2, 0, 1)}
    with pytest.raises(PerturbationError, match=r"ablate 'cameras': .*at least 2 cameras.*got 1"):
        camera_derangement(1, 0)


def test_cameras_ablation_swaps_images_and_keeps_the_calibration(batch: Batch) -> None:
    before = _copy(batch)
    out = _ablate(batch, "cameras", seed=5)
    perm = camera_derangement(6, 5)
    for b in range(2):
        for j in range(6):
            # Camera j shows camera perm[j]'s image, never its own.
            assert torch.equal(out["images"][b, j], batch["images"][b, perm[j]])
            assert not torch.equal(out["images"][b, j], batch["images"][b, j])
        # The sample's images are all still there, each once.
        original = sorted(img.numpy().tobytes() for img in batch["images"][b])
        assert sorted(img.numpy().tobytes() for img in out["images"][b]) == original
    for key in (*CALIBRATION, "points", "points_batch", "depth", "occupancy"):
        assert torch.equal(out[key], batch[key]), key  # type: ignore[literal-required]
    _unchanged(before, batch)
    one_camera = {**batch, "images": batch["images"][:, :1]}
    with pytest.raises(PerturbationError, match="got 1"):
        _ablate(one_camera, "cameras")  # type: ignore[arg-type]


def test_lidar_ablation_leaves_no_points_and_the_model_still_runs(batch: Batch) -> None:
    before = _copy(batch)
    out = _ablate(batch, "lidar")
    assert out["points"].shape == (0, 5) and out["points"].dtype == torch.float32
    assert out["points_batch"].shape == (0,) and out["points_batch"].dtype == torch.int64
    assert (out["depth"] == 0).all() and (batch["depth"] > 0).any()  # projected LiDAR too
    for key in ("images", *CALIBRATION, "occupancy"):
        assert torch.equal(out[key], batch[key]), key  # type: ignore[literal-required]
    _unchanged(before, batch)

    model = CoOcc(_cfg()).eval()
    one = _ablate(random_batch(_cfg(), 1, (48, 80), n_points=600), "lidar")
    with torch.no_grad():
        assert model.lidar is not None
        assert model.lidar_input is not None
        volume, occupied = model.lidar(model.lidar_input(one["points"], one["points_batch"], 1))
        logits = model(one).logits
    assert not occupied.any() and (volume == 0).all()  # an empty LiDAR volume, not an error
    assert logits.shape == (1, 17, 200, 200, 16) and torch.isfinite(logits).all()


def test_every_ablation_changes_what_the_model_computes() -> None:
    torch.manual_seed(0)
    model = CoOcc(_cfg()).eval()
    batch = random_batch(_cfg(), 1, (48, 80), n_points=5000)
    with torch.no_grad():
        reference = model(batch).logits
        for ablate in ABLATIONS:
            logits = model(_ablate(batch, ablate)).logits
            assert torch.isfinite(logits).all(), ablate
            assert not torch.allclose(logits, reference, rtol=0, atol=1e-6), ablate


class _Recorder(nn.Module):
    """A stand-in model that keeps every batch it is given and predicts all free."""

    def __init__(self, cfg: CoOccConfig) -> None:
        super().__init__()
        self.k = cfg.grid.num_classes + 1
        self.seen: list[Batch] = []

    def forward(self, batch: Batch) -> SimpleNamespace:
        self.seen.append(batch)
        b, shape = batch["occupancy"].shape[0], batch["occupancy"].shape[1:]
        logits = torch.zeros(b, self.k, *shape)
        logits[:, 0] = 1.0
        return SimpleNamespace(logits=logits)


def test_score_model_ablates_every_batch_the_model_sees(nusc: Path) -> None:
    cfg = _cfg()
    ds = open_dataset(nusc, "train", cfg, train=False)
    plain = _Recorder(cfg)
    reference = score_model(plain, ds, cfg, torch.device("cpu"))
    sample = plain.seen[0]
    for ablate in ABLATIONS:
        model = _Recorder(cfg)
        results = score_model(model, ds, cfg, torch.device("cpu"), ablated(ablate, 3), seed=3)
        assert len(model.seen) == len(ds) == 1
        seen = model.seen[0]
        expected = _ablate(sample, ablate, seed=3)
        for key in ("images", "points", "points_batch", "depth", *CALIBRATION):
            assert torch.equal(seen[key], expected[key]), (ablate, key)  # type: ignore[literal-required]
        assert results == reference  # same predictions, same GT: the scores agree
    with pytest.raises(ValueError, match=r"argument 'ablate': unknown 'radar'; choose from"):
        ablated("radar")
    with pytest.raises(ValueError, match=r"argument 'ablate': unknown 'radar'"):
        _ablate(sample, "radar")


def test_an_ablation_the_model_cannot_see_is_refused() -> None:
    with pytest.raises(PerturbationError, match=r"ablate 'lidar': the model has no LiDAR branch"):
        Ablation("lidar").check(_cfg("lidar.enabled=false"))
    for ablate in ("images", "cameras"):
        with pytest.raises(PerturbationError, match=rf"ablate '{ablate}': .*no camera branch"):
            Ablation(ablate).check(_cfg("camera.enabled=false"))
    kitti = load_config("kitti-r50")
    with pytest.raises(PerturbationError, match=r"'cameras': SemanticKITTI is read with one"):
        Ablation("cameras").check(kitti)
    Ablation("cameras").check(load_config("kitti-r50-authors"))  # the stereo pair: two cameras
    for ablate in ABLATIONS:
        Ablation(ablate).check(_cfg())  # the fused model reads every input
    Ablation("images").check(kitti)


def _delta(line: str) -> tuple[float, float, float, float]:
    found = re.fullmatch(
        r"ablate \w+: mIoU (\d+\.\d) \(Δ ([+−]\d+\.\d)\) geometry IoU (\d+\.\d) "
        r"\(Δ ([+−]\d+\.\d)\)",
        line,
    )
    assert found, line
    return tuple(float(g.replace("−", "-")) for g in found.groups())  # type: ignore[return-value]


def test_eval_reports_and_stores_the_ablations(
    nusc: Path, checkpoints: dict[str, Path], tmp_path: Path
) -> None:
    out = tmp_path / "results.json"
    res = CliRunner().invoke(
        main,
        ["eval", "--ckpt", str(checkpoints["fused"]), "--data", str(nusc), "--split", "train",
         "--device", "cpu", "--json", str(out), "--ablate", "images", "--ablate", "cameras",
         "--ablate", "lidar", "--ablate", "images"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    assert list(doc["ablate"]) == ["images", "cameras", "lidar"]  # once each, in order
    model = doc["model"]["all"]
    lines = [ln for ln in res.output.splitlines() if ln.startswith("ablate ")]
    assert [ln.split(":")[0] for ln in lines] == ["ablate images", "ablate cameras", "ablate lidar"]
    for line, (name, entry) in zip(lines, doc["ablate"].items(), strict=True):
        assert set(entry) == set(doc["model"])  # the whole grid and every range box
        ablated = entry["all"]
        assert ablated["voxels"] == model["voxels"]  # the same GT was scored
        miou, d_miou, iou, d_iou = _delta(line)
        assert miou == pytest.approx(100 * ablated["miou"], abs=0.051), name
        assert iou == pytest.approx(100 * ablated["geometry_iou"], abs=0.051), name
        assert d_miou == pytest.approx(100 * (ablated["miou"] - model["miou"]), abs=0.051)
        assert d_iou == pytest.approx(
            100 * (ablated["geometry_iou"] - model["geometry_iou"]), abs=0.051
        )


@pytest.mark.parametrize(
    ("model", "ablate", "message"),
    [
        ("camera", "lidar", "Error: --ablate lidar: the model has no LiDAR branch"),
        ("lidar", "images", "Error: --ablate images: the model has no camera branch"),
        ("lidar", "cameras", "Error: --ablate cameras: the model has no camera branch"),
    ],
)
def test_ablating_a_missing_branch_is_a_one_line_error(
    nusc: Path, checkpoints: dict[str, Path], tmp_path: Path, model: str, ablate: str, message: str
) -> None:
    out = tmp_path / "results.json"
    res = CliRunner().invoke(
        main,
        ["eval", "--ckpt", str(checkpoints[model]), "--data", str(nusc), "--split", "train",
         "--device", "cpu", "--json", str(out), "--ablate", ablate],
    )  # fmt: skip
    assert one_line_error(res).startswith(message)
    assert not out.exists()  # refused before any scoring


def test_score_model_reports_each_sample_after_the_model_has_seen_it(nusc: Path) -> None:
    cfg = _cfg()
    ds = open_dataset(nusc, "train", cfg, train=False)
    model = _Recorder(cfg)
    ticks: list[int] = []
    score_model(
        model, ds, cfg, torch.device("cpu"), on_sample=lambda: ticks.append(len(model.seen))
    )
    assert ticks == list(range(1, len(ds) + 1))
