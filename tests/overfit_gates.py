"""The light decoder's inference gate on the slow overfit test's training
(docs/results/overfit.md): trains the test's tiny model on its one sample for STEPS steps
(its one-cycle schedule, 2 torch threads as the test) and every 100 steps scores it with
``decoder.refine_threshold`` 0.5, 0.25 and 0.1.

Run: ``PYTHONPATH=python:. python tests/overfit_gates.py 600`` (about 16 minutes on two
idle cores).
"""

import sys
import tempfile
from pathlib import Path

import torch

from coocc.class_weights import inverse_log_frequency
from coocc.config import load_config
from coocc.data.batch import collate
from coocc.data.datasets import AugConfig, NuScenesOccupancy
from coocc.labels import IGNORE
from coocc.metrics import ConfusionMatrix
from coocc.models.coocc import CoOcc
from coocc.models.decoder import OccupancyDecoder
from coocc.synth.presets import preset
from coocc.synth.sample import make_sample
from coocc.synth.writers import write_nuscenes
from tests.test_overfit import OVERRIDES

GATES = (0.5, 0.25, 0.1)
BICYCLE = 2


def main(steps: int) -> None:
    torch.manual_seed(0)
    root = Path(tempfile.mkdtemp())
    write_nuscenes(root, [make_sample(50, preset("nusc-tiny", sweeps=1, ignore_interior=True))])
    cfg = load_config("tiny-synth", OVERRIDES)
    aug = AugConfig(image_size=cfg.camera.image_size)
    batch = collate([NuScenesOccupancy(root / "index_train.json", sweeps=1, aug=aug)[0]])
    occ = batch["occupancy"].flatten().long()
    weights = inverse_log_frequency(torch.bincount(occ[occ != IGNORE], minlength=17))
    model = CoOcc(cfg, class_weights=weights)
    decoder = next(m for m in model.modules() if isinstance(m, OccupancyDecoder))
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, 3e-3, total_steps=steps, pct_start=0.1)
    for step in range(1, steps + 1):
        model.train()
        out = model.loss(model(batch), batch)
        opt.zero_grad()
        out["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        opt.step()
        sched.step()
        if step % 100 and step != steps:
            continue
        model.eval()
        for gate in GATES:
            decoder.refine_threshold = gate
            with torch.no_grad():
                pred = model(batch).logits.argmax(1)
            cm = ConfusionMatrix(16)
            cm.update(pred, batch["occupancy"])
            print(f"step {step} gate {gate}: mIoU {cm.miou():.3f}, geometry IoU "
                  f"{cm.geometry_iou():.3f}, bicycle IoU {float(cm.iou()[BICYCLE]):.2f}",
                  flush=True)  # fmt: skip
        decoder.refine_threshold = 0.5


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 600)
