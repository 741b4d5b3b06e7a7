"""The Co-Occ model, assembled from a :class:`coocc.config.CoOccConfig`.

images ─ResNet+FPN─LSS─► F_I ┐
                              ├─ fusion (GSFusion | concat | weighted) ─► F_IL ─► decoder ─► logits
points ─voxelize─VFE─3D───► F_L ┘
training only: rays from every camera → render head on F_IL → colour / depth losses.
Camera-only and LiDAR-only models skip the fusion and use their one volume.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from coocc.config import CoOccConfig
from coocc.data.batch import Batch
from coocc.labels import IGNORE
from coocc.losses import block_mode_target, children_ce, normalise_terms, occupancy_loss
from coocc.models.camera import CameraBranch, CameraOutputs
from coocc.models.decoder import OccupancyDecoder
from coocc.models.fusion import make_fusion
from coocc.models.lidar import LidarBranch
from coocc.models.lidar_sparse import SparseLidarBranch
from coocc.models.openoccupancy import CameraGeometry, OpenOccupancyDecoder
from coocc.models.render import RenderHead, render_losses
from coocc.ops import ray_samples, voxelize


@dataclass(frozen=True)
class Outputs:
    """What :meth:`CoOcc.forward` predicts for a batch of B samples, N cameras.

    Attributes:
        logits: (B, K + 1, X, Y, Z) class logits on the GT grid (class 0 = free).
        coarse_logits: (B, K + 1, X', Y', Z') logits on the fused grid (X = X'·r).
        fused: (B, C, X', Y', Z') the fused volume F_IL (the rendering head's input).
        depth_logits: (B, N, D, H/f, W/f) DepthNet logits at the camera's feature stride
            f (``camera.feature_stride``: 16, 8 or 4); None without cameras.
        render_colour: (B, N, H/s, W/s, 3) rendered colour, only ``with_render``.
        render_depth: (B, N, H/s, W/s) rendered depth (m), only ``with_render``.
        point_logits: (P, K + 1) logits of the fine voxels the OpenOccupancy head refined,
            at point_index (P, 4) = (b, x, y, z) on the GT grid; None for the light decoder.
    """

    logits: torch.Tensor
    coarse_logits: torch.Tensor
    fused: torch.Tensor
    depth_logits: torch.Tensor | None
    render_colour: torch.Tensor | None = None
    render_depth: torch.Tensor | None = None
    point_logits: torch.Tensor | None = None
    point_index: torch.Tensor | None = None


class CoOcc(nn.Module):
    def __init__(
        self,
        cfg: CoOccConfig,
        class_weights: torch.Tensor | None = None,
        *,
        load_pretrained: bool = True,
    ) -> None:
        """``load_pretrained=False`` leaves ``camera.pretrained`` unread: for a model
        restored from a checkpoint, which overwrites those weights anyway."""
        super().__init__()
        self.cfg = cfg
        ch = cfg.camera.channels if cfg.camera.enabled else cfg.lidar.channels
        self.camera = (
            CameraBranch.from_config(cfg, load_pretrained=load_pretrained)
            if cfg.camera.enabled
            else None
        )
        self.lidar: LidarBranch | SparseLidarBranch | None = None
        if cfg.lidar.enabled:
            self.lidar = (
                SparseLidarBranch.from_config(cfg)
                if cfg.lidar.encoder == "sparse"
                else LidarBranch.from_config(cfg)
            )
        f = cfg.fusion
        self.fusion = (
            make_fusion(
                f.kind,
                ch,
                k=f.k,
                radius=f.radius,
                activation=f.activation,
                two_way=f.two_way,
                reduce=f.reduce,
            )
            if cfg.branch == "fused"
            else None
        )
        d = cfg.decoder
        self.decoder: OccupancyDecoder | OpenOccupancyDecoder
        if d.kind == "light":
            self.adapt: nn.Module = nn.Conv3d(ch, d.channels, 1)
            self.decoder = OccupancyDecoder(
                d.channels, cfg.grid.num_classes + 1, cascade_ratio=d.cascade_ratio,
                max_refine=d.max_refine, point_evidence=d.point_evidence,
            )  # fmt: skip
        else:
            self.adapt = nn.Identity()  # the 3D ResNet's stem sets the width
            samples_images = d.sample_from_image and self.camera is not None
            self.decoder = OpenOccupancyDecoder(
                ch,
                cfg.grid.num_classes + 1,
                stage_channels=d.stage_channels,
                blocks_per_stage=d.blocks_per_stage,
                fpn_channels=d.fpn_channels,
                cascade_ratio=d.cascade_ratio,
                image_channels=self.camera.feature_channels
                if samples_images and self.camera is not None
                else 0,
                fine_topk=d.fine_topk,
                refine=d.refine,
            )
        self.render = RenderHead(ch, colour=cfg.camera.enabled) if cfg.render.enabled else None
        self.class_weights: torch.Tensor | None
        self.register_buffer("class_weights", class_weights, persistent=False)

    def forward(self, batch: Batch, *, with_render: bool = False) -> Outputs:
        """A collated batch → :class:`Outputs`. In training mode the decoder also refines
        the coarse voxels that hold GT occupancy (``batch["occupancy"]``); in eval mode
        the GT is not read. ``with_render`` adds the rendering head's colour and depth."""
        b = batch["images"].shape[0]
        volumes = []
        depth_logits = None
        cam: CameraOutputs | None = None
        if self.camera is not None:
            cam = self.camera(
                batch["images"], batch["intrinsics"], batch["post_transform"], batch["cam_to_lidar"]
            )
            depth_logits = cam.depth_logits
            volumes.append(cam.volume)
        lidar_mask = None
        if self.lidar is not None:
            lid_vol, lidar_mask = self.lidar(batch["points"], batch["points_batch"], b)
            volumes.append(lid_vol)
        if self.fusion is not None:
            fused = self.fusion(volumes[0], volumes[1], None, lidar_mask)
        else:
            fused = volumes[0]
        point_logits = point_index = None
        if isinstance(self.decoder, OccupancyDecoder):
            refine_target = batch["occupancy"].long() if self.training else None
            counts = self._point_counts(batch, b) if self.decoder.point_evidence else None
            dec = self.decoder(self.adapt(fused), refine_target, counts)
            logits, coarse = dec["logits"], dec["coarse"]
        else:
            geometry = None
            if cam is not None:
                h, w = batch["images"].shape[-2:]
                geometry = CameraGeometry(
                    batch["intrinsics"], batch["post_transform"], batch["cam_to_lidar"], (h, w)
                )
            head = self.decoder(
                fused,
                self.cfg.grid.pc_range,
                cam.features if cam is not None else None,
                geometry,
            )
            logits, coarse = head.logits, head.coarse
            point_logits, point_index = head.point_logits, head.point_index
        colour = depth = None
        if with_render and self.render is not None:
            per_cam, (hd, wd) = self._render(fused, batch)
            n = batch["images_raw"].shape[1]
            colour = per_cam["colour"].reshape(b, n, hd, wd, 3)
            depth = per_cam["depth"].reshape(b, n, hd, wd)
        return Outputs(
            logits=logits,
            coarse_logits=coarse,
            fused=fused,
            depth_logits=depth_logits,
            render_colour=colour,
            render_depth=depth,
            point_logits=point_logits,
            point_index=point_index,
        )

    def loss(self, outputs: Outputs, batch: Batch) -> dict[str, torch.Tensor]:
        """The weighted loss terms (``loss_*``) and their sum (``loss``). Non-finite values
        are returned as they are: the caller decides what a NaN means.

        Light decoder: the occupancy terms on the dense GT-grid logits, plus (``loss.coarse``)
        the coarse head's CE against every child's label. OpenOccupancy head, as the
        authors': the terms on the coarse logits against the block-mode GT (class-weighted
        CE) and on the refined fine points (unweighted CE). ``loss.normalise`` divides every
        occupancy and depth term by its own value; the rendering terms are added after."""
        cfg = self.cfg
        target = batch["occupancy"].long()
        weights = self.class_weights
        groups: list[dict[str, torch.Tensor]] = []
        if isinstance(self.decoder, OccupancyDecoder):
            groups.append(self._occupancy_terms(outputs.logits, target, weights, ""))
            if cfg.loss.coarse:
                # The coarse head predicts the class distribution of its children.
                groups.append({"loss_coarse": children_ce(
                    outputs.coarse_logits, target, cfg.decoder.cascade_ratio, weights
                )})  # fmt: skip
        else:
            if cfg.loss.coarse or outputs.point_logits is None:
                coarse_target = block_mode_target(target, cfg.decoder.cascade_ratio)
                groups.append(
                    self._occupancy_terms(outputs.coarse_logits, coarse_target, weights, "coarse_")
                )
            if outputs.point_logits is not None and outputs.point_index is not None:
                points = target[tuple(outputs.point_index.T)]
                groups.append(
                    self._occupancy_terms(outputs.point_logits.T[None], points[None], None, "")
                )
        if outputs.depth_logits is not None and cfg.loss.depth:
            groups.append({"loss_depth_net": cfg.loss.depth * self._depth_net_loss(
                outputs.depth_logits, batch["depth"]
            )})  # fmt: skip
        out = {k: v for g in groups for k, v in g.items()}
        if cfg.loss.normalise:
            out = normalise_terms(out)
        if self.render is not None:
            out |= self._render_losses(outputs.fused, batch)
        values = list(out.values())
        first = len(groups[0]) if groups else 0
        total = torch.stack(values[:first]).sum() if first else outputs.logits.sum() * 0.0
        for v in values[first:]:
            total = total + v
        out["loss"] = total
        return out

    def _occupancy_terms(
        self,
        logits: torch.Tensor,
        target: torch.Tensor,
        weights: torch.Tensor | None,
        prefix: str,
    ) -> dict[str, torch.Tensor]:
        """``loss_{prefix}{ce,lovasz,sem_scal,geo_scal}`` of (B, K, ...) logits against
        (B, ...) labels; zeros (same keys) when there is nothing to score."""
        lc = self.cfg.loss
        scales = {
            "ce": lc.ce,
            "lovasz": lc.lovasz,
            "sem_scal": lc.sem_scal,
            "geo_scal": lc.geo_scal,
        }
        if not bool((target != IGNORE).any()):
            zero = logits.sum() * 0.0
            return {f"loss_{prefix}{k}": zero for k, v in scales.items() if v}
        terms = occupancy_loss(logits, target, class_weights=weights, check_finite=False, **scales)
        terms.pop("total")
        return {f"loss_{prefix}{k}": v for k, v in terms.items()}

    def _depth_net_loss(self, logits: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """Cross-entropy of the DepthNet bins against the nearest projected LiDAR depth in
        each feature cell (cells without LiDAR depth do not count)."""
        d, hf, wf = logits.shape[2:]
        lo, _, step = self.cfg.camera.depth_bins
        dm = depth.flatten(0, 1)[:, None]
        near = -F.adaptive_max_pool2d(-torch.where(dm > 0, dm, torch.full_like(dm, 1e9)), (hf, wf))
        near = near[:, 0]
        bins = torch.floor((near - lo) / step).long()
        valid = (near < 1e8) & (bins >= 0) & (bins < d)
        if not bool(valid.any()):
            return logits.sum() * 0.0
        flat = logits.flatten(0, 1).permute(0, 2, 3, 1)[valid]
        return F.cross_entropy(flat, bins[valid])

    def _point_counts(self, batch: Batch, b: int) -> torch.Tensor:
        """(B, X, Y, Z) int64 LiDAR points (every sweep) per GT-grid voxel."""
        grid = self.cfg.grid
        v = voxelize(
            batch["points"][:, :3].detach().contiguous(), grid.occ_voxel_size, grid.pc_range,
            batch=batch["points_batch"].contiguous(),
        )  # fmt: skip
        x, y, z = grid.occ_shape
        out = torch.zeros(b, x, y, z, dtype=torch.int64, device=batch["points"].device)
        coords = v.coords.to(out.device).long()
        out[v.batch.to(out.device).long(), coords[:, 0], coords[:, 1], coords[:, 2]] = v.counts.to(
            out.device
        ).long()
        return out

    def _render(
        self, fused: torch.Tensor, batch: Batch
    ) -> tuple[dict[str, torch.Tensor], tuple[int, int]]:
        """Rays of every camera through F_IL → per camera (B·N, Hd·Wd) colour (3) and depth,
        plus opacity (B, rays); and (Hd, Wd)."""
        assert self.render is not None
        cfg = self.cfg
        b, n, _, h, w = batch["images_raw"].shape
        near, far = cfg.render_range
        rays = ray_samples(
            batch["intrinsics"].flatten(0, 1).contiguous(),
            batch["cam_to_lidar"].flatten(0, 1).contiguous(),
            (h, w),
            downsample=cfg.render.downsample,
            n_samples=cfg.render.n_samples,
            near=near,
            far=far,
            post_transform=batch["post_transform"].flatten(0, 1).contiguous(),
            pc_range=cfg.grid.pc_range,
        )
        assert rays.grid is not None and rays.valid is not None  # pc_range was given
        _, hd, wd, s = rays.deltas.shape
        grid = rays.grid.reshape(b, n * hd * wd, s, 3)
        depths = rays.depths.to(fused.device).expand(b, n * hd * wd, s)
        rendered = self.render(
            fused, grid, rays.deltas.reshape(b, -1, s), depths, rays.valid.reshape(b, -1, s)
        )
        per_cam = {
            "colour": rendered["colour"].reshape(b * n, hd * wd, 3),
            "depth": rendered["depth"].reshape(b * n, hd * wd),
            "opacity": rendered["opacity"],
        }
        return per_cam, (hd, wd)

    def _render_losses(self, fused: torch.Tensor, batch: Batch) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        per_cam, (hd, wd) = self._render(fused, batch)
        near, far = cfg.render_range
        losses = render_losses(
            per_cam,
            (hd, wd),
            batch["images_raw"].flatten(0, 1),
            batch["depth"].flatten(0, 1),
            intrinsics=batch["intrinsics"].flatten(0, 1),
            post_transform=batch["post_transform"].flatten(0, 1),
            cam_to_lidar=batch["cam_to_lidar"].flatten(0, 1),
            pc_range=cfg.grid.pc_range,
            near=near,
            far=far,
        )
        out = {"loss_render_depth": cfg.render.lambda_depth * losses["depth"]}
        if self.camera is not None:
            out["loss_render_colour"] = cfg.render.lambda_color * losses["colour"]
        if cfg.render.lambda_opacity:
            op = per_cam["opacity"].clamp(1e-4, 1 - 1e-4)
            out["loss_opacity"] = (
                cfg.render.lambda_opacity * -(op * op.log() + (1 - op) * (1 - op).log()).mean()
            )
        return out
