"""Occ3D-nuScenes: the labels.npz reader and its errors, the label swap, prediction files,
ray-cast visibility masks, ego-frame samples, masked training targets, the challenge's
masked mIoU, ``coocc predict --format occ3d`` and ``coocc eval --ray-iou``."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from coocc.cli import main
from coocc.config import ConfigError, dump_config, load_config
from coocc.data.build import open_dataset
from coocc.data.datasets import NuScenesOccupancy
from coocc.data.errors import DataFormatError
from coocc.data.formats import occ3d
from coocc.data.formats.nuscenes_index import load_index
from coocc.evaluation import Evaluator
from coocc.labels import IGNORE, OCC3D_CLASSES, coocc_to_occ3d, occ3d_to_coocc
from coocc.models.coocc import CoOcc
from coocc.synth.presets import OCC3D_LIDAR_IN_EGO, preset
from coocc.synth.sample import make_sample
from coocc.synth.sensors import Camera, Lidar
from coocc.synth.visibility import visibility_masks
from coocc.synth.writers import write_nuscenes
from coocc.training import checkpoint as ckpt
from tests.test_output_paths import one_line_error
from tests.test_training import FAST

GRID = occ3d.GRID
OCC3D_GRID = [
    "grid.dataset=occ3d",
    "grid.pc_range=[-40,-40,-1,40,40,5.4]",
    "grid.occ_voxel_size=0.4",
    "grid.num_classes=17",
    "lidar.voxel_size=0.4",
]
"""Over ``tiny-synth`` + FAST: a model of Occ3D's grid small enough for a CPU test."""


def _random_frame(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    sem = rng.integers(0, 18, GRID).astype(np.uint8)  # Occ3D labels, 17 free
    return sem, rng.random(GRID) < 0.5, rng.random(GRID) < 0.4


def _write_npz(path: Path, **arrays: np.ndarray) -> Path:
    np.savez_compressed(path, **arrays)  # type: ignore[arg-type]
    return path


def test_labels_swap_free_and_others_and_keep_the_rest():
    occ = np.arange(18, dtype=np.uint8)
    ours = occ3d_to_coocc(occ)
    assert ours[17] == 0 and ours[0] == len(OCC3D_CLASSES) == 17
    assert ours[1:17].tolist() == list(range(1, 17))
    assert OCC3D_CLASSES[16] == "others" and OCC3D_CLASSES[0] == "barrier"
    assert np.array_equal(coocc_to_occ3d(ours), occ)


def test_a_written_frame_reads_back(tmp_path: Path):
    rng = np.random.default_rng(0)
    sem, lidar, camera = _random_frame(rng)
    path = _write_npz(
        tmp_path / "labels.npz", semantics=sem, mask_lidar=lidar.astype(np.uint8),
        mask_camera=camera.astype(np.uint8),
    )  # fmt: skip
    frame = occ3d.read_labels(path)
    assert np.array_equal(frame.semantics, occ3d_to_coocc(sem))
    assert np.array_equal(frame.mask_lidar, lidar) and np.array_equal(frame.mask_camera, camera)
    masked = frame.masked("camera")
    assert np.array_equal(masked[camera], frame.semantics[camera])
    assert (masked[~camera] == IGNORE).all()
    assert np.array_equal(frame.masked("none"), frame.semantics)
    out = tmp_path / "again.npz"
    occ3d.write_labels(out, frame.semantics, frame.mask_lidar, frame.mask_camera)
    with np.load(out) as z:
        assert np.array_equal(z["semantics"], sem) and z["mask_camera"].dtype == np.uint8


def test_bool_masks_are_read_too(tmp_path: Path):
    sem, lidar, camera = _random_frame(np.random.default_rng(1))
    path = _write_npz(tmp_path / "l.npz", semantics=sem, mask_lidar=lidar, mask_camera=camera)
    assert np.array_equal(occ3d.read_labels(path).mask_camera, camera)


def _bad_files(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    sem, lidar, camera = _random_frame(np.random.default_rng(2))
    ok = {"semantics": sem, "mask_lidar": lidar, "mask_camera": camera}
    pickled = io.BytesIO()
    np.save(pickled, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with zipfile.ZipFile(tmp_path / "pickle.npz", "w") as z:
        z.writestr("semantics.npy", pickled.getvalue())
    (tmp_path / "empty.npz").write_bytes(b"")
    np.save(tmp_path / "single.npy", sem)
    over = sem.copy()
    over[3, 4, 5] = 18
    return {
        "missing array": (_write_npz(tmp_path / "a.npz", semantics=sem, mask_lidar=lidar),
                          "mask_camera: missing"),
        "wrong shape": (_write_npz(tmp_path / "b.npz", **{**ok, "semantics": sem[:, :, :8]}),
                        r"semantics: expected shape \(200, 200, 16\)"),
        "float labels": (_write_npz(tmp_path / "c.npz", **{**ok, "semantics": sem * 1.0}),
                         "semantics: dtype <f8; expected int, uint"),
        "label above 17": (_write_npz(tmp_path / "d.npz", **{**ok, "semantics": over}),
                           r"labels \[18\] outside 0..17"),
        "mask not 0/1": (_write_npz(tmp_path / "e.npz", **{**ok, "mask_lidar": sem}),
                         "mask_lidar: values outside 0/1"),
        "pickle": (tmp_path / "pickle.npz", "pickled"),
        "not a zip": (tmp_path / "empty.npz", "not a readable .npz"),
        "an .npy": (tmp_path / "single.npy", "expected an .npz"),
        "no file": (tmp_path / "none.npz", "file not found"),
    }  # fmt: skip


def test_bad_files_are_named_errors(tmp_path: Path):
    for what, (path, message) in _bad_files(tmp_path).items():
        with pytest.raises(DataFormatError, match=message) as e:
            occ3d.read_labels(path)
        assert str(path) in str(e.value), what


def test_prediction_files_hold_occ3d_labels_under_both_keys(tmp_path: Path):
    labels = np.random.default_rng(3).integers(0, 18, GRID).astype(np.uint8)  # coocc labels
    occ3d.write_prediction(tmp_path / "tok.npz", labels)
    with np.load(tmp_path / "tok.npz") as z:
        assert sorted(z.files) == ["arr_0", "pred"]
        for key in z.files:
            assert z[key].dtype == np.uint8 and z[key].shape == GRID
            assert np.array_equal(z[key], coocc_to_occ3d(labels))
    assert np.array_equal(occ3d.read_prediction(tmp_path / "tok.npz"), labels)
    np.savez_compressed(tmp_path / "devkit.npz", coocc_to_occ3d(labels))  # the devkit's way
    assert np.array_equal(occ3d.read_prediction(tmp_path / "devkit.npz"), labels)
    with pytest.raises(ValueError, match="argument 'labels'"):
        occ3d.write_prediction(tmp_path / "x.npz", labels[:, :, :4])


# --- visibility --------------------------------------------------------------------------


def test_a_wall_hides_what_is_behind_it():
    vs, rng = 0.5, (-10.0, -10.0, -2.0, 10.0, 10.0, 2.0)
    vol = np.zeros((40, 40, 8), np.uint8)
    vol[30, 10:30, :] = 15  # a wall at x in [5, 5.5), y in [-5, 5)
    cam_to_lidar = np.eye(4)
    cam_to_lidar[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # looks along +x
    k = np.array([[100.0, 0, 100], [0, 100, 100], [0, 0, 1]])
    cam = Camera(k, cam_to_lidar, (200, 200), "front")
    lidar = Lidar(elevation_deg=(30.0, -30.0), max_range=50.0)
    origin = np.zeros((1, 3))
    m_lidar, m_cam = visibility_masks(vol, vs, rng, origin, lidar, [cam])
    j, z = 20, 4  # the row through y ∈ [0, 0.5), z ∈ [0, 0.5)
    assert m_cam[21:30, j, z].all() and m_cam[30, j, z]  # free in front, the wall's face
    assert not m_cam[31:, j, z].any() and not m_cam[:19, j, z].any()  # behind it; behind us
    assert m_lidar[30, j, z] and not m_lidar[31:, j, z].any() and m_lidar[:19, j, z].all()
    # Right below the LiDAR (elevation −80°) is outside its −30°..+30°; 8 m away it is not.
    assert not m_lidar[19:21, 19:21, 0].any() and m_lidar[4, j, 0]


# --- the synthetic layout, samples and targets -------------------------------------------


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("occ3d")
    cfg = preset("occ3d-tiny", sweeps=1)
    samples = [make_sample(s, cfg) for s in (61, 62)]
    write_nuscenes(root, samples, split="train", gt_layout="occ3d", lidar_in_ego=OCC3D_LIDAR_IN_EGO)
    write_nuscenes(
        root, samples[1:], split="val", gt_layout="occ3d", lidar_in_ego=OCC3D_LIDAR_IN_EGO
    )
    return root


def test_the_synthetic_layout_is_occ3ds(data: Path):
    index = load_index(data / "index_train.json")
    assert index.gt_layout == "occ3d"
    for s in index.samples:
        assert s.occ_path == f"gts/{s.scene}/{s.token}/labels.npz"
        assert np.allclose(np.asarray(s.lidar_to_ego)[:3, 3], OCC3D_LIDAR_IN_EGO)
        frame = occ3d.read_labels(data / s.occ_path)
        seen = frame.semantics[frame.mask_camera]
        assert 0.05 < frame.mask_camera.mean() < 0.9 and (seen > 0).any() and (seen == 0).any()
        # The ground's top layer is seen; what lies under it never is.
        assert not frame.mask_camera[:, :, 0].any() and not frame.mask_lidar[:, :, 0].any()


def test_samples_are_in_the_ego_frame(data: Path):
    ds = NuScenesOccupancy(data / "index_train.json", sweeps=1)
    sample = ds[0]
    ground = np.median(sample["points"][:, 2].numpy())
    assert abs(ground) < 0.1  # the synthetic ground: LiDAR z = −1.8, ego z = 0
    cams = sample["cam_to_lidar"].numpy()
    assert np.allclose(cams[:, 2, 3], -0.3 + OCC3D_LIDAR_IN_EGO[2], atol=1e-5)
    np.testing.assert_allclose(ds.frame_origins(0), [OCC3D_LIDAR_IN_EGO], atol=1e-9)


def test_training_targets_ignore_what_the_mask_does_not_see(data: Path):
    frame = occ3d.read_labels(data / load_index(data / "index_train.json").samples[0].occ_path)
    for mask, keep in (("camera", frame.mask_camera), ("lidar", frame.mask_lidar)):
        ds = NuScenesOccupancy(data / "index_train.json", sweeps=1, gt_mask=mask)
        target = ds[0]["occupancy"].numpy()
        assert (target[~keep] == IGNORE).all() and np.array_equal(
            target[keep], frame.semantics[keep]
        )
    ds = NuScenesOccupancy(data / "index_train.json", sweeps=1, gt_mask="none")
    assert np.array_equal(ds[0]["occupancy"].numpy(), frame.semantics)


def test_the_config_must_say_occ3d(data: Path):
    cfg = load_config("tiny-synth", [*FAST, *OCC3D_GRID])
    assert open_dataset(data, "train", cfg, train=True).gt_mask == "camera"
    lidar_cfg = load_config("tiny-synth", [*FAST, *OCC3D_GRID, "data.train_mask=lidar"])
    assert open_dataset(data, "train", lidar_cfg, train=True).gt_mask == "lidar"
    assert open_dataset(data, "val", lidar_cfg, train=False).gt_mask == "camera"
    with pytest.raises(ConfigError, match=r"grid\.num_classes: 16"):
        open_dataset(data, "train", load_config("tiny-synth", FAST), train=False)
    preset_cfg = load_config("occ3d-r50-256x704")
    assert preset_cfg.grid.occ_shape == GRID and preset_cfg.grid.num_classes == 17


def _occ3d_challenge_miou(preds: list[np.ndarray], frames: list[Path]) -> float:
    """The challenge devkit's Metric_mIoU, written out: Occ3D labels, an 18×18 histogram
    inside mask_camera over the data set, nanmean of the IoU of classes 0..16."""
    hist = np.zeros((18, 18))
    for pred, path in zip(preds, frames, strict=True):
        with np.load(path) as z:
            gt, mask = z["semantics"], z["mask_camera"].astype(bool)
        p = coocc_to_occ3d(pred)
        hist += np.bincount(18 * gt[mask].astype(int) + p[mask], minlength=324).reshape(18, 18)
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.diag(hist) / (hist.sum(0) + hist.sum(1) - np.diag(hist))
    return float(np.nanmean(iou[:17]))


def test_the_masked_miou_is_the_challenges(data: Path):
    index = load_index(data / "index_train.json")
    ds = NuScenesOccupancy(data / "index_train.json", sweeps=1)  # gt_mask camera
    rng = np.random.default_rng(4)
    preds = []
    ev = Evaluator(17, GRID, occ3d.VOXEL_SIZE, occ3d.PC_RANGE)
    for i in range(len(ds)):
        truth = ds.occupancy(i, mask="none")
        pred = np.where(rng.random(GRID) < 0.3, rng.integers(0, 18, GRID), truth).astype(np.uint8)
        preds.append(pred)
        ev.update(pred, ds.occupancy(i))
    expected = _occ3d_challenge_miou(preds, [data / s.occ_path for s in index.samples])
    assert ev.results().miou == pytest.approx(expected, rel=1e-12)


# --- the commands --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg = load_config("tiny-synth", [*FAST, *OCC3D_GRID])
    path = tmp_path_factory.mktemp("ckpt") / "last.pt"
    ckpt.save_atomic({"model": CoOcc(cfg).state_dict(), "config": dump_config(cfg)}, path)
    return path


def test_predict_writes_one_occ3d_file_per_token(data: Path, checkpoint: Path, tmp_path: Path):
    out = tmp_path / "pred"
    res = CliRunner().invoke(
        main, ["predict", "--ckpt", str(checkpoint), "--data", str(data), "--split", "train",
               "--format", "occ3d", "--out", str(out), "--device", "cpu"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    tokens = sorted(s.token for s in load_index(data / "index_train.json").samples)
    assert sorted(p.stem for p in out.iterdir()) == tokens
    with np.load(out / f"{tokens[0]}.npz") as z:
        assert z["arr_0"].shape == GRID and z["arr_0"].max() <= 17


def test_predict_occ3d_refuses_another_grid(data: Path, tmp_path: Path):
    from tests.test_output_paths import write_checkpoint, write_dataset

    nusc = write_dataset(tmp_path / "nusc")
    res = CliRunner().invoke(
        main, ["predict", "--ckpt", str(write_checkpoint(tmp_path / "c.pt")), "--data", str(nusc),
               "--split", "train", "--format", "occ3d", "--out", str(tmp_path / "o")],
    )  # fmt: skip
    assert "--format occ3d" in one_line_error(res)


def test_eval_prints_ray_iou_beside_miou(data: Path, checkpoint: Path, tmp_path: Path):
    out = tmp_path / "eval.json"
    res = CliRunner().invoke(
        main, ["eval", "--ckpt", str(checkpoint), "--data", str(data), "--ray-iou",
               "--json", str(out), "--device", "cpu"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "RayIoU" in res.output and "mIoU" in res.output
    r = json.loads(out.read_text())["model"]["ray_iou"]
    assert set(r) >= {"ray_iou", "ray_iou@1", "ray_iou@2", "ray_iou@4", "depth_error", "rays"}
    assert r["rays"] > 1000 and 0 <= r["ray_iou"] <= 1
    assert set(r["per_class"]) == set(OCC3D_CLASSES)


def test_eval_prints_ray_iou_on_the_surroundocc_grid_too(tmp_path: Path):
    from tests.test_output_paths import write_checkpoint, write_dataset

    nusc = write_dataset(tmp_path / "nusc")
    res = CliRunner().invoke(
        main, ["eval", "--ckpt", str(write_checkpoint(tmp_path / "c.pt")), "--data", str(nusc),
               "--split", "train", "--ray-iou", "--json", str(tmp_path / "e.json"),
               "--device", "cpu"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "RayIoU" in res.output
    assert json.loads((tmp_path / "e.json").read_text())["model"]["ray_iou"]["rays"] > 1000


def test_a_preset_trains_on_the_grid_of_its_data_and_resumes_there(data: Path, tmp_path: Path):
    """tiny-synth on Occ3D data: train takes the grid from the data, says so in one line,
    and --resume derives the same (no key to repeat); a --set grid key is the user's."""
    from coocc.data.build import data_grid_overrides

    derived = data_grid_overrides(load_config("tiny-synth"), data, "train")
    assert derived[:3] == ["grid.dataset=occ3d", "grid.num_classes=17", "grid.occ_voxel_size=0.4"]
    assert derived[3:] == ["grid.pc_range=[-40,-40,-1,40,40,5.4]", "lidar.voxel_size=0.2"]
    assert data_grid_overrides(load_config("tiny-synth", OCC3D_GRID), data, "train") == []
    out = tmp_path / "run"
    base = ["train", "--config", "tiny-synth", "--data", str(data), "--out", str(out),
            "--val-split", "", "--no-progress", *(f"--set={s}" for s in FAST)]  # fmt: skip
    first = CliRunner().invoke(main, [*base, "--set", "train.max_steps=1"])
    assert first.exit_code == 0, first.output
    assert f"grid from {data}: --set grid.dataset=occ3d" in first.output
    saved = json.loads((out / "config.json").read_text())
    assert saved["grid"]["num_classes"] == 17 and saved["lidar"]["voxel_size"] == 0.2
    again = CliRunner().invoke(main, [*base, "--set", "train.max_steps=2", "--resume"])
    assert again.exit_code == 0, again.output
    chosen = CliRunner().invoke(main, [*base, "--set", "grid.num_classes=16", "--out",
                                       str(tmp_path / "other")])  # fmt: skip
    assert chosen.exit_code == 1 and "grid.num_classes: 16" in chosen.output


def test_the_tiny_presets_read_their_synthetic_layouts(data: Path, tmp_path: Path):
    from coocc.synth.writers import write_kitti

    assert open_dataset(data, "train", load_config("occ3d-tiny")).layout.grid == GRID
    kitti = tmp_path / "kitti"
    write_kitti(kitti, [make_sample(63, preset("kitti", sweeps=1))])
    from coocc.data.build import data_grid_overrides

    # tiny-synth on KITTI's 0.2 m grid: half a GT voxel would be a 16.7 M-voxel LiDAR grid,
    # larger than tiny-synth's own; the LiDAR voxel is then the GT's.
    derived = data_grid_overrides(load_config("tiny-synth"), kitti, "seq:00")
    assert derived[0] == "grid.dataset=kitti" and derived[-1] == "lidar.voxel_size=0.2"
    ds = open_dataset(kitti, "seq:00", load_config("kitti-tiny"))
    assert tuple(ds[0]["occupancy"].shape) == load_config("kitti-tiny").grid.occ_shape


def test_the_viewers_read_occ3d_prediction_files(data: Path, checkpoint: Path, tmp_path: Path):
    """viz export --pred on --format occ3d files: the drawn prediction is the file's,
    in coocc's labels (Occ3D's free and others swapped back)."""
    plyfile = pytest.importorskip("plyfile")
    from coocc.labels import OCC3D_PALETTE

    out = tmp_path / "pred"
    source = ["--data", str(data), "--split", "val"]
    res = CliRunner().invoke(main, ["predict", "--ckpt", str(checkpoint), *source, "--format",
                                    "occ3d", "--out", str(out)])  # fmt: skip
    assert res.exit_code == 0, res.output
    (npz,) = out.glob("*.npz")
    labels = occ3d.read_prediction(npz)
    ply = tmp_path / "ply"
    # No --config: the default preset reads the files on the data's own grid.
    res = CliRunner().invoke(main, ["viz", "export", "--mode", "points", "--pred", str(out),
                                    *source, "--out", str(ply)])  # fmt: skip
    assert res.exit_code == 0, res.output
    (path,) = ply.glob("*_prediction.ply")
    vertex = plyfile.PlyData.read(str(path))["vertex"]
    occupied = labels != 0
    assert vertex.count == int(occupied.sum())
    colours = np.stack([vertex["red"], vertex["green"], vertex["blue"]], axis=1)
    assert np.array_equal(colours, OCC3D_PALETTE[labels[occupied]])
