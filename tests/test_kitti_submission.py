"""SemanticKITTI's test split and benchmark submission: sequences without voxel labels
(the benchmark's 11-21) open for prediction only, and ``coocc predict --format
semantickitti`` writes ``OUT/sequences/NN/predictions/NNNNNN.label``, raw uint16 ids in
the voxel order of coocc's own ``.label`` reader, which reads them back as the model's
predicted classes."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from coocc.atomic import temp_files
from coocc.cli import main
from coocc.config import dump_config, load_config
from coocc.data.batch import collate
from coocc.data.build import open_dataset
from coocc.data.datasets import SemanticKittiSSC
from coocc.data.errors import DataFormatError
from coocc.data.formats import semantickitti as kitti
from coocc.labels import IGNORE, KITTI_LEARNING_MAP
from coocc.models.coocc import CoOcc
from coocc.predict import load_model, write_semantickitti_prediction
from coocc.synth.presets import preset
from coocc.synth.sample import make_sample
from coocc.synth.writers import write_kitti
from coocc.training import checkpoint as ckpt
from tests.test_output_paths import one_line_error, write_checkpoint, write_dataset

TINY_KITTI = [
    "grid.dataset=kitti",
    "grid.pc_range=[0.0,-25.6,-2.0,51.2,25.6,4.4]",
    "grid.occ_voxel_size=0.2",
    "grid.num_classes=19",
    "camera.image_size=[32,96]",
    "camera.fpn_channels=16",
    "camera.channels=8",
    "camera.depth_bins=[2.0,58.0,2.0]",
    "lidar.channels=8",
    "lidar.voxel_size=0.4",
    "lidar.sweeps=1",
    "decoder.channels=8",
    "render.n_samples=8",
]
"""Over ``tiny-synth``: a SemanticKITTI model (GT grid 256×256×32) small enough for a CPU
test."""

# learning_map_inv of the benchmark's semantic-kitti.yaml, copied from the spec.
BENCHMARK_LEARNING_MAP_INV = {
    0: 0, 1: 10, 2: 11, 3: 15, 4: 18, 5: 20, 6: 30, 7: 31, 8: 32, 9: 40, 10: 44, 11: 48,
    12: 49, 13: 50, 14: 51, 15: 70, 16: 71, 17: 72, 18: 80, 19: 81,
}  # fmt: skip

LABEL_BYTES = 256 * 256 * 32 * 2


@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Sequence 00 labelled (two frames); 11 as the benchmark gives a test sequence
    (voxels/*.bin, .invalid, .occluded, no .label; two frames); 12 with no voxels/
    folder at all (one frame, found by its scan)."""
    root = tmp_path_factory.mktemp("kitti")
    cfg = preset("kitti")
    samples = [make_sample(20, cfg), make_sample(21, cfg)]
    write_kitti(root, samples, sequence="00")
    test_seq = write_kitti(root, samples, sequence="11")
    for label in (test_seq / "voxels").glob("*.label"):
        label.unlink()
    scans_only = write_kitti(root, samples[:1], sequence="12")
    shutil.rmtree(scans_only / "voxels")
    return root


@pytest.fixture(scope="module")
def kitti_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg = load_config("tiny-synth", TINY_KITTI)
    path = tmp_path_factory.mktemp("kitti_ckpt") / "last.pt"
    ckpt.save_atomic({"model": CoOcc(cfg).state_dict(), "config": dump_config(cfg)}, path)
    return path


def _frames(ds: SemanticKittiSSC) -> list[tuple[str, str]]:
    return [(seq.name, name) for seq, name in ds.frames]


def test_test_split_opens_without_gt_for_prediction_only(kitti_root: Path) -> None:
    cfg = load_config("tiny-synth", TINY_KITTI)
    with pytest.raises(
        DataFormatError,
        match=rf"{re.escape(str(kitti_root / 'sequences' / '11' / 'voxels'))}: label: no "
        r"ground truth \(voxels/\*\.label\) in sequence 11; training and evaluation need it",
    ):
        open_dataset(kitti_root, "test", cfg, train=False)

    ds = open_dataset(kitti_root, "test", cfg, train=False, require_gt=False)
    assert isinstance(ds, SemanticKittiSSC) and not ds.require_gt
    # 11: the frames of its voxel volumes; 12: of its scans.
    assert _frames(ds) == [("11", "000000"), ("11", "000001"), ("12", "000000")]
    for i in range(len(ds)):
        assert (ds.occupancy(i) == IGNORE).all()  # unknown, not free
    sample = ds[2]
    assert sample["occupancy"].shape == kitti.GRID and (sample["occupancy"] == IGNORE).all()
    assert sample["images"].shape == (1, 3, 32, 96) and len(sample["points"]) > 1000
    assert sample["meta"]["sequence"] == "12" and sample["meta"]["frame"] == "000000"


def test_labelled_sequences_keep_their_gt_without_require_gt(kitti_root: Path) -> None:
    with_gt = SemanticKittiSSC(kitti_root, ["00"])
    mixed = SemanticKittiSSC(kitti_root, ["00", "11"], require_gt=False)
    assert _frames(mixed)[:2] == _frames(with_gt) == [("00", "000000"), ("00", "000001")]
    for i in range(2):
        gt = with_gt.occupancy(i)
        assert (gt > 0).any() and (gt != IGNORE).any()
        np.testing.assert_array_equal(mixed.occupancy(i), gt)
    assert (mixed.occupancy(2) == IGNORE).all()
    with pytest.raises(DataFormatError, match=r"sequences/11/voxels: label: no ground truth"):
        SemanticKittiSSC(kitti_root, ["00", "11"])


def test_prediction_file_holds_raw_ids_in_the_reader_order(tmp_path: Path) -> None:
    for cls, raw in BENCHMARK_LEARNING_MAP_INV.items():
        assert kitti.LEARNING_MAP_INV[cls] == raw and KITTI_LEARNING_MAP[raw] == cls
    # One voxel of a known position: the file's flattening is C order of (x, y, z).
    one = np.zeros(kitti.GRID, np.uint8)
    one[3, 5, 7] = 1
    kitti.write_prediction(tmp_path / "one.label", one)
    raw = np.fromfile(tmp_path / "one.label", dtype="<u2")
    assert raw.size == 256 * 256 * 32 and np.flatnonzero(raw).tolist() == [(3 * 256 + 5) * 32 + 7]
    assert raw[(3 * 256 + 5) * 32 + 7] == 10  # car

    classes = np.random.default_rng(0).integers(0, 20, kitti.GRID).astype(np.uint8)
    path = tmp_path / "all.label"
    kitti.write_prediction(path, classes)
    assert path.stat().st_size == LABEL_BYTES
    raw = np.fromfile(path, dtype="<u2")
    expected = np.array([BENCHMARK_LEARNING_MAP_INV[c] for c in range(20)], np.uint16)
    np.testing.assert_array_equal(raw, expected[classes.reshape(-1)])
    np.testing.assert_array_equal(kitti.read_label(path), classes)


def test_prediction_writer_refuses_what_is_not_a_prediction(tmp_path: Path) -> None:
    classes = np.zeros(kitti.GRID, np.uint8)
    classes[0, 0, 0] = IGNORE
    with pytest.raises(ValueError, match=r"argument 'classes': values \[255\] are not classes"):
        kitti.write_prediction(tmp_path / "a.label", classes)
    with pytest.raises(ValueError, match=r"argument 'classes': expected shape \(256, 256, 32\)"):
        kitti.write_prediction(tmp_path / "a.label", np.zeros((200, 200, 16), np.uint8))
    assert not (tmp_path / "a.label").exists()


def test_submission_paths_stay_inside_out(tmp_path: Path) -> None:
    labels = np.zeros(kitti.GRID, np.uint8)
    with pytest.raises(DataFormatError, match=r"sample sequence: '\.\.' is not a safe file"):
        write_semantickitti_prediction(tmp_path, {"sequence": "..", "frame": "000000"}, labels)
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    out = tmp_path / "out"
    (out / "sequences" / "11").mkdir(parents=True)
    (out / "sequences" / "11" / "predictions").symlink_to(outside)
    with pytest.raises(DataFormatError, match=r"sample '000000'.*outside"):
        write_semantickitti_prediction(out, {"sequence": "11", "frame": "000000"}, labels)
    assert list(outside.iterdir()) == []


@torch.no_grad()
def _argmax_predictions(ckpt_path: Path, root: Path, split: str) -> dict[Path, np.ndarray]:
    """sequences/SS/predictions/FFFFFF.label → the model's (X, Y, Z) argmax classes,
    computed here, outside the predict command."""
    cfg, model = load_model(ckpt_path)
    ds = open_dataset(root, split, cfg, train=False, require_gt=False)
    out = {}
    for i in range(len(ds)):
        sample = ds[i]
        logits = model(collate([sample])).logits
        meta = sample["meta"]
        rel = Path("sequences") / meta["sequence"] / "predictions" / f"{meta['frame']}.label"
        out[rel] = logits.argmax(1)[0].numpy().astype(np.uint8)
    return out


def test_predict_writes_a_submission_that_reads_back_as_the_predictions(
    kitti_root: Path, kitti_checkpoint: Path, tmp_path: Path
) -> None:
    out = tmp_path / "submission"
    res = CliRunner().invoke(
        main,
        ["predict", "--ckpt", str(kitti_checkpoint), "--data", str(kitti_root), "--split",
         "test", "--format", "semantickitti", "--out", str(out), "--device", "cpu"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    expected = _argmax_predictions(kitti_checkpoint, kitti_root, "test")
    written = {p.relative_to(out) for p in out.rglob("*") if p.is_file()}
    frames = [("11", "000000"), ("11", "000001"), ("12", "000000")]
    assert set(expected) == {Path(f"sequences/{s}/predictions/{f}.label") for s, f in frames}
    assert written == set(expected)  # nothing else: no dense/ or surroundocc/ folders
    inverse = np.array([BENCHMARK_LEARNING_MAP_INV[c] for c in range(20)], np.uint16)
    for rel, classes in expected.items():
        path = out / rel
        assert path.stat().st_size == LABEL_BYTES and temp_files(path) == []
        assert len(np.unique(classes)) > 1  # the map is exercised on more than one class
        raw = np.fromfile(path, dtype="<u2")
        np.testing.assert_array_equal(raw, inverse[classes.reshape(-1)])
        back = kitti.read_label(path)  # the learning map: the inverse of the inverse map
        assert back.dtype == np.uint8 and back.shape == kitti.GRID
        np.testing.assert_array_equal(back, classes)


def test_default_format_is_unchanged_on_kitti(
    kitti_root: Path, kitti_checkpoint: Path, tmp_path: Path
) -> None:
    out = tmp_path / "npy"
    res = CliRunner().invoke(
        main,
        ["predict", "--ckpt", str(kitti_checkpoint), "--data", str(kitti_root), "--split",
         "seq:12", "--out", str(out), "--device", "cpu"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert {p.relative_to(out) for p in out.rglob("*") if p.is_file()} == {
        Path("dense/12_000000.npy")
    }
    dense = np.load(out / "dense" / "12_000000.npy")
    expected = _argmax_predictions(kitti_checkpoint, kitti_root, "seq:12")
    np.testing.assert_array_equal(dense, expected[Path("sequences/12/predictions/000000.label")])


def test_semantickitti_format_of_a_nuscenes_dataset_is_a_one_line_error(
    tmp_path: Path,
) -> None:
    data = write_dataset(tmp_path / "nusc")
    checkpoint = write_checkpoint(tmp_path / "ckpt" / "last.pt")
    out = tmp_path / "out"
    res = CliRunner().invoke(
        main,
        ["predict", "--ckpt", str(checkpoint), "--data", str(data), "--split", "train",
         "--format", "semantickitti", "--out", str(out), "--device", "cpu"],
    )  # fmt: skip
    line = one_line_error(res)
    assert line.startswith("Error: --format semantickitti: ") and "nuScenes-layout" in line
    assert not out.exists() or list(out.rglob("*")) == []


def test_the_viewers_read_a_submission_back_as_the_predictions(
    kitti_root: Path, kitti_checkpoint: Path, tmp_path: Path
) -> None:
    """viz export --pred on the semantickitti layout: the predicted voxels it draws are
    the model's argmax, read back from the .label files, in the KITTI palette."""
    plyfile = pytest.importorskip("plyfile")
    from coocc.labels import KITTI_PALETTE

    out = tmp_path / "submission"
    res = CliRunner().invoke(main, ["predict", "--ckpt", str(kitti_checkpoint), "--data",
                                    str(kitti_root), "--split", "seq:00", "--format",
                                    "semantickitti", "--out", str(out)])  # fmt: skip
    assert res.exit_code == 0, res.output
    expected = _argmax_predictions(kitti_checkpoint, kitti_root, "seq:00")
    classes = expected[Path("sequences/00/predictions/000000.label")]
    ply = tmp_path / "ply"
    res = CliRunner().invoke(main, ["viz", "export", "--mode", "points", "--pred", str(out),
                                    "--data", str(kitti_root), "--split", "seq:00", "--config",
                                    "kitti-tiny", "--samples", "1", "--out", str(ply)])  # fmt: skip
    assert res.exit_code == 0, res.output
    (path,) = ply.glob("*_prediction.ply")
    vertex = plyfile.PlyData.read(str(path))["vertex"]
    occupied = classes != 0
    assert vertex.count == int(occupied.sum())
    colours = np.stack([vertex["red"], vertex["green"], vertex["blue"]], axis=1)
    assert np.array_equal(colours, KITTI_PALETTE[classes[occupied]])
