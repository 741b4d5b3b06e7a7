"""Camera branch: torchvision ResNet + FPN → features at one stride → LSS volume."""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
import torchvision
from torch import nn

from coocc.config import ConfigError, CoOccConfig
from coocc.models.lss import LSSViewTransform
from coocc.torch_files import UnreadableTorchFileError, load_plain

_RESNETS = {
    "resnet18": torchvision.models.resnet18,
    "resnet50": torchvision.models.resnet50,
    "resnet101": torchvision.models.resnet101,
}
_WIDTHS = {
    "resnet18": (128, 256, 512),
    "resnet50": (512, 1024, 2048),
    "resnet101": (512, 1024, 2048),
}


class PretrainedWeightsError(ConfigError, FileNotFoundError):
    """``camera.pretrained`` names no file, or one that is not a plain weights file."""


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


class ResNetFPN(nn.Module):
    """ResNet stages C3–C5 merged top-down by an FPN into one map at stride 16 (C4's)."""

    stride = 16

    def __init__(self, name: str, out_channels: int, pretrained: str | None = None) -> None:
        super().__init__()
        if name not in _RESNETS:
            raise ValueError(
                f"argument 'name': unknown backbone {name!r}; choose {sorted(_RESNETS)}"
            )
        net = _RESNETS[name](weights=None)
        if pretrained is not None:
            net.load_state_dict(_read_weights(Path(pretrained)))  # strict: no half-load
        self.stem = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool, net.layer1)
        self.c3, self.c4, self.c5 = net.layer2, net.layer3, net.layer4
        w3, w4, w5 = _WIDTHS[name]
        self.lat3 = nn.Conv2d(w3, out_channels, 1)
        self.lat4 = nn.Conv2d(w4, out_channels, 1)
        self.lat5 = nn.Conv2d(w5, out_channels, 1)
        self.smooth = nn.Conv2d(out_channels, out_channels, 3, padding=1)
        self.down = nn.Conv2d(out_channels, out_channels, 3, stride=2, padding=1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(M, 3, H, W) → (M, out_channels, H/16, W/16)."""
        c3 = self.c3(self.stem(images))
        c4 = self.c4(c3)
        c5 = self.c5(c4)
        p5 = self.lat5(c5)
        p4 = self.lat4(c4) + F.interpolate(p5, size=c4.shape[-2:], mode="nearest")
        p3 = self.lat3(c3) + F.interpolate(p4, size=c3.shape[-2:], mode="nearest")
        # Stride 16: the C4 level, refined with the finer level brought down.
        out: torch.Tensor = self.smooth(p4 + self.down(p3))
        return out


class CameraBranch(nn.Module):
    """Images → ResNet+FPN features at stride 16 → LSS volume on the fused grid."""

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
    ) -> None:
        super().__init__()
        self.encoder = ResNetFPN(backbone, fpn_channels, pretrained)
        self.view = LSSViewTransform(
            in_channels=fpn_channels,
            channels=channels,
            depth_bins=depth_bins,
            stride=ResNetFPN.stride,
            voxel_size=voxel_size,
            pc_range=pc_range,
        )

    @classmethod
    def from_config(cls, cfg: CoOccConfig) -> CameraBranch:
        c = cfg.camera
        return cls(
            backbone=c.backbone,
            fpn_channels=c.fpn_channels,
            channels=c.channels,
            depth_bins=c.depth_bins,
            voxel_size=cfg.fused_voxel_size,
            pc_range=tuple(cfg.grid.pc_range),
            pretrained=c.pretrained,
        )

    def forward(
        self,
        images: torch.Tensor,
        intrinsics: torch.Tensor,
        post: torch.Tensor,
        cam_to_lidar: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """images (B, N, 3, H, W) → volume (B, C, X, Y, Z), depth logits (B, N, D, H/16, W/16)."""
        b, n = images.shape[:2]
        feats = self.encoder(images.flatten(0, 1))
        feats = feats.view(b, n, *feats.shape[1:])
        volume, logits = self.view(feats, intrinsics, post, cam_to_lidar)
        return volume, logits
