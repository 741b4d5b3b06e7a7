"""coocc's sparse convolutions run by spconv 2.x (``lidar.encoder_backend = "spconv"``).

The layers keep their own parameters (coocc's (out, kx, ky, kz, in) weights, so a
checkpoint is the same under either backend); only the arithmetic changes hands: each
layer's weight is handed to spconv permuted to its (out, kz, ky, kx, in) layout, the sites
to its (b, z, y, x) order, and spconv builds, caches (by the layers' ``indice_key``) and
applies its own rulebooks. With spconv's CUDA build this is its implicit-GEMM kernels; its
CPU build runs forward only (its backward needs CUDA), which the parity tests use.

Output sites come in spconv's order, not coocc's sorted one; everything downstream reads
sites by value (``SparseTensor.dense``, the fused-grid mask), never by row.
"""

from __future__ import annotations

import warnings
from typing import Any, Protocol

import torch
from torch import nn

from coocc.sparse.tensor import SparseTensor, SpconvState


class SparseConvLayer(Protocol):
    """What this backend reads of a coocc sparse convolution layer."""

    in_channels: int
    out_channels: int
    kernel_size: tuple[int, int, int]
    stride: tuple[int, int, int]
    padding: tuple[int, int, int]
    dilation: tuple[int, int, int]
    indice_key: str | None
    weight: nn.Parameter
    bias: nn.Parameter | None
    training: bool


class SpconvUnavailableError(RuntimeError):
    """spconv is not importable (or has no build for the device asked)."""


def _spconv() -> Any:
    try:
        with warnings.catch_warnings():
            # spconv's build helper (ccimport) calls a locale API deprecated since 3.11.
            warnings.simplefilter("ignore", DeprecationWarning)
            import spconv.pytorch as sp
    except ImportError as e:
        raise SpconvUnavailableError(
            f"lidar.encoder_backend: 'spconv' needs spconv 2.x installed ({e})"
        ) from None
    return sp


def cuda_build_available() -> bool:
    """spconv is importable and built with CUDA (its CPU build has no backward)."""
    try:
        _spconv()
        from spconv.cppconstants import CPU_ONLY_BUILD
    except (SpconvUnavailableError, ImportError):
        return False
    return not bool(CPU_ONLY_BUILD)


BACKENDS = ("coocc", "spconv")


def state_for(backend: str) -> SpconvState | None:
    """The state a new input tensor carries under ``backend`` (None: coocc's own maps);
    "spconv" checks that spconv imports."""
    if backend not in BACKENDS:
        raise ValueError(f"lidar.encoder_backend: expected 'coocc' or 'spconv', got {backend!r}")
    if backend == "coocc":
        return None
    _spconv()
    return SpconvState()


def _conv_for(layer: SparseConvLayer, kind: str, state: SpconvState) -> Any:
    conv = state.convs.get(id(layer))
    if conv is None:
        from spconv.pytorch.conv import SparseConvolutionBase

        # spconv's axes are (z, y, x): every per-axis hyper-parameter reversed.
        conv = SparseConvolutionBase(
            3,
            layer.in_channels,
            layer.out_channels,
            list(reversed(layer.kernel_size)),
            stride=list(reversed(layer.stride)),
            padding=list(reversed(layer.padding)),
            dilation=list(reversed(layer.dilation)),
            bias=layer.bias is not None,
            subm=kind == "subm",
            inverse=kind == "inverse",
            indice_key=layer.indice_key,
        )
        state.convs[id(layer)] = conv
    return conv


def run(layer: SparseConvLayer, x: SparseTensor, kind: str) -> SparseTensor:
    """``layer`` ("subm", "strided" or "inverse") applied to ``x`` by spconv."""
    sp = _spconv()
    state = x.spconv
    assert state is not None
    if (
        torch.is_grad_enabled()
        and layer.weight.requires_grad
        and not (x.features.is_cuda and cuda_build_available())
    ):
        raise SpconvUnavailableError(
            "lidar.encoder_backend: 'spconv' trains only on CUDA with spconv's CUDA build "
            "(its CPU kernels have no backward); train with 'coocc' or run under no_grad"
        )
    conv = _conv_for(layer, kind, state)
    zyx = x.indices[:, [0, 3, 2, 1]].contiguous()
    st = sp.SparseConvTensor(x.features, zyx, list(reversed(x.spatial_shape)), x.batch_size)
    st.indice_dict = state.indice_dict
    weight = layer.weight.permute(0, 3, 2, 1, 4).contiguous()  # (out, kz, ky, kx, in)
    if conv.conv1x1:
        # spconv's 1×1 path reads its weight's memory as (in, out), not as its declared
        # (out, 1, 1, 1, in): hand it W in that order.
        weight = weight.reshape(layer.out_channels, layer.in_channels).t().contiguous()
        weight = weight.view(layer.out_channels, 1, 1, 1, layer.in_channels)
    # The bias is added here: spconv's CPU kernels take none at inference.
    out = conv._conv_forward(layer.training, st, weight.to(x.features.dtype), None)
    state.indice_dict = out.indice_dict
    features = out.features
    if layer.bias is not None:
        features = features + layer.bias.to(features.dtype)
    z, y, xs = (int(s) for s in out.spatial_shape)
    return SparseTensor(
        features,
        out.indices[:, [0, 3, 2, 1]].contiguous().to(torch.int32),
        (xs, y, z),
        x.batch_size,
        x.maps,
        state,
    )
