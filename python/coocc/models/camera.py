"""Camera branch: torchvision ResNet + a neck (FPN or SECONDFPN) → features at one stride
→ LSS volume."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
import torchvision
from torch import nn

from coocc.config import ConfigError, CoOccConfig
from coocc.models.blocks import conv_norm_act
from coocc.models.image_encoding import ImageEncoding
from coocc.models.lss import LSSViewTransform
from coocc.models.tensor_memo import TensorMemo
from coocc.torch_files import UnreadableTorchFileError, load_plain

_RESNETS = {
    "resnet18": torchvision.models.resnet18,
    "resnet50": torchvision.models.resnet50,
    "resnet101": torchvision.models.resnet101,
}
# torchvision's ImageNet-1K V1 weights, the classic ones (files resnet18-f37072fd.pth,
# resnet50-0676ba61.pth, resnet101-63fe2227.pth; the authors' R101 file resnet101-5d3b4d8f.pth
# is the pre-0.13 torchvision name of the V1 R101, same published top-1 77.374).
_IMAGENET = {
    "resnet18": torchvision.models.ResNet18_Weights.IMAGENET1K_V1,
    "resnet50": torchvision.models.ResNet50_Weights.IMAGENET1K_V1,
    "resnet101": torchvision.models.ResNet101_Weights.IMAGENET1K_V1,
}
# Channels of C2–C5 (strides 4, 8, 16, 32).
_WIDTHS = {
    "resnet18": (64, 128, 256, 512),
    "resnet50": (256, 512, 1024, 2048),
    "resnet101": (256, 512, 1024, 2048),
}


class PretrainedWeightsError(ConfigError, FileNotFoundError):
    """``camera.pretrained`` names no file, or one that is not a plain weights file, or
    ImageNet weights that are neither cached nor downloadable."""


def _read_weights(path: Path) -> dict[str, torch.Tensor]:
    """A state dict saved with ``torch.save``, loaded with ``weights_only=True`` (no code
    from the file runs); anything else is refused with the reason."""
    if not path.is_file():
        raise PretrainedWeightsError(f"camera.pretrained: {path} not found")
    try:
        state = load_plain(path)
    except UnreadableTorchFileError as e:
        raise PretrainedWeightsError(f"camera.pretrained: {path}: {e}") from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise PretrainedWeightsError(f"camera.pretrained: {path} does not hold a state dict")
    return state


def _imagenet_weights(name: str) -> dict[str, torch.Tensor]:
    """torchvision's ImageNet state dict of ``name`` from torch hub's checkpoint cache
    (``$TORCH_HOME/hub/checkpoints``), downloaded there (hash-checked) when missing."""
    url = _IMAGENET[name].url
    cache = Path(torch.hub.get_dir()) / "checkpoints"
    file = cache / url.rsplit("/", 1)[-1]
    if file.is_file():  # a cached or hand-placed file: read without running its code
        return _read_weights(file)
    try:
        state: dict[str, torch.Tensor] = torch.hub.load_state_dict_from_url(
            url, model_dir=str(cache), map_location="cpu", progress=False, check_hash=True,
            weights_only=True,
        )  # fmt: skip
    except (OSError, RuntimeError) as e:  # no network, HTTP errors, a hash mismatch
        reason = (str(e).splitlines() or [type(e).__name__])[0][:200]
        raise PretrainedWeightsError(
            f"camera.pretrained: 'imagenet' needs torchvision's {file.name} ({url}), which "
            f"could not be downloaded ({reason}); no network: place it in {cache} or set "
            "camera.pretrained to a local file or null"
        ) from None
    return state


class _ResNetStages(nn.Module):
    """A torchvision ResNet's stages C2–C5 (strides 4, 8, 16, 32; :attr:`widths` channels),
    the part both necks share; ``pretrained`` is ``"imagenet"``, a state-dict path or None;
    ``in_channels`` other than 3 replaces the stem's first conv (randomly initialised)."""

    def __init__(self, name: str, pretrained: str | None, in_channels: int = 3) -> None:
        super().__init__()
        if name not in _RESNETS:
            raise ValueError(
                f"argument 'name': unknown backbone {name!r}; choose {sorted(_RESNETS)}"
            )
        net = _RESNETS[name](weights=None)
        if pretrained == "imagenet":
            net.load_state_dict(_imagenet_weights(name))
        elif pretrained is not None:
            net.load_state_dict(_read_weights(Path(pretrained)))  # strict: no half-load
        if in_channels != 3:  # not RGB (the oracle camera's one-hot classes): a new stem conv
            net.conv1 = nn.Conv2d(in_channels, 64, 7, stride=2, padding=3, bias=False)
        self.widths = _WIDTHS[name]
        # `stem` ends with layer1 (C2): the parameter names of existing checkpoints.
        self.stem = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool, net.layer1)
        self.c3, self.c4, self.c5 = net.layer2, net.layer3, net.layer4
        self.stem_frozen = False

    def backbone_parameters(self) -> list[nn.Parameter]:
        """The ResNet's parameters (stem through C5; not the neck's)."""
        return [p for m in (self.stem, self.c3, self.c4, self.c5) for p in m.parameters()]

    def freeze_stem(self) -> None:
        """Keeps conv1 and bn1 as initialised (no gradients, bn1's statistics not updated:
        it stays in eval mode), as mmdet's ResNet with ``frozen_stages=0``."""
        self.stem_frozen = True
        for module in (self.stem[0], self.stem[1]):
            for p in module.parameters():
                p.requires_grad_(False)
        self.stem[1].eval()

    def train(self, mode: bool = True) -> _ResNetStages:
        super().train(mode)
        if self.stem_frozen:
            self.stem[1].eval()
        return self

    def stages(
        self, images: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(M, 3, H, W) → C2–C5, (M, widths[i], ⌈H/s⌉, ⌈W/s⌉) for s = 4, 8, 16, 32."""
        c2 = self.stem(images)
        c3 = self.c3(c2)
        c4 = self.c4(c3)
        return c2, c3, c4, self.c5(c4)


class ResNetFPN(_ResNetStages):
    """ResNet stages C3–C5 merged top-down by an FPN into one map at ``stride`` 16 (C4's
    level, refined with C3 brought down) or 8 (C3's level, with C4–C5 brought up)."""

    def __init__(
        self,
        name: str,
        out_channels: int,
        pretrained: str | None = None,
        *,
        stride: int = 16,
        in_channels: int = 3,
    ) -> None:
        super().__init__(name, pretrained, in_channels)
        if stride not in (8, 16):
            raise ValueError(
                f"argument 'stride': {stride}; the FPN output is at stride 8 or 16 (secondfpn: "
                "also 4)"
            )
        self.stride, self.out_channels = stride, out_channels
        _, w3, w4, w5 = self.widths
        self.lat3 = nn.Conv2d(w3, out_channels, 1)
        self.lat4 = nn.Conv2d(w4, out_channels, 1)
        self.lat5 = nn.Conv2d(w5, out_channels, 1)
        self.smooth = nn.Conv2d(out_channels, out_channels, 3, padding=1)
        self.down = nn.Conv2d(out_channels, out_channels, 3, stride=2, padding=1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(M, 3, H, W) → (M, out_channels, H/s, W/s), s = :attr:`stride`."""
        _, c3, c4, c5 = self.stages(images)
        p5 = self.lat5(c5)
        p4 = self.lat4(c4) + F.interpolate(p5, size=c4.shape[-2:], mode="nearest")
        p3 = self.lat3(c3) + F.interpolate(p4, size=c3.shape[-2:], mode="nearest")
        out: torch.Tensor = self.smooth(p4 + self.down(p3) if self.stride == 16 else p3)
        return out


NECK_NORMS = {"torch": (1e-5, 0.1), "second": (1e-3, 0.01)}
"""``camera.neck_norm`` → the secondfpn neck's BatchNorm (eps, momentum)."""


class ResNetSECONDFPN(_ResNetStages):
    """The authors' neck (SECOND's FPN): C2–C5 each resampled to ``stride`` — a strided
    conv for the finer levels, a transposed conv for the coarser ones, a 1×1 conv for the
    level at ``stride``; each with BN + ReLU to ``level_channels`` — and concatenated,
    so :attr:`out_channels` = 4 × level_channels."""

    def __init__(
        self,
        name: str,
        level_channels: int,
        pretrained: str | None = None,
        *,
        stride: int = 16,
        in_channels: int = 3,
        bn_eps: float = 1e-5,
        bn_momentum: float = 0.1,
    ) -> None:
        super().__init__(name, pretrained, in_channels)
        if stride not in (4, 8, 16):
            raise ValueError(
                f"argument 'stride': {stride}; the neck output is at stride 4, 8 or 16"
            )
        self.stride, self.out_channels = stride, 4 * level_channels
        self.resample = nn.ModuleList()
        for width, level_stride in zip(self.widths, (4, 8, 16, 32), strict=True):
            if level_stride <= stride:  # finer (or equal): kernel = stride = the ratio
                k = stride // level_stride
                conv: nn.Module = nn.Conv2d(width, level_channels, k, stride=k, bias=False)
            else:
                k = level_stride // stride
                conv = nn.ConvTranspose2d(width, level_channels, k, stride=k, bias=False)
            self.resample.append(
                nn.Sequential(
                    conv,
                    nn.BatchNorm2d(level_channels, eps=bn_eps, momentum=bn_momentum),
                    nn.ReLU(inplace=True),
                )
            )

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(M, 3, H, W) → (M, 4·level_channels, ⌈H/s⌉, ⌈W/s⌉), s = :attr:`stride`; levels in
        the order C2, C3, C4, C5."""
        levels = self.stages(images)
        # The target size is the backbone level at `stride` (ceil-rounded like the FPN's);
        # when H or W is not a multiple of 32 the others land a cell off: pad or crop.
        h, w = levels[(4, 8, 16, 32).index(self.stride)].shape[-2:]
        out = []
        for x, resample in zip(levels, self.resample, strict=True):
            y = resample(x)
            out.append(F.pad(y, (0, w - y.shape[-1], 0, h - y.shape[-2])))
        return torch.cat(out, dim=1)


@dataclass(frozen=True)
class CameraOutputs:
    """What :class:`CameraBranch` gives for B samples, N cameras.

    Attributes:
        volume: (B, C, X, Y, Z) the camera volume F_I on the fused grid (LiDAR frame).
        depth_logits: (B, N, D, H/s, W/s) DepthNet logits over the depth bins.
        features: (B, N, C', H/s, W/s) the neck's image features (what the occupancy head
            samples at projected fine voxels); C' = :attr:`CameraBranch.feature_channels`.
    """

    volume: torch.Tensor
    depth_logits: torch.Tensor
    features: torch.Tensor


def input_channels(cfg: CoOccConfig) -> int:
    """Channels of the camera input: RGB, or the oracle's one-hot classes 0..N."""
    return 3 if cfg.camera.input == "rgb" else cfg.grid.num_classes + 1


class CameraBranch(nn.Module):
    """Images → ResNet + neck features at ``feature_stride`` → DepthNet → LSS volume on
    the fused grid."""

    def __init__(
        self,
        *,
        backbone: str,
        fpn_channels: int,
        channels: int,
        depth_bins: tuple[float, float, float],
        voxel_size: float,
        pc_range: tuple[float, ...],
        pretrained: str | None = None,
        feature_stride: int = 16,
        volume_layers: int = 0,
        neck: str = "fpn",
        depthnet: str = "simple",
        depthnet_channels: int = 512,
        in_channels: int = 3,
        depth_topk: int = 0,
        encoding: ImageEncoding | None = None,
        frozen_stem: bool = False,
        depth_loss_kind: str = "ce",
        depth_sigma: float = 0.5,
        neck_bn: tuple[float, float] = (1e-5, 0.1),
    ) -> None:
        super().__init__()
        self._reuse: TensorMemo[torch.Tensor] | None = None  # see reusing_image_features
        if depth_loss_kind not in ("ce", "kld"):
            raise ValueError(f"argument 'depth_loss_kind': {depth_loss_kind!r}; choose ce, kld")
        self.depth_bins = depth_bins
        self.depth_loss_kind, self.depth_sigma = depth_loss_kind, depth_sigma
        self.encoding = encoding
        self.encoder: ResNetFPN | ResNetSECONDFPN
        if neck == "fpn":
            self.encoder = ResNetFPN(
                backbone, fpn_channels, pretrained, stride=feature_stride, in_channels=in_channels
            )
        elif neck == "secondfpn":
            self.encoder = ResNetSECONDFPN(
                backbone, fpn_channels, pretrained, stride=feature_stride,
                in_channels=in_channels, bn_eps=neck_bn[0], bn_momentum=neck_bn[1],
            )  # fmt: skip
        else:
            raise ValueError(f"argument 'neck': {neck!r}; choose 'fpn' or 'secondfpn'")
        if frozen_stem:
            self.encoder.freeze_stem()
        self.view = LSSViewTransform(
            in_channels=self.encoder.out_channels,
            channels=channels,
            depth_bins=depth_bins,
            stride=feature_stride,
            voxel_size=voxel_size,
            pc_range=pc_range,
            depthnet=depthnet,
            depthnet_channels=depthnet_channels,
            depth_topk=depth_topk,
        )
        # 3³ conv + BN + ReLU blocks on the splatted volume: they bring its scale (a context
        # vector split over D depth bins) to the LiDAR volume's, and spread each frustum
        # point's feature to the voxels between the sparse frustum rays.
        self.volume_encoder = nn.Sequential(
            *(conv_norm_act(channels, channels) for _ in range(volume_layers))
        )

    @classmethod
    def from_config(cls, cfg: CoOccConfig, *, load_pretrained: bool = True) -> CameraBranch:
        """The branch of ``cfg``; ``load_pretrained=False`` skips ``camera.pretrained``
        (for a model whose weights come from a checkpoint next)."""
        c = cfg.camera
        return cls(
            backbone=c.backbone,
            fpn_channels=c.fpn_channels,
            channels=c.channels,
            depth_bins=c.depth_bins,
            voxel_size=cfg.fused_voxel_size,
            pc_range=tuple(cfg.grid.pc_range),
            pretrained=c.pretrained if load_pretrained else None,
            feature_stride=c.feature_stride,
            volume_layers=c.volume_layers,
            neck=c.neck,
            depthnet=c.depthnet,
            depthnet_channels=c.depthnet_channels,
            in_channels=input_channels(cfg),
            depth_topk=c.depth_topk,
            encoding=ImageEncoding.from_config(c) if c.input == "rgb" else None,
            frozen_stem=c.frozen_stem,
            depth_loss_kind=cfg.loss.depth_kind,
            depth_sigma=cfg.loss.depth_sigma,
            neck_bn=NECK_NORMS[c.neck_norm],
        )

    def forward(
        self,
        images: torch.Tensor,
        intrinsics: torch.Tensor,
        post: torch.Tensor,
        cam_to_lidar: torch.Tensor,
    ) -> CameraOutputs:
        """images (B, N, 3, H, W) RGB in [0, 1], encoded here (:attr:`encoding`), or with
        no encoding the input as it is (the oracle's one-hot classes); intrinsics and post
        (B, N, 3, 3), cam_to_lidar (B, N, 4, 4) → :class:`CameraOutputs`."""
        feats = self._encode(images)
        volume, logits = self.view(feats, intrinsics, post, cam_to_lidar)
        return CameraOutputs(self.volume_encoder(volume), logits, feats)

    def _encode(self, images: torch.Tensor) -> torch.Tensor:
        """(B, N, Cin, H, W) → the neck's (B, N, C', H/s, W/s); inside
        :func:`reusing_image_features`, in eval mode without grad, the last call's for the
        same images."""
        memo = self._reuse if not self.training and not torch.is_grad_enabled() else None
        if memo is not None and (kept := memo.get((images,))) is not None:
            return kept
        b, n = images.shape[:2]
        x = images if self.encoding is None else self.encoding(images)
        flat: torch.Tensor = self.encoder(x.flatten(0, 1))
        feats = flat.view(b, n, *flat.shape[1:])
        if memo is not None:
            memo.put((images,), feats)
        return feats

    def depth_loss(self, logits: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """The DepthNet loss of the (B, N, D, Hf, Wf) bin logits against the nearest
        projected LiDAR depth (B, N, H, W) in each feature cell (cells without LiDAR depth
        in the bins' range do not count; zero when no cell has one). ``ce``
        (:attr:`depth_loss_kind`): cross-entropy with the bin holding that depth; ``kld``
        (OpenOccupancy's): KL(target ‖ softmax) with the target a Gaussian of std
        :attr:`depth_sigma` metres around that depth, integrated over each bin and
        normalised over the bins, averaged over the cells."""
        d, hf, wf = logits.shape[2:]
        lo, _, step = self.depth_bins
        dm = depth.flatten(0, 1)[:, None]
        near = -F.adaptive_max_pool2d(-torch.where(dm > 0, dm, torch.full_like(dm, 1e9)), (hf, wf))
        near = near[:, 0]
        bins = torch.floor((near - lo) / step).long()
        valid = (near < 1e8) & (bins >= 0) & (bins < d)
        if not bool(valid.any()):
            return logits.sum() * 0.0
        flat = logits.flatten(0, 1).permute(0, 2, 3, 1)[valid]
        if self.depth_loss_kind == "ce":
            return F.cross_entropy(flat, bins[valid])
        edges = lo + step * torch.arange(d + 1, device=logits.device, dtype=torch.float64)
        z = (edges[None, :] - near[valid].to(torch.float64)[:, None]) / self.depth_sigma
        mass = torch.diff(torch.special.ndtr(z), dim=1)
        target = (mass / mass.sum(dim=1, keepdim=True)).to(flat.dtype)
        log_p = F.log_softmax(flat.float(), dim=1).to(flat.dtype)
        kl: torch.Tensor = torch.special.xlogy(target, target) - target * log_p
        return kl.sum(dim=1).mean()

    @property
    def feature_channels(self) -> int:
        """Channels of :attr:`CameraOutputs.features` (and the DepthNet's input): the
        neck's, fpn_channels for ``fpn``, 4 × fpn_channels for ``secondfpn``."""
        return self.encoder.out_channels


@contextlib.contextmanager
def reusing_image_features(model: nn.Module, capacity: int = 1) -> Iterator[ImageFeatureMemo]:
    """Inside the block, each :class:`CameraBranch` of ``model`` (in eval mode, without
    grad) gives the neck's features again for images it has encoded in the last
    ``capacity`` distinct calls, unchanged or equal: scoring one sample under several
    conditions that change only its calibration or its LiDAR encodes its images once. The
    block's value clears the memo (call it between samples); it is dropped on leaving,
    with the images and features it held."""
    memos = []
    for branch in (m for m in model.modules() if isinstance(m, CameraBranch)):
        branch._reuse = TensorMemo(capacity)
        memos.append(branch._reuse)
    try:
        yield ImageFeatureMemo(memos)
    finally:
        for branch in (m for m in model.modules() if isinstance(m, CameraBranch)):
            branch._reuse = None


@dataclass(frozen=True)
class ImageFeatureMemo:
    """The memos :func:`reusing_image_features` set, one per camera branch."""

    memos: list[TensorMemo[torch.Tensor]]

    def clear(self) -> None:
        for memo in self.memos:
            memo.clear()
