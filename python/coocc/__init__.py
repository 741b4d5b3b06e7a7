"""coocc: Co-Occ multi-modal (LiDAR + camera) 3D semantic occupancy prediction.

The Python route, in the order a user needs it::

    import coocc
    cfg = coocc.load_config("tiny-synth", ["optim.lr=2e-4"])     # a preset or .toml file
    ds = coocc.open_dataset("data/synth", "val", cfg)            # as cfg reads it
    cfg, model = coocc.load_model("runs/tiny/last.pt")           # a trained checkpoint
    outputs = model(coocc.collate([ds[0]]))                      # outputs.logits

The names are imported when first used, so ``import coocc`` stays light. The geometry
kernels live in :mod:`coocc.ops` (Rust for CPU arrays, torch twins for CUDA tensors).
"""

from __future__ import annotations

from importlib import import_module
from importlib.metadata import PackageNotFoundError, version
from typing import Any

try:
    __version__ = version("coocc")
except PackageNotFoundError:  # running from a source tree without an install
    __version__ = "0.0.0"

_EXPORTS = {
    "CoOcc": "coocc.models.coocc",
    "CoOccConfig": "coocc.config",
    "load_config": "coocc.config",
    "open_dataset": "coocc.data.build",
    "collate": "coocc.data.batch",
    "load_model": "coocc.predict",
    "Scores": "coocc.evaluation",
    "score_model": "coocc.evaluation",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'coocc' has no attribute {name!r}")
