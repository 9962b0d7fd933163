"""PNG files: lossless at the fast compression settings, for 8 and 16 bits, 1 and 3 channels."""

import numpy as np
import pytest

from rawtool.io.images import read_image, write_png


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("channels", [1, 3])
def test_png_round_trip_is_lossless_and_compressed(tmp_path, dtype, channels):
    top = np.iinfo(dtype).max
    rng = np.random.default_rng(channels)
    smooth = np.linspace(0, top, 64 * 96).reshape(64, 96)
    pixels = (smooth[..., None] + rng.integers(0, 3, (64, 96, channels))).clip(0, top).astype(dtype)
    pixels = pixels[..., 0] if channels == 1 else pixels
    write_png(tmp_path / "x.png", pixels)
    back = np.rint(read_image(tmp_path / "x.png") * top).astype(dtype)
    assert np.array_equal(back.reshape(pixels.shape), pixels)
    assert (tmp_path / "x.png").stat().st_size < pixels.nbytes / 2  # compressed, not stored
