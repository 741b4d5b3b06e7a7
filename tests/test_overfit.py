"""Slow: the tiny model overfits one synthetic sample."""

import numpy as np
import pytest
import torch

from coocc.config import load_config
from coocc.data.datasets import AugConfig, NuScenesOccupancy, collate
from coocc.metrics import ConfusionMatrix
from coocc.models.coocc import CoOcc
from coocc.synth.presets import preset
from coocc.synth.sample import make_sample
from coocc.synth.writers import write_nuscenes

OVERRIDES = [
    "camera.channels=16",
    "lidar.channels=16",
    "decoder.channels=16",
    "camera.fpn_channels=32",
    "render.n_samples=16",
    "optim.lr=0.003",
]


def overfit(tmp_path, max_steps: int, check_every: int = 25):
    torch.manual_seed(0)
    write_nuscenes(tmp_path, [make_sample(50, preset("nusc-tiny", sweeps=1))])
    ds = NuScenesOccupancy(
        tmp_path / "index_train.json", sweeps=1, aug=AugConfig(image_size=(64, 112))
    )
    batch = collate([ds[0]])
    model = CoOcc(load_config("tiny-synth", OVERRIDES))
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.01)
    first = None
    history = []
    for step in range(1, max_steps + 1):
        model.train()
        loss = model(batch)["loss"]
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        opt.step()
        value = loss.item()
        first = value if first is None else first
        if step % check_every == 0:
            model.eval()
            with torch.no_grad():
                pred = model(batch)["logits"].argmax(1)
            cm = ConfusionMatrix(16)
            cm.update(pred, batch["occupancy"])
            history.append((step, value, cm.miou()))
            if value * 10 <= first and cm.miou() >= 0.9:
                break
    return first, history


@pytest.mark.slow
def test_tiny_model_overfits_one_sample(tmp_path):
    first, history = overfit(tmp_path, max_steps=400)
    _, last, miou = history[-1]
    assert last * 10 <= first, history
    assert miou >= 0.9, history
    assert np.isfinite(last)
