"""Slow: the tiny model overfits one synthetic sample.

The criterion is on the final logits' occupancy objective (cross-entropy + Lovasz): the
rendering terms compare colour and depth rendered at 1/16 of the image resolution with
per-pixel targets, so they keep a floor of upsampling error that no amount of fitting
removes; the total is reported alongside.

Images at tiny-synth's own 128×224: at 64×112 the stride-16 camera features are 4×7 cells
per camera and the far ground classes (other_flat vs terrain beyond 30 m) carry no signal
to fit. MonoScene's scene-class affinity terms (sem_scal, geo_scal) speed the fit up.
Manmade and vegetation come last: the free children of part-wall and part-bush coarse
voxels are predicted as the heavily weighted class until the sample is memorised.
Measured runs: docs/results/overfit.md.
"""

import numpy as np
import pytest
import torch

from coocc.class_weights import inverse_log_frequency
from coocc.config import load_config
from coocc.data.batch import collate
from coocc.data.datasets import AugConfig, NuScenesOccupancy
from coocc.labels import IGNORE
from coocc.metrics import ConfusionMatrix
from coocc.models.coocc import CoOcc
from coocc.synth.presets import preset
from coocc.synth.sample import make_sample
from coocc.synth.writers import write_nuscenes

OVERRIDES = ["camera.channels=16", "lidar.channels=16", "decoder.channels=16",
             "camera.fpn_channels=32", "render.n_samples=16", "loss.sem_scal=1.0",
             "loss.geo_scal=1.0"]  # fmt: skip
# The final logits' objective. The coarse head's cross-entropy against its children's
# labels has an entropy floor wherever a coarse voxel's children differ, so it is left out.
OCCUPANCY_TERMS = ("loss_ce", "loss_lovasz")


def overfit(
    tmp_path, max_steps: int, lr: float, overrides=OVERRIDES, check_every: int = 25,
    on_check=None, stop_early: bool = True,
):  # fmt: skip
    """Trains the tiny model on one sample; every ``check_every`` steps scores it (and calls
    ``on_check(step, model, batch)`` with the model in eval mode); stops once the criterion
    holds unless ``stop_early`` is False. Returns the first occupancy loss and the history
    (step, occupancy loss, total loss, mIoU, geometry IoU)."""
    torch.manual_seed(0)
    write_nuscenes(tmp_path, [make_sample(50, preset("nusc-tiny", sweeps=1, ignore_interior=True))])
    cfg = load_config("tiny-synth", overrides)
    aug = AugConfig(image_size=cfg.camera.image_size)  # the preset's own 128×224
    ds = NuScenesOccupancy(tmp_path / "index_train.json", sweeps=1, aug=aug)
    batch = collate([ds[0]])
    occ = batch["occupancy"].flatten().long()
    weights = inverse_log_frequency(torch.bincount(occ[occ != IGNORE], minlength=17))
    model = CoOcc(cfg, class_weights=weights)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, lr, total_steps=max_steps, pct_start=0.1)
    first = None
    history = []
    for step in range(1, max_steps + 1):
        model.train()
        out = model.loss(model(batch), batch)
        opt.zero_grad()
        out["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        opt.step()
        sched.step()
        occupancy = sum(float(out[k].detach()) for k in OCCUPANCY_TERMS)
        first = occupancy if first is None else first
        if step % check_every == 0 or step == max_steps:
            model.eval()
            with torch.no_grad():
                pred = model(batch).logits.argmax(1)
            cm = ConfusionMatrix(16)
            cm.update(pred, batch["occupancy"])
            history.append(
                (step, occupancy, float(out["loss"].detach()), cm.miou(), cm.geometry_iou())
            )
            terms = {k: round(float(v.detach()), 3) for k, v in out.items() if k.startswith("loss")}
            ious = [round(float(x), 2) for x in cm.iou()[1:]]
            print(step, history[-1][1:], terms, ious, flush=True)
            if on_check is not None:
                on_check(step, model, batch)
            if stop_early and occupancy * 10 <= first and cm.miou() >= 0.9:
                break
    return first, history


OPENOCCUPANCY = [
    "decoder.kind=openoccupancy", "decoder.stage_channels=[16,32,64,64]",
    "decoder.fpn_channels=32", "decoder.fine_topk=0",
]  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("decoder", ["light", "openoccupancy"])
def test_tiny_model_overfits_one_sample(tmp_path, decoder):
    """With the OpenOccupancy head, ``loss_ce`` / ``loss_lovasz`` are its fine-point
    terms and the mIoU counts unrefined voxels as free, as its inference does."""
    # The light decoder's inference refines coarse voxels predicted over 25 % occupied:
    # at its default 0.5 the sample's bicycle, which fills its four coarse voxels by
    # halves, is never refined and stays free (docs/results/overfit.md).
    light = ["decoder.refine_threshold=0.25"]
    overrides = OVERRIDES + (OPENOCCUPANCY if decoder == "openoccupancy" else light)
    first, history = overfit(tmp_path, max_steps=600, lr=3e-3, overrides=overrides)
    _, last, total, miou, _ = history[-1]
    print(f"occupancy loss {first:.3f} → {last:.3f}; history {history}")
    assert np.isfinite(total)
    assert last * 10 <= first, history
    assert miou >= 0.9, history
