"""``coocc convert authors``: a checkpoint in the schema of the authors' released model
(tests/authors_schema.py, written from their module definitions; the image backbone and
neck are OpenMMLab's own modules, tests/mm_reference.py) converts with every key used
exactly once and loads strictly into the preset's model; where a module exists on both
sides the converted model computes what theirs does; a checkpoint that does not fit is
refused with one line naming the key."""

from __future__ import annotations

import pickle

import pytest
import torch
from click.testing import CliRunner
from torch import nn

from coocc.authors_checkpoint import ConversionError, convert, read_state_dict
from coocc.cli import main
from coocc.config import load_config
from coocc.models.coocc import CoOcc
from tests.authors_schema import authors_schema
from tests.mm_reference import authors_image_modules

PRESET = "openocc-r101"
# coocc_multi_r101_openoccupancy.py L42-L49: grid_config's x / y / z bounds (range ±51.2 m,
# −5…3 m; step 0.4 m × lss_downsample 4 … the 0.8 m LSS grid) as gen_dx_bx writes them.
THEIR_GEOMETRY = {
    "img_view_transformer.dx": torch.tensor([0.8, 0.8, 0.8]),
    "img_view_transformer.bx": torch.tensor([-50.8, -50.8, -4.6]),
    "img_view_transformer.nx": torch.tensor([128, 128, 10]),
}


def _randomise_norms(*modules: nn.Module) -> None:
    for module in modules:
        for m in module.modules():
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.data.uniform_(0.5, 1.5)
                m.bias.data.uniform_(-0.2, 0.2)


def _random(shape: tuple[int, ...], key: str, g: torch.Generator) -> torch.Tensor:
    if key.endswith("num_batches_tracked"):
        return torch.tensor(1000, dtype=torch.int64)
    if key.endswith("running_var"):
        return torch.rand(shape, generator=g) + 0.5
    return torch.randn(shape, generator=g) * 0.05


@pytest.fixture(scope="module")
def theirs() -> dict[str, object]:
    """A state dict of the authors' model, random, in their schema and registration order,
    with the OpenMMLab image modules it came from."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(1)
    backbone, neck = authors_image_modules(101)
    _randomise_norms(backbone, neck)
    state: dict[str, torch.Tensor] = {}
    for key, shape in authors_schema(load_config(PRESET)).items():
        if key.startswith("img_view_transformer.") and "img_backbone.conv1.weight" not in state:
            state |= {f"img_backbone.{k}": v for k, v in backbone.state_dict().items()}
            state |= {f"img_neck.{k}": v for k, v in neck.state_dict().items()}
        state[key] = THEIR_GEOMETRY.get(key, _random(shape, key, g))
    backbone.eval()  # mmdet's ResNet.train returns None: not chained
    neck.eval()
    return {"state": state, "backbone": backbone, "neck": neck}


@pytest.fixture(scope="module")
def converted(theirs) -> CoOcc:
    model = CoOcc(load_config(PRESET), load_pretrained=False)
    model.load_state_dict(convert(theirs["state"], load_config(PRESET)), strict=True)
    return model.eval()


def test_every_key_converts_once_and_loads_strictly(theirs, converted):
    state = theirs["state"]
    assert set(THEIR_GEOMETRY) <= set(state)
    ours = convert(state, load_config(PRESET))
    assert set(ours) == set(converted.state_dict())
    # Renamed tensors arrive unchanged (a BN's statistics, a 3D conv, the render head).
    pairs = {
        "semantic_encoder.layers.3.1.conv2.weight": "decoder.encoder.stages.3.1.conv2.weight",
        "pts_bbox_head.occ_pred_conv.3.weight": "decoder.head.predict.1.weight",
        "semantic_neck.fpn_convs.2.0.bn.running_var": "decoder.neck.output.2.1.running_var",
        "rgb_head.hidden_layers.2.weight": "render.colour3.weight",
        "occ_fuser.con_enc.3.weight": "fusion.reduce.3.weight",
    }
    for src, dst in pairs.items():
        assert torch.equal(ours[dst], state[src]), src


def test_image_backbone_and_neck_compute_openmmlabs(theirs, converted):
    x = torch.randn(2, 3, 64, 96, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        (want,) = theirs["neck"](theirs["backbone"](x))
        got = converted.camera.encoder(x)
    assert got.shape == want.shape == (2, 512, 4, 6)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_sparse_weights_change_axis_order(theirs, converted):
    """spconv's (out, kz, ky, kx, in) on (z, y, x) sites → coocc's (out, kx, ky, kz, in)."""
    w = theirs["state"]["pts_middle_encoder.conv2.1.net.3.weight"]
    ours = converted.state_dict()["lidar.stages.1.3.conv2.weight"]
    for kz, ky, kx in [(0, 1, 2), (2, 0, 1), (1, 2, 0)]:
        assert torch.equal(ours[:, kx, ky, kz], w[:, kz, ky, kx])


def test_depthnet_camera_mlps_compute_theirs_at_identity_augmentation(theirs, converted):
    """Their BatchNorm1d(27) + Mlp.fc1 on the 27-entry vector with the identity BEV
    augmentation = coocc's on its 22 entries."""
    state, p = theirs["state"], "img_view_transformer.depth_net."
    bn = nn.BatchNorm1d(27).eval()
    bn.load_state_dict({k: state[f"{p}bn.{k}"] for k in bn.state_dict()})
    g = torch.Generator().manual_seed(3)
    ours22 = torch.randn(5, 22, generator=g) * 3
    theirs27 = torch.cat([ours22[:, :10], torch.tensor([1.0, 0, 0, 1, 1]).expand(5, 5),
                          ours22[:, 10:]], 1)  # fmt: skip
    net = converted.camera.view.depthnet
    for branch in ("depth", "context"):
        fc1 = nn.Linear(27, state[f"{p}{branch}_mlp.fc1.weight"].shape[0])
        fc1.load_state_dict({k: state[f"{p}{branch}_mlp.fc1.{k}"] for k in ("weight", "bias")})
        with torch.no_grad():
            want = fc1(bn(theirs27))
            got = getattr(net, f"{branch}_mlp")[0](net.camera_norm(ours22))
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_gate_ignores_the_mask_slots(theirs, converted):
    """Their knn_enc Linear(2·C → C) on two neighbours' features = coocc's shared gate on
    the same features and any neighbour mask."""
    state = theirs["state"]
    gate = converted.fusion.lidar_gate.linear
    c2 = state["occ_fuser.knn_enc.0.weight"].shape[1]
    feats = torch.randn(7, c2, generator=torch.Generator().manual_seed(4))
    with torch.no_grad():
        want = feats @ state["occ_fuser.knn_enc.0.weight"].T + state["occ_fuser.knn_enc.0.bias"]
        for mask in (torch.ones(7, 2), torch.tensor([[1.0, 0.0]]).expand(7, 2)):
            torch.testing.assert_close(gate(torch.cat([feats, mask], 1)), want)
    assert converted.fusion.camera_gate is None  # one gate for both directions, as theirs


def test_lidar_input_stage_outputs_their_constant(theirs, converted):
    """Their GroupNorm(16, 16) on (N, 16) voxel rows normalises each value alone, so the
    stage outputs ReLU(β) whatever the conv gives; the converted stage does the same."""
    state = theirs["state"]
    gn = nn.GroupNorm(16, 16)
    gn.load_state_dict(
        {k: state[f"pts_middle_encoder.conv_input.1.{k}"] for k in ("weight", "bias")}
    )
    rows = torch.randn(9, 16, generator=torch.Generator().manual_seed(5)) * 4
    beta = state["pts_middle_encoder.conv_input.1.bias"]
    with torch.no_grad():
        torch.testing.assert_close(torch.relu(gn(rows)), torch.relu(beta).expand(9, 16))
        stage = converted.lidar.input
        assert torch.count_nonzero(stage[0].weight) == 0
        zeros = torch.zeros(9, 16)
        torch.testing.assert_close(torch.relu(stage[1](zeros)), torch.relu(beta).expand(9, 16))


def _refusal(state: dict[str, torch.Tensor]) -> str:
    with pytest.raises(ConversionError) as e:
        convert(state, load_config(PRESET))
    assert "\n" not in str(e.value)
    return str(e.value)


def test_refuses_a_missing_key(theirs):
    state = dict(theirs["state"])
    del state["semantic_neck.lateral_convs.1.0.conv.weight"]
    assert "decoder.neck.lateral.1.0.weight" in _refusal(state)


def test_refuses_an_unknown_key(theirs):
    state = dict(theirs["state"]) | {"pts_bbox_head.extra_mlp.weight": torch.zeros(3)}
    assert "pts_bbox_head.extra_mlp.weight" in _refusal(state)


def test_refuses_a_shape_that_does_not_fit(theirs):
    state = dict(theirs["state"])
    state["occ_fuser.con_enc.0.weight"] = torch.zeros(256, 384, 3, 3, 3)
    message = _refusal(state)
    assert "occ_fuser.con_enc.0.weight" in message and "(256, 384, 3, 3, 3)" in message


def test_refuses_another_camera_grid(theirs):
    state = dict(theirs["state"])
    state["img_view_transformer.nx"] = torch.tensor([256, 256, 20])
    assert "img_view_transformer.nx" in _refusal(state)


def test_cli_writes_a_checkpoint_coocc_loads(theirs, tmp_path):
    src, out = tmp_path / "authors.pth", tmp_path / "coocc.pt"
    torch.save(
        {"meta": {"epoch": 24, "CLASSES": ["empty", "car"]}, "state_dict": theirs["state"]}, src
    )
    result = CliRunner().invoke(main, ["convert", "authors", str(src), "--out", str(out)])
    assert result.exit_code == 0, result.output
    from coocc.predict import load_model

    cfg, model = load_model(out)
    assert cfg.name == PRESET
    assert torch.equal(
        model.state_dict()["decoder.head.level_convs.2.0.weight"],
        theirs["state"]["pts_bbox_head.occ_convs.2.0.weight"],
    )


class _Payload:
    def __reduce__(self):
        return (print, ("code ran from the checkpoint",))


@pytest.mark.parametrize("kind", ["code", "no_state_dict", "not_tensor", "garbage"])
def test_cli_refuses_a_bad_file_in_one_line(kind, tmp_path):
    src, out = tmp_path / "authors.pth", tmp_path / "coocc.pt"
    if kind == "code":
        torch.save({"state_dict": {"x": torch.zeros(1)}, "meta": _Payload()}, src)
    elif kind == "no_state_dict":
        torch.save({"meta": {"epoch": 1}}, src)
    elif kind == "not_tensor":
        torch.save({"state_dict": {"x": [1, 2]}}, src)
    else:
        src.write_bytes(pickle.dumps("not a torch file")[:5])
    result = CliRunner().invoke(main, ["convert", "authors", str(src), "--out", str(out)])
    assert result.exit_code == 1
    assert result.output.count("\n") == 1 and str(src) in result.output
    assert "Traceback" not in result.output and not out.exists()


def test_read_state_dict_drops_a_ddp_prefix(tmp_path):
    path = tmp_path / "ddp.pth"
    torch.save({"state_dict": {"module.a.weight": torch.ones(2)}}, path)
    assert list(read_state_dict(path)) == ["a.weight"]
