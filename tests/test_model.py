"""The assembled Co-Occ model on synthetic batches: forward, backward, every parameter
receives a gradient; the branch variants."""

import pytest
import torch

from coocc.config import load_config
from coocc.data.batch import collate
from coocc.data.datasets import AugConfig, NuScenesOccupancy
from coocc.models.coocc import CoOcc
from coocc.synth.presets import preset
from coocc.synth.sample import make_sample
from coocc.synth.writers import write_nuscenes


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    root = tmp_path_factory.mktemp("model")
    write_nuscenes(root, [make_sample(s, preset("nusc-tiny")) for s in (40, 41)])
    ds = NuScenesOccupancy(
        root / "index_train.json", sweeps=3, aug=AugConfig(image_size=(128, 224))
    )
    return collate([ds[0], ds[1]])


@pytest.mark.parametrize("overrides", [
    [],
    ["lidar.enabled=false"],
    ["camera.enabled=false"],
    # the other fusions train in make test-slow (their modules are tested in test_fusion)
    pytest.param(["fusion.kind=concat"], marks=pytest.mark.slow),
    pytest.param(["fusion.kind=weighted"], marks=pytest.mark.slow),
    pytest.param(["fusion.two_way=true", "render.lambda_opacity=0.1"], marks=pytest.mark.slow),
])  # fmt: skip
def test_tiny_model_trains_every_parameter(batch, overrides):
    torch.manual_seed(0)
    cfg = load_config(
        "tiny-synth", ["camera.channels=16", "lidar.channels=16", "decoder.channels=16", *overrides]
    )
    model = CoOcc(cfg)
    model.train()
    out = model(batch)
    losses = model.loss(out, batch)
    assert out.logits.shape == (2, 17, 200, 200, 16)
    assert torch.isfinite(losses["loss"])
    if cfg.camera.enabled:
        assert "loss_depth_net" in losses and "loss_render_colour" in losses
    losses["loss"].backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert not missing, missing
    model.eval()
    with torch.no_grad():
        inference = model(batch)
        assert inference.render_colour is None and inference.render_depth is None


def _state(module: torch.nn.Module | None) -> dict[str, torch.Tensor]:
    assert module is not None
    return module.state_dict()


def _equal(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_rows_sharing_a_part_start_it_from_the_same_weights() -> None:
    """The paired design: after the same seed, a part two models share starts from the
    same weights whatever else each builds, and building leaves the global stream alone."""

    def built(seed: int, *overrides: str) -> CoOcc:
        torch.manual_seed(seed)
        before = torch.get_rng_state()
        model = CoOcc(load_config("tiny-synth", list(overrides)))
        assert torch.equal(torch.get_rng_state(), before)
        return model

    fused = built(3)
    lidar_only = built(3, "camera.enabled=false")
    camera_only = built(3, "lidar.enabled=false")
    concat = built(3, "fusion.kind=concat")
    assert _equal(_state(fused.lidar), _state(lidar_only.lidar))
    assert _equal(_state(fused.camera), _state(camera_only.camera))
    assert _equal(_state(fused.decoder), _state(concat.decoder))
    assert _equal(_state(fused.render), _state(concat.render))
    other = built(4)
    assert not _equal(_state(fused.lidar), _state(other.lidar))
    assert not _equal(_state(fused.decoder), _state(other.decoder))
