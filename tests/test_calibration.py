"""rawtool.raw.calibration: eq. 28 per Bayer channel on planted miscalibrations and black offsets."""

import numpy as np
import pytest

from rawtool.raw.calibration import bayer_means, brightness_ratio, position_names
from rawtool.raw.cfa import parse_cfa

BLACK = 528


def sweep(gains, times, level=900.0, noise=0.0, seed=0, size=64):
    """A tripod sweep: one flat-per-channel scene (RGGB), each frame at its shutter with its
    per-channel gain (R, G, B), black level added, optionally Gaussian noise, quantised."""
    rng = np.random.default_rng(seed)
    pattern = parse_cfa("RGGB")
    base = np.array([0.6, 1.0, 0.45])[pattern]  # per-position brightness
    tile = np.tile(base, (size // 2, size // 2))
    frames = []
    for g, t in zip(gains, times):
        gain = np.asarray(g)[pattern]
        x = level * tile * np.tile(gain, (size // 2, size // 2)) * t / max(times)
        frames.append(np.round(x + BLACK + noise * rng.standard_normal(x.shape)))
    return frames


def test_position_names_follow_the_pattern():
    assert position_names(parse_cfa("RGGB")) == ["R", "G1", "G2", "B"]
    assert position_names(parse_cfa("GBRG")) == ["G1", "B", "R", "G2"]


def test_eq28_recovers_a_planted_miscalibration():
    times = np.array([1 / 30, 1 / 120, 1 / 480])
    planted = [(1, 1, 1), (0.95, 0.97, 0.9), (0.89, 0.93, 0.75)]
    frames = sweep(planted, times, level=3000.0, noise=2.0)
    ratio = brightness_ratio(np.stack([bayer_means(f, BLACK) for f in frames]), times)
    want = np.array([[g[0], g[1], g[1], g[2]] for g in planted])
    np.testing.assert_allclose(ratio, want, atol=4e-3)  # quantisation + noise at the fastest (~6 DN signal)


def test_eq28_with_a_wrong_black_level_matches_its_formula():
    """With black b + k, each mean shifts by -k: ratio = ((m_t - k)/t) · t_max / (m_max - k)."""
    times = np.array([1 / 30, 1 / 60, 1 / 240])
    frames = sweep([(1, 1, 1)] * 3, times, level=2000.0)
    true = np.stack([bayer_means(f, BLACK) for f in frames])
    for k in (-4, 4):
        got = brightness_ratio(np.stack([bayer_means(f, BLACK + k) for f in frames]), times)
        want = (true - k) / times[:, None] * times.max() / (true[0] - k)
        np.testing.assert_allclose(got, want, rtol=1e-12)
        # a calibrated sensor reads 1 only at its true black: +k bends the fast end down, -k up
        assert np.all(np.sign(got[-1] - 1) == -np.sign(k))
    np.testing.assert_allclose(brightness_ratio(true, times), 1, atol=5e-3)  # rounding to whole DN


def test_longest_shutter_frames_are_averaged_for_the_reference():
    means = np.array([[10.0, 20.0], [12.0, 22.0], [3.0, 5.0]])
    times = np.array([1.0, 1.0, 0.25])
    r = brightness_ratio(means, times)
    assert r[2] == pytest.approx([3 / 0.25 / 11, 5 / 0.25 / 21])
