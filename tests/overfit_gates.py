"""The light decoder's inference gate on the slow overfit test's training
(docs/results/overfit.md): trains the test's tiny model on its one sample for STEPS steps
(its one-cycle schedule and learning rate, run to the end) and every 100 steps scores it
with ``decoder.refine_threshold`` 0.5, 0.25 and 0.1.

Run: ``PYTHONPATH=python:. python tests/overfit_gates.py 600`` (about 16 minutes on two
idle cores).
"""

import sys
import tempfile
from pathlib import Path

import torch

from coocc.metrics import ConfusionMatrix
from coocc.models.decoder import refinement_gate
from tests.test_overfit import overfit

GATES = (0.5, 0.25, 0.1)
BICYCLE = 2


def score_gates(step: int, model: torch.nn.Module, batch: dict) -> None:
    for gate in GATES:
        with torch.no_grad(), refinement_gate(model, gate):
            pred = model(batch).logits.argmax(1)
        cm = ConfusionMatrix(16)
        cm.update(pred, batch["occupancy"])
        print(f"step {step} gate {gate}: mIoU {cm.miou():.3f}, geometry IoU "
              f"{cm.geometry_iou():.3f}, bicycle IoU {float(cm.iou()[BICYCLE]):.2f}",
              flush=True)  # fmt: skip


def main(steps: int) -> None:
    overfit(Path(tempfile.mkdtemp()), max_steps=steps, lr=3e-3, check_every=100,
            on_check=score_gates, stop_early=False)  # fmt: skip


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 600)
