"""Broken official tables give a DataFormatError naming the table, the record, the field
and the token, at index build: never a KeyError, and never NaNs written into the index."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from coocc.cli import main
from coocc.data import DataFormatError
from coocc.data.nuscenes_tables import build_index
from tests.test_nuscenes_tables import write_tables

VERSION = "v1.0-mini"


def _edit(root: Path, table: str, change: Callable[[list[dict[str, Any]]], None]) -> None:
    path = root / VERSION / f"{table}.json"
    rows = json.loads(path.read_text())
    change(rows)
    path.write_text(json.dumps(rows))


def _row(rows: list[dict[str, Any]], token: str) -> dict[str, Any]:
    return next(r for r in rows if r["token"] == token)


CASES = [
    ("sample_data", lambda rows: _row(rows, "l0").update(ego_pose_token="nope"),
     r"ego_pose\.json: ego_pose: no row 'nope' \(named by sample_data 'l0'\)"),
    ("sample_data", lambda rows: _row(rows, "l0").update(calibrated_sensor_token="gone"),
     r"calibrated_sensor\.json: calibrated_sensor: no row 'gone'"),
    ("sample", lambda rows: _row(rows, "k0").update(next="k9"),
     r"sample\.json: sample: no row 'k9' \(named by sample 'k0'\.next\)"),
    ("ego_pose", lambda rows: _row(rows, "e0").update(rotation=[0, 0, 0, 0]),
     r"ego_pose\.json: ego_pose 'e0': rotation \[0\.0, 0\.0, 0\.0, 0\.0\] is not a usable"),
    ("calibrated_sensor", lambda rows: _row(rows, "c-lidar").update(rotation=[1, "x", 0, 0]),
     r"calibrated_sensor 'c-lidar'"),
    ("calibrated_sensor", lambda rows: _row(rows, "c-cam").update(camera_intrinsic=[]),
     r"calibrated_sensor 'c-cam'\.camera_intrinsic \(CAM_FRONT\): expected a finite"),
    ("sample_data", lambda rows: _row(rows, "l0").pop("ego_pose_token"),
     r"sample_data 'l0'\.ego_pose_token: missing"),
    ("scene", lambda rows: rows.append(["not", "a", "record"]),
     r"scene\.json: scene: expected a list of records"),
]  # fmt: skip


@pytest.mark.parametrize(("table", "change", "message"), CASES)
def test_broken_table_is_named(tmp_path: Path, table: str, change, message: str) -> None:
    root = write_tables(tmp_path / "data")
    _edit(root, table, change)
    with pytest.raises(DataFormatError, match=message):
        build_index(root, VERSION)
    res = CliRunner().invoke(
        main,
        ["data", "nuscenes-index", "--dataroot", str(root), "--version", VERSION,
         "--out", str(tmp_path / "index.json")],
    )  # fmt: skip
    assert res.exit_code == 1 and isinstance(res.exception, SystemExit), res.output
    assert len(res.output.splitlines()) == 1 and "Traceback" not in res.output
    assert not (tmp_path / "index.json").exists()
