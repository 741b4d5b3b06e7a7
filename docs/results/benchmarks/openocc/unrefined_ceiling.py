"""The ceiling of a model without cascade refinement on nuScenes-Occupancy's 0.2 m grid:
the coarse GT it is trained on (OpenOccupancy's block mode at cascade ratio 4, 0.8 m)
predicted exactly and copied into its 4³ children, scored against the 0.2 m GT of the
synthetic layout's val split (`make openocc`'s data/openocc).

    .venv/bin/python docs/results/benchmarks/openocc/unrefined_ceiling.py [DATA]
"""

import sys

import numpy as np
import torch

from coocc.config import load_config
from coocc.data.build import open_dataset
from coocc.labels import IGNORE
from coocc.losses import block_mode_target
from coocc.models.decoder import upsample_nearest


def main(data: str) -> None:
    cfg = load_config("configs/openocc-demo.toml")
    ratio = cfg.decoder.cascade_ratio
    ds = open_dataset(data, "val", cfg, train=False)
    k = cfg.grid.num_classes + 1
    inter, union = np.zeros(k), np.zeros(k)  # [0]: geometry (occupied vs free)
    for i in range(len(ds)):
        gt = torch.from_numpy(ds.occupancy(i).astype(np.int64))[None]
        coarse = block_mode_target(gt, ratio)
        pred = upsample_nearest(coarse[:, None], ratio)[:, 0]
        valid = gt != IGNORE
        pairs = [((gt > 0) & valid, (pred > 0) & (pred != IGNORE) & valid)]
        pairs += [((gt == c) & valid, (pred == c) & valid) for c in range(1, k)]
        for c, (g, p) in enumerate(pairs):
            inter[c] += int((g & p).sum())
            union[c] += int((g | p).sum())
    present = [c for c in range(1, k) if union[c] > 0]
    print(f"{len(ds)} frames; block-mode GT at {ratio}× copied to the 0.2 m grid:")
    print(f"  geometry IoU {100 * inter[0] / union[0]:.1f}")
    miou = np.mean([inter[c] / union[c] for c in present])
    print(f"  mIoU {100 * miou:.1f} over the {len(present)} classes present")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "data/openocc")
