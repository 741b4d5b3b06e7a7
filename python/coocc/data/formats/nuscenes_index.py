"""coocc's own sample index for nuScenes-layout datasets: JSON, versioned, no code runs
on load (the field's ``.pkl`` infos unpickle arbitrary objects; importing them is a
separate, explicit step).

Per sample: the LiDAR file (float32 × 5) and its sweeps with their sweep → LiDAR
transforms and time offsets, per camera the image path, intrinsics and camera → LiDAR
transform, the occupancy GT path with its layout, and (version 2) the LiDAR → ego and ego
→ global poses: Occ3D's GT lives in the ego frame, and RayIoU casts from the LiDAR
positions of a scene's other frames. Paths are relative to the index and stay inside its
folder (:mod:`coocc.data.paths`).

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
from coocc.data.formats.files import read_bytes, write_atomic
from coocc.data.paths import leads_out

FORMAT = "coocc-nuscenes-index"
VERSION = 2
READABLE_VERSIONS = (1, 2)  # version 1 has no poses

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
    lidar_to_ego: list[list[float]] | None = None  # 4×4; None in a version-1 index
    ego_to_global: list[list[float]] | None = None  # 4×4; None in a version-1 index


@dataclass(frozen=True)
class SampleIndex:
    gt_layout: str  # "surroundocc" | "nuscenes-occupancy" | "occ3d"
    split: str
    samples: list[SampleInfo]


def save_index(path: str | Path, index: SampleIndex) -> None:
    """Writes the index atomically, after checking it as :func:`load_index` will (a
    converter's mistake is an error naming the field, never a file that cannot load)."""
    doc = {"format": FORMAT, "version": VERSION, **asdict(index)}
    text = json.dumps(doc, indent=1)
    parse_index(Path(path), text)
    write_atomic(path, text.encode())


GT_LAYOUTS = ("surroundocc", "nuscenes-occupancy", "occ3d")
# nuScenes trainval's 34 k samples with 10 sweeps each take a few hundred MB.
MAX_INDEX_BYTES = 4 << 30

# Tolerances of the calibration checks: a bottom row within _ROW_TOL of (0, 0, 0, 1) is
# numerical noise of a matrix product and is snapped to it (the ray kernels want it
# exact); a rotation block must be orthonormal to _ROTATION_TOL (float32 round trips stay
# far below it, a scaled or sheared matrix far above).
_ROW_TOL = 1e-9
_ROTATION_TOL = 1e-4


class _NonFinite:
    """What the JSON parser returns for ``NaN``, ``Infinity`` and ``-Infinity`` (Python's
    json accepts them; the JSON standard does not). No check accepts it as a number, so
    the error names the field that holds it."""

    def __init__(self, name: str) -> None:
        self.name = name

    def __repr__(self) -> str:
        return self.name


def _shown(value: Any) -> str:
    """A value for an error message: what it is, at most 80 characters."""
    if isinstance(value, _NonFinite):
        return f"{value.name} (not a finite number)"
    text = repr(value)
    if len(text) > 80:
        text = text[:77] + "..."
    if isinstance(value, str):
        return f"the string {text}"
    if value is None:
        return "null"
    if isinstance(value, bool):
        return f"the boolean {'true' if value else 'false'}"
    if isinstance(value, (list, dict)):
        return f"{'a list' if isinstance(value, list) else 'an object'} {text}"
    return text


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _get(path: Path, where: str, obj: dict[str, Any], key: str) -> Any:
    if key not in obj:
        raise DataFormatError(path, f"{where}.{key}", "missing")
    return obj[key]


def _object(path: Path, where: str, value: Any) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise DataFormatError(path, where, f"expected an object, got {_shown(value)}")
    return value


def _list(path: Path, where: str, value: Any) -> list[Any]:
    if not isinstance(value, list):
        raise DataFormatError(path, where, f"expected a list, got {_shown(value)}")
    return value


def _string(path: Path, where: str, value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise DataFormatError(path, where, f"expected a non-empty string, got {_shown(value)}")
    return value


def _int(path: Path, where: str, value: Any, what: str = "an integer") -> int:
    if not isinstance(value, int) or isinstance(value, bool):
        raise DataFormatError(path, where, f"expected {what}, got {_shown(value)}")
    return value


def _number(path: Path, where: str, value: Any) -> float:
    """A finite JSON number (an int or a float; never a string, a boolean or NaN)."""
    if not _is_number(value):
        raise DataFormatError(path, where, f"expected a number, got {_shown(value)}")
    try:
        out = float(value)
    except OverflowError:  # an int beyond the float range
        raise DataFormatError(path, where, f"{_shown(value)} is too large for a number") from None
    if not np.isfinite(out):
        raise DataFormatError(path, where, f"{_shown(value)} is not a finite number")
    return out


def _numbers(path: Path, where: str, value: Any, shape: tuple[int, int]) -> np.ndarray:
    """A nested list of ``shape`` finite JSON numbers, entry by entry (``np.asarray``
    would turn the string "1.0" into 1.0 and NaN into nan)."""
    rows, cols = shape
    wrong = f"expected a {rows}x{cols} matrix (a list of {rows} lists of {cols} numbers)"
    if not isinstance(value, list) or len(value) != rows:
        raise DataFormatError(path, where, f"{wrong}, got {_shown(value)}")
    out = np.empty(shape, np.float64)
    for r, row in enumerate(value):
        if not isinstance(row, list) or len(row) != cols:
            raise DataFormatError(path, f"{where}[{r}]", f"{wrong}, got {_shown(row)}")
        for c, entry in enumerate(row):
            out[r, c] = _number(path, f"{where}[{r}][{c}]", entry)
    return out


def rigid_problem(m: np.ndarray) -> tuple[str, str] | None:
    """What keeps the finite 4×4 ``m`` from being a rigid transform (rotation block
    orthonormal with det +1, bottom row (0, 0, 0, 1)): the sub-field (``"[3]"`` or ``""``)
    and the problem, or None when it is one."""
    bottom = m[3]
    if np.abs(bottom - (0.0, 0.0, 0.0, 1.0)).max() > _ROW_TOL:
        return "[3]", f"the bottom row must be [0, 0, 0, 1], got {bottom.tolist()}"
    r = m[:3, :3]
    error = float(np.abs(r.T @ r - np.eye(3)).max())
    if error > _ROTATION_TOL or np.linalg.det(r) < 0:
        problem = (
            f"max |R^T R - I| = {error:.3g}" if error > _ROTATION_TOL else "det(R) < 0, a mirror"
        )
        return "", f"the upper-left 3x3 is not a rotation ({problem}); the transform must be rigid"
    return None


def _rigid(path: Path, where: str, value: Any) -> list[list[float]]:
    """A 4x4 rigid transform (:func:`rigid_problem`), its bottom row snapped to
    (0, 0, 0, 1) (the ray kernels want it exact)."""
    m = _numbers(path, where, value, (4, 4))
    problem = rigid_problem(m)
    if problem is not None:
        raise DataFormatError(path, f"{where}{problem[0]}", problem[1])
    m[3] = (0.0, 0.0, 0.0, 1.0)
    out: list[list[float]] = m.tolist()
    return out


def _intrinsics(
    path: Path, where: str, value: Any, image_size: tuple[int, int]
) -> list[list[float]]:
    """A finite, invertible pinhole camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]
    with fx, fy > 0 and the principal point inside the (H, W) image."""
    k = _numbers(path, where, value, (3, 3))
    form = "a camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0"
    if k[1, 0] != 0 or np.abs(k[2] - (0.0, 0.0, 1.0)).max() > _ROW_TOL:
        raise DataFormatError(path, where, f"expected {form}, got {k.tolist()}")
    if not (k[0, 0] > 0 and k[1, 1] > 0):
        raise DataFormatError(path, where, f"expected {form}; fx = {k[0, 0]:g}, fy = {k[1, 1]:g}")
    k[2] = (0.0, 0.0, 1.0)
    h, w = image_size
    cx, cy = float(k[0, 2]), float(k[1, 2])
    if not (0 <= cx <= w and 0 <= cy <= h):
        raise DataFormatError(
            path,
            where,
            f"principal point (cx, cy) = ({cx:g}, {cy:g}) lies outside the image of "
            f"image_size (H, W) = ({h}, {w}): intrinsics of another resolution?",
        )
    out: list[list[float]] = k.tolist()
    return out


def _image_size(path: Path, where: str, value: Any) -> tuple[int, int]:
    if (
        not isinstance(value, list)
        or len(value) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in value)
    ):
        raise DataFormatError(
            path, where, f"expected (H, W), two positive integers, got {_shown(value)}"
        )
    return int(value[0]), int(value[1])


def _token(path: Path, where: str, value: Any) -> str:
    if not isinstance(value, str):
        raise DataFormatError(path, f"{where}.token", f"expected a string, got {_shown(value)}")
    if not is_safe_name(value):
        shown = repr(value) if len(value) <= 80 else _shown(value)
        raise DataFormatError(
            path,
            f"{where}.token",
            f"{shown} is not a safe file name ({SAFE_NAME_RULE}); outputs are named after it",
        )
    return value


def _relative(path: Path, where: str, value: Any) -> str:
    """A path relative to the index's folder that stays inside it (by its text; the
    dataset checks where it resolves before opening it)."""
    text = _string(path, where, value)
    if leads_out(text):
        raise DataFormatError(
            path, where, "leads outside the index's folder (absolute, a drive, or '..')"
        )
    return text


def _occ_path(path: Path, where: str, value: Any) -> str | None:
    if value is None:
        return None
    if not (isinstance(value, str) and value):
        raise DataFormatError(
            path, f"{where}.occ_path", f"expected a path or null, got {_shown(value)}"
        )
    return _relative(path, f"{where}.occ_path", value)


def _camera(path: Path, where: str, value: Any) -> CameraInfo:
    c = _object(path, where, value)
    image_size = _image_size(path, f"{where}.image_size", _get(path, where, c, "image_size"))
    return CameraInfo(
        _relative(path, f"{where}.path", _get(path, where, c, "path")),
        _intrinsics(path, f"{where}.intrinsics", _get(path, where, c, "intrinsics"), image_size),
        _rigid(path, f"{where}.cam_to_lidar", _get(path, where, c, "cam_to_lidar")),
        image_size,
    )


def _sweep(path: Path, where: str, value: Any) -> SweepInfo:
    w = _object(path, where, value)
    time = _number(path, f"{where}.time", _get(path, where, w, "time"))
    if time > 0:
        raise DataFormatError(
            path, f"{where}.time", f"{time:g} s: a sweep precedes its key frame (time <= 0)"
        )
    return SweepInfo(
        _relative(path, f"{where}.path", _get(path, where, w, "path")),
        _rigid(path, f"{where}.sweep_to_lidar", _get(path, where, w, "sweep_to_lidar")),
        time,
    )


def _sample(path: Path, where: str, s: dict[str, Any]) -> SampleInfo:
    token = _token(path, where, _get(path, where, s, "token"))
    cameras = _object(path, f"{where}.cameras", _get(path, where, s, "cameras"))
    if not cameras:
        raise DataFormatError(path, f"{where}.cameras", "no cameras: a sample needs at least one")
    cams = {name: _camera(path, f"{where}.cameras.{name}", c) for name, c in cameras.items()}
    sweeps = _list(path, f"{where}.sweeps", s.get("sweeps", []))
    return SampleInfo(
        token,
        _string(path, f"{where}.scene", _get(path, where, s, "scene")),
        _int(
            path,
            f"{where}.timestamp",
            _get(path, where, s, "timestamp"),
            "an integer (microseconds)",
        ),
        _relative(path, f"{where}.lidar_path", _get(path, where, s, "lidar_path")),
        [_sweep(path, f"{where}.sweeps[{j}]", w) for j, w in enumerate(sweeps)],
        cams,
        _occ_path(path, where, s.get("occ_path")),
        _pose(path, f"{where}.lidar_to_ego", s.get("lidar_to_ego")),
        _pose(path, f"{where}.ego_to_global", s.get("ego_to_global")),
    )


def _pose(path: Path, where: str, value: Any) -> list[list[float]] | None:
    return None if value is None else _rigid(path, where, value)


def _non_finite(name: str) -> _NonFinite:
    return _NonFinite(name)


def load_index(path: str | Path) -> SampleIndex:
    """The index at ``path``, every field checked: types exactly as written by
    :func:`save_index` (a number written as a string, NaN or Infinity are refused, never
    coerced), at least one camera per sample, rigid transforms, pinhole intrinsics, safe
    unique tokens. Every problem is a :class:`DataFormatError` naming the file, the sample
    (``samples[i]``) and the field."""
    p = Path(path)
    raw = read_bytes(p, "index", MAX_INDEX_BYTES)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise DataFormatError(p, "index", f"not UTF-8 text ({e})") from None
    return parse_index(p, text)


def parse_index(p: Path, text: str) -> SampleIndex:
    """The index in ``text`` (the contents of ``p``), checked as :func:`load_index` says."""
    try:
        doc = json.loads(text, parse_constant=_non_finite)
    except json.JSONDecodeError as e:
        raise DataFormatError(p, "index", f"not JSON ({e})") from None
    except RecursionError:
        raise DataFormatError(p, "index", "not JSON (nested too deeply)") from None
    if not isinstance(doc, dict):
        raise DataFormatError(p, "index", f"expected a JSON object, got {type(doc).__name__}")
    if doc.get("format") != FORMAT:
        raise DataFormatError(p, "format", f"expected {FORMAT!r}, got {doc.get('format')!r}")
    if doc.get("version") not in READABLE_VERSIONS or isinstance(doc.get("version"), bool):
        raise DataFormatError(
            p, "version", f"expected one of {list(READABLE_VERSIONS)}, got {doc.get('version')!r}"
        )
    gt_layout = doc.get("gt_layout")
    if gt_layout not in GT_LAYOUTS:
        raise DataFormatError(
            p, "gt_layout", f"expected one of {list(GT_LAYOUTS)}, got {_shown(gt_layout)}"
        )
    split = doc.get("split")
    if not isinstance(split, str):
        raise DataFormatError(p, "split", f"expected a string, got {_shown(split)}")
    if "samples" not in doc:
        raise DataFormatError(p, "samples", "missing")
    entries = _list(p, "samples", doc["samples"])
    if gt_layout == "occ3d" and any(
        isinstance(e, dict) and e.get("lidar_to_ego") is None for e in entries
    ):
        first = next(
            i
            for i, e in enumerate(entries)
            if isinstance(e, dict) and e.get("lidar_to_ego") is None
        )
        raise DataFormatError(
            p, f"samples[{first}].lidar_to_ego", "missing: Occ3D GT is in the ego frame"
        )
    samples = []
    first_of: dict[str, int] = {}  # token → index of the sample that has it
    for i, s in enumerate(entries):
        where = f"samples[{i}]"
        try:
            info = _sample(p, where, _object(p, where, s))
        except DataFormatError:
            raise
        except (TypeError, ValueError, IndexError, AttributeError, OverflowError) as e:
            raise DataFormatError(p, where, f"malformed sample ({e})") from None
        if info.token in first_of:
            raise DataFormatError(
                p,
                f"{where}.token",
                f"duplicate token {info.token!r}, also samples[{first_of[info.token]}].token",
            )
        first_of[info.token] = i
        samples.append(info)
    return SampleIndex(gt_layout, split, samples)
