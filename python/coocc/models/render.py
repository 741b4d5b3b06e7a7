"""Volume-rendering regularisation (training only).

A density head (one linear layer, ReLU) and a colour head (three layers, sigmoid) read
the fused volume at the ray samples of :func:`coocc.ops.ray_samples`, and NeRF
compositing with metric δ gives colour, depth and opacity per ray.

Trilinear interpolation is linear, so the heads' first linear layers are applied on the
voxel grid *before* sampling (as a 1×1×1 convolution, bias added after sampling):
exactly the same result as sampling the C-channel volume first, but the sampled tensor
has 1 + hidden channels instead of C — for 3.76 M samples and C = 128 that is the
difference between 1.9 GB and a fraction of it (docs/design.md §5).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from coocc.ops import sample_volume


class RenderHead(nn.Module):
    """``colour=False`` (LiDAR-only models) keeps only the density head: depth rendering."""

    def __init__(self, channels: int, hidden: int = 32, colour: bool = True) -> None:
        super().__init__()
        self.hidden = hidden if colour else 0
        self.density = nn.Linear(channels, 1)
        self.colour1 = nn.Linear(channels, hidden) if colour else None
        self.colour2 = nn.Linear(hidden, hidden) if colour else None
        self.colour3 = nn.Linear(hidden, 3) if colour else None

    def _first_layers(self) -> tuple[torch.Tensor, torch.Tensor]:
        if self.colour1 is None:
            return self.density.weight, self.density.bias
        weight = torch.cat([self.density.weight, self.colour1.weight], dim=0)  # (1+H, C)
        bias = torch.cat([self.density.bias, self.colour1.bias], dim=0)
        return weight, bias

    def sample_heads(self, volume: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
        """(B, C, X, Y, Z), (B, R, S, 3) → (B, R, S, 1 + H) pre-activations, first layers
        applied on the grid before the trilinear lookup."""
        weight, bias = self._first_layers()
        projected = torch.einsum("oc,bcxyz->boxyz", weight, volume)
        sampled = sample_volume(projected, grid)  # (B, 1+H, R, S)
        return sampled.movedim(1, -1) + bias

    def sample_heads_direct(self, volume: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
        """The same, by sampling the C-channel volume first (reference; C× the memory)."""
        weight, bias = self._first_layers()
        feats = sample_volume(volume, grid).movedim(1, -1)  # (B, R, S, C)
        return feats @ weight.T + bias

    def forward(
        self,
        volume: torch.Tensor,
        grid: torch.Tensor,
        deltas: torch.Tensor,
        depths: torch.Tensor,
        valid: torch.Tensor,
    ) -> dict[str, torch.Tensor]:
        """Rays of B samples: grid (B, R, S, 3), deltas (B, R, S) metric, depths (B, R, S)
        camera z of the samples, valid (B, R, S) inside the volume.

        Returns colour (B, R, 3), depth (B, R), opacity (B, R), weights (B, R, S).
        """
        pre = self.sample_heads(volume, grid)
        sigma = F.relu(pre[..., 0]) * valid.to(pre.dtype)
        if self.colour2 is None or self.colour3 is None:
            colour = torch.zeros(*sigma.shape, 3, dtype=pre.dtype, device=pre.device)
        else:
            h = F.relu(pre[..., 1:])
            colour = torch.sigmoid(self.colour3(F.relu(self.colour2(h))))
        return composite(sigma, colour, deltas, depths)


def composite(
    sigma: torch.Tensor, colour: torch.Tensor, deltas: torch.Tensor, depths: torch.Tensor
) -> dict[str, torch.Tensor]:
    """NeRF compositing along the last sample axis: α = 1 − exp(−σδ), T = Π(1 − α) before
    each sample, w = Tα; colour = Σ w c, depth = Σ w z, opacity = Σ w."""
    alpha = 1.0 - torch.exp(-sigma * deltas)
    # Exclusive cumulative product of (1 − α), in log space for stability.
    log_t = torch.cumsum(torch.log1p(-alpha.clamp(max=1 - 1e-7)), dim=-1)
    trans = torch.exp(torch.cat([torch.zeros_like(log_t[..., :1]), log_t[..., :-1]], dim=-1))
    weights = trans * alpha
    return {
        "colour": (weights[..., None] * colour).sum(dim=-2),
        "depth": (weights * depths).sum(dim=-1),
        "opacity": weights.sum(dim=-1),
        "weights": weights,
    }


def render_losses(
    rendered: dict[str, torch.Tensor],
    rays_hw: tuple[int, int],
    image: torch.Tensor,
    depth: torch.Tensor,
) -> dict[str, torch.Tensor]:
    """L_rc and L_rd: rendered colour and depth (B, Hd·Wd) upsampled (bilinear) to the
    image size (B, 3, H, W); MSE against the image, L1 against the projected LiDAR depth
    (B, H, W) on pixels that have one (> 0)."""
    b = image.shape[0]
    hd, wd = rays_hw
    colour = rendered["colour"].reshape(b, hd, wd, 3).permute(0, 3, 1, 2)
    colour = F.interpolate(colour, size=image.shape[-2:], mode="bilinear", align_corners=False)
    d = rendered["depth"].reshape(b, 1, hd, wd)
    d = F.interpolate(d, size=depth.shape[-2:], mode="bilinear", align_corners=False)[:, 0]
    have = depth > 0
    l_rd = (d - depth).abs()[have].mean() if bool(have.any()) else d.sum() * 0.0
    return {"colour": F.mse_loss(colour, image), "depth": l_rd}
