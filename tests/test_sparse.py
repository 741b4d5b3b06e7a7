"""Sparse convolution: kernel maps (Rust = torch twin = brute force), the convolutions
against dense torch convolutions where they must agree, gradcheck, and bad input."""

import itertools

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from coocc.ops import InvalidArgumentError, RequestTooLargeError, kernel_map
from coocc.sparse import (
    SparseConv3d,
    SparseInverseConv3d,
    SparseSequential,
    SparseTensor,
    SubMConv3d,
    sparse_conv,
    weight_from_spconv,
)

SHAPE = (7, 6, 5)


def random_sites(n, shape=SHAPE, batch=2, seed=0):
    rng = np.random.default_rng(seed)
    sites = rng.integers(0, [batch, *shape], (n, 4))
    sites = np.unique(sites, axis=0)
    return sites[rng.permutation(len(sites))].astype(np.int32)


def triples(m):
    starts = np.asarray(m.starts)
    out = set()
    for k in range(len(starts) - 1):
        for p in range(starts[k], starts[k + 1]):
            out.add((k, int(m.in_rows[p]), int(m.out_rows[p])))
    return out


def brute_triples(sites, out_sites, kernel, stride, padding, subm):
    offs = list(itertools.product(*(range(k) for k in kernel)))
    out = set()
    for k, off in enumerate(offs):
        for o, oc in enumerate(out_sites):
            for i, ic in enumerate(sites):
                if ic[0] != oc[0]:
                    continue
                if subm:
                    want = [oc[a + 1] + off[a] - kernel[a] // 2 for a in range(3)]
                else:
                    want = [oc[a + 1] * stride[a] - padding[a] + off[a] for a in range(3)]
                if list(ic[1:]) == want:
                    out.add((k, i, o))
    return out


CASES = [  # kernel, stride, padding, subm
    ((3, 3, 3), (1, 1, 1), (0, 0, 0), True),
    ((3, 3, 3), (2, 2, 2), (1, 1, 1), False),
    ((2, 2, 2), (2, 2, 2), (0, 0, 0), False),
    ((3, 1, 3), (1, 2, 1), (1, 0, 0), False),
]


@pytest.mark.parametrize("kernel,stride,padding,subm", CASES)
def test_maps_match_brute_force_and_the_twin(kernel, stride, padding, subm):
    sites = random_sites(60)
    args = dict(kernel_size=kernel, stride=stride, padding=padding, subm=subm)
    native = kernel_map(sites, 2, SHAPE, **args)
    twin = kernel_map(torch.from_numpy(sites), 2, SHAPE, engine="torch", **args)
    for f in ("out_coords", "in_rows", "out_rows", "starts"):
        np.testing.assert_array_equal(getattr(native, f), getattr(twin, f).numpy(), err_msg=f)
    assert native.out_shape == twin.out_shape
    assert triples(native) == brute_triples(sites, native.out_coords, kernel, stride, padding, subm)
    if not subm:  # every output site is reached by some input, each once, sorted
        keys = [tuple(r) for r in native.out_coords]
        assert keys == sorted(set(keys))
        assert set(native.out_rows.tolist()) == set(range(len(keys)))


def test_a_single_site_and_no_site():
    one = np.array([[1, 3, 2, 4]], np.int32)
    m = kernel_map(one, 2, SHAPE, kernel_size=3, subm=True)
    assert triples(m) == {(13, 0, 0)}  # the centre offset only
    for engine in ("native", "torch"):
        coords = (
            np.zeros((0, 4), np.int32)
            if engine == "native"
            else torch.zeros(0, 4, dtype=torch.int32)
        )
        e = kernel_map(coords, 1, SHAPE, kernel_size=3, stride=2, padding=1, engine=engine)
        assert len(e.out_coords) == 0 and list(e.starts) == [0] * 28


@pytest.mark.parametrize("engine", ["native", "torch"])
def test_bad_sites_name_the_argument(engine):
    def run(coords, **kw):
        c = coords if engine == "native" else torch.from_numpy(coords)
        return kernel_map(c, 2, SHAPE, engine=engine, **kw)

    with pytest.raises(InvalidArgumentError, match=r"'coords': row 1 is \[0, 7, 0, 0\]"):
        run(np.array([[0, 0, 0, 0], [0, 7, 0, 0]], np.int32))
    with pytest.raises(InvalidArgumentError, match=r"'coords': row 0 is \[-1"):
        run(np.array([[-1, 0, 0, 0]], np.int32))
    with pytest.raises(InvalidArgumentError, match="'coords': rows 0 and 2 are the same site"):
        run(np.array([[0, 1, 1, 1], [1, 1, 1, 1], [0, 1, 1, 1]], np.int32))
    with pytest.raises(InvalidArgumentError, match=r"'kernel_size'.*odd"):
        run(np.zeros((1, 4), np.int32), kernel_size=2, subm=True)
    with pytest.raises(InvalidArgumentError, match="'stride'"):
        run(np.zeros((1, 4), np.int32), stride=2, subm=True)
    with pytest.raises(RequestTooLargeError, match="'spatial_shape'"):
        kernel_map(np.zeros((1, 4), np.int32), 2**20, (2**20, 2**20, 2**20), engine=engine)
    with pytest.raises(TypeError, match="'coords'"):
        kernel_map(np.zeros((1, 4), np.int64), 1, SHAPE, engine=engine)


def _sparse_input(sites, channels, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    feats = torch.randn(len(sites), channels, generator=g, dtype=dtype)
    return SparseTensor(feats, torch.from_numpy(sites), SHAPE, 2)


def _dense_weight(conv):
    """(out, kx, ky, kz, in) → F.conv3d's (out, in, kx, ky, kz)."""
    return conv.weight.permute(0, 4, 1, 2, 3)


def test_strided_conv_on_a_full_grid_is_the_dense_convolution():
    grid = np.stack(np.meshgrid(*(np.arange(n) for n in (2, *SHAPE)), indexing="ij"), -1)
    sites = grid.reshape(-1, 4).astype(np.int32)
    x = _sparse_input(sites, 3)
    conv = SparseConv3d(3, 4, 3, stride=2, padding=1, bias=True)
    y = conv(x)
    dense = F.conv3d(x.dense(), _dense_weight(conv), conv.bias, stride=2, padding=1)
    assert y.spatial_shape == tuple(dense.shape[2:])
    assert len(y.indices) == dense[:, 0].numel()  # every output site active
    torch.testing.assert_close(y.dense(), dense, atol=1e-5, rtol=1e-5)


def test_submanifold_conv_is_the_dense_convolution_at_the_input_sites():
    sites = random_sites(90)
    x = _sparse_input(sites, 3)
    conv = SubMConv3d(3, 5, 3, bias=True)
    y = conv(x)
    dense = F.conv3d(x.dense(), _dense_weight(conv), conv.bias, padding=1)
    idx = torch.from_numpy(sites).long()
    want = dense.permute(0, 2, 3, 4, 1)[idx[:, 0], idx[:, 1], idx[:, 2], idx[:, 3]]
    torch.testing.assert_close(y.features, want, atol=1e-5, rtol=1e-5)
    assert torch.equal(y.indices, x.indices)


def test_inverse_conv_is_the_transposed_convolution_at_the_original_sites():
    sites = random_sites(90)
    x = _sparse_input(sites, 3)
    down = SparseConv3d(3, 4, 3, stride=2, padding=1, indice_key="d1")
    up = SparseInverseConv3d(4, 2, 3, indice_key="d1", bias=True)
    y = down(x)
    z = up(y)
    assert torch.equal(z.indices, x.indices) and z.spatial_shape == SHAPE
    w_t = up.weight.permute(4, 0, 1, 2, 3)  # conv_transpose3d's (in, out, kx, ky, kz)
    out_pad = [SHAPE[a] - ((y.spatial_shape[a] - 1) * 2 - 2 + 3) for a in range(3)]
    dense = F.conv_transpose3d(y.dense(), w_t, up.bias, stride=2, padding=1, output_padding=out_pad)
    idx = x.indices.long()
    want = dense.permute(0, 2, 3, 4, 1)[idx[:, 0], idx[:, 1], idx[:, 2], idx[:, 3]]
    torch.testing.assert_close(z.features, want, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("kind", ["subm", "strided", "inverse"])
def test_gradcheck(kind):
    sites = torch.from_numpy(random_sites(25, seed=3))
    transposed = kind == "inverse"
    if kind == "subm":
        kernel, m = 3, kernel_map(sites, 2, SHAPE, kernel_size=3, subm=True)
    elif kind == "strided":
        kernel, m = 3, kernel_map(sites, 2, SHAPE, kernel_size=3, stride=2, padding=1)
    else:
        kernel, m = 2, kernel_map(sites, 2, SHAPE, kernel_size=2, stride=2)
    n_in, n_out = len(sites), len(m.out_coords)
    if transposed:
        n_in, n_out = n_out, n_in
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(n_in, 2, dtype=torch.float64, generator=g, requires_grad=True)
    w = torch.randn(3, kernel, kernel, kernel, 2, dtype=torch.float64, generator=g)
    w.requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda a, b: sparse_conv(a, b, m, n_out, transposed=transposed), (feats, w)
    )


def test_layers_sharing_a_key_share_one_map_and_sequential_applies_feature_modules():
    sites = random_sites(80)
    x = _sparse_input(sites, 4)
    net = SparseSequential(
        SubMConv3d(4, 8, 3, indice_key="s"), torch.nn.BatchNorm1d(8), torch.nn.ReLU(),
        SubMConv3d(8, 8, 3, indice_key="s"),
    )  # fmt: skip
    y = net(x)
    assert list(x.maps) == ["s"] and y.features.shape == (len(sites), 8)
    assert y.maps is x.maps
    y.features.sum().backward()
    assert all(p.grad is not None for p in net.parameters())


def test_spconv_weight_layout_reverses_the_kernel_axes():
    w = torch.arange(2 * 3 * 4 * 5 * 6, dtype=torch.float32).reshape(2, 3, 4, 5, 6)
    ours = weight_from_spconv(w)
    assert ours.shape == (2, 5, 4, 3, 6)
    assert ours[1, 4, 2, 0, 3] == w[1, 0, 2, 4, 3]


@pytest.mark.parametrize("kind", ["subm", "strided", "inverse"])
def test_bucketed_offsets_match_the_per_offset_loop_forward_and_backward(kind):
    """The grouped path (offsets of similar pair count in one bmm, padded) against the
    per-offset loop, and its own gradcheck."""
    sites = torch.from_numpy(random_sites(60, seed=5))
    transposed = kind == "inverse"
    if kind == "subm":
        kernel, m = 3, kernel_map(sites, 2, SHAPE, kernel_size=3, subm=True)
    elif kind == "strided":
        kernel, m = 3, kernel_map(sites, 2, SHAPE, kernel_size=3, stride=2, padding=1)
    else:
        kernel, m = 2, kernel_map(sites, 2, SHAPE, kernel_size=2, stride=2)
    counts = (m.starts[1:] - m.starts[:-1]).tolist()
    assert len(set(c for c in counts if c)) > 2  # several groups, padding exercised
    n_in, n_out = len(sites), len(m.out_coords)
    if transposed:
        n_in, n_out = n_out, n_in
    g = torch.Generator().manual_seed(1)
    feats = torch.randn(n_in, 3, dtype=torch.float64, generator=g, requires_grad=True)
    w = torch.randn(4, kernel, kernel, kernel, 3, dtype=torch.float64, generator=g)
    w.requires_grad_(True)
    grads = {}
    for grouping in ("offset", "bucket"):
        y = sparse_conv(feats, w, m, n_out, transposed=transposed, grouping=grouping)
        (y * torch.arange(y.numel(), dtype=y.dtype).view_as(y)).sum().backward()
        grads[grouping] = (y.detach(), feats.grad.clone(), w.grad.clone())
        feats.grad, w.grad = None, None
    for a, b in zip(grads["offset"], grads["bucket"], strict=True):
        torch.testing.assert_close(a, b)
    small = torch.from_numpy(random_sites(20, seed=3))
    ms = kernel_map(small, 2, SHAPE, kernel_size=3, subm=True)
    f2 = torch.randn(len(small), 2, dtype=torch.float64, generator=g, requires_grad=True)
    w2 = torch.randn(3, 3, 3, 3, 2, dtype=torch.float64, generator=g, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda a, b: sparse_conv(a, b, ms, len(small), grouping="bucket"), (f2, w2)
    )


def test_sparse_conv_names_a_bad_grouping():
    sites = torch.from_numpy(random_sites(5))
    m = kernel_map(sites, 2, SHAPE, kernel_size=3, subm=True)
    with pytest.raises(ValueError, match="grouping"):
        sparse_conv(torch.zeros(5, 1), torch.zeros(1, 3, 3, 3, 1), m, 5, grouping="fast")
