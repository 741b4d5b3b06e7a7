"""Writes synthetic samples in the real datasets' layouts, so that everything after this
point reads them through the same code as real data.

- nuScenes layout: ``index.json`` (our safe index), ``samples/LIDAR_TOP/*.pcd.bin``
  (float32 × 5: x, y, z, intensity, ring), ``sweeps/LIDAR_TOP/*.pcd.bin`` (in each
  sweep's own sensor frame), ``samples/<CAM>/*.png``, and the GT: SurroundOcc-style
  ``gts/<scene>/<token>.npy``, or Occ3D's ``gts/<scene>/<token>/labels.npz`` (ego frame,
  with the visibility masks; the index records the LiDAR → ego pose).
- nusc-sim's extra files (``coocc.data.formats.testbed``): panoptic point labels, object
  boxes with their LiDAR and camera counts, per-pixel class images, visibility masks.
- SemanticKITTI layout: ``sequences/SS/{velodyne,image_2,voxels}`` and ``calib.txt``.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np
from PIL import Image

from coocc.data.formats import occ3d
from coocc.data.formats import occupancy as occ
from coocc.data.formats import semantickitti as kitti
from coocc.data.formats.files import write_atomic, write_npz
from coocc.data.formats.nuscenes_index import (
    SAFE_NAME_RULE,
    CameraInfo,
    SampleIndex,
    SampleInfo,
    SweepInfo,
    is_safe_name,
    save_index,
)
from coocc.data.formats.testbed import boxes_path, masks_path, panoptic_path, semantic_path
from coocc.labels import IGNORE
from coocc.synth.annotations import write_boxes
from coocc.synth.sample import SynthSample
from coocc.synth.sensors import Sweep

# nuScenes class → SemanticKITTI class (docs/design.md §4 tables); IGNORE stays IGNORE.
NUSC_TO_KITTI = np.array(
    [0, 14, 2, 5, 1, 5, 3, 6, 18, 5, 4, 9, 10, 11, 17, 13, 15] + [0] * 238 + [IGNORE],
    dtype=np.uint8,
)


# nuScenes-lidarseg's general classes for each of our 16 (a representative of each), and
# the challenge's learning map back (docs/design.md §4).
NUSC_TO_GENERAL = np.array(
    [0, 9, 14, 16, 17, 18, 21, 2, 12, 22, 23, 24, 25, 26, 27, 28, 30], np.uint16
)
GENERAL_TO_NUSC = np.zeros(32, np.uint8)
for _general, _ours in (
    (9, 1), (14, 2), (15, 3), (16, 3), (17, 4), (18, 5), (21, 6), (2, 7), (3, 7), (4, 7),
    (6, 7), (12, 8), (22, 9), (23, 10), (24, 11), (25, 12), (26, 13), (27, 14), (28, 15),
    (30, 16),
):  # fmt: skip
    GENERAL_TO_NUSC[_general] = _ours


def write_panoptic(path: Path, sweep: Sweep) -> None:
    """nuScenes-panoptic's per-point ``data``: general class × 1000 + instance (uint16)."""
    assert sweep.instances is not None
    general = NUSC_TO_GENERAL[sweep.labels].astype(np.uint32)
    write_npz(path, data=(general * 1000 + sweep.instances % 1000).astype(np.uint16))


def _write_png(path: Path, image: np.ndarray) -> None:
    _write_image(path, image, "png")


def _write_image(path: Path, image: np.ndarray, image_format: str) -> None:
    """``png`` lossless; ``jpg`` baseline JPEG at quality 90 with 4:2:0 chroma, as
    nuScenes' camera files are."""
    import io

    buf = io.BytesIO()
    if image_format == "jpg":
        Image.fromarray(image).save(buf, format="JPEG", quality=90, subsampling="4:2:0")
    else:
        Image.fromarray(image).save(buf, format="PNG")
    write_atomic(path, buf.getvalue())


def _lidar_bin(sweep: Sweep, origin: np.ndarray) -> np.ndarray:
    """(N, 5) x, y, z, intensity, ring (the beam, 0 the top one) in the sweep's own
    sensor frame."""
    pts = sweep.points[:, :3] - origin
    ring = np.zeros(len(pts)) if sweep.beams is None else sweep.beams
    return np.concatenate([pts, sweep.points[:, 3:4], ring[:, None]], axis=1).astype("<f4")


def write_nuscenes(
    root: str | Path,
    samples: Iterable[SynthSample],
    split: str = "train",
    samples_per_scene: int = 1,
    *,
    gt_layout: str = "surroundocc",
    lidar_in_ego: tuple[float, float, float] = (0.0, 0.0, 0.0),
    image_format: str = "png",
) -> Path:
    """Writes the samples (each as it arrives: a generator keeps one in memory) and returns
    the index path. ``gt_layout``: "surroundocc" (``gts/SCENE/TOKEN.npy``, [x, y, z,
    label]), "nuscenes-occupancy" (OpenOccupancy's ``nuScenes-Occupancy/scene_SCENE/
    occupancy/TOKEN.npy``, [z, y, x, label] on its 0.2 m grid) or "occ3d", which needs
    samples with visibility masks; ``lidar_in_ego`` is then the LiDAR's position in the
    ego frame (the GT grid is the same voxels in both frames). ``image_format``: the camera
    files, "png" or "jpg" (JPEG at quality 90, like nuScenes')."""
    layouts = {"surroundocc": occ.SURROUNDOCC, "nuscenes-occupancy": occ.NUSC_OCCUPANCY}
    if gt_layout not in (*layouts, "occ3d"):
        raise ValueError(
            f"argument 'gt_layout': 'surroundocc', 'nuscenes-occupancy' or 'occ3d', got "
            f"{gt_layout!r}"
        )
    if not is_safe_name(split):
        raise ValueError(f"argument 'split': not a plain file name ({SAFE_NAME_RULE})")
    if image_format not in ("png", "jpg"):
        raise ValueError(f"argument 'image_format': 'png' or 'jpg', got {image_format!r}")
    root = Path(root)
    lidar_to_ego = np.eye(4)
    lidar_to_ego[:3, 3] = lidar_in_ego
    infos = []
    for i, s in enumerate(samples):
        if gt_layout == "occ3d" and s.mask_camera is None:
            raise ValueError("argument 'samples': the occ3d layout needs visibility masks")
        token = f"synth{s.seed:08d}"
        scene = f"scene-{i // samples_per_scene:04d}"
        lidar_rel = f"samples/LIDAR_TOP/{token}.pcd.bin"
        key = s.sweeps[0]
        write_atomic(root / lidar_rel, _lidar_bin(key, s.sweep_origins[0]).tobytes())
        sweeps = []
        for k in range(1, len(s.sweeps)):
            rel = f"sweeps/LIDAR_TOP/{token}_{k:02d}.pcd.bin"
            write_atomic(root / rel, _lidar_bin(s.sweeps[k], s.sweep_origins[k]).tobytes())
            transform = np.eye(4)
            transform[:3, 3] = s.sweep_origins[k]
            sweeps.append(SweepInfo(rel, transform.tolist(), s.sweeps[k].time))
        cams = {}
        for cam, img, written in zip(s.cameras, s.images, s.written_cam_to_lidar, strict=True):
            rel = f"samples/{cam.name}/{token}.{image_format}"
            _write_image(root / rel, img.image, image_format)
            cams[cam.name] = CameraInfo(
                rel,
                cam.intrinsics.astype(np.float64).tolist(),
                written.astype(np.float64).tolist(),
                cam.image_size,
            )
        if key.instances is not None:  # nusc-sim: the labels the audit and the oracle read
            write_panoptic(root / panoptic_path(token), key)
            for cam, img in zip(s.cameras, s.images, strict=True):
                _write_png(root / semantic_path(f"samples/{cam.name}/{token}.png"), img.labels)
        if s.boxes is not None:
            write_boxes(root / boxes_path(token), s.boxes)
        if gt_layout == "occ3d":
            occ_rel = f"gts/{scene}/{token}/labels.npz"
            semantics = np.where(s.occupancy == IGNORE, 0, s.occupancy).astype(np.uint8)
            assert s.mask_lidar is not None and s.mask_camera is not None
            occ3d.write_labels(root / occ_rel, semantics, s.mask_lidar, s.mask_camera)
        else:
            occ_rel = (
                f"gts/{scene}/{token}.npy"
                if gt_layout == "surroundocc"
                else f"nuScenes-Occupancy/scene_{scene}/occupancy/{token}.npy"
            )
            compact = np.int16 if key.instances is not None else np.int64
            occ.write_sparse(root / occ_rel, s.occupancy, layouts[gt_layout], compact)
            if s.mask_lidar is not None and s.mask_camera is not None:
                occ3d.write_masks(root / masks_path(occ_rel), s.mask_lidar, s.mask_camera)
        infos.append(
            SampleInfo(
                token, scene, 1_000_000 * i, lidar_rel, sweeps, cams, occ_rel,
                lidar_to_ego.tolist(),
            )
        )  # fmt: skip
    index_path = root / f"index_{split}.json"
    save_index(index_path, SampleIndex(gt_layout, split, infos))
    return index_path


def write_kitti(root: str | Path, samples: Iterable[SynthSample], sequence: str = "00") -> Path:
    """Writes the samples (each as it arrives) as frames of one SemanticKITTI sequence: the
    cameras ``image_2`` and, when the rig has it, ``image_3`` (rectified: the same
    orientation as image_2); the target grid must be SemanticKITTI's 256×256×32. Returns
    the sequence folder."""
    seq = Path(root) / "sequences" / sequence
    first: SynthSample | None = None
    for frame, s in enumerate(samples):
        if s.occupancy.shape != kitti.GRID:
            raise ValueError(
                f"argument 'samples': occupancy grid {s.occupancy.shape} is not {kitti.GRID}"
            )
        names = [c.name for c in s.cameras]
        if names not in (["image_2"], ["image_2", "image_3"]):
            raise ValueError(
                f"argument 'samples': the KITTI layout's cameras are image_2 and optionally "
                f"image_3, got {names}"
            )
        first = s if first is None else first
        name = f"{frame:06d}"
        pts = s.sweeps[0].points
        kitti.write_velodyne(seq / "velodyne" / f"{name}.bin", pts[:, :4])
        for cam, img in zip(s.cameras, s.images, strict=True):
            _write_png(seq / cam.name / f"{name}.png", img.image)
        classes = NUSC_TO_KITTI[s.occupancy]
        unknown = classes == IGNORE  # unobserved interiors: SemanticKITTI's invalid voxels
        kitti.write_label(seq / "voxels" / f"{name}.label", np.where(unknown, 0, classes))
        kitti.write_bitmask(seq / "voxels" / f"{name}.bin", (classes > 0) & ~unknown)
        kitti.write_bitmask(seq / "voxels" / f"{name}.invalid", unknown)
        kitti.write_bitmask(seq / "voxels" / f"{name}.occluded", np.zeros(kitti.GRID, bool))
    if first is None:
        raise ValueError("argument 'samples': none")
    written = first.written_cam_to_lidar.astype(np.float64)
    p2 = np.zeros((3, 4))
    p2[:, :3] = first.cameras[0].intrinsics
    p3 = None
    if len(first.cameras) == 2:  # P3 = K3 [I | t]: camera 2's frame seen from camera 3
        between = np.linalg.inv(written[1]) @ written[0]
        if not np.allclose(between[:3, :3], np.eye(3), atol=1e-6):
            raise ValueError(
                "argument 'samples': KITTI's P3 is rectified: image_3 must share image_2's "
                "orientation (a written calibration error rotated one of them)"
            )
        rectified = np.hstack([np.eye(3), between[:3, 3:]])
        p3 = first.cameras[1].intrinsics.astype(np.float64) @ rectified
    kitti.write_calib(seq / "calib.txt", kitti.KittiCalib(p2, np.linalg.inv(written[0]), p3))
    return seq
