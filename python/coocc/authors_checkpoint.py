"""The authors' released weights (Rorisis/Co-Occ, an mmdet3d model saved by mmcv) → a
coocc model's state_dict.

Their checkpoint is ``{"meta": ..., "state_dict": {key: tensor}}`` for the model of
``coocc_nusc/coocc_multi_r101_openoccupancy.py``; coocc's preset ``openocc-r101`` mirrors
that config, its modules the same under other names. Each of their
keys is matched by exactly one :class:`Rule` (a regular expression → coocc's key and a
tensor transform), or is one of the frozen geometry tensors, which are checked against the
preset's grid instead of copied. A conversion uses every key of theirs exactly once and
fills every key of coocc's model exactly once; anything else is refused with one line that
names the first key or shape that does not fit (:class:`ConversionError`).

The transforms (docs/design.md §7 has each source line):

- spconv 2.x sparse weights (out, kz, ky, kx, in) on (z, y, x) sites → coocc's (out, kx,
  ky, kz, in) on (x, y, z) (:func:`coocc.sparse.weight_from_spconv`);
- SECONDFPN's 1×1 transposed conv at the neck's own stride (in, out, 1, 1) → coocc's 1×1
  conv (out, in, 1, 1);
- the DepthNet's camera vector: theirs has 27 entries (fx, fy, cx, cy, the image
  augmentation's six, their BEV augmentation's five, camera → ego 3 × 4); coocc's 22 lack
  the BEV augmentation (:func:`coocc.models.lss.camera_parameters`). Their BatchNorm1d
  keeps its 22 other channels; the five columns of each MLP's first layer are folded into
  its bias at the identity augmentation (the value at test time), so the converted model
  computes theirs at inference;
- GSFusion's gate reads k neighbours × C features in theirs, k × C features and k
  neighbour-mask slots in coocc: the mask columns are zero (their gate has no mask).
"""

from __future__ import annotations

import importlib
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from coocc.config import CoOccConfig
from coocc.sparse import weight_from_spconv
from coocc.torch_files import UnreadableTorchFileError, load_plain

Transform = Callable[[torch.Tensor], torch.Tensor]


class ConversionError(ValueError):
    """The checkpoint does not fit the preset; the message names the first key or shape."""


@dataclass(frozen=True)
class Rule:
    """Their keys matching ``pattern`` (a full match) → ``target`` (``re`` group
    references), through ``transform``."""

    pattern: str
    target: str | Callable[[re.Match[str]], str]
    transform: Transform | None = None

    def key(self, match: re.Match[str]) -> str:
        return match.expand(self.target) if isinstance(self.target, str) else self.target(match)


def _transpose_io(t: torch.Tensor) -> torch.Tensor:
    return t.transpose(0, 1).contiguous()


# What mmcv writes into a checkpoint's ``meta`` besides plain values: numpy scalars (an
# evaluation hook's ``best_score``) and their dtypes, rebuilt from bytes, never code.
_NUMPY_SCALAR = importlib.import_module("numpy._core.multiarray").scalar
_NUMPY_VALUES = (
    (_NUMPY_SCALAR, "numpy.core.multiarray.scalar"),  # the name numpy 1.x files carry
    _NUMPY_SCALAR,
    np.dtype,
    *{type(np.dtype(t)) for t in ("float16", "float32", "float64", "int32", "int64", "bool")},
)


def read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """Their ``state_dict`` from an mmcv checkpoint (or a bare state dict), read without
    running code from the file; a ``module.`` prefix on every key (a DDP wrapper's) is
    dropped."""
    try:
        obj = load_plain(path, allowed=_NUMPY_VALUES)
    except UnreadableTorchFileError as e:
        raise ConversionError(f"{path}: {e}") from None
    state = obj.get("state_dict", obj) if isinstance(obj, dict) else None
    if not isinstance(state, dict) or not state:
        raise ConversionError(f"{path}: no 'state_dict' of tensors; not an mmcv checkpoint")
    bad = next((k for k in state if not isinstance(k, str)), None)
    if bad is not None:
        raise ConversionError(f"{path}: state_dict key {bad!r} is not a name")
    bad = next((k for k, v in state.items() if not isinstance(v, torch.Tensor)), None)
    if bad is not None:
        raise ConversionError(f"{path}: state_dict entry {bad!r} is not a tensor")
    if all(k.startswith("module.") for k in state):
        state = {k[len("module.") :]: v for k, v in state.items()}
    return dict(state)


def _backbone_rules() -> list[Rule]:
    # mmdet's ResNet (their img_backbone) and torchvision's share every name below the
    # stage; coocc's stem is (conv1, bn1, relu, maxpool, layer1).
    stages = (("conv1", "stem.0"), ("bn1", "stem.1"), ("layer1", "stem.4"), ("layer2", "c3"),
              ("layer3", "c4"), ("layer4", "c5"))  # fmt: skip
    return [Rule(rf"img_backbone\.{a}\.(.+)", rf"camera.encoder.{b}.\1") for a, b in stages]


def _neck_rules(cfg: CoOccConfig) -> list[Rule]:
    # SECONDFPN's deblocks.i = (conv or transposed conv, BN); the level at the neck's own
    # stride is a 1×1 transposed conv there (upsample_stride 1), a 1×1 conv in coocc.
    same = (4, 8, 16, 32).index(cfg.camera.feature_stride)
    return [
        Rule(rf"img_neck\.deblocks\.({same})\.0\.weight", r"camera.encoder.resample.\1.0.weight",
             _transpose_io),
        Rule(r"img_neck\.deblocks\.(\d)\.(\d)\.(.+)", r"camera.encoder.resample.\1.\2.\3"),
    ]  # fmt: skip


def _depthnet_rules() -> list[Rule]:
    # ViewTransformerLSSBEVDepth.py's DepthNet (their names) → coocc's BEVDepthNet.
    src, dst = r"img_view_transformer\.depth_net\.", "camera.view.depthnet."
    pairs = (
        (r"reduce_conv\.(.+)", r"reduce.\1"),
        (r"context_conv\.(.+)", r"context.\1"),
        (r"(depth|context)_mlp\.fc2\.(.+)", r"\1_mlp.2.\2"),
        (r"(depth|context)_se\.conv_reduce\.(.+)", r"\1_gate.reduce.\2"),
        (r"(depth|context)_se\.conv_expand\.(.+)", r"\1_gate.expand.\2"),
        (r"depth_conv\.([012])\.conv1\.(.+)", r"depth.\1.body.0.0.\2"),
        (r"depth_conv\.([012])\.bn1\.(.+)", r"depth.\1.body.0.1.\2"),
        (r"depth_conv\.([012])\.conv2\.(.+)", r"depth.\1.body.1.\2"),
        (r"depth_conv\.([012])\.bn2\.(.+)", r"depth.\1.body.2.\2"),
        (r"depth_conv\.3\.aspp1\.atrous_conv\.(.+)", r"depth.3.branches.0.0.\1"),
        (r"depth_conv\.3\.aspp1\.bn\.(.+)", r"depth.3.branches.0.1.\1"),
        (r"depth_conv\.3\.aspp2\.atrous_conv\.(.+)", r"depth.3.branches.1.0.\1"),
        (r"depth_conv\.3\.aspp2\.bn\.(.+)", r"depth.3.branches.1.1.\1"),
        (r"depth_conv\.3\.aspp3\.atrous_conv\.(.+)", r"depth.3.branches.2.0.\1"),
        (r"depth_conv\.3\.aspp3\.bn\.(.+)", r"depth.3.branches.2.1.\1"),
        (r"depth_conv\.3\.aspp4\.atrous_conv\.(.+)", r"depth.3.branches.3.0.\1"),
        (r"depth_conv\.3\.aspp4\.bn\.(.+)", r"depth.3.branches.3.1.\1"),
        (r"depth_conv\.3\.global_avg_pool\.1\.(.+)", r"depth.3.pooled.1.0.\1"),
        (r"depth_conv\.3\.global_avg_pool\.2\.(.+)", r"depth.3.pooled.1.1.\1"),
        (r"depth_conv\.3\.conv1\.(.+)", r"depth.3.project.0.0.\1"),
        (r"depth_conv\.3\.bn1\.(.+)", r"depth.3.project.0.1.\1"),
        (r"depth_conv\.4\.conv_offset\.(.+)", r"depth.4.offset.\1"),
        (r"depth_conv\.4\.(weight|bias)", r"depth.4.conv.\1"),
        (r"depth_conv\.5\.(.+)", r"depth.5.\1"),
    )
    return [Rule(src + a, dst + b) for a, b in pairs]


def _lidar_rules() -> list[Rule]:
    # OpenOccupancy's SparseLiDAREnc8x → coocc's SparseLidarBranch: conv{j}.0 is the
    # stride-2 conv + BN (coocc's stages[j - 1][0, 1]), conv{j}.{1,2} its two residual
    # blocks (net = conv, BN, ReLU, conv, BN; coocc's stages[j - 1][3, 4]). The input
    # stage is handled by _lidar_input (its GroupNorm differs).
    src, spconv = r"pts_middle_encoder\.", weight_from_spconv

    def stage(m: re.Match[str]) -> str:
        return f"lidar.stages.{int(m[1]) - 1}"

    def block(m: re.Match[str]) -> str:
        return f"{stage(m)}.{int(m[2]) + 2}"

    return [
        Rule(src + r"conv(\d)\.0\.0\.weight", lambda m: f"{stage(m)}.0.weight", spconv),
        Rule(src + r"conv(\d)\.0\.1\.(.+)", lambda m: f"{stage(m)}.1.{m[2]}"),
        Rule(src + r"conv(\d)\.([12])\.net\.0\.weight", lambda m: f"{block(m)}.conv1.weight",
             spconv),
        Rule(src + r"conv(\d)\.([12])\.net\.1\.(.+)", lambda m: f"{block(m)}.bn1.{m[3]}"),
        Rule(src + r"conv(\d)\.([12])\.net\.3\.weight", lambda m: f"{block(m)}.conv2.weight",
             spconv),
        Rule(src + r"conv(\d)\.([12])\.net\.4\.(.+)", lambda m: f"{block(m)}.bn2.{m[3]}"),
        Rule(src + r"conv_out\.0\.weight", "lidar.output.0.weight", spconv),
        Rule(src + r"conv_out\.0\.bias", "lidar.output.0.bias"),
        Rule(src + r"conv_out\.1\.(.+)", r"lidar.output.1.\1"),
    ]  # fmt: skip


def _decoder_rules() -> list[Rule]:
    # OpenOccupancy's CustomResNet3D, FPN3D and OccHead → coocc's OpenOccupancyDecoder.
    pairs = (
        (r"semantic_encoder\.input_proj\.(.+)", r"decoder.encoder.stem.\1"),
        (r"semantic_encoder\.layers\.(\d)\.(\d)\.downsample\.(.+)",
         r"decoder.encoder.stages.\1.\2.skip.\3"),
        (r"semantic_encoder\.layers\.(.+)", r"decoder.encoder.stages.\1"),
        (r"semantic_neck\.lateral_convs\.(\d)\.0\.conv\.(.+)", r"decoder.neck.lateral.\1.0.\2"),
        (r"semantic_neck\.lateral_convs\.(\d)\.0\.bn\.(.+)", r"decoder.neck.lateral.\1.1.\2"),
        (r"semantic_neck\.fpn_convs\.(\d)\.0\.conv\.(.+)", r"decoder.neck.output.\1.0.\2"),
        (r"semantic_neck\.fpn_convs\.(\d)\.0\.bn\.(.+)", r"decoder.neck.output.\1.1.\2"),
        (r"pts_bbox_head\.occ_convs\.(.+)", r"decoder.head.level_convs.\1"),
        (r"pts_bbox_head\.voxel_soft_weights\.([01])\.(.+)", r"decoder.head.soft_weights.0.\1.\2"),
        (r"pts_bbox_head\.voxel_soft_weights\.3\.(.+)", r"decoder.head.soft_weights.1.\1"),
        (r"pts_bbox_head\.occ_pred_conv\.([01])\.(.+)", r"decoder.head.predict.0.\1.\2"),
        (r"pts_bbox_head\.occ_pred_conv\.3\.(.+)", r"decoder.head.predict.1.\1"),
        (r"pts_bbox_head\.img_mlp_0\.(.+)", r"decoder.head.image_in.\1"),
        (r"pts_bbox_head\.img_mlp\.(.+)", r"decoder.head.image_out.\1"),
        (r"pts_bbox_head\.fine_mlp\.(.+)", r"decoder.head.fine_mlp.\1"),
    )  # fmt: skip
    return [Rule(a, b) for a, b in pairs]


def _fusion_render_rules() -> list[Rule]:
    pairs = (
        # BiFuser_N's con_enc (two 3³ conv-BN-ReLU) is GSFusion's conv reduce.
        (r"occ_fuser\.con_enc\.(.+)", r"fusion.reduce.\1"),
        # nerf_mlp.py's MLPs: sigma (one hidden layer), rgb (three).
        (r"sigma_head\.hidden_layers\.0\.(.+)", r"render.density.\1"),
        (r"sigma_head\.output_layer\.(.+)", r"render.density2.\1"),
        (r"rgb_head\.output_layer\.(.+)", r"render.colour4.\1"),
    )
    rules = [Rule(a, b) for a, b in pairs]
    rules.append(Rule(r"rgb_head\.hidden_layers\.([012])\.(.+)",
                      lambda m: f"render.colour{int(m[1]) + 1}.{m[2]}"))  # fmt: skip
    return rules


def authors_rules(cfg: CoOccConfig) -> list[Rule]:
    """Every renaming rule for ``cfg``'s model, first match wins."""
    return [
        *_backbone_rules(),
        *_neck_rules(cfg),
        *_depthnet_rules(),
        *_lidar_rules(),
        *_decoder_rules(),
        *_fusion_render_rules(),
    ]


# Their DepthNet's camera vector (ViewTransformerLSSBEVDepth.py get_mlp_input): coocc's 22
# entries are theirs without the BEV augmentation's five (indices 10–14), whose values at
# the identity augmentation are _BDA_IDENTITY.
_KEPT_CAMERA_ENTRIES = (*range(10), *range(15, 27))
_BDA_ENTRIES = tuple(range(10, 15))
_BDA_IDENTITY = (1.0, 0.0, 0.0, 1.0, 1.0)


class _Conversion:
    """One conversion's bookkeeping: their tensors not yet used, coocc's keys filled."""

    def __init__(self, theirs: Mapping[str, torch.Tensor], expected: Mapping[str, torch.Tensor]):
        self.left = dict(theirs)
        self.expected = expected
        self.out: dict[str, torch.Tensor] = {}

    def take(self, key: str, shape: tuple[int, ...] | None = None) -> torch.Tensor:
        """Their tensor ``key``, checked to be ``shape`` when given."""
        if key not in self.left:
            raise ConversionError(f"the checkpoint has no {key!r}, which coocc's model needs")
        value = self.left.pop(key)
        if shape is not None and tuple(value.shape) != shape:
            raise ConversionError(f"{key} {tuple(value.shape)}: expected {shape}")
        return value

    def put(self, key: str, value: torch.Tensor, source: str) -> None:
        if key not in self.expected:
            raise ConversionError(f"{source}: coocc's model has no {key!r} to receive it")
        if key in self.out:
            raise ConversionError(f"{source}: coocc's {key!r} is already filled by another key")
        want = self.expected[key]
        if tuple(value.shape) != tuple(want.shape):
            raise ConversionError(
                f"{source} {tuple(value.shape)}: coocc's {key!r} is {tuple(want.shape)} "
                "(the checkpoint's config differs from the preset's)"
            )
        self.out[key] = value.detach().to(want.dtype).clone()


def _check_geometry(c: _Conversion, cfg: CoOccConfig) -> None:
    """Their LSS grid (dx, bx, nx: voxel size, first centre, counts) and frustum, frozen
    tensors that coocc computes from the config: checked, not copied."""
    p = "img_view_transformer."
    if p + "nx" not in c.left:
        return
    size, lo = cfg.fused_voxel_size, cfg.grid.pc_range[:3]
    want = {
        "dx": torch.tensor([size] * 3),
        "bx": torch.tensor([v + size / 2 for v in lo]),
        "nx": torch.tensor(cfg.fused_shape, dtype=torch.float64),
    }
    for name, value in want.items():
        got = c.take(p + name).double()
        if got.shape != value.shape or not torch.allclose(got, value.double(), atol=1e-4):
            raise ConversionError(
                f"{p}{name} = {got.flatten()[:6].tolist()}: the checkpoint's camera grid is "
                f"not the preset's ({name} {value.tolist()}; fused voxel {size} m over "
                f"{list(cfg.grid.pc_range)})"
            )
    # Their frustum (create_frustum): (D, H/s, W/s, 3) of (u, v, depth), the depths
    # arange(*dbound), the pixels linspace(0, size − 1, size // s) across the input image.
    h, w = cfg.camera.image_size
    stride = cfg.camera.feature_stride
    axes = (
        torch.arange(*cfg.camera.depth_bins, dtype=torch.float64),
        torch.linspace(0, h - 1, h // stride, dtype=torch.float64),
        torch.linspace(0, w - 1, w // stride, dtype=torch.float64),
    )
    shape = (*(len(a) for a in axes), 3)
    frustum = c.take(p + "frustum").double()
    fits = tuple(frustum.shape) == shape
    if fits:
        lines = (frustum[:, 0, 0, 2], frustum[0, :, 0, 1], frustum[0, 0, :, 0])
        fits = all(torch.allclose(g, a, atol=1e-3) for g, a in zip(lines, axes, strict=True))
    if not fits:
        raise ConversionError(
            f"{p}frustum {tuple(frustum.shape)}: not the preset's camera (depths "
            f"{list(cfg.camera.depth_bins)} m, image {h} × {w} at stride {stride}: {shape})"
        )


def _depthnet_camera_vector(c: _Conversion) -> None:
    """Their BatchNorm1d(27) and the two MLPs' first layers (C, 27) → coocc's 22-entry
    camera_norm and (C, 22) layers, the five BEV-augmentation columns folded into the
    biases at the identity augmentation."""
    src, dst = "img_view_transformer.depth_net.", "camera.view.depthnet."
    kept = list(_KEPT_CAMERA_ENTRIES)
    names = ("weight", "bias", "running_mean", "running_var")
    bn = {n: c.take(f"{src}bn.{n}", (27,)) for n in names}
    for name, value in bn.items():
        c.put(f"{dst}camera_norm.{name}", value[kept], f"{src}bn.{name}")
    tracked = f"{src}bn.num_batches_tracked"
    c.put(f"{dst}camera_norm.num_batches_tracked", c.take(tracked, ()), tracked)
    eps = 1e-5  # nn.BatchNorm1d's default, theirs and coocc's
    bda = list(_BDA_ENTRIES)
    x = torch.tensor(_BDA_IDENTITY, dtype=torch.float64)
    mean, var = bn["running_mean"][bda].double(), bn["running_var"][bda].double()
    normed = (x - mean) / torch.sqrt(var + eps) * bn["weight"][bda].double()
    normed = normed + bn["bias"][bda].double()
    for branch in ("depth", "context"):
        width = c.expected[f"{dst}{branch}_mlp.0.weight"].shape[0]
        w = c.take(f"{src}{branch}_mlp.fc1.weight", (width, 27))
        b = c.take(f"{src}{branch}_mlp.fc1.bias", (width,))
        folded = b.double() + w[:, bda].double() @ normed
        c.put(f"{dst}{branch}_mlp.0.weight", w[:, kept], f"{src}{branch}_mlp.fc1.weight")
        c.put(f"{dst}{branch}_mlp.0.bias", folded, f"{src}{branch}_mlp.fc1.bias")


def _fusion_gate(c: _Conversion) -> None:
    """Their one knn_enc Linear(k·C → C) → coocc's shared gate Linear(k·C + k → C): the k
    neighbour-mask columns zero (theirs has no mask)."""
    src, dst = "occ_fuser.knn_enc.0.", "fusion.lidar_gate.linear."
    if src + "weight" not in c.left:
        return
    want = c.expected.get(dst + "weight")
    if want is None:
        raise ConversionError(f"{src}weight: coocc's model has no {dst}weight to receive it")
    channels = want.shape[0]
    k = want.shape[1] // (channels + 1)  # coocc's (C, k·C + k)
    w = c.take(src + "weight", (channels, k * channels))
    c.put(dst + "weight", torch.cat([w, w.new_zeros(channels, k)], 1), src + "weight")
    c.put(dst + "bias", c.take(src + "bias", (channels,)), src + "bias")


def _lidar_input(c: _Conversion) -> None:
    """Their input stage: SubM conv (with bias) → GroupNorm(16 groups, 16 channels) → ReLU
    on (N, C) voxel features. With one channel a group, every voxel's normalised value is
    0, so the stage outputs ReLU(β) whatever its conv: coocc's (4 groups) computes the
    same with its conv zeroed and their GN affine copied."""
    src, dst = "pts_middle_encoder.conv_input.", "lidar.input."
    if src + "0.weight" not in c.left:
        return
    for name in ("weight", "bias"):
        want = c.expected[f"{dst}0.{name}"]
        # Their conv, (out, kz, ky, kx, in), has no effect on their output (see above).
        shape = tuple(want.shape)
        theirs = shape if name == "bias" else (shape[0], *shape[1:4][::-1], shape[4])
        c.take(f"{src}0.{name}", theirs)
        c.put(f"{dst}0.{name}", torch.zeros_like(want), f"{src}0.{name}")
        c.put(f"{dst}1.{name}", c.take(f"{src}1.{name}"), f"{src}1.{name}")


def _unused_buffers(c: _Conversion) -> None:
    """Their NeRF MLPs' positional-encoder frequencies: a buffer their forward never reads."""
    for head in ("sigma_head", "rgb_head"):
        c.left.pop(f"{head}.posi_encoder.scales", None)


def convert(theirs: Mapping[str, torch.Tensor], cfg: CoOccConfig) -> dict[str, torch.Tensor]:
    """Their state dict → a state dict of ``CoOcc(cfg)`` that loads strictly; every key of
    theirs used exactly once, every key of coocc's filled exactly once."""
    from coocc.models.coocc import CoOcc

    expected = CoOcc(cfg, load_pretrained=False).state_dict()
    c = _Conversion(theirs, expected)
    _check_geometry(c, cfg)
    if "img_view_transformer.depth_net.bn.weight" in c.left:
        _depthnet_camera_vector(c)
    _fusion_gate(c)
    _lidar_input(c)
    _unused_buffers(c)
    rules = [(re.compile(r.pattern), r) for r in authors_rules(cfg)]
    for key in list(c.left):
        for pattern, rule in rules:
            match = pattern.fullmatch(key)
            if match is not None:
                target, value = rule.key(match), c.take(key)
                want = c.expected.get(target)
                if want is not None and value.ndim != want.ndim:  # before a transform indexes it
                    raise ConversionError(
                        f"{key} {tuple(value.shape)}: coocc's {target!r} is {tuple(want.shape)}"
                    )
                c.put(target, rule.transform(value) if rule.transform else value, key)
                break
        else:
            raise ConversionError(f"{key}: no counterpart in coocc's {cfg.name!r} model")
    missing = [k for k in expected if k not in c.out]
    if missing:
        raise ConversionError(
            f"coocc's {missing[0]!r} has no counterpart in the checkpoint "
            f"({len(missing)} of coocc's keys unfilled)"
        )
    return c.out


def convert_file(path: Path, config: str, out: Path) -> int:
    """Converts the checkpoint at ``path`` for ``config`` (a preset or config file) and
    writes a coocc checkpoint (model and config, as ``coocc eval`` reads) to ``out``,
    atomically. Returns the number of tensors written."""
    from coocc.config import dump_config, load_config
    from coocc.training.checkpoint import save_atomic

    cfg = load_config(config)
    theirs = read_state_dict(path)
    try:
        state = convert(theirs, cfg)
    except ConversionError as e:
        raise ConversionError(f"{path}: {e}") from None
    save_atomic({"model": state, "config": dump_config(cfg), "converted_from": str(path)}, out)
    return len(state)
