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


def test_mp4_streams_its_frames_one_at_a_time(tmp_path):
    """`write_mp4` takes any iterable and keeps no frame once it is in ffmpeg's pipe: a camera
    path of large frames needs the memory of one (a frame handed over earlier is freed)."""
    import gc
    import weakref

    from rawtool.io.images import read_frame, video_encoder, write_mp4

    encoder = video_encoder()
    if encoder is None:
        pytest.skip("no ffmpeg")
    alive, refs = [], []

    def frames():
        for k in range(6):
            gc.collect()
            alive.append(sum(r() is not None for r in refs))
            frame = np.full((33, 47, 3), 40 * k, np.uint8)  # odd sizes: padded for yuv420p
            refs.append(weakref.ref(frame))
            yield frame

    write_mp4(tmp_path / "x.mp4", frames(), 12, encoder[1])
    assert max(alive) <= 1, alive  # at most the frame being written is held
    assert (tmp_path / "x.mp4").stat().st_size > 0
    write_png(tmp_path / "f.png", np.full((5, 7, 3), 9, np.uint8))
    assert read_frame(tmp_path / "f.png").shape == (5, 7, 3) and read_frame(tmp_path / "f.png").max() == 9
