"""The audit's patch-CNN probe against the number of fit scenes: balanced accuracy on the
same 40 held-out scenes when the probe fits 30, 60 or 120 scenes (100 patches a class a
fit scene, the steps scaled with the patches), on a 160-scene set.

    .venv/bin/coocc synth --preset nusc-sim --out data/nusc-sim-probe --samples 160 \\
        --seed 20000 --split train
    .venv/bin/python docs/results/testbed/patch_probe_scaling.py data/nusc-sim-probe
"""

import sys
import time
from pathlib import Path

from coocc.audit import _patch_probe, _read
from coocc.data.formats.nuscenes_index import load_index

root = Path(sys.argv[1])
sizes = [int(n) for n in sys.argv[2:]] or [30, 60, 120]  # fit scenes
index = load_index(root / "index_train.json")
frames = [_read(root, info) for info in index.samples]
test = frames[-40:]
print("| fit scenes | patches a class (at most) | steps | balanced accuracy | s |")
print("|---|---|---|---|---|")
for n in sizes:
    start = time.perf_counter()
    d = _patch_probe(frames[:n], test, steps=50 * n, per_class=100 * n)
    row = f"| {n} | {100 * n} | {50 * n} | {d.value:.3f} | {time.perf_counter() - start:.0f} |"
    print(row, "per class:", " ".join(f"{c}:{v:.2f}" for c, v in d.breakdown), flush=True)
