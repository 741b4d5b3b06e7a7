"""The options that follow the authors' code (docs/design.md §6, fidelity-sources.md): each
reproduces their behaviour in the paper presets, and coocc's default stays as it was."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from benchmarks.batches import random_batch
from PIL import Image
from torch import nn

from coocc.config import ConfigError, CoOccConfig, load_config
from coocc.data.datasets import NuScenesOccupancy, SemanticKittiSSC
from coocc.models.camera import CameraBranch
from coocc.models.fusion import GSFusion, scatter_voxels
from coocc.models.image_encoding import IMAGENET_MEAN, IMAGENET_STD, ImageEncoding
from coocc.models.lidar_input import LidarPreprocessor
from coocc.models.lidar_sparse import SparseLidarBranch
from coocc.models.render import RenderHead
from coocc.ops import sample_volume
from coocc.synth.presets import preset
from coocc.synth.sample import make_sample
from coocc.synth.writers import write_kitti, write_nuscenes
from coocc.training.param_groups import normalisation_parameters, parameter_groups
from tests.test_fusion import sparse_volumes

PAPER = "nusc-r50-256x704"


def _paper(*overrides: str) -> CoOccConfig:
    return load_config(PAPER, ["camera.pretrained=null", *overrides])


@pytest.fixture(scope="module")
def nusc_root(tmp_path_factory: pytest.TempPathFactory):
    root = tmp_path_factory.mktemp("nusc")
    write_nuscenes(root, [make_sample(10, preset("nusc-tiny", sweeps=3))])
    return root


# --- 1. image normalisation -------------------------------------------------------------


def test_the_batch_holds_the_png_divided_by_255(nusc_root) -> None:
    ds = NuScenesOccupancy(nusc_root / "index_train.json", sweeps=1)
    sample = ds[0]
    path = ds.root / ds.index.samples[0].cameras[sample["meta"]["cameras"][0]].path
    png = np.asarray(Image.open(path), dtype=np.float32) / 255.0
    np.testing.assert_array_equal(sample["images"][0].numpy().transpose(1, 2, 0), png)


def test_image_encodings() -> None:
    rgb = torch.rand(2, 3, 3, 5, 7)
    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
    assert torch.equal(ImageEncoding("imagenet", "rgb")(rgb), (rgb - mean) / std)
    # The authors' nuScenes input: / 255 as read by OpenCV, blue first.
    authors = ImageEncoding("unit", "bgr")(rgb)
    assert torch.equal(authors[:, :, 0], rgb[:, :, 2]) and torch.equal(
        authors[:, :, 2], rgb[:, :, 0]
    )
    assert torch.equal(ImageEncoding("unit", "rgb")(rgb), rgb)
    with pytest.raises(ValueError, match="argument 'images'"):
        ImageEncoding()(torch.rand(2, 4, 5, 7))


def test_the_paper_presets_feed_the_authors_image_input() -> None:
    assert CameraBranch.from_config(_paper()).encoding == ImageEncoding("unit", "bgr")
    kitti = load_config("kitti-r50-authors", ["camera.pretrained=null"])
    assert ImageEncoding.from_config(kitti.camera) == ImageEncoding("unit", "rgb")  # PIL: RGB
    assert CameraBranch.from_config(load_config("tiny-synth")).encoding == ImageEncoding()
    oracle = load_config("nusc-sim", ["camera.input=oracle"])
    assert CameraBranch.from_config(oracle).encoding is None  # classes go in as they are


# --- 2. rendering heads -------------------------------------------------------------------


def _linear_params(fan_in: int, fan_out: int) -> int:
    return fan_in * fan_out + fan_out


def _head_params(head: RenderHead, prefix: str) -> int:
    return sum(p.numel() for n, p in head.named_parameters() if n.startswith(prefix))


def test_the_authors_render_heads_by_parameter_count() -> None:
    head = RenderHead.from_config(_paper(), 128)
    # nerf_mlp.py: density 128 → 256 → 1; colour 128 → 256 → 256 → 256 → 3.
    assert _head_params(head, "density") == _linear_params(128, 256) + _linear_params(256, 1)
    assert _head_params(head, "colour") == _linear_params(128, 256) + 2 * _linear_params(
        256, 256
    ) + _linear_params(256, 3)
    for m in head.modules():
        if isinstance(m, nn.Linear):  # xavier-uniform weights, zero biases
            bound = math.sqrt(6.0 / (m.in_features + m.out_features))
            largest = float(m.weight.detach().abs().max())
            assert 0.9 * bound < largest <= bound
            assert not m.bias.any()
    light = RenderHead.from_config(load_config("tiny-synth"), 32)
    assert _head_params(light, "density") == _linear_params(32, 1)
    assert _head_params(light, "colour") == (
        _linear_params(32, 32) + _linear_params(32, 32) + _linear_params(32, 3)
    )
    # The layer names of earlier checkpoints stay.
    assert [n for n, _ in light.named_children()] == ["density", "colour1", "colour2", "colour3"]


@pytest.mark.parametrize("depths", [(0, 2), (1, 3), (2, 1)])
def test_render_heads_against_a_naive_mlp(depths) -> None:
    torch.manual_seed(0)
    d, k = depths
    head = RenderHead(6, hidden=8, density_hidden_layers=d, colour_hidden_layers=k)
    volume = torch.randn(1, 6, 4, 5, 3, requires_grad=True)
    grid = torch.rand(1, 7, 5, 3) * 2 - 1
    deltas, depths_m = torch.rand(1, 7, 5), torch.rand(1, 7, 5).cumsum(-1)
    valid = torch.ones(1, 7, 5, dtype=torch.bool)
    out = head(volume, grid, deltas, depths_m, valid)
    feats = sample_volume(volume, grid).movedim(1, -1)  # (1, R, S, C): sample first

    def mlp(prefix: str, first: nn.Linear, hidden: int) -> torch.Tensor:
        x = first(feats)
        for i in range(hidden):
            x = getattr(head, f"{prefix}{i + 2}")(torch.relu(x))
        return x

    sigma = torch.relu(mlp("density", head.density, d)[..., 0])
    colour = torch.sigmoid(mlp("colour", head.colour1, k))
    alpha = 1 - torch.exp(-sigma * deltas)
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[..., :1]), 1 - alpha[..., :-1]], -1), -1)
    expected = ((trans * alpha)[..., None] * colour).sum(-2)
    torch.testing.assert_close(out.colour, expected, rtol=1e-4, atol=1e-5)
    grad = torch.autograd.grad(out.colour.sum(), volume)[0]
    grad_expected = torch.autograd.grad(expected.sum(), volume)[0]
    torch.testing.assert_close(grad, grad_expected, rtol=1e-4, atol=1e-5)


# --- 3. one gate for both directions ------------------------------------------------------


def test_the_shared_gate_is_one_module() -> None:
    cam, lid = sparse_volumes(3, c=4, density=(0.6, 0.5))
    shared = GSFusion(4, k=2, radius=2.0, two_way=True, shared_gate=True)
    assert shared.camera_gate is None
    gate_params = {id(p) for p in shared.lidar_gate.parameters()}
    separate = GSFusion(4, k=2, radius=2.0, two_way=True)
    extra = sum(p.numel() for p in separate.camera_gate.parameters())  # type: ignore[union-attr]
    own = sum(p.numel() for p in shared.parameters())
    assert own == sum(p.numel() for p in separate.parameters()) - extra
    # Both directions go through the LiDAR gate's weights.
    cam_idx = torch.nonzero(cam.abs().sum(1) > 0)
    lid_idx = torch.nonzero(lid.abs().sum(1) > 0)
    omega = scatter_voxels(shared.lidar_gate(cam, lid_idx, cam_idx), lid_idx, lid)
    omega_c = scatter_voxels(shared.lidar_gate(lid, cam_idx, lid_idx), cam_idx, cam)
    expected = shared.reduce(torch.cat([cam, lid, lid * omega, cam * omega_c], dim=1))
    torch.testing.assert_close(shared(cam, lid), expected)
    shared(cam, lid).sum().backward()
    assert all(p.grad is not None for p in shared.lidar_gate.parameters())
    paper = _paper().fusion
    assert paper.two_way and paper.shared_gate and len(gate_params) == 2


# --- 4. the LiDAR input -------------------------------------------------------------------


def test_the_authors_lidar_input_is_xyz_and_positive_time() -> None:
    pts = torch.tensor(
        [[1.0, 2.0, -1.0, 0.7, 0.0], [1.05, 2.02, -0.98, 0.1, -0.05], [-3.0, 4.0, 0.5, 0.3, -0.45]]
    )
    batch = torch.zeros(3, dtype=torch.int64)
    args = {"voxel_size": 0.5, "pc_range": (-5.0, -5.0, -3.0, 5.0, 5.0, 3.0), "max_points": 10,
            "max_voxels": (100, 100)}  # fmt: skip
    authors = LidarPreprocessor(**args, point_features="xyzt")(pts, batch, 1).voxels
    ours = LidarPreprocessor(**args, point_features="xyzit")(pts, batch, 1).voxels
    kitti = LidarPreprocessor(**args, point_features="xyzi")(pts, batch, 1).voxels
    assert authors.mean.shape == (2, 4) and ours.mean.shape == (2, 5) and kitti.mean.shape == (2, 4)
    order = authors.coords[:, 0].argsort()  # the voxel at x = −3 first
    torch.testing.assert_close(authors.mean[order][0], torch.tensor([-3.0, 4.0, 0.5, 0.45]))
    torch.testing.assert_close(authors.mean[order][1], torch.tensor([1.025, 2.01, -0.99, 0.025]))
    torch.testing.assert_close(kitti.mean[order][1], torch.tensor([1.025, 2.01, -0.99, 0.4]))
    cfg = _paper("camera.enabled=false")
    assert (cfg.lidar.point_features, cfg.lidar.sweeps) == ("xyzt", 11)  # key frame + 10 sweeps
    encoder = SparseLidarBranch.from_config(cfg)
    assert encoder.input[0].in_channels == 4  # the authors' input_channel=4


def test_sweeps_count_the_key_frame(nusc_root) -> None:
    ds = NuScenesOccupancy(nusc_root / "index_train.json", sweeps=3)
    times = ds[0]["points"][:, 4].unique()
    assert len(times) == 3 and float(times.max()) == 0.0  # key frame (0) and two sweeps


# --- 5. optimiser groups and the frozen stem ----------------------------------------------


def test_norm_parameters_are_not_decayed() -> None:
    model = nn.Sequential(
        nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4), nn.Linear(4, 4), nn.LayerNorm(4), nn.GroupNorm(2, 4)
    )
    decayed, exempt = parameter_groups(model, 0.5, norm_decay=False)
    norms = normalisation_parameters(model)
    assert len(norms) == 6 and {id(p) for p in exempt["params"]} == {id(p) for p in norms}
    assert exempt["weight_decay"] == 0.0 and decayed["weight_decay"] == 0.5
    assert len(decayed["params"]) + len(exempt["params"]) == len(list(model.parameters()))
    (single,) = parameter_groups(model, 0.5, norm_decay=True)
    assert len(single["params"]) == len(list(model.parameters()))
    # With no gradient, AdamW's decoupled decay alone moves a parameter: not the norms'.
    before = [p.detach().clone() for p in model.parameters()]
    opt = torch.optim.AdamW(parameter_groups(model, 0.5, norm_decay=False), lr=0.1)
    for p in model.parameters():
        p.grad = torch.zeros_like(p)
    opt.step()
    for p, old in zip(model.parameters(), before, strict=True):
        moved = not torch.equal(p, old)
        assert moved == (id(p) not in {id(q) for q in norms}) or not old.any()
    assert _paper().optim.norm_decay is False and load_config("tiny-synth").optim.norm_decay


def test_the_frozen_stem_stays_as_initialised() -> None:
    cfg = _paper("camera.image_size=[64,176]")
    branch = CameraBranch.from_config(cfg).train()
    stem = branch.encoder.stem
    assert not any(p.requires_grad for p in (*stem[0].parameters(), *stem[1].parameters()))
    assert all(p.requires_grad for p in stem[4].parameters())  # layer1 trains
    assert not stem[1].training and branch.encoder.c3.training  # bn1 stays in eval mode
    stats = stem[1].running_mean.clone()
    b = random_batch(cfg, 1, (64, 176))
    out = branch(b["images"], b["intrinsics"], b["post_transform"], b["cam_to_lidar"])
    out.volume.sum().backward()
    assert torch.equal(stem[1].running_mean, stats) and stem[0].weight.grad is None
    assert stem[4][0].conv1.weight.grad is not None  # the gradient reaches past the stem
    loose = CameraBranch.from_config(load_config("tiny-synth")).train()
    assert loose.encoder.stem[1].training and loose.encoder.stem[0].weight.requires_grad


# --- 7. SemanticKITTI's stereo pair -------------------------------------------------------


def test_the_secondfpn_norm_is_mmdet3ds() -> None:
    """SECONDFPN's default norm_cfg (BN, eps 1e-3, momentum 0.01) in the paper presets;
    PyTorch's defaults elsewhere."""
    paper = CameraBranch.from_config(_paper("camera.image_size=[64,176]")).encoder
    assert [(s[1].eps, s[1].momentum) for s in paper.resample] == [(1e-3, 0.01)] * 4
    sim = CameraBranch.from_config(load_config("nusc-sim")).encoder
    assert {(s[1].eps, s[1].momentum) for s in sim.resample} == {(1e-5, 0.1)}


def test_the_kitti_stereo_pair(tmp_path) -> None:
    s = make_sample(20, preset("kitti"))
    write_kitti(tmp_path, [s])
    left = SemanticKittiSSC(tmp_path, ["00"])[0]
    pair = SemanticKittiSSC(tmp_path, ["00"], cameras=("image_2", "image_3"))[0]
    assert left["images"].shape == (1, 3, 188, 620) and pair["images"].shape == (2, 3, 188, 620)
    assert pair["meta"]["cameras"] == ["image_2", "image_3"]
    assert torch.equal(pair["images"][0], left["images"][0])
    for c, cam in enumerate(s.cameras):  # each camera with its own calibration and depth
        np.testing.assert_allclose(pair["cam_to_lidar"][c].numpy(), cam.cam_to_lidar, atol=1e-5)
        np.testing.assert_allclose(pair["images"][c].numpy().transpose(1, 2, 0) * 255,
                                   s.images[c].image, atol=1e-3)  # fmt: skip
    baseline = pair["cam_to_lidar"][1, :3, 3] - pair["cam_to_lidar"][0, :3, 3]
    assert abs(float(baseline.norm()) - 0.54) < 1e-4
    # The right camera's LiDAR depth is its own: the same points, shifted in the image.
    have = (pair["depth"][0] > 0).sum(), (pair["depth"][1] > 0).sum()
    assert min(have) > 100 and not torch.equal(pair["depth"][0], pair["depth"][1])
    with pytest.raises(ValueError, match="argument 'cameras'"):
        SemanticKittiSSC(tmp_path, ["00"], cameras=("image_3", "image_3"))


def test_the_authors_kitti_preset() -> None:
    paper, authors = load_config("kitti-r50"), load_config("kitti-r50-authors")
    assert (paper.optim.lr, paper.optim.weight_decay, paper.camera.channels) == (1e-4, 0.01, 128)
    assert paper.data.kitti_cameras == ("image_2",)
    assert authors.data.kitti_cameras == ("image_2", "image_3")
    assert (authors.optim.lr, authors.optim.weight_decay, authors.optim.grad_clip) == (
        1e-3,
        1e-3,
        20.0,
    )
    assert (authors.camera.channels, authors.lidar.channels, authors.loss.ce) == (256, 256, 2.0)
    # The sparse encoder's three stride-2 stages: 0.05 m LiDAR voxels → the 0.4 m LSS grid.
    assert authors.lidar_stride == 8 and authors.fused_shape == (128, 128, 16)
    assert not authors.decoder.sample_from_image
    assert (authors.optim.epochs, authors.optim.milestones) == (30, (20, 25))


# --- 8. one LiDAR-only model ---------------------------------------------------------------


def test_one_lidar_only_definition_for_the_preset_and_the_tables() -> None:
    from coocc.experiments.tables import LIDAR_ONLY, TABLES

    preset_cfg = load_config("nusc-lidar")
    row_cfg = load_config("nusc-r50-256x704", list(LIDAR_ONLY.overrides))
    for cfg in (preset_cfg, row_cfg):
        assert cfg.branch == "lidar" and not cfg.decoder.refine
    assert LIDAR_ONLY in TABLES["modalities"].rows and LIDAR_ONLY in TABLES["ranges"].rows


def test_the_light_decoder_without_refinement_upsamples_its_coarse_logits() -> None:
    from coocc.models.decoder import OccupancyDecoder
    from coocc.models.decoding import DecoderInputs

    torch.manual_seed(0)
    unrefined = OccupancyDecoder(8, 5, cascade_ratio=2, refine=False).train()
    assert unrefined.refine is None and not any(
        "refine" in n for n, _ in unrefined.named_parameters()
    )
    x = torch.randn(1, 8, 4, 6, 2)
    target = torch.randint(0, 5, (1, 8, 12, 4))
    out = unrefined(x, DecoderInputs((0.0,) * 6, refine_target=target))
    expected = torch.nn.functional.interpolate(out.coarse, size=(8, 12, 4), mode="trilinear")
    torch.testing.assert_close(out.logits, expected)
    with pytest.raises(ValueError, match="argument 'point_evidence'"):
        OccupancyDecoder(8, 5, cascade_ratio=2, refine=False, point_evidence=True)


# --- 9. the authors' LiDAR-only encoder -----------------------------------------------------


def test_the_second_encoder_lands_on_the_fused_grid() -> None:
    from coocc.models.lidar_second import SecondLidarBranch

    torch.manual_seed(0)
    # A 16 × 16 × 4 m volume: 0.125 m LiDAR voxels (128 × 128 × 32, one z cell more in the
    # sparse shape), the 1 m fused grid 16 × 16 × 4 after three halvings.
    rng = (-8.0, -8.0, -2.0, 8.0, 8.0, 2.0)
    branch = SecondLidarBranch(
        channels=8, base_channels=4, voxel_size=0.125, fused_voxel_size=1.0, pc_range=rng,
        point_features=4,
    ).eval()  # fmt: skip
    assert branch.sparse_shape == (128, 128, 33)
    pts = torch.rand(3000, 5) * torch.tensor([16.0, 16.0, 4.0, 1.0, 0.0]) - torch.tensor(
        [8.0, 8.0, 2.0, 0.0, 0.0]
    )
    pre = LidarPreprocessor(voxel_size=0.125, pc_range=rng, max_points=10,
                            max_voxels=(10**5, 10**5), point_features="xyzt").eval()  # fmt: skip
    lidar = pre(pts, torch.zeros(len(pts), dtype=torch.int64), 1)
    volume, mask = branch(lidar)
    assert volume.shape == (1, 8, 16, 16, 4) and mask.shape == (1, 16, 16, 4) and mask.any()
    # SECOND3D's convs are 3 × 3 × 1: a change in one z slice stays in that slice.
    with torch.no_grad():
        x = torch.randn(1, 8, 16, 16, 4)
        y = x.clone()
        y[..., 1] += 1.0
        moved = [(b(y) - b(x)).abs().amax(dim=(0, 1, 2, 3)) for b in branch.backbone.branches]
        assert all(float(m[1]) > 0 and not m[[0, 2, 3]].any() for m in moved)
        levels = branch.backbone(x)
        assert [tuple(t.shape[1:]) for t in levels] == [
            (8, 16, 16, 4),
            (16, 8, 8, 4),
            (32, 4, 4, 4),
        ]
        # SECOND3DFPN sums its three levels brought back to C at the fused grid.
        neck = branch.neck
        merged = sum(f(t) for f, t in zip(neck.lateral, levels, strict=True))
        torch.testing.assert_close(neck(levels), neck.extra(merged))
        convs = [m for m in branch.modules() if isinstance(m, nn.Conv3d | nn.ConvTranspose3d)]
        assert all(m.bias is None for m in convs) and len(branch.backbone.branches[0]) == 6


def test_nusc_lidar_is_the_authors_lidar_only_model() -> None:
    from coocc.models.coocc import CoOcc
    from coocc.models.lidar_second import SecondLidarBranch

    cfg = load_config("nusc-lidar")
    assert cfg.lidar.encoder == "second" and not cfg.decoder.refine and cfg.branch == "lidar"
    assert isinstance(CoOcc(cfg).lidar, SecondLidarBranch)
    with pytest.raises(ConfigError, match=r"lidar\.encoder: 'second' halves the LiDAR grid three"):
        load_config("nusc-lidar", ["lidar.voxel_size=0.25"])


# --- 10. M-CONet's recipe --------------------------------------------------------------------


def test_the_cosine_schedule_and_the_warmup_follow_mmcv() -> None:
    from coocc.training.schedule import epoch_scheduler, warmed_up, warmup_factor

    o = load_config("openocc-mconet").optim
    assert (o.schedule, o.lr, o.warmup_steps, o.epochs, o.backbone_lr_mult) == (
        "cosine", 2e-4, 500, 15, 0.1
    )  # fmt: skip
    param = nn.Parameter(torch.zeros(1))
    opt = torch.optim.AdamW([param], lr=o.lr)
    sched = epoch_scheduler(opt, o)
    seen = []
    for _ in range(o.epochs):
        seen.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    for e, lr in enumerate(seen):  # mmcv: min + (base − min)(1 + cos(π e / E)) / 2
        low = o.lr * o.min_lr_ratio
        assert lr == pytest.approx(low + (o.lr - low) * (1 + math.cos(math.pi * e / o.epochs)) / 2)
    assert warmup_factor(0, o) == pytest.approx(1 / 3) and warmup_factor(250, o) == pytest.approx(
        2 / 3
    )
    assert warmup_factor(500, o) == 1.0
    before = opt.param_groups[0]["lr"]
    with warmed_up(opt, 100, o):
        assert opt.param_groups[0]["lr"] == pytest.approx(before * warmup_factor(100, o))
    assert opt.param_groups[0]["lr"] == before  # the epoch scheduler never sees a warmed rate
    paper = load_config("tiny-synth").optim
    assert isinstance(epoch_scheduler(opt, paper), torch.optim.lr_scheduler.MultiStepLR)
    with warmed_up(opt, 0, paper):  # no warm-up: untouched
        assert opt.param_groups[0]["lr"] == before


def test_the_backbone_learns_at_a_tenth() -> None:
    from coocc.models.coocc import CoOcc

    cfg = load_config("tiny-synth", ["optim.backbone_lr_mult=0.1"])
    model = CoOcc(cfg)
    backbone = model.image_backbone_parameters()
    groups = parameter_groups(model, 0.01, lr=1e-3, backbone=backbone, backbone_lr_mult=0.1)
    assert len(groups) == 2 and "lr" not in groups[0] and groups[1]["lr"] == pytest.approx(1e-4)
    assert {id(p) for p in groups[1]["params"]} == {id(p) for p in backbone}
    assert backbone and len(backbone) < len(list(model.camera.encoder.parameters()))  # not the neck
    with pytest.raises(ValueError, match="argument 'lr'"):
        parameter_groups(model, 0.01, backbone=backbone, backbone_lr_mult=0.1)


def test_the_kld_depth_loss_against_a_naive_gaussian_target() -> None:
    cfg = load_config("tiny-synth", ["loss.depth_kind=kld"])
    branch = CameraBranch.from_config(cfg)
    torch.manual_seed(0)
    lo, _, step = cfg.camera.depth_bins
    d = cfg.camera.num_depth_bins
    logits = torch.randn(1, 1, d, 2, 2, requires_grad=True)
    depth = torch.zeros(1, 1, 32, 32)
    depth[0, 0, 3, 5], depth[0, 0, 4, 6] = 7.3, 12.0  # cell (0, 0): the nearest is 7.3 m
    depth[0, 0, 20, 25] = 30.2  # cell (1, 1); cells (0, 1) and (1, 0) have no depth
    loss = branch.depth_loss(logits, depth)
    total = 0.0
    for (i, j), z in (((0, 0), 7.3), ((1, 1), 30.2)):
        edges = [lo + k * step for k in range(d + 1)]
        cdf = [0.5 * (1 + math.erf((e - z) / (0.5 * math.sqrt(2)))) for e in edges]
        mass = [b - a for a, b in itertools.pairwise(cdf)]
        t = torch.tensor(mass) / sum(mass)
        log_p = torch.log_softmax(logits[0, 0, :, i, j].detach().double(), 0)
        total += float((torch.special.xlogy(t, t) - t * log_p).sum())
    assert float(loss.detach()) == pytest.approx(total / 2, rel=1e-5)
    loss.backward()
    assert logits.grad is not None and logits.grad[0, 0, :, 0, 1].abs().sum() == 0  # no depth
    ce = CameraBranch.from_config(load_config("tiny-synth")).depth_loss(logits, depth)
    assert float(ce.detach()) != pytest.approx(float(loss.detach()))


def test_the_mconet_preset() -> None:
    cfg = load_config("openocc-mconet")
    assert (cfg.fusion.kind, cfg.camera.channels, cfg.lidar.channels) == ("weighted", 80, 80)
    assert (cfg.loss.depth, cfg.loss.depth_kind, cfg.render.enabled) == (3.0, "kld", False)
    assert cfg.grid.occ_shape == (512, 512, 40) and cfg.decoder.cascade_ratio == 4
    assert cfg.decoder.stage_channels == (80, 160, 320, 640) and cfg.decoder.fine_topk == 10_000
    assert (cfg.optim.grad_clip, cfg.optim.global_batch) == (35.0, 8)
    assert cfg.data.image_flip and cfg.data.bev_flip and cfg.camera.image_scale == "imagenet"


# --- 11. the paper's tables ------------------------------------------------------------------


def test_the_ranges_table_is_m_conet_against_co_occ() -> None:
    from coocc.experiments.tables import FUSED, MCONET, TABLES

    t = TABLES["ranges"]
    assert t.rows[:2] == (MCONET, FUSED) and FUSED in TABLES["modalities"].rows
    assert t.improvement == ("fused (GSFusion)", "M-CONet")
    cfg = load_config("tiny-synth", list(MCONET.overrides))
    assert (cfg.fusion.kind, cfg.loss.depth_kind, cfg.render.enabled) == ("weighted", "kld", False)


@pytest.mark.parametrize("angle", [5.4, -5.4, 30.0])
def test_image_rotation_moves_pixels_where_its_matrix_says(angle: float) -> None:
    from coocc.data.augment import ImageAug, sample_image_aug

    image = np.zeros((60, 90, 3), np.uint8)
    dots = [(20, 15), (70, 40), (45, 30)]  # (u, v) pixel centres
    for u, v in dots:
        image[v - 1 : v + 2, u - 1 : u + 2] = 255
    aug = ImageAug(1.0, (0, 0), (60, 90), rotate_deg=angle)
    out = aug.apply(image)[..., 0].astype(float)
    m = aug.matrix()
    for u, v in dots:
        pu, pv, _ = m @ np.array([u, v, 1.0])
        iu, iv = round(pu), round(pv)
        window = out[iv - 3 : iv + 4, iu - 3 : iu + 4]
        # The dot's brightness centroid lies where the matrix sends its centre.
        ys, xs = np.mgrid[iv - 3 : iv + 4, iu - 3 : iu + 4]
        assert window.sum() > 0
        cu, cv = (xs * window).sum() / window.sum(), (ys * window).sum() / window.sum()
        assert abs(cu - pu) < 0.6 and abs(cv - pv) < 0.6
    # Drawn last: a config without rotation keeps every earlier draw.
    plain = sample_image_aug(np.random.default_rng(3), (900, 1600), (256, 704), 0.1, True)
    rotated = sample_image_aug(np.random.default_rng(3), (900, 1600), (256, 704), 0.1, True, 5.4)
    assert (plain.scale, plain.offset, plain.flip) == (rotated.scale, rotated.offset, rotated.flip)
    assert plain.rotate_deg == 0 and 0 < abs(rotated.rotate_deg) <= 5.4


def test_efficiency_takes_its_accuracy_from_the_runs_trained_with_the_row_config(tmp_path) -> None:
    import json

    from coocc.evaluation import Scores
    from coocc.evaluation.scores import outcomes_to_json
    from coocc.experiments.efficiency import Accuracy, efficiency_markdown, trained_accuracy
    from coocc.experiments.runner import Experiment, run_digest
    from coocc.experiments.tables import FUSED

    x = Experiment(base="tiny-synth", data=tmp_path, out=tmp_path, runs=tmp_path / "runs", seeds=3)
    for seed, miou in ((0, 0.10), (2, 0.14)):  # seed 1 was never trained
        run = x.runs / run_digest(x.config(FUSED, seed), x.data)
        run.mkdir(parents=True)
        scores = Scores(miou, 0.8, {"car": miou}, 1000)
        (run / f"evals-{x.eval_key}.json").write_text(
            json.dumps(outcomes_to_json({"clean": scores}))
        )
    acc = trained_accuracy(x, "tiny-synth", ())
    assert acc.miou_by_seed == pytest.approx((10.0, 14.0))
    assert acc.iou_by_seed == pytest.approx((80.0, 80.0))
    assert trained_accuracy(x, "nusc-r50-256x704", ()) == Accuracy()
    row = {"config": "tiny-synth", "backbone": "resnet18", "image_size": [48, 80],
           "parameters_m": 1.0, "device": "cpu", "precision": "fp32", "seconds": 0.1,
           "peak_gb": 0.2, "accuracy": acc.as_json()}  # fmt: skip
    md = efficiency_markdown([row], "coocc experiment efficiency")
    assert "| 12.0 ± 2.8 | 80.0 ± 0.0 | 2 |" in md


@pytest.mark.slow
def test_the_kitti_experiment_writes_its_table_and_submission(tmp_path) -> None:
    import json
    import zipfile

    from click.testing import CliRunner

    from coocc.cli import main
    from coocc.data.formats import semantickitti as kitti
    from coocc.labels import KITTI_CLASSES

    data, out = tmp_path / "data", tmp_path / "out"
    for split, seed in (("train", 1), ("val", 50)):
        r = CliRunner().invoke(
            main,
            [
                "synth",
                "--preset",
                "kitti",
                "--out",
                str(data),
                "--samples",
                "1",
                "--seed",
                str(seed),
                "--split",
                split,
            ],
        )
        assert r.exit_code == 0, r.output
    assert sorted(p.name for p in (data / "sequences").iterdir()) == ["00", "08"]
    r = CliRunner().invoke(main, [
        "experiment", "kitti", "--config", "configs/kitti-demo.toml", "--data", str(data),
        "--out", str(out), "--seeds", "1", "--budget-steps", "1",
    ])  # fmt: skip
    assert r.exit_code == 0, r.output
    table = (out / "table.md").read_text()
    assert "| row | IoU | mIoU | " + " | ".join(KITTI_CLASSES) + " |" in table
    manifest = json.loads((out / "submission.json").read_text())
    assert manifest["files"] == ["sequences/08/predictions/000000.label"]
    with zipfile.ZipFile(out / "submission.zip") as z:
        raw = np.frombuffer(z.read(manifest["files"][0]), np.uint16)
    assert raw.size == np.prod(kitti.GRID)  # one raw id per voxel, as the benchmark reads
    r = CliRunner().invoke(main, ["synth", "--preset", "kitti", "--out", str(data), "--split", "x"])
    assert r.exit_code == 2 and "the kitti layout writes one of" in r.output


@pytest.mark.slow
def test_the_openocc_experiment_writes_its_table(tmp_path) -> None:
    """`coocc experiment openocc` on the synthetic nuScenes-Occupancy layout: the table per
    class in nuScenes' order with M-CONet against Co-Occ and their paired difference."""
    from click.testing import CliRunner

    from coocc.cli import main
    from coocc.labels import NUSCENES_CLASSES

    data, out = tmp_path / "data", tmp_path / "out"
    for split, seed in (("train", 1), ("val", 50)):
        r = CliRunner().invoke(main, [
            "synth", "--preset", "openocc-tiny", "--out", str(data), "--samples", "1",
            "--seed", str(seed), "--split", split, "--sweeps", "1", "--ignore-interior",
        ])  # fmt: skip
        assert r.exit_code == 0, r.output
    r = CliRunner().invoke(main, [
        "experiment", "openocc", "--config", "configs/openocc-demo.toml", "--data", str(data),
        "--out", str(out), "--seeds", "2", "--budget-steps", "1", "--row", "M-CONet",
        "--row", "fused (GSFusion)", "--set", "lidar.sweeps=1",
    ])  # fmt: skip
    assert r.exit_code == 0, r.output
    table = (out / "table.md").read_text()
    assert "| row | IoU | mIoU | " + " | ".join(NUSCENES_CLASSES) + " |" in table
    assert "Improvement, fused (GSFusion) − M-CONet: mIoU " in table
    assert "(n=2)" in table
