"""Torch datasets over the on-disk layouts. Each item is a :class:`coocc.data.batch.Sample`
(fields, shapes and frames documented there); :func:`coocc.data.batch.collate` batches
them."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
import torch
from torch.utils.data import Dataset

from coocc.data.augment import ImageAug, bev_flip_matrix, flip_bev, sample_image_aug
from coocc.data.batch import Sample, SparseDepth, new_tensor
from coocc.data.encoded import EncodedImages, read_jpeg
from coocc.data.errors import DataFormatError
from coocc.data.formats import occ3d
from coocc.data.formats import occupancy as occ
from coocc.data.formats import semantickitti as kitti
from coocc.data.formats.nuscenes_index import load_index
from coocc.data.formats.testbed import semantic_path
from coocc.data.geometry import depth_map, depth_pixels
from coocc.data.images import load_image
from coocc.data.paths import contained
from coocc.labels import IGNORE

GT_LAYOUTS: dict[str, occ.SparseLayout] = {
    "surroundocc": occ.SURROUNDOCC,
    "nuscenes-occupancy": occ.NUSC_OCCUPANCY,
    "occ3d": occ3d.LAYOUT,
}
"""An index's ``gt_layout`` → the grid of its GT."""


@dataclass(frozen=True)
class AugConfig:
    """Augmentation of one dataset; all off by default (evaluation)."""

    image_size: tuple[int, int] | None = None  # (H, W) network input; None: as stored
    scale_jitter: float = 0.0
    image_flip: bool = False
    bev_flip: bool = False
    image_rotation_deg: float = 0.0
    fast_images: bool = False
    """JPEG cameras decoded at 1/2, 1/4 or 1/8 of their size where the network input
    allows it (:meth:`ImageAug.decode_reduction`) and resized by torch (``data.image_decode
    = "fast"``); False: every pixel decoded, resized by Pillow."""
    compact: bool = False
    """Samples in a loader's transport form: ``images`` uint8 0..255 and the depth maps as
    their non-zero pixels, ``sparse_depth`` (a fraction of the bytes a worker hands over);
    :func:`coocc.data.batch.to_device` restores float32 images and the dense depth."""
    encoded_images: bool = False
    """JPEG cameras left encoded (the sample's ``encoded_images`` in place of ``images``),
    decoded and augmented by :func:`coocc.data.batch.to_device` on the batch's device
    (``data.image_decode = "device"`` in a training loader)."""

    @property
    def augments_images(self) -> bool:
        return self.scale_jitter > 0 or self.image_flip or self.image_rotation_deg > 0


def draw_image_augs(
    rng: np.random.Generator | None, sizes: list[tuple[int, int]], aug: AugConfig
) -> list[ImageAug]:
    """One :class:`ImageAug` per camera of (H0, W0) ``sizes``, drawn in camera order (the
    draws need only the sizes, so they come before any pixel is decoded)."""
    return [
        sample_image_aug(
            rng,
            size,
            aug.image_size or size,
            aug.scale_jitter,
            aug.image_flip,
            aug.image_rotation_deg,
        )
        for size in sizes
    ]


def _finish(
    images: list[np.ndarray] | EncodedImages,
    augs: list[ImageAug] | None,
    intrinsics: np.ndarray,
    cam_to_lidar: np.ndarray,
    points: np.ndarray,
    key_points: np.ndarray,
    occupancy: np.ndarray,
    aug: AugConfig,
    rng: np.random.Generator | None,
    meta: dict[str, Any],
    beams: np.ndarray | None = None,
    classes: list[np.ndarray] | None = None,
    num_classes: int = 0,
) -> Sample:
    """The sample's tensors; ``beams`` (P,) the ring of each point (None: unknown, −1).
    ``augs``: each image's, from :func:`draw_image_augs` (the images may then be decoded
    reduced); None draws them here from the images' shapes. With ``classes`` (one (H, W)
    class image per camera: the oracle camera) the sample's ``image_classes`` is their
    one-hot encoding over 0..``num_classes`` (resampled like the images, nearest); the
    RGB images stay the rendering target. ``images`` :class:`EncodedImages` (with their
    ``augs``) stay encoded: the sample's ``encoded_images``, decoded by ``to_device``."""
    encoded: EncodedImages | None = None
    decoded: list[np.ndarray] | None = None
    if isinstance(images, EncodedImages):
        encoded, augs = images, list(images.augs)
    else:
        decoded = images
        if augs is None:
            augs = draw_image_augs(rng, [img.shape[:2] for img in images], aug)
    outs, posts, hots = [], [], []
    for c, a in enumerate(augs):
        if decoded is not None:
            outs.append(a.apply(decoded[c], fast=aug.fast_images))
        posts.append(a.matrix())
        if classes is not None:
            seen = a.apply(classes[c], nearest=True).astype(np.int64)
            hots.append(np.eye(num_classes + 1, dtype=np.float32)[np.minimum(seen, num_classes)])
    post = np.stack(posts).astype(np.float32)
    if aug.bev_flip and rng is not None:
        fx, fy = bool(rng.random() < 0.5), bool(rng.random() < 0.5)
        points, occupancy, cam_to_lidar = flip_bev(points, occupancy, cam_to_lidar, fx, fy)
        key_points = key_points.copy()
        key_points[:, :3] = key_points[:, :3] @ bev_flip_matrix(fx, fy)[:3, :3].T
    rgb = None
    if decoded is not None:
        rgb = images_to_tensor(outs, torch.uint8 if aug.compact else torch.float32)
        h, w = rgb.shape[2:]
    elif len({a.out_size for a in augs}) == 1:
        h, w = augs[0].out_size
    else:
        raise ValueError(f"images of several sizes {sorted({a.out_size for a in augs})}")
    sparse = None
    if aug.compact or encoded is not None:
        sparse = sparse_depth(key_points, intrinsics, cam_to_lidar, post, (h, w))
    else:
        depth = new_tensor((len(augs), h, w), torch.float32)
        for c, out in enumerate(depth.numpy()):
            depth_map(key_points, intrinsics[c], cam_to_lidar[c], (h, w), post[c], out=out)
    sample = Sample(
        intrinsics=torch.from_numpy(intrinsics.astype(np.float32)),
        post_transform=torch.from_numpy(post),
        projection=torch.from_numpy((post.astype(np.float64) @ intrinsics).astype(np.float32)),
        cam_to_lidar=torch.from_numpy(cam_to_lidar.astype(np.float32)),
        points=torch.from_numpy(points.astype(np.float32)),
        points_beam=torch.from_numpy(
            np.full(len(points), -1, np.int64) if beams is None else beams.astype(np.int64)
        ),
        occupancy=torch.from_numpy(np.ascontiguousarray(occupancy)),
        meta=meta,
    )
    if sparse is not None:
        sample["sparse_depth"] = sparse
    else:
        sample["depth"] = depth
    if encoded is not None:
        sample["encoded_images"] = encoded
    else:
        assert rgb is not None
        sample["images"] = rgb
    if classes is not None:
        one_hot = np.stack(hots).transpose(0, 3, 1, 2)
        sample["image_classes"] = torch.from_numpy(np.ascontiguousarray(one_hot))
    return sample


def sparse_depth(
    points: np.ndarray,
    intrinsics: np.ndarray,
    cam_to_lidar: np.ndarray,
    post: np.ndarray,
    size: tuple[int, int],
) -> SparseDepth:
    """The (N, H, W) depth maps as their non-zero pixels (flat positions ascending): the
    values :func:`depth_map` writes, without the zeros."""
    h, w = size
    flats, values = [], []
    for c in range(len(intrinsics)):
        flat, z = depth_pixels(points, intrinsics[c], cam_to_lidar[c], size, post[c])
        flats.append(flat + c * h * w)  # ascending within and across cameras
        values.append(z.astype(np.float32))
    return SparseDepth(
        index=torch.from_numpy(np.concatenate(flats).astype(np.int64)),
        values=torch.from_numpy(np.concatenate(values)),
        shape=(len(intrinsics), h, w),
    )


def images_to_tensor(images: list[np.ndarray], dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(H, W, 3) uint8 images, one size → (N, 3, H, W) float32 in [0, 1] (one strided copy
    and one in-place divide: the values of ``astype(float32) / 255``), or uint8 as they
    are (``dtype`` torch.uint8)."""
    if dtype not in (torch.float32, torch.uint8):
        raise ValueError(f"argument 'dtype': torch.float32 or torch.uint8, got {dtype}")
    h, w = images[0].shape[:2]
    out = new_tensor((len(images), 3, h, w), dtype)
    with warnings.catch_warnings():  # Pillow's arrays are read-only; they are only read
        warnings.filterwarnings("ignore", "The given NumPy array is not writable")
        for c, img in enumerate(images):
            if img.shape != (h, w, 3):
                raise ValueError(f"image {c}: shape {img.shape}, the first is {(h, w, 3)}")
            out[c].copy_(torch.from_numpy(img).permute(2, 0, 1))
    return out.div_(255.0) if dtype == torch.float32 else out


class NuScenesOccupancy(Dataset[Sample]):
    """Samples of a nuScenes-layout index (``index_*.json``) with SurroundOcc,
    nuScenes-Occupancy or Occ3D GT.

    Built directly, it reads what its arguments say (10 sweeps, the images at the files'
    size, no augmentation), not what a model expects: for a model's inputs use
    ``coocc.open_dataset(root, split, cfg)``, which sets them from the config.

    The sample's frame is its GT's: the key frame's LiDAR for SurroundOcc and
    nuScenes-Occupancy, the ego frame for Occ3D (points, sweeps and cameras are moved there
    with the index's ``lidar_to_ego``; the Sample's ``cam_to_lidar`` is then camera → ego).
    Occ3D voxels outside ``gt_mask`` ("camera", "lidar" or "none") are IGNORE.

    With ``require_gt`` (the default: training and evaluation) every sample must have an
    ``occ_path``; one without is a :class:`DataFormatError` here, never an all-free grid.
    ``require_gt=False`` (prediction, pictures) accepts samples without GT and gives them
    an all-IGNORE occupancy (the metrics skip IGNORE voxels), never an all-free one.
    """

    def __init__(
        self,
        index_path: str | Path,
        *,
        sweeps: int = 10,
        aug: AugConfig | None = None,
        seed: int = 0,
        require_gt: bool = True,
        gt_mask: str = "camera",
        oracle_classes: int = 0,
    ) -> None:
        self.index_path = Path(index_path)
        self.root = self.index_path.parent
        self.index = load_index(self.index_path)
        if self.index.gt_layout not in GT_LAYOUTS:
            raise DataFormatError(self.index_path, "gt_layout", f"unknown {self.index.gt_layout!r}")
        self.layout = GT_LAYOUTS[self.index.gt_layout]
        if gt_mask not in occ3d.MASKS:
            raise ValueError(f"argument 'gt_mask': choose one of {list(occ3d.MASKS)}")
        self.gt_mask = gt_mask
        self.ego_frame = self.index.gt_layout == "occ3d"
        self._scenes: dict[str, list[Any]] | None = None
        self.require_gt = require_gt
        if require_gt:
            missing = [i for i, info in enumerate(self.index.samples) if not info.occ_path]
            if missing:
                self._no_gt(missing[0], len(missing) - 1)
        self.sweeps = sweeps
        self.oracle_classes = oracle_classes
        self.aug = aug or AugConfig()
        self.seed = seed
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.index.samples)

    def set_epoch(self, epoch: int) -> None:
        """Augmentation draws depend on (seed, epoch, index): reproducible runs."""
        self.epoch = epoch

    def occupancy(self, i: int, mask: str | None = None) -> np.ndarray:
        """(X, Y, Z) uint8 GT of sample i alone (no images or points are read); all IGNORE
        for a sample without GT when the dataset does not require it. Occ3D: outside
        ``mask`` (default the dataset's ``gt_mask``) IGNORE."""
        info = self.index.samples[i]
        if not info.occ_path:
            if self.require_gt:
                self._no_gt(i, 0)
            return np.full(self.layout.grid, IGNORE, np.uint8)
        if self.ego_frame:
            frame = occ3d.read_labels(self._file(info.occ_path, f"samples[{i}].occ_path"))
            return frame.masked(self.gt_mask if mask is None else mask)
        return occ.read_sparse(self._file(info.occ_path, f"samples[{i}].occ_path"), self.layout)

    def lidar_to_frame(self, i: int) -> np.ndarray:
        """4×4 from sample i's LiDAR frame to its GT frame (identity unless Occ3D)."""
        info = self.index.samples[i]
        if not self.ego_frame:
            return np.eye(4)
        assert info.lidar_to_ego is not None  # load_index requires it for Occ3D
        return np.asarray(info.lidar_to_ego, np.float64)

    def frame_origins(self, i: int) -> np.ndarray:
        """(T, 3) the LiDAR positions of every frame of sample i's scene, in time order,
        in sample i's GT frame (RayIoU's ray origins, :func:`coocc.metrics.query_origins`).
        Without poses (a version-1 index) only the sample's own LiDAR."""
        info = self.index.samples[i]
        own = self.lidar_to_frame(i)[:3, 3][None]
        if info.ego_to_global is None or info.lidar_to_ego is None:
            return own
        frame_to_global = np.asarray(info.ego_to_global) @ (
            np.eye(4) if self.ego_frame else np.asarray(info.lidar_to_ego)
        )
        global_to_frame = np.linalg.inv(frame_to_global)
        out = []
        for s in self._scene_frames()[info.scene]:
            lidar_to_global = np.asarray(s.ego_to_global) @ np.asarray(s.lidar_to_ego)
            out.append((global_to_frame @ lidar_to_global)[:3, 3])
        return np.stack(out)

    def _scene_frames(self) -> dict[str, list[Any]]:
        """Scene name → its samples with poses in time order, grouped once (every sample's
        :meth:`frame_origins` needs its scene's)."""
        if self._scenes is None:
            self._scenes = {}
            for s in sorted(self.index.samples, key=lambda s: s.timestamp):
                if s.ego_to_global is not None and s.lidar_to_ego is not None:
                    self._scenes.setdefault(s.scene, []).append(s)
        return self._scenes

    def _no_gt(self, i: int, more: int) -> NoReturn:
        token = self.index.samples[i].token
        others = f" (and {more} more sample{'s' if more > 1 else ''})" if more else ""
        raise DataFormatError(
            self.index_path,
            f"samples[{i}].occ_path",
            f"no ground truth for sample {token}{others}; training and evaluation need it "
            "(predict and viz do not)",
        )

    def __getitem__(self, i: int) -> Sample:
        info = self.index.samples[i]
        points, key5, rings = self.lidar_points(i)
        names = sorted(info.cameras)
        rng = np.random.default_rng([self.seed, self.epoch, i]) if self._augmenting() else None
        augs = draw_image_augs(rng, [info.cameras[n].image_size for n in names], self.aug)
        images = self.encoded_images(i, augs) if self.aug.encoded_images else self.images(i, augs)
        classes = [self._classes(i, n) for n in names] if self.oracle_classes else None
        intr = np.stack([np.asarray(info.cameras[n].intrinsics) for n in names])
        poses = np.stack([np.asarray(info.cameras[n].cam_to_lidar) for n in names])
        if self.ego_frame:
            to_frame = self.lidar_to_frame(i)
            poses = to_frame @ poses
            for part in (points, key5):
                part[:, :3] = part[:, :3].astype(np.float64) @ to_frame[:3, :3].T + to_frame[:3, 3]
        occupancy = self.occupancy(i)
        meta = {
            "token": info.token,
            "scene": info.scene,
            "cameras": names,
            "source": str(self.index_path),
        }
        return _finish(
            images, augs, intr, poses, points, key5, occupancy, self.aug, rng, meta, rings, classes,
            self.oracle_classes,
        )  # fmt: skip

    def lidar_points(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sample i's LiDAR in its key frame's LiDAR frame: (P, 5) float32 points (x, y, z,
        intensity, time ≤ 0 s) of the key frame and its ``sweeps − 1`` earlier sweeps,
        (K, 5) the key frame's alone (time 0; the depth maps' points) and (P,) int64
        rings."""
        info = self.index.samples[i]
        key = occ.read_nuscenes_points(self._file(info.lidar_path, f"samples[{i}].lidar_path"))
        sweeps = info.sweeps[: max(0, self.sweeps - 1)]
        scans = [
            occ.read_nuscenes_points(self._file(sw.path, f"samples[{i}].sweeps[{j}].path"))
            for j, sw in enumerate(sweeps)
        ]
        # One (P, 5) output, each scan moved into its rows (float64 product, cast once).
        points = np.empty((len(key) + sum(len(s) for s in scans), 5), np.float32)
        points[: len(key), :4] = key[:, :4]
        points[: len(key), 4] = 0.0
        rings = np.empty(len(points), np.int64)
        rings[: len(key)] = key[:, 4]
        start = len(key)
        for sw, pts in zip(sweeps, scans, strict=True):
            rows = slice(start, start + len(pts))
            t = np.asarray(sw.sweep_to_lidar)
            points[rows, :3] = pts[:, :3].astype(np.float64) @ t[:3, :3].T + t[:3, 3]
            points[rows, 3] = pts[:, 3]
            points[rows, 4] = sw.time
            rings[rows] = pts[:, 4]
            start += len(pts)
        return points, points[: len(key)].copy(), rings

    def images(self, i: int, augs: list[ImageAug] | None = None) -> list[np.ndarray]:
        """Sample i's camera images, (H, W, 3) uint8 each, cameras in name order; with
        ``augs`` (one per camera) each JPEG decoded at the reduction its augmentation
        allows (an (H / k, W / k) image; ``augs[c].apply`` takes it)."""
        names = sorted(self.index.samples[i].cameras)
        if augs is None or not self.aug.fast_images:
            return [self._image(i, n) for n in names]
        sizes = [self.index.samples[i].cameras[n].image_size for n in names]
        return [
            self._image(i, n, reduce=a.decode_reduction(size))
            for n, a, size in zip(names, augs, sizes, strict=True)
        ]

    def encoded_images(self, i: int, augs: list[ImageAug]) -> EncodedImages:
        """Sample i's JPEG cameras as their files' bytes (name order), each with its
        augmentation in ``augs``; their headers checked as :meth:`images` checks them."""
        names = sorted(self.index.samples[i].cameras)
        files, paths = [], []
        for name in names:
            cam = self.index.samples[i].cameras[name]
            where = f"samples[{i}].cameras.{name}"
            path = self._file(cam.path, f"{where}.path")
            files.append(read_jpeg(path, cam.image_size, f"{self.index_path} {where}.image_size"))
            paths.append(str(path))
        return EncodedImages(tuple(files), tuple(augs), tuple(paths), len(names))

    def _classes(self, i: int, name: str) -> np.ndarray:
        """The test bed's per-pixel class image of camera ``name`` (the oracle camera)."""
        return self._image(i, name, classes=True)

    def _image(self, i: int, name: str, classes: bool = False, reduce: int = 1) -> np.ndarray:
        """Camera ``name`` of sample i (``classes``: its class image beside it), which must
        have the size its index records: the intrinsics hold for that size, so another one
        (a resized copy) would project every point to the wrong pixel. (Resizing to the
        network input happens later, in the augmentation, with the intrinsics adjusted.)"""
        cam = self.index.samples[i].cameras[name]
        where = f"samples[{i}].cameras.{name}"
        path = semantic_path(cam.path) if classes else cam.path
        return load_image(
            self._file(path, f"{where}.path" + (" (its class image)" if classes else "")),
            tuple(cam.image_size), f"{self.index_path} {where}.image_size",
            mode="L" if classes else "RGB", reduce=reduce,
        )  # fmt: skip

    def _file(self, rel: str, field: str) -> Path:
        """The file an index path names, once it resolves inside the index's folder."""
        return contained(self.root, rel, self.index_path, field)

    def _augmenting(self) -> bool:
        a = self.aug
        return a.augments_images or a.bev_flip


class SemanticKittiSSC(Dataset[Sample]):
    """Frames of SemanticKITTI SSC sequences seen by ``cameras``: ``("image_2",)`` the
    left colour camera (the default), ``("image_2", "image_3")`` the stereo pair (each
    with its own projection, P2 and P3 of calib.txt).

    A sequence with voxel labels (``voxels/*.label``: the train and val sequences) gives
    its labelled frames. With ``require_gt`` (the default: training and evaluation) every
    sequence must have them; one without is a :class:`DataFormatError` naming it.
    ``require_gt=False`` (prediction, pictures) also reads sequences without labels (the
    benchmark's test sequences 11-21): their frames are those of ``voxels/*.bin`` (the
    frames the benchmark scores and wants predictions for), or of ``velodyne/*.bin`` where
    there is no voxel data, and their occupancy is all IGNORE (unknown), never all free.
    """

    def __init__(
        self,
        root: str | Path,
        sequences: list[str] | tuple[str, ...],
        *,
        aug: AugConfig | None = None,
        seed: int = 0,
        require_gt: bool = True,
        pre2020_shift: bool = False,
        cameras: tuple[str, ...] = ("image_2",),
    ) -> None:
        self.root = Path(root)
        self.pre2020_shift = pre2020_shift
        if not cameras or len(set(cameras)) != len(cameras) or set(cameras) - set(kitti.CAMERAS):
            raise ValueError(
                f"argument 'cameras': {list(cameras)}; choose distinct ones of "
                f"{list(kitti.CAMERAS)}"
            )
        self.cameras = tuple(cameras)
        if not sequences:
            raise DataFormatError(self.root, "sequences", "no sequence given")
        self.require_gt = require_gt
        self.frames: list[tuple[Path, str]] = []
        self.without_gt: set[Path] = set()  # sequence folders read without labels
        for s in sequences:
            seq = self.root / "sequences" / s
            if not seq.is_dir():
                raise DataFormatError(seq, "sequence", "folder not found")
            labels = sorted((seq / "voxels").glob("*.label"))
            if labels:
                self.frames += [(seq, label.stem) for label in labels]
            elif require_gt:
                raise DataFormatError(
                    seq / "voxels",
                    "label",
                    f"no ground truth (voxels/*.label) in sequence {s}; training and "
                    "evaluation need it (predict and viz do not)",
                )
            else:
                self.frames += [(seq, name) for name in _unlabelled_frames(seq)]
                self.without_gt.add(seq)
        self.calibs = {seq: kitti.read_calib(seq / "calib.txt") for seq, _ in self.frames}
        if "image_3" in self.cameras:
            for seq, calib in self.calibs.items():
                if calib.p3 is None:
                    raise DataFormatError(
                        seq / "calib.txt", "P3", "missing (the right camera, image_3, needs it)"
                    )
        self.aug = aug or AugConfig()
        self.seed = seed
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.frames)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def occupancy(self, i: int) -> np.ndarray:
        """(X, Y, Z) uint8 GT of frame i alone; all IGNORE for a frame of a sequence
        without labels (read only with ``require_gt=False``)."""
        seq, name = self.frames[i]
        if seq in self.without_gt:
            return np.full(kitti.GRID, IGNORE, np.uint8)
        shift = self.pre2020_shift
        invalid = kitti.read_bitmask(
            seq / "voxels" / f"{name}.invalid", "invalid", pre2020_shift=shift
        )
        return kitti.read_label(seq / "voxels" / f"{name}.label", invalid, pre2020_shift=shift)

    def __getitem__(self, i: int) -> Sample:
        seq, name = self.frames[i]
        calib = self.calibs[seq]
        pts = kitti.read_velodyne(seq / "velodyne" / f"{name}.bin")
        pts5 = np.concatenate([pts, np.zeros((len(pts), 1), np.float32)], axis=1)
        occupancy = self.occupancy(i)
        images = [self._image(seq, camera, name, calib) for camera in self.cameras]
        a = self.aug
        rng = np.random.default_rng([self.seed, self.epoch, i]) if a.augments_images else None
        # The KITTI volume is not symmetric about the sensor: no BEV flips here.
        aug = AugConfig(
            a.image_size, a.scale_jitter, a.image_flip, bev_flip=False,
            image_rotation_deg=a.image_rotation_deg,
        )  # fmt: skip
        meta = {
            "sequence": seq.name, "frame": name, "cameras": list(self.cameras), "source": str(seq)
        }  # fmt: skip
        return _finish(
            images,
            None,
            np.stack([calib.intrinsics(c) for c in self.cameras]),
            np.stack([calib.cam_to_lidar(c) for c in self.cameras]),
            pts5,
            pts5,
            occupancy,
            aug,
            rng,
            meta,
        )

    @staticmethod
    def _image(seq: Path, camera: str, name: str, calib: kitti.KittiCalib) -> np.ndarray:
        """Frame ``name``'s image of ``camera``. SemanticKITTI records no image size, so
        the check is the one the calibration allows: the camera's principal point must lie
        inside the image (an image resized after calibration moves it out, or far off
        centre)."""
        path = _image_path(seq, camera, name)
        image = load_image(path)
        h, w = image.shape[:2]
        k = calib.intrinsics(camera)
        cx, cy = float(k[0, 2]), float(k[1, 2])
        if not (0 <= cx <= w and 0 <= cy <= h):
            raise DataFormatError(
                path,
                "image",
                f"size (H, W) = ({h}, {w}), but the principal point of "
                f"{seq / 'calib.txt'} P{camera[-1]}, (cx, cy) = ({cx:g}, {cy:g}), lies outside it "
                "(calibration of another resolution?)",
            )
        return image


def _image_path(seq: Path, camera: str, name: str) -> Path:
    for ext in (".png", ".jpg"):
        p = seq / camera / f"{name}{ext}"
        if p.is_file():
            return p
    return seq / camera / f"{name}.png"


def _unlabelled_frames(seq: Path) -> list[str]:
    """Frame names of a sequence without voxel labels: those of ``voxels/*.bin`` (the
    benchmark's input volumes, every 5th scan), else of every ``velodyne/*.bin`` scan."""
    for folder in ("voxels", "velodyne"):
        names = sorted(p.stem for p in (seq / folder).glob("*.bin"))
        if names:
            return names
    raise DataFormatError(seq, "frames", "no voxels/*.label, voxels/*.bin or velodyne/*.bin")
