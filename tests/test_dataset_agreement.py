"""What the index format cannot catch, caught where the data is used: an image of another
size than the index records (its projection would be wrong), a config whose grid, class
count or dataset kind is not the data's (refused when the dataset opens, not mid-step),
and a batch of samples with different camera counts (named, not torch.stack's message)."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from PIL import Image

from coocc.cli import main
from coocc.config import ConfigError, load_config
from coocc.data.batch import Sample, collate
from coocc.data.build import open_dataset
from coocc.data.datasets import AugConfig, NuScenesOccupancy, SemanticKittiSSC
from coocc.data.errors import DataFormatError
from coocc.synth.presets import preset
from coocc.synth.sample import make_sample
from coocc.synth.writers import write_kitti, write_nuscenes
from tests.test_output_paths import one_line_error, root_and_split, write_checkpoint
from tests.test_training import FAST

TOKEN = "synth00000042"


@pytest.fixture(scope="module")
def nusc(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One sample (``index_train.json``), six 320x180 cameras, SurroundOcc GT."""
    root = tmp_path_factory.mktemp("nusc")
    write_nuscenes(root, [make_sample(42, preset("nusc-tiny", sweeps=1))], split="train")
    return root


@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("kitti")
    write_kitti(root, [make_sample(20, preset("kitti"))])
    return root


def _variant(root: Path, split: str, doc: dict[str, Any]) -> Path:
    path = root / f"index_{split}.json"
    path.write_text(json.dumps(doc))
    return path


def _doc(root: Path) -> dict[str, Any]:
    doc: dict[str, Any] = json.loads((root / "index_train.json").read_text())
    return doc


def _small_image(root: Path, rel: str, size: tuple[int, int]) -> str:
    """A resized copy of the image at ``rel`` (W, H = ``size``); its relative path."""
    src = root / rel
    out = src.with_name(f"small_{size[0]}x{size[1]}_{src.name}")
    Image.open(src).resize(size).save(out)
    return str(out.relative_to(root))


# --- images of another size than the index records ---------------------------------


@pytest.fixture(scope="module")
def resized(nusc: Path) -> Path:
    """``index_resized.json``: CAM_FRONT's image replaced by a 160x90 copy, the index
    unchanged (still image_size (180, 320) and the full-size intrinsics)."""
    doc = _doc(nusc)
    cam = doc["samples"][0]["cameras"]["CAM_FRONT"]
    cam["path"] = _small_image(nusc, cam["path"], (160, 90))
    return _variant(nusc, "resized", doc)


def test_an_image_of_another_size_is_refused(nusc: Path, resized: Path) -> None:
    image = re.escape(str(nusc / "samples" / "CAM_FRONT" / f"small_160x90_{TOKEN}.png"))
    want = (
        rf"{image}: image: size \(H, W\) = \(90, 160\), but {re.escape(str(resized))} "
        r"samples\[0\]\.cameras\.CAM_FRONT\.image_size is \(180, 320\)"
    )
    # Also when the network input is resized anyway: the intrinsics would be wrong.
    for aug in (AugConfig(), AugConfig(image_size=(90, 160))):
        ds = NuScenesOccupancy(resized, sweeps=1, aug=aug)
        with pytest.raises(DataFormatError, match=want):
            ds[0]
    # The unchanged index reads, and resizing to the network input still works.
    s = NuScenesOccupancy(nusc / "index_train.json", sweeps=1, aug=AugConfig((90, 160)))[0]
    assert s["images"].shape == (6, 3, 90, 160)


def test_an_image_of_another_size_is_one_cli_line(resized: Path, tmp_path: Path) -> None:
    res = CliRunner().invoke(
        main, ["viz", "sample", *root_and_split(resized), "--out", str(tmp_path / "out")]
    )
    line = one_line_error(res)
    assert re.search(r"small_160x90_.*\.png: image: size \(H, W\) = \(90, 160\)", line), line


def test_a_kitti_image_the_calibration_does_not_fit_is_refused(kitti_root: Path) -> None:
    """SemanticKITTI records no image size; P2's principal point must lie inside it."""
    image = kitti_root / "sequences" / "00" / "image_2" / "000000.png"
    assert SemanticKittiSSC(kitti_root, ["00"])[0]["images"].shape[-2:] == (188, 620)
    original = image.read_bytes()
    try:
        Image.open(image).resize((155, 47)).save(image)
        with pytest.raises(
            DataFormatError,
            match=rf"{re.escape(str(image))}: image: size \(H, W\) = \(47, 155\), but the "
            r"principal point of .*calib\.txt P2, \(cx, cy\) = \(303\.5, 92\.5\), lies outside",
        ):
            SemanticKittiSSC(kitti_root, ["00"])[0]
    finally:
        image.write_bytes(original)


# --- config and data agree when the dataset opens ------------------------------------


def _cfg(*overrides: str) -> Any:
    return load_config("tiny-synth", [*FAST, *overrides])


def test_the_matching_config_opens(nusc: Path, kitti_root: Path) -> None:
    assert len(open_dataset(nusc, "train", _cfg(), train=False)) == 1
    kitti_cfg = load_config("kitti-r50", ["camera.image_size=[64,192]"])
    assert len(open_dataset(kitti_root, "seq:00", kitti_cfg, train=False)) == 1


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (
            ["grid.num_classes=19"],
            r"grid\.num_classes: 19 but {index} holds SurroundOcc GT with 16 classes",
        ),
        (
            ["grid.occ_voxel_size=1.0"],
            r"grid\.occ_voxel_size: 1 but {index} holds SurroundOcc GT in 0\.5 m voxels "
            r"\(grid \(200, 200, 16\)\)",
        ),
        (
            ["grid.pc_range=[-40, -50, -5, 60, 50, 3]"],
            r"grid\.pc_range: \[-40, -50, -5, 60, 50, 3\] but {index} holds SurroundOcc GT "
            r"over \[-50, -50, -5, 50, 50, 3\]",
        ),
        (
            ["grid.dataset=kitti"],
            r"grid\.dataset: 'kitti' but {root} holds nuScenes-layout indexes "
            r"\(.*index_train\.json.*\), not SemanticKITTI sequences/",
        ),
    ],
    ids=["num_classes", "voxel_size", "pc_range", "dataset"],
)
def test_a_config_of_other_data_is_refused_at_open(
    nusc: Path, overrides: list[str], message: str
) -> None:
    cfg = _cfg(*overrides)
    want = message.format(
        index=re.escape(str(nusc / "index_train.json")), root=re.escape(str(nusc))
    )
    for train in (True, False):
        with pytest.raises(ConfigError, match=want):
            open_dataset(nusc, "train", cfg, train=train)


def test_the_layout_comes_from_the_index(tmp_path: Path, nusc: Path) -> None:
    """An index of nuScenes-Occupancy GT against a SurroundOcc config (the GT files are
    not read to find out)."""
    doc = _doc(nusc)
    doc["gt_layout"] = "nuscenes-occupancy"
    index = _variant(nusc, "openocc", doc)
    with pytest.raises(
        ConfigError,
        match=rf"grid\.occ_voxel_size: 0\.5 but {re.escape(str(index))} holds "
        r"nuScenes-Occupancy GT in 0\.2 m voxels \(grid \(512, 512, 40\)\)",
    ):
        open_dataset(nusc, "openocc", _cfg(), train=False)


def test_kitti_configs_and_kitti_data(kitti_root: Path) -> None:
    sequences = re.escape(str(kitti_root / "sequences"))
    cfg = load_config("kitti-r50", ["grid.num_classes=16", "loss.class_weights=none"])
    with pytest.raises(
        ConfigError,
        match=rf"grid\.num_classes: 16 but {sequences} holds SemanticKITTI GT with 19 classes",
    ):
        open_dataset(kitti_root, "seq:00", cfg, train=False)
    with pytest.raises(
        ConfigError,
        match=rf"grid\.dataset: 'nuscenes' but {re.escape(str(kitti_root))} is a "
        r"SemanticKITTI root \(sequences/\)",
    ):
        open_dataset(kitti_root, "val", _cfg(), train=False)


def test_training_with_the_wrong_class_count_is_one_line(nusc: Path, tmp_path: Path) -> None:
    """It used to fail mid-step with ``IndexError: Target 14 is out of bounds``."""
    args = ["train", "--data", str(nusc), "--out", str(tmp_path / "run"), "--val-split", ""]
    for item in [*FAST, "grid.num_classes=19"]:
        args += ["--set", item]
    line = one_line_error(CliRunner().invoke(main, args))
    assert re.fullmatch(
        rf"Error: grid\.num_classes: 19 but {re.escape(str(nusc / 'index_train.json'))} "
        r"holds SurroundOcc GT with 16 classes",
        line,
    ), line


def test_eval_of_a_checkpoint_for_other_gt_is_one_line(nusc: Path, tmp_path: Path) -> None:
    doc = _doc(nusc)
    doc["gt_layout"] = "nuscenes-occupancy"
    _variant(nusc, "openocc2", doc)
    ckpt = write_checkpoint(tmp_path / "last.pt")
    args = ["eval", "--ckpt", str(ckpt), "--data", str(nusc), "--split", "openocc2"]
    line = one_line_error(CliRunner().invoke(main, [*args, "--device", "cpu"]))
    assert line.startswith("Error: grid.occ_voxel_size: 0.5 but ") and "0.2 m" in line, line


# --- a batch of samples with different camera counts ---------------------------------


@pytest.fixture(scope="module")
def mixed(nusc: Path) -> Path:
    """``index_mixed.json``: the sample, and a copy ``five`` without CAM_BACK."""
    doc = _doc(nusc)
    s = doc["samples"][0]
    five = json.loads(json.dumps(s))
    five["token"] = "five"
    del five["cameras"]["CAM_BACK"]
    doc["samples"] = [s, five, {**s, "token": "six"}]
    return _variant(nusc, "mixed", doc)


def test_collate_names_samples_with_other_camera_counts(mixed: Path) -> None:
    ds = NuScenesOccupancy(mixed, sweeps=1, aug=AugConfig((48, 80)))
    samples = [ds[0], ds[1], ds[2]]
    with pytest.raises(
        DataFormatError,
        match=rf"^{re.escape(str(mixed))}: cameras: a batch needs the same number of cameras "
        rf"in every sample, got 6 cameras in {TOKEN}, six; 5 cameras in five ",
    ):
        collate(samples)
    assert collate([samples[0], samples[2]])["images"].shape == (2, 6, 3, 48, 80)
    assert collate([samples[1]])["images"].shape == (1, 5, 3, 48, 80)  # alone, it is fine
    # Through a DataLoader (as training batches) the same error comes out.
    loader = torch.utils.data.DataLoader(ds, batch_size=2, collate_fn=collate)
    with pytest.raises(DataFormatError, match="same number of cameras"):
        next(iter(loader))


def test_collate_names_other_shapes_and_samples_without_a_source(mixed: Path) -> None:
    ds = NuScenesOccupancy(mixed, sweeps=1)
    a = ds[0]
    b: dict[str, Any] = dict(ds[2])
    b["depth"] = b["depth"][:, :90]
    with pytest.raises(
        DataFormatError,
        match=r": depth: a batch needs one shape per field across its samples, got "
        rf"\(6, 180, 320\) in {TOKEN}; \(6, 90, 320\) in six$",
    ):
        collate([a, cast(Sample, b)])
    b = dict(ds[1])
    b["meta"] = {"sequence": "08", "frame": "000001"}  # no source: hand-made
    c = dict(a)
    c["meta"] = {}
    with pytest.raises(
        DataFormatError, match=r"^<batch>: cameras: .*6 cameras in \?; 5 cameras in 08_000001"
    ):
        collate([cast(Sample, c), cast(Sample, b)])


def test_collate_of_equal_samples_is_unchanged(nusc: Path) -> None:
    ds = NuScenesOccupancy(nusc / "index_train.json", sweeps=1)
    batch = collate([ds[0], ds[0]])
    assert batch["images"].shape == (2, 6, 3, 180, 320)
    assert batch["meta"][0]["source"] == str(nusc / "index_train.json")
    np.testing.assert_array_equal(batch["points_batch"].numpy()[[0, -1]], [0, 1])


def test_a_data_error_in_a_loader_worker_is_one_cli_line(
    nusc: Path, resized: Path, tmp_path: Path
) -> None:
    """DataLoader workers re-raise errors wrapped in their traceback: still one line."""
    out = tmp_path / "run"
    args = ["train", "--config", "tiny-synth", "--data", str(nusc), "--out", str(out),
            "--train-split", "resized", "--val-split", "", "--no-progress"]  # fmt: skip
    for item in (*FAST, "data.workers=1", "train.max_steps=1", "optim.batch_size=1"):
        args += ["--set", item]
    res = CliRunner().invoke(main, args)
    line = one_line_error(res)
    assert "image: size (H, W) = (90, 160)" in line and "Traceback" not in line
