"""`coocc synth` writes the nuScenes and SemanticKITTI layouts; the format readers read
them back exactly."""

import json
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from coocc.cli import main
from coocc.data import DataFormatError
from coocc.data.formats import occupancy as occ
from coocc.data.formats import semantickitti as kitti
from coocc.data.formats.nuscenes_index import load_index
from coocc.synth.presets import preset
from coocc.synth.sample import downsample_labels, make_sample, mask_interior
from coocc.synth.writers import NUSC_TO_KITTI, write_kitti, write_nuscenes


@pytest.fixture(scope="module")
def nusc_samples():
    cfg = preset("nusc-tiny", miscalib_rot_deg=1.0, miscalib_trans_cm=5.0)
    return [make_sample(s, cfg) for s in (3, 4)]


def test_nuscenes_layout_round_trip(tmp_path, nusc_samples):
    index_path = write_nuscenes(tmp_path, nusc_samples, split="val")
    index = load_index(index_path)
    assert index.gt_layout == "surroundocc" and index.split == "val" and len(index.samples) == 2
    for info, s in zip(index.samples, nusc_samples, strict=True):
        key = occ.read_nuscenes_points(tmp_path / info.lidar_path)
        np.testing.assert_array_equal(key[:, :4], s.sweeps[0].points[:, :4])
        assert len(info.sweeps) == 2
        for k, sw in enumerate(info.sweeps, start=1):
            pts = occ.read_nuscenes_points(tmp_path / sw.path)
            t = np.asarray(sw.sweep_to_lidar)
            back = pts[:, :3] @ t[:3, :3].T + t[:3, 3]
            np.testing.assert_allclose(back, s.sweeps[k].points[:, :3], atol=1e-5)
            assert sw.time == pytest.approx(-0.05 * k)
        gt = occ.read_sparse(tmp_path / info.occ_path, occ.SURROUNDOCC)
        np.testing.assert_array_equal(gt, s.occupancy)
        assert set(info.cameras) == {c.name for c in s.cameras}
        for cam, img in zip(s.cameras, s.images, strict=True):
            c = info.cameras[cam.name]
            np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / c.path)), img.image)
            np.testing.assert_allclose(c.intrinsics, cam.intrinsics)
            # The written calibration carries the requested error; the images do not.
            r_err = np.asarray(c.cam_to_lidar)[:3, :3] @ cam.cam_to_lidar[:3, :3].T
            angle = np.degrees(np.arccos(np.clip((np.trace(r_err) - 1) / 2, -1, 1)))
            assert 0.0 < angle < 5.0


def test_ground_truth_is_a_majority_vote_of_the_fine_scene(nusc_samples):
    s = nusc_samples[0]
    np.testing.assert_array_equal(s.occupancy, downsample_labels(s.scene, 2))
    fine = np.zeros((4, 2, 2), np.uint8)
    fine[0, 0, 0] = 4
    fine[1, :, :] = [[11, 11], [11, 0]]  # 11 ×3 beats 4 ×1
    fine[2:, 0, 0] = 16  # 16 ×2 beats free ×6: any solid voxel makes the block solid
    np.testing.assert_array_equal(downsample_labels(fine, 2)[:, 0, 0], [11, 16])
    fine[1, 1, 0] = 4  # a tie (4 ×2, 11 ×2) goes to the smaller id
    assert downsample_labels(fine, 2)[0, 0, 0] == 4


def test_kitti_layout_round_trip(tmp_path):
    cfg = preset("kitti", ignore_interior=True)
    s = make_sample(5, cfg)
    seq = write_kitti(tmp_path, [s])
    occupied = kitti.read_bitmask(seq / "voxels" / "000000.bin")
    invalid = kitti.read_bitmask(seq / "voxels" / "000000.invalid", "invalid")
    labels = kitti.read_label(seq / "voxels" / "000000.label", invalid)
    np.testing.assert_array_equal(labels, NUSC_TO_KITTI[s.occupancy])
    np.testing.assert_array_equal(occupied, (labels > 0) & (labels != 255))
    assert (labels == 255).any()  # interiors are written as invalid
    pts = kitti.read_velodyne(seq / "velodyne" / "000000.bin")
    np.testing.assert_array_equal(pts, s.sweeps[0].points[:, :4])
    calib = kitti.read_calib(seq / "calib.txt")
    assert [c.name for c in s.cameras] == list(kitti.CAMERAS)  # the stereo pair, as KITTI's
    for cam, rendered in zip(s.cameras, s.images, strict=True):
        np.testing.assert_allclose(calib.cam_to_lidar(cam.name), cam.cam_to_lidar, atol=1e-6)
        np.testing.assert_allclose(calib.intrinsics(cam.name), cam.intrinsics, atol=1e-4)
        image = np.asarray(Image.open(seq / cam.name / "000000.png"))
        np.testing.assert_array_equal(image, rendered.image)


def test_index_errors_name_the_file_and_field(tmp_path, nusc_samples):
    path = write_nuscenes(tmp_path, nusc_samples[:1])
    doc = json.loads(path.read_text())
    for change, field in [
        (lambda d: d.update(version=99), "version"),
        (lambda d: d.update(format="pkl"), "format"),
        (lambda d: d["samples"][0].pop("lidar_path"), "samples[0].lidar_path"),
        (
            lambda d: d["samples"][0]["cameras"]["CAM_FRONT"].update(intrinsics=[[0] * 3] * 3),
            "samples[0].cameras.CAM_FRONT.intrinsics",
        ),
        (
            lambda d: d["samples"][0]["sweeps"][0].update(sweep_to_lidar=[[1, 0], [0, 1]]),
            "samples[0].sweeps[0]",
        ),
    ]:
        bad = json.loads(json.dumps(doc))
        change(bad)
        broken = tmp_path / "broken.json"
        broken.write_text(json.dumps(bad))
        with pytest.raises(DataFormatError, match=r"broken\.json: " + re.escape(field)):
            load_index(broken)
    with pytest.raises(DataFormatError, match="file not found"):
        load_index(tmp_path / "nope.json")


def test_cli_synth_writes_a_dataset(tmp_path):
    result = CliRunner().invoke(
        main, ["synth", "--out", str(tmp_path), "--samples", "1", "--seed", "7", "--sweeps", "1"]
    )
    assert result.exit_code == 0, result.output
    index = load_index(tmp_path / "index_train.json")
    assert len(index.samples) == 1 and index.samples[0].token == "synth00000007"
    bad = CliRunner().invoke(main, ["synth", "--out", str(tmp_path), "--samples", "0"])
    assert bad.exit_code != 0 and "--samples" in bad.output


def test_interiors_are_ignored_and_surfaces_kept():
    rng = np.random.default_rng(4)
    labels = (rng.random((7, 6, 5)) < 0.6).astype(np.uint8) * rng.integers(1, 17, (7, 6, 5))
    labels = labels.astype(np.uint8)
    got = mask_interior(labels)
    for x, y, z in np.ndindex(labels.shape):
        if labels[x, y, z] == 0:
            assert got[x, y, z] == 0
            continue
        exposed = False
        for d in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)):
            n = (x + d[0], y + d[1], z + d[2])
            inside = all(0 <= n[i] < labels.shape[i] for i in range(3))
            exposed |= inside and labels[n] == 0
        assert got[x, y, z] == (labels[x, y, z] if exposed else 255), (x, y, z)


def test_synthetic_ground_truth_can_keep_surfaces_only():
    s = make_sample(3, preset("nusc-tiny", sweeps=1, ignore_interior=True))
    occ = s.occupancy
    np.testing.assert_array_equal(occ, mask_interior(downsample_labels(s.scene, 2)))
    assert (occ == 255).sum() > 0 and ((occ > 0) & (occ != 255)).sum() > 0
    solid = (occ > 0) & (occ != 255)
    free = occ == 0
    # Every labelled solid voxel touches free space.
    touches = np.zeros_like(solid)
    for axis in range(3):
        for step in (-1, 1):
            touches |= np.roll(free, step, axis=axis)
    assert touches[solid].all()


def test_the_writers_take_one_sample_at_a_time(tmp_path: Path) -> None:
    """``coocc synth`` hands the writers a generator: each sample is written before the
    next is made, so memory does not grow with --samples."""
    cfg = preset("nusc-tiny", sweeps=1)

    def made():
        for seed in (5, 6, 7):
            if seed > 5:  # the previous sample is on disk before this one exists
                assert (tmp_path / f"samples/LIDAR_TOP/synth{seed - 1:08d}.pcd.bin").is_file()
            yield make_sample(seed, cfg)

    index = write_nuscenes(tmp_path, made())
    assert len(load_index(index).samples) == 3


def test_the_nuscenes_occupancy_layout_reads_back_through_the_dataset(tmp_path):
    """openocc-tiny writes OpenOccupancy's files ([z, y, x, label] rows on the 0.2 m grid
    under nuScenes-Occupancy/scene_*/occupancy/): the dataset reads them back exactly."""
    from coocc.config import load_config
    from coocc.data.datasets import NuScenesOccupancy

    result = CliRunner().invoke(
        main, ["synth", "--preset", "openocc-tiny", "--out", str(tmp_path), "--samples", "1",
               "--seed", "7", "--sweeps", "1", "--split", "val"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    index = load_index(tmp_path / "index_val.json")
    assert index.gt_layout == "nuscenes-occupancy"
    info = index.samples[0]
    assert re.fullmatch(r"nuScenes-Occupancy/scene_[\w-]+/occupancy/synth00000007\.npy",
                        info.occ_path)  # fmt: skip
    rows = np.load(tmp_path / info.occ_path)
    sample = make_sample(7, preset("openocc-tiny", sweeps=1))
    assert sample.occupancy.shape == (512, 512, 40)
    z, y, x, label = rows.T  # the file's column order is (z, y, x)
    listed = sample.occupancy[x, y, z]
    np.testing.assert_array_equal(np.where(listed == 255, 0, listed), label)
    cfg = load_config("configs/openocc-demo.toml")
    ds = NuScenesOccupancy(tmp_path / "index_val.json", sweeps=1)
    np.testing.assert_array_equal(ds[0]["occupancy"].numpy(), sample.occupancy)
    assert ds.layout.voxel_size == cfg.grid.occ_voxel_size == 0.2
