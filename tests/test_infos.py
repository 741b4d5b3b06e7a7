"""coocc.data.infos: the field's info pickles (mmdetection3d >= 1.x and the older layout)
through the restricted unpickler, with their paths rewritten to the dataset root."""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from coocc.cli import main
from coocc.data.errors import DataFormatError
from coocc.data.formats.nuscenes_index import load_index
from coocc.data.infos import index_from_infos, load_infos, relative_path
from coocc.data.nuscenes_tables import quaternion_matrix
from tests.test_output_paths import one_line_error

Q = (0.9238795, 0.0, 0.0, 0.3826834)  # 45° about z, (w, x, y, z)
LIDAR_TO_EGO_T = (0.94, 0.0, 1.84)
EGO_T = (600.0, 1600.0, 0.0)


def _rigid(rotation: np.ndarray, translation) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rotation
    m[:3, 3] = translation
    return m


CAM_TO_LIDAR = _rigid(quaternion_matrix((0.5, -0.5, 0.5, -0.5)), (0.0, 0.5, -0.3))
SWEEP_TO_LIDAR = _rigid(quaternion_matrix(Q), (-0.4, 0.1, 0.0))
K = np.array([[126.6, 0.0, 81.6], [0.0, 126.6, 49.2], [0.0, 0.0, 1.0]])  # 160 × 90 images


@pytest.fixture
def root(tmp_path: Path) -> Path:
    """A dataset root holding the files the infos below name."""
    r = tmp_path / "nuscenes"
    for rel in ("samples/LIDAR_TOP/key.pcd.bin", "sweeps/LIDAR_TOP/sw.pcd.bin"):
        (r / rel).parent.mkdir(parents=True, exist_ok=True)
        (r / rel).write_bytes(np.zeros((4, 5), "<f4").tobytes())
    (r / "samples/CAM_FRONT").mkdir(parents=True)
    Image.new("RGB", (160, 90)).save(r / "samples/CAM_FRONT/img.jpg", format="JPEG")
    (r / "gts/scene-0001/tok").mkdir(parents=True)
    (r / "gts/scene-0001/tok/labels.npz").write_bytes(b"")
    (r / "gts/samples").mkdir(parents=True)
    (r / "gts/samples/key.pcd.bin.npy").write_bytes(b"")
    return r


def _v2_infos(sweep_path: str = "./data/nuscenes/sweeps/LIDAR_TOP/sw.pcd.bin") -> dict:
    """What mmdetection3d >= 1.x's update_infos_to_v2 writes (4x4 lists, bare names,
    seconds, numpy scalars in the instances)."""
    lidar_to_ego = _rigid(np.eye(3), LIDAR_TO_EGO_T)
    ego_to_global = _rigid(quaternion_matrix(Q), EGO_T)
    sweep_to_global = ego_to_global @ lidar_to_ego @ SWEEP_TO_LIDAR
    sweep_ego_to_global = sweep_to_global @ np.linalg.inv(lidar_to_ego)
    return {
        "metainfo": {"dataset": "nuscenes", "version": "v1.0-mini", "info_version": "1.1",
                     "categories": {"car": 0, "truck": 1}},
        "data_list": [{
            "sample_idx": 0, "token": "tok", "timestamp": 1533201470.448696,
            "ego2global": ego_to_global.tolist(),
            "lidar_points": {"num_pts_feats": 5, "lidar_path": "key.pcd.bin",
                             "lidar2ego": lidar_to_ego.tolist()},
            "lidar_sweeps": [{
                "timestamp": 1533201470.398696, "sample_data_token": "sd",
                "ego2global": sweep_ego_to_global.tolist(),
                "lidar_points": {"lidar_path": sweep_path, "lidar2ego": lidar_to_ego.tolist(),
                                 "lidar2sensor": np.linalg.inv(SWEEP_TO_LIDAR).tolist()},
            }],
            "images": {"CAM_FRONT": {"img_path": "img.jpg", "cam2img": K.tolist(),
                                     "lidar2cam": np.linalg.inv(CAM_TO_LIDAR).tolist(),
                                     "cam2ego": np.eye(4).tolist(), "timestamp": 1533201470.4,
                                     "sample_data_token": "c"}},
            "instances": [{"bbox_3d": [1.0, 2.0, 0.0, 4.0, 2.0, 1.5, 0.1], "bbox_label": 0,
                           "num_lidar_pts": np.int64(12), "bbox_3d_isvalid": np.bool_(True),
                           "velocity": [0.0, 0.0]}],
        }],
    }  # fmt: skip


def _old_infos(lidar: str, cam: str, sweep: str) -> dict:
    """What mmdetection3d 0.x / SurroundOcc / the Occ3D devkit write (numpy arrays,
    quaternions, microseconds)."""
    return {
        "infos": [{
            "token": "tok", "timestamp": 1533201470448696, "lidar_path": lidar,
            "scene_name": "scene-0001", "occ_path": "./data/nuscenes/gts/scene-0001/tok",
            "lidar2ego_translation": list(LIDAR_TO_EGO_T), "lidar2ego_rotation": [1, 0, 0, 0],
            "ego2global_translation": list(EGO_T), "ego2global_rotation": list(Q),
            "sweeps": [{"data_path": sweep, "timestamp": 1533201470398696,
                        "sensor2lidar_rotation": SWEEP_TO_LIDAR[:3, :3],
                        "sensor2lidar_translation": SWEEP_TO_LIDAR[:3, 3]}],
            "cams": {"CAM_FRONT": {"data_path": cam, "cam_intrinsic": K,
                                   "sensor2lidar_rotation": CAM_TO_LIDAR[:3, :3],
                                   "sensor2lidar_translation": CAM_TO_LIDAR[:3, 3]}},
            "gt_names": np.array(["car"]), "valid_flag": np.array([True]),
        }],
        "metadata": {"version": "v1.0-mini"},
    }  # fmt: skip


def _dump(path: Path, obj: object, protocol: int, numpy1_names: bool = False) -> Path:
    data = pickle.dumps(obj, protocol=protocol)
    if numpy1_names:  # what numpy 1.x writes (protocol 2 names globals by text lines)
        assert protocol <= 2
        data = data.replace(b"numpy._core", b"numpy.core")
    path.write_bytes(data)
    return path


def _check(index, *, seconds_rounding: bool) -> None:
    s = index.samples[0]
    assert s.token == "tok" and s.lidar_path == "samples/LIDAR_TOP/key.pcd.bin"
    cam = s.cameras["CAM_FRONT"]
    assert cam.path == "samples/CAM_FRONT/img.jpg" and cam.image_size == (90, 160)
    np.testing.assert_allclose(cam.cam_to_lidar, CAM_TO_LIDAR, atol=1e-12)
    np.testing.assert_allclose(cam.intrinsics, K)
    sweep = s.sweeps[0]
    assert sweep.path == "sweeps/LIDAR_TOP/sw.pcd.bin"
    np.testing.assert_allclose(sweep.sweep_to_lidar, SWEEP_TO_LIDAR, atol=1e-12)
    assert sweep.time == pytest.approx(-0.05, abs=1e-6 if seconds_rounding else 1e-12)
    np.testing.assert_allclose(np.asarray(s.lidar_to_ego)[:3, 3], LIDAR_TO_EGO_T)
    np.testing.assert_allclose(np.asarray(s.ego_to_global)[:3, :3], quaternion_matrix(Q), atol=1e-7)


@pytest.mark.parametrize(("protocol", "numpy1"), [(2, False), (2, True), (4, False), (5, False)])
def test_the_mmdet3d_1x_layout(root: Path, tmp_path: Path, protocol: int, numpy1: bool):
    path = _dump(tmp_path / "v2.pkl", _v2_infos(), protocol, numpy1)
    index = index_from_infos(path, root, allow_pickle=True)
    _check(index, seconds_rounding=True)
    s = index.samples[0]
    assert s.scene == "tok"  # no scene in this layout: each sample its own
    assert s.timestamp == 1533201470448696
    assert s.occ_path == "gts/samples/key.pcd.bin.npy"  # SurroundOcc's place, no occ_path
    assert load_infos(path)["data_list"][0]["instances"][0]["num_lidar_pts"] == 12


@pytest.mark.parametrize(
    ("lidar", "cam", "sweep"),
    [
        ("./data/nuscenes/samples/LIDAR_TOP/key.pcd.bin",
         "./data/nuscenes/samples/CAM_FRONT/img.jpg", "data/nuscenes/sweeps/LIDAR_TOP/sw.pcd.bin"),
        ("C:\\data\\nuscenes\\samples\\LIDAR_TOP\\key.pcd.bin",
         "C:\\data\\nuscenes\\samples\\CAM_FRONT\\img.jpg",
         "C:\\data\\nuscenes\\sweeps\\LIDAR_TOP\\sw.pcd.bin"),
        ("/home/someone/nuscenes/samples/LIDAR_TOP/key.pcd.bin",
         "/home/someone/nuscenes/samples/CAM_FRONT/img.jpg",
         "/home/someone/nuscenes/sweeps/LIDAR_TOP/sw.pcd.bin"),
    ],
    ids=["data-prefix", "windows", "another-machine"],
)  # fmt: skip
def test_the_older_layout_with_paths_of_other_machines(root, tmp_path, lidar, cam, sweep):
    path = _dump(tmp_path / "v1.pkl", _old_infos(lidar, cam, sweep), 4)
    index = index_from_infos(path, root, gt_layout="occ3d", allow_pickle=True)
    _check(index, seconds_rounding=False)
    s = index.samples[0]
    assert s.scene == "scene-0001" and s.occ_path == "gts/scene-0001/tok/labels.npz"


def test_paths_under_this_root_and_relative_to_the_index(root: Path, tmp_path: Path):
    absolute = str(root.resolve() / "samples/LIDAR_TOP/key.pcd.bin")
    assert relative_path(absolute, root) == "samples/LIDAR_TOP/key.pcd.bin"
    path = _dump(tmp_path / "v2.pkl", _v2_infos(), 4)
    index = index_from_infos(path, root, index_dir=tmp_path, allow_pickle=True)
    assert index.samples[0].lidar_path == "nuscenes/samples/LIDAR_TOP/key.pcd.bin"
    with pytest.raises(ValueError, match=r"'index_dir'.*does not hold the dataset root"):
        index_from_infos(path, root, index_dir=tmp_path / "indexes", allow_pickle=True)


def test_missing_files_are_counted_in_one_message(root: Path, tmp_path: Path):
    (root / "sweeps/LIDAR_TOP/sw.pcd.bin").unlink()
    (root / "samples/CAM_FRONT/img.jpg").unlink()
    path = _dump(tmp_path / "v2.pkl", _v2_infos(), 4)
    with pytest.raises(DataFormatError, match=r"2 of the 4 files it names are not under") as e:
        index_from_infos(path, root, allow_pickle=True)
    assert "sweeps/LIDAR_TOP/sw.pcd.bin" in str(e.value)


class _Runs:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_pickle_that_would_run_code_is_refused_before_it_runs(root: Path, tmp_path: Path):
    marker = tmp_path / "ran"
    doc = _v2_infos()
    doc["data_list"][0]["token"] = _Runs(marker)
    path = _dump(tmp_path / "evil.pkl", doc, 4)
    with pytest.raises(DataFormatError, match=r"refused (posix|os|nt)\.system"):
        index_from_infos(path, root, allow_pickle=True)
    assert not marker.exists()
    other = _dump(tmp_path / "path.pkl", {"infos": [Path("x")]}, 4)
    with pytest.raises(DataFormatError, match=r"refused pathlib"):
        load_infos(other)


def test_malformed_infos_name_the_entry(root: Path, tmp_path: Path):
    doc = _v2_infos()
    del doc["data_list"][0]["ego2global"]
    path = _dump(tmp_path / "v2.pkl", doc, 4)
    with pytest.raises(DataFormatError, match=r"data_list\[0\]\.ego2global: missing"):
        index_from_infos(path, root, allow_pickle=True)
    path = _dump(tmp_path / "odd.pkl", {"samples": []}, 4)
    with pytest.raises(DataFormatError, match="neither 'data_list'"):
        index_from_infos(path, root, allow_pickle=True)
    (tmp_path / "cut.pkl").write_bytes(pickle.dumps(_v2_infos())[:100])
    with pytest.raises(DataFormatError, match="not a readable info pickle: truncated"):
        index_from_infos(tmp_path / "cut.pkl", root, allow_pickle=True)
    with pytest.raises(ValueError, match="'allow_pickle'"):
        index_from_infos(path, root)


def test_the_command_reads_the_1x_layout(root: Path, tmp_path: Path):
    path = _dump(tmp_path / "v2.pkl", _v2_infos(), 2)
    out = root / "index_all.json"
    args = ["data", "nuscenes-index", "--from-infos-pickle", str(path), "--out", str(out)]
    res = CliRunner().invoke(main, [*args, "--dataroot", str(root), "--allow-pickle"])
    assert res.exit_code == 0, res.output
    assert load_index(out).samples[0].lidar_path == "samples/LIDAR_TOP/key.pcd.bin"
    assert json.loads(out.read_text())["version"] == 2
    res = CliRunner().invoke(main, [*args, "--allow-pickle"])
    assert res.exit_code == 2 and "--dataroot" in res.output
    res = CliRunner().invoke(main, [*args, "--dataroot", str(root)])
    assert res.exit_code == 2 and "--allow-pickle" in res.output
    (root / "samples/LIDAR_TOP/key.pcd.bin").unlink()
    res = CliRunner().invoke(main, [*args, "--dataroot", str(root), "--allow-pickle"])
    assert "1 of the 4 files" in one_line_error(res)
    Image.new("RGB", (64, 36)).save(root / "samples/CAM_FRONT/img.jpg", format="JPEG")
    (root / "samples/LIDAR_TOP/key.pcd.bin").write_bytes(b"")
    out.unlink()
    res = CliRunner().invoke(main, [*args, "--dataroot", str(root), "--allow-pickle"])
    assert "principal point" in one_line_error(res) and not out.exists()
