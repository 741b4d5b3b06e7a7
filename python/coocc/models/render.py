"""Volume-rendering regularisation (training only).

A density MLP (ReLU output) and a colour MLP (sigmoid output) read the fused volume at the
ray samples of :func:`coocc.ops.ray_samples`, and NeRF compositing with metric δ gives
colour, depth and opacity per ray. Their depths and width are ``render.*`` keys: coocc's
default is a single linear density layer and a 32-wide colour MLP of two hidden layers;
the paper presets take the authors' 256-wide heads (one and three hidden layers, xavier).

Trilinear interpolation is linear, so the heads' first linear layers are applied on the
voxel grid *before* sampling (as a 1×1×1 convolution, bias added after sampling):
exactly the same result as sampling the C-channel volume first, but the sampled tensor
has 1 + hidden channels instead of C — for 3.76 M samples and C = 128 that is the
difference between 1.9 GB and a fraction of it (docs/design.md §5).

The depth loss only sees pixels whose LiDAR return some ray sample can reach (inside the
volume and the [near, far] sample range): :func:`depth_supervision_mask`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import get_args

import torch
import torch.nn.functional as F
from torch import nn

from coocc.config import CoOccConfig, DepthLossForm
from coocc.data.batch import Batch
from coocc.ops import ray_samples, sample_volume

DEPTH_LOSS_FORMS: tuple[DepthLossForm, ...] = get_args(DepthLossForm)


@dataclass(frozen=True)
class Composited:
    """NeRF compositing of R rays of S samples (leading dims B, R): colour (..., 3),
    depth (...) metres, opacity (...), weights (..., S)."""

    colour: torch.Tensor
    depth: torch.Tensor
    opacity: torch.Tensor
    weights: torch.Tensor


@dataclass(frozen=True)
class RenderedViews:
    """Every camera's rays rendered through the fused volume, at the ray grid (Hd, Wd)
    ``size``: colour (B·N, Hd·Wd, 3), depth (B·N, Hd·Wd), opacity (B, N·Hd·Wd)."""

    colour: torch.Tensor
    depth: torch.Tensor
    opacity: torch.Tensor
    size: tuple[int, int]


@dataclass(frozen=True)
class RaySettings:
    """Where the rays sample and how the rendering losses weigh (``render.*``): every
    ``downsample``-th pixel, ``n_samples`` from ``near`` to ``far`` metres inside
    ``pc_range``; the L_rc / L_rd / opacity weights."""

    downsample: int
    n_samples: int
    near: float
    far: float
    pc_range: tuple[float, ...]
    lambda_colour: float = 1.0
    lambda_depth: float = 1.0
    lambda_opacity: float = 0.0
    depth_loss: DepthLossForm = "l1"


class RenderHead(nn.Module):
    """``colour=False`` (LiDAR-only models) keeps only the density head: depth rendering.
    With ``rays`` the head also renders every camera of a batch (:meth:`views`) and owns
    the rendering losses (:meth:`loss`)."""

    def __init__(
        self, channels: int, hidden: int = 32, colour: bool = True,
        rays: RaySettings | None = None, *, density_hidden_layers: int = 0,
        colour_hidden_layers: int = 2, xavier_init: bool = False,
    ) -> None:  # fmt: skip
        super().__init__()
        if density_hidden_layers < 0 or colour_hidden_layers < 1:
            raise ValueError(
                "argument 'density_hidden_layers' / 'colour_hidden_layers': need >= 0 and >= 1, "
                f"got {density_hidden_layers} and {colour_hidden_layers}"
            )
        self.rays = rays
        # Layer names: `density` and `colour1` are the first layers of each MLP (applied on
        # the grid), then density2.. and colour2.. (the last of each the output layer).
        self.density = nn.Linear(channels, hidden if density_hidden_layers else 1)
        self.density_rest = self._tail("density", density_hidden_layers, hidden, 1)
        self.colour1 = nn.Linear(channels, hidden) if colour else None
        self.colour_rest = self._tail("colour", colour_hidden_layers, hidden, 3) if colour else []
        if xavier_init:
            for m in self.modules():
                if isinstance(m, nn.Linear):
                    nn.init.xavier_uniform_(m.weight)
                    nn.init.zeros_(m.bias)

    def _tail(self, prefix: str, hidden_layers: int, width: int, out: int) -> list[nn.Linear]:
        """The layers after an MLP's first: ``hidden_layers − 1`` of ``width``, then the
        output layer of ``out``, registered as ``prefix2``, ``prefix3``, ... (none without
        a hidden layer: the first layer is then the output)."""
        sizes = [width] * (hidden_layers - 1) + [out] if hidden_layers else []
        layers = []
        for i, size in enumerate(sizes):
            layer = nn.Linear(width, size)
            self.add_module(f"{prefix}{i + 2}", layer)
            layers.append(layer)
        return layers

    @classmethod
    def from_config(cls, cfg: CoOccConfig, channels: int) -> RenderHead:
        near, far = cfg.render_range
        r = cfg.render
        rays = RaySettings(
            r.downsample, r.n_samples, near, far, tuple(cfg.grid.pc_range),
            r.lambda_color, r.lambda_depth, r.lambda_opacity, r.depth_loss,
        )  # fmt: skip
        return cls(
            channels, r.head_width, colour=cfg.camera.enabled, rays=rays,
            density_hidden_layers=r.density_hidden_layers,
            colour_hidden_layers=r.colour_hidden_layers, xavier_init=r.xavier_init,
        )  # fmt: skip

    def _first_layers(self) -> tuple[torch.Tensor, torch.Tensor]:
        if self.colour1 is None:
            return self.density.weight, self.density.bias
        weight = torch.cat([self.density.weight, self.colour1.weight], dim=0)  # (Fd + H, C)
        bias = torch.cat([self.density.bias, self.colour1.bias], dim=0)
        return weight, bias

    def sample_heads(self, volume: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
        """(B, C, X, Y, Z), (B, R, S, 3) → (B, R, S, Fd + H) pre-activations of both MLPs'
        first layers (Fd: 1, or the width with a hidden density layer), applied on the grid
        before the trilinear lookup."""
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
    ) -> Composited:
        """Rays of B samples: grid (B, R, S, 3), deltas (B, R, S) metric, depths (B, R, S)
        camera z of the samples, valid (B, R, S) inside the volume → colour (B, R, 3),
        depth (B, R), opacity (B, R), weights (B, R, S)."""
        pre = self.sample_heads(volume, grid)
        fd = self.density.out_features
        density = pre[..., :fd]
        for layer in self.density_rest:
            density = layer(F.relu(density))
        sigma = F.relu(density[..., 0]) * valid.to(pre.dtype)
        if self.colour1 is None:
            colour = torch.zeros(*sigma.shape, 3, dtype=pre.dtype, device=pre.device)
        else:
            h = pre[..., fd:]
            for layer in self.colour_rest:
                h = layer(F.relu(h))
            colour = torch.sigmoid(h)
        return composite(sigma, colour, deltas, depths)

    def views(self, fused: torch.Tensor, batch: Batch) -> RenderedViews:
        """Rays of every camera of the batch through the fused volume F_IL."""
        if self.rays is None:
            raise ValueError("this RenderHead was made without rays (RenderHead.from_config)")
        s = self.rays
        b, n, _, h, w = batch["images"].shape
        rays = ray_samples(
            batch["intrinsics"].flatten(0, 1).contiguous(),
            batch["cam_to_lidar"].flatten(0, 1).contiguous(),
            (h, w),
            downsample=s.downsample,
            n_samples=s.n_samples,
            near=s.near,
            far=s.far,
            post_transform=batch["post_transform"].flatten(0, 1).contiguous(),
            pc_range=s.pc_range,
        )
        assert rays.grid is not None and rays.valid is not None  # pc_range was given
        _, hd, wd, k = rays.deltas.shape
        grid = rays.grid.reshape(b, n * hd * wd, k, 3)
        depths = rays.depths.to(fused.device).expand(b, n * hd * wd, k)
        rendered = self(
            fused, grid, rays.deltas.reshape(b, -1, k), depths, rays.valid.reshape(b, -1, k)
        )
        return RenderedViews(
            rendered.colour.reshape(b * n, hd * wd, 3),
            rendered.depth.reshape(b * n, hd * wd),
            rendered.opacity,
            (hd, wd),
        )

    def loss(self, fused: torch.Tensor, batch: Batch) -> dict[str, torch.Tensor]:
        """The weighted rendering terms: ``loss_render_depth`` (L_rd), with a colour head
        ``loss_render_colour`` (L_rc), and with ``lambda_opacity`` the opacity entropy."""
        assert self.rays is not None
        s = self.rays
        views = self.views(fused, batch)
        losses = render_losses(
            views.colour,
            views.depth,
            views.size,
            batch["images"].flatten(0, 1),
            batch["depth"].flatten(0, 1),
            intrinsics=batch["intrinsics"].flatten(0, 1),
            post_transform=batch["post_transform"].flatten(0, 1),
            cam_to_lidar=batch["cam_to_lidar"].flatten(0, 1),
            pc_range=s.pc_range,
            near=s.near,
            far=s.far,
            depth_loss=s.depth_loss,
        )
        out = {"loss_render_depth": s.lambda_depth * losses["depth"]}
        if self.colour1 is not None:
            out["loss_render_colour"] = s.lambda_colour * losses["colour"]
        if s.lambda_opacity:
            op = views.opacity.clamp(1e-4, 1 - 1e-4)
            out["loss_opacity"] = (
                s.lambda_opacity * -(op * op.log() + (1 - op) * (1 - op).log()).mean()
            )
        return out


def composite(
    sigma: torch.Tensor, colour: torch.Tensor, deltas: torch.Tensor, depths: torch.Tensor
) -> Composited:
    """NeRF compositing along the last sample axis: α = 1 − exp(−σδ), T = Π(1 − α) before
    each sample, w = Tα; colour = Σ w c, depth = Σ w z, opacity = Σ w."""
    alpha = 1.0 - torch.exp(-sigma * deltas)
    # Exclusive cumulative product of (1 − α), in log space for stability.
    log_t = torch.cumsum(torch.log1p(-alpha.clamp(max=1 - 1e-7)), dim=-1)
    trans = torch.exp(torch.cat([torch.zeros_like(log_t[..., :1]), log_t[..., :-1]], dim=-1))
    weights = trans * alpha
    return Composited(
        (weights[..., None] * colour).sum(dim=-2),
        (weights * depths).sum(dim=-1),
        weights.sum(dim=-1),
        weights,
    )


def _check_matrices(name: str, x: torch.Tensor, b: int, n: int) -> None:
    if x.shape != (b, n, n):
        raise ValueError(f"argument '{name}': expected ({b}, {n}, {n}), got {tuple(x.shape)}")


def depth_supervision_mask(
    depth: torch.Tensor,
    *,
    intrinsics: torch.Tensor,
    post_transform: torch.Tensor,
    cam_to_lidar: torch.Tensor,
    pc_range: Sequence[float],
    near: float,
    far: float,
) -> torch.Tensor:
    """Pixels whose LiDAR depth a ray sample can reach: (B, H, W) bool.

    A pixel is kept when its depth d (camera z, metres; 0 = no LiDAR return) lies in
    [near, far] and its LiDAR point lies in the volume, ``lo <= p < hi`` per axis (the
    ``valid`` rule of :func:`coocc.ops.ray_samples`). The point is the pixel centre
    (u, v) — integer pixel coordinates are centres, as in the depth maps and the rays —
    unprojected through ``(post · K)⁻¹``, scaled to camera z = d, and moved to the LiDAR
    frame by ``cam_to_lidar``. Returns outside the volume or beyond the samples would
    otherwise pull the rendered depth towards values no ray can produce.

    Args:
        depth: (B, H, W) projected LiDAR depth on the (augmented) image grid.
        intrinsics: (B, 3, 3) camera matrices K.
        post_transform: (B, 3, 3) image augmentation applied after K.
        cam_to_lidar: (B, 4, 4) camera → LiDAR transforms.
        pc_range: [x_lo, y_lo, z_lo, x_hi, y_hi, z_hi] of the volume.
        near, far: the rays' first and last sample depth.
    """
    if depth.ndim != 3:
        raise ValueError(f"argument 'depth': expected (B, H, W), got {tuple(depth.shape)}")
    b = depth.shape[0]
    _check_matrices("intrinsics", intrinsics, b, 3)
    _check_matrices("post_transform", post_transform, b, 3)
    _check_matrices("cam_to_lidar", cam_to_lidar, b, 4)
    if len(pc_range) != 6 or not all(pc_range[a] < pc_range[a + 3] for a in range(3)):
        raise ValueError(f"argument 'pc_range': expected [lo x, y, z, hi x, y, z], got {pc_range}")
    if not near >= 0:
        raise ValueError(f"argument 'near': must be >= 0, got {near}")
    if not far > near:
        raise ValueError(f"argument 'far': must be > near ({near}), got {far}")
    keep = (depth > 0) & (depth >= near) & (depth <= far)
    # Only pixels with a usable return (a few percent) are unprojected, in float64.
    bi, vi, ui = torch.nonzero(keep, as_tuple=True)
    proj = post_transform.to(torch.float64) @ intrinsics.to(torch.float64)
    pixel_to_cam = torch.linalg.inv(proj)[bi]  # (P, 3, 3)
    pix = torch.stack([ui, vi, torch.ones_like(ui)], dim=-1).to(torch.float64)
    ray = (pixel_to_cam @ pix[:, :, None])[:, :, 0]
    cam = ray / ray[:, 2:3] * depth[bi, vi, ui].to(torch.float64)[:, None]
    pose = cam_to_lidar.to(torch.float64)[bi]
    pts = (pose[:, :3, :3] @ cam[:, :, None])[:, :, 0] + pose[:, :3, 3]
    lo = torch.tensor(pc_range[:3], dtype=torch.float64, device=depth.device)
    hi = torch.tensor(pc_range[3:], dtype=torch.float64, device=depth.device)
    inside = ((pts >= lo) & (pts < hi)).all(dim=-1)
    mask = torch.zeros_like(keep)
    mask[bi[inside], vi[inside], ui[inside]] = True
    return mask


def render_losses(
    colour: torch.Tensor,
    rendered_depth: torch.Tensor,
    rays_hw: tuple[int, int],
    image: torch.Tensor,
    depth: torch.Tensor,
    *,
    intrinsics: torch.Tensor,
    post_transform: torch.Tensor,
    cam_to_lidar: torch.Tensor,
    pc_range: Sequence[float],
    near: float,
    far: float,
    depth_loss: DepthLossForm = "l1",
) -> dict[str, torch.Tensor]:
    """L_rc and L_rd for B camera images.

    The rendered colour (B, Hd·Wd, 3) and depth (B, Hd·Wd) are upsampled (bilinear) to
    the image size; L_rc is the MSE against the image (B, 3, H, W), L_rd compares the
    rendered depth with the projected LiDAR depth (B, H, W) on the pixels of
    :func:`depth_supervision_mask` (the camera arguments are its): ``depth_loss="l1"`` the
    mean absolute error in metres, ``"mse_bins"`` the mean squared error of depth / (far −
    near), the authors' MSE in frustum bins over the bin count. Returns {"colour",
    "depth"} scalars.
    """
    if depth_loss not in DEPTH_LOSS_FORMS:
        raise ValueError(
            f"argument 'depth_loss': choose one of {DEPTH_LOSS_FORMS}, got {depth_loss!r}"
        )
    b = image.shape[0]
    hd, wd = rays_hw
    colour = colour.reshape(b, hd, wd, 3).permute(0, 3, 1, 2)
    colour = F.interpolate(colour, size=image.shape[-2:], mode="bilinear", align_corners=False)
    d = rendered_depth.reshape(b, 1, hd, wd)
    d = F.interpolate(d, size=depth.shape[-2:], mode="bilinear", align_corners=False)[:, 0]
    have = depth_supervision_mask(
        depth,
        intrinsics=intrinsics,
        post_transform=post_transform,
        cam_to_lidar=cam_to_lidar,
        pc_range=pc_range,
        near=near,
        far=far,
    )
    if not bool(have.any()):
        l_rd = d.sum() * 0.0
    elif depth_loss == "l1":
        l_rd = (d - depth).abs()[have].mean()
    else:
        l_rd = (((d - depth) / (far - near)) ** 2)[have].mean()
    return {"colour": F.mse_loss(colour, image), "depth": l_rd}
