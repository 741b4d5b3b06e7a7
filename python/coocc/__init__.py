"""coocc: Co-Occ multi-modal (LiDAR + camera) 3D semantic occupancy prediction.

The geometry kernels live in :mod:`coocc.ops` (Rust for CPU arrays, torch twins for CUDA
tensors).
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("coocc")
except PackageNotFoundError:  # running from a source tree without an install
    __version__ = "0.0.0"

__all__ = ["__version__"]
