"""Paths that a data file names stay inside its dataset (docs/design.md §4, threat model):
an info pickle's paths inside ``--dataroot``, an index's inside its folder, symlinks
followed; a path that leads out is one ``Error:`` line naming the entry, the same whether
or not its target exists (no oracle), and nothing outside is read or rendered."""

from __future__ import annotations

import json
import os
import pickle
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from coocc.cli import main
from coocc.data.errors import DataFormatError
from coocc.data.paths import leads_out
from tests.test_infos import _old_infos
from tests.test_infos import root as root
from tests.test_output_paths import one_line_error, root_and_split, write_dataset

LIDAR = "./data/nuscenes/samples/LIDAR_TOP/key.pcd.bin"
CAM = "./data/nuscenes/samples/CAM_FRONT/img.jpg"
SWEEP = "./data/nuscenes/sweeps/LIDAR_TOP/sw.pcd.bin"

ESCAPES = {  # field → a path that names the secret file outside the root
    "relative climb (camera)": ("cam", "../secret/s.png"),
    "climb after an anchor (camera)": ("cam", "/x/samples/../../secret/s.png"),
    "windows climb (camera)": ("cam", "C:\\data\\samples\\..\\..\\secret\\s.png"),
    "etc/passwd as the LiDAR": ("lidar", "../../../../etc/passwd"),
    "absolute outside path (sweep)": ("sweep", "{secret}"),
    "GT outside": ("occ", "../secret/s.png"),
    "symlink inside to outside": ("lidar", "samples/LIDAR_TOP/link.pcd.bin"),
}


def _write_case(root: Path, tmp_path: Path, case: str, secret_exists: bool) -> Path:
    secret = tmp_path / "secret" / "s.png"
    secret.parent.mkdir(exist_ok=True)
    if secret_exists:
        secret.write_bytes(b"\x89PNG secret")
    (root / "samples/LIDAR_TOP/link.pcd.bin").unlink(missing_ok=True)
    os.symlink(secret, root / "samples/LIDAR_TOP/link.pcd.bin")
    field, value = ESCAPES[case]
    value = value.format(secret=secret)
    paths = {"lidar": LIDAR, "cam": CAM, "sweep": SWEEP}
    if field in paths:
        paths[field] = value
    doc = _old_infos(paths["lidar"], paths["cam"], paths["sweep"])
    if field == "occ":
        doc["infos"][0]["occ_path"] = value
    pkl = tmp_path / "infos.pkl"
    pkl.write_bytes(pickle.dumps(doc, protocol=4))
    return pkl


@pytest.mark.parametrize("case", sorted(ESCAPES))
def test_an_info_path_out_of_the_root_is_refused_without_an_oracle(
    root: Path,
    tmp_path: Path,
    case: str,
):
    lines = []
    for exists in (True, False):
        pkl = _write_case(root, tmp_path, case, exists)
        out = root / "index.json"
        res = CliRunner().invoke(main, [
            "data", "nuscenes-index", "--from-infos-pickle", str(pkl), "--allow-pickle",
            "--dataroot", str(root), "--out", str(out), "--gt-layout", "occ3d",
        ])  # fmt: skip
        lines.append(one_line_error(res))
        assert not out.exists()
    assert lines[0] == lines[1]  # the same words whether the outside file exists or not
    assert "leads outside --dataroot" in lines[0] and "infos[0]." in lines[0]
    assert "secret" not in lines[0]


@pytest.mark.parametrize(
    "rel, out",
    [("samples/a.bin", False), ("a/../b", False), ("../a", True), ("a/../../b", True),
     ("/etc/passwd", True), ("C:/x", True), ("c:x", True), ("\\\\server\\x", True),
     ("", True), ("..", True), ("a/..", False), ("nul\0x", True)],
)  # fmt: skip
def test_leads_out_by_text(rel: str, out: bool):
    assert leads_out(rel) is out


def _edit_index(root: Path, edit) -> Path:
    doc = json.loads((root / "index_train.json").read_text())
    edit(doc["samples"][0])
    (root / "index_bad.json").write_text(json.dumps(doc))
    return root / "index_bad.json"


@pytest.mark.parametrize(
    "field, value",
    [("lidar_path", "../outside.pcd.bin"), ("lidar_path", "/etc/passwd"),
     ("occ_path", "gts/../../x.npy"), ("camera", "..\\..\\x.png")],
)  # fmt: skip
def test_an_index_path_out_of_its_folder_is_refused_on_load(tmp_path: Path, field: str, value: str):
    root = write_dataset(tmp_path / "nusc")

    def edit(s: dict) -> None:
        if field == "camera":
            next(iter(s["cameras"].values()))["path"] = value
        else:
            s[field] = value

    index = _edit_index(root, edit)
    res = CliRunner().invoke(main, ["viz", "sample", *root_and_split(index), "--out",
                                    str(tmp_path / "viz")])  # fmt: skip
    line = one_line_error(res)
    assert re.search(r"index_bad\.json: samples\[0\]\..*leads outside the index's folder", line)
    assert not (tmp_path / "viz").exists()


def test_a_symlink_out_of_the_index_folder_is_refused_before_it_is_read(tmp_path: Path):
    """The text of the path is inside; where it resolves is not: the image is never
    rendered."""
    root = write_dataset(tmp_path / "nusc")
    outside = tmp_path / "outside.png"
    doc = json.loads((root / "index_train.json").read_text())
    cam = next(iter(doc["samples"][0]["cameras"].values()))
    (root / cam["path"]).replace(outside)  # the real image, now outside
    os.symlink(outside, root / cam["path"])
    res = CliRunner().invoke(main, ["viz", "sample", "--data", str(root), "--split", "train",
                                    "--out", str(tmp_path / "viz")])  # fmt: skip
    line = one_line_error(res)
    assert "cameras." in line and "leads outside" in line and "symlinks followed" in line
    assert not (tmp_path / "viz").exists() or not list((tmp_path / "viz").rglob("*.png"))


def test_a_symlinked_dataset_root_is_fine(tmp_path: Path):
    """The root itself may be a link (the field's data/nuscenes -> /mnt/...)."""
    real = write_dataset(tmp_path / "real")
    os.symlink(real, tmp_path / "link")
    from coocc.data.datasets import NuScenesOccupancy

    sample = NuScenesOccupancy(tmp_path / "link" / "index_train.json")[0]
    assert np.isfinite(sample["points"].numpy()).all() and len(sample["points"]) > 0
    with pytest.raises(DataFormatError, match="leads outside"):
        os.symlink("/etc/passwd", real / "escape.pcd.bin")
        doc = json.loads((real / "index_train.json").read_text())
        doc["samples"][0]["lidar_path"] = "escape.pcd.bin"
        (real / "index_x.json").write_text(json.dumps(doc))
        NuScenesOccupancy(tmp_path / "link" / "index_x.json")[0]
