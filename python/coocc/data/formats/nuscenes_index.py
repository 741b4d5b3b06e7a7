"""coocc's own sample index for nuScenes-layout datasets: JSON, versioned, no code runs
on load (the field's ``.pkl`` infos unpickle arbitrary objects; importing them is a
separate, explicit step).

Per sample: the LiDAR file (float32 × 5) and its sweeps with their sweep → LiDAR
transforms and time offsets, per camera the image path, intrinsics and camera → LiDAR
transform, and the occupancy GT path with its layout. Paths are relative to the index.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from coocc.data.errors import DataFormatError
from coocc.data.formats._io import write_atomic

FORMAT = "coocc-nuscenes-index"
VERSION = 1


@dataclass(frozen=True)
class SweepInfo:
    path: str
    sweep_to_lidar: list[list[float]]  # 4×4
    time: float  # seconds relative to the key frame (<= 0)


@dataclass(frozen=True)
class CameraInfo:
    path: str
    intrinsics: list[list[float]]  # 3×3
    cam_to_lidar: list[list[float]]  # 4×4
    image_size: tuple[int, int]  # (H, W)


@dataclass(frozen=True)
class SampleInfo:
    token: str
    scene: str
    timestamp: int  # microseconds
    lidar_path: str
    sweeps: list[SweepInfo] = field(default_factory=list)
    cameras: dict[str, CameraInfo] = field(default_factory=dict)
    occ_path: str | None = None


@dataclass(frozen=True)
class SampleIndex:
    gt_layout: str  # "surroundocc" | "nuscenes-occupancy"
    split: str
    samples: list[SampleInfo]


def save_index(path: str | Path, index: SampleIndex) -> None:
    doc = {"format": FORMAT, "version": VERSION, **asdict(index)}
    write_atomic(path, json.dumps(doc, indent=1).encode())


def _matrix(path: Path, where: str, value: Any, shape: tuple[int, int]) -> list[list[float]]:
    m = np.asarray(value, dtype=np.float64)
    if m.shape != shape:
        raise DataFormatError(path, where, f"expected a {shape} matrix, got shape {m.shape}")
    if not np.isfinite(m).all():
        raise DataFormatError(path, where, "contains NaN or infinite values")
    if abs(np.linalg.det(m[:3, :3])) < 1e-9:
        raise DataFormatError(path, where, "singular matrix")
    out: list[list[float]] = m.tolist()
    return out


def load_index(path: str | Path) -> SampleIndex:
    p = Path(path)
    if not p.is_file():
        raise DataFormatError(p, "index", "file not found")
    try:
        doc = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise DataFormatError(p, "index", f"not JSON ({e})") from None
    if doc.get("format") != FORMAT:
        raise DataFormatError(p, "format", f"expected {FORMAT!r}, got {doc.get('format')!r}")
    if doc.get("version") != VERSION:
        raise DataFormatError(p, "version", f"expected {VERSION}, got {doc.get('version')!r}")
    samples = []
    for i, s in enumerate(doc.get("samples", [])):
        where = f"samples[{i}]"
        try:
            cams = {
                name: CameraInfo(
                    c["path"],
                    _matrix(p, f"{where}.cameras.{name}.intrinsics", c["intrinsics"], (3, 3)),
                    _matrix(p, f"{where}.cameras.{name}.cam_to_lidar", c["cam_to_lidar"], (4, 4)),
                    (int(c["image_size"][0]), int(c["image_size"][1])),
                )
                for name, c in s.get("cameras", {}).items()
            }
            sweeps = [
                SweepInfo(
                    w["path"],
                    _matrix(p, f"{where}.sweeps[{j}]", w["sweep_to_lidar"], (4, 4)),
                    float(w["time"]),
                )
                for j, w in enumerate(s.get("sweeps", []))
            ]
            samples.append(
                SampleInfo(
                    str(s["token"]),
                    str(s["scene"]),
                    int(s["timestamp"]),
                    str(s["lidar_path"]),
                    sweeps,
                    cams,
                    s.get("occ_path"),
                )
            )
        except KeyError as e:
            raise DataFormatError(p, f"{where}.{e.args[0]}", "missing") from None
    return SampleIndex(str(doc.get("gt_layout")), str(doc.get("split")), samples)
