"""CFA patterns, Bayer masks, bilinear demosaic against explicit neighbour averages, binning."""

import numpy as np
import pytest
from conftest import needs_compiler
from hypothesis import given, settings
from hypothesis import strategies as st

from rawtool.raw.cfa import (
    CFA_PATTERNS,
    bayer_mask,
    bin_bayer,
    cfa_name,
    demosaic_bilinear,
    demosaic_bilinear_array,
    mosaic,
    parse_cfa,
)
from rawtool.raw.kernels import library, native_kernels
from rawtool.raw.levels import normalise


def reference_demosaic(x, pattern):
    """Textbook bilinear demosaic, pixel by pixel: keep the measured value; otherwise average
    the in-bounds 4-connected neighbours of that colour, or the diagonal ones if none."""
    h, w = x.shape
    chan = lambda y, x_: pattern[y % 2][x_ % 2]  # noqa: E731
    out = np.zeros((h, w, 3))
    for y in range(h):
        for i in range(w):
            for c in range(3):
                if chan(y, i) == c:
                    out[y, i, c] = x[y, i]
                    continue
                for ring in ([(-1, 0), (1, 0), (0, -1), (0, 1)], [(-1, -1), (-1, 1), (1, -1), (1, 1)]):
                    # which offsets carry colour c is a property of the pattern, not of the border
                    offs = [(dy, dx) for dy, dx in ring if chan(y + dy, i + dx) == c]
                    if offs:
                        vals = [x[y + dy, i + dx] for dy, dx in offs if 0 <= y + dy < h and 0 <= i + dx < w]
                        out[y, i, c] = np.mean(vals)
                        break
    return out


@pytest.fixture(params=["native", "torch"])
def kernels(request):
    """Run a test through the C kernel and through the torch path."""
    if request.param == "native":
        needs_compiler()
    with native_kernels(request.param == "native"):
        assert (library() is not None) == (request.param == "native")
        yield request.param


@pytest.mark.parametrize("name", sorted(CFA_PATTERNS))
@pytest.mark.parametrize("shape", [(6, 8), (7, 9), (2, 2), (5, 4), (3, 2), (37, 70)])
def test_demosaic_matches_neighbour_averages(name, shape, kernels):
    rng = np.random.default_rng(1)
    x = rng.normal(size=shape).astype(np.float32)
    pattern = parse_cfa(name)
    got = demosaic_bilinear(x, pattern).numpy()
    np.testing.assert_allclose(got, reference_demosaic(x, pattern), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("layout", ["contiguous", "cropped", "float64"])
def test_native_demosaic_equals_torch_with_levels_and_matrix(layout):
    needs_compiler()
    rng = np.random.default_rng(5)
    dn = rng.integers(0, 4096, (35, 53)).astype(np.uint16)
    # rawpy's raw_image_visible is a crop of the full sensor: rows are strided
    dn = {"contiguous": dn[:33, :50].copy(), "cropped": dn[1:34, 2:52], "float64": dn[:33, :50].astype(np.float64)}[
        layout
    ]
    black = np.array([[500.0, 510.0], [520.0, 530.0]])
    m = rng.normal(size=(3, 3))
    for name in CFA_PATTERNS:
        fast = demosaic_bilinear(dn, parse_cfa(name), m, (black, 4095)).numpy()
        with native_kernels(False):
            slow = demosaic_bilinear(dn, parse_cfa(name), m, (black, 4095)).numpy()
        scale = np.abs(m).sum(1) * np.abs(slow).max()  # float32 rounding of the matrix product
        assert np.all(np.abs(fast - slow) <= 1e-6 * scale)


def test_demosaic_fused_matrix_equals_matrix_after(kernels):
    rng = np.random.default_rng(2)
    x = rng.random((10, 12)).astype(np.float32)
    m = rng.normal(size=(3, 3))
    plain = demosaic_bilinear(x, parse_cfa("GRBG")).numpy()
    fused = demosaic_bilinear(x, parse_cfa("GRBG"), m).numpy()
    np.testing.assert_allclose(fused, plain @ m.T, rtol=1e-5, atol=1e-5)


def test_fused_levels_equal_normalising_first(kernels):
    rng = np.random.default_rng(4)
    dn = rng.integers(0, 4096, (9, 12)).astype(np.uint16)
    black = np.array([[500.0, 510.0], [520.0, 530.0]])
    expected = demosaic_bilinear(normalise(dn, black, 4095), parse_cfa("GBRG")).numpy()
    got = demosaic_bilinear(dn, parse_cfa("GBRG"), levels=(black, 4095)).numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("dtype", [np.uint16, np.float32, np.float64])
def test_numpy_demosaic_equals_the_tensor_one(dtype, kernels):
    import torch

    rng = np.random.default_rng(6)
    dn = rng.integers(0, 4096, (15, 22)).astype(dtype)[1:, 1:]  # strided rows, odd size
    black, m = np.array([[500.0, 510.0], [520.0, 530.0]]), rng.normal(size=(3, 3))
    for args in [(parse_cfa("GBRG"),), (parse_cfa("RGGB"), m, (black, 4095))]:
        got = demosaic_bilinear_array(dn, *args)
        assert isinstance(got, np.ndarray) and got.dtype == np.float32 and got.shape == dn.shape + (3,)
        expected = demosaic_bilinear(dn, *args)
        assert isinstance(expected, torch.Tensor)
        assert np.array_equal(got, expected.numpy())
        assert np.array_equal(demosaic_bilinear_array(torch.from_numpy(np.ascontiguousarray(dn)), *args), got)


def test_demosaic_of_mosaic_of_constant_colour_is_exact():
    rgb = np.broadcast_to(np.array([0.2, 0.5, 0.9], np.float32), (9, 11, 3))
    for name in CFA_PATTERNS:
        x = mosaic(rgb, parse_cfa(name))
        np.testing.assert_allclose(demosaic_bilinear(x, parse_cfa(name)).numpy(), rgb, rtol=1e-6)


def test_pattern_names_round_trip_and_mask_is_one_hot():
    for name in CFA_PATTERNS:
        p = parse_cfa(name)
        assert cfa_name(p) == name
        m = bayer_mask(p, 5, 7)
        assert m.shape == (5, 7, 3) and (m.sum(-1) == 1).all()
        assert m[..., 1].sum() in (17, 18)  # half the pixels are green
        assert m[0, 0, p[0, 0]] and m[1, 1, p[1, 1]] and m[4, 6, p[0, 0]]
    with pytest.raises(ValueError):
        parse_cfa("RGBX")


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 6), st.integers(1, 6), st.integers(1, 4))
def test_binning_averages_same_colour_pixels(hb, wb, f):
    rng = np.random.default_rng(hb * 7 + wb)
    x = rng.random((2 * f * hb + 1, 2 * f * wb + 2 * f - 1)).astype(np.float32)  # less than a block: dropped
    sat = rng.random(x.shape) > 0.9
    binned, bsat = bin_bayer(x, f, sat)
    assert binned.shape == (2 * hb, 2 * wb)
    for y in range(2 * hb):
        for i in range(2 * wb):
            by, bx, py, px = y // 2, i // 2, y % 2, i % 2
            ys = [2 * f * by + py + 2 * k for k in range(f)]
            xs = [2 * f * bx + px + 2 * k for k in range(f)]
            assert binned[y, i] == pytest.approx(np.mean([x[a, b] for a in ys for b in xs]), rel=1e-6)
            assert bsat[y, i] == any(sat[a, b] for a in ys for b in xs)
