"""Tonemapping: sRGB curve vs colour-science, exact percentile vs numpy, HDR curves, quantising;
numpy arrays in and out, and a DNG → PNG tonemap (and an ingest) that never imports torch."""

import os
import subprocess
import sys

import colour
import numpy as np
import pytest
import torch
from conftest import make_scene, needs_compiler
from hypothesis import given, settings
from hypothesis import strategies as st

from rawtool.io.images import read_image
from rawtool.raw.kernels import native_kernels
from rawtool.raw.tonemap import (
    exposure_white,
    linear_rgb,
    linear_rgb_array,
    log_curve,
    percentile,
    reinhard,
    srgb_encode,
    tonemap,
)


def test_srgb_matches_colour_science():
    z = np.concatenate([np.linspace(0, 0.01, 1001), np.linspace(0.01, 1, 10001)]).astype(np.float32)
    ours = srgb_encode(torch.from_numpy(z)).numpy()
    np.testing.assert_allclose(ours, colour.cctf_encoding(z.astype(np.float64), "sRGB"), atol=2e-7, rtol=1e-6)


def test_srgb_of_numpy_arrays_is_numpy_and_equals_the_tensor_one():
    z = np.linspace(-0.1, 1.2, 20001, dtype=np.float32)
    for dtype in (np.float32, np.float64):
        ours = srgb_encode(z.astype(dtype))
        assert isinstance(ours, np.ndarray) and ours.dtype == dtype
        np.testing.assert_allclose(ours, srgb_encode(torch.from_numpy(z.astype(dtype))).numpy(), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(
        srgb_encode(z[z >= 0]), colour.cctf_encoding(z[z >= 0].astype(np.float64), "sRGB"), atol=2e-7, rtol=1e-6
    )


def test_srgb_branches_meet_at_the_threshold():
    t = torch.tensor([0.0031308 * (1 - 1e-6), 0.0031308 * (1 + 1e-6)])
    lo, hi = srgb_encode(t).tolist()
    assert abs(lo - hi) < 1e-6


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 2_000_000), st.floats(0, 100), st.integers(0, 10))
def test_percentile_is_numpy_exact(n, p, seed):
    rng = np.random.default_rng(seed)
    z = (rng.standard_normal(n) * rng.random() * 5).astype(np.float32)
    if seed % 3 == 0:
        z = np.round(z, 1)  # many ties
    assert percentile(torch.from_numpy(z), p) == pytest.approx(float(np.percentile(z, p)), rel=1e-6, abs=1e-6)


@pytest.mark.parametrize("native", [True, False])
def test_percentile_exact_on_a_large_structured_image(native):
    if native:
        needs_compiler()
    # Striped content aliases with the strided sample; the result must still be exact.
    z = np.tile(np.arange(4096, dtype=np.float32) % 7, (1200, 1))
    with native_kernels(native):
        assert percentile(torch.from_numpy(z), 97) == pytest.approx(float(np.percentile(z, 97)))
        z = np.random.default_rng(0).lognormal(size=(1100, 1000, 4)).astype(np.float32)
        for p in (0, 3, 50, 97, 99.9, 100):
            assert percentile(torch.from_numpy(z), p) == pytest.approx(float(np.percentile(z, p)), rel=1e-6)
        planar = torch.from_numpy(z).permute(2, 0, 1)  # any storage order: the same values
        assert percentile(planar, 97) == pytest.approx(float(np.percentile(z, 97)), rel=1e-6)
        z[7, 9, 1] = np.nan  # numpy's answer: NaN
        assert np.isnan(percentile(torch.from_numpy(z), 97))


def test_tonemap_srgb_is_steps_7_to_9():
    rng = np.random.default_rng(0)
    rgb = (rng.random((20, 30, 3)) * 3 - 0.2).astype(np.float32)
    out, white = tonemap(torch.from_numpy(rgb))
    ref = colour.cctf_encoding(np.clip(rgb / np.percentile(rgb, 97), 0, 1).astype(np.float64), "sRGB")
    assert white == pytest.approx(np.percentile(rgb, 97))
    np.testing.assert_allclose(out.numpy(), ref, atol=1e-6)
    out2, white2 = tonemap(torch.from_numpy(rgb), exposure=2.0, ev=1.0)
    assert white2 == 2.0
    np.testing.assert_allclose(out2.numpy(), colour.cctf_encoding(np.clip(rgb, 0, 1), "sRGB"), atol=1e-6)


@pytest.mark.parametrize("native", [True, False])
def test_numpy_and_tensor_inputs_give_the_same_images(native):
    if native:
        needs_compiler()
    rng = np.random.default_rng(7)
    rgb = (rng.random((33, 17, 3)) * 2 - 0.1).astype(np.float32)
    with native_kernels(native):
        for bits in (8, 16):
            a, wa = tonemap(rgb, bits=bits)
            b, wb = tonemap(torch.from_numpy(rgb), bits=bits)
            assert isinstance(a, np.ndarray) and wa == wb and np.array_equal(a, b)
        planar = np.moveaxis(np.ascontiguousarray(np.moveaxis(rgb, -1, 0)), 0, -1)  # channels-first storage
        assert percentile(planar, 97) == percentile(torch.from_numpy(rgb), 97) == float(np.percentile(rgb, 97))
        a, _ = tonemap(planar, bits=8)
        assert np.array_equal(a, tonemap(rgb, bits=8)[0])
    m = rng.normal(size=(3, 3))
    np.testing.assert_allclose(linear_rgb_array(rgb, None, m), linear_rgb(rgb, None, m).numpy(), rtol=1e-5, atol=1e-6)


def test_exposure_of_a_black_image_is_an_error():
    with pytest.raises(ValueError):
        exposure_white(torch.zeros(4, 4, 3))


def test_reinhard_maps_white_to_one_and_keeps_hue():
    z = torch.tensor([[[0.5, 0.25, 0.125], [4.0, 2.0, 1.0], [0.0, 0.0, 0.0]]])
    lum_white = float((z[0, 1] * torch.tensor([0.2126729, 0.7151522, 0.0721750])).sum())
    out = reinhard(z, white=lum_white)
    out_lum = (out * torch.tensor([0.2126729, 0.7151522, 0.0721750])).sum(-1)
    assert float(out_lum[0, 1]) == pytest.approx(1.0, rel=1e-5)
    ratio = out[0, 0] / z[0, 0]
    assert torch.allclose(ratio, ratio[0].expand(3))  # colour ratios kept
    assert torch.all(out[0, 2] == 0)
    assert float(out_lum[0, 0]) < float(out_lum[0, 1])  # monotone


def test_log_curve_endpoints_and_monotone():
    z = torch.linspace(0, 10, 101)
    y = log_curve(z, white=10.0)
    assert float(y[0]) == 0 and float(y[-1]) == pytest.approx(1.0)
    assert torch.all(y[1:] > y[:-1])


def test_tonemap_curves_are_finite_on_extremes():
    z = torch.tensor([[[-1.0, 0.0, 1e-12], [1e6, 1e6, 1e6], [1.0, 1e-3, 50.0]]])
    for curve in ("srgb", "reinhard", "log"):
        out, _ = tonemap(z, curve=curve, exposure=1.0)
        assert torch.isfinite(out).all() and out.min() >= 0 and out.max() <= 1


@pytest.mark.parametrize("native", [True, False])
def test_quantized_output_rounds_to_nearest_in_every_chunk(native):
    if native:
        needs_compiler()
    rng = np.random.default_rng(3)
    rgb = torch.from_numpy((rng.random((37, 5, 3)) * 1.2 - 0.1).astype(np.float32))
    ref = colour.cctf_encoding(np.clip(rgb.numpy().astype(np.float64), 0, 1), "sRGB")
    for bits in (8, 16):
        with native_kernels(native):
            q, _ = tonemap(rgb, exposure=1.0, bits=bits, chunk_rows=4)
        top = (1 << bits) - 1
        assert q.dtype == (np.uint8 if bits == 8 else np.uint16) and q.flags.c_contiguous
        assert np.abs(q.astype(np.float64) - ref * top).max() <= 0.5 + 1e-2  # float32 ulp at 65535
    q, _ = tonemap(torch.tensor([[[0.2140] * 3, [0.2158] * 3, [1.0] * 3]]), exposure=1.0, bits=8)
    assert q[0, :, 0].tolist() == [127, 128, 255]  # 255·srgb: 127.49, 127.98, 255


def test_native_codes_within_one_of_torch_on_every_code():
    needs_compiler()
    # Every 16-bit code's boundary region: values just below, at and above each rounding threshold.
    y = (np.arange(1, 65536) - 0.5) / 65535
    z = colour.cctf_decoding(y, "sRGB")
    z = np.concatenate([z * (1 - 1e-6), z, z * (1 + 1e-6), [0.0, 1.0, 2.0]]).astype(np.float32)
    rgb = torch.from_numpy(z.reshape(-1, 1, 3))
    fast, _ = tonemap(rgb, exposure=1.0, bits=16)
    with native_kernels(False):
        slow, _ = tonemap(rgb, exposure=1.0, bits=16)
    assert np.abs(fast.astype(np.int64) - slow.astype(np.int64)).max() <= 1
    exact = np.floor(colour.cctf_encoding(z.astype(np.float64).clip(0, 1), "sRGB") * 65535 + 0.5)
    assert np.abs(fast.reshape(-1) - exact).max() <= 1


# A DNG → PNG tonemap and an ingest in a fresh process: the C kernels, numpy, no torch.
TORCH_FREE = """
import sys
from pathlib import Path
from rawtool.raw import kernels
from rawtool.scene import Scene
from rawtool.stages import ingest, tonemap
dng, out, scene = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3])
info = tonemap.run_file(dng, out, tonemap.TonemapOptions())
assert 'torch' not in sys.modules, 'tonemap imported torch'
ingest.run(Scene(scene), progress=False)
assert 'torch' not in sys.modules, 'ingest imported torch'
print(kernels.describe(), info['exposure'])
"""


@pytest.fixture(scope="module")
def two_view_scene(tmp_path_factory):
    """`rawtool synth DIR --views 2 --width 64 --height 48`."""
    return make_scene(tmp_path_factory.mktemp("torch_free") / "s", views=2, width=64, height=48)


def test_tonemap_of_a_dng_and_ingest_never_import_torch(two_view_scene, tmp_path):
    needs_compiler()
    dng = two_view_scene.raw_files()[0]
    env = {k: v for k, v in os.environ.items() if k != "RAWTOOL_NATIVE"}
    done = subprocess.run(
        [sys.executable, "-c", TORCH_FREE, str(dng), str(tmp_path / "x.png"), str(two_view_scene.root)],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("C kernels "), done.stdout
    assert read_image(tmp_path / "x.png").shape == (48, 64, 3)
    assert (two_view_scene.stage_dir("ingest") / "manifest.json").is_file()


def test_tonemap_of_a_dng_without_the_kernels_is_within_one_code(two_view_scene, tmp_path):
    """The torch path (no compiler, RAWTOOL_NATIVE=0) gives the C path's PNG within one code value."""
    needs_compiler()
    from rawtool.stages import tonemap as stage

    dng = two_view_scene.raw_files()[1]
    opts = stage.TonemapOptions(bits=16)
    fast = stage.run_file(dng, tmp_path / "c.png", opts)
    with native_kernels(False):
        slow = stage.run_file(dng, tmp_path / "torch.png", opts)
    assert fast["exposure"] == pytest.approx(slow["exposure"], rel=1e-6)
    a, b = (read_image(tmp_path / f) * 65535 for f in ("c.png", "torch.png"))
    assert np.abs(np.rint(a) - np.rint(b)).max() <= 1
