"""The field's nuScenes info pickles → coocc's sample index (docs/design.md §4).

Two layouts are read:

- mmdetection3d ≥ 1.x (``{"metainfo": ..., "data_list": [...]}``): per entry
  ``lidar_points`` (``lidar_path`` a bare file name under ``samples/LIDAR_TOP``,
  ``lidar2ego`` 4×4), ``ego2global`` 4×4, ``images`` per camera (``img_path`` a bare name
  under ``samples/<CAM>``, ``cam2img`` 3×3, ``lidar2cam`` 4×4), ``lidar_sweeps`` (full
  ``lidar_path``; ``lidar_points.lidar2ego`` and the sweep's ``ego2global``, and in some
  releases also ``lidar_points.lidar2sensor``), timestamps in seconds.
- the older one (mmdetection3d 0.x, SurroundOcc, BEVDet, BEVFormer, the Occ3D devkit;
  ``{"infos": [...]}`` or a bare list): ``lidar_path``, ``sweeps`` and ``cams`` with
  ``data_path`` and ``sensor2lidar_rotation`` / ``_translation``, ``cam_intrinsic``,
  ``lidar2ego_*`` / ``ego2global_*`` as (w, x, y, z) quaternions and translations,
  timestamps in microseconds, ``scene_name`` / ``scene_token`` and ``occ_path`` /
  ``occ_gt_path`` where the codebase adds them.

A sweep's transform to the key frame's LiDAR is composed from the poses where the file
has them (sweep LiDAR → sweep ego → global → key ego → key LiDAR, in float64); a stored
sweep transform (``lidar2sensor``, float32 in mmdet3d's files) is then checked against it,
and used alone only where the poses are absent.

The pickle is read by :func:`coocc.data.safe_pickle.load_restricted` (plain data only,
memory bounded by the file's size). Every path is rewritten relative to the dataset root
(Windows separators, ``./data/nuscenes/`` and other prefixes before the nuScenes folders
``samples/``, ``sweeps/`` and the GT folder, absolute paths of another machine) and must
then resolve, symlinks followed, inside the root: a path that leads out is refused by
name, whether or not its target exists. The missing files are counted in one message.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from coocc.data.errors import DataFormatError, describe
from coocc.data.formats.nuscenes_index import (
    GT_LAYOUTS,
    CameraInfo,
    SampleIndex,
    SampleInfo,
    SweepInfo,
    is_safe_name,
    rigid_problem,
)
from coocc.data.images import image_size
from coocc.data.nuscenes_tables import quaternion_matrix
from coocc.data.paths import inside, leads_out
from coocc.data.safe_pickle import PickleRefused, load_restricted, shown_text

# A stored sweep transform (float32) and the one composed from the poses (float64) agree
# to float32 precision on a real file; a wrong one is off by centimetres to metres.
_SWEEP_AGREEMENT = 1e-3
_MAX_PATH = 4096


class _EntryError(ValueError):
    """A malformed value of one info entry: ``where`` (e.g. ``cams.CAM_FRONT.data_path``,
    relative to the entry) and what is wrong, shown by type and size, never by value."""

    def __init__(self, where: str, problem: str) -> None:
        super().__init__(problem)
        self.where = where


def load_infos(path: str | Path) -> Any:
    """The plain data in an info pickle, read by the restricted unpickler."""
    p = Path(path)
    if not p.is_file():
        raise DataFormatError(p, "infos", "file not found")
    try:
        return load_restricted(p)
    except PickleRefused as e:
        raise DataFormatError(p, "infos", f"not a readable info pickle: {e}") from None


def _get(record: Any, key: str, where: str) -> Any:
    if not isinstance(record, dict):
        raise _EntryError(where, f"expected a dict, got {describe(record)}")
    if key not in record:
        raise _EntryError(f"{where}.{key}" if where else key, "missing")
    return record[key]


def _text(value: Any, where: str) -> str:
    if not isinstance(value, str) or not value:  # np.str_ is a str
        raise _EntryError(where, f"expected non-empty text, got {describe(value)}")
    return str(value)


def _path_text(value: Any, where: str) -> str:
    text = _text(value, where)
    if len(text) > _MAX_PATH or any(c in text for c in "\0\n\r"):
        raise _EntryError(where, f"not a usable path ({describe(value)}, or control characters)")
    return text


def _number(value: Any, where: str) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(
        value, (int, float, np.integer, np.floating)
    ):
        raise _EntryError(where, f"expected a number, got {describe(value)}")
    try:
        out = float(value)
    except OverflowError:
        raise _EntryError(where, "a number beyond the float range") from None
    if not np.isfinite(out):
        raise _EntryError(where, "not a finite number")
    return out


def _timestamp(value: Any, where: str, per_second: float) -> int | float:
    """A timestamp in 1/``per_second`` seconds since 1970, checked to be plausible; an
    integer stays one (differences of microseconds are then exact)."""
    seconds = _number(value, where) / per_second
    if not 0 <= seconds < 1e10:  # nuScenes: 2018; anything past year 2286 is not a time
        raise _EntryError(where, f"{seconds:.6g} s is not a plausible timestamp")
    if isinstance(value, (int, np.integer)):
        return int(value)
    return float(value)


def _array(value: Any, shape: tuple[int, ...], where: str) -> np.ndarray:
    """A finite float64 array of ``shape`` from a nested list or a numeric array (never
    from text, which numpy would parse)."""
    if isinstance(value, np.ndarray):
        raw = value
    elif isinstance(value, (list, tuple)):
        try:
            raw = np.asarray(value)
        except ValueError:
            raise _EntryError(
                where, f"expected a {shape} array of numbers, got a ragged list"
            ) from None
    else:
        raise _EntryError(where, f"expected a {shape} array of numbers, got {describe(value)}")
    if raw.dtype.kind not in "iuf" or raw.shape != shape:
        raise _EntryError(where, f"expected a {shape} array of numbers, got {describe(raw)}")
    out = raw.astype(np.float64)
    if not np.isfinite(out).all():
        raise _EntryError(where, "holds a value that is not finite")
    return out


def _rigid(value: Any, where: str) -> np.ndarray:
    """A rigid 4×4 (the index's rule, :func:`rigid_problem`), bottom row snapped."""
    m = _array(value, (4, 4), where)
    problem = rigid_problem(m)
    if problem is not None:
        raise _EntryError(f"{where}{problem[0]}", problem[1])
    m[3] = (0.0, 0.0, 0.0, 1.0)
    return m


def _rigid_from(record: Any, name: str, where: str) -> np.ndarray:
    """The 4×4 of ``record``'s ``{name}_rotation`` (3×3) and ``{name}_translation``."""
    m = np.eye(4)
    m[:3, :3] = _array(_get(record, f"{name}_rotation", where), (3, 3),
                       f"{where}.{name}_rotation")  # fmt: skip
    m[:3, 3] = _array(_get(record, f"{name}_translation", where), (3,),
                      f"{where}.{name}_translation")  # fmt: skip
    return _rigid(m, f"{where}.{name}_rotation")


def _quaternion_pose(record: dict[str, Any], name: str, where: str) -> np.ndarray:
    m = np.eye(4)
    rotation = _array(_get(record, f"{name}_rotation", where), (4,), f"{name}_rotation")
    try:
        m[:3, :3] = quaternion_matrix(rotation)
    except ValueError as e:
        raise _EntryError(f"{name}_rotation", str(e)) from None
    m[:3, 3] = _array(_get(record, f"{name}_translation", where), (3,), f"{name}_translation")
    return m


def _camera_name(name: Any, where: str) -> str:
    if not isinstance(name, str) or not is_safe_name(name):
        raise _EntryError(where, f"a camera name must be a plain folder name, got {describe(name)}")
    return str(name)


def _file_name(raw: Any, where: str) -> str:
    """The file name of a path written on any system (mmdet3d ≥ 1.x keeps bare names)."""
    name = _path_text(raw, where).replace("\\", "/").rstrip("/").rsplit("/", 1)[-1]
    if not is_safe_name(name):
        raise _EntryError(where, "its file name is not a plain file name")
    return name


_ANCHORS = ("samples", "sweeps")


def relative_path(raw: str, dataroot: Path, anchors: tuple[str, ...] = ("gts",)) -> str:
    """A path of an info file, relative to ``dataroot`` (not yet checked to stay inside
    it): separators made '/', a path under the root as this machine resolves it made
    relative, anything before the first nuScenes folder (``samples/``, ``sweeps/``, or
    one of ``anchors``, the GT folder) dropped, and a leading ``./`` and the field's
    ``data/nuscenes/`` prefix dropped from what has none."""
    text = raw.replace("\\", "/")
    root = dataroot.resolve().as_posix().rstrip("/") + "/"
    if text.startswith(root):
        return text[len(root) :]
    parts = list(PurePosixPath(text).parts)
    cut = next((i for i, p in enumerate(parts) if p in (*_ANCHORS, *anchors)), None)
    if cut is not None:
        return "/".join(parts[cut:])
    while parts and parts[0] == ".":
        parts.pop(0)
    if parts[:2] == ["data", "nuscenes"]:
        parts = parts[2:]
    return "/".join(parts)


class _Paths:
    """Rewrites and checks the paths of one conversion; the missing ones are collected
    (a path that leads out of the root is an error at once, and says nothing of its
    target)."""

    def __init__(self, dataroot: Path, anchors: tuple[str, ...], require_existing: bool) -> None:
        self.dataroot = dataroot
        self.real_root = Path(os.path.realpath(dataroot))
        self.anchors = anchors
        self.require_existing = require_existing
        self.missing: list[str] = []
        self.count = 0

    def contained(self, raw: Any, where: str) -> str:
        rel = relative_path(_path_text(raw, where), self.dataroot, self.anchors)
        if leads_out(rel) or not inside(self.real_root, self.dataroot / rel):
            raise _EntryError(
                where, "leads outside --dataroot (after rewriting, symlinks followed): refused"
            )
        return rel

    def __call__(self, raw: Any, where: str) -> str:
        rel = self.contained(raw, where)
        self.count += 1
        if not (self.dataroot / rel).is_file():
            self.missing.append(rel)
        return rel

    def optional(self, raw: Any, where: str) -> str | None:
        """A GT path: with ``require_existing`` like any other, else None where the file
        is not there (a test split has no GT)."""
        if self.require_existing:
            return self(raw, where)
        rel = self.contained(raw, where)
        return rel if (self.dataroot / rel).is_file() else None

    def image_size(self, rel: str, default: tuple[int, int]) -> tuple[int, int]:
        path = self.dataroot / rel
        return image_size(path) if path.is_file() else default


NUSCENES_IMAGE = (900, 1600)  # (H, W), when the image is not there to ask

_Occ = Callable[[Any, str, str, str], "str | None"]


def _scene(r: dict[str, Any], token: str) -> str:
    for key in ("scene_name", "scene_token"):
        if r.get(key):
            return _text(r[key], key)
    return token


def _token(r: dict[str, Any]) -> str:
    token = _text(_get(r, "token", ""), "token")
    if not is_safe_name(token):
        raise _EntryError("token", "not a safe file name (outputs are named after it)")
    return token


def _old_info(r: dict[str, Any], paths: _Paths, occ: _Occ) -> SampleInfo:
    t0 = _timestamp(_get(r, "timestamp", ""), "timestamp", 1e6)
    sweeps = []
    for j, s in enumerate(_list(r.get("sweeps", []), "sweeps")):
        w = f"sweeps[{j}]"
        m = _rigid_from(s, "sensor2lidar", w)
        time = (_timestamp(_get(s, "timestamp", w), f"{w}.timestamp", 1e6) - t0) / 1e6
        sweeps.append(SweepInfo(paths(_get(s, "data_path", w), f"{w}.data_path"), m.tolist(),
                                _sweep_time(time, f"{w}.timestamp")))  # fmt: skip
    cams = {}
    for name, c in _dict(r.get("cams", {}), "cams").items():
        w = f"cams.{_camera_name(name, 'cams')}"
        m = _rigid_from(c, "sensor2lidar", w)
        rel = paths(_get(c, "data_path", w), f"{w}.data_path")
        k = _array(_get(c, "cam_intrinsic", w), (3, 3), f"{w}.cam_intrinsic")
        cams[name] = CameraInfo(rel, k.tolist(), m.tolist(), paths.image_size(rel, NUSCENES_IMAGE))
    token = _token(r)
    scene = _scene(r, token)
    lidar = paths(_get(r, "lidar_path", ""), "lidar_path")
    raw_occ = r.get("occ_path") or r.get("occ_gt_path")
    lidar_to_ego = _quaternion_pose(r, "lidar2ego", "") if "lidar2ego_rotation" in r else None
    ego_to_global = _quaternion_pose(r, "ego2global", "") if "ego2global_rotation" in r else None
    return SampleInfo(
        token, scene, round(t0), lidar, sweeps, cams, occ(raw_occ, token, scene, lidar),
        None if lidar_to_ego is None else lidar_to_ego.tolist(),
        None if ego_to_global is None else ego_to_global.tolist(),
    )  # fmt: skip


def _list(value: Any, where: str) -> list[Any]:
    if not isinstance(value, list):
        raise _EntryError(where, f"expected a list, got {describe(value)}")
    return value


def _dict(value: Any, where: str) -> dict[Any, Any]:
    if not isinstance(value, dict):
        raise _EntryError(where, f"expected a dict, got {describe(value)}")
    return value


def _sweep_time(seconds: float, where: str) -> float:
    if seconds > 0:
        raise _EntryError(where, f"{seconds:g} s after its key frame (a sweep precedes it)")
    return seconds


def _v2_sweep_to_lidar(s: dict[str, Any], w: str, key_lidar_to_global: np.ndarray) -> np.ndarray:
    """Sweep LiDAR → key LiDAR: composed from the sweep's ``lidar2ego`` and
    ``ego2global`` where it has both (and checked against a stored ``lidar2sensor``), else
    the inverse of ``lidar2sensor``."""
    sp = _dict(_get(s, "lidar_points", w), f"{w}.lidar_points")
    stored = None
    if "lidar2sensor" in sp:
        stored = np.linalg.inv(_rigid(sp["lidar2sensor"], f"{w}.lidar_points.lidar2sensor"))
    if "lidar2ego" in sp and "ego2global" in s:
        sweep_to_global = _rigid(s["ego2global"], f"{w}.ego2global") @ _rigid(
            sp["lidar2ego"], f"{w}.lidar_points.lidar2ego"
        )
        composed = np.linalg.inv(key_lidar_to_global) @ sweep_to_global
        if stored is not None and np.abs(stored - composed).max() > _SWEEP_AGREEMENT:
            raise _EntryError(
                f"{w}.lidar_points.lidar2sensor",
                f"differs from the poses' sweep -> key LiDAR transform by up to "
                f"{np.abs(stored - composed).max():.3g} (lidar2ego and ego2global disagree "
                "with it)",
            )
        out: np.ndarray = composed
        return out
    if stored is None:
        raise _EntryError(
            f"{w}.lidar_points",
            "neither lidar2sensor nor lidar2ego with the sweep's ego2global: no transform",
        )
    return stored


def _v2_info(r: dict[str, Any], paths: _Paths, occ: _Occ) -> SampleInfo:
    t0 = _timestamp(_get(r, "timestamp", ""), "timestamp", 1.0)
    lp = _dict(_get(r, "lidar_points", ""), "lidar_points")
    where = "lidar_points.lidar_path"
    lidar = paths(f"samples/LIDAR_TOP/{_file_name(_get(lp, 'lidar_path', 'lidar_points'), where)}",
                  where)  # fmt: skip
    lidar_to_ego = _rigid(_get(lp, "lidar2ego", "lidar_points"), "lidar_points.lidar2ego")
    ego_to_global = _rigid(_get(r, "ego2global", ""), "ego2global")
    key_to_global = ego_to_global @ lidar_to_ego
    sweeps = []
    for j, s in enumerate(_list(r.get("lidar_sweeps", []), "lidar_sweeps")):
        w = f"lidar_sweeps[{j}]"
        sweep_to_lidar = _v2_sweep_to_lidar(s, w, key_to_global)
        sp = s["lidar_points"]
        time = _timestamp(_get(s, "timestamp", w), f"{w}.timestamp", 1.0) - t0
        sweeps.append(
            SweepInfo(
                paths(_get(sp, "lidar_path", f"{w}.lidar_points"), f"{w}.lidar_points.lidar_path"),
                sweep_to_lidar.tolist(), _sweep_time(time, f"{w}.timestamp"),
            )
        )  # fmt: skip
    cams = {}
    for name, c in _dict(r.get("images", {}), "images").items():
        w = f"images.{_camera_name(name, 'images')}"
        rel = paths(f"samples/{name}/{_file_name(_get(c, 'img_path', w), f'{w}.img_path')}",
                    f"{w}.img_path")  # fmt: skip
        lidar_to_cam = _rigid(_get(c, "lidar2cam", w), f"{w}.lidar2cam")
        k = _array(_get(c, "cam2img", w), (3, 3), f"{w}.cam2img")
        cams[name] = CameraInfo(
            rel, k.tolist(), np.linalg.inv(lidar_to_cam).tolist(),
            paths.image_size(rel, NUSCENES_IMAGE),
        )  # fmt: skip
    token = _token(r)
    scene = _scene(r, token)
    raw_occ = r.get("occ_path") or r.get("occ_gt_path")
    return SampleInfo(
        token, scene, round(t0 * 1e6), lidar, sweeps, cams,
        occ(raw_occ, token, scene, lidar), lidar_to_ego.tolist(), ego_to_global.tolist(),
    )  # fmt: skip


def _rows(p: Path, doc: Any) -> tuple[list[Any], Callable[..., SampleInfo], str]:
    if isinstance(doc, dict) and "data_list" in doc:
        rows, convert, what = doc["data_list"], _v2_info, "data_list"
    elif isinstance(doc, dict) and "infos" in doc:
        rows, convert, what = doc["infos"], _old_info, "infos"
    elif isinstance(doc, list):
        rows, convert, what = doc, _old_info, "infos"
    else:
        if isinstance(doc, dict):
            names = [
                shown_text(k, 20) if isinstance(k, str) else describe(k) for k in list(doc)[:5]
            ]
            found = f"a dict with keys {', '.join(names)}{', ...' if len(doc) > 5 else ''}"
        else:
            found = describe(doc)
        raise DataFormatError(
            p, "infos", f"neither 'data_list' (mmdet3d >= 1.x) nor 'infos': {found}"
        )
    if not isinstance(rows, list):
        raise DataFormatError(p, what, f"expected a list, got {describe(rows)}")
    return rows, convert, what


def index_from_infos(
    path: str | Path,
    dataroot: str | Path,
    *,
    gt_layout: str = "surroundocc",
    occ_root: str = "gts",
    split: str = "all",
    index_dir: str | Path | None = None,
    allow_pickle: bool = False,
    require_gt: bool = True,
) -> SampleIndex:
    """The index of an info pickle (either layout) over ``dataroot``.

    The GT path of a sample is its info's ``occ_path`` / ``occ_gt_path`` (rewritten like
    every path; Occ3D's names a folder, ``labels.npz`` is added) or, without one, the
    layout's own place under ``occ_root`` (as :func:`coocc.data.nuscenes_tables.build_index`
    writes it). With ``require_gt=False`` (a test split) a sample whose GT file is not
    there has none (prediction accepts it; training and evaluation name it).

    Paths in the index are relative to ``index_dir`` (default the root), the folder the
    index will be saved in, which must hold the root: an index names files under its own
    folder only. A DataFormatError names the pickle and entry of a malformed info, or
    counts the files that are not under ``dataroot``. Reading a pickle needs
    ``allow_pickle=True`` (CLI: ``--allow-pickle``), even through the restricted
    unpickler: say that you mean to."""
    if not allow_pickle:
        raise ValueError(
            "argument 'allow_pickle': this reads a pickle; pass allow_pickle=True (CLI: "
            "--allow-pickle) for a file you mean to import"
        )
    if gt_layout not in GT_LAYOUTS:
        raise ValueError(f"argument 'gt_layout': choose one of {GT_LAYOUTS}, got {gt_layout!r}")
    p, root = Path(path), Path(dataroot)
    if not root.is_dir():
        raise DataFormatError(root, "dataroot", "directory not found")
    if index_dir is not None and not inside(Path(os.path.realpath(index_dir)), root):
        raise ValueError(
            f"argument 'index_dir': {index_dir} does not hold the dataset root {root}; an "
            "index names files under its own folder only (save it in the root or above)"
        )
    if leads_out(occ_root):
        raise ValueError("argument 'occ_root': a folder inside the dataset root")
    rows, convert, what = _rows(p, load_infos(p))
    anchor = PurePosixPath(occ_root.replace("\\", "/")).parts[:1]
    paths = _Paths(root, ("gts", *anchor), require_gt)

    def occ(raw: Any, token: str, scene: str, lidar: str) -> str | None:
        if raw:
            rel = _path_text(raw, "occ_path")
            if gt_layout == "occ3d" and not rel.endswith(".npz"):
                rel = f"{rel.rstrip('/')}/labels.npz"
        elif gt_layout == "occ3d":
            rel = f"{occ_root}/{scene}/{token}/labels.npz"
        elif gt_layout == "surroundocc":
            rel = f"{occ_root}/samples/{Path(lidar).name}.npy"
        else:
            return None  # nuScenes-Occupancy names its files by the LiDAR token: not in infos
        return paths.optional(rel, "occ_path")

    infos = []
    for i, r in enumerate(rows):
        try:
            infos.append(convert(_dict(r, ""), paths, occ))
        except _EntryError as e:
            field = f"{what}[{i}]" + (f".{e.where}" if e.where else "")
            raise DataFormatError(p, field, str(e)) from None
    if paths.missing:
        shown = ", ".join(shown_text(m, 80) for m in paths.missing[:3])
        raise DataFormatError(
            p, "paths", f"{len(paths.missing)} of the {paths.count} files it names are not under "
            f"{root} (after rewriting to it), e.g. {shown}",
        )  # fmt: skip
    if index_dir is not None:
        infos = [_moved(s, root, Path(index_dir)) for s in infos]
    return SampleIndex(gt_layout, split, infos)


def _moved(s: SampleInfo, root: Path, index_dir: Path) -> SampleInfo:
    """``s`` with its paths relative to ``index_dir`` instead of ``root``."""

    def rel(path: str) -> str:
        return Path(os.path.relpath(root.resolve() / path, index_dir.resolve())).as_posix()

    return SampleInfo(
        s.token, s.scene, s.timestamp, rel(s.lidar_path),
        [SweepInfo(rel(w.path), w.sweep_to_lidar, w.time) for w in s.sweeps],
        {n: CameraInfo(rel(c.path), c.intrinsics, c.cam_to_lidar, c.image_size)
         for n, c in s.cameras.items()},
        None if s.occ_path is None else rel(s.occ_path), s.lidar_to_ego, s.ego_to_global,
    )  # fmt: skip
