"""coocc's own sample index for nuScenes-layout datasets: JSON, versioned, no code runs
on load (the field's ``.pkl`` infos unpickle arbitrary objects; importing them is a
separate, explicit step).

Per sample: the LiDAR file (float32 × 5) and its sweeps with their sweep → LiDAR
transforms and time offsets, per camera the image path, intrinsics and camera → LiDAR
transform, and the occupancy GT path with its layout. Paths are relative to the index.

Outputs (predictions, pictures) are named after the sample token, so a token must be a
safe file name (:func:`is_safe_name`) and unique within its index; both are checked on
load.
"""

from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from coocc.data.errors import DataFormatError
from coocc.data.formats._io import write_atomic

FORMAT = "coocc-nuscenes-index"
VERSION = 1

# nuScenes tokens are 32 lowercase hex digits; the synthetic generator writes synth00000010.
# Either way a token names output files, so it must be one plain file name: no separator,
# no leading dot or dash, no "..".
MAX_NAME_LENGTH = 128
_SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
SAFE_NAME_RULE = (
    "letters, digits, '_', '.' and '-', starting with a letter or digit, without '..', "
    f"at most {MAX_NAME_LENGTH} characters"
)


def is_safe_name(name: str) -> bool:
    """Whether ``name`` can be used as one file name inside an output folder as it is."""
    return (
        0 < len(name) <= MAX_NAME_LENGTH
        and _SAFE_NAME.fullmatch(name) is not None
        and ".." not in name
    )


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


def _token(path: Path, where: str, value: Any) -> str:
    if not isinstance(value, str):
        raise DataFormatError(path, f"{where}.token", f"expected a string, got {value!r}")
    if not is_safe_name(value):
        raise DataFormatError(
            path,
            f"{where}.token",
            f"{value!r} is not a safe file name ({SAFE_NAME_RULE}); outputs are named after it",
        )
    return value


def _occ_path(path: Path, where: str, value: Any) -> str | None:
    if value is not None and not isinstance(value, str):
        raise DataFormatError(path, f"{where}.occ_path", f"expected a path or null, got {value!r}")
    return value


def load_index(path: str | Path) -> SampleIndex:
    p = Path(path)
    if not p.is_file():
        raise DataFormatError(p, "index", "file not found")
    try:
        doc = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise DataFormatError(p, "index", f"not JSON ({e})") from None
    except UnicodeDecodeError as e:
        raise DataFormatError(p, "index", f"not UTF-8 text ({e})") from None
    if not isinstance(doc, dict):
        raise DataFormatError(p, "index", f"expected a JSON object, got {type(doc).__name__}")
    if doc.get("format") != FORMAT:
        raise DataFormatError(p, "format", f"expected {FORMAT!r}, got {doc.get('format')!r}")
    if doc.get("version") != VERSION:
        raise DataFormatError(p, "version", f"expected {VERSION}, got {doc.get('version')!r}")
    entries = doc.get("samples", [])
    if not isinstance(entries, list):
        raise DataFormatError(p, "samples", f"expected a list, got {type(entries).__name__}")
    samples = []
    first_of: dict[str, int] = {}  # token → index of the sample that has it
    for i, s in enumerate(entries):
        where = f"samples[{i}]"
        if not isinstance(s, dict):
            raise DataFormatError(p, where, f"expected an object, got {type(s).__name__}")
        try:
            token = _token(p, where, s["token"])
            if token in first_of:
                raise DataFormatError(
                    p,
                    f"{where}.token",
                    f"duplicate token {token!r}, also samples[{first_of[token]}].token",
                )
            first_of[token] = i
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
                    token,
                    str(s["scene"]),
                    int(s["timestamp"]),
                    str(s["lidar_path"]),
                    sweeps,
                    cams,
                    _occ_path(p, where, s.get("occ_path")),
                )
            )
        except KeyError as e:
            raise DataFormatError(p, f"{where}.{e.args[0]}", "missing") from None
        except DataFormatError:
            raise
        except (TypeError, ValueError, IndexError, AttributeError) as e:
            raise DataFormatError(p, where, f"malformed sample ({e})") from None
    return SampleIndex(str(doc.get("gt_layout")), str(doc.get("split")), samples)
