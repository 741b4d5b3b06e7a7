"""The Co-Occ model, assembled from a :class:`coocc.config.CoOccConfig`.

images ─ResNet+FPN─LSS─► F_I ┐
                              ├─ fusion (GSFusion | concat | weighted) ─► F_IL ─► decoder ─► logits
points ─voxelize─VFE─3D───► F_L ┘
training only: rays from every camera → render head on F_IL → colour / depth losses.
Camera-only and LiDAR-only models skip the fusion and use their one volume.
"""

from __future__ import annotations

import contextlib
import hashlib
from collections.abc import Iterator
from dataclasses import dataclass

import torch
from torch import nn

from coocc.config import CoOccConfig
from coocc.data.batch import Batch
from coocc.losses import OccupancyTerms, normalise_terms
from coocc.models.camera import CameraBranch, CameraOutputs
from coocc.models.decoder import OccupancyDecoder
from coocc.models.decoding import CameraGeometry, DecoderInputs, DecoderOutputs
from coocc.models.fusion import make_fusion
from coocc.models.lidar import LidarBranch
from coocc.models.lidar_input import LidarPreprocessor
from coocc.models.lidar_second import SecondLidarBranch
from coocc.models.lidar_sparse import SparseLidarBranch
from coocc.models.openoccupancy import OpenOccupancyDecoder
from coocc.models.render import RenderHead


@dataclass(frozen=True)
class Outputs:
    """What :meth:`CoOcc.forward` predicts for a batch of B samples, N cameras.

    Attributes:
        decoded: the decoder's :class:`~coocc.models.decoding.DecoderOutputs`: logits
            (B, K + 1, X, Y, Z) on the GT grid (class 0 = free), coarse (B, K + 1, X', Y',
            Z') on the fused grid (X = X'·r), and the refined points where the decoder has
            them (the OpenOccupancy head).
        fused: (B, C, X', Y', Z') the fused volume F_IL (the rendering head's input).
        depth_logits: (B, N, D, H/f, W/f) DepthNet logits at the camera's feature stride
            f (``camera.feature_stride``: 16, 8 or 4); None without cameras.
        render_colour: (B, N, H/s, W/s, 3) rendered colour, only ``with_render``.
        render_depth: (B, N, H/s, W/s) rendered depth (m), only ``with_render``.
    """

    decoded: DecoderOutputs
    fused: torch.Tensor
    depth_logits: torch.Tensor | None
    render_colour: torch.Tensor | None = None
    render_depth: torch.Tensor | None = None

    @property
    def logits(self) -> torch.Tensor:
        return self.decoded.logits

    @property
    def coarse_logits(self) -> torch.Tensor:
        return self.decoded.coarse


@contextlib.contextmanager
def part_stream(name: str) -> Iterator[None]:
    """Builds one part of the model from its own random stream, derived from the seed of
    the global generator (``torch.manual_seed``) and the part's name, and leaves the global
    generator as it was. Two models built after the same seed therefore start every part
    they share from the same weights whatever else each builds (a camera-only and a fused
    row share the camera branch), and begin training from the same random state: the
    paired design of a table (docs/design.md §8, "Statistics")."""
    digest = hashlib.sha256(f"{torch.initial_seed()}:{name}".encode()).digest()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int.from_bytes(digest[:8], "little") >> 1)
        yield


class CoOcc(nn.Module):
    """The Co-Occ model of a :class:`~coocc.config.CoOccConfig`: a camera branch (image
    backbone and neck, DepthNet, LSS lift to the fused grid), a LiDAR branch (voxelized
    points, a dense or sparse 3D encoder), their fusion (GSFusion, or OpenOccupancy's
    ConvFuser / VisFuser), an occupancy decoder and head (coarse prediction refined to
    the GT grid), and the volume rendering head whose colour and depth losses supervise
    the fused volume in training. Either branch can be off (``camera.enabled``,
    ``lidar.enabled``).

    ``model(batch)`` takes a collated :class:`~coocc.data.batch.Batch` (its fields,
    shapes and frames are documented there) and returns :class:`Outputs`; ``logits`` is
    (B, K + 1, X, Y, Z) over the GT grid. ``coocc.load_model(ckpt)`` restores a trained
    one; ``coocc.open_dataset(root, split, cfg)`` reads data shaped as ``cfg`` expects.
    """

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
        self.camera: CameraBranch | None = None
        if cfg.camera.enabled:
            with part_stream("camera"):
                self.camera = CameraBranch.from_config(cfg, load_pretrained=load_pretrained)
        self.lidar: LidarBranch | SparseLidarBranch | SecondLidarBranch | None = None
        self.lidar_input: LidarPreprocessor | None = None
        if cfg.lidar.enabled:
            self.lidar_input = LidarPreprocessor.from_config(cfg)
            encoder = cfg.lidar.encoder
            with part_stream("lidar"):
                self.lidar = (
                    SecondLidarBranch.from_config(cfg) if encoder == "second"
                    else SparseLidarBranch.from_config(cfg) if encoder == "sparse"
                    else LidarBranch.from_config(cfg)
                )  # fmt: skip
        f = cfg.fusion
        self.fusion = None
        if cfg.branch == "fused":
            with part_stream("fusion"):
                self.fusion = make_fusion(
                    f.kind, ch, k=f.k, radius=f.radius, activation=f.activation,
                    two_way=f.two_way, reduce=f.reduce, shared_gate=f.shared_gate,
                )  # fmt: skip
        with part_stream("decoder"):
            self.adapt, self.decoder = self._decoder(cfg, ch)
        self.render = None
        if cfg.render.enabled:
            with part_stream("render"):
                self.render = RenderHead.from_config(cfg, ch)
        lc = cfg.loss
        self.terms = OccupancyTerms(lc.ce, lc.lovasz, lc.sem_scal, lc.geo_scal, lc.coarse)
        self.class_weights: torch.Tensor | None
        self.register_buffer("class_weights", class_weights, persistent=False)

    def _decoder(
        self, cfg: CoOccConfig, ch: int
    ) -> tuple[nn.Module, OccupancyDecoder | OpenOccupancyDecoder]:
        """The width adapter and the decoder of ``decoder.kind`` on a ``ch``-wide volume."""
        d = cfg.decoder
        if d.kind == "light":
            decoder = OccupancyDecoder(
                d.channels, cfg.grid.num_classes + 1, cascade_ratio=d.cascade_ratio,
                max_refine=d.max_refine, point_evidence=d.point_evidence, refine=d.refine,
                refine_threshold=d.refine_threshold,
            )  # fmt: skip
            return nn.Conv3d(ch, d.channels, 1), decoder
        image_channels = (
            self.camera.feature_channels if d.sample_from_image and self.camera is not None else 0
        )
        openoccupancy = OpenOccupancyDecoder(
            ch,
            cfg.grid.num_classes + 1,
            stage_channels=d.stage_channels,
            blocks_per_stage=d.blocks_per_stage,
            fpn_channels=d.fpn_channels,
            cascade_ratio=d.cascade_ratio,
            image_channels=image_channels,
            fine_topk=d.fine_topk,
            refine=d.refine,
        )
        return nn.Identity(), openoccupancy  # the 3D ResNet's stem sets the width

    def forward(self, batch: Batch, *, with_render: bool = False) -> Outputs:
        """A collated batch → :class:`Outputs`. In training mode the decoder is given the
        GT occupancy (``batch["occupancy"]``; the light decoder also refines the coarse
        voxels that hold it); in eval mode the GT is not read. ``with_render`` adds the
        rendering head's colour and depth."""
        b = batch["images"].shape[0]
        volumes = []
        depth_logits = None
        cam: CameraOutputs | None = None
        if self.camera is not None:
            cam = self.camera(
                self._camera_input(batch),
                batch["intrinsics"],
                batch["post_transform"],
                batch["cam_to_lidar"],
            )
            depth_logits = cam.depth_logits
            volumes.append(cam.volume)
        lidar_mask = point_counts = None
        if self.lidar is not None and self.lidar_input is not None:
            lidar_in = self.lidar_input(batch["points"], batch["points_batch"], b)
            lid_vol, lidar_mask = self.lidar(lidar_in)
            point_counts = lidar_in.point_counts
            volumes.append(lid_vol)
        if self.fusion is not None:
            fused = self.fusion(volumes[0], volumes[1], None, lidar_mask)
        else:
            fused = volumes[0]
        geometry = None
        if cam is not None:
            h, w = batch["images"].shape[-2:]
            geometry = CameraGeometry(
                batch["intrinsics"], batch["post_transform"], batch["cam_to_lidar"], (h, w)
            )
        inputs = DecoderInputs(
            self.cfg.grid.pc_range,
            refine_target=batch["occupancy"].long() if self.training else None,
            point_counts=point_counts,
            image_features=cam.features if cam is not None else None,
            geometry=geometry,
        )
        decoded = self.decoder(self.adapt(fused), inputs)
        colour = depth = None
        if with_render and self.render is not None:
            views = self.render.views(fused, batch)
            n = batch["images"].shape[1]
            hd, wd = views.size
            colour = views.colour.reshape(b, n, hd, wd, 3)
            depth = views.depth.reshape(b, n, hd, wd)
        return Outputs(decoded, fused, depth_logits, colour, depth)

    def image_backbone_parameters(self) -> list[nn.Parameter]:
        """The camera branch's ResNet parameters (none without a camera branch)."""
        return [] if self.camera is None else self.camera.encoder.backbone_parameters()

    def _camera_input(self, batch: Batch) -> torch.Tensor:
        """The images, or the oracle camera's one-hot classes (``camera.input``)."""
        if self.cfg.camera.input == "rgb":
            return batch["images"]
        if "image_classes" not in batch:
            raise ValueError(
                "argument 'batch': camera.input = 'oracle' reads image_classes, which the "
                "batch lacks (open the data with this config)"
            )
        return batch["image_classes"]

    def loss(self, outputs: Outputs, batch: Batch) -> dict[str, torch.Tensor]:
        """The weighted loss terms (``loss_*``) and their sum (``loss``): the decoder's
        occupancy terms (:meth:`Decoder.loss <coocc.models.decoding.Decoder.loss>`), the
        camera branch's DepthNet term, then the rendering head's. Non-finite values are
        returned as they are: the caller decides what a NaN means. ``loss.normalise``
        divides every occupancy and depth term by its own value in the sum (the authors'
        ``loss_norm``; the rendering terms are added after); the terms returned are their
        values before it, so a log shows each term's course rather than 1.0."""
        cfg = self.cfg
        target = batch["occupancy"].long()
        groups = self.decoder.loss(outputs.decoded, target, self.class_weights, self.terms)
        if self.camera is not None and outputs.depth_logits is not None and cfg.loss.depth:
            groups.append({"loss_depth_net": cfg.loss.depth * self.camera.depth_loss(
                outputs.depth_logits, batch["depth"]
            )})  # fmt: skip
        out = {k: v for g in groups for k, v in g.items()}
        summed = normalise_terms(out) if cfg.loss.normalise else dict(out)
        if self.render is not None:
            rendering = self.render.loss(outputs.fused, batch)
            out |= rendering
            summed |= rendering
        values = list(summed.values())
        first = len(groups[0]) if groups else 0
        total = torch.stack(values[:first]).sum() if first else outputs.logits.sum() * 0.0
        for v in values[first:]:
            total = total + v
        out["loss"] = total
        return out
