"""``coocc synth audit``: measured diagnostics of a generated nusc-sim set (docs/design.md
§10), each beside the target the test bed is built to meet.

The set's samples are split in index order: the first three quarters fit the probes
(classifiers, the trivial baseline), the last quarter scores them — whole samples apart,
so no instance is on both sides.
"""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from coocc.data.errors import DataFormatError
from coocc.data.formats import occ3d
from coocc.data.formats import occupancy as occ
from coocc.data.formats.files import read_npz
from coocc.data.formats.nuscenes_index import SampleInfo, load_index
from coocc.data.formats.occupancy import MAX_SCAN_POINTS
from coocc.data.formats.testbed import boxes_path, masks_path, panoptic_path, semantic_path
from coocc.data.images import load_image
from coocc.evaluation import ColumnModeBaseline
from coocc.labels import IGNORE
from coocc.metrics.confusion import ConfusionMatrix
from coocc.synth.annotations import ObjectBoxes, read_boxes
from coocc.synth.sim_scene import OBJECTS, VEHICLES
from coocc.synth.writers import GENERAL_TO_NUSC

MIN_SAMPLES = 8


class AuditError(ValueError):
    """The set cannot be audited (a user error: one line, no traceback)."""


@dataclass(frozen=True)
class Diagnostic:
    """One measured number, its target and whether it meets it."""

    name: str
    value: float
    target: str
    met: bool
    breakdown: tuple[tuple[str, float], ...] = ()  # the value by range band or by class


@dataclass(frozen=True)
class _Frame:
    points: np.ndarray  # (N, 5) key-frame points
    labels: np.ndarray  # (N,) classes
    instances: np.ndarray  # (N,) panoptic instance ids
    all_points: np.ndarray  # (M, 3) every sweep's points in the key frame
    gt: np.ndarray
    mask_lidar: np.ndarray
    mask_camera: np.ndarray
    images: list[np.ndarray]
    semantics: list[np.ndarray]
    boxes: ObjectBoxes


def _read(root: Path, info: SampleInfo) -> _Frame:
    key = occ.read_nuscenes_points(root / info.lidar_path)
    everything = [key[:, :3]]
    for sweep in info.sweeps:
        pts = occ.read_nuscenes_points(root / sweep.path)
        t = np.asarray(sweep.sweep_to_lidar)
        everything.append(pts[:, :3] @ t[:3, :3].T + t[:3, 3])
    # Two bytes a point, at most one label a point of the scan.
    arrays = read_npz(root / panoptic_path(info.token), "panoptic", [("data", "u")],
                      2 * MAX_SCAN_POINTS)  # fmt: skip
    if "data" not in arrays or arrays["data"].shape != (len(key),):
        raise DataFormatError(root / panoptic_path(info.token), "data", "not one label a point")
    panoptic = arrays["data"].astype(np.int64)
    assert info.occ_path is not None
    gt = occ.read_sparse(root / info.occ_path, occ.SURROUNDOCC)
    lidar, camera = occ3d.read_masks(root / masks_path(info.occ_path), gt.shape)
    images, semantics = [], []
    for cam in info.cameras.values():
        images.append(load_image(root / cam.path, cam.image_size, "image_size"))
        semantics.append(
            load_image(root / semantic_path(cam.path), cam.image_size, "image_size", mode="L")
        )
    return _Frame(
        key, GENERAL_TO_NUSC[panoptic // 1000], panoptic % 1000, np.concatenate(everything), gt,
        lidar, camera, images, semantics, read_boxes(root / boxes_path(info.token)),
    )  # fmt: skip


def _balanced_accuracy(truth: np.ndarray, guess: np.ndarray) -> float:
    classes = np.unique(truth)
    return float(np.mean([(guess[truth == c] == c).mean() for c in classes]))


def _probe(
    train_x: np.ndarray,
    train_y: np.ndarray,
    test_x: np.ndarray,
    test_y: np.ndarray,
    hidden: int,
    steps: int = 400,
    seed: int = 0,
) -> float:
    """Balanced accuracy on the test rows of a class-balanced classifier fitted on the
    train rows: linear when ``hidden`` is 0, else an MLP of two ``hidden``-wide layers."""
    torch.manual_seed(seed)
    classes = np.unique(train_y)
    lookup = {int(c): i for i, c in enumerate(classes)}
    y = torch.tensor([lookup[int(c)] for c in train_y])
    mean, std = train_x.mean(0), train_x.std(0) + 1e-6
    x = torch.tensor((train_x - mean) / std, dtype=torch.float32)
    width = x.shape[1]
    model: torch.nn.Module
    if hidden:
        model = torch.nn.Sequential(
            torch.nn.Linear(width, hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, hidden),
            torch.nn.ReLU(), torch.nn.Linear(hidden, len(classes)),
        )  # fmt: skip
    else:
        model = torch.nn.Linear(width, len(classes))
    weights = torch.tensor(
        1.0 / np.bincount(y.numpy(), minlength=len(classes)), dtype=torch.float32
    )
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    for _ in range(steps):
        opt.zero_grad()
        loss = torch.nn.functional.cross_entropy(model(x), y, weight=weights)
        loss.backward()  # type: ignore[no-untyped-call]
        opt.step()
    with torch.no_grad():
        tx = torch.tensor((test_x - mean) / std, dtype=torch.float32)
        guess = classes[model(tx).argmax(1).numpy()]
    return _balanced_accuracy(test_y, guess)


def _point_rows(frames: list[_Frame]) -> tuple[np.ndarray, np.ndarray]:
    x, y = [], []
    for f in frames:
        keep = np.isin(f.labels, OBJECTS)
        r = np.linalg.norm(f.points[keep, :3], axis=1)
        x.append(np.stack([f.points[keep, 3], np.log(r)], 1))
        y.append(f.labels[keep])
    return np.concatenate(x), np.concatenate(y)


def _cluster_rows(frames: list[_Frame]) -> tuple[np.ndarray, np.ndarray]:
    """Per vehicle instance with ≥ 5 key-frame returns: log count, log range, extents along
    the cluster's principal axes, height span, lowest z, mean intensity."""
    x, y = [], []
    for f in frames:
        for inst in np.unique(f.instances[np.isin(f.labels, VEHICLES)]):
            rows = (f.instances == inst) & np.isin(f.labels, VEHICLES)
            if rows.sum() < 5:
                continue
            p = f.points[rows]
            xy = p[:, :2] - p[:, :2].mean(0)
            _, _, axes = np.linalg.svd(xy, full_matrices=False)
            extent = np.ptp(xy @ axes.T, axis=0)
            x.append([np.log(rows.sum()), np.log(np.linalg.norm(p[:, :3].mean(0))), *extent,
                      np.ptp(p[:, 2]), p[:, 2].min(), p[:, 3].mean()])  # fmt: skip
            y.append(np.bincount(f.labels[rows]).argmax())
    return np.asarray(x, np.float64), np.asarray(y)


def _pixel_rows(frames: list[_Frame], per_class: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x, y = [], []
    for f in frames:
        rgb = np.concatenate([im.reshape(-1, 3) for im in f.images]).astype(np.float64) / 255
        cls = np.concatenate([s.reshape(-1) for s in f.semantics])
        for c in OBJECTS:
            rows = np.flatnonzero(cls == c)
            if len(rows):
                pick = rng.choice(rows, min(per_class, len(rows)), replace=False)
                x.append(rgb[pick])
                y.append(cls[pick])
    return np.concatenate(x), np.concatenate(y)


def _voxel_index(points: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    lo = np.array(occ.SURROUNDOCC.pc_range[:3])
    idx = np.floor((points - lo) / occ.SURROUNDOCC.voxel_size).astype(int)
    inside: np.ndarray = idx[np.all((idx >= 0) & (idx < shape), axis=1)]
    return inside


BANDS = (0.0, 10.0, 20.0, 30.0, 40.0, np.inf)  # metres from the LiDAR, in the ground plane


def _band_names() -> list[str]:
    return [f"{lo:.0f}–{hi:.0f} m" if np.isfinite(hi) else f"≥ {lo:.0f} m"
            for lo, hi in itertools.pairwise(BANDS)]  # fmt: skip


def _by_band(ranges: np.ndarray, flags: np.ndarray) -> tuple[tuple[str, float], ...]:
    """The share of ``flags`` in each range band that holds any."""
    band = np.digitize(ranges, BANDS[1:-1])
    return tuple(
        (name, float(flags[band == b].mean()))
        for b, name in enumerate(_band_names())
        if (band == b).any()
    )


def _lidar_sparsity(frames: list[_Frame]) -> list[Diagnostic]:
    """Object instances a camera sees (nuScenes counts ``num_lidar_pts`` per box) with under
    10 key-frame returns; camera-visible object voxels with no return of any sweep in them
    or in a face-adjacent voxel."""
    lo = np.array(occ.SURROUNDOCC.pc_range)
    few, few_range = [], []
    unseen, unseen_range = [], []
    for f in frames:
        b = f.boxes
        inside = np.all((b.centre[:, :2] > lo[:2]) & (b.centre[:, :2] < lo[3:5]), axis=1)
        keep = inside & (b.camera_pixels > 0)
        few.append(b.lidar_points[keep] < 10)
        few_range.append(np.linalg.norm(b.centre[keep, :2], axis=1))
        hit = np.zeros(f.gt.shape, bool)
        hit[tuple(_voxel_index(f.all_points, f.gt.shape).T)] = True
        near = hit.copy()
        for axis in range(3):
            for step in (-1, 1):
                near |= np.roll(hit, step, axis=axis)
        objects = np.argwhere(np.isin(f.gt, OBJECTS) & f.mask_camera)
        unseen.append(~near[tuple(objects.T)])
        centres = (objects + 0.5) * occ.SURROUNDOCC.voxel_size + lo[:3]
        unseen_range.append(np.linalg.norm(centres[:, :2], axis=1))
    flags, ranges = np.concatenate(few), np.concatenate(few_range)
    share = float(flags.mean()) if len(flags) else 0.0
    name = "camera-seen object instances under 10 key-frame returns"
    instances = Diagnostic(name, share, "≥ 0.30", share >= 0.3, _by_band(ranges, flags))
    flags, ranges = np.concatenate(unseen), np.concatenate(unseen_range)
    share = float(flags.mean()) if len(flags) else 0.0
    name = "camera-visible object voxels with no return within one voxel"
    voxels = Diagnostic(name, share, "≥ 0.30", share >= 0.3, _by_band(ranges, flags))
    return [instances, voxels]


PATCH = 32  # pixels: the patch around each probed pixel, at the written image size


def _patches(frames: list[_Frame], per_class: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3, PATCH, PATCH) float32 patches centred on object pixels, ≤ ``per_class`` a
    class spread over the frames, and their centre pixels' classes."""
    rng = np.random.default_rng(seed)
    per_image = max(1, per_class // sum(len(f.images) for f in frames))
    x, y = [], []
    half = PATCH // 2
    for f in frames:
        for im, sem in zip(f.images, f.semantics, strict=True):
            padded = np.pad(im, ((half, half), (half, half), (0, 0)), mode="edge")
            for c in OBJECTS:
                rows = np.argwhere(sem == c)
                if not len(rows):
                    continue
                pick = rows[rng.choice(len(rows), min(per_image, len(rows)), replace=False)]
                for u, v in pick:
                    x.append(padded[u : u + PATCH, v : v + PATCH])
                    y.append(c)
    patches = np.stack(x).transpose(0, 3, 1, 2).astype(np.float32) / 255.0
    return patches, np.asarray(y)


def _patch_probe(
    fit: list[_Frame], test: list[_Frame], steps: int = 1500, per_class: int = 3000
) -> Diagnostic:
    """A small CNN on object-pixel patches (at most ``per_class`` a class from the fit
    frames): the class is visible, as structure."""
    torch.manual_seed(0)
    tx, ty = _patches(fit, per_class, 2)
    vx, vy = _patches(test, 600, 3)
    classes = np.unique(ty)
    lookup = np.full(256, -1)
    lookup[classes] = np.arange(len(classes))
    y = torch.tensor(lookup[ty])

    def block(cin: int, cout: int) -> list[torch.nn.Module]:
        return [torch.nn.Conv2d(cin, cout, 3, padding=1), torch.nn.BatchNorm2d(cout),
                torch.nn.ReLU(), torch.nn.MaxPool2d(2)]  # fmt: skip

    model = torch.nn.Sequential(
        *block(3, 32), *block(32, 64), *block(64, 96), *block(96, 128),
        torch.nn.AdaptiveAvgPool2d(1), torch.nn.Flatten(), torch.nn.Linear(128, len(classes)),
    )  # fmt: skip
    weights = torch.tensor(
        1.0 / np.bincount(lookup[ty], minlength=len(classes)), dtype=torch.float32
    )
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=2e-3, total_steps=steps)
    x = torch.from_numpy(tx)
    gen = torch.Generator().manual_seed(0)
    model.train()
    for _ in range(steps):
        pick = torch.randint(len(x), (128,), generator=gen)
        batch = x[pick]
        flip = torch.rand(len(batch), generator=gen) < 0.5
        batch[flip] = batch[flip].flip(-1)
        # Colours are per instance: permuted channels and gains make colour useless, so
        # what the probe learns is structure.
        order = torch.stack([torch.randperm(3, generator=gen) for _ in range(len(batch))])
        batch = torch.gather(batch, 1, order[:, :, None, None].expand_as(batch))
        batch = batch * torch.empty(len(batch), 3, 1, 1).uniform_(0.6, 1.4, generator=gen)
        opt.zero_grad()
        loss = torch.nn.functional.cross_entropy(model(batch), y[pick], weight=weights)
        loss.backward()  # type: ignore[no-untyped-call]
        opt.step()
        sched.step()
    model.eval()
    with torch.no_grad():
        logits = torch.cat(
            [model(torch.from_numpy(vx[i : i + 512])) for i in range(0, len(vx), 512)]
        )
    guess = classes[logits.argmax(1).numpy()]
    acc = _balanced_accuracy(vy, guess)
    by_class = tuple((str(int(c)), float((guess[vy == c] == c).mean())) for c in np.unique(vy))
    return Diagnostic("patch CNN (32 × 32 px) → class, balanced accuracy (object pixels)", acc,
                      "≥ 0.80", acc >= 0.8, by_class)  # fmt: skip


def audit(data: str | Path, split: str = "train") -> list[Diagnostic]:
    """The diagnostics of ``data``'s ``index_SPLIT.json`` (a nusc-sim set)."""
    root = Path(data)
    index = load_index(root / f"index_{split}.json")
    if len(index.samples) < MIN_SAMPLES:
        raise AuditError(
            f"argument 'data': {len(index.samples)} samples; the audit needs {MIN_SAMPLES}"
        )
    frames = [_read(root, info) for info in index.samples]
    cut = (3 * len(frames)) // 4
    fit, test = frames[:cut], frames[cut:]
    out = []
    tx, ty = _point_rows(fit)
    vx, vy = _point_rows(test)
    bound = 1.0 / len(np.unique(vy)) + 0.1
    acc = _probe(tx, ty, vx, vy, hidden=32)
    out.append(Diagnostic("intensity + range → class, balanced accuracy (object points)", acc,
                          f"≤ chance + 0.10 = {bound:.3f}", acc <= bound))  # fmt: skip
    cx, cy = _cluster_rows(fit)
    ux, uy = _cluster_rows(test)
    acc = _probe(cx, cy, ux, uy, hidden=32)
    out.append(Diagnostic("point-cluster features → vehicle class, balanced accuracy", acc,
                          "≤ 0.60", acc <= 0.6))  # fmt: skip
    px, py = _pixel_rows(fit, 400, 0)
    qx, qy = _pixel_rows(test, 400, 1)
    acc = _probe(px, py, qx, qy, hidden=0)
    out.append(Diagnostic("per-pixel RGB → class, linear, balanced accuracy (object pixels)",
                          acc, "≤ 0.40", acc <= 0.4))  # fmt: skip
    out.append(_patch_probe(fit, test))
    out.extend(_lidar_sparsity(frames))
    scored = seen = 0
    for f in frames:
        keep = f.gt != IGNORE
        scored += int(keep.sum())
        seen += int((keep & (f.mask_lidar | f.mask_camera)).sum())
    share = seen / max(scored, 1)
    out.append(Diagnostic("scored voxels some sensor sees", share, "≥ 0.90", share >= 0.9))
    baseline = ColumnModeBaseline(16, fit[0].gt.shape)
    for f in fit:
        baseline.add(f.gt)
    guess = baseline.prediction()
    confusion = ConfusionMatrix(16)
    for f in test:
        confusion.update(guess, f.gt)
    miou = 100 * confusion.miou()
    scoring = tuple(
        (str(c + 1), float(100 * v)) for c, v in enumerate(confusion.iou()[1:]) if v > 0
    )
    out.append(Diagnostic("trivial baseline mIoU (per-voxel mode of the fit samples)", miou,
                          "≤ 3", miou <= 3, scoring))  # fmt: skip
    return out


def as_json(diagnostics: list[Diagnostic]) -> list[dict[str, object]]:
    return [asdict(d) for d in diagnostics]
