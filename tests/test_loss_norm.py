"""normalise_terms (the authors' loss_norm): values 1, gradients grad(t) / t."""

import pytest
import torch

from coocc.losses import normalise_terms


def terms_of(x):
    """Three terms of very different scales, each a different function of x."""
    return {
        "small": (x**2).sum() * 1e-3,
        "large": torch.exp(x).sum() * 50.0,
        "mixed": (x[0] * x[1] - x[2]).abs() + 0.1,
    }


def test_values_are_one_and_keys_kept():
    x = torch.tensor([0.3, -1.2, 2.0], dtype=torch.float64, requires_grad=True)
    raw = terms_of(x)
    out = normalise_terms(raw)
    assert list(out) == ["small", "large", "mixed"]
    for k, v in out.items():
        t = float(raw[k].detach())
        assert v.shape == () and float(v.detach()) == pytest.approx(t / (t + 1e-9), rel=1e-15)
        assert float(v.detach()) == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("name", ["small", "large", "mixed"])
def test_gradient_is_the_raw_gradient_over_the_value(name):
    x = torch.tensor([0.3, -1.2, 2.0], dtype=torch.float64, requires_grad=True)
    raw = terms_of(x)[name]
    (raw_grad,) = torch.autograd.grad(raw, x)
    (norm_grad,) = torch.autograd.grad(normalise_terms(terms_of(x))[name], x)
    torch.testing.assert_close(norm_grad, raw_grad / (raw.detach() + 1e-9), rtol=1e-12, atol=0)
    assert not torch.allclose(norm_grad, raw_grad)  # the scaling did something


def test_sum_of_normalised_terms_weights_each_term_equally():
    """d/dx Σ t_i / t_i = Σ grad(t_i) / t_i: a term ×1000 larger no longer dominates."""
    x = torch.tensor([0.3, -1.2, 2.0], dtype=torch.float64, requires_grad=True)
    total = sum(normalise_terms(terms_of(x)).values())
    (got,) = torch.autograd.grad(total, x)
    expected = torch.zeros_like(x)
    for t in terms_of(x).values():
        (g,) = torch.autograd.grad(t, x)
        expected += g / (t.detach() + 1e-9)
    torch.testing.assert_close(got, expected, rtol=1e-12, atol=0)


def test_the_model_sums_the_normalised_terms_and_returns_the_raw_ones():
    """``loss.normalise``: the total is one per occupancy / depth term plus the rendering
    terms, while each returned term is its value without it (what a log should show)."""
    from benchmarks.batches import random_batch

    from coocc.config import load_config
    from coocc.models.coocc import CoOcc
    from tests.test_training import FAST

    plain_cfg = load_config("tiny-synth", FAST)
    norm_cfg = load_config("tiny-synth", [*FAST, "loss.normalise=true"])
    batch = random_batch(plain_cfg, 1, (48, 80), n_points=600, seed=2)
    torch.manual_seed(0)
    plain = CoOcc(plain_cfg)
    norm = CoOcc(norm_cfg)
    norm.load_state_dict(plain.state_dict())
    with torch.no_grad():
        torch.manual_seed(1)
        raw = plain.loss(plain(batch), batch)
        torch.manual_seed(1)
        out = norm.loss(norm(batch), batch)
    assert out.keys() == raw.keys()
    rendering = [k for k in out if k.startswith("loss_render")]
    normalised = [k for k in out if k.startswith("loss_") and k not in rendering]
    assert rendering and len(normalised) >= 4  # ce, lovasz, coarse, depth_net at least
    for k in normalised + rendering:
        assert float(out[k]) == pytest.approx(float(raw[k]), rel=1e-5), k
    expected = len(normalised) + sum(float(out[k]) for k in rendering)
    assert float(out["loss"]) == pytest.approx(expected, rel=1e-5)
    assert float(raw["loss"]) == pytest.approx(sum(float(raw[k]) for k in raw if k != "loss"))
