"""Inference from a checkpoint: load the model a run saved, predict a split, write the
predictions in the SurroundOcc ``.npy`` layout (``[x, y, z, label]`` rows of the occupied
voxels) and as dense (X, Y, Z) uint8 arrays (:func:`write_prediction`), or in the
SemanticKITTI SSC benchmark's submission layout (:func:`write_semantickitti_prediction`).

Every output file is named after its sample and is checked to stay inside the output
folder (:func:`output_path`), whatever the dataset's files say."""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from coocc.config import CoOccConfig, load_config
from coocc.data.batch import Batch, Sample, collate, to_device
from coocc.data.build import Dataset
from coocc.data.errors import DataFormatError
from coocc.data.formats import occ3d
from coocc.data.formats import occupancy as occ
from coocc.data.formats import semantickitti as kitti
from coocc.data.formats.files import read_npy, save_npy_atomic
from coocc.data.formats.nuscenes_index import SAFE_NAME_RULE, is_safe_name
from coocc.models.coocc import CoOcc, Outputs
from coocc.training import checkpoint as ckpt


def load_model(
    path: str | Path, *, config: str | None = None, device: torch.device | str = "cpu"
) -> tuple[CoOccConfig, CoOcc]:
    """The model of a checkpoint, in eval mode. The configuration is the one saved in the
    checkpoint unless ``config`` names another (a preset or file; shapes must match)."""
    state = ckpt.load(path)
    if config is None:
        if not isinstance(state.get("config"), str):
            raise ckpt.CheckpointError(f"{path}: no saved config; pass --config")
        cfg = CoOccConfig.model_validate(json.loads(state["config"]))
    else:
        cfg = load_config(config)
    model = CoOcc(cfg, load_pretrained=False)
    ckpt.load_model_state(model, state, path)
    return cfg, model.to(device).eval()


def sample_name(meta: dict[str, Any]) -> str:
    """The name of a sample's output files: its nuScenes token or SEQUENCE_FRAME."""
    if "token" in meta:
        return str(meta["token"])
    return f"{meta['sequence']}_{meta['frame']}"


def output_path(out: str | Path, name: str, suffix: str, folder: str = "") -> Path:
    """``out/folder/NAME{suffix}``, refusing (:class:`DataFormatError`) a name that is not
    one safe file name and a path that resolves outside ``out`` (e.g. through a symbolic
    link inside it). Datasets check their names on load; this is the second check, at the
    place where the file is written."""
    root = Path(out)
    if not is_safe_name(name):
        raise DataFormatError(
            root, "sample name", f"{name!r} is not a safe file name ({SAFE_NAME_RULE})"
        )
    path = root / folder / f"{name}{suffix}"
    inside, target = root.resolve(), path.resolve()
    if not target.is_relative_to(inside):
        raise DataFormatError(
            root, f"sample {name!r}", f"the output {path} resolves to {target}, outside {inside}"
        )
    return path


@torch.no_grad()
def predictions(
    model: CoOcc, ds: Dataset, device: torch.device, *, with_render: bool = False,
    indices: Sequence[int] | None = None,
) -> Iterator[tuple[Sample, Batch, dict[str, torch.Tensor]]]:  # fmt: skip
    """(sample, batch, outputs) per sample (``indices``, default all);
    ``outputs["labels"]`` (X, Y, Z) uint8."""
    model.eval()
    for i in range(len(ds)) if indices is None else indices:
        sample = ds[i]
        batch = collate([sample])
        out: Outputs = model(to_device(batch, device), with_render=with_render)  # GT unused
        labels = out.logits.argmax(1)[0].to(torch.uint8).cpu()
        result: dict[str, torch.Tensor] = {"labels": labels}
        for k, v in (("render_colour", out.render_colour), ("render_depth", out.render_depth)):
            if v is not None:
                result[k] = v[0].cpu()
        yield sample, batch, result


def write_prediction(out: Path, name: str, labels: np.ndarray) -> None:
    """``out/surroundocc/NAME.npy`` (occupied voxels, SurroundOcc layout, only on the
    0.5 m nuScenes grid) and ``out/dense/NAME.npy`` (X, Y, Z) uint8; both paths are
    checked by :func:`output_path` before anything is written."""
    dense = output_path(out, name, ".npy", "dense")
    sparse = output_path(out, name, ".npy", "surroundocc")
    if labels.shape == occ.SURROUNDOCC.grid:
        occ.write_sparse(sparse, labels, occ.SURROUNDOCC)
    save_npy_atomic(dense, np.ascontiguousarray(labels, np.uint8))


def write_occ3d_prediction(out: Path, name: str, labels: np.ndarray) -> Path:
    """``out/NAME.npz``: an Occ3D-nuScenes prediction as the field's scripts read it
    (:func:`coocc.data.formats.occ3d.write_prediction`), path checked by
    :func:`output_path`. Returns the path written."""
    path = output_path(out, name, ".npz")
    occ3d.write_prediction(path, np.ascontiguousarray(labels, np.uint8))
    return path


def write_semantickitti_prediction(out: Path, meta: dict[str, Any], labels: np.ndarray) -> Path:
    """``out/sequences/SS/predictions/FFFFFF.label`` of a SemanticKITTI frame (``meta``'s
    ``sequence`` and ``frame``): the benchmark's submission file of the (256, 256, 32)
    (x, y, z) class ``labels``, as raw uint16 ids (``semantickitti.write_prediction``).
    The sequence must be a safe name and the path is checked by :func:`output_path`.
    Returns the path written."""
    sequence = str(meta["sequence"])
    if not is_safe_name(sequence):
        raise DataFormatError(
            out, "sample sequence", f"{sequence!r} is not a safe file name ({SAFE_NAME_RULE})"
        )
    path = output_path(out, str(meta["frame"]), ".label", f"sequences/{sequence}/predictions")
    kitti.write_prediction(path, labels)
    return path


def read_written_prediction(
    out: Path, meta: dict[str, Any], shape: tuple[int, ...], num_classes: int
) -> np.ndarray:
    """The labels ``coocc predict`` wrote under ``out`` for the sample of ``meta``, in
    whichever of its formats is there: ``dense/NAME.npy``, the Occ3D ``NAME.npz`` or the
    SemanticKITTI ``sequences/SS/predictions/FFFFFF.label``; (X, Y, Z) uint8 coocc
    labels 0..``num_classes``, checked to be ``shape``. A missing or malformed file is a
    DataFormatError naming it."""
    name = sample_name(meta)
    candidates = [output_path(out, name, ".npy", "dense"), output_path(out, name, ".npz")]
    if "sequence" in meta and is_safe_name(str(meta["sequence"])):
        folder = f"sequences/{meta['sequence']}/predictions"
        candidates.append(output_path(out, str(meta["frame"]), ".label", folder))
    path = next((p for p in candidates if p.is_file()), None)
    if path is None:
        raise DataFormatError(out, f"prediction of {name}", "none of " + ", ".join(
            str(p.relative_to(out)) for p in candidates
        ))  # fmt: skip
    if path.suffix == ".npy":
        labels = read_npy(path, "prediction", "u", int(np.prod(shape)))
    elif path.suffix == ".npz":
        labels = occ3d.read_prediction(path)
    else:
        labels = kitti.read_label(path)
    if labels.shape != tuple(shape) or labels.dtype != np.uint8:
        raise DataFormatError(
            path, "prediction", f"{labels.shape} {labels.dtype}, expected {tuple(shape)} uint8"
        )
    if labels.size and int(labels.max()) > num_classes:
        raise DataFormatError(
            path, "prediction", f"label {int(labels.max())} outside 0..{num_classes}"
        )
    return labels
