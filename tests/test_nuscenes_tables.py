"""`coocc data nuscenes-index` on a tiny folder of official-format tables."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from coocc.cli import main
from coocc.data import DataFormatError
from coocc.data.datasets import NuScenesOccupancy
from coocc.data.formats.nuscenes_index import load_index, save_index
from coocc.data.nuscenes_tables import build_index, quaternion_matrix


def yaw_quat(deg):
    a = np.deg2rad(deg) / 2
    return [float(np.cos(a)), 0.0, 0.0, float(np.sin(a))]


def write_tables(root, version="v1.0-mini"):
    """One scene, two key frames; LIDAR_TOP (yawed 90° on the ego, 1.8 m up), one camera
    and one non-key LiDAR sweep between the key frames; the ego drives 2 m along global x
    per key frame."""
    t = {
        name: []
        for name in (
            "scene",
            "sample",
            "sample_data",
            "calibrated_sensor",
            "ego_pose",
            "sensor",
            "log",
        )
    }
    t["sensor"] = [
        {"token": "s-lidar", "channel": "LIDAR_TOP", "modality": "lidar"},
        {"token": "s-cam", "channel": "CAM_FRONT", "modality": "camera"},
    ]
    t["calibrated_sensor"] = [
        {
            "token": "c-lidar",
            "sensor_token": "s-lidar",
            "translation": [0.9, 0.0, 1.8],
            "rotation": yaw_quat(90),
            "camera_intrinsic": [],
        },
        {
            "token": "c-cam",
            "sensor_token": "s-cam",
            "translation": [1.7, 0.0, 1.5],
            "rotation": [0.5, -0.5, 0.5, -0.5],  # OpenCV camera looking along ego +x
            "camera_intrinsic": [[1266.0, 0, 816.0], [0, 1266.0, 491.0], [0, 0, 1]],
        },
    ]
    poses = {"e0": 0.0, "e0c": 0.0, "e05": 1.0, "e1": 2.0, "e1c": 2.0}
    t["ego_pose"] = [
        {"token": k, "translation": [x, 0.0, 0.0], "rotation": yaw_quat(0), "timestamp": 0}
        for k, x in poses.items()
    ]
    t["scene"] = [
        {
            "token": "scene-tok",
            "name": "scene-0001",
            "first_sample_token": "k0",
            "last_sample_token": "k1",
            "log_token": "log",
        }
    ]
    t["sample"] = [
        {
            "token": "k0",
            "timestamp": 1_000_000,
            "prev": "",
            "next": "k1",
            "scene_token": "scene-tok",
        },
        {
            "token": "k1",
            "timestamp": 2_000_000,
            "prev": "k0",
            "next": "",
            "scene_token": "scene-tok",
        },
    ]

    def sd(token, sample, calib, ego, key, ts, prev, fn, hw=(0, 0)):
        return {
            "token": token,
            "sample_token": sample,
            "calibrated_sensor_token": calib,
            "ego_pose_token": ego,
            "is_key_frame": key,
            "timestamp": ts,
            "prev": prev,
            "next": "",
            "filename": fn,
            "height": hw[0],
            "width": hw[1],
        }

    t["sample_data"] = [
        sd("l0", "k0", "c-lidar", "e0", True, 1_000_000, "", "samples/LIDAR_TOP/l0.pcd.bin"),
        sd("l05", "k1", "c-lidar", "e05", False, 1_500_000, "l0", "sweeps/LIDAR_TOP/l05.pcd.bin"),
        sd("l1", "k1", "c-lidar", "e1", True, 2_000_000, "l05", "samples/LIDAR_TOP/l1.pcd.bin"),
        sd(
            "c0", "k0", "c-cam", "e0c", True, 1_000_000, "", "samples/CAM_FRONT/c0.jpg", (900, 1600)
        ),
        sd(
            "c1",
            "k1",
            "c-cam",
            "e1c",
            True,
            2_000_000,
            "c0",
            "samples/CAM_FRONT/c1.jpg",
            (900, 1600),
        ),
    ]
    folder = root / version
    folder.mkdir(parents=True)
    for name, rows in t.items():
        (folder / f"{name}.json").write_text(json.dumps(rows))
    return root


def test_quaternion_matrix():
    np.testing.assert_allclose(
        quaternion_matrix(yaw_quat(90)), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12
    )


def test_index_from_tables(tmp_path):
    root = write_tables(tmp_path)
    index = build_index(root, "v1.0-mini", sweeps=10)
    assert [s.token for s in index.samples] == ["k0", "k1"]
    k1 = index.samples[1]
    assert k1.lidar_path == "samples/LIDAR_TOP/l1.pcd.bin"
    assert [s.path for s in k1.sweeps] == [
        "sweeps/LIDAR_TOP/l05.pcd.bin",
        "samples/LIDAR_TOP/l0.pcd.bin",
    ]
    assert [s.time for s in k1.sweeps] == [-0.5, -1.0]
    # The sweep sensor sat 1 m behind (global x) = 1 m along the key LiDAR's -y (yaw 90°).
    t = np.asarray(k1.sweeps[0].sweep_to_lidar)
    np.testing.assert_allclose(t[:3, 3], [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(t[:3, :3], np.eye(3), atol=1e-12)
    cam = k1.cameras["CAM_FRONT"]
    m = np.asarray(cam.cam_to_lidar)
    # The camera looks along ego +x, which is LiDAR -y; it sits 0.8 m ahead, 0.3 m lower.
    np.testing.assert_allclose(m[:3, 2], [0.0, -1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(m[:3, 3], [0.0, -0.8, -0.3], atol=1e-12)
    assert cam.image_size == (900, 1600)
    assert k1.occ_path == "gts/samples/l1.pcd.bin.npy"
    occ = build_index(root, "v1.0-mini", gt_layout="nuscenes-occupancy", occ_root="occ")
    assert occ.samples[0].occ_path == "occ/scene_scene-tok/occupancy/l0.npy"
    assert len(build_index(root, "v1.0-mini", sweeps=1).samples[1].sweeps) == 0
    with pytest.raises(ValueError, match="'scenes'"):
        build_index(root, "v1.0-mini", scenes=["scene-9999"])


def test_occ3d_index_and_the_ray_origins_of_a_scene(tmp_path):
    root = write_tables(tmp_path)
    index = build_index(root, "v1.0-mini", gt_layout="occ3d")
    k1 = index.samples[1]
    assert k1.occ_path == "gts/scene-0001/k1/labels.npz"
    np.testing.assert_allclose(np.asarray(k1.lidar_to_ego)[:3, 3], [0.9, 0.0, 1.8])
    np.testing.assert_allclose(np.asarray(k1.ego_to_global)[:3, 3], [2.0, 0.0, 0.0])
    save_index(root / "index_all.json", index)
    ds = NuScenesOccupancy(root / "index_all.json")
    # In k1's ego frame: k0's LiDAR 2 m behind k1's, which is 0.9 m ahead of the ego.
    np.testing.assert_allclose(ds.frame_origins(1), [[-1.1, 0, 1.8], [0.9, 0, 1.8]], atol=1e-9)
    lidar = build_index(root, "v1.0-mini")
    save_index(root / "index_lidar.json", lidar)
    ds = NuScenesOccupancy(root / "index_lidar.json")
    # In k1's LiDAR frame (yawed 90° on the ego): 2 m behind along ego x is LiDAR +y.
    np.testing.assert_allclose(ds.frame_origins(1), [[0, 2, 0], [0, 0, 0]], atol=1e-9)


def test_cli_and_errors(tmp_path):
    root = write_tables(tmp_path / "data")
    out = tmp_path / "index.json"
    res = CliRunner().invoke(
        main,
        [
            "data",
            "nuscenes-index",
            "--dataroot",
            str(root),
            "--version",
            "v1.0-mini",
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    assert len(load_index(out).samples) == 2
    (root / "v1.0-mini" / "ego_pose.json").unlink()
    with pytest.raises(DataFormatError, match=r"ego_pose\.json: ego_pose: table not found"):
        build_index(root, "v1.0-mini")


def test_the_official_splits_are_built_in(tmp_path):
    from coocc.data.nuscenes_tables import official_split

    train, val, test = (official_split(s) for s in ("train", "val", "test"))
    assert (len(train), len(val), len(test)) == (700, 150, 150)
    assert len(set(train) | set(val) | set(test)) == 1000  # disjoint, every scene once
    assert set(official_split("mini_val")) <= set(val)
    assert set(official_split("train_detect")) | set(official_split("train_track")) == set(train)
    with pytest.raises(ValueError, match="unknown split 'trainval'"):
        official_split("trainval")
    root = write_tables(tmp_path / "data")
    res = CliRunner().invoke(
        main,
        [
            "data",
            "nuscenes-index",
            "--dataroot",
            str(root),
            "--version",
            "v1.0-mini",
            "--split",
            "mini_val",
            "--out",
            str(tmp_path / "i.json"),
        ],
    )
    # No devkit needed: the official list is used, and these tables hold none of its scenes.
    assert res.exit_code != 0 and "scene" in (res.output + str(res.exception))
    names = tmp_path / "scenes.txt"
    names.write_text("scene-0001\n")
    res = CliRunner().invoke(
        main,
        [
            "data",
            "nuscenes-index",
            "--dataroot",
            str(root),
            "--version",
            "v1.0-mini",
            "--split",
            "mini_val",
            "--scenes-file",
            str(names),
            "--out",
            str(tmp_path / "i.json"),
        ],
    )
    assert res.exit_code == 0, res.output
    assert load_index(tmp_path / "i.json").split == "mini_val"
