"""The restricted unpickler against Python's C unpickler on an info file shaped like the
field's (mmdetection3d 0.x: six cameras and ten sweeps per sample, each with its numpy
transforms, and the annotation arrays), the one-off cost of ``--from-infos-pickle``.

Run: ``python -m benchmarks.infos [--samples N] [--repeat R]``; prints the median seconds
of each and their ratio.
"""

from __future__ import annotations

import argparse
import pickle
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from coocc.data.safe_pickle import load_restricted


def _record(path: str, token: str) -> dict[str, Any]:
    return {
        "data_path": path, "type": "lidar", "sample_data_token": token,
        "sensor2ego_translation": [1.7, 0.0, 1.5], "sensor2ego_rotation": [0.5, -0.5, 0.5, -0.5],
        "ego2global_translation": [600.0, 1600.0, 0.0], "ego2global_rotation": [1.0, 0, 0, 0],
        "timestamp": 1533201470448696, "sensor2lidar_rotation": np.eye(3),
        "sensor2lidar_translation": np.zeros(3),
    }  # fmt: skip


def info(i: int, boxes: int = 40) -> dict[str, Any]:
    """One sample's info in mmdet3d 0.x's layout (values are placeholders of the right
    types and sizes)."""
    cams = {}
    for k in range(6):
        cams[f"CAM_{k}"] = {**_record(f"./data/nuscenes/samples/CAM_{k}/{i}.jpg", f"c{i}{k}"),
                            "cam_intrinsic": np.eye(3)}  # fmt: skip
    sweeps = [_record(f"./data/nuscenes/sweeps/LIDAR_TOP/{i}_{j}.pcd.bin", f"s{i}{j}")
              for j in range(10)]  # fmt: skip
    return {
        "lidar_path": f"./data/nuscenes/samples/LIDAR_TOP/{i}.pcd.bin", "token": f"t{i:031d}",
        "sweeps": sweeps, "cams": cams, "lidar2ego_translation": [0.9, 0.0, 1.8],
        "lidar2ego_rotation": [1.0, 0, 0, 0], "ego2global_translation": [1.0, 2.0, 0.0],
        "ego2global_rotation": [1.0, 0, 0, 0], "timestamp": 1533201470448696,
        "gt_boxes": np.zeros((boxes, 7)), "gt_names": np.array(["car"] * boxes),
        "gt_velocity": np.zeros((boxes, 2)), "num_lidar_pts": np.zeros(boxes, np.int64),
        "num_radar_pts": np.zeros(boxes, np.int64), "valid_flag": np.ones(boxes, bool),
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=2000)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    doc = {"infos": [info(i) for i in range(args.samples)], "metadata": {"version": "x"}}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "infos.pkl"
        path.write_bytes(pickle.dumps(doc, protocol=4))
        c, r = [], []
        for _ in range(args.repeat):
            t = time.perf_counter()
            pickle.loads(path.read_bytes())
            c.append(time.perf_counter() - t)
            t = time.perf_counter()
            load_restricted(path)
            r.append(time.perf_counter() - t)
        size = path.stat().st_size / 1e6
    cm, rm = statistics.median(c), statistics.median(r)
    print(f"{args.samples} samples, {size:.1f} MB: C unpickler {cm:.2f} s, restricted "
          f"{rm:.2f} s ({rm / cm:.1f}x; {1e3 * rm / args.samples:.1f} ms per sample)")  # fmt: skip


if __name__ == "__main__":
    main()
