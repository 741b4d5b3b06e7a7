"""Sparse 3D convolutions: submanifold, regular (strided) and inverse.

``out[o] = Σ_k Σ_{(i, o) ∈ map_k} x[i] · W_k`` (+ bias): per kernel offset one gather of
the input rows, one ``mm`` with W_k (C_in × C_out) and one ``index_add_`` into the output
rows (``grouping="bucket"``: the offsets cut into groups of similar pair count, per group
one padded gather, one ``bmm`` and one ``index_add_``, fewer launches). The backward
reuses the map: grad_x gathers grad_out by the output rows, multiplies by W_kᵀ and
scatters into the input rows; grad_W_k is x[in_k]ᵀ · grad_out[out_k]. The inverse
convolution runs a strided convolution's map backwards (outputs = that convolution's input
sites), as a transposed convolution does.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from coocc.ops import KernelMap, kernel_map
from coocc.sparse import spconv_backend
from coocc.sparse.tensor import CachedMap, SparseTensor


class _SparseConvFunction(torch.autograd.Function):
    """One gather–mm–scatter per kernel offset: the least memory (one offset's pairs at a
    time), one small launch triple per offset."""

    @staticmethod
    def forward(
        ctx: Any,
        features: torch.Tensor,
        weight: torch.Tensor,
        in_rows: torch.Tensor,
        out_rows: torch.Tensor,
        starts: list[int],
        n_out: int,
    ) -> torch.Tensor:
        w = weight.to(features.dtype)
        out = features.new_zeros(n_out, w.shape[2])
        for k in range(w.shape[0]):
            a, b = starts[k], starts[k + 1]
            if a < b:
                gathered = features.index_select(0, in_rows[a:b])
                out.index_add_(0, out_rows[a:b], gathered @ w[k])
        ctx.save_for_backward(features, weight, in_rows, out_rows)
        ctx.starts = starts
        return out

    @staticmethod
    def backward(ctx: Any, grad_out: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        features, weight, in_rows, out_rows = ctx.saved_tensors
        starts = ctx.starts
        w = weight.to(grad_out.dtype)
        grad_x = torch.zeros_like(features) if ctx.needs_input_grad[0] else None
        grad_w = torch.zeros_like(w) if ctx.needs_input_grad[1] else None
        x = features.to(grad_out.dtype)
        for k in range(w.shape[0]):
            a, b = starts[k], starts[k + 1]
            if a == b:
                continue
            g = grad_out.index_select(0, out_rows[a:b])
            if grad_x is not None:
                grad_x.index_add_(0, in_rows[a:b], (g @ w[k].T).to(grad_x.dtype))
            if grad_w is not None:
                grad_w[k] = x.index_select(0, in_rows[a:b]).T @ g
        return (
            grad_x,
            None if grad_w is None else grad_w.to(weight.dtype),
            None,
            None,
            None,
            None,
        )


@dataclass(frozen=True)
class _OffsetGroup:
    """Kernel offsets with similar pair counts, their pairs padded to the largest count.

    Attributes:
        offsets: (G,) int64 kernel offset indices.
        in_rows: (G, P) int64 input rows; padding points at the zero row ``n_in``.
        out_rows: (G, P) int64 output rows; padding points at the spill row ``n_out``.
    """

    offsets: torch.Tensor
    in_rows: torch.Tensor
    out_rows: torch.Tensor


def _offset_groups(
    in_rows: torch.Tensor,
    out_rows: torch.Tensor,
    starts: list[int],
    n_in: int,
    n_out: int,
    fill: float = 0.5,
) -> list[_OffsetGroup]:
    """Offsets sorted by pair count and cut into groups whose smallest count is at least
    ``fill`` × their largest, so padding at most doubles a group's work."""
    counts = [b - a for a, b in itertools.pairwise(starts)]
    by_count = sorted((k for k, c in enumerate(counts) if c), key=lambda k: -counts[k])
    groups: list[list[int]] = []
    for k in by_count:
        if groups and counts[k] >= fill * counts[groups[-1][0]]:
            groups[-1].append(k)
        else:
            groups.append([k])
    dev = in_rows.device
    n_off = len(counts)
    count_t = torch.tensor(counts, dtype=torch.int64, device=dev)
    offset_of_pair = torch.repeat_interleave(torch.arange(n_off, device=dev), count_t)
    rank = (
        torch.arange(len(in_rows), device=dev)
        - torch.tensor(starts[:-1], device=dev)[offset_of_pair]
    )
    group_of = [0] * n_off
    slot_of = [0] * n_off
    for g, ks in enumerate(groups):
        for slot, k in enumerate(ks):
            group_of[k], slot_of[k] = g, slot
    pair_group = torch.tensor(group_of, device=dev)[offset_of_pair]
    pair_slot = torch.tensor(slot_of, device=dev)[offset_of_pair]
    out: list[_OffsetGroup] = []
    for g, ks in enumerate(groups):
        width = counts[ks[0]]
        mine = pair_group == g
        flat = pair_slot[mine] * width + rank[mine]
        pad_in = torch.full((len(ks) * width,), n_in, dtype=torch.int64, device=dev)
        pad_out = torch.full((len(ks) * width,), n_out, dtype=torch.int64, device=dev)
        pad_in[flat] = in_rows[mine]
        pad_out[flat] = out_rows[mine]
        out.append(
            _OffsetGroup(
                torch.tensor(ks, device=dev),
                pad_in.view(len(ks), width),
                pad_out.view(len(ks), width),
            )
        )
    return out


class _GroupedSparseConvFunction(torch.autograd.Function):
    """Offsets in groups of similar pair count: per group one gather of (G, P, C_in), one
    ``bmm`` with the group's (G, C_in, C_out) weights and one scatter: a 3³ map is a
    handful of large operations instead of 27 small triples, at up to twice the gathered
    rows."""

    @staticmethod
    def forward(
        ctx: Any,
        features: torch.Tensor,
        weight: torch.Tensor,
        groups: list[_OffsetGroup],
        n_out: int,
    ) -> torch.Tensor:
        w = weight.to(features.dtype)
        padded = torch.cat([features, features.new_zeros(1, features.shape[1])])
        out = features.new_zeros(n_out + 1, w.shape[2])
        for grp in groups:
            prod = torch.bmm(padded[grp.in_rows], w[grp.offsets])
            out.index_add_(0, grp.out_rows.flatten(), prod.flatten(0, 1))
        ctx.save_for_backward(features, weight)
        ctx.groups = groups
        return out[:n_out]

    @staticmethod
    def backward(ctx: Any, grad_out: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        features, weight = ctx.saved_tensors
        groups: list[_OffsetGroup] = ctx.groups
        w = weight.to(grad_out.dtype)
        g_pad = torch.cat([grad_out, grad_out.new_zeros(1, grad_out.shape[1])])
        x_pad = torch.cat([features.to(grad_out.dtype), grad_out.new_zeros(1, features.shape[1])])
        grad_x = x_pad.new_zeros(x_pad.shape) if ctx.needs_input_grad[0] else None
        grad_w = torch.zeros_like(w) if ctx.needs_input_grad[1] else None
        for grp in groups:
            g = g_pad[grp.out_rows]  # (G, P, C_out)
            if grad_x is not None:
                back = torch.bmm(g, w[grp.offsets].transpose(1, 2))
                grad_x.index_add_(0, grp.in_rows.flatten(), back.flatten(0, 1))
            if grad_w is not None:
                grad_w[grp.offsets] = torch.bmm(x_pad[grp.in_rows].transpose(1, 2), g)
        return (
            None if grad_x is None else grad_x[:-1].to(features.dtype),
            None if grad_w is None else grad_w.to(weight.dtype),
            None,
            None,
        )


def sparse_conv(
    features: torch.Tensor,
    weight: torch.Tensor,
    kmap: KernelMap[torch.Tensor],
    n_out: int,
    *,
    transposed: bool = False,
    grouping: str = "auto",
) -> torch.Tensor:
    """(N, C_in) features through a map with weight (C_out, kx, ky, kz, C_in) → (n_out,
    C_out); ``transposed`` runs the map from its outputs back to its inputs.

    ``grouping``: "offset" (one gather–mm–scatter per kernel offset), "bucket" (offsets of
    similar pair count in one padded ``bmm``: fewer, larger ops) or "auto": offset on
    CPU, where it is the faster on an idle machine, bucket on CUDA, where launches count
    (docs/results/sparse-twin.md; ``make bench-gpu`` times both there).
    """
    if grouping not in ("auto", "offset", "bucket"):
        raise ValueError(f"grouping: expected 'auto', 'bucket' or 'offset', got {grouping!r}")
    if grouping == "auto":
        grouping = "bucket" if features.is_cuda else "offset"
    c_out, c_in = weight.shape[0], weight.shape[-1]
    per_offset = weight.reshape(c_out, -1, c_in).permute(1, 2, 0)  # (K, C_in, C_out)
    in_rows, out_rows = (
        (kmap.out_rows, kmap.in_rows) if transposed else (kmap.in_rows, kmap.out_rows)
    )
    dev = features.device
    starts = [int(s) for s in kmap.starts.tolist()]
    if grouping == "bucket":
        groups = _offset_groups(in_rows.to(dev), out_rows.to(dev), starts, len(features), n_out)
        grouped: torch.Tensor = _GroupedSparseConvFunction.apply(  # type: ignore[no-untyped-call]
            features, per_offset, groups, n_out
        )
        return grouped
    out: torch.Tensor = _SparseConvFunction.apply(  # type: ignore[no-untyped-call]
        features, per_offset, in_rows.to(dev), out_rows.to(dev), starts, n_out
    )
    return out


def weight_from_spconv(weight: torch.Tensor) -> torch.Tensor:
    """A spconv 2.x weight (out, kz, ky, kx, in) of a model indexed (b, z, y, x) → coocc's
    (out, kx, ky, kz, in) for (b, x, y, z) sites: the kernel axes reversed. (spconv's own
    1×1×1 layers read their weight's memory as (in, out); a checkpoint of one needs
    ``w.reshape(in, out).t()`` instead.)"""
    return weight.permute(0, 3, 2, 1, 4).contiguous()


def _triple(v: int | Sequence[int]) -> tuple[int, int, int]:
    t = tuple(v) if isinstance(v, Sequence) else (v, v, v)
    if len(t) != 3:
        raise ValueError(f"expected an int or 3 ints, got {v!r}")
    return int(t[0]), int(t[1]), int(t[2])


class SparseModule(nn.Module):
    """A module that takes and returns a :class:`SparseTensor`."""


class _SparseConvBase(SparseModule):
    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int | Sequence[int] = 3,
        stride: int | Sequence[int] = 1,
        padding: int | Sequence[int] = 0,
        dilation: int | Sequence[int] = 1,
        bias: bool = False,
        indice_key: str | None = None,
    ) -> None:
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size = _triple(kernel_size)
        self.stride, self.padding = _triple(stride), _triple(padding)
        self.dilation = _triple(dilation)
        self.indice_key = indice_key
        self.weight = nn.Parameter(torch.empty(out_channels, *self.kernel_size, in_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """nn.Conv3d's initialisation (Kaiming-uniform, fan-in = C_in · K)."""
        fan_in = self.in_channels * math.prod(self.kernel_size)
        bound = 1 / math.sqrt(fan_in)
        nn.init.kaiming_uniform_(self.weight.view(self.out_channels, -1), a=math.sqrt(5))
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def _geometry(self) -> tuple[object, ...]:
        return (type(self).__name__, self.kernel_size, self.stride, self.padding, self.dilation)

    def _map(self, x: SparseTensor, subm: bool) -> KernelMap[torch.Tensor]:
        key = self.indice_key
        if key is not None and key in x.maps:
            cached = x.maps[key]
            if cached.indices is x.indices and cached.geometry == self._geometry():
                return cached.kernel_map
            if subm:
                raise ValueError(
                    f"indice_key {key!r}: the cached map was built for other sites or another "
                    "kernel; give this layer its own key"
                )
        kmap = kernel_map(
            x.indices,
            x.batch_size,
            x.spatial_shape,
            kernel_size=self.kernel_size,
            stride=self.stride,
            padding=self.padding,
            dilation=self.dilation,
            subm=subm,
        )
        if key is not None:
            x.maps[key] = CachedMap(kmap, x.indices, x.spatial_shape, self._geometry())
        return kmap

    def _finish(self, out: torch.Tensor) -> torch.Tensor:
        return out if self.bias is None else out + self.bias.to(out.dtype)

    def extra_repr(self) -> str:
        return (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
            f"stride={self.stride}, padding={self.padding}, indice_key={self.indice_key!r}"
        )


class SubMConv3d(_SparseConvBase):
    """Submanifold convolution: outputs at exactly the input sites (odd kernel)."""

    def forward(self, x: SparseTensor) -> SparseTensor:
        if x.spconv is not None:
            return spconv_backend.run(self, x, "subm")
        kmap = self._map(x, subm=True)
        out = sparse_conv(x.features, self.weight, kmap, x.indices.shape[0])
        return x.replace_features(self._finish(out))


class SparseConv3d(_SparseConvBase):
    """Regular sparse convolution: outputs at every site some input reaches (stride,
    padding, dilation as nn.Conv3d)."""

    def forward(self, x: SparseTensor) -> SparseTensor:
        if x.spconv is not None:
            return spconv_backend.run(self, x, "strided")
        kmap = self._map(x, subm=False)
        sites = kmap.out_coords.to(x.indices.device)
        out = sparse_conv(x.features, self.weight, kmap, sites.shape[0])
        return SparseTensor(self._finish(out), sites, kmap.out_shape, x.batch_size, x.maps)


class SparseInverseConv3d(_SparseConvBase):
    """The inverse of the :class:`SparseConv3d` that built ``indice_key``: back to its
    input sites and grid, through its map transposed."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int | Sequence[int],
        indice_key: str,
        bias: bool = False,
    ) -> None:
        super().__init__(in_channels, out_channels, kernel_size, bias=bias, indice_key=indice_key)

    def forward(self, x: SparseTensor) -> SparseTensor:
        if x.spconv is not None:
            return spconv_backend.run(self, x, "inverse")
        key = self.indice_key
        assert key is not None
        cached = x.maps.get(key)
        if cached is None:
            raise ValueError(f"indice_key {key!r}: no SparseConv3d built this key on these sites")
        if cached.geometry[1] != self.kernel_size or cached.geometry[0] != "SparseConv3d":
            raise ValueError(
                f"indice_key {key!r}: was built by a {cached.geometry[0]} with kernel "
                f"{cached.geometry[1]}, not a SparseConv3d with kernel {self.kernel_size}"
            )
        if x.indices.shape[0] != cached.kernel_map.out_coords.shape[0]:
            raise ValueError(
                f"indice_key {key!r}: the input has {x.indices.shape[0]} sites, the map's "
                f"outputs {cached.kernel_map.out_coords.shape[0]}"
            )
        n_out = cached.indices.shape[0]
        out = sparse_conv(x.features, self.weight, cached.kernel_map, n_out, transposed=True)
        return SparseTensor(
            self._finish(out), cached.indices, cached.spatial_shape, x.batch_size, x.maps
        )


class SparseSequential(nn.Sequential):
    """Runs its modules in order: :class:`SparseModule` s on the tensor, any other module
    (BatchNorm1d, GroupNorm, ReLU, ...) on its (N, C) features."""

    def forward(self, x: SparseTensor) -> SparseTensor:
        for module in self:
            x = (
                module(x)
                if isinstance(module, SparseModule | SparseSequential)
                else (x.replace_features(module(x.features)))
            )
        return x
