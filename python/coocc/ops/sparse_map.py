"""Kernel maps of sparse 3D convolution: ``coocc.ops.kernel_map``.

A kernel map (spconv's "indice pairs", the rulebook) lists, for every kernel offset, the
(input row, output row) pairs the convolution multiplies by that offset's weight; a
strided map also gives the output sites. Sites are ``(b, x, y, z)`` int32 rows, coocc's
axis order (spconv's is ``(b, z, y, x)``). The offset index is ``(kx·KY + ky)·KZ + kz``.

- regular convolution: output ``o`` reads input ``o·stride − padding + k·dilation`` per
  axis; the outputs are every site some input reaches inside ``⌊(s + 2p − d(K − 1) − 1)
  / stride⌋ + 1``, sorted by (b, x, y, z);
- submanifold: the outputs are the inputs; output ``o`` reads ``o + (k − ⌊K/2⌋)·dilation``.

Pairs of one offset are in ascending order of the output row (submanifold) or of the
input row (regular) on both engines, whatever the thread count. The Rust kernel uses a
hash table of packed site keys; the torch twin sorts the keys and uses ``searchsorted``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Generic

import numpy as np
import torch

from coocc import _native
from coocc.ops import _arrays as arr
from coocc.ops._arrays import ArrayT
from coocc.ops._dispatch import dispatch

_KEY_LIMIT = 2**63 - 1


@dataclass(frozen=True)
class KernelMap(Generic[ArrayT]):
    """A convolution's rulebook.

    Attributes:
        out_coords: (M, 4) int32 output sites (b, x, y, z); the input sites for submanifold.
        out_shape: the output grid's (X, Y, Z).
        in_rows: (P,) int64 input row of every pair, offsets concatenated in order.
        out_rows: (P,) int64 output row of every pair.
        starts: (K + 1,) int64; pairs of offset k are ``starts[k]:starts[k + 1]``.
    """

    out_coords: ArrayT
    out_shape: tuple[int, int, int]
    in_rows: ArrayT
    out_rows: ArrayT
    starts: ArrayT


def _triple(name: str, value: object, minimum: int) -> tuple[int, int, int]:
    values = value if isinstance(value, Sequence) else (value, value, value)
    if len(values) != 3:
        raise arr.InvalidArgumentError(
            f"argument '{name}': expected an int or 3 ints, got {len(values)} values"
        )
    a, b, c = (arr.check_positive_int(name, v, minimum) for v in values)
    return a, b, c


def output_shape(
    spatial_shape: Sequence[int],
    kernel_size: Sequence[int],
    stride: Sequence[int],
    padding: Sequence[int],
    dilation: Sequence[int],
) -> tuple[int, int, int]:
    """``⌊(s + 2p − d(K − 1) − 1) / stride⌋ + 1`` per axis (a regular convolution's grid)."""
    out = []
    for a in range(3):
        reach = spatial_shape[a] + 2 * padding[a] - dilation[a] * (kernel_size[a] - 1) - 1
        if reach < 0:
            raise arr.InvalidArgumentError(
                f"argument 'kernel_size': axis {a}: the dilated kernel is larger than the "
                "padded input"
            )
        out.append(reach // stride[a] + 1)
    return out[0], out[1], out[2]


def kernel_map(
    coords: ArrayT,
    batch_size: int,
    spatial_shape: Sequence[int],
    *,
    kernel_size: int | Sequence[int] = 3,
    stride: int | Sequence[int] = 1,
    padding: int | Sequence[int] = 0,
    dilation: int | Sequence[int] = 1,
    subm: bool = False,
    engine: str = "auto",
) -> KernelMap[ArrayT]:
    """The kernel map of a sparse convolution over ``coords``.

    Args:
        coords: (N, 4) int32 unique sites (b, x, y, z), C-contiguous.
        batch_size: B; every b in [0, B).
        spatial_shape: the input grid (X, Y, Z); every coordinate inside it.
        kernel_size, stride, padding, dilation: ints or (x, y, z) triples.
        subm: a submanifold convolution (odd kernel, stride 1, outputs = inputs).
        engine: "auto" (Rust for numpy/CPU tensors, torch for CUDA), "native" or "torch".
    """
    c = arr.check_array("coords", coords, np.int32, (None, 4))
    b = arr.check_positive_int("batch_size", batch_size)
    shape = _triple("spatial_shape", spatial_shape, 1)
    k = _triple("kernel_size", kernel_size, 1)
    s = _triple("stride", stride, 1)
    p = _triple("padding", padding, 0)
    d = _triple("dilation", dilation, 1)
    if subm and any(x % 2 == 0 for x in k):
        raise arr.InvalidArgumentError(
            f"argument 'kernel_size': a submanifold convolution needs odd sizes, got {k}"
        )
    if subm and s != (1, 1, 1):
        raise arr.InvalidArgumentError(
            f"argument 'stride': a submanifold convolution has stride 1, got {s}"
        )
    out_shape = shape if subm else output_shape(shape, k, s, p, d)
    for grid in (shape, out_shape):
        if b * grid[0] * grid[1] * grid[2] >= _KEY_LIMIT:
            raise arr.RequestTooLargeError(
                f"argument 'spatial_shape': batch {b} × shape {grid} sites do not fit a 64-bit key"
            )
    _check_sites(c, b, shape)
    return dispatch(
        KernelMap,
        engine,
        {"coords": c},
        native=_native.sparse_kernel_map,
        twin=_kernel_map_torch,
        batch_size=b,
        spatial_shape=shape,
        kernel_size=k,
        stride=s,
        padding=p,
        dilation=d,
        subm=bool(subm),
    )


def _check_sites(coords: arr.Array, batch: int, shape: tuple[int, int, int]) -> None:
    """Every site inside batch × shape, or the first row outside named."""
    t = arr.to_torch(coords)
    bounds = torch.tensor([batch, *shape], device=t.device, dtype=torch.int32)
    bad = ((t < 0) | (t >= bounds)).any(dim=1)
    if bool(bad.any()):
        i = int(torch.nonzero(bad)[0, 0])
        raise arr.InvalidArgumentError(
            f"argument 'coords': row {i} is {t[i].tolist()}, outside batch {batch} × shape "
            f"{list(shape)} (b, x, y, z)"
        )


def _pack(coords: torch.Tensor, shape: Sequence[int]) -> torch.Tensor:
    """(N, 4) int64 (b, x, y, z) → (N,) keys ((b·X + x)·Y + y)·Z + z."""
    return ((coords[:, 0] * shape[0] + coords[:, 1]) * shape[1] + coords[:, 2]) * shape[2] + coords[
        :, 3
    ]


def _unpack(keys: torch.Tensor, shape: Sequence[int]) -> torch.Tensor:
    z = keys % shape[2]
    rest = keys // shape[2]
    y = rest % shape[1]
    rest = rest // shape[1]
    x = rest % shape[0]
    return torch.stack([rest // shape[0], x, y, z], dim=1).to(torch.int32)


def _offsets(kernel: Sequence[int], device: torch.device) -> torch.Tensor:
    """(K, 3) per-axis offsets in the offset-index order (kx major)."""
    axes = [torch.arange(n, device=device) for n in kernel]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)


def _kernel_map_torch(
    coords: torch.Tensor,
    batch_size: int,
    spatial_shape: tuple[int, int, int],
    kernel_size: tuple[int, int, int],
    stride: tuple[int, int, int],
    padding: tuple[int, int, int],
    dilation: tuple[int, int, int],
    subm: bool,
) -> KernelMap[torch.Tensor]:
    """The torch twin of :func:`kernel_map` (sorted keys and ``searchsorted``)."""
    dev = coords.device
    c = coords.long()
    n = c.shape[0]
    keys = _pack(c, spatial_shape)
    sorted_keys, order = torch.sort(keys, stable=True)
    same = torch.nonzero(sorted_keys[1:] == sorted_keys[:-1]).squeeze(1)
    if same.numel():
        later = order[same + 1]
        first = int(torch.argmin(later))
        raise arr.InvalidArgumentError(
            f"argument 'coords': rows {int(order[same[first]])} and {int(later[first])} are "
            "the same site"
        )
    offs = _offsets(kernel_size, dev)
    n_off = offs.shape[0]
    dil = torch.tensor(dilation, device=dev)
    rows = torch.arange(n, device=dev)
    # Every offset at once, (K, N, 3): one sort, one searchsorted and one compaction
    # for the whole map instead of a Python loop of small launches per offset. Pairs
    # come out offset-major and row-ascending within an offset, the Rust order.
    batch = c[:, :1].expand(n_off, n, 1)
    if subm:
        half = torch.tensor([k // 2 for k in kernel_size], device=dev)
        q = c[None, :, 1:] + ((offs - half) * dil)[:, None, :]
        inside = ((q >= 0) & (q < torch.tensor(spatial_shape, device=dev))).all(dim=2)
        key = _pack(torch.cat([batch, q], dim=2)[inside], spatial_shape)
        pos = torch.searchsorted(sorted_keys, key).clamp(max=max(n - 1, 0))
        found = sorted_keys[pos] == key if n else torch.zeros_like(key, dtype=torch.bool)
        in_rows = order[pos[found]]
        out_rows = rows.expand(n_off, n)[inside][found]
        offset_of_pair = torch.nonzero(inside)[:, 0][found]
        out_coords = coords.clone()
        out_shape = spatial_shape
    else:
        out_shape = output_shape(spatial_shape, kernel_size, stride, padding, dilation)
        st = torch.tensor(stride, device=dev)
        num = c[None, :, 1:] + torch.tensor(padding, device=dev) - (offs * dil)[:, None, :]
        ok = (num >= 0) & (num % st == 0) & (num // st < torch.tensor(out_shape, device=dev))
        ok = ok.all(dim=2)
        key = _pack(torch.cat([batch, num // st], dim=2)[ok], out_shape)
        out_keys = torch.unique(key, sorted=True)
        in_rows = rows.expand(n_off, n)[ok]
        out_rows = torch.searchsorted(out_keys, key)
        offset_of_pair = torch.nonzero(ok)[:, 0]
        out_coords = _unpack(out_keys, out_shape)
    counts = torch.bincount(offset_of_pair, minlength=n_off)
    return KernelMap(
        out_coords=out_coords,
        out_shape=out_shape,
        in_rows=in_rows.long(),
        out_rows=out_rows.long(),
        starts=torch.cat([counts.new_zeros(1), torch.cumsum(counts, 0)]),
    )
