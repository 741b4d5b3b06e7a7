"""The training input pipeline at the paper's resolutions: samples per second of coocc's
``DataLoader`` and its stages, next to the authors' pipeline steps as mmdetection3d runs
them, and how many loader workers the paper's GPU step needs.

Run: ``make bench-loader`` (or ``python -m benchmarks.loader [--data DIR] [--json PATH]``).
The data is a nuScenes-layout set at real sizes, written once by ``coocc synth --preset
nusc-full --image-format jpg`` (six 1600×900 JPEGs at quality 90, ten ~31k-point sweeps,
200×200×16 SurroundOcc GT per sample). Rows:

- stages: one process, per sample, median ms of each stage: decode (6 JPEGs),
  resize/augment (6 images to the network input as a tensor), sweeps (10 scans read and
  moved to the key frame), depth maps (6 cameras), GT, collate; coocc's last row, the
  uint8 → float conversion ``to_device`` does (on a GPU: there). With ``--image-decode
  device`` the workers only read the JPEG files ("decode"), and "resize/augment" is the
  decode and augmentation ``to_device`` then does on ``--device`` (nvJPEG on CUDA).
- peer: the same stages the way the authors' mmdet3d pipeline does them, written out
  plainly (:class:`PeerPipeline`): ``cv2.imread`` (mmcv's backend), ``cv2.resize`` and a
  crop slice, float conversion per image, ``np.fromfile`` and a float64 ``@`` per sweep
  (``LoadPointsFromMultiSweeps``), BEVDepth's per-camera numpy projection, OpenOccupancy's
  LoadOccupancy densify, ``default_collate``.
- DataLoader: each pipeline as a batch-1 ``DataLoader`` (coocc: the trainer's dataset
  and collate) with 0, 1 and 2 workers, samples/s over the set after a warm-up pass
  (with ``--image-decode device``, each batch also through ``to_device`` on ``--device``:
  the decode is part of the loader's work there).

Per worker a loader delivers the 1-worker rate; the paper's step on one A40 (0.45 s at
R50 256×704, 0.58 s at R101 896×1600) needs ⌈1 / (rate · step)⌉ workers to stay fed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, default_collate

from benchmarks.harness import median_ms
from coocc.config import CoOccConfig, load_config
from coocc.data.batch import collate, to_device
from coocc.data.build import open_dataset
from coocc.data.datasets import NuScenesOccupancy, draw_image_augs, images_to_tensor, sparse_depth
from coocc.data.encoded import decode

PRESETS = {"nusc-r50-256x704": 0.45, "nusc-r50-896x1600": 0.58}
"""Preset → the paper's per-sample step on one A40 (s): the time a loader must beat."""
DEFAULT_DATA = Path("bench-results/loader-data")


def ensure_data(root: Path, samples: int) -> None:
    if (root / "index_train.json").is_file():
        return
    from coocc.cli import main as coocc

    args = ["synth", "--preset", "nusc-full", "--image-format", "jpg", "--samples",
            str(samples), "--out", str(root)]  # fmt: skip
    print("writing the loader's data: coocc", " ".join(args))
    coocc(args, standalone_mode=False)


# --- coocc ---------------------------------------------------------------------------


def coocc_dataset(cfg: CoOccConfig, root: Path) -> NuScenesOccupancy:
    """The training set as the trainer opens it (compact samples: to_device restores)."""
    ds = open_dataset(root, "train", cfg, train=True, compact=True)
    assert isinstance(ds, NuScenesOccupancy)
    return ds


def coocc_stages(
    ds: NuScenesOccupancy, i: int, device: torch.device
) -> dict[str, Callable[[], Any]]:
    """Each stage of coocc's sample i as a call (inputs of later stages computed once)."""
    size = ds.aug.image_size
    assert size is not None
    info = ds.index.samples[i]
    names = sorted(info.cameras)
    intr = [np.asarray(info.cameras[n].intrinsics) for n in names]
    poses = [np.asarray(info.cameras[n].cam_to_lidar) for n in names]
    sizes = [tuple(info.cameras[n].image_size) for n in names]
    augs = draw_image_augs(np.random.default_rng(0), sizes, ds.aug)
    images = ds.images(i, augs)
    _, key5, _ = ds.lidar_points(i)
    post = np.stack([a.matrix() for a in augs])
    sample = ds[i]
    batch = collate([sample])
    if ds.aug.encoded_images:
        encoded = ds.encoded_images(i, augs)
        decode_stages = {
            "decode": lambda: ds.encoded_images(i, augs),
            "resize/augment": lambda: _synced(device, lambda: decode(encoded, device)),
        }
    else:
        decode_stages = {
            "decode": lambda: ds.images(i, augs),
            "resize/augment": lambda: images_to_tensor(
                [a.apply(im, fast=ds.aug.fast_images) for a, im in zip(augs, images, strict=True)],
                torch.uint8,
            ),
        }
    return {
        **decode_stages,
        "sweeps": lambda: ds.lidar_points(i),
        "depth maps": lambda: sparse_depth(key5, np.stack(intr), np.stack(poses), post, size),
        "GT": lambda: ds.occupancy(i),
        "collate": lambda: collate([sample]),
        "whole sample": lambda: collate([ds[i]]),
        "to float (main)": lambda: _synced(device, lambda: to_device(batch, device)),
    }


def _synced(device: torch.device, fn: Callable[[], Any]) -> Any:
    """``fn()``, finished on ``device`` before it returns (CUDA runs asynchronously)."""
    out = fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return out


# --- the authors' pipeline, as mmdetection3d runs it -----------------------------------


@dataclass(frozen=True)
class PeerInputs:
    """What the authors' info pickle gives the pipeline for one sample."""

    images: list[str]
    intrinsics: list[np.ndarray]
    cam_to_lidar: list[np.ndarray]
    key: str
    sweeps: list[tuple[str, np.ndarray, float]]
    gt: str


class PeerPipeline:
    """The same stages the mmdet3d way: LoadMultiViewImageFromFiles with mmcv's cv2
    backend, an mmcv-style resize and bottom crop, LoadPointsFromMultiSweeps (float64
    ``@`` per sweep), BEVDepth's per-camera depth map, OpenOccupancy's LoadOccupancy
    (the sparse rows into a grid), ``default_collate``'s stack."""

    def __init__(self, cfg: CoOccConfig, ds: NuScenesOccupancy) -> None:
        self.ds = ds
        self.h, self.w = cfg.camera.image_size
        self.grid = ds.layout.grid

    def __len__(self) -> int:
        return len(self.ds)

    def inputs(self, i: int) -> PeerInputs:
        info, root = self.ds.index.samples[i], self.ds.root
        names = sorted(info.cameras)
        return PeerInputs(
            [str(root / info.cameras[n].path) for n in names],
            [np.asarray(info.cameras[n].intrinsics) for n in names],
            [np.asarray(info.cameras[n].cam_to_lidar) for n in names],
            str(root / info.lidar_path),
            [
                (str(root / s.path), np.asarray(s.sweep_to_lidar), s.time)
                for s in info.sweeps[: self.ds.sweeps - 1]
            ],
            str(root / str(info.occ_path)),
        )

    @staticmethod
    def decode(inp: PeerInputs) -> list[np.ndarray]:
        import cv2

        return [cv2.cvtColor(cv2.imread(p, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
                for p in inp.images]  # fmt: skip

    def augment(self, images: list[np.ndarray]) -> torch.Tensor:
        import cv2

        h, w = self.h, self.w
        outs = []
        for im in images:
            h0, w0 = im.shape[:2]
            s = max(h / h0, w / w0)
            rh, rw = round(h0 * s), round(w0 * s)
            r = cv2.resize(im, (rw, rh), interpolation=cv2.INTER_LINEAR)
            left = (rw - w) // 2
            outs.append(r[rh - h :, left : left + w])
        return torch.from_numpy(np.stack(outs).astype(np.float32) / 255.0).permute(0, 3, 1, 2)

    @staticmethod
    def points(inp: PeerInputs) -> np.ndarray:
        key = np.fromfile(inp.key, dtype=np.float32).reshape(-1, 5)
        parts = [np.concatenate([key[:, :4], np.zeros((len(key), 1), np.float32)], 1)]
        for path, t, dt in inp.sweeps:
            pts = np.fromfile(path, dtype=np.float32).reshape(-1, 5)
            pts[:, :3] = pts[:, :3] @ t[:3, :3].T + t[:3, 3]
            pts[:, 4] = dt
            parts.append(pts)
        return np.concatenate(parts)

    def depth(self, inp: PeerInputs) -> np.ndarray:
        """BEVDepth's map_pointcloud_to_image and depth-map fill, per camera."""
        h, w = self.h, self.w
        key = np.fromfile(inp.key, dtype=np.float32).reshape(-1, 5)
        out = []
        for intr, pose in zip(inp.intrinsics, inp.cam_to_lidar, strict=True):
            lidar_to_cam = np.linalg.inv(pose)
            cam = key[:, :3] @ lidar_to_cam[:3, :3].T + lidar_to_cam[:3, 3]
            z = cam[:, 2]
            uv = cam @ intr.T
            uv = uv[:, :2] / np.maximum(uv[:, 2:3], 1e-6)
            s = max(h / 900, w / 1600)
            uv = uv * s - np.array([(round(1600 * s) - w) // 2, round(900 * s) - h])
            ok = (z > 1.0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
            m = np.zeros((h, w), np.float32)
            u, v = uv[ok].astype(np.int64).T
            m[v, u] = z[ok]
            out.append(m)
        return np.stack(out)

    def gt(self, inp: PeerInputs) -> np.ndarray:
        rows = np.load(inp.gt)
        occ = np.zeros(self.grid, np.uint8)
        xyz = rows[:, :3].astype(np.int64)
        occ[xyz[:, 0], xyz[:, 1], xyz[:, 2]] = rows[:, 3]
        return occ

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        inp = self.inputs(i)
        return {
            "images": self.augment(self.decode(inp)),
            "points": torch.from_numpy(self.points(inp)),
            "depth": torch.from_numpy(self.depth(inp)),
            "occupancy": torch.from_numpy(self.gt(inp)),
        }

    def stages(self, i: int) -> dict[str, Callable[[], Any]]:
        inp = self.inputs(i)
        images = self.decode(inp)
        sample = self[i]
        return {
            "decode": lambda: self.decode(inp),
            "resize/augment": lambda: self.augment(images),
            "sweeps": lambda: self.points(inp),
            "depth maps": lambda: self.depth(inp),
            "GT": lambda: self.gt(inp),
            "collate": lambda: default_collate([sample]),
            "whole sample": lambda: default_collate([self[i]]),
        }


def loader_rate(
    dataset: Any,
    collate_fn: Callable[[Any], Any],
    workers: int,
    passes: int,
    finish: Callable[[Any], Any] = lambda batch: batch,
) -> float:
    """Samples/s of a batch-1 DataLoader over ``passes`` passes of the set (after one
    pass that starts the workers and fills the page cache), ``finish`` applied to each
    batch in the main process."""
    loader = DataLoader(dataset, batch_size=1, shuffle=False, collate_fn=collate_fn,
                        num_workers=workers, persistent_workers=workers > 0)  # fmt: skip
    for batch in loader:
        finish(batch)
    start = time.perf_counter()
    n = 0
    for _ in range(passes):
        for batch in loader:
            finish(batch)
            n += 1
    return n / (time.perf_counter() - start)


def stage_tables(
    pipelines: list[Callable[[int], dict[str, Callable[[], Any]]]], samples: int, repeat: int
) -> list[dict[str, float]]:
    """Per pipeline, stage → median over samples of its median ms. The pipelines take
    turns sample by sample, after one untimed pass of each over the first sample (the
    first pass over a fresh heap and page cache is slower for whoever goes first)."""
    for stages in pipelines:
        for fn in stages(0).values():
            fn()
    per: list[dict[str, list[float]]] = [{} for _ in pipelines]
    for i in range(samples):
        for stages, table in zip(pipelines, per, strict=True):
            for name, fn in stages(i).items():
                table.setdefault(name, []).append(median_ms(fn, repeat))
    return [{k: statistics.median(v) for k, v in table.items()} for table in per]


def render_md(out: dict[str, Any]) -> str:
    """The run as markdown: per preset, ms per stage side by side, then the loaders."""
    lines = []
    for preset, r in out["presets"].items():
        ours, theirs = r["stages_ms"]["coocc"], r["stages_ms"]["peer"]
        h, w = r["image_size"]
        lines += [
            f"**{preset}** ({h}×{w}, `image_decode = {r['image_decode']}`), ms per sample:",
            "",
            "| stage | coocc | peer | peer / coocc |",
            "|---|---|---|---|",
        ]
        for stage, a in ours.items():
            b = theirs.get(stage)
            ratio = f"{b / a:.2f}×" if b is not None else ""
            lines.append(f"| {stage} | {a:.1f} | {'' if b is None else f'{b:.1f}'} | {ratio} |")
        lines += ["", "| DataLoader | coocc samples/s | peer samples/s | coocc / peer |",
                  "|---|---|---|---|"]  # fmt: skip
        for workers, rate in r["loader_samples_per_s"].items():
            lines.append(
                f"| {workers} worker{'s' if workers != '1' else ''} | {rate['coocc']:.2f} | "
                f"{rate['peer']:.2f} | {rate['coocc'] / rate['peer']:.2f}× |"
            )
        need = r["workers_needed"]
        lines += [
            "",
            f"Per worker {r['speedup_per_worker']:.2f}× the peer; the paper's "
            f"{r['paper_step_ms']:.0f} ms A40 step needs {need['coocc']} coocc worker(s), "
            f"{need['peer']} of the peer's.",
            "",
        ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--samples", type=int, default=6, help="samples the set holds")
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--passes", type=int, default=2, help="timed passes of the loader")
    parser.add_argument("--repeat", type=int, default=3, help="calls per stage and sample")
    parser.add_argument("--presets", nargs="+", default=list(PRESETS), choices=list(PRESETS))
    parser.add_argument("--json", type=Path, default=Path("bench-results/loader.json"))
    parser.add_argument("--md", type=Path, help="also write the tables (markdown) here")
    parser.add_argument(
        "--image-decode", choices=["exact", "fast", "device"], help="override data.image_decode"
    )
    parser.add_argument(
        "--device", default="cpu", help="where to_device puts (and, with device decode, "
        "decodes) coocc's batches",
    )  # fmt: skip
    args = parser.parse_args(argv)
    ensure_data(args.data, args.samples)
    device = torch.device(args.device)
    torch.set_num_threads(os.cpu_count() or 1)
    out: dict[str, Any] = {
        "meta": {"machine": platform.platform(), "cpus": os.cpu_count(), "data": str(args.data)},
        "presets": {},
    }
    for preset in args.presets:
        cfg = load_config(preset)
        if args.image_decode:
            cfg = cfg.model_copy(
                update={"data": cfg.data.model_copy(update={"image_decode": args.image_decode})}
            )
        ds = coocc_dataset(cfg, args.data)
        peer = PeerPipeline(cfg, ds)
        n = min(args.samples, len(ds))
        ours, theirs = stage_tables(
            [lambda i: coocc_stages(ds, i, device), peer.stages],  # noqa: B023
            n, args.repeat,
        )  # fmt: skip
        finish = (
            (lambda b: _synced(device, lambda: to_device(b, device)))
            if ds.aug.encoded_images
            else (lambda b: b)
        )
        rates = {
            w: {
                "coocc": loader_rate(ds, collate, w, args.passes, finish),
                "peer": loader_rate(peer, default_collate, w, args.passes),
            }
            for w in args.workers
        }
        step_ms = PRESETS[preset] * 1e3
        per_worker = {k: rates[1][k] if 1 in rates else 1e3 / stage["whole sample"]
                      for k, stage in (("coocc", ours), ("peer", theirs))}  # fmt: skip
        result = {
            "image_size": list(cfg.camera.image_size),
            "image_decode": cfg.data.image_decode,
            "device": str(device),
            "stages_ms": {"coocc": ours, "peer": theirs},
            "loader_samples_per_s": {str(w): r for w, r in rates.items()},
            "paper_step_ms": step_ms,
            "per_worker_samples_per_s": per_worker,
            "workers_needed": {k: math.ceil(1e3 / (r * step_ms)) for k, r in per_worker.items()},
            "speedup_per_worker": per_worker["coocc"] / per_worker["peer"],
        }
        out["presets"][preset] = result
        print(f"\n{preset} ({cfg.camera.image_size[0]}x{cfg.camera.image_size[1]}), ms per sample")
        print(f"{'stage':<18}{'coocc':>9}{'peer':>9}{'peer/coocc':>12}")
        for stage in ours:
            a, b = ours[stage], theirs.get(stage, float("nan"))
            print(f"{stage:<18}{a:>9.1f}{b:>9.1f}{b / a:>11.2f}x")
        print(f"{'DataLoader':<18}{'coocc/s':>9}{'peer/s':>9}{'coocc/peer':>12}")
        for w, r in rates.items():
            label = f"{w} worker{'s' if w != 1 else ''}"
            print(f"{label:<18}{r['coocc']:>9.2f}{r['peer']:>9.2f}{r['coocc'] / r['peer']:>11.2f}x")
        print(
            f"per worker: coocc {per_worker['coocc']:.2f} samples/s, peer "
            f"{per_worker['peer']:.2f} ({result['speedup_per_worker']:.2f}x); the paper's "
            f"{step_ms:.0f} ms step needs {result['workers_needed']['coocc']} coocc / "
            f"{result['workers_needed']['peer']} peer workers"
        )
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=2))
    print(f"wrote {args.json}")
    if args.md:
        args.md.write_text(render_md(out))
        print(f"wrote {args.md}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
