"""nerf.losses: the reweighted loss and its gradient (eqs. 3, 8, 18), masks, regularisers.

The reweighted loss's gradient against the linearisation of eq. 8. With ψ(z) = log(z + ε)
(so ψ'(z) = 1/(z + ε), eq. 18, p = 1), the tonemapped loss (eq. 1) has gradient
2 (ψ(ŷ) - ψ(y)) ψ'(ŷ) and the reweighted loss (eq. 3) 2 ψ'(ŷ)² (ŷ - y); eq. 6 says they
agree to first order in r = (ŷ - y)/(ŷ + ε). Cases (relative gap |g̃ - g|/|g|, bound checked):

| case                              | ŷ      | y                | r       | gap bound      |
|-----------------------------------|--------|------------------|---------|----------------|
| bright, tiny residual             | 0.5    | 0.5005           | -1e-3   | 1e-3           |
| dark (ŷ ~ ε), tiny residual       | 1e-3   | 1.001e-3         | -5e-4   | 1e-3           |
| very dark (ŷ ≪ ε)                 | 1e-6   | 2e-6             | -1e-3   | 1e-3           |
| 1 % residual                      | 0.2    | 0.198            | 1e-2    | 1e-2           |
| large residual: no agreement      | 0.1    | 0.01             | 0.89    | gap > 0.3      |

Extreme inputs (value and gradient finite): targets far below zero (-1e3) and at 1e4 × the
mean, ε → 0 (1e-12 and 0) with ŷ → 0, powers p ∈ {0.5, 1, 2}.
"""

import math

import numpy as np
import pytest
import torch

from nerf.config import RGB_LOSSES
from nerf.losses import (
    bayer_one_hot,
    border_mask,
    distortion,
    exposure_weight,
    l2,
    masked_mean,
    noise_nll,
    reweighted_l1,
    reweighted_l2,
    rgb_loss,
    srgb_unclipped,
    training_mask,
    weight_variance,
)
from rawtool.raw.cfa import CFA_PATTERNS, bayer_mask, parse_cfa


def test_reweighted_l2_matches_its_formula_and_masks():
    torch.manual_seed(0)
    pred = torch.rand(100, 3)
    target = pred + 0.1 * torch.randn(100, 3)
    mask = (torch.rand(100, 3) > 0.5).float()
    for eps, p in ((1e-3, 1.0), (1e-2, 2.0), (0.5, 0.5)):
        expected = (((pred - target) / (pred + eps) ** p) ** 2 * mask).sum() / mask.sum()
        torch.testing.assert_close(reweighted_l2(pred, target, mask, eps, p), expected)
    torch.testing.assert_close(l2(pred, target, mask), ((pred - target) ** 2 * mask).sum() / mask.sum())
    assert float(masked_mean(torch.ones(3), torch.zeros(3))) == 0.0


def test_stop_gradient_in_the_weight():
    pred = torch.tensor([[0.3]], requires_grad=True)
    target = torch.tensor([[0.1]])
    reweighted_l2(pred, target, torch.ones(1, 1)).backward()
    # d/dŷ [(ŷ - y)/(sg(ŷ) + ε)]² = 2 (ŷ - y)/(ŷ + ε)²: the weight is not differentiated
    assert math.isclose(float(pred.grad), 2 * 0.2 / 0.301**2, rel_tol=1e-5)


LINEARISATION = [  # (ŷ, y, bound): bound < 0 means "must disagree by more than |bound|"
    (0.5, 0.5005, 1e-3),
    (1e-3, 1.001e-3, 1e-3),
    (1e-6, 2e-6, 1e-3),
    (0.2, 0.198, 1e-2),
    (0.1, 0.01, -0.3),
]


@pytest.mark.parametrize("pred, target, bound", LINEARISATION)
def test_gradient_is_the_linearised_tonemapped_gradient(pred, target, bound):
    eps = 1e-3
    y_hat = torch.tensor([[pred]], dtype=torch.float64, requires_grad=True)
    y = torch.tensor([[target]], dtype=torch.float64)
    reweighted_l2(y_hat, y, torch.ones(1, 1, dtype=torch.float64), eps, 1.0).backward()
    psi = lambda z: math.log(z + eps)  # noqa: E731
    tonemapped = 2 * (psi(pred) - psi(target)) / (pred + eps)
    gap = abs(float(y_hat.grad) - tonemapped) / abs(tonemapped)
    assert gap < bound if bound > 0 else gap > -bound


@pytest.mark.parametrize("eps", [1e-3, 1e-12, 0.0])
@pytest.mark.parametrize("power", [0.5, 1.0, 2.0])
def test_extreme_inputs_stay_finite(eps, power):
    mean = 0.05
    pred = torch.tensor([[0.0, 1e-30, mean], [mean, 1e4 * mean, 1e-8]], requires_grad=True)
    target = torch.tensor([[-1e3, 1e4 * mean, 0.0], [-1e3, mean, 1e4 * mean]])
    loss = reweighted_l2(pred, target, torch.ones(2, 3), eps, power)
    loss.backward()
    assert math.isfinite(float(loss.detach())) and bool(torch.isfinite(pred.grad).all())


@pytest.mark.parametrize("name", sorted(CFA_PATTERNS))
def test_bayer_one_hot_matches_the_cfa_module(name):
    rows, cols = torch.meshgrid(torch.arange(7), torch.arange(9), indexing="ij")
    got = bayer_one_hot(parse_cfa(name), rows.reshape(-1), cols.reshape(-1)).reshape(7, 9, 3)
    np.testing.assert_array_equal(got.numpy().astype(bool), bayer_mask(parse_cfa(name), 7, 9))


def test_border_and_saturation_masks():
    m = border_mask(10, 12, 4)
    assert m.sum() == 2 * 4 and bool(m[4:6, 4:8].all())
    assert bool(border_mask(10, 12, 0).all())
    saturated = torch.zeros(2, 10, 12, dtype=torch.bool)
    saturated[1, 5, 5] = True
    t = training_mask(10, 12, 4, saturated)
    assert t.shape == (2, 10, 12) and int(t[0].sum()) == 8 and int(t[1].sum()) == 7


def integrate_variance(w, t0, t1, steps=20000):
    """Eq. 15 by numeric integration of p_w = w_i/Δ_i on each interval (gaps allowed)."""
    lo, hi = float(t0.min()), float(t1.max())
    t = torch.linspace(lo, hi, steps + 1, dtype=torch.float64)
    mid = 0.5 * (t[1:] + t[:-1])
    dt = t[1] - t[0]
    inside = (mid[:, None] >= t0[None]) & (mid[:, None] < t1[None])
    density = (inside * (w / (t1 - t0))[None]).sum(-1)
    mean = (density * mid).sum() * dt
    return float((density * (mid - mean) ** 2).sum() * dt), float(mean)


def test_weight_variance_eq17_matches_numeric_integration_of_eq15():
    rng = np.random.default_rng(0)
    for _ in range(5):
        edges = np.sort(rng.uniform(0, 1, 13))
        t0, t1 = torch.tensor(edges[:-1:2]), torch.tensor(edges[1::2])  # disjoint intervals with gaps
        w = torch.tensor(rng.dirichlet(np.ones(6)) * rng.uniform(0.3, 1.0))
        expected, _ = integrate_variance(w, t0, t1)
        got = float(weight_variance(w[None], t0[None], t1[None], normalise=False)[0])
        assert math.isclose(got, expected, rel_tol=1e-3, abs_tol=1e-7)
        expected_normalised, _ = integrate_variance(w / w.sum(), t0, t1)
        assert math.isclose(
            float(weight_variance(w[None], t0[None], t1[None])[0]), expected_normalised, rel_tol=1e-3, abs_tol=1e-7
        )


def test_weight_variance_of_a_single_interval_is_uniform_variance():
    t0, t1 = torch.tensor([[0.2]]), torch.tensor([[0.5]])
    torch.testing.assert_close(weight_variance(torch.ones(1, 1), t0, t1), torch.tensor([0.3**2 / 12]))


def test_distortion_matches_the_quadratic_form():
    rng = np.random.default_rng(1)
    edges = torch.tensor(np.sort(rng.uniform(0, 1, (8, 33)), -1))
    t0, t1 = edges[:, :-1], edges[:, 1:]
    w = torch.tensor(rng.dirichlet(np.ones(32), 8))
    mid = 0.5 * (t0 + t1)
    brute = (w[:, :, None] * w[:, None, :] * (mid[:, :, None] - mid[:, None, :]).abs()).sum((1, 2))
    brute = brute + (w * w * (t1 - t0)).sum(-1) / 3
    torch.testing.assert_close(distortion(w, t0, t1), brute)


def test_regularisers_are_finite_for_empty_and_opaque_rays():
    t0 = torch.linspace(0, 1, 17)[:-1].expand(3, 16)
    t1 = t0 + 1 / 16
    w = torch.zeros(3, 16, requires_grad=True)
    for fn in (weight_variance, distortion):
        out = fn(w, t0, t1).sum()
        out.backward()
        assert math.isfinite(float(out.detach())) and bool(torch.isfinite(w.grad).all())


# -- §3.3's alternative losses against their formulas, written out in numpy (float64) --------


def _case(seed=1, n=64):
    g = np.random.default_rng(seed)
    pred = g.uniform(1e-4, 0.8, (n, 3))
    target = pred + g.normal(0, 0.05, (n, 3))  # noisy: some targets below zero
    mask = (g.random((n, 3)) < 0.4).astype(np.float64)
    return pred, target, mask


def _t(x):
    return torch.tensor(x, dtype=torch.float32)


def _srgb(z):
    return np.where(z <= 0.0031308, 12.92 * z, 1.055 * np.maximum(z, 0.0031308) ** (1 / 2.4) - 0.055)


FORMULAS = {
    "reweighted_l1": lambda p, y, e, q, s, r: np.abs(p - y) / (p + e) ** q,
    "l2": lambda p, y, e, q, s, r: (p - y) ** 2,
    "l1": lambda p, y, e, q, s, r: np.abs(p - y),
    "log_l2": lambda p, y, e, q, s, r: (np.log(p + e) - np.log(np.maximum(y + e, 1e-8))) ** 2,
    "srgb_l2": lambda p, y, e, q, s, r: (_srgb(p) - _srgb(y)) ** 2,
    "nll": lambda p, y, e, q, s, r: 0.5 * ((p - y) ** 2 / (s * p + r) + np.log(s * p + r)),
    "reweighted_l2": lambda p, y, e, q, s, r: ((p - y) / (p + e) ** q) ** 2,
}


@pytest.mark.parametrize("name", RGB_LOSSES)
@pytest.mark.parametrize(("epsilon", "power"), [(1e-3, 1.0), (1e-2, 0.5), (1e-4, 2.0)])
def test_loss_variants_match_their_formulas(name, epsilon, power):
    pred, target, mask = _case()
    shot, read = 2e-4, 3e-6
    want = (FORMULAS[name](pred, target, epsilon, power, shot, read) * mask).sum() / mask.sum()
    fn = rgb_loss(name, epsilon, power, (shot, read))
    got = float(fn(_t(pred), _t(target), _t(mask)))
    assert got == pytest.approx(want, rel=2e-4)


def test_nll_gradient_is_the_likelihoods():
    # d/dŷ of ½[(ŷ - y)²/σ² + log σ²] with σ² = s ŷ + r, against its derivative by hand.
    pred, target, mask = _case(2, 16)
    shot, read = 1e-3, 1e-5
    x = _t(pred).requires_grad_()
    noise_nll(x, _t(target), _t(mask), shot, read).backward()
    var = shot * pred + read
    d = ((pred - target) / var - 0.5 * shot * (pred - target) ** 2 / var**2 + 0.5 * shot / var) * mask / mask.sum()
    np.testing.assert_allclose(x.grad.numpy(), d, rtol=2e-3, atol=1e-6)


def test_reweighted_l1_gradient_is_stopped_in_the_weight():
    pred, target, mask = _case(3, 16)
    x = _t(pred).requires_grad_()
    reweighted_l1(x, _t(target), _t(mask), 1e-3, 1.0).backward()
    want = np.sign(pred - target) / (pred + 1e-3) * mask / mask.sum()
    np.testing.assert_allclose(x.grad.numpy(), want, rtol=1e-4, atol=1e-7)


def test_srgb_unclipped_extends_the_curve_both_ways():
    z = torch.tensor([-0.5, -1e-3, 0.0, 0.0031308, 0.5, 1.0, 4.0])
    out = srgb_unclipped(z)
    np.testing.assert_allclose(out[:3].numpy(), 12.92 * z[:3].numpy(), rtol=1e-6)  # linear below zero
    assert float(out[5]) == pytest.approx(1.0, abs=1e-6)
    assert float(out[6]) == pytest.approx(1.055 * 4 ** (1 / 2.4) - 0.055, rel=1e-6)  # beyond 1: not clipped
    assert torch.all(out[1:] > out[:-1])  # monotone, continuous at the knee
    assert float(out[3]) == pytest.approx(12.92 * 0.0031308, rel=1e-4)


@pytest.mark.parametrize("name", RGB_LOSSES)
def test_loss_variants_stay_finite_at_extremes(name):
    pred = torch.tensor([[1e-9, 1e4, 0.5]], requires_grad=True)
    target = torch.tensor([[-1e3, 1e4, -0.2]])
    loss = rgb_loss(name, 1e-3, 1.0, (1e-3, 0.0))(pred, target, torch.ones(1, 3))
    loss.backward()
    assert math.isfinite(float(loss.detach())) and bool(torch.isfinite(pred.grad).all())


def test_nll_needs_a_noise_model_and_names_are_checked():
    with pytest.raises(ValueError, match="shot, read"):
        rgb_loss("nll")
    with pytest.raises(ValueError, match="unknown loss"):
        rgb_loss("huber")


def test_exposure_weight_is_the_precision_ratio():
    # r²·σ²(x)/σ²(r·x) with x = ŷ/r, σ²(z) = shot·z + read, against the closed form used.
    rng = np.random.default_rng(5)
    pred, ratio = rng.uniform(0, 0.5, (64, 3)), rng.choice([1.0, 0.5, 0.25, 1 / 16], 64)
    shot, read = 2e-3, 4e-5
    x = pred / ratio[:, None]
    want = ratio[:, None] ** 2 * (shot * x + read) / (shot * pred + read)
    got = exposure_weight(_t(pred), _t(ratio), shot, read)
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-5)
    assert torch.all(got[ratio == 1.0] == 1.0)
    # Shot-limited frames weigh r, read-limited ones r².
    np.testing.assert_allclose(exposure_weight(_t(pred), _t(ratio), shot, 0.0).numpy()[:, 0], ratio, rtol=1e-5)
    np.testing.assert_allclose(exposure_weight(_t(pred), _t(ratio), 0.0, read).numpy()[:, 0], ratio**2, rtol=1e-5)
    # Finite at the extremes: no noise at all, negative and huge predictions, a tiny ratio.
    extreme = exposure_weight(torch.tensor([[0.0, -1.0, 1e6]]), torch.tensor([1e-6]), 0.0, 0.0)
    assert bool(torch.isfinite(extreme).all()) and bool((extreme >= 0).all())


def test_exposure_weighted_estimate_reaches_the_inverse_variance_bound():
    # Frames at the longest shutter (r = 1) and at 1/4 of it (1/30 and 1/120 s), mostly read noise:
    # the minimiser of Σ c_i ((r_i·x̂ - y_i) / (r_i·x))² is Σ c_i (y_i / r_i) / Σ c_i; its variance
    # must reach the inverse-variance bound 1/Σ(1/var_i), where weighting every frame alike is ~4× worse.
    rng = np.random.default_rng(6)
    x, shot, read, trials = 0.05, 1e-3, 4e-4, 20000
    ratio = np.array([1.0] * 4 + [0.25] * 4)
    var_ref = (shot * ratio * x + read) / ratio**2  # variance of y/r
    y_ref = x + rng.standard_normal((trials, len(ratio))) * np.sqrt(var_ref)
    c = exposure_weight(torch.full((len(ratio), 3), 0.0) + _t(ratio * x)[:, None], _t(ratio), shot, read)[:, 0]
    c = c.double().numpy()
    weighted = (y_ref * c).sum(1) / c.sum()
    bound = 1 / (1 / var_ref).sum()
    assert weighted.var() == pytest.approx(bound, rel=0.05)
    assert y_ref.mean(1).var() > 3.5 * bound
