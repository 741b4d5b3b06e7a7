"""Every bad configuration value is a one-line error naming the key, before any work:
never a traceback, never a run that "succeeds" with nothing trained."""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner

from coocc.cli import main
from coocc.config import ConfigError, load_config

# (override, the key the message must name)
BAD_VALUES = [
    ("optim.lr=-1e-3", "optim.lr"),
    ("optim.lr=NaN", "optim.lr"),
    ("optim.lr=0", "optim.lr"),
    ("optim.batch_size=0", "optim.batch_size"),
    ("optim.accumulate=0", "optim.accumulate"),
    ("optim.epochs=0", "optim.epochs"),
    ("optim.grad_clip=0", "optim.grad_clip"),
    ("optim.milestones=[0]", "optim.milestones"),
    ("train.log_every=0", "train.log_every"),
    ("train.max_steps=-1", "train.max_steps"),
    ("train.time_limit_s=-5", "train.time_limit_s"),
    ("train.checkpoint_every=-1", "train.checkpoint_every"),
    ("train.seed=-1", "train.seed"),
    ("lidar.voxel_size=0", "lidar.voxel_size"),
    ("lidar.sweeps=0", "lidar.sweeps"),
    ("lidar.max_points_per_voxel=0", "lidar.max_points_per_voxel"),
    ("lidar.max_voxels_train=0", "lidar.max_voxels_train"),
    ("lidar.max_voxels_test=0", "lidar.max_voxels_test"),
    ("lidar.channels=16", "camera.channels / lidar.channels"),
    ("fusion.k=0", "fusion.k"),
    ("fusion.radius=-1", "fusion.radius"),
    ("render.n_samples=0", "render.n_samples"),
    ("render.downsample=0", "render.downsample"),
    ("render.lambda_depth=-1", "render.lambda_depth"),
    ("camera.image_size=[0, 224]", "camera.image_size"),
    ("camera.channels=0", "camera.channels"),
    ("decoder.cascade_ratio=0", "decoder.cascade_ratio"),
    ("data.workers=-1", "data.workers"),
    ("data.scale_jitter=1.5", "data.scale_jitter"),
    ("grid.num_classes=0", "grid.num_classes"),
    ("grid.occ_voxel_size=0", "grid.occ_voxel_size"),
    ("grid.pc_range=[0, 0, 0, -1, 1, 1]", "grid.pc_range"),
    ("loss.lovasz=-1", "loss.lovasz"),
]


@pytest.mark.parametrize(("override", "key"), BAD_VALUES)
def test_bad_value_is_a_config_error_naming_the_key(override: str, key: str) -> None:
    with pytest.raises(ConfigError) as e:
        load_config("tiny-synth", [override])
    assert key in str(e.value)


@pytest.mark.parametrize(("override", "key"), BAD_VALUES)
def test_train_with_a_bad_value_prints_one_line(override: str, key: str, tmp_path: Path) -> None:
    out = tmp_path / "run"
    res = CliRunner().invoke(
        main,
        ["train", "--config", "tiny-synth", "--set", override, "--data", str(tmp_path / "data"),
         "--out", str(out)],
    )  # fmt: skip
    assert res.exit_code == 1, res.output
    assert isinstance(res.exception, SystemExit)  # click's handled error, not a crash
    lines = res.output.splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: ") and key in lines[0], res.output
    assert not out.exists()


@pytest.mark.parametrize(
    ("name", "text", "message"),
    [
        ("bad.toml", "[optim\nlr = 1", "cannot read the config"),
        ("bad.json", "{not json", "cannot read the config"),
        ("list.json", "[1, 2]", "top level must be a table"),
        ("cfg.yaml", "optim: {lr: 1}", "is .toml or .json"),
        ("nan.json", '{"preset": "tiny-synth", "optim": {"lr": NaN}}', "optim.lr"),
    ],
)
def test_unreadable_config_files_are_named(
    name: str, text: str, message: str, tmp_path: Path
) -> None:
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(ConfigError, match=message) as e:
        load_config(path)
    assert str(path) in str(e.value) or "optim.lr" in str(e.value)


def test_non_utf8_config_file_is_named(tmp_path: Path) -> None:
    path = tmp_path / "latin1.toml"
    path.write_bytes(b'name = "caf\xe9"\n')
    with pytest.raises(ConfigError, match="cannot read the config"):
        load_config(path)


def test_missing_or_malicious_pretrained_weights_are_one_line(tmp_path: Path) -> None:
    import pickle

    import torch

    from coocc.models.camera import PretrainedWeightsError, ResNetFPN

    with pytest.raises(PretrainedWeightsError, match="not found"):
        ResNetFPN("resnet18", 8, pretrained=str(tmp_path / "none.pth"))

    class Payload:
        def __reduce__(self) -> tuple[object, tuple[str]]:
            return (print, ("payload ran",))

    evil = tmp_path / "evil.pth"
    torch.save({"w": Payload()}, evil, pickle_protocol=pickle.HIGHEST_PROTOCOL)
    with pytest.raises(PretrainedWeightsError) as e:
        ResNetFPN("resnet18", 8, pretrained=str(evil))
    assert "weights_only" not in str(e.value) and "refused" in str(e.value)
    assert issubclass(PretrainedWeightsError, ConfigError)


@pytest.mark.parametrize("other", ["lidar.enabled=false", "decoder.kind=openoccupancy"])
def test_point_evidence_needs_the_lidar_and_the_light_decoder(other: str) -> None:
    with pytest.raises(ConfigError, match=r"decoder\.point_evidence: reads LiDAR points"):
        load_config("tiny-synth", ["decoder.point_evidence=true", other])
    assert load_config("tiny-synth", ["decoder.point_evidence=true"]).decoder.point_evidence
