"""``coocc convert authors``: a checkpoint in the schema of the authors' released model
(tests/authors_schema.py, written from their module definitions; the image backbone and
neck are OpenMMLab's own modules, tests/mm_reference.py) converts with every key used
exactly once and loads strictly into the preset's model; where a module exists on both
sides the converted model computes what theirs does; a checkpoint that does not fit is
refused with one line naming the key."""

from __future__ import annotations

import pickle

import numpy as np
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
# coocc_multi_r101_openoccupancy.py: grid_config's bounds (±51.2 m, −5…3 m, step 0.2 m ×
# lss_downsample 4 = 0.8 m) as BEVDet's gen_dx_bx writes them (float32), and the frustum of
# create_frustum for its 896 × 1600 input at stride 16 and dbound (2, 58, 0.5).
_D, _FH, _FW = 112, 56, 100
_FRUSTUM = torch.stack(
    (
        torch.linspace(0, 1600 - 1, _FW).view(1, 1, _FW).expand(_D, _FH, _FW),
        torch.linspace(0, 896 - 1, _FH).view(1, _FH, 1).expand(_D, _FH, _FW),
        torch.arange(2.0, 58.0, 0.5).view(_D, 1, 1).expand(_D, _FH, _FW),
    ),
    dim=-1,
)
THEIR_GEOMETRY = {
    "img_view_transformer.dx": torch.tensor([0.8, 0.8, 0.8]),
    "img_view_transformer.bx": torch.tensor([-50.8, -50.8, -4.6]),
    "img_view_transformer.nx": torch.tensor([128.0, 128.0, 10.0]),
    "img_view_transformer.frustum": _FRUSTUM,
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


def test_the_gate_computes_their_knn_enc(theirs, converted):
    """coocc's shared gate on a camera volume = their knn_enc (Linear(2·C → C), ReLU) on
    each LiDAR voxel's two nearest camera voxels' features, nearest first."""
    state = theirs["state"]
    w, b = state["occ_fuser.knn_enc.0.weight"], state["occ_fuser.knn_enc.0.bias"]
    gate = converted.fusion.lidar_gate
    assert converted.fusion.camera_gate is None  # one gate for both directions, as theirs
    c = w.shape[0]
    g = torch.Generator().manual_seed(4)
    camera = torch.zeros(1, c, 8, 8, 4)
    cam_idx = torch.tensor([[0, 1, 1, 1], [0, 3, 1, 1], [0, 6, 6, 2], [0, 6, 7, 2]])
    b_, x, y, z = cam_idx.T
    camera[b_, :, x, y, z] = torch.randn(4, c, generator=g)
    lidar_idx = torch.tensor([[0, 1, 2, 1], [0, 6, 5, 2]])
    with torch.no_grad():
        omega = gate(camera, lidar_idx, cam_idx)
        feats = camera.movedim(1, -1)[tuple(cam_idx.T)]
        nearest = [(0, 1), (2, 3)]  # by distance from each LiDAR voxel
        want = torch.relu(
            torch.stack([torch.cat([feats[i], feats[j]]) for i, j in nearest]) @ w.T + b
        )
    torch.testing.assert_close(omega, want)


def test_lidar_input_stage_outputs_their_constant(theirs, converted):
    """Their GroupNorm(16, 16) on (N, 16) voxel rows normalises each value alone, so the
    stage outputs ReLU(β) whatever the voxels hold; so does the converted stage."""
    from coocc.sparse import SparseTensor

    state = theirs["state"]
    gn = nn.GroupNorm(16, 16)
    gn.load_state_dict(
        {k: state[f"pts_middle_encoder.conv_input.1.{k}"] for k in ("weight", "bias")}
    )
    g = torch.Generator().manual_seed(5)
    rows = torch.randn(9, 16, generator=g) * 4
    beta = torch.relu(state["pts_middle_encoder.conv_input.1.bias"])
    sites = torch.tensor([[0, x, y, z] for x, y, z in [(1, 1, 1), (1, 2, 1), (5, 5, 3), (7, 0, 2)]])
    points = SparseTensor(torch.randn(4, 4, generator=g) * 3, sites.int(), (8, 8, 4), 1)
    with torch.no_grad():
        torch.testing.assert_close(torch.relu(gn(rows)), beta.expand(9, 16))
        out = converted.lidar.input(points)
    torch.testing.assert_close(out.features, beta.expand(4, 16))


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
    state["img_view_transformer.nx"] = torch.tensor([256.0, 256.0, 20.0])
    assert "img_view_transformer.nx" in _refusal(state)


def test_refuses_another_camera(theirs):
    """Their frustum holds the depth bins and the input size: a 900-row input (56 rows of
    cells as 896's) or other depths are not the preset's camera."""
    for axis, value in ((1, 900 - 1), (2, 3.0)):
        state = dict(theirs["state"])
        frustum = state["img_view_transformer.frustum"].clone()
        if axis == 1:
            frustum[..., 1] *= value / (896 - 1)
        else:
            frustum[..., 2] += 0.25
        state["img_view_transformer.frustum"] = frustum
        assert "img_view_transformer.frustum" in _refusal(state)


@pytest.mark.parametrize(
    ("key", "shape"),
    [
        ("img_view_transformer.depth_net.bn.running_mean", (26,)),
        ("img_view_transformer.depth_net.depth_mlp.fc1.bias", (1,)),
        ("occ_fuser.knn_enc.0.weight", (128, 384)),
        ("occ_fuser.knn_enc.0.weight", ()),
        ("pts_middle_encoder.conv1.0.0.weight", (32, 16)),
        ("img_neck.deblocks.2.0.weight", ()),
        ("pts_middle_encoder.conv_input.0.weight", (16, 3, 3, 3, 5)),
    ],
)
def test_refuses_an_odd_shape_in_one_line(theirs, key, shape):
    state = dict(theirs["state"])
    state[key] = torch.zeros(shape)
    message = _refusal(state)
    assert key in message and str(shape) in message


def test_refuses_a_key_that_is_not_a_name(tmp_path):
    path = tmp_path / "odd.pth"
    torch.save({"state_dict": {0: torch.zeros(1)}}, path)
    with pytest.raises(ConversionError, match="key 0 is not a name"):
        read_state_dict(path)


def test_cli_writes_a_checkpoint_coocc_loads(theirs, tmp_path):
    src, out = tmp_path / "authors.pth", tmp_path / "coocc.pt"
    # mmcv's meta as an evaluation hook leaves it: numpy scalars among plain values.
    meta = {
        "epoch": 24,
        "CLASSES": ("empty", "car"),
        "hook_msgs": {"best_score": np.round(np.float64(0.2291), 4), "best_ckpt": "x.pth"},
    }
    torch.save({"meta": meta, "state_dict": theirs["state"]}, src)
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


@pytest.mark.parametrize("kind", ["code", "no_state_dict", "not_tensor", "garbage", "missing"])
def test_cli_refuses_a_bad_file_in_one_line(kind, tmp_path):
    src, out = tmp_path / "authors.pth", tmp_path / "coocc.pt"
    if kind == "code":
        torch.save({"state_dict": {"x": torch.zeros(1)}, "meta": _Payload()}, src)
    elif kind == "no_state_dict":
        torch.save({"meta": {"epoch": 1}}, src)
    elif kind == "not_tensor":
        torch.save({"state_dict": {"x": [1, 2]}}, src)
    elif kind == "garbage":
        src.write_bytes(pickle.dumps("not a torch file")[:5])
    else:
        torch.save({"state_dict": {"img_backbone.conv1.weight": torch.zeros(64, 3, 7, 7)}}, src)
    result = CliRunner().invoke(main, ["convert", "authors", str(src), "--out", str(out)])
    assert result.exit_code == 1
    assert result.output.count("\n") == 1 and str(src) in result.output
    assert "Traceback" not in result.output and not out.exists()


def test_read_state_dict_drops_a_ddp_prefix(tmp_path):
    path = tmp_path / "ddp.pth"
    torch.save({"state_dict": {"module.a.weight": torch.ones(2)}}, path)
    assert list(read_state_dict(path)) == ["a.weight"]
