"""The typed, validated configuration of a Co-Occ model and its training.

Every derived value (grid shapes, the LiDAR sparse shape and its stride to the fused
grid, the number of depth bins, the rendering range) is a property computed from the
range and voxel sizes, never a second number to keep in sync. Unknown keys are errors
that list the valid ones. Presets are named by :data:`PRESETS`; a run can start from a
preset or a TOML/JSON file and change single values with ``key.sub=value`` overrides.
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, cast

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from coocc import grids
from coocc.class_weights import official_table_error
from coocc.labels import KITTI_CLASSES, OCC3D_CLASSES
from coocc.ops.voxelize import grid_shape
from coocc.preset_names import PRESET_NAMES

Range6 = tuple[float, float, float, float, float, float]

# Constrained field types: a value outside them is a ConfigError naming the key.
Positive = Annotated[int, Field(gt=0)]
NonNegative = Annotated[int, Field(ge=0)]
PositiveFloat = Annotated[float, Field(gt=0)]
NonNegativeFloat = Annotated[float, Field(ge=0)]


def depth_bin_count(depth_bins: tuple[float, float, float]) -> int:
    """Bins of a (min, max, step) depth range: ``round((max - min) / step)``."""
    lo, hi, step = depth_bins
    return round((hi - lo) / step)


class ConfigError(ValueError):
    """A configuration that cannot be built: the message says which key and why."""


class _Section(BaseModel):
    # NaN and infinities are refused in every float field (JSON and TOML both allow them).
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    @model_validator(mode="before")
    @classmethod
    def _known_keys(cls, data: Any) -> Any:
        if isinstance(data, dict):
            unknown = sorted(set(data) - set(cls.model_fields))
            if unknown:
                raise ValueError(
                    f"unknown key(s) {unknown} in {cls.__name__}; valid keys: "
                    f"{sorted(cls.model_fields)}"
                )
        return data


class GridConfig(_Section):
    """The volume and the ground-truth grid."""

    dataset: Literal["nuscenes", "occ3d", "kitti"] = "nuscenes"
    """``nuscenes``: SurroundOcc / nuScenes-Occupancy GT (LiDAR frame, 16 classes);
    ``occ3d``: Occ3D-nuScenes (ego frame, 17 classes: "others" is 17); ``kitti``."""
    pc_range: Range6 = grids.SURROUNDOCC.pc_range
    occ_voxel_size: PositiveFloat = grids.SURROUNDOCC.voxel_size
    num_classes: Annotated[int, Field(ge=1, le=254)] = 16  # 1..N; 0 is free, 255 ignore

    @model_validator(mode="after")
    def _ordered_range(self) -> GridConfig:
        lo, hi = self.pc_range[:3], self.pc_range[3:]
        if any(h <= low for low, h in zip(lo, hi, strict=True)):
            raise ValueError(
                f"pc_range: each upper bound must exceed its lower bound, got {self.pc_range}"
            )
        return self

    @property
    def occ_shape(self) -> tuple[int, int, int]:
        return grid_shape([self.occ_voxel_size] * 3, self.pc_range)


class CameraConfig(_Section):
    enabled: bool = True
    backbone: Literal["resnet18", "resnet50", "resnet101"] = "resnet50"
    pretrained: str | None = None
    """``"imagenet"``: torchvision's ImageNet weights of the backbone (its download cache);
    a path: a local state dict of the torchvision ResNet; null: random initialisation."""
    image_size: tuple[Annotated[int, Field(ge=32)], Annotated[int, Field(ge=32)]] = (256, 704)
    """(H, W) network input; at least 32 pixels each (two stride-16 feature cells)."""
    neck: Literal["fpn", "secondfpn"] = "fpn"
    """``fpn``: a top-down FPN over C3–C5 at one level; ``secondfpn``: C2–C5 each resampled
    to the feature stride and concatenated (4 × fpn_channels, the authors' neck)."""
    fpn_channels: Positive = 256
    neck_norm: Literal["torch", "second"] = "torch"
    """The secondfpn neck's BatchNorm: ``torch`` PyTorch's defaults (eps 1e-5, momentum
    0.1); ``second`` mmdet3d SECONDFPN's default norm_cfg (eps 1e-3, momentum 0.01), the
    authors' (the paper presets)."""
    feature_stride: Literal[4, 8, 16] = 16  # the level the view transform lifts (4: secondfpn)
    depthnet: Literal["simple", "bevdepth"] = "simple"
    """``simple``: 3×3 conv-BN-ReLU + 1×1; ``bevdepth``: BEVDepth's DepthNet (camera-parameter
    MLP and SE gates, residual blocks, ASPP, deformable conv), the authors' choice."""
    depthnet_channels: Positive = 512  # the bevdepth DepthNet's width
    depth_bins: tuple[float, float, float] = (2.0, 58.0, 0.5)  # (min, max, step) metres
    channels: Positive = 128
    volume_layers: NonNegative = 0  # 3³ conv-BN-ReLU blocks on the camera volume
    depth_topk: NonNegative = 0
    """Splat only each ray's k most likely depth bins (0: the whole distribution, the
    paper's LSS): the camera volume is then empty where no ray puts a surface, and
    GSFusion's radius can bind (docs/design.md §10)."""
    image_scale: Literal["imagenet", "unit"] = "imagenet"
    """The backbone's input from RGB in [0, 1]: ``imagenet`` normalised by ImageNet's mean
    and std (what torchvision's weights were trained on); ``unit`` as it is (the authors'
    loaders: RGB / 255, the normalisation commented out)."""
    channel_order: Literal["rgb", "bgr"] = "rgb"
    """``bgr``: the channels reversed after scaling (the authors' nuScenes loader reads
    images with OpenCV)."""
    frozen_stem: bool = False
    """The ResNet stem (conv1, bn1) kept as initialised, bn1 in eval mode: mmdet's
    ``frozen_stages=0``, the authors' configs."""
    input: Literal["rgb", "oracle"] = "rgb"
    """``oracle``: the test bed's per-pixel GT classes (``semantic/CAM/*.png``), one-hot,
    in place of RGB — the positive control's camera (docs/design.md §10)."""

    @model_validator(mode="after")
    def _stride_needs_neck(self) -> CameraConfig:
        if self.feature_stride == 4 and self.neck != "secondfpn":
            raise ValueError("feature_stride: 4 needs neck = 'secondfpn' (the FPN has no C2)")
        return self

    @property
    def num_depth_bins(self) -> int:
        return depth_bin_count(self.depth_bins)


class LidarConfig(_Section):
    enabled: bool = True
    encoder: Literal["pooled", "sparse", "second"] = "pooled"
    """``pooled``: per-voxel encodings max-pooled into the fused grid, two dense 3³ convs
    (tiny and demo configs); ``sparse``: the authors' SparseLiDAREnc8x-style sparse
    encoder on the LiDAR voxel grid (coocc.sparse), one stride-2 stage per halving;
    ``second``: their LiDAR-only model's SparseEncoderHD + SECOND3D + SECOND3DFPN (three
    halvings: the LiDAR voxel is 1/8 of the fused voxel)."""
    encoder_backend: Literal["coocc", "spconv"] = "coocc"
    """Who runs the sparse encoders' convolutions: ``coocc`` (coocc.sparse, trains on CPU
    and CUDA) or ``spconv`` (spconv 2.x's kernels, the same parameters; training needs its
    CUDA build, its CPU build runs inference only)."""
    base_channels: Positive = 16  # sparse: the input conv's width, doubled each stage
    voxel_size: PositiveFloat = 0.125
    max_points_per_voxel: Positive = 10
    max_voxels_train: Positive = 90_000
    max_voxels_test: Positive = 120_000
    sweeps: Positive = 10
    """Scans read per sample: the key frame's and its ``sweeps − 1`` earlier sweeps (the
    authors' ``sweeps_num = 10`` is 11 scans)."""
    point_features: Literal["xyzit", "xyzt", "xyzi"] = "xyzit"
    """What each point gives its voxel's mean: ``xyzit`` x, y, z, intensity and the sweep's
    time (s, ≤ 0); ``xyzt`` x, y, z and Δt = the key frame's time − the sweep's (s, ≥ 0),
    mmdetection3d's multi-sweep ``use_dim=[0, 1, 2, 4]``, the authors' 4 nuScenes input
    channels; ``xyzi`` x, y, z, intensity (their SemanticKITTI scans, ``use_dim=4``)."""
    channels: Positive = 128

    @property
    def point_feature_count(self) -> int:
        return len(self.point_features)


class FusionConfig(_Section):
    kind: Literal["concat", "weighted", "gsfusion"] = "gsfusion"
    """``gsfusion``: the paper's; ``concat``: OpenOccupancy's ConvFuser; ``weighted``:
    OpenOccupancy's VisFuser (per-modality encoders and a visibility gate)."""
    k: Positive = 2
    radius: PositiveFloat = 2.0  # in fused-grid voxels
    activation: Literal["none", "relu", "sigmoid"] = "relu"
    """GSFusion's gate ω = act(Linear(neighbours)); ``none`` is the paper's Eq. 1 as written."""
    two_way: bool = False  # also gate the camera voxels by their LiDAR neighbours
    shared_gate: bool = False
    """two_way: one gate for both directions (the authors' single ``knn_enc``,
    ``bifuser_n.py``); false: a second gate for the camera voxels."""
    reduce: Literal["linear", "conv"] = "linear"
    """GSFusion's output layer: ``linear`` a 1×1 conv; ``conv`` two 3³ conv-BN-ReLU (the
    authors' code)."""


class DecoderConfig(_Section):
    kind: Literal["light", "openoccupancy"] = "light"
    """``light``: a two-scale encoder-decoder (tiny and demo configs); ``openoccupancy``:
    OpenOccupancy's 3D ResNet, FPN3D and occupancy head, the paper's."""
    channels: Positive = 128  # the light decoder's width
    cascade_ratio: Positive = 2  # fused grid = GT grid / cascade_ratio
    max_refine: NonNegative | None = 60_000
    """light: most coarse voxels refined per batch (null: every candidate)."""
    refine_threshold: Annotated[float, Field(gt=0, lt=1)] = 0.5
    """light, inference: the coarse voxels whose predicted occupancy 1 − p(free) exceeds
    this are refined (training refines every one holding GT occupancy as well). The
    coarse head learns the share of its children that are occupied, so at 0.5 a coarse
    voxel less than half filled (a pole, a bicycle, a wall's edge) keeps its parent's
    logits, which say free; lower values refine those too, up to ``max_refine``."""
    point_evidence: bool = False
    """light: each refined child also reads log(1 + LiDAR points inside it), the GT-grid
    evidence the fused grid pools away (needs the LiDAR branch)."""
    stage_channels: tuple[Positive, ...] = (128, 256, 512, 1024)
    """openoccupancy: the 3D ResNet's stage widths (one stage each, stride 1 then 2)."""
    blocks_per_stage: Positive = 2  # openoccupancy: basic blocks per stage (ResNet-18's)
    fpn_channels: Positive = 256  # openoccupancy: FPN3D width (the head works at half)
    fine_topk: NonNegative = 15_000
    """openoccupancy, training: at most this many predicted-occupied coarse voxels are
    refined, drawn at random (0: all)."""
    sample_from_image: bool = True  # openoccupancy: fine points also read image features
    refine: bool = True
    """Cascade refinement (both decoders); off, the coarse logits are trilinearly upsampled
    to the GT grid (the authors' LiDAR-only model, :data:`LIDAR_ONLY_MODEL`)."""


DepthLossForm = Literal["l1", "mse_bins"]
"""L_rd's forms (``render.depth_loss``)."""


class RenderConfig(_Section):
    enabled: bool = True
    downsample: Positive = 16
    n_samples: Annotated[int, Field(ge=2)] = 112
    lambda_color: NonNegativeFloat = 1.0
    lambda_depth: NonNegativeFloat = 1.0
    depth_loss: DepthLossForm = "l1"
    """L_rd's form. ``l1``: the paper's (Eq. 9), the mean absolute depth error in metres.
    ``mse_bins``: the authors' (``coocc_ray.py``, ``F.mse_loss(depth / D, depth_gt / D)``
    with depths in frustum bins), the mean squared error of depth over the frustum's span
    far − near (D bins): an error of e metres costs (e / span)², 1/56² per metre² on
    nuScenes' 2–58 m, where L1 costs e."""
    lambda_opacity: NonNegativeFloat = 0.0
    head_width: Positive = 32  # the density and colour MLPs' hidden width (authors: 256)
    density_hidden_layers: NonNegative = 0  # before the σ output (authors: 1)
    colour_hidden_layers: Positive = 2  # before the sigmoid RGB output (authors: 3)
    xavier_init: bool = False
    """Xavier-uniform weights and zero biases in both heads (the authors' ``nerf_mlp.py``);
    false: PyTorch's default initialisation."""


class LossConfig(_Section):
    ce: NonNegativeFloat = 1.0
    lovasz: NonNegativeFloat = 1.0
    sem_scal: NonNegativeFloat = 0.0
    geo_scal: NonNegativeFloat = 0.0
    depth: NonNegativeFloat = 1.0
    depth_kind: Literal["ce", "kld"] = "ce"
    """The DepthNet loss: ``ce`` cross-entropy with the bin of each feature cell's nearest
    LiDAR depth; ``kld`` OpenOccupancy's KL divergence to a Gaussian around that depth."""
    depth_sigma: PositiveFloat = 0.5  # kld: the target's std, metres (OpenOccupancy's 0.5)
    class_weights: Literal["official", "inverse_log_frequency", "none"] = "inverse_log_frequency"
    """``official``: OpenOccupancy's 1 / ln(f + 0.001) of the dataset's published class
    frequencies; ``inverse_log_frequency``: 1 / ln(f + 1.02) of the training set's counts."""
    coarse: bool = True  # also supervise the coarse (fused-grid) prediction
    normalise: bool = False
    """The authors' ``loss_norm``: each occupancy and depth term divided by its own
    (detached) value, so each contributes a unit-size gradient signal."""


class OptimConfig(_Section):
    lr: PositiveFloat = 1e-4
    weight_decay: NonNegativeFloat = 0.01
    norm_decay: bool = True
    """false: no weight decay on normalisation layers' parameters (the authors'
    ``norm_decay_mult=0``)."""
    epochs: Positive = 24
    milestones: tuple[Positive, ...] = (20, 23)
    gamma: PositiveFloat = 0.1
    schedule: Literal["step", "cosine"] = "step"
    """``step``: × gamma at each milestone epoch; ``cosine``: mmcv's CosineAnnealing by epoch
    down to min_lr_ratio × lr (OpenOccupancy's)."""
    min_lr_ratio: Annotated[float, Field(ge=0, lt=1)] = 1e-3  # cosine: the last epoch's rate
    warmup_steps: NonNegative = 0  # linear warm-up over the first optimiser steps (0: none)
    warmup_ratio: Annotated[float, Field(gt=0, le=1)] = 1.0 / 3.0  # the warm-up's first rate
    backbone_lr_mult: PositiveFloat = 1.0
    """The image backbone's (ResNet) rate × this (OpenOccupancy's ``img_backbone`` lr_mult)."""
    grad_clip: PositiveFloat = 5.0
    batch_size: Positive = 1
    """Without global_batch: samples per micro-step summed over ranks. With it: the most
    samples one rank holds at once."""
    accumulate: Positive = 1  # micro-steps per optimiser step (without global_batch)
    global_batch: Positive | None = None
    """Samples per optimiser step over all ranks (the paper: 8 GPUs × 1). Each rank takes
    global_batch / ranks per step, in micro-batches of at most batch_size, accumulating
    gradients; it must divide into whole micro-batches."""
    amp: bool = True


class DataConfig(_Section):
    """Training-time augmentation and loading (evaluation never augments)."""

    scale_jitter: Annotated[float, Field(ge=0, lt=1)] = 0.0  # ± fraction of the image resize
    image_flip: bool = False
    image_rotation_deg: Annotated[float, Field(ge=0, le=45)] = 0.0
    """± this many degrees of image rotation about the image centre (BEVDet's ``rot``)."""
    bev_flip: bool = False
    image_decode: Literal["exact", "fast", "device"] = "exact"
    """``fast``: a JPEG camera decoded at 1/2, 1/4 or 1/8 size by libjpeg's DCT scaling
    where the network input is no larger (nuScenes 1600×900 at 256×704: 800×450), and
    resized by torch's antialiased uint8 bilinear (within one grey level of Pillow's);
    ``exact``: every pixel decoded and resized by Pillow (the pipeline the stored results
    were trained with, bit for bit). The paper presets, which read nuScenes' JPEGs: fast.
    ``device``: the training loader's workers pass the JPEG files on undecoded and the
    training device decodes and augments them (nvJPEG on a GPU; within one grey level of
    ``fast`` except at a rotated image's black corners) for nuScenes-layout JPEG cameras;
    SemanticKITTI, evaluation and prediction decode as ``fast``."""
    workers: NonNegative | Literal["auto"] = 0
    """DataLoader worker processes; ``"auto"`` (the paper presets'): on CUDA the cores each
    process's share leaves beside it, at most 8, on CPU none."""
    train_mask: Literal["camera", "lidar", "none"] = "camera"
    """Occ3D GT: voxels outside this visibility mask are ignored in training (evaluation
    always scores inside ``mask_camera``, the challenge's metric)."""
    kitti_cameras: tuple[Literal["image_2", "image_3"], ...] = ("image_2",)
    """SemanticKITTI: the colour cameras read, the left (``image_2``) or the stereo pair
    (``image_2``, ``image_3``: the authors' ``camera_used = ['left', 'right']``)."""
    kitti_pre2020_voxels: bool = False
    """SemanticKITTI voxel files downloaded before 2020-08-24 sit one voxel up
    (semantic-kitti-api issue 49); true shifts them back on load."""


class TrainConfig(_Section):
    """The run around the optimiser: seeding, logging, evaluation and checkpoint cadence."""

    seed: NonNegative = 0
    max_steps: NonNegative = 0  # stop after this many optimiser steps (0: run all epochs)
    time_limit_s: NonNegativeFloat = 0.0  # stop after the step crossing this training time
    log_every: Positive = 1  # optimiser steps between JSONL / TensorBoard records
    eval_every: NonNegative = 1  # epochs between evaluations (0: only at the end)
    checkpoint_every: NonNegative = 0  # optimiser steps between checkpoints (0: per epoch)


class CoOccConfig(_Section):
    name: str = "custom"
    grid: GridConfig = GridConfig()
    camera: CameraConfig = CameraConfig()
    lidar: LidarConfig = LidarConfig()
    fusion: FusionConfig = FusionConfig()
    decoder: DecoderConfig = DecoderConfig()
    render: RenderConfig = RenderConfig()
    loss: LossConfig = LossConfig()
    optim: OptimConfig = OptimConfig()
    data: DataConfig = DataConfig()
    train: TrainConfig = TrainConfig()

    # --- derived -------------------------------------------------------------------------

    @property
    def fused_voxel_size(self) -> float:
        """Voxel of the fused (and LSS) volume: the GT voxel × the cascade ratio."""
        return self.grid.occ_voxel_size * self.decoder.cascade_ratio

    @property
    def fused_shape(self) -> tuple[int, int, int]:
        return grid_shape([self.fused_voxel_size] * 3, self.grid.pc_range)

    @property
    def lidar_sparse_shape(self) -> tuple[int, int, int]:
        return grid_shape([self.lidar.voxel_size] * 3, self.grid.pc_range)

    @property
    def lidar_stride(self) -> int:
        """Downsampling of the LiDAR encoder from its voxels to the fused grid."""
        return round(self.fused_voxel_size / self.lidar.voxel_size)

    @property
    def render_range(self) -> tuple[float, float]:
        """(near, far) of the rendering samples: the camera depth-bin range."""
        lo, hi, _ = self.camera.depth_bins
        return lo, hi

    @property
    def branch(self) -> Literal["camera", "lidar", "fused"]:
        if self.camera.enabled and self.lidar.enabled:
            return "fused"
        return "camera" if self.camera.enabled else "lidar"

    @model_validator(mode="after")
    def _consistent(self) -> CoOccConfig:
        if not (self.camera.enabled or self.lidar.enabled):
            raise ValueError("camera.enabled / lidar.enabled: at least one branch is needed")
        if self.branch == "fused" and self.camera.channels != self.lidar.channels:
            raise ValueError(
                f"camera.channels / lidar.channels: fusion needs equal channels, got "
                f"{self.camera.channels} and {self.lidar.channels}"
            )
        occ, fused = self.grid.occ_shape, self.fused_shape
        if any(o != f * self.decoder.cascade_ratio for o, f in zip(occ, fused, strict=True)):
            raise ValueError(
                f"decoder.cascade_ratio: {self.decoder.cascade_ratio} does not divide the GT "
                f"grid {occ} into whole fused voxels ({fused})"
            )
        if self.lidar.enabled:
            ratio = self.fused_voxel_size / self.lidar.voxel_size
            if abs(ratio - round(ratio)) > 1e-6 or round(ratio) & (round(ratio) - 1):
                raise ValueError(
                    f"lidar.voxel_size: the fused voxel ({self.fused_voxel_size} m) must be a "
                    f"power-of-two multiple of the LiDAR voxel ({self.lidar.voxel_size} m)"
                )
        if self.lidar.enabled and self.lidar.encoder == "second" and self.lidar_stride != 8:
            raise ValueError(
                f"lidar.encoder: 'second' halves the LiDAR grid three times; the fused voxel "
                f"({self.fused_voxel_size} m) must be 8 LiDAR voxels ({self.lidar.voxel_size} m)"
            )
        lo, hi, step = self.camera.depth_bins
        if not (
            0 < lo < hi and step > 0 and math.isclose((hi - lo) / step, self.camera.num_depth_bins)
        ):
            raise ValueError(
                f"camera.depth_bins: (min, max, step) = {self.camera.depth_bins} must give a "
                "whole number of bins"
            )
        if self.decoder.point_evidence and not (
            self.lidar.enabled and self.decoder.kind == "light" and self.decoder.refine
        ):
            raise ValueError(
                "decoder.point_evidence: reads LiDAR points in the light decoder's refinement; "
                "it needs lidar.enabled = true, decoder.kind = 'light' and decoder.refine = true"
            )
        if self.optim.global_batch is not None and self.optim.accumulate != 1:
            raise ValueError(
                "optim.accumulate: with optim.global_batch set, accumulation follows from "
                "the global batch and the rank count; leave accumulate at 1"
            )
        if self.camera.depthnet == "bevdepth" and self.camera.depthnet_channels % 4:
            raise ValueError(
                f"camera.depthnet_channels: {self.camera.depthnet_channels} is not a multiple "
                "of 4 (the bevdepth DepthNet's deformable conv has 4 channel groups)"
            )
        if self.loss.class_weights == "official":
            error = official_table_error(self.grid.dataset, self.grid.num_classes)
            if error is not None:
                raise ValueError(f"loss.class_weights: {error}")
        if self.optim.milestones and max(self.optim.milestones) > self.optim.epochs:
            raise ValueError("optim.milestones: a milestone lies after the last epoch")
        return self


@dataclass(frozen=True)
class ConfigKey:
    """One key of :class:`CoOccConfig` by its dotted path (``"camera.depth_topk"``), checked
    against the schema when it is made: a misspelt key fails where it is written, not
    when the code that reads it first runs."""

    path: str

    def __post_init__(self) -> None:
        model: type[BaseModel] = CoOccConfig
        parts = self.path.split(".")
        for i, part in enumerate(parts):
            field = model.model_fields.get(part)
            if field is None:
                raise ConfigError(
                    f"config key {self.path!r}: {'.'.join(parts[:i]) or 'the config'} has no "
                    f"key {part!r}; its keys: {sorted(model.model_fields)}"
                )
            kind = field.annotation
            last = i == len(parts) - 1
            is_section = isinstance(kind, type) and issubclass(kind, BaseModel)
            if not last and not is_section:
                raise ConfigError(f"config key {self.path!r}: {part!r} is a value, not a section")
            if last and is_section:
                raise ConfigError(f"config key {self.path!r}: names a section, not a value")
            if is_section:
                model = cast(type[BaseModel], kind)

    @property
    def parts(self) -> tuple[str, ...]:
        return tuple(self.path.split("."))

    def of(self, cfg: CoOccConfig) -> Any:
        """The key's value in ``cfg``."""
        value: Any = cfg
        for part in self.parts:
            value = getattr(value, part)
        return value

    def of_dict(self, dumped: dict[str, Any]) -> Any:
        """The key's value in a dumped config (:func:`dump_config`'s JSON as a dict)."""
        value: Any = dumped
        for part in self.parts:
            value = value[part]
        return value

    def remove_from(self, dumped: dict[str, Any]) -> None:
        section = dumped
        for part in self.parts[:-1]:
            section = section[part]
        del section[self.parts[-1]]

    def __str__(self) -> str:
        return self.path


def config_keys(*paths: str) -> tuple[ConfigKey, ...]:
    return tuple(ConfigKey(p) for p in paths)


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


# The paper's model and recipe (docs/design.md §7 cites each value's source): the authors'
# configs under Rorisis/Co-Occ projects/configs/coocc_nusc/.
_PAPER_MODEL: dict[str, Any] = {
    "data": {"workers": "auto", "image_decode": "fast"},  # they train on a GPU: feed it
    "camera": {
        "pretrained": "imagenet",
        "neck": "secondfpn",
        "fpn_channels": 128,
        "neck_norm": "second",
        "feature_stride": 16,
        "depthnet": "bevdepth",
        "depthnet_channels": 512,
        "depth_bins": (2.0, 58.0, 0.5),
        "channels": 128,
        "image_scale": "unit",
        "channel_order": "bgr",
        "frozen_stem": True,
    },
    "lidar": {
        "encoder": "sparse",
        "base_channels": 16,
        "voxel_size": 0.125,
        "max_points_per_voxel": 10,
        "max_voxels_train": 90_000,
        "max_voxels_test": 120_000,
        "sweeps": 11,
        "point_features": "xyzt",
        "channels": 128,
    },
    "fusion": {
        "kind": "gsfusion",
        "k": 2,
        "radius": 6.0,
        "activation": "relu",
        "two_way": True,
        "reduce": "conv",
        "shared_gate": True,
    },
    "decoder": {
        "kind": "openoccupancy",
        "cascade_ratio": 2,
        "stage_channels": (128, 256, 512, 1024),
        "blocks_per_stage": 2,
        "fpn_channels": 256,
        "fine_topk": 15_000,
        "sample_from_image": True,
    },
    "render": {
        "head_width": 256,
        "density_hidden_layers": 1,
        "colour_hidden_layers": 3,
        "xavier_init": True,
    },
    "loss": {
        "ce": 1.0,
        "lovasz": 1.0,
        "sem_scal": 1.0,
        "geo_scal": 1.0,
        "depth": 1.0,
        "class_weights": "official",
        "coarse": True,
        "normalise": True,
    },
    "optim": {
        "lr": 1e-4,
        "weight_decay": 0.01,
        "norm_decay": False,
        "epochs": 24,
        "milestones": (20, 23),
        "gamma": 0.1,
        "grad_clip": 5.0,
        "batch_size": 1,
        "global_batch": 8,
    },
}


# The single-sensor models, one definition for the presets and the experiments' rows: the
# camera-only model is the fused one without its LiDAR branch; the LiDAR-only model is the
# authors' (coocc_nusc/coocc_lidar.py): no camera branch and no refinement, the coarse
# logits upsampled to the GT grid.
CAMERA_ONLY_MODEL: dict[str, Any] = {"lidar": {"enabled": False}}
LIDAR_ONLY_MODEL: dict[str, Any] = {"camera": {"enabled": False}, "decoder": {"refine": False}}
# The authors' LiDAR-only preset also swaps the encoder (coocc_lidar.py).
_SECOND_ENCODER: dict[str, Any] = {"lidar": {"encoder": "second"}}


def as_overrides(patch: dict[str, Any]) -> tuple[str, ...]:
    """A nested patch as ``key.sub=value`` overrides (values as JSON)."""
    out: list[str] = []
    for key, value in patch.items():
        if isinstance(value, dict):
            out += [f"{key}.{item}" for item in as_overrides(value)]
        else:
            out.append(f"{key}={json.dumps(value)}")
    return tuple(out)


def _paper(name: str, *patches: dict[str, Any]) -> dict[str, Any]:
    """The paper's model and recipe with ``patches`` merged in."""
    out = _merge(_PAPER_MODEL, {"name": name})
    for patch in patches:
        out = _merge(out, patch)
    return out


# What coocc's own presets are for (the others follow a config of the authors').
OWN_PRESETS: dict[str, str] = {
    "tiny-synth": "coocc's CPU model for the synthetic data (the demo's base)",
    "occ3d-tiny": "tiny-synth on Occ3D-nuScenes' grid (coocc synth --preset occ3d-tiny)",
    "kitti-tiny": "tiny-synth on SemanticKITTI's grid (coocc synth --preset kitti)",
    "nusc-sim": "coocc's test-bed model (docs/design.md §10)",
    "nusc-sim-paper": "the paper's architecture at the test bed's size",
}

# The authors' config each paper preset follows (under Rorisis/Co-Occ projects/configs/).
PRESET_SOURCES: dict[str, str] = {
    "nusc-r50-256x704": "coocc_nusc/coocc_multi_r50_256x704.py",
    "nusc-r50-896x1600": "coocc_nusc/coocc_multi_r50_256x704.py at coocc_multi_r101_896x1600.py's "
    "image size (the efficiency table's middle row; no config of theirs)",
    "nusc-r101-896x1600": "coocc_nusc/coocc_multi_r101_896x1600.py",
    "nusc-r101-896x1600-cam": "coocc_nusc/coocc_cam_r101_896x1600.py",
    "nusc-lidar": "coocc_nusc/coocc_lidar.py",
    "openocc-r101": "coocc_nusc/coocc_multi_r101_openoccupancy.py",
    "occ3d-r50-256x704": "coocc_nusc/coocc_multi_r50_256x704.py on Occ3D-nuScenes' grid (no "
    "Occ3D config of theirs; the grid, range and classes are the layout's)",
    "kitti-r50": "the paper's text (IV-A: 30 epochs, lr 1e-4, weight decay 0.01, C = 128) on "
    "the nuScenes configs' model; no cleaned KITTI config is published",
    "openocc-mconet": "OpenOccupancy projects/configs/Cascade-Occupancy-Network/"
    "Multimodal-R50_img1600_cascade_x4.py @ 2d78823a (M-CONet; 15 epochs as its released "
    "models, docs/assets.md)",
    "kitti-r50-authors": "uniocc_kitti/cascade_multi_kitti.py (their SemanticKITTI development "
    "config, commit 380424ac)",
}


def _preset_dicts() -> dict[str, dict[str, Any]]:
    nusc = {"grid": {"dataset": "nuscenes"}}
    r101_full = {"camera": {"backbone": "resnet101", "image_size": (896, 1600)}}
    # SemanticKITTI: its grid and classes, R50 at 384 × 1280, one scan of x, y, z and
    # remission (the authors' KITTI loader: RGB / 255 through PIL, use_dim=4).
    kitti = {
        "grid": {
            "dataset": "kitti",
            "pc_range": grids.SEMANTICKITTI.pc_range,
            "occ_voxel_size": grids.SEMANTICKITTI.voxel_size,
            "num_classes": len(KITTI_CLASSES),
        },
        "camera": {"backbone": "resnet50", "image_size": (384, 1280), "channel_order": "rgb"},
        "lidar": {"voxel_size": 0.1, "sweeps": 1, "point_features": "xyzi"},
    }
    # The paper's text (IV-A): 30 epochs at the nuScenes rate and decay, C = 128. Two
    # images per rank: BEVDepth's DepthNet normalises over the batch of cameras.
    kitti_paper = {"optim": {"epochs": 30, "milestones": (20, 25), "batch_size": 2}}
    test_bed: dict[str, Any] = {
        "name": "nusc-sim",
        "grid": {"dataset": "nuscenes", "occ_voxel_size": 0.5},
        "camera": {
            "backbone": "resnet18",
            "image_size": (225, 400),
            "neck": "secondfpn",
            "fpn_channels": 16,
            "feature_stride": 4,
            "depth_bins": (2.0, 58.0, 1.0),
            "channels": 16,
            "depth_topk": 4,
        },
        "lidar": {
            "voxel_size": 0.25,
            "max_voxels_train": 40_000,
            "max_voxels_test": 40_000,
            "sweeps": 3,
            "channels": 16,
        },
        "decoder": {"channels": 16, "cascade_ratio": 2},
        "render": {"n_samples": 16},
        "loss": {"sem_scal": 1.0, "geo_scal": 1.0},
        "optim": {"lr": 3e-3, "epochs": 6, "milestones": (5,), "batch_size": 1, "amp": False},
        "train": {"eval_every": 0},
    }
    tiny: dict[str, Any] = {
        "name": "tiny-synth",
        "grid": {"dataset": "nuscenes", "occ_voxel_size": 0.5},
        "camera": {
            "backbone": "resnet18",
            "image_size": (128, 224),
            "fpn_channels": 64,
            "depth_bins": (2.0, 58.0, 1.0),
            "channels": 32,
        },
        "lidar": {
            "voxel_size": 0.25,
            "max_voxels_train": 40_000,
            "max_voxels_test": 40_000,
            "sweeps": 3,
            "channels": 32,
        },
        "decoder": {"channels": 32, "cascade_ratio": 2},
        "render": {"n_samples": 32},
        "optim": {"lr": 1e-3, "epochs": 40, "milestones": (30, 36), "batch_size": 2, "amp": False},
    }
    return {
        "tiny-synth": tiny,
        # The CPU model on the other synthetic layouts' grids (coocc synth --preset
        # occ3d-tiny / kitti): the LiDAR voxel keeps tiny-synth's half a GT voxel on Occ3D;
        # on SemanticKITTI's finer grid it is the GT voxel (half would be 16.7 M voxels).
        "occ3d-tiny": _merge(tiny, {
            "name": "occ3d-tiny",
            "grid": {"dataset": "occ3d", "num_classes": len(OCC3D_CLASSES),
                     "occ_voxel_size": grids.OCC3D.voxel_size, "pc_range": grids.OCC3D.pc_range},
            "lidar": {"voxel_size": grids.OCC3D.voxel_size / 2},
        }),
        "kitti-tiny": _merge(tiny, {
            "name": "kitti-tiny",
            "grid": {"dataset": "kitti", "num_classes": len(KITTI_CLASSES),
                     "occ_voxel_size": grids.SEMANTICKITTI.voxel_size,
                     "pc_range": grids.SEMANTICKITTI.pc_range},
            "camera": {"image_size": (96, 320)},
            "lidar": {"voxel_size": grids.SEMANTICKITTI.voxel_size},
        }),
        # The test bed's experiment model (docs/design.md §10): the demo's recipe at the
        # written image size, lifted at stride 4 so a pedestrian 0.6 m wide at 20 m spans
        # 2.4 × 6 feature cells in the front cameras; each ray splats its 4 likeliest bins,
        # so the camera volume is sparse and GSFusion's radius can bind.
        "nusc-sim": test_bed,
        # The paper's architecture at the test bed's size (issue 26, point 12): nusc-sim's
        # data, images and camera geometry, with the authors' DepthNet, sparse LiDAR
        # encoder, two-way shared-gate GSFusion with the conv reduce, OpenOccupancy's
        # decoder and head and their loss recipe, every width cut to what trains here.
        "nusc-sim-paper": _merge(test_bed, {
            "name": "nusc-sim-paper",
            "camera": {"depthnet": "bevdepth", "depthnet_channels": 32,
                       "neck_norm": "second"},
            "lidar": {"encoder": "sparse", "base_channels": 8},
            "fusion": {"two_way": True, "shared_gate": True, "reduce": "conv",
                       "radius": 6.0},
            "decoder": {"kind": "openoccupancy", "stage_channels": (16, 32, 64, 128),
                        "fpn_channels": 32, "fine_topk": 4000},
            "loss": {"class_weights": "official", "normalise": True},
        }),
        "nusc-r50-256x704": _paper(
            "nusc-r50-256x704", nusc,
            {"camera": {"backbone": "resnet50", "image_size": (256, 704)}},
        ),
        "nusc-r50-896x1600": _paper(
            "nusc-r50-896x1600", nusc,
            {"camera": {"backbone": "resnet50", "image_size": (896, 1600)}},
        ),
        "nusc-r101-896x1600": _paper("nusc-r101-896x1600", nusc, r101_full),
        "nusc-r101-896x1600-cam": _paper(
            "nusc-r101-896x1600-cam", nusc, r101_full, CAMERA_ONLY_MODEL
        ),
        "nusc-lidar": _paper("nusc-lidar", nusc, LIDAR_ONLY_MODEL, _SECOND_ENCODER),
        "openocc-r101": _paper(
            "openocc-r101", r101_full,
            {"grid": {"dataset": "nuscenes", "pc_range": grids.NUSC_OCCUPANCY.pc_range,
                      "occ_voxel_size": grids.NUSC_OCCUPANCY.voxel_size},
             "lidar": {"voxel_size": 0.1}, "decoder": {"cascade_ratio": 4}},
        ),
        # OpenOccupancy's multi-modal baseline (docs/design.md §7, fidelity-sources.md 10).
        "openocc-mconet": {
            "name": "openocc-mconet",
            "grid": {"dataset": "nuscenes", "pc_range": grids.NUSC_OCCUPANCY.pc_range,
                     "occ_voxel_size": grids.NUSC_OCCUPANCY.voxel_size},
            "camera": {"backbone": "resnet50", "pretrained": "imagenet", "image_size": (896, 1600),
                       "neck": "secondfpn", "fpn_channels": 128, "feature_stride": 16,
                       "depthnet": "bevdepth", "depthnet_channels": 512,
                       "depth_bins": (2.0, 58.0, 0.5), "channels": 80, "frozen_stem": True},
            "lidar": {"encoder": "sparse", "base_channels": 16, "voxel_size": 0.1,
                      "max_points_per_voxel": 10, "max_voxels_train": 90_000,
                      "max_voxels_test": 120_000, "sweeps": 11, "point_features": "xyzt",
                      "channels": 80},
            "fusion": {"kind": "weighted"},
            "decoder": {"kind": "openoccupancy", "cascade_ratio": 4,
                        "stage_channels": (80, 160, 320, 640), "blocks_per_stage": 2,
                        "fpn_channels": 256, "fine_topk": 10_000, "sample_from_image": True},
            "render": {"enabled": False},
            "loss": {"ce": 1.0, "lovasz": 1.0, "sem_scal": 1.0, "geo_scal": 1.0, "depth": 3.0,
                     "depth_kind": "kld", "class_weights": "official", "coarse": True,
                     "normalise": True},
            "optim": {"lr": 2e-4, "weight_decay": 0.01, "backbone_lr_mult": 0.1,
                      "grad_clip": 35.0, "schedule": "cosine", "warmup_steps": 500,
                      "warmup_ratio": 1.0 / 3.0, "min_lr_ratio": 1e-3, "epochs": 15,
                      "milestones": (), "batch_size": 1, "global_batch": 8},
            "data": {"scale_jitter": 0.11, "image_flip": True, "image_rotation_deg": 5.4,
                     "bev_flip": True, "workers": "auto"},
        },
        "occ3d-r50-256x704": _paper(
            "occ3d-r50-256x704",
            {"grid": {"dataset": "occ3d", "pc_range": grids.OCC3D.pc_range,
                      "occ_voxel_size": grids.OCC3D.voxel_size, "num_classes": len(OCC3D_CLASSES)},
             "camera": {"backbone": "resnet50", "image_size": (256, 704)},
             # The sparse encoder's three stride-2 stages end on the 0.8 m fused grid.
             "lidar": {"voxel_size": 0.1},
             # No published Occ3D class counts: weights from the training split's own.
             "loss": {"class_weights": "inverse_log_frequency"}},
        ),
        "kitti-r50": _paper("kitti-r50", kitti, kitti_paper),
        "kitti-r50-authors": _paper(
            "kitti-r50-authors", kitti,
            # uniocc_kitti/cascade_multi_kitti.py: the stereo pair, numC_Trans 256, a LiDAR
            # grid the sparse encoder's three stride-2 stages bring to the 0.4 m LSS grid
            # (their declared sparse_shape, 1024 cells over 51.2 m), no image sampling in
            # the head, CE × 2, AdamW 1e-3 / 1e-3, clip 20.
            {"camera": {"channels": 256},
             "lidar": {"voxel_size": 0.05, "channels": 256},
             "decoder": {"sample_from_image": False},
             "loss": {"ce": 2.0},
             "data": {"kitti_cameras": ("image_2", "image_3")},
             "optim": {"lr": 1e-3, "weight_decay": 1e-3, "grad_clip": 20.0, "epochs": 30,
                       "milestones": (20, 25), "batch_size": 2}},
        ),
    }  # fmt: skip


PRESETS = tuple(_preset_dicts())
assert PRESETS == PRESET_NAMES, "coocc/preset_names.py must list the presets in order"
assert set(PRESETS) == set(OWN_PRESETS) | set(PRESET_SOURCES), "every preset says what it is"


def _build(data: dict[str, Any], source: str) -> CoOccConfig:
    try:
        return CoOccConfig.model_validate(data)
    except ValidationError as e:
        lines = []
        for err in e.errors():
            where = ".".join(str(p) for p in err["loc"])
            msg = err["msg"].removeprefix("Value error, ")
            key, sep, rest = msg.partition(": ")
            if where and sep and key.isidentifier():
                where, msg = f"{where}.{key}", rest  # a section's own check names its key
            lines.append(f"{where or 'config'}: {msg}")
        raise ConfigError(f"{source}: " + "; ".join(lines)) from None


def parse_override(item: str) -> tuple[list[str], Any]:
    """``"fusion.k=3"`` → (["fusion", "k"], 3). Values are JSON when they parse as JSON
    (numbers, true/false, null, lists), else strings."""
    if "=" not in item:
        raise ConfigError(f"override {item!r}: expected key=value")
    key, raw = item.split("=", 1)
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return key.strip().split("."), value


def load_config(source: str | Path, overrides: Iterable[str] = ()) -> CoOccConfig:
    """A preset name or a ``.toml``/``.json`` file (keys as in :class:`CoOccConfig`; a
    ``preset = "..."`` key starts from that preset), then ``key=value`` overrides."""
    presets = _preset_dicts()
    name = str(source)
    if name in presets:
        data = presets[name]
    else:
        path = Path(source)
        if not path.is_file():
            raise ConfigError(f"config {name!r}: not a preset ({', '.join(PRESETS)}) or a file")
        loaded = _read_config_file(path)
        base = loaded.pop("preset", None)
        if base is not None and base not in presets:
            raise ConfigError(f"{path}: preset: unknown {base!r}; choose from {list(PRESETS)}")
        data = _merge(presets[base] if base else {}, loaded)
    for item in overrides:
        keys, value = parse_override(item)
        patch: dict[str, Any] = {keys[-1]: value}
        for k in reversed(keys[:-1]):
            patch = {k: patch}
        data = _merge(data, patch)
    return _build(data, name)


def _read_config_file(path: Path) -> dict[str, Any]:
    """A TOML or JSON config file as a table; any other content is a ConfigError."""
    if path.suffix not in (".toml", ".json"):
        raise ConfigError(
            f"{path}: a config file is .toml or .json, not {path.suffix or 'no suffix'!r}"
        )
    try:
        text = path.read_text(encoding="utf-8")
        loaded = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"{path}: cannot read the config ({e})") from None
    if not isinstance(loaded, dict):
        raise ConfigError(
            f"{path}: the top level must be a table of keys, got {type(loaded).__name__}"
        )
    return loaded


def dump_config(cfg: CoOccConfig) -> str:
    """JSON of the full configuration (what a run directory keeps)."""
    return cfg.model_dump_json(indent=2)
