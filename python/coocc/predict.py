"""Inference from a checkpoint: load the model a run saved, predict a split, write the
predictions in the SurroundOcc ``.npy`` layout (``[x, y, z, label]`` rows of the occupied
voxels) and as dense (X, Y, Z) uint8 arrays."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from coocc.config import CoOccConfig, load_config
from coocc.data.batch import Batch, Sample, collate, to_device
from coocc.data.build import Dataset
from coocc.data.formats import occupancy as occ
from coocc.data.formats._io import save_npy_atomic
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
    model = CoOcc(cfg)
    ckpt.load_model_state(model, state, path)
    return cfg, model.to(device).eval()


def sample_name(meta: dict[str, Any]) -> str:
    if "token" in meta:
        return str(meta["token"])
    return f"{meta['sequence']}_{meta['frame']}"


@torch.no_grad()
def predictions(
    model: CoOcc, ds: Dataset, device: torch.device, *, with_render: bool = False
) -> Iterator[tuple[Sample, Batch, dict[str, torch.Tensor]]]:
    """(sample, batch, outputs) per sample; ``outputs["labels"]`` (X, Y, Z) uint8."""
    model.eval()
    for i in range(len(ds)):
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
    0.5 m nuScenes grid) and ``out/dense/NAME.npy`` (X, Y, Z) uint8."""
    if labels.shape == occ.SURROUNDOCC.grid:
        occ.write_sparse(out / "surroundocc" / f"{name}.npy", labels, occ.SURROUNDOCC)
    save_npy_atomic(out / "dense" / f"{name}.npy", np.ascontiguousarray(labels, np.uint8))
