"""The field's nuScenes info pickles → coocc's sample index (docs/design.md §4).

Two layouts are read:

- mmdetection3d ≥ 1.x (``{"metainfo": ..., "data_list": [...]}``): per entry
  ``lidar_points`` (``lidar_path`` a bare file name under ``samples/LIDAR_TOP``,
  ``lidar2ego`` 4×4), ``ego2global`` 4×4, ``images`` per camera (``img_path`` a bare name
  under ``samples/<CAM>``, ``cam2img`` 3×3, ``lidar2cam`` 4×4), ``lidar_sweeps`` (full
  ``lidar_path``, ``lidar_points.lidar2sensor``), timestamps in seconds.
- the older one (mmdetection3d 0.x, SurroundOcc, BEVDet, the Occ3D devkit;
  ``{"infos": [...]}`` or a bare list): ``lidar_path``, ``sweeps`` and ``cams`` with
  ``data_path`` and ``sensor2lidar_rotation`` / ``_translation``, ``cam_intrinsic``,
  ``lidar2ego_*`` / ``ego2global_*`` as (w, x, y, z) quaternions and translations,
  timestamps in microseconds, ``scene_name`` / ``scene_token`` and ``occ_path`` /
  ``occ_gt_path`` where the codebase adds them.

A pickle can run any code while it loads, so it is read by :class:`InfoUnpickler`, which
builds only plain containers, numbers, strings and numpy arrays and scalars: anything else
is refused by name before it is created. Paths are rewritten relative to the dataset root
(Windows separators, ``./data/nuscenes/`` prefixes and absolute paths of another machine
included) and checked to exist; the missing ones are counted in one message.
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Callable
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
from PIL import Image

from coocc.data.errors import DataFormatError
from coocc.data.formats.nuscenes_index import (
    GT_LAYOUTS,
    CameraInfo,
    SampleIndex,
    SampleInfo,
    SweepInfo,
)
from coocc.data.nuscenes_tables import pose

try:  # numpy ≥ 2 keeps these under numpy._core; numpy 1.x under numpy.core
    from numpy._core import multiarray as _multiarray
    from numpy._core import numeric as _numeric
except ImportError:  # pragma: no cover - numpy 1.x
    from numpy.core import multiarray as _multiarray  # type: ignore[no-redef]
    from numpy.core import numeric as _numeric  # type: ignore[no-redef]

import codecs

_ALLOWED: dict[tuple[str, str], Callable[..., Any] | type] = {}
for _package in ("numpy.core", "numpy._core"):  # written by numpy 1.x and 2.x
    _ALLOWED[(f"{_package}.multiarray", "_reconstruct")] = _multiarray._reconstruct
    _ALLOWED[(f"{_package}.multiarray", "scalar")] = _multiarray.scalar
    _ALLOWED[(f"{_package}.numeric", "_frombuffer")] = _numeric._frombuffer  # type: ignore[attr-defined]
_ALLOWED.update(
    {
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): np.dtype,
        ("_codecs", "encode"): codecs.encode,  # protocol 2 stores bytes this way
        ("builtins", "bytes"): bytes,
        ("builtins", "bytearray"): bytearray,
        ("builtins", "set"): set,
        ("builtins", "frozenset"): frozenset,
        ("builtins", "complex"): complex,
        ("collections", "OrderedDict"): dict,
    }
)


class RefusedGlobal(pickle.UnpicklingError):
    """A pickle names a class or function an info file has no use for."""


class InfoUnpickler(pickle.Unpickler):
    """Unpickles plain containers, numbers, strings and numpy arrays and scalars only."""

    def find_class(self, module: str, name: str) -> Any:
        found = _ALLOWED.get((module, name))
        if found is None:
            raise RefusedGlobal(
                f"refused {module}.{name}: an info pickle holds plain containers and numpy "
                "arrays only, and loading anything else could run code"
            )
        return found


def load_infos(path: str | Path) -> Any:
    """The object in an info pickle, built by :class:`InfoUnpickler`."""
    p = Path(path)
    if not p.is_file():
        raise DataFormatError(p, "infos", "file not found")
    try:
        with p.open("rb") as f:
            return InfoUnpickler(f).load()
    except RefusedGlobal as e:
        raise DataFormatError(p, "infos", str(e)) from None
    except (
        pickle.UnpicklingError,
        EOFError,
        ValueError,
        TypeError,
        AttributeError,
        IndexError,
        KeyError,
    ) as e:
        raise DataFormatError(
            p, "infos", f"not a readable pickle ({type(e).__name__}: {e})"
        ) from None


_PREFIX_DIRS = ("samples", "sweeps")


def relative_path(raw: str, dataroot: Path) -> str:
    """A path of an info file, relative to ``dataroot``: separators made '/', a path under
    the root (as written on this machine) made relative, a leading ``./`` and the field's
    ``data/nuscenes/`` prefix dropped; an absolute path of another machine is cut before
    its ``samples/`` or ``sweeps/`` folder."""
    text = raw.replace("\\", "/")
    root = dataroot.resolve().as_posix().rstrip("/") + "/"
    if text.startswith(root):
        return text[len(root) :]
    parts = list(PurePosixPath(text).parts)
    while parts and parts[0] in (".", "/"):
        parts.pop(0)
    if len(parts) > 1 and parts[:2] == ["data", "nuscenes"]:
        parts = parts[2:]
    if parts and (text.startswith("/") or (len(parts[0]) == 2 and parts[0].endswith(":"))):
        cut = next((i for i, p in enumerate(parts) if p in _PREFIX_DIRS), None)
        if cut is not None:
            parts = parts[cut:]
    return "/".join(parts)


def _matrix(value: Any, shape: tuple[int, int], where: str) -> np.ndarray:
    m = np.asarray(value, dtype=np.float64)
    if m.shape != shape or not np.isfinite(m).all():
        raise ValueError(f"{where}: expected a finite {shape[0]}x{shape[1]} matrix")
    return m


def _rigid_from(rotation: Any, translation: Any, where: str) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = _matrix(rotation, (3, 3), f"{where} rotation")
    m[:3, 3] = np.asarray(translation, np.float64).reshape(3)
    return m


def _quaternion_pose(info: dict[str, Any], name: str) -> np.ndarray:
    return pose({"rotation": info[f"{name}_rotation"], "translation": info[f"{name}_translation"]})


class _Paths:
    """Rewrites and checks the paths of one conversion; the missing ones are collected."""

    def __init__(self, dataroot: Path) -> None:
        self.dataroot = dataroot
        self.missing: list[str] = []
        self.count = 0

    def __call__(self, raw: Any, where: str) -> str:
        if not isinstance(raw, str) or not raw:
            raise ValueError(f"{where}: expected a path, got {raw!r}")
        rel = relative_path(raw, self.dataroot)
        self.count += 1
        if not (self.dataroot / rel).is_file():
            self.missing.append(rel)
        return rel

    def image_size(self, rel: str, default: tuple[int, int]) -> tuple[int, int]:
        path = self.dataroot / rel
        if not path.is_file():
            return default
        try:
            with Image.open(path) as img:  # reads the header only
                w, h = img.size
        except OSError as e:
            raise DataFormatError(path, "image", f"unreadable ({e})") from None
        return int(h), int(w)


NUSCENES_IMAGE = (900, 1600)  # (H, W), when the image is not there to ask


def _old_info(
    r: dict[str, Any], i: int, paths: _Paths, occ: Callable[..., str | None]
) -> SampleInfo:
    where = f"infos[{i}]"
    t0 = int(r["timestamp"])
    sweeps = []
    for j, s in enumerate(r.get("sweeps", [])):
        w = f"{where}.sweeps[{j}]"
        m = _rigid_from(s["sensor2lidar_rotation"], s["sensor2lidar_translation"], w)
        sweeps.append(
            SweepInfo(
                paths(s["data_path"], f"{w}.data_path"),
                m.tolist(),
                (int(s["timestamp"]) - t0) / 1e6,
            )
        )
    cams = {}
    for name, c in r.get("cams", {}).items():
        w = f"{where}.cams.{name}"
        m = _rigid_from(c["sensor2lidar_rotation"], c["sensor2lidar_translation"], w)
        rel = paths(c["data_path"], f"{w}.data_path")
        cams[name] = CameraInfo(
            rel, _matrix(c["cam_intrinsic"], (3, 3), f"{w}.cam_intrinsic").tolist(), m.tolist(),
            paths.image_size(rel, NUSCENES_IMAGE),
        )  # fmt: skip
    token = str(r["token"])
    scene = str(r.get("scene_name") or r.get("scene_token") or token)
    lidar = paths(r["lidar_path"], f"{where}.lidar_path")
    raw_occ = r.get("occ_path") or r.get("occ_gt_path")
    lidar_to_ego = _quaternion_pose(r, "lidar2ego") if "lidar2ego_rotation" in r else None
    ego_to_global = _quaternion_pose(r, "ego2global") if "ego2global_rotation" in r else None
    return SampleInfo(
        token, scene, t0, lidar, sweeps, cams, occ(raw_occ, token, scene, lidar, where),
        None if lidar_to_ego is None else lidar_to_ego.tolist(),
        None if ego_to_global is None else ego_to_global.tolist(),
    )  # fmt: skip


def _name(raw: Any) -> str:
    """The file name of a path written on any system (mmdet3d ≥ 1.x keeps bare names)."""
    if not isinstance(raw, str) or not raw:
        raise ValueError(f"expected a path, got {raw!r}")
    return raw.replace("\\", "/").rstrip("/").rsplit("/", 1)[-1]


def _v2_info(
    r: dict[str, Any], i: int, paths: _Paths, occ: Callable[..., str | None]
) -> SampleInfo:
    where = f"data_list[{i}]"
    t0 = float(r["timestamp"])  # seconds
    lp = r["lidar_points"]
    lidar = paths(
        f"samples/LIDAR_TOP/{_name(lp['lidar_path'])}", f"{where}.lidar_points.lidar_path"
    )
    lidar_to_ego = _matrix(lp["lidar2ego"], (4, 4), f"{where}.lidar_points.lidar2ego")
    ego_to_global = _matrix(r["ego2global"], (4, 4), f"{where}.ego2global")
    sweeps = []
    for j, s in enumerate(r.get("lidar_sweeps", [])):
        w = f"{where}.lidar_sweeps[{j}]"
        sp = s["lidar_points"]
        lidar_to_sweep = _matrix(sp["lidar2sensor"], (4, 4), f"{w}.lidar_points.lidar2sensor")
        sweeps.append(
            SweepInfo(
                paths(sp["lidar_path"], f"{w}.lidar_points.lidar_path"),
                np.linalg.inv(lidar_to_sweep).tolist(), float(s["timestamp"]) - t0,
            )
        )  # fmt: skip
    cams = {}
    for name, c in r.get("images", {}).items():
        w = f"{where}.images.{name}"
        rel = paths(f"samples/{name}/{_name(c['img_path'])}", f"{w}.img_path")
        lidar_to_cam = _matrix(c["lidar2cam"], (4, 4), f"{w}.lidar2cam")
        cams[name] = CameraInfo(
            rel, _matrix(c["cam2img"], (3, 3), f"{w}.cam2img").tolist(),
            np.linalg.inv(lidar_to_cam).tolist(), paths.image_size(rel, NUSCENES_IMAGE),
        )  # fmt: skip
    token = str(r["token"])
    scene = str(r.get("scene_name") or r.get("scene_token") or token)
    raw_occ = r.get("occ_path") or r.get("occ_gt_path")
    return SampleInfo(
        token, scene, round(t0 * 1e6), lidar, sweeps, cams,
        occ(raw_occ, token, scene, lidar, where), lidar_to_ego.tolist(), ego_to_global.tolist(),
    )  # fmt: skip


def index_from_infos(
    path: str | Path,
    dataroot: str | Path,
    *,
    gt_layout: str = "surroundocc",
    occ_root: str = "gts",
    split: str = "all",
    index_dir: str | Path | None = None,
    allow_pickle: bool = False,
) -> SampleIndex:
    """The index of an info pickle (either layout) over ``dataroot``.

    The GT path of a sample is its info's ``occ_path`` / ``occ_gt_path`` (rewritten like
    every path; Occ3D's names a folder, ``labels.npz`` is added) or, without one, the
    layout's own place under ``occ_root`` (as :func:`coocc.data.nuscenes_tables.build_index`
    writes it). Paths in the index are relative to ``index_dir`` (default the root), the
    folder the index will be saved in. A DataFormatError names the pickle and entry of a
    malformed info, or counts the files that are not under ``dataroot``. Reading a pickle
    needs ``allow_pickle=True`` (CLI: ``--allow-pickle``), even through the restricted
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
    doc = load_infos(p)
    if isinstance(doc, dict) and "data_list" in doc:
        rows, convert, what = doc["data_list"], _v2_info, "data_list"
    elif isinstance(doc, dict) and "infos" in doc:
        rows, convert, what = doc["infos"], _old_info, "infos"
    elif isinstance(doc, list):
        rows, convert, what = doc, _old_info, "infos"
    else:
        keys = sorted(doc) if isinstance(doc, dict) else type(doc).__name__
        raise DataFormatError(
            p, "infos", f"neither 'data_list' (mmdet3d >= 1.x) nor 'infos': {keys}"
        )
    if not isinstance(rows, list):
        raise DataFormatError(p, what, f"expected a list, got {type(rows).__name__}")
    paths = _Paths(root)

    def occ(raw: Any, token: str, scene: str, lidar: str, where: str) -> str | None:
        if raw:
            rel = relative_path(str(raw), root)
            if gt_layout == "occ3d" and not rel.endswith(".npz"):
                rel = f"{rel.rstrip('/')}/labels.npz"
        elif gt_layout == "occ3d":
            rel = f"{occ_root}/{scene}/{token}/labels.npz"
        elif gt_layout == "surroundocc":
            rel = f"{occ_root}/samples/{Path(lidar).name}.npy"
        else:
            return None  # nuScenes-Occupancy names its files by the LiDAR token: not in infos
        return paths(rel, f"{where}.occ_path")

    infos = []
    for i, r in enumerate(rows):
        try:
            if not isinstance(r, dict):
                raise ValueError(f"expected a dict, got {type(r).__name__}")
            infos.append(convert(r, i, paths, occ))
        except KeyError as e:
            raise DataFormatError(p, f"{what}[{i}].{e.args[0]}", "missing") from None
        except (ValueError, TypeError) as e:
            raise DataFormatError(p, f"{what}[{i}]", str(e)) from None
    if paths.missing:
        shown = ", ".join(paths.missing[:3])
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
