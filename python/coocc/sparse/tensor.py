"""The sparse tensor the sparse convolutions take and give."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch

from coocc.ops import KernelMap


@dataclass
class SpconvState:
    """What spconv carries between layers (:mod:`coocc.sparse.spconv_backend`): its
    rulebooks by ``indice_key`` (its ``indice_dict``) and one spconv convolution per coocc
    layer (hyper-parameters only: the weights stay the layer's)."""

    indice_dict: dict[str, Any] = field(default_factory=dict)
    convs: dict[int, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class CachedMap:
    """A kernel map and the sites it was built on (a strided map's input sites and grid
    are what its inverse convolution writes back to)."""

    kernel_map: KernelMap[torch.Tensor]
    indices: torch.Tensor
    spatial_shape: tuple[int, int, int]
    geometry: tuple[object, ...]


@dataclass(frozen=True)
class SparseTensor:
    """Features at the active sites of a (B, X, Y, Z) grid.

    Attributes:
        features: (N, C) float features, one row per site.
        indices: (N, 4) int32 sites (b, x, y, z), unique (coocc's axis order; spconv's is
            (b, z, y, x)).
        spatial_shape: (X, Y, Z).
        batch_size: B.
        maps: kernel maps by ``indice_key``, shared by every tensor derived from this one,
            so layers that name the same key build one map.
        spconv: where set, the convolutions run through spconv 2.x with this state (its
            rulebooks) instead of coocc's kernel maps (:mod:`coocc.sparse.spconv_backend`).
    """

    features: torch.Tensor
    indices: torch.Tensor
    spatial_shape: tuple[int, int, int]
    batch_size: int
    maps: dict[str, CachedMap] = field(default_factory=dict, compare=False, repr=False)
    spconv: SpconvState | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        n = self.indices.shape[0]
        if self.indices.ndim != 2 or self.indices.shape[1] != 4:
            raise ValueError(
                f"argument 'indices': expected (N, 4) (b, x, y, z), got {tuple(self.indices.shape)}"
            )
        if self.features.ndim != 2 or self.features.shape[0] != n:
            raise ValueError(
                f"argument 'features': expected ({n}, C), got {tuple(self.features.shape)}"
            )

    def replace_features(self, features: torch.Tensor) -> SparseTensor:
        """The same sites (and map cache) with other (N, C') features."""
        return SparseTensor(
            features, self.indices, self.spatial_shape, self.batch_size, self.maps, self.spconv
        )

    def dense(self) -> torch.Tensor:
        """(B, C, X, Y, Z), zeros at inactive sites."""
        x, y, z = self.spatial_shape
        c = self.features.shape[1]
        out = self.features.new_zeros(self.batch_size, x, y, z, c)
        idx = self.indices.long()
        out = out.index_put((idx[:, 0], idx[:, 1], idx[:, 2], idx[:, 3]), self.features)
        return out.permute(0, 4, 1, 2, 3).contiguous()
