"""One frame of a scene as the viewers show it (the Rerun recording, the PLY export, the
error pictures): its GT and predicted labels on their grid, the voxels where the
prediction is wrong, the LiDAR sweep and the cameras, all in the LiDAR / ego frame the
GT uses (x forward, y left, z up; metres)."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from coocc.config import GridConfig
from coocc.data.batch import Sample
from coocc.data.build import Dataset
from coocc.data.datasets import NuScenesOccupancy
from coocc.labels import FREE, IGNORE
from coocc.metrics.confusion import ConfusionMatrix
from coocc.models.coocc import CoOcc
from coocc.ops import raycast


@dataclass(frozen=True)
class VoxelGrid:
    """A label volume's grid: cubic voxels of ``voxel_size`` metres over ``pc_range``
    (x0, y0, z0, x1, y1, z1)."""

    voxel_size: float
    pc_range: tuple[float, float, float, float, float, float]

    @classmethod
    def of(cls, grid: GridConfig) -> VoxelGrid:
        """The GT grid of a config's ``grid`` section."""
        r = grid.pc_range
        return cls(grid.occ_voxel_size, (r[0], r[1], r[2], r[3], r[4], r[5]))

    def centres(self, mask: np.ndarray) -> np.ndarray:
        """(X, Y, Z) bool → (M, 3) float32 centres of its true voxels, in C order."""
        index = np.argwhere(mask)
        origin = np.asarray(self.pc_range[:3], np.float64)
        return (origin + (index + 0.5) * self.voxel_size).astype(np.float32)

    def voxel_of(self, xyz: np.ndarray, shape: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        """(P, 3) metres → ((P, 3) int64 voxel index, (P,) bool inside the grid)."""
        index = np.floor((xyz - np.asarray(self.pc_range[:3])) / self.voxel_size).astype(np.int64)
        inside = np.all((index >= 0) & (index < np.asarray(shape)), axis=1)
        return index, inside


ERROR_COLOURS = {
    "false_positive": (230, 40, 40),
    "false_negative": (40, 90, 230),
    "wrong_class": (250, 160, 0),
}
"""RGB of each field of :class:`VoxelErrors` wherever errors are drawn."""


@dataclass(frozen=True)
class VoxelErrors:
    """Where a prediction disagrees with its GT, as (X, Y, Z) bool volumes; voxels the GT
    ignores (255: unobserved, outside Occ3D's camera mask) are in none of them."""

    false_positive: np.ndarray  # predicted occupied, GT free
    false_negative: np.ndarray  # GT occupied, predicted free
    wrong_class: np.ndarray  # both occupied, different classes

    @classmethod
    def of(cls, gt: np.ndarray, prediction: np.ndarray) -> VoxelErrors:
        if gt.shape != prediction.shape:
            raise ValueError(f"argument 'prediction': shape {prediction.shape} != GT {gt.shape}")
        known = gt != IGNORE
        gt_occupied, pred_occupied = known & (gt != FREE), known & (prediction != FREE)
        return cls(
            false_positive=pred_occupied & ~gt_occupied,
            false_negative=gt_occupied & ~pred_occupied,
            wrong_class=gt_occupied & pred_occupied & (gt != prediction),
        )


@dataclass(frozen=True)
class CameraView:
    """One camera of a frame: its image and where it sits."""

    name: str
    image: np.ndarray  # (H, W, 3) uint8 RGB, as the model saw it
    projection: np.ndarray  # (3, 3) camera matrix of this image (augmentation · K), pixels
    cam_to_lidar: np.ndarray  # (4, 4) camera → LiDAR frame (x right, y down, z forward)

    @property
    def resolution(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.image.shape[1], self.image.shape[0]

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """(H·W, 3) float32 origins and directions (LiDAR frame) through every pixel
        centre, row by row (OpenCV pixels: integer = centre)."""
        w, h = self.resolution
        v, u = np.mgrid[0:h, 0:w]
        pixels = np.stack([u.ravel(), v.ravel(), np.ones(h * w)], axis=1)
        in_camera = pixels @ np.linalg.inv(self.projection.astype(np.float64)).T
        rotation, centre = self.cam_to_lidar[:3, :3], self.cam_to_lidar[:3, 3]
        directions = (in_camera @ rotation.astype(np.float64).T).astype(np.float32)
        origins = np.broadcast_to(centre.astype(np.float32), directions.shape).copy()
        return origins, directions

    def first_labels(self, labels: np.ndarray, grid: VoxelGrid) -> np.ndarray:
        """(H, W) uint8: the label of the first occupied voxel each pixel's ray meets in
        ``labels`` (0: none), i.e. the volume as this camera would see it."""
        volume = np.where(labels == IGNORE, FREE, labels).astype(np.uint8)
        origins, directions = self.rays()
        hits = raycast(volume, origins, directions, voxel_size=grid.voxel_size,
                       pc_range=grid.pc_range)  # fmt: skip
        seen = np.where(hits.hit, hits.label, 0).astype(np.uint8)
        w, h = self.resolution
        return seen.reshape(h, w)


@dataclass(frozen=True)
class GateValues:
    """GSFusion's gate ω at the LiDAR voxels it gates: their centres (Q, 3) metres on the
    fused grid and ω's mean over channels (Q,), 0 where a voxel found no camera
    neighbour (docs/design.md §6, GSFusion)."""

    centres: np.ndarray
    omega: np.ndarray
    voxel_size: float


class GateRecorder:
    """Records the LiDAR-voxel gate of ``model``'s GSFusion at each forward (a hook on its
    ``lidar_gate``, its first call); :meth:`take` returns it and makes room for the next.
    A model without GSFusion records nothing."""

    def __init__(self, model: CoOcc) -> None:
        from coocc.models.fusion import GSFusion

        self._last: tuple[torch.Tensor, torch.Tensor] | None = None
        self._cfg = model.cfg
        fusion = model.fusion
        self._handle = (
            fusion.lidar_gate.register_forward_hook(self._hook)
            if isinstance(fusion, GSFusion) else None
        )  # fmt: skip

    def _hook(
        self, gate: torch.nn.Module, args: tuple[torch.Tensor, ...], omega: torch.Tensor
    ) -> None:
        # The first call of a forward is the LiDAR voxels'; a shared two-way gate is called
        # again for the camera voxels, which this layer does not show.
        if self._last is None:
            self._last = (omega.detach().float().mean(dim=1).cpu(), args[1].detach().cpu())

    def take(self) -> GateValues | None:
        if self._last is None:
            return None
        omega, index = self._last
        self._last = None
        size = self._cfg.fused_voxel_size
        origin = np.asarray(self._cfg.grid.pc_range[:3], np.float64)
        centres = (origin + (index[:, 1:].numpy() + 0.5) * size).astype(np.float32)
        return GateValues(centres, omega.numpy(), size)

    def close(self) -> None:
        if self._handle is not None:
            self._handle.remove()


@dataclass(frozen=True)
class SceneFrame:
    """A frame to show: ``gt`` and ``prediction`` are (X, Y, Z) uint8 labels on ``grid``
    (0 free, 1..N the classes, 255 ignored), either may be absent."""

    name: str
    grid: VoxelGrid
    classes: tuple[str, ...]  # names of labels 1..N
    palette: np.ndarray  # (N + 1, 3) uint8 RGB per label
    points: np.ndarray  # (P, 5) float32 x, y, z, intensity, time (s, <= 0)
    cameras: tuple[CameraView, ...]
    gt: np.ndarray | None = None
    prediction: np.ndarray | None = None
    rendered_depth: np.ndarray | None = None  # (N, h, w) metres, the rendering head's
    gate: GateValues | None = None  # GSFusion's ω at the LiDAR voxels of the fused grid

    def __post_init__(self) -> None:
        gt, pred = self.gt, self.prediction
        if gt is not None and pred is not None and gt.shape != pred.shape:
            raise ValueError(f"frame {self.name}: prediction shape {pred.shape} != GT {gt.shape}")

    @property
    def errors(self) -> VoxelErrors | None:
        if self.gt is None or self.prediction is None:
            return None
        return VoxelErrors.of(self.gt, self.prediction)

    def scores(self) -> tuple[float, float] | None:
        """(geometry IoU, mIoU) of this frame alone, as fractions (None without both
        volumes; mIoU over the classes this frame's GT or prediction holds)."""
        if self.gt is None or self.prediction is None:
            return None
        confusion = ConfusionMatrix(len(self.classes))
        confusion.update(self.prediction, self.gt)
        return confusion.geometry_iou(), confusion.miou()

    def point_labels(self, labels: np.ndarray) -> np.ndarray:
        """(P,) uint8: the label of the voxel each point falls in (0 outside the grid)."""
        index, inside = self.grid.voxel_of(self.points[:, :3], labels.shape)
        out = np.zeros(len(self.points), np.uint8)
        i = index[inside]
        out[inside] = labels[i[:, 0], i[:, 1], i[:, 2]]
        return np.where(out == IGNORE, 0, out).astype(np.uint8)


def frame_of(
    sample: Sample,
    grid: VoxelGrid,
    classes: tuple[str, ...],
    palette: np.ndarray,
    prediction: np.ndarray | None = None,
    rendered_depth: np.ndarray | None = None,
    *,
    with_gt: bool = True,
    gate: GateValues | None = None,
) -> SceneFrame:
    """The frame of a dataset sample (:class:`coocc.data.batch.Sample`); its GT unless
    ``with_gt`` is false or the sample has none (a volume of 255 only)."""
    images = (sample["images"].numpy().transpose(0, 2, 3, 1) * 255).round().astype(np.uint8)
    meta = sample["meta"]
    names = list(meta.get("cameras") or [f"camera_{i}" for i in range(len(images))])
    cameras = tuple(
        CameraView(
            str(names[c]),
            images[c],
            sample["projection"][c].numpy().astype(np.float64),
            sample["cam_to_lidar"][c].numpy().astype(np.float64),
        )
        for c in range(len(images))
    )
    gt = sample["occupancy"].numpy().astype(np.uint8)
    has_gt = with_gt and bool((gt != IGNORE).any())
    name = meta.get("token") or f"{meta.get('sequence', '')}_{meta.get('frame', '')}"
    return SceneFrame(
        str(name), grid, classes, palette, sample["points"].numpy().astype(np.float32),
        cameras, gt if has_gt else None, prediction, rendered_depth, gate,
    )  # fmt: skip


def dataset_frames(
    ds: Dataset,
    grid: VoxelGrid,
    classes: tuple[str, ...],
    palette: np.ndarray,
    *,
    model: CoOcc | None = None,
    device: torch.device | None = None,
    predictions_dir: Path | None = None,
    indices: Sequence[int] | None = None,
) -> Iterator[SceneFrame]:
    """The frames of ``ds`` (``indices``, default all) with the predictions of ``model``
    (with its rendered depth and GSFusion's gate) or those ``coocc predict`` wrote under
    ``predictions_dir``, or none."""
    from coocc.predict import predictions, read_written_prediction

    chosen = list(range(len(ds))) if indices is None else list(indices)
    if model is not None:
        run = predictions(model, ds, device or torch.device("cpu"), with_render=True,
                          indices=chosen)  # fmt: skip
        gates = GateRecorder(model)
        try:
            for sample, _, result in run:
                depth = result.get("render_depth")
                yield frame_of(sample, grid, classes, palette, result["labels"].numpy(),
                               None if depth is None else depth.numpy(),
                               gate=gates.take())  # fmt: skip
        finally:
            gates.close()
        return
    for i in chosen:
        sample = ds[i]
        labels = None
        if predictions_dir is not None:
            shape = tuple(sample["occupancy"].shape)
            labels = read_written_prediction(predictions_dir, sample["meta"], shape, len(classes))
        yield frame_of(sample, grid, classes, palette, labels)


class SceneError(ValueError):
    """No such scene in the split (the message lists its scenes)."""


def scene_indices(ds: Dataset, scene: str | None, count: int) -> list[int]:
    """The first ``count`` samples of ``ds`` in order, or of its scene ``scene`` (a
    nuScenes scene name, a SemanticKITTI sequence); a :class:`SceneError` lists the scenes
    when there is no such scene."""
    if scene is None:
        return list(range(min(count, len(ds))))
    if isinstance(ds, NuScenesOccupancy):
        names = [info.scene for info in ds.index.samples]
    else:
        names = [seq.name for seq, _ in ds.frames]
    chosen = [i for i, name in enumerate(names) if name == scene][:count]
    if not chosen:
        known = sorted(set(names))
        shown = ", ".join(known[:8]) + (", …" if len(known) > 8 else "")
        raise SceneError(f"no scene {scene!r} in the split; its scenes: {shown}")
    return chosen


def open_frames(
    data: str | Path, split: str, *, ckpt: Path | None = None, config: str | None = None,
    predictions_dir: Path | None = None, count: int = 40, scene: str | None = None,
    device: torch.device | None = None,
) -> tuple[Iterator[SceneFrame], int]:  # fmt: skip
    """The frames of a split the viewers show, and how many: its first ``count`` samples
    (of ``scene``, if given) with the predictions of the checkpoint ``ckpt`` or those
    ``coocc predict`` wrote under ``predictions_dir``, or the GT alone. Without a
    checkpoint the data is read by ``config`` (default tiny-synth), a preset on the
    data's own grid."""
    from coocc.config import load_config
    from coocc.data.build import data_grid_overrides, open_dataset
    from coocc.labels import class_names
    from coocc.labels import palette as palette_of
    from coocc.predict import load_model
    from coocc.preset_names import PRESET_NAMES

    model = None
    if ckpt is not None:
        cfg, model = load_model(ckpt, config=config, device=device or "cpu")
    else:
        base = config or "tiny-synth"
        cfg = load_config(base)
        if base in PRESET_NAMES:
            cfg = load_config(base, data_grid_overrides(cfg, data, split))
    ds = open_dataset(data, split, cfg, require_gt=False)
    chosen = scene_indices(ds, scene, count)
    grid = VoxelGrid.of(cfg.grid)
    names, colours = class_names(cfg.grid.dataset), palette_of(cfg.grid.dataset)
    frames = dataset_frames(ds, grid, names, colours, model=model, device=device,
                            predictions_dir=predictions_dir, indices=chosen)  # fmt: skip
    return frames, len(chosen)
