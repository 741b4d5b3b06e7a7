"""coocc.ops.lovasz_weights: both engines against the definition, ties included."""

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from coocc.ops import InvalidArgumentError, lovasz_weights


def definition(errors: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Per class: a stable descending sort, then the steps of the Jaccard loss."""
    out = np.zeros_like(errors, dtype=np.float64)
    for c, row in enumerate(errors):
        order = np.argsort(-row.astype(np.float64), kind="stable")
        fg = (labels[order] == c).astype(np.float64)
        gts, seen = fg.sum(), np.cumsum(fg)
        k = np.arange(1, len(row) + 1)
        jaccard = 1 - (gts - seen) / (gts + k - seen)
        out[c, order] = np.diff(jaccard, prepend=0.0)
    return out


@given(
    st.integers(1, 5),
    st.integers(0, 120),
    st.integers(0, 2**31 - 1),
    st.sampled_from(["native", "torch"]),
)
def test_weights_equal_the_definition(classes, n, seed, engine):
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, classes, n)
    errors = (rng.integers(0, 6, (classes, n)) / 5).astype(np.float32)  # many ties
    got = lovasz_weights(errors, labels, engine=engine)
    np.testing.assert_allclose(got, definition(errors, labels), atol=1e-6)


def test_engines_agree_on_tensors_of_a_training_size():
    g = torch.Generator().manual_seed(0)
    labels = torch.randint(0, 17, (50_000,), generator=g)
    p = torch.rand(17, 50_000, generator=g)
    fg = (labels[None] == torch.arange(17)[:, None]).float()
    errors = (fg - p).abs()
    native = lovasz_weights(errors, labels, engine="native")
    assert isinstance(native, torch.Tensor)
    torch.testing.assert_close(native, lovasz_weights(errors, labels, engine="torch"))
    # Σ e·g per class is the Lovasz loss, in [0, 1].
    per_class = (errors * native).sum(1)
    assert bool(((per_class >= 0) & (per_class <= 1)).all())


def test_bad_input_is_one_clear_error():
    errors = np.zeros((3, 4), np.float32)
    with pytest.raises(InvalidArgumentError, match=r"'labels'.*\[0, 3\)"):
        lovasz_weights(errors, np.array([0, 1, 3, 0]))
    with pytest.raises(InvalidArgumentError, match="'labels'"):
        lovasz_weights(errors, np.array([0, 1, 2]))
    with pytest.raises(InvalidArgumentError, match=r"'errors'.*NaN"):
        lovasz_weights(np.full((3, 4), np.nan, np.float32), np.zeros(4, np.int64))
    with pytest.raises(TypeError, match="'errors'"):
        lovasz_weights(errors.astype(np.float64), np.zeros(4, np.int64))
