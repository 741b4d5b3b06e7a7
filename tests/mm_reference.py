"""OpenMMLab's ResNet (mmdet 3.3) and SECONDFPN (mmdet3d 1.4): the authors' image backbone
and neck, built from OpenMMLab's own source files as the converter's reference
(requirements/reference.txt).

``mmdet.models`` and ``mmdet3d.models`` import every model family at package import, and
some of those need mmcv's compiled ops, which mmcv-lite lacks. The two files used here need
only ``mmcv.cnn`` and ``mmengine``, so the packages above them are registered as empty
namespaces pointing at their folders and the files are imported as themselves: the code
that runs is OpenMMLab's, unchanged.
"""

from __future__ import annotations

import importlib
import sys
import types
import warnings
from pathlib import Path
from typing import Any

from torch import nn


def _namespace(package: str, *names: str) -> None:
    root = Path(importlib.import_module(package).__file__ or "").parent
    for name in names:
        if name in sys.modules:
            continue
        module = types.ModuleType(name)
        module.__path__ = [str(root.joinpath(*name.split(".")[1:]))]
        sys.modules[name] = module


def _load() -> tuple[Any, Any]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # mmengine's import-time deprecation notices
        _namespace("mmdet", "mmdet.models", "mmdet.models.layers", "mmdet.models.backbones")
        res_layer = importlib.import_module("mmdet.models.layers.res_layer")
        sys.modules["mmdet.models.layers"].ResLayer = res_layer.ResLayer  # type: ignore[attr-defined]
        resnet = importlib.import_module("mmdet.models.backbones.resnet")
        _namespace("mmdet3d", "mmdet3d.models", "mmdet3d.models.necks")
        second_fpn = importlib.import_module("mmdet3d.models.necks.second_fpn")
    return resnet.ResNet, second_fpn.SECONDFPN


def authors_image_modules(depth: int) -> tuple[nn.Module, nn.Module]:
    """The authors' ``img_backbone`` and ``img_neck`` as their configs build them
    (``coocc_multi_r101_openoccupancy.py`` L77–L95): a PyTorch-style ResNet with all four
    stages out, the stem frozen (``frozen_stages=0``), BN trained (``norm_eval=False``); the
    SECONDFPN resampling C2–C5 to stride 16 at 128 channels each (its default norm: BN with
    eps 1e-3, momentum 0.01)."""
    resnet_cls, second_fpn_cls = _load()
    backbone = resnet_cls(
        depth=depth,
        num_stages=4,
        out_indices=(0, 1, 2, 3),
        frozen_stages=0,
        norm_cfg={"type": "BN", "requires_grad": True},
        norm_eval=False,
        style="pytorch",
    )
    neck = second_fpn_cls(
        in_channels=[256, 512, 1024, 2048],
        upsample_strides=[0.25, 0.5, 1, 2],
        out_channels=[128, 128, 128, 128],
    )
    return backbone, neck
