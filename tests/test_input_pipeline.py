"""The input pipeline's fast paths against the plain formulas they replace: reduced JPEG
decode, torch's uint8 resize, the fused tensor conversion, the z-buffered depth map, the
fused sweep transform, the compact transport and copy-free collation
(docs/results/loader.md)."""

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from PIL import Image
from torch.utils.data import DataLoader

from coocc.cli import main
from coocc.config import CoOccConfig, load_config
from coocc.data.augment import ImageAug, _resize_bilinear, sample_image_aug
from coocc.data.batch import collate, to_device
from coocc.data.datasets import AugConfig, NuScenesOccupancy, images_to_tensor, sparse_depth
from coocc.data.formats import occupancy as occ
from coocc.data.geometry import depth_map, project_points
from coocc.data.images import load_image
from coocc.synth.presets import preset
from coocc.synth.sample import make_sample
from coocc.synth.writers import write_nuscenes


@pytest.fixture(scope="module")
def jpeg_root(tmp_path_factory):
    """nusc-tiny (six 320×180 cameras, 3 sweeps) with JPEG camera files."""
    root = tmp_path_factory.mktemp("nusc-jpg")
    write_nuscenes(root, [make_sample(s, preset("nusc-tiny")) for s in (4, 5)], image_format="jpg")
    return root


def _smooth_image(h: int, w: int) -> np.ndarray:
    """A smooth colour pattern (JPEG keeps it well, so decodes can be compared)."""
    y, x = np.mgrid[0:h, 0:w]
    rgb = np.stack([128 + 100 * np.sin(x / 17), 128 + 100 * np.cos(y / 11), (x + y) % 256], -1)
    return rgb.astype(np.uint8)


def test_jpeg_decodes_at_a_reduction_png_at_full_size(tmp_path):
    img = _smooth_image(180, 320)
    Image.fromarray(img).save(tmp_path / "a.jpg", quality=95)
    Image.fromarray(img).save(tmp_path / "a.png")
    half = load_image(tmp_path / "a.jpg", (180, 320), reduce=2)
    quarter = load_image(tmp_path / "a.jpg", reduce=4)
    assert half.shape == (90, 160, 3) and quarter.shape == (45, 80, 3)
    assert load_image(tmp_path / "a.png", reduce=2).shape == (180, 320, 3)
    # 180 is not divisible by 8: the image decodes whole rather than at a non-integer ratio.
    assert load_image(tmp_path / "a.jpg", reduce=8).shape == (180, 320, 3)
    box = np.asarray(Image.fromarray(img).reduce(2), np.float64)
    assert np.abs(half - box).mean() < 2.0  # DCT scaling ≈ a 2×2 box filter
    with pytest.raises(ValueError, match="argument 'reduce'"):
        load_image(tmp_path / "a.jpg", reduce=3)


def test_decode_reduction_only_shrinks():
    def k(in_size, out_size):
        return sample_image_aug(None, in_size, out_size).decode_reduction(in_size)

    assert k((900, 1600), (256, 704)) == 2  # 800×450 still covers the 704×396 resize
    assert k((900, 1600), (896, 1600)) == 1
    assert k((900, 1600), (112, 200)) == 4  # 900 is not divisible by 8
    assert k((96, 160), (12, 20)) == 8


def test_reduced_image_keeps_the_augmentation_geometry(tmp_path):
    img = _smooth_image(180, 320)
    img[100:110, 200:210] = 255  # a white block: centre (204.5, 104.5)
    Image.fromarray(img).save(tmp_path / "b.jpg", quality=95)
    aug = sample_image_aug(np.random.default_rng(2), (180, 320), (64, 112), 0.1, True)
    assert aug.decode_reduction((180, 320)) == 2
    full = aug.apply(load_image(tmp_path / "b.jpg"))
    reduced = aug.apply(load_image(tmp_path / "b.jpg", reduce=2), fast=True)
    assert full.shape == reduced.shape == (64, 112, 3)
    assert np.abs(full.astype(int) - reduced).mean() < 4.0
    u, v, _ = aug.matrix() @ [204.5, 104.5, 1.0]
    assert reduced[round(v), round(u)].min() > 200 and full[round(v), round(u)].min() > 200


def test_fast_resize_within_one_grey_level_of_pillow():
    img = np.random.default_rng(0).integers(0, 256, (90, 160, 3), dtype=np.uint8)
    for size in ((70, 125), (45, 80), (33, 61)):
        ours = _resize_bilinear(img, size)
        pil = np.asarray(Image.fromarray(img).resize(size[::-1], Image.Resampling.BILINEAR))
        assert ours.shape == pil.shape and np.abs(ours.astype(int) - pil).max() <= 1


def test_exact_path_is_the_plain_formula():
    rng = np.random.default_rng(1)
    imgs = [rng.integers(0, 256, (12, 24, 3), dtype=np.uint8) for _ in range(3)]
    plain = torch.from_numpy(
        np.ascontiguousarray((np.stack(imgs).astype(np.float32) / 255.0).transpose(0, 3, 1, 2))
    )
    assert torch.equal(images_to_tensor(imgs), plain)
    assert torch.equal(images_to_tensor(imgs, torch.uint8).float() / 255.0, plain)
    # No resize: the crop is a slice, the pixels Pillow's crop gives.
    aug = ImageAug(1.0, (3, 2), (10, 20), flip=True)
    pil = np.asarray(Image.fromarray(imgs[0]).crop((3, 2, 23, 12)))[:, ::-1]
    assert np.array_equal(aug.apply(imgs[0]), pil)
    with pytest.raises(ValueError, match="argument 'dtype'"):
        images_to_tensor(imgs, torch.float16)


def test_depth_map_is_the_nearest_point_per_pixel():
    rng = np.random.default_rng(3)
    pts = np.concatenate([rng.uniform(-20, 20, (4000, 3)), np.zeros((4000, 2))], 1)
    pts[:2000, :2] = pts[2000:, :2] * 0.5  # pairs on one ray: nearer ones must win
    k = np.array([[40.0, 0, 32], [0, 40.0, 24], [0, 0, 1]])
    pose = np.eye(4)
    out = np.full((48, 64), 7.0, np.float32)
    got = depth_map(pts, k, pose, (48, 64), out=out)
    assert got is out
    uv, z = project_points(pts, k, pose)
    front = z > 0.1
    u = np.round(np.where(front, uv[:, 0], -1)).astype(int)
    v = np.round(np.where(front, uv[:, 1], -1)).astype(int)
    ok = front & (u >= 0) & (u < 64) & (v >= 0) & (v < 48)
    ref = np.full(48 * 64, np.inf)
    np.minimum.at(ref, v[ok] * 64 + u[ok], z[ok])
    ref[np.isinf(ref)] = 0
    assert ok.sum() > 500 and np.array_equal(got, ref.reshape(48, 64).astype(np.float32))
    with pytest.raises(ValueError, match="argument 'out'"):
        depth_map(pts, k, pose, (48, 64), out=np.zeros((64, 48), np.float32))


def test_sparse_depth_is_the_dense_maps_without_zeros():
    rng = np.random.default_rng(4)
    pts = np.concatenate([rng.uniform(-20, 20, (3000, 3)), np.zeros((3000, 2))], 1)
    k = np.tile(np.array([[40.0, 0, 32], [0, 40.0, 24], [0, 0, 1]]), (3, 1, 1))
    poses = np.stack([np.eye(4)] * 3)
    poses[1, :3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]  # another view
    post = np.stack([np.eye(3), np.eye(3), np.diag([0.5, 0.5, 1.0])])
    sparse = sparse_depth(pts, k, poses, post, (48, 64))
    dense = np.stack([depth_map(pts, k[c], poses[c], (48, 64), post[c]) for c in range(3)])
    assert sparse.shape == (3, 48, 64) and bool((sparse.index.diff() > 0).all())
    assert np.array_equal(sparse.to_dense().numpy(), dense)
    assert len(sparse.index) == int((dense > 0).sum())
    default = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)  # as the float64 gradient tests run
    try:
        assert sparse.to_dense().dtype == torch.float32  # the values' dtype, not the default
    finally:
        torch.set_default_dtype(default)


def test_sweeps_are_the_plain_concatenation(jpeg_root):
    ds = NuScenesOccupancy(jpeg_root / "index_train.json", sweeps=3)
    points, key5, rings = ds.lidar_points(1)
    info = ds.index.samples[1]
    key = occ.read_nuscenes_points(ds.root / info.lidar_path)
    parts = [np.concatenate([key[:, :4], np.zeros((len(key), 1), np.float32)], 1)]
    ring_parts = [key[:, 4]]
    for sw in info.sweeps[:2]:
        pts = occ.read_nuscenes_points(ds.root / sw.path)
        t = np.asarray(sw.sweep_to_lidar)
        xyz = pts[:, :3].astype(np.float64) @ t[:3, :3].T + t[:3, 3]
        parts.append(
            np.concatenate([xyz, pts[:, 3:4], np.full((len(pts), 1), sw.time)], 1).astype(
                np.float32
            )
        )
        ring_parts.append(pts[:, 4])
    assert np.array_equal(points, np.concatenate(parts))
    assert np.array_equal(key5, parts[0]) and not np.shares_memory(key5, points)
    assert np.array_equal(rings, np.concatenate(ring_parts).astype(np.int64))


def test_compact_transport_gives_the_float_batch(jpeg_root):
    index = jpeg_root / "index_train.json"
    aug = AugConfig(image_size=(64, 112), scale_jitter=0.1, image_flip=True)
    floats = NuScenesOccupancy(index, sweeps=2, aug=aug, seed=5)
    bytes_ = NuScenesOccupancy(
        index, sweeps=2, aug=AugConfig(**{**aug.__dict__, "compact": True}), seed=5
    )
    s = bytes_[0]
    assert s["images"].dtype == torch.uint8 and "depth" not in s
    sparse = s["sparse_depth"]
    assert len(sparse.index) < np.prod(sparse.shape) / 2  # fewer bytes (far fewer at 896×1600)
    for pair in ([s], [s, bytes_[1]]):
        moved = to_device(collate(pair), torch.device("cpu"))
        reference = collate([floats[0], floats[1]][: len(pair)])
        assert moved["images"].dtype == torch.float32 and "sparse_depth" not in moved
        for key in ("images", "depth", "points", "occupancy", "post_transform"):
            assert torch.equal(moved[key], reference[key]), key


def test_collate_views_one_sample_and_workers_share_memory(jpeg_root):
    aug = AugConfig(image_size=(64, 112), compact=True)
    ds = NuScenesOccupancy(jpeg_root / "index_train.json", sweeps=2, aug=aug)
    s = ds[0]
    batch = collate([s])
    assert batch["images"].data_ptr() == s["images"].data_ptr()  # no copy for batch 1
    two = collate([ds[0], ds[1]])
    assert torch.equal(two["images"][0], s["images"])
    loaded = next(iter(DataLoader(ds, batch_size=1, collate_fn=collate, num_workers=1)))
    assert loaded["images"].is_shared()
    cpu = torch.device("cpu")
    here, there = to_device(batch, cpu), to_device(loaded, cpu)
    for key in ("images", "depth", "points", "points_beam", "occupancy", "projection"):
        assert torch.equal(there[key], here[key]), key


def test_fast_decode_on_jpeg_data_is_close_to_exact(jpeg_root):
    index = jpeg_root / "index_train.json"
    base = AugConfig(image_size=(64, 112))
    exact = NuScenesOccupancy(index, sweeps=1, aug=base)[0]
    fast = NuScenesOccupancy(index, sweeps=1, aug=AugConfig(image_size=(64, 112), fast_images=True))
    f = fast[0]
    assert f["images"].shape == exact["images"].shape
    assert float((f["images"] - exact["images"]).abs().mean()) < 0.01
    for key in ("depth", "post_transform", "projection", "points"):
        assert torch.equal(f[key], exact[key]), key


def test_image_decode_defaults():
    assert CoOccConfig().data.image_decode == "exact"  # stored results rerun bit for bit
    assert load_config("nusc-r50-256x704").data.image_decode == "fast"
    assert load_config("nusc-sim").data.image_decode == "exact"


def test_synth_writes_jpeg_cameras_and_refuses_them_for_class_images(tmp_path):
    out = tmp_path / "jpg"
    res = CliRunner().invoke(
        main, ["synth", "--out", str(out), "--samples", "1", "--image-format", "jpg"]
    )
    assert res.exit_code == 0, res.output
    cams = sorted((out / "samples").glob("CAM_*/*"))
    assert len(cams) == 6 and all(p.suffix == ".jpg" for p in cams)
    with Image.open(cams[0]) as first:
        assert first.format == "JPEG"
    bad = CliRunner().invoke(
        main,
        ["synth", "--preset", "nusc-sim", "--out", str(tmp_path / "x"), "--image-format", "jpg"],
    )
    assert bad.exit_code == 2 and "--image-format" in bad.output


def test_training_through_a_worker_matches_training_in_process(jpeg_root, tmp_path, monkeypatch):
    """The trainer's compact samples through a DataLoader worker (shared memory, sparse
    depth) give the losses of the same steps loaded in the main process."""
    from coocc.training import trainer as trainer_module
    from coocc.training.run_dir import read_jsonl
    from coocc.training.trainer import Trainer

    # One torch thread in both runs (what a worker leaves the step on two cores), so they
    # reduce in the same order on any machine.
    monkeypatch.setattr(trainer_module, "intra_op_threads", lambda workers: 1)
    fast = ["lidar.enabled=false", "camera.image_size=[48,80]", "camera.channels=8",
            "camera.fpn_channels=16", "decoder.channels=8", "render.n_samples=4",
            "loss.class_weights=none", "optim.epochs=1", "optim.milestones=[]",
            "optim.batch_size=1", "train.max_steps=2"]  # fmt: skip
    losses = []
    threads = torch.get_num_threads()
    try:
        for workers in (0, 1):
            # One torch thread in both (what a worker leaves the step on two cores), so
            # the two runs reduce in the same order.
            torch.set_num_threads(1)
            cfg = load_config("tiny-synth", [*fast, f"data.workers={workers}"])
            out = tmp_path / f"w{workers}"
            with Trainer(cfg, jpeg_root, out, val_split=None, device="cpu", progress=False) as t:
                t.fit()
            losses.append([r["loss"] for r in read_jsonl(out / "metrics.jsonl") if "loss" in r])
    finally:
        torch.set_num_threads(threads)
    assert len(losses[0]) == 2 and losses[0] == losses[1]


@pytest.mark.parametrize("rotation", [0.0, 8.0])
def test_tensor_augmentation_follows_pillow(rotation):
    """``apply_tensor`` (the device decode's augmentation) against Pillow's ``apply``:
    one grey level without rotation; with it, the interior within two (the black corners'
    edges are blended differently by ``grid_sample`` and Pillow)."""
    y, x = np.mgrid[0:180, 0:320]
    img = np.stack(
        [128 + 100 * np.sin(x / 17), 128 + 100 * np.cos(y / 11), 128 + 100 * np.sin((x + y) / 23)],
        -1,
    ).astype(np.uint8)
    for seed in range(3):
        aug = sample_image_aug(
            np.random.default_rng(seed), (180, 320), (64, 112), 0.2, True, rotation
        )
        ref = aug.apply(img).astype(np.float64)
        out = aug.apply_tensor(torch.from_numpy(img).permute(2, 0, 1))
        assert out.dtype == torch.float32 and out.shape == (3, 64, 112)
        diff = np.abs(out.permute(1, 2, 0).numpy() - ref)
        if rotation:
            assert diff[8:-8, 8:-8].max() <= 2.0 and diff.mean() < 2.0
        else:
            assert diff.max() <= 1.0


def test_device_decode_through_a_worker_matches_fast(jpeg_root):
    """``data.image_decode = "device"``: the worker hands on JPEG bytes, ``to_device``
    decodes and augments them; the images are those of ``fast`` within a grey level and a
    half on average, every other field identical."""
    index = jpeg_root / "index_train.json"
    kw = dict(image_size=(64, 112), scale_jitter=0.2, image_flip=True, compact=True)
    fast = NuScenesOccupancy(index, sweeps=2, aug=AugConfig(fast_images=True, **kw))
    dev = NuScenesOccupancy(
        index, sweeps=2, aug=AugConfig(fast_images=True, encoded_images=True, **kw)
    )
    s = dev[0]
    assert "images" not in s and len(s["encoded_images"].files) == 6
    loader = DataLoader(dev, batch_size=2, collate_fn=collate, num_workers=1)
    cpu = torch.device("cpu")
    got = to_device(next(iter(loader)), cpu)
    want = to_device(collate([fast[0], fast[1]]), cpu)
    assert "encoded_images" not in got and got["images"].shape == (2, 6, 3, 64, 112)
    assert float((got["images"] - want["images"]).abs().mean()) * 255 < 1.5
    for key in ("depth", "post_transform", "projection", "points", "occupancy"):
        assert torch.equal(got[key], want[key]), key


def test_training_with_device_decode_through_a_worker(jpeg_root, tmp_path):
    """The trainer's loader hands JPEG bytes on and its to_device decodes them: two steps
    train with finite losses (on the CPU, the decode runs in the main process)."""
    from coocc.training.run_dir import read_jsonl
    from coocc.training.trainer import Trainer

    cfg = load_config("tiny-synth", [
        "lidar.enabled=false", "camera.image_size=[48,80]", "camera.channels=8",
        "camera.fpn_channels=16", "decoder.channels=8", "render.n_samples=4",
        "loss.class_weights=none", "optim.milestones=[]",
        "optim.batch_size=2", "optim.epochs=2", "data.workers=1", "data.image_decode=device",
        "data.scale_jitter=0.1", "data.image_flip=true",
    ])  # fmt: skip
    out = tmp_path / "run"
    with Trainer(cfg, jpeg_root, out, val_split=None, device="cpu", progress=False) as t:
        t.fit()
    losses = [r["loss"] for r in read_jsonl(out / "metrics.jsonl") if "loss" in r]
    assert len(losses) == 2 and all(np.isfinite(losses))


def test_device_decode_is_the_training_loaders_when_configured(jpeg_root):
    from coocc.data.build import open_dataset

    cfg = load_config("tiny-synth", ["data.image_decode=device", "camera.image_size=[48,80]"])
    train = open_dataset(jpeg_root, "train", cfg, train=True, compact=True)
    evaluation = open_dataset(jpeg_root, "train", cfg)
    assert "encoded_images" in train[0] and "images" in evaluation[0]


def test_device_decode_names_a_png_camera_and_a_truncated_jpeg(jpeg_root, tmp_path):
    from coocc.data.encoded import EncodedImages, decode, read_jpeg
    from coocc.data.errors import DataFormatError

    img = _smooth_image(180, 320)
    Image.fromarray(img).save(tmp_path / "a.png")
    with pytest.raises(DataFormatError, match=r"a\.png.*PNG file.*'device'"):
        read_jpeg(tmp_path / "a.png", (180, 320), "image_size")
    Image.fromarray(img).save(tmp_path / "a.jpg", quality=90)
    with pytest.raises(DataFormatError, match=r"a\.jpg.*\(180, 320\), but image_size"):
        read_jpeg(tmp_path / "a.jpg", (90, 160), "image_size")
    good = read_jpeg(tmp_path / "a.jpg", (180, 320), "image_size")
    (tmp_path / "cut.jpg").write_bytes(bytes(good[: len(good) // 3].numpy()))
    cut = read_jpeg(tmp_path / "cut.jpg", (180, 320), "image_size")  # the header is whole
    aug = sample_image_aug(None, (180, 320), (64, 112))
    enc = EncodedImages(
        (good, cut), (aug, aug), (str(tmp_path / "a.jpg"), str(tmp_path / "cut.jpg")), 2
    )
    with pytest.raises(DataFormatError, match=r"cut\.jpg.*unreadable JPEG"):
        decode(enc, torch.device("cpu"))
    (tmp_path / "big.jpg").write_bytes(bytes(good.numpy()) + bytes(6 * 180 * 320 + (1 << 20)))
    with pytest.raises(DataFormatError, match=r"big\.jpg.*bytes, more than a JPEG"):
        read_jpeg(tmp_path / "big.jpg", (180, 320), "image_size")


def test_a_batch_refuses_mixed_transport_forms(jpeg_root):
    from coocc.data.errors import DataFormatError

    index = jpeg_root / "index_train.json"
    plain = NuScenesOccupancy(index, sweeps=1, aug=AugConfig(image_size=(64, 112)))[0]
    compact = NuScenesOccupancy(index, sweeps=1, aug=AugConfig(image_size=(64, 112), compact=True))
    with pytest.raises(DataFormatError, match="depth: some samples of the batch have it"):
        collate([plain, compact[0]])
    encoded = [
        NuScenesOccupancy(index, sweeps=1, aug=AugConfig(image_size=size, encoded_images=True))[0]
        for size in ((64, 112), (48, 80))
    ]
    with pytest.raises(DataFormatError, match=r"encoded_images: a batch needs one image size"):
        collate(encoded)
