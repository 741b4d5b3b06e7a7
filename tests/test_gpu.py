"""CUDA tensors go to the torch twins and must give what the Rust kernels give.

Marked ``gpu``: skipped as a whole where there is no CUDA device (run with ``-m gpu``).
"""

import numpy as np
import pytest
import torch
from benchmarks import cases

from coocc.ops import knn_radius, ray_samples, voxelize

pytestmark = pytest.mark.gpu
CUDA = torch.device("cuda")


def test_knn_on_cuda_equals_rust():
    q, r = cases.knn_inputs(cases.KNN_CASES[0])
    ours = knn_radius(q, r, 2, 2.0)
    dev = knn_radius(torch.from_numpy(q).to(CUDA), torch.from_numpy(r).to(CUDA), 2, 2.0)
    assert dev.indices.device.type == "cuda"
    np.testing.assert_array_equal(dev.indices.cpu().numpy(), ours.indices)
    np.testing.assert_array_equal(dev.distances.cpu().numpy(), ours.distances)


def test_batched_float_knn_on_cuda_equals_rust():
    rng = np.random.default_rng(1)
    r = rng.uniform(-5, 5, (20_000, 3)).astype(np.float32)
    q = rng.uniform(-5, 5, (5_000, 3)).astype(np.float32)
    rb = rng.integers(0, 3, len(r)).astype(np.int64)
    qb = rng.integers(0, 3, len(q)).astype(np.int64)
    ours = knn_radius(q, r, 4, 0.7, query_batch=qb, ref_batch=rb)
    t = [torch.from_numpy(x).to(CUDA) for x in (q, r, qb, rb)]
    dev = knn_radius(t[0], t[1], 4, 0.7, query_batch=t[2], ref_batch=t[3])
    np.testing.assert_array_equal(dev.indices.cpu().numpy(), ours.indices)


def test_voxelize_on_cuda_equals_rust():
    pts = cases.lidar_sweeps(100_000)
    rng = [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]
    ours = voxelize(pts, 0.2, rng, max_points=10, max_voxels=20_000, with_max=True)
    dev = voxelize(
        torch.from_numpy(pts).to(CUDA), 0.2, rng, max_points=10, max_voxels=20_000, with_max=True
    )
    for field in ("point_voxel", "coords", "batch", "counts", "max", "voxels"):
        np.testing.assert_array_equal(getattr(dev, field).cpu().numpy(), getattr(ours, field))
    np.testing.assert_allclose(dev.mean.cpu().numpy(), ours.mean, rtol=1e-6, atol=1e-6)


def test_ray_samples_on_cuda_equal_rust():
    k, t = cases.nuscenes_like_rig()
    rng = [-50.0, -50.0, -5.0, 50.0, 50.0, 3.0]
    ours = ray_samples(k, t, (448, 800), pc_range=rng)
    dev = ray_samples(
        torch.from_numpy(k).to(CUDA), torch.from_numpy(t).to(CUDA), (448, 800), pc_range=rng
    )
    for field in ("points", "deltas", "directions", "grid"):
        np.testing.assert_allclose(
            getattr(dev, field).cpu().numpy(), getattr(ours, field), rtol=1e-5, atol=1e-5
        )
    assert (dev.valid.cpu().numpy() == ours.valid).mean() > 0.9999


@pytest.mark.parametrize("encoder", ["sparse", "second"])
def test_spconv_backend_trains_on_cuda_like_coocc(encoder):
    """lidar.encoder_backend = "spconv" with spconv's CUDA build: the same volume and the
    same parameter gradients as coocc's own sparse convolution on CUDA."""
    from coocc.sparse.spconv_backend import cuda_build_available

    if not cuda_build_available():
        pytest.skip("spconv's CUDA build is not installed")
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from test_sparse_spconv import _encoder_pair

    ours, theirs, lidar = _encoder_pair(encoder, CUDA)
    ours.train(), theirs.train()
    outs = []
    for model in (ours, theirs):
        volume, mask = model(lidar)
        volume.square().mean().backward()
        outs.append((volume.detach(), mask))
    assert torch.equal(outs[0][1], outs[1][1])
    scale = float(outs[0][0].abs().max())
    torch.testing.assert_close(outs[1][0], outs[0][0], atol=1e-4 * scale, rtol=1e-3)
    for (name, a), b in zip(ours.named_parameters(), theirs.parameters(), strict=True):
        g = float(a.grad.abs().max()) + 1e-12
        torch.testing.assert_close(b.grad, a.grad, atol=1e-3 * g, rtol=1e-2, msg=name)


def test_sparse_conv_bucketed_on_cuda_equals_cpu():
    from coocc.ops import kernel_map
    from coocc.sparse import sparse_conv

    rng = np.random.default_rng(0)
    sites = np.unique(rng.integers(0, 40, (20_000, 4)), axis=0).astype(np.int32)
    sites[:, 0] = 0
    sites = np.unique(sites, axis=0)
    m_cpu = kernel_map(torch.from_numpy(sites), 1, (40, 40, 40), kernel_size=3, subm=True)
    m_gpu = kernel_map(torch.from_numpy(sites).to(CUDA), 1, (40, 40, 40), kernel_size=3, subm=True)
    assert torch.equal(m_gpu.in_rows.cpu(), m_cpu.in_rows)
    x = torch.randn(len(sites), 16, dtype=torch.float64, requires_grad=True)
    w = torch.randn(8, 3, 3, 3, 16, dtype=torch.float64, requires_grad=True)
    y = sparse_conv(x, w, m_cpu, len(sites))
    y.square().sum().backward()
    xg, wg = x.detach().to(CUDA).requires_grad_(), w.detach().to(CUDA).requires_grad_()
    yg = sparse_conv(xg, wg, m_gpu, len(sites))
    yg.square().sum().backward()
    torch.testing.assert_close(yg.cpu(), y)
    torch.testing.assert_close(xg.grad.cpu(), x.grad)
    torch.testing.assert_close(wg.grad.cpu(), w.grad)


def test_jpeg_decoded_on_cuda_matches_the_cpu_decode(tmp_path):
    """nvJPEG's decode and the augmentation on the GPU against the same on the CPU."""
    from PIL import Image

    from coocc.data.augment import sample_image_aug
    from coocc.data.encoded import EncodedImages, decode, read_jpeg

    y, x = np.mgrid[0:900, 0:1600]
    img = np.stack([128 + 100 * np.sin(x / 37), 128 + 100 * np.cos(y / 23), (x // 7) % 256], -1)
    Image.fromarray(img.astype(np.uint8)).save(tmp_path / "cam.jpg", quality=90)
    files = tuple(read_jpeg(tmp_path / "cam.jpg", (900, 1600), "image_size") for _ in range(6))
    augs = tuple(
        sample_image_aug(np.random.default_rng(s), (900, 1600), (256, 704), 0.2, True, 5.0)
        for s in range(6)
    )
    enc = EncodedImages(files, augs, ("cam.jpg",) * 6, 6)
    gpu, cpu = decode(enc, CUDA), decode(enc, torch.device("cpu"))
    assert gpu.device.type == "cuda" and gpu.shape == cpu.shape == (1, 6, 3, 256, 704)
    assert float((gpu.cpu() - cpu).abs().mean()) * 255 < 1.0  # IDCTs differ by a level
