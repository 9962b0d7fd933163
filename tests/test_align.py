"""Affine alignment (eqs. 29-30) and metrics against direct formulas."""

import numpy as np
import pytest

from rawtool.raw.align import affine_align, affine_align_bayer, affine_fit, psnr, ssim


def test_affine_alignment_recovers_known_gain_and_offset_exactly():
    rng = np.random.default_rng(0)
    x = rng.random((20, 30, 3)).astype(np.float32)
    gains, offsets = np.array([0.89, 0.93, 0.75]), np.array([0.01, -0.02, 0.003])
    y = x * gains + offsets
    for c in range(3):
        a, b = affine_fit(x[..., c], y[..., c])
        assert a == pytest.approx(gains[c], rel=1e-5) and b == pytest.approx(offsets[c], abs=1e-6)
    np.testing.assert_allclose(affine_align(y, x), x, atol=1e-5)


def test_affine_fit_is_least_squares():
    rng = np.random.default_rng(1)
    x, y = rng.random(500), rng.random(500)
    a, b = affine_fit(x, y)
    ref = np.polyfit(x, y, 1)
    assert a == pytest.approx(ref[0]) and b == pytest.approx(ref[1])


def test_bayer_alignment_is_per_cfa_plane():
    rng = np.random.default_rng(2)
    x = rng.random((8, 10)).astype(np.float32)
    gain = np.array([[2.0, 0.5], [0.7, 1.5]])
    y = x * np.tile(gain, (4, 5)) + 0.1
    np.testing.assert_allclose(affine_align_bayer(y, x), x, atol=1e-5)


def test_perfect_and_degenerate_images():
    x = np.full((4, 4, 3), 0.5, np.float32)
    assert psnr(x, x) == float("inf")
    assert np.isfinite(affine_align(x + 0.1, x)).all()  # constant truth: offset only
    np.testing.assert_allclose(affine_align(x + 0.1, x), x, atol=1e-6)
    rng = np.random.default_rng(3)
    t = rng.random((16, 16, 3)).astype(np.float32)
    flat = np.full_like(t, 0.3)
    assert np.isfinite(affine_align(flat, t)).all()  # no signal: mean match, no division by 0
    assert ssim(t, t) == pytest.approx(1.0)


def test_psnr_formula_and_mask():
    x = np.zeros((10, 10, 3))
    y = x.copy()
    y[:5] = 0.1
    assert psnr(x, y) == pytest.approx(-10 * np.log10(0.005))
    mask = np.zeros((10, 10), bool)
    mask[5:] = True
    assert psnr(x, y, mask) == float("inf")
    assert psnr(x, y, ~mask) == pytest.approx(20.0)


def test_bayer_alignment_recovers_a_gain_and_offset_per_rggb_plane():
    from rawtool.raw.align import align_raw

    rng = np.random.default_rng(4)
    truth = rng.random((16, 20)).astype(np.float32)
    pred = truth.copy()
    for (py, px), (a, b) in zip([(0, 0), (0, 1), (1, 0), (1, 1)], [(2.0, 0.1), (0.5, -0.2), (1.5, 0.05), (3.0, 0.3)]):
        pred[py::2, px::2] = a * truth[py::2, px::2] + b
    np.testing.assert_allclose(align_raw(pred, truth), truth, atol=1e-5)
    # a camera-RGB prediction against a mosaic truth is mosaicked first
    rgb = np.stack([truth * 2 + 0.1] * 3, -1)
    np.testing.assert_allclose(align_raw(rgb, truth, pattern=[[0, 1], [1, 2]]), truth, atol=1e-5)


def test_perfect_prediction_aligns_exactly_and_scores_infinite_psnr():
    from rawtool.raw.align import align_raw, raw_to_display, truth_white

    rng = np.random.default_rng(5)
    truth = rng.random((12, 10, 3)).astype(np.float32)
    assert np.array_equal(align_raw(truth, truth), truth)
    m = np.eye(3, dtype=np.float32)
    white = truth_white(truth, m)
    assert psnr(raw_to_display(align_raw(truth, truth), m, white), raw_to_display(truth, m, white)) == float("inf")


def test_masked_ssim_is_the_map_mean_over_the_mask():
    rng = np.random.default_rng(6)
    x = rng.random((32, 32, 3))
    y = x.copy()
    y[:, 16:] = rng.random((32, 16, 3))
    left = np.zeros((32, 32), bool)
    left[:, :8] = True
    assert ssim(x, y, left) == pytest.approx(1.0, abs=1e-6)
    assert ssim(x, y) < 0.9
