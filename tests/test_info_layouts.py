"""The field's real info layouts import to the index the official tables give, to 1e-9:
mmdetection3d 0.x, BEVFormer's temporal infos, the Occ3D devkit's, and mmdetection3d
≥ 1.x with and without the per-sweep ``lidar2sensor`` (written from the same tables by
:mod:`tests.field_infos`, the converters' own formulas). The tables' poses are chosen
exact in float32 (dyadic translations, right-angle rotations), because the 1.x files
store ``lidar2cam`` and ``lidar2sensor`` as float32: any difference left is the
importer's."""

from __future__ import annotations

import json
import pickle
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner

from coocc.cli import main
from coocc.data.datasets import NuScenesOccupancy
from coocc.data.errors import DataFormatError
from coocc.data.formats.nuscenes_index import SampleIndex, load_index
from coocc.data.infos import index_from_infos
from coocc.data.nuscenes_tables import build_index
from tests import field_infos
from tests.hostile import png_header
from tests.test_nuscenes_tables import write_tables, yaw_quat

VERSION = "v1.0-mini"
LAYOUTS: dict[str, tuple[Callable[[Path, str], dict[str, Any]], str, str]] = {
    # name: (writer, GT layout, what names the scene: its name, its token, or nothing)
    "mmdet3d-0.x": (field_infos.mmdet3d_0x, "surroundocc", "nothing"),
    "bevformer": (field_infos.bevformer, "surroundocc", "token"),
    "occ3d-devkit": (field_infos.occ3d_devkit, "occ3d", "name"),
    "mmdet3d-1.x": (lambda r, v: field_infos.mmdet3d_1x(r, v, with_lidar2sensor=True),
                    "surroundocc", "nothing"),
    "mmdet3d-1.x-no-lidar2sensor": (
        lambda r, v: field_infos.mmdet3d_1x(r, v, with_lidar2sensor=False), "surroundocc",
        "nothing"),
}  # fmt: skip


@pytest.fixture
def root(tmp_path: Path) -> Path:
    """The tables of test_nuscenes_tables with float32-exact poses (and a turning ego), and
    every file they name: scans, camera images (PNG headers of 1600 × 900), both GTs."""
    r = write_tables(tmp_path / "nuscenes", VERSION)
    folder = r / VERSION
    calib = json.loads((folder / "calibrated_sensor.json").read_text())
    calib[0]["translation"], calib[1]["translation"] = [0.875, 0.0, 1.75], [1.625, 0.0, 1.5]
    (folder / "calibrated_sensor.json").write_text(json.dumps(calib))
    poses = json.loads((folder / "ego_pose.json").read_text())
    for p, yaw in zip(poses, (0, 0, 90, 180, 180), strict=True):
        p["rotation"] = yaw_quat(yaw)
        p["translation"] = [p["translation"][0], 0.5 * yaw / 90, 0.0]
    (folder / "ego_pose.json").write_text(json.dumps(poses))
    for sd in json.loads((folder / "sample_data.json").read_text()):
        path = r / sd["filename"]
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(png_header(1600, 900) if sd["filename"].endswith(".jpg") else b"")
        if "LIDAR_TOP" in sd["filename"] and sd["is_key_frame"]:
            gt = r / "gts/samples" / f"{Path(sd['filename']).name}.npy"
            gt.parent.mkdir(parents=True, exist_ok=True)
            gt.write_bytes(b"")
    for token in ("k0", "k1"):
        (r / "gts/scene-0001" / token).mkdir(parents=True)
        (r / "gts/scene-0001" / token / "labels.npz").write_bytes(b"")
    return r


def _same(got: SampleIndex, want: SampleIndex, *, scene: str) -> None:
    assert [s.token for s in got.samples] == [s.token for s in want.samples]
    for g, w in zip(got.samples, want.samples, strict=True):
        assert (g.timestamp, g.lidar_path, g.occ_path) == (w.timestamp, w.lidar_path, w.occ_path)
        assert g.scene == {"name": w.scene, "token": "scene-tok", "nothing": g.token}[scene]
        for a, b in ((g.lidar_to_ego, w.lidar_to_ego), (g.ego_to_global, w.ego_to_global)):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
        assert len(g.sweeps) == len(w.sweeps) > 0 or g.token == "k0"
        for gs, ws in zip(g.sweeps, w.sweeps, strict=True):
            assert gs.path == ws.path and abs(gs.time - ws.time) <= 1e-9
            np.testing.assert_allclose(gs.sweep_to_lidar, ws.sweep_to_lidar, rtol=0, atol=1e-9)
        assert sorted(g.cameras) == sorted(w.cameras)
        for name, gc in g.cameras.items():
            wc = w.cameras[name]
            assert gc.path == wc.path and gc.image_size == wc.image_size
            np.testing.assert_allclose(gc.intrinsics, wc.intrinsics, rtol=0, atol=1e-9)
            np.testing.assert_allclose(gc.cam_to_lidar, wc.cam_to_lidar, rtol=0, atol=1e-9)


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_a_real_info_layout_equals_the_tables_route(root: Path, tmp_path: Path, layout: str):
    write, gt_layout, scene = LAYOUTS[layout]
    pkl = tmp_path / f"{layout}.pkl"
    pkl.write_bytes(pickle.dumps(write(root, VERSION), protocol=4))
    got = index_from_infos(pkl, root, gt_layout=gt_layout, allow_pickle=True)
    want = build_index(root, VERSION, gt_layout=gt_layout)
    _same(got, want, scene=scene)


def test_a_stored_sweep_transform_that_disagrees_with_the_poses_is_refused(
    root: Path, tmp_path: Path
):
    doc = field_infos.mmdet3d_1x(root, VERSION, with_lidar2sensor=True)
    sweep = doc["data_list"][1]["lidar_sweeps"][0]["lidar_points"]
    sweep["lidar2sensor"][0][3] += 0.25  # 25 cm off
    pkl = tmp_path / "off.pkl"
    pkl.write_bytes(pickle.dumps(doc, protocol=4))
    with pytest.raises(DataFormatError, match=r"data_list\[1\]\.lidar_sweeps\[0\]\.lidar_points"
                       r"\.lidar2sensor: differs from the poses"):  # fmt: skip
        index_from_infos(pkl, root, allow_pickle=True)
    for s in doc["data_list"][1]["lidar_sweeps"]:  # without the poses, the stored one is used
        del s["ego2global"]
    pkl.write_bytes(pickle.dumps(doc, protocol=4))
    got = index_from_infos(pkl, root, allow_pickle=True).samples[1].sweeps[0].sweep_to_lidar
    want = build_index(root, VERSION).samples[1].sweeps[0].sweep_to_lidar
    assert abs(np.asarray(got) - np.asarray(want))[:3, 3].max() == pytest.approx(0.25, abs=1e-6)


def test_a_split_without_gt_imports_for_prediction(root: Path, tmp_path: Path):
    """A test split has no GT: with --gt-optional its samples have none, prediction reads
    them, and training names them."""
    for gt in (root / "gts").rglob("*.npy"):
        gt.unlink()
    pkl = tmp_path / "test.pkl"
    pkl.write_bytes(pickle.dumps(field_infos.mmdet3d_0x(root, VERSION), protocol=4))
    args = ["data", "nuscenes-index", "--from-infos-pickle", str(pkl), "--allow-pickle",
            "--dataroot", str(root), "--out", str(root / "index_test.json")]  # fmt: skip
    refused = CliRunner().invoke(main, args)
    assert refused.exit_code == 1 and "2 of the 8 files it names are not under" in refused.output
    res = CliRunner().invoke(main, [*args, "--gt-optional"])
    assert res.exit_code == 0, res.output
    index = load_index(root / "index_test.json")
    assert [s.occ_path for s in index.samples] == [None, None]
    with pytest.raises(DataFormatError, match=r"samples\[0\]\.occ_path: no ground truth"):
        NuScenesOccupancy(root / "index_test.json")
    assert NuScenesOccupancy(root / "index_test.json", require_gt=False).occupancy(0).min() == 255
    # the tables route takes the same flag
    res = CliRunner().invoke(main, ["data", "nuscenes-index", "--dataroot", str(root),
                                    "--version", VERSION, "--gt-optional", "--out",
                                    str(root / "index_tables.json")])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert [s.occ_path for s in load_index(root / "index_tables.json").samples] == [None, None]


def test_other_prefixes_anchor_on_the_nuscenes_folders(root: Path, tmp_path: Path):
    doc = field_infos.mmdet3d_0x(root, VERSION)
    for info in doc["infos"]:
        info["lidar_path"] = info["lidar_path"].replace(field_infos.PREFIX, "/mnt/x/nuscenes")
        for s in info["sweeps"]:
            s["data_path"] = s["data_path"].replace(field_infos.PREFIX, "tests/data/nuscenes")
        for c in info["cams"].values():
            c["data_path"] = c["data_path"].replace(field_infos.PREFIX, "D:\\sets\\nuscenes")
    pkl = tmp_path / "prefixes.pkl"
    pkl.write_bytes(pickle.dumps(doc, protocol=4))
    want = build_index(root, VERSION)
    _same(index_from_infos(pkl, root, allow_pickle=True), want, scene="nothing")
