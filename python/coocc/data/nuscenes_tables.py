"""Builds coocc's sample index from the official nuScenes tables.

The tables are the JSON files of ``{dataroot}/{version}/`` (``scene``, ``sample``,
``sample_data``, ``calibrated_sensor``, ``ego_pose``, ``sensor``). They are read here
directly: nuscenes-devkit, which reads the same files, pins numpy < 2 and cannot share an
environment with the rest of this stack. Transforms are composed exactly as the field's
info files do: sensor → ego (calibrated_sensor) → global (ego_pose at that sensor's
timestamp) → back to the key frame's LiDAR.

The field's ``.pkl`` info files are imported by :mod:`coocc.data.infos`.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from coocc.data.errors import DataFormatError
from coocc.data.formats.nuscenes_index import (
    GT_LAYOUTS,
    CameraInfo,
    SampleIndex,
    SampleInfo,
    SweepInfo,
)

TABLES = ("scene", "sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor")


def quaternion_matrix(q: Iterable[float]) -> np.ndarray:
    """(w, x, y, z) quaternion (normalised here) → 3×3 rotation. A quaternion that is not
    four finite numbers with a non-zero norm raises ValueError."""
    v = np.asarray(list(q), dtype=np.float64)
    norm = float(np.linalg.norm(v)) if v.shape == (4,) else 0.0
    if v.shape != (4,) or not np.isfinite(v).all() or not norm > 1e-12:
        raise ValueError(f"rotation {v.tolist()} is not a usable (w, x, y, z) quaternion")
    w, x, y, z = v / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose(record: dict[str, Any]) -> np.ndarray:
    """4×4 from a record with ``rotation`` (w, x, y, z) and ``translation``; ValueError
    for a missing, non-finite or degenerate one."""
    try:
        rotation, translation = record["rotation"], record["translation"]
        m = np.eye(4)
        m[:3, :3] = quaternion_matrix(rotation)
        m[:3, 3] = np.asarray(translation, dtype=np.float64)
    except KeyError as e:
        raise ValueError(f"missing field {e.args[0]!r}") from None
    except (TypeError, ValueError) as e:
        raise ValueError(str(e)) from None
    if not np.isfinite(m).all():
        raise ValueError(f"translation {translation!r} is not three finite numbers")
    return m


class Tables:
    """The tables of one nuScenes version, by token."""

    def __init__(self, dataroot: str | Path, version: str) -> None:
        self.dataroot = Path(dataroot)
        folder = self.dataroot / version
        self.folder = folder
        self.by_token: dict[str, dict[str, dict[str, Any]]] = {}
        for name in TABLES:
            path = folder / f"{name}.json"
            if not path.is_file():
                raise DataFormatError(path, name, "table not found")
            try:
                rows = json.loads(path.read_text(encoding="utf-8"))
            except (json.JSONDecodeError, UnicodeDecodeError) as e:
                raise DataFormatError(path, name, f"not JSON ({e})") from None
            if not isinstance(rows, list) or not all(
                isinstance(r, dict) and isinstance(r.get("token"), str) for r in rows
            ):
                raise DataFormatError(path, name, "expected a list of records with a token")
            self.by_token[name] = {r["token"]: r for r in rows}
        self.sensor_of_calib = {
            t: self.get("sensor", self.field("calibrated_sensor", c, "sensor_token"),
                        referenced_by=f"calibrated_sensor {t}")
            for t, c in self.by_token["calibrated_sensor"].items()
        }  # fmt: skip
        self.data_of_sample: dict[str, dict[str, dict[str, Any]]] = {}
        for sd in self.by_token["sample_data"].values():
            if sd.get("is_key_frame"):
                calib = self.field("sample_data", sd, "calibrated_sensor_token")
                if calib not in self.sensor_of_calib:
                    self._missing("calibrated_sensor", calib, f"sample_data {sd['token']}")
                channel = self.sensor_of_calib[calib]["channel"]
                sample = self.field("sample_data", sd, "sample_token")
                self.data_of_sample.setdefault(sample, {})[channel] = sd

    def _missing(self, table: str, token: str, referenced_by: str) -> None:
        raise DataFormatError(
            self.folder / f"{table}.json", table, f"no row {token!r} (named by {referenced_by})"
        )

    def get(self, table: str, token: str, *, referenced_by: str) -> dict[str, Any]:
        """The row of ``table`` with ``token``; a DataFormatError naming the table, the
        token and the record that refers to it when there is none."""
        row = self.by_token[table].get(token)
        if row is None:
            self._missing(table, token, referenced_by)
        assert row is not None
        return row

    def field(self, table: str, record: dict[str, Any], name: str) -> Any:
        """``record[name]``, or a DataFormatError naming the table, record and field."""
        if name not in record:
            raise DataFormatError(
                self.folder / f"{table}.json", f"{table} {record.get('token')!r}.{name}", "missing"
            )
        return record[name]

    def pose_of(self, table: str, record: dict[str, Any]) -> np.ndarray:
        """4×4 of an ego_pose / calibrated_sensor row; bad rotations are named."""
        try:
            return pose(record)
        except ValueError as e:
            raise DataFormatError(
                self.folder / f"{table}.json", f"{table} {record.get('token')!r}", str(e)
            ) from None

    def sensor_poses(self, sd: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """(sensor → ego, ego → global) 4×4 of one sample_data record."""
        who = f"sample_data {sd.get('token')!r}"
        calib_token = self.field("sample_data", sd, "calibrated_sensor_token")
        calib = self.get("calibrated_sensor", calib_token, referenced_by=who)
        ego_token = self.field("sample_data", sd, "ego_pose_token")
        ego = self.get("ego_pose", ego_token, referenced_by=who)
        return self.pose_of("calibrated_sensor", calib), self.pose_of("ego_pose", ego)

    def to_global(self, sd: dict[str, Any]) -> np.ndarray:
        """4×4 sensor → global of one sample_data record."""
        to_ego, ego_to_global = self.sensor_poses(sd)
        out: np.ndarray = ego_to_global @ to_ego
        return out


def official_split(name: str) -> list[str]:
    """Scene names of an official nuScenes split (``train``, ``val``, ``test``,
    ``mini_train``, ``mini_val``, ``train_detect``, ``train_track``): nuscenes-devkit's
    lists, shipped with coocc (``nuscenes_splits.json``, from devkit 1.2.0's
    ``utils/splits.py``, Apache-2.0), so no devkit is needed. ValueError for a name that
    is not a split."""
    doc = json.loads(resources.files("coocc.data").joinpath("nuscenes_splits.json").read_text())
    splits: dict[str, list[str]] = doc["splits"]
    if name not in splits:
        raise ValueError(f"unknown split {name!r}; choose from {sorted(splits)}")
    return list(splits[name])


def build_index(
    dataroot: str | Path,
    version: str,
    *,
    gt_layout: str = "surroundocc",
    occ_root: str = "gts",
    scenes: Iterable[str] | None = None,
    split: str = "all",
    sweeps: int = 10,
    require_gt: bool = True,
) -> SampleIndex:
    """The index of every key frame of ``scenes`` (scene names; None = all). With
    ``require_gt=False`` (a split without GT) a sample whose GT file is not under
    ``dataroot`` has none."""
    if gt_layout not in GT_LAYOUTS:
        raise ValueError(f"argument 'gt_layout': choose one of {GT_LAYOUTS}, got {gt_layout!r}")
    t = Tables(dataroot, version)
    wanted = None if scenes is None else set(scenes)
    infos = []
    for scene in sorted(t.by_token["scene"].values(), key=lambda s: s["name"]):
        if wanted is not None and scene["name"] not in wanted:
            continue
        token = t.field("scene", scene, "first_sample_token")
        referenced_by = f"scene {scene['token']!r}.first_sample_token"
        while token:
            sample = t.get("sample", token, referenced_by=referenced_by)
            info = _sample_info(t, scene, sample, gt_layout, occ_root, sweeps)
            if not require_gt and info.occ_path and not (t.dataroot / info.occ_path).is_file():
                info = dataclasses.replace(info, occ_path=None)
            infos.append(info)
            token = t.field("sample", sample, "next")
            referenced_by = f"sample {sample['token']!r}.next"
    if wanted is not None:
        missing = wanted - {s["name"] for s in t.by_token["scene"].values()}
        if missing:
            raise ValueError(f"argument 'scenes': not in {version}: {sorted(missing)[:5]}")
    return SampleIndex(gt_layout, split, infos)


def _sample_info(
    t: Tables,
    scene: dict[str, Any],
    sample: dict[str, Any],
    gt_layout: str,
    occ_root: str,
    n_sweeps: int,
) -> SampleInfo:
    data = t.data_of_sample.get(sample["token"], {})
    if "LIDAR_TOP" not in data:
        raise DataFormatError(t.dataroot, f"sample {sample['token']}", "no LIDAR_TOP key frame")
    lidar = data["LIDAR_TOP"]
    lidar_to_global = t.to_global(lidar)
    global_to_lidar = np.linalg.inv(lidar_to_global)
    sweeps = []
    prev, k = lidar["prev"], 0
    while prev and k < n_sweeps - 1:
        sd = t.get("sample_data", prev, referenced_by="a sweep's prev")
        transform = global_to_lidar @ t.to_global(sd)
        dt = (sd["timestamp"] - lidar["timestamp"]) / 1e6
        sweeps.append(SweepInfo(sd["filename"], transform.tolist(), float(dt)))
        prev, k = sd["prev"], k + 1
    cams = {}
    for channel, sd in sorted(data.items()):
        if not channel.startswith("CAM"):
            continue
        calib = t.get(
            "calibrated_sensor", sd["calibrated_sensor_token"], referenced_by=f"{channel} data"
        )
        cam_to_lidar = global_to_lidar @ t.to_global(sd)
        cams[channel] = CameraInfo(
            sd["filename"],
            _intrinsics(t, calib, channel),
            cam_to_lidar.tolist(),
            (int(sd["height"]), int(sd["width"])),
        )
    base = Path(lidar["filename"]).name
    if gt_layout == "surroundocc":
        occ_path = f"{occ_root}/samples/{base}.npy"
    elif gt_layout == "occ3d":
        occ_path = f"{occ_root}/{scene['name']}/{sample['token']}/labels.npz"
    else:
        occ_path = f"{occ_root}/scene_{scene['token']}/occupancy/{lidar['token']}.npy"
    lidar_to_ego, ego_to_global = t.sensor_poses(lidar)
    return SampleInfo(
        sample["token"],
        scene["name"],
        int(sample["timestamp"]),
        lidar["filename"],
        sweeps,
        cams,
        occ_path,
        lidar_to_ego.tolist(),
        ego_to_global.tolist(),
    )


def _intrinsics(t: Tables, calib: dict[str, Any], channel: str) -> list[list[float]]:
    """The 3×3 camera matrix of a calibrated_sensor row, finite and invertible."""
    raw = t.field("calibrated_sensor", calib, "camera_intrinsic")
    try:
        k = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError):
        k = np.zeros(0)
    if k.shape != (3, 3) or not np.isfinite(k).all() or abs(np.linalg.det(k)) < 1e-9:
        raise DataFormatError(
            t.folder / "calibrated_sensor.json",
            f"calibrated_sensor {calib['token']!r}.camera_intrinsic ({channel})",
            f"expected a finite, invertible 3x3 matrix, got {raw!r}"[:300],
        )
    out: list[list[float]] = k.tolist()
    return out
