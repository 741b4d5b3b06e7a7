"""Row-wise descending argsort against a naive stable sort, on both engines."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from coocc.ops import argsort_descending


def naive(values: np.ndarray) -> np.ndarray:
    out = np.empty(values.shape, np.int64)
    for r, row in enumerate(values):
        idx = list(range(len(row)))
        idx.sort(key=lambda i: -float(row[i]))  # list.sort is stable; -0.0 == 0.0
        out[r] = idx
    return out


finite = st.floats(-1e6, 1e6, allow_nan=False, width=32) | st.sampled_from([0.0, -0.0, 1.0])


@settings(max_examples=60, deadline=None)
@given(arrays(np.float32, st.tuples(st.integers(1, 4), st.integers(0, 300)), elements=finite))
def test_matches_a_stable_descending_sort(values):
    want = naive(values)
    np.testing.assert_array_equal(argsort_descending(values), want)
    np.testing.assert_array_equal(argsort_descending(values, engine="torch"), want)


def test_large_rows_with_many_ties_and_tensors():
    rng = np.random.default_rng(0)
    values = np.round(rng.random((3, 200_000)), 3).astype(np.float32)  # ~1000 distinct values
    got = argsort_descending(torch.from_numpy(values))
    assert isinstance(got, torch.Tensor) and got.dtype == torch.int64
    want = np.argsort(-values, axis=1, kind="stable")
    np.testing.assert_array_equal(got.numpy(), want)


@pytest.mark.parametrize(
    ("values", "error", "match"),
    [
        (np.array([[1.0, np.nan]], np.float32), ValueError, "values.*finite"),
        (np.zeros((2, 3), np.float64), TypeError, "values.*float32"),
        (np.zeros(3, np.float32), ValueError, "values"),
    ],
)
def test_bad_input_names_the_argument(values, error, match):
    with pytest.raises(error, match=match):
        argsort_descending(values)
