"""coocc.sparse against spconv 2.3.8's CPU forward (the field's reference; its backward
needs CUDA): the same output sites and features to 1e-5 with the same weights, spconv
indexing (b, z, y, x) where coocc indexes (b, x, y, z).

spconv runs on one torch thread here: with more, its CPU forward intermittently drops or
doubles contributions where sites are dense (a race in its scatter; measured against the
dense conv3d, which coocc matches at every thread count)."""

import warnings

import numpy as np
import pytest
import torch

with warnings.catch_warnings():
    # spconv's build helper (ccimport) calls a locale API deprecated since Python 3.11.
    warnings.simplefilter("ignore", DeprecationWarning)
    import spconv.pytorch as spconv

from coocc.sparse import (
    SparseConv3d,
    SparseInverseConv3d,
    SparseTensor,
    SubMConv3d,
    weight_from_spconv,
)

SHAPES = [(9, 8, 7), (16, 12, 5)]


@pytest.fixture(autouse=True)
def one_torch_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def sites(shape, density, batch=2, seed=0):
    rng = np.random.default_rng(seed)
    total = batch * shape[0] * shape[1] * shape[2]
    flat = rng.choice(total, size=max(1, int(total * density)), replace=False)
    b, rest = np.divmod(flat, shape[0] * shape[1] * shape[2])
    x, rest = np.divmod(rest, shape[1] * shape[2])
    y, z = np.divmod(rest, shape[2])
    s = np.stack([b, x, y, z], 1)
    # Always some sites on the grid's borders.
    s = np.concatenate([s, [[0, 0, 0, 0], [1, shape[0] - 1, shape[1] - 1, shape[2] - 1]]])
    return np.unique(s, axis=0).astype(np.int32)


def to_spconv(coords, feats, shape, batch):
    zyx = torch.from_numpy(coords[:, [0, 3, 2, 1]].copy())
    return spconv.SparseConvTensor(feats, zyx, list(shape[::-1]), batch)


def by_site(indices_bxyz, feats):
    """Rows sorted by (b, x, y, z) for comparison."""
    idx = np.asarray(indices_bxyz)
    order = np.lexsort(idx.T[::-1])
    return idx[order], np.asarray(feats)[order]


def from_spconv(t):
    return t.indices.numpy()[:, [0, 3, 2, 1]], t.features.detach().numpy()


def copy_weights(ours, theirs):
    with torch.no_grad():
        ours.weight.copy_(weight_from_spconv(theirs.weight))
        if theirs.bias is not None:
            ours.bias.copy_(theirs.bias)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("density", [0.02, 0.2, 0.6])
@pytest.mark.parametrize(
    "kind,kernel,stride,padding",
    [("subm", 3, 1, 1), ("conv", 3, 2, 1), ("conv", 2, 2, 0), ("inverse", 3, 2, 1)],
)
def test_same_sites_and_features_as_spconv(shape, density, kind, kernel, stride, padding):
    torch.manual_seed(0)
    coords = sites(shape, density)
    feats = torch.randn(len(coords), 4)
    theirs_in = to_spconv(coords, feats, shape, 2)
    ours_in = SparseTensor(feats, torch.from_numpy(coords), shape, 2)
    if kind == "subm":
        theirs = spconv.SubMConv3d(4, 6, kernel, bias=True, indice_key="s")
        ours = SubMConv3d(4, 6, kernel, bias=True, indice_key="s")
        copy_weights(ours, theirs)
        t_out, o_out = theirs(theirs_in), ours(ours_in)
    elif kind == "conv":
        theirs = spconv.SparseConv3d(4, 6, kernel, stride=stride, padding=padding, bias=True)
        ours = SparseConv3d(4, 6, kernel, stride=stride, padding=padding, bias=True)
        copy_weights(ours, theirs)
        t_out, o_out = theirs(theirs_in), ours(ours_in)
        assert tuple(o_out.spatial_shape) == tuple(t_out.spatial_shape[::-1])
    else:
        t_down = spconv.SparseConv3d(4, 5, kernel, stride, padding, bias=False, indice_key="d")
        o_down = SparseConv3d(4, 5, kernel, stride, padding, indice_key="d")
        copy_weights(o_down, t_down)
        theirs = spconv.SparseInverseConv3d(5, 6, kernel, indice_key="d", bias=True)
        ours = SparseInverseConv3d(5, 6, kernel, indice_key="d", bias=True)
        copy_weights(ours, theirs)
        t_out, o_out = theirs(t_down(theirs_in)), ours(o_down(ours_in))
    t_idx, t_feat = by_site(*from_spconv(t_out))
    o_idx, o_feat = by_site(o_out.indices.numpy(), o_out.features.detach().numpy())
    np.testing.assert_array_equal(o_idx, t_idx)
    np.testing.assert_allclose(o_feat, t_feat, atol=1e-5, rtol=1e-5)


def _encoder_pair(encoder, device="cpu"):
    """One sparse LiDAR encoder built twice (backend coocc and spconv) with the same
    parameters, and a two-sample batch of its LiDAR input."""
    from coocc.config import load_config
    from coocc.models.lidar_input import LidarPreprocessor
    from coocc.models.lidar_second import SecondLidarBranch
    from coocc.models.lidar_sparse import SparseLidarBranch

    branch = SecondLidarBranch if encoder == "second" else SparseLidarBranch

    sets = [f"lidar.encoder={encoder}", "lidar.base_channels=4"]
    if encoder == "second":  # three halvings from the LiDAR voxel to the fused voxel
        sets.append("lidar.voxel_size=0.125")
    cfg = load_config("tiny-synth", sets)
    cfg_sp = load_config("tiny-synth", [*sets, "lidar.encoder_backend=spconv"])
    torch.manual_seed(0)
    ours = branch.from_config(cfg)
    theirs = branch.from_config(cfg_sp)
    theirs.load_state_dict(ours.state_dict(), strict=True)
    g = torch.Generator().manual_seed(3)
    lo, hi = torch.tensor(cfg.grid.pc_range[:3]), torch.tensor(cfg.grid.pc_range[3:])
    pts = torch.cat([lo + torch.rand(3000, 3, generator=g) * (hi - lo), torch.rand(3000, 2)], 1)
    batch = torch.arange(2).repeat_interleave(1500)
    lidar = LidarPreprocessor.from_config(cfg).eval()(pts.to(device), batch.to(device), 2)
    return ours.to(device), theirs.to(device), lidar


@pytest.mark.parametrize("encoder", ["sparse", "second"])
@pytest.mark.parametrize("training", [False, True])
def test_encoder_backend_spconv_gives_coocc_volume_and_mask(encoder, training):
    """lidar.encoder_backend = "spconv": the same parameters through spconv's kernels give
    the same fused-grid volume and mask (forward: spconv's CPU build has no backward)."""
    ours, theirs, lidar = _encoder_pair(encoder)
    ours.train(training), theirs.train(training)
    with torch.no_grad():
        v_ours, m_ours = ours(lidar)
        v_theirs, m_theirs = theirs(lidar)
    assert torch.equal(m_ours, m_theirs) and bool(m_ours.any())
    # Training normalises by batch statistics summed over the sites in each backend's
    # own row order: float32 rounding, amplified by the norms, reaches ~1e-4 of the scale.
    tol = (1e-4 if training else 1e-5) * float(v_ours.abs().max())
    torch.testing.assert_close(v_theirs, v_ours, atol=tol, rtol=1e-4)


def test_encoder_backend_names_a_bad_value():
    from coocc.models.lidar_sparse import SparseLidarBranch

    with pytest.raises(ValueError, match="encoder_backend"):
        SparseLidarBranch(
            channels=8, base_channels=4, voxel_size=0.5, fused_voxel_size=1.0,
            pc_range=(0, 0, 0, 8, 8, 8), backend="minkowski",
        )  # fmt: skip


def test_encoder_backend_spconv_refuses_to_train_on_cpu():
    from coocc.sparse.spconv_backend import SpconvUnavailableError

    _, theirs, lidar = _encoder_pair("sparse")
    with pytest.raises(SpconvUnavailableError, match="encoder_backend: 'spconv' trains only"):
        theirs.train()(lidar)
