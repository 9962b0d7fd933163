"""Unprocessing (Brooks et al. 2019, "Unprocessing images for learned raw denoising", the
supplement's ref. [3]): display images back to camera raw, the inverse of §4.3's pipeline.
The pure numerics of `rawtool synth`: the sensor model both its paths share (procedural
radiance and `--from-photos`), and the photo-side steps (antialiased
resize, the inverse sRGB curve).

Conventions: `display` images are H×W×3 float32 sRGB-encoded values in [0, 1] (a photo's
codes divided by their maximum); `linear` images are H×W×3 float32 linear sRGB (white = 1);
`camera` images are H×W×3 float32 camera raw RGB at the normalised raw scale (eq. 22 units:
black = 0, white level = 1), not white-balanced; mosaics are H×W; `pattern` is a 2×2 array of
CFA channel indices (`rawtool.raw.cfa`); `black` a 2×2 array of black levels in digital
numbers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rawtool.raw.cfa import mosaic
from rawtool.raw.colour import neutral_for_d65, raw_to_rgb_matrix, rgb_to_raw_matrix
from rawtool.raw.levels import to_dn
from rawtool.raw.noise import add_noise
from rawtool.raw.tonemap import SRGB_LINEAR_LIMIT

# Eq. 21's knee on the display side: 12.92 · 0.0031308.
SRGB_DISPLAY_LIMIT = 12.92 * SRGB_LINEAR_LIMIT
LANCZOS_LOBES = 3


def srgb_decode(display: np.ndarray) -> np.ndarray:
    """The inverse of the sRGB curve (eq. 21): d / 12.92 up to 12.92 · 0.0031308, else
    ((d + 0.055) / 1.055)^2.4. float32 (float64 for a float64 `display`)."""
    d = np.asarray(display)
    d = d if d.dtype == np.float64 else d.astype(np.float32)
    t = d.dtype.type
    power = ((np.maximum(d, t(SRGB_DISPLAY_LIMIT)) + t(0.055)) / t(1.055)) ** t(2.4)
    return np.where(d <= t(SRGB_DISPLAY_LIMIT), d / t(12.92), power).astype(d.dtype)


def lanczos(x: np.ndarray, lobes: int = LANCZOS_LOBES) -> np.ndarray:
    """The Lanczos window sinc(x) sinc(x / a) on |x| < a (a = `lobes`), 0 outside."""
    x = np.asarray(x, dtype=np.float64)
    return np.where(np.abs(x) < lobes, np.sinc(x) * np.sinc(x / lobes), 0.0)


def resample_matrix(n_in: int, n_out: int, lobes: int = LANCZOS_LOBES) -> np.ndarray:
    """The n_out × n_in weights of an antialiased Lanczos resampling of one axis.

    Output pixel i is centred on input coordinate (i + 0.5) · s - 0.5, s = n_in / n_out; when
    shrinking (s > 1) the kernel is widened by s, so that it low-passes below the new Nyquist
    rate (the filter is then a band limit, not an interpolator). Taps beyond the image are
    left out and each row renormalised to sum to 1 (constant images stay constant).
    """
    s = n_in / n_out
    width = max(s, 1.0)
    centres = (np.arange(n_out) + 0.5) * s - 0.5
    w = lanczos((np.arange(n_in)[None, :] - centres[:, None]) / width, lobes)
    return (w / w.sum(axis=1, keepdims=True)).astype(np.float32)


def resize(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """An H×W×C image resampled to height × width × C (`resample_matrix` along each axis),
    float32; the image itself when the size is unchanged."""
    x = np.asarray(image, dtype=np.float32)
    h, w = x.shape[:2]
    if (w, h) == (width, height):
        return x
    c = x.shape[2]
    if w != width:  # one matrix product per axis (BLAS): columns, then rows
        x = (x.transpose(0, 2, 1).reshape(-1, w) @ resample_matrix(w, width).T).reshape(h, c, width).transpose(0, 2, 1)
    if h != height:
        x = (resample_matrix(h, height) @ np.ascontiguousarray(x).reshape(h, -1)).reshape(height, width, c)
    return np.ascontiguousarray(x)


@dataclass(frozen=True)
class Sensor:
    """The camera every view of a synthetic scene is unprocessed through: its D65 ColorMatrix
    (XYZ → camera) with the D65 neutral as its white balance, CFA, levels and noise."""

    color_matrix: np.ndarray  # 3×3, the DNG ColorMatrix for D65
    pattern: np.ndarray  # 2×2 CFA channel indices
    black: np.ndarray  # 2×2 black levels, digital numbers
    white: int  # white level, digital numbers
    shot: float  # NoiseProfile: variance = shot · x + read (normalised raw units)
    read: float
    noise: bool = True  # False: quantisation only

    @property
    def neutral(self) -> np.ndarray:
        """AsShotNeutral of a D65-lit grey (green = 1)."""
        return neutral_for_d65(self.color_matrix)

    @property
    def rgb_to_raw(self) -> np.ndarray:
        """Linear sRGB → camera raw RGB: inverse white balance and inverse `C_all` (eqs. 23-24)."""
        return rgb_to_raw_matrix(self.color_matrix, self.neutral)

    @property
    def raw_to_rgb(self) -> np.ndarray:
        """Camera raw RGB → linear sRGB (eqs. 23-24)."""
        return raw_to_rgb_matrix(self.color_matrix, self.neutral)


def linear_to_camera(linear: np.ndarray, sensor: Sensor, scale: float) -> np.ndarray:
    """The clean camera raw RGB of linear sRGB radiance at an exposure `scale` (the normalised
    raw value of a white surface: brightness × shutter / longest shutter), float32."""
    return (np.asarray(linear) @ sensor.rgb_to_raw.T).astype(np.float32) * np.float32(scale)


def camera_to_dn(
    camera: np.ndarray, sensor: Sensor, miscalibration: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """(E[raw], raw digital numbers) of a clean camera-RGB view: the fast-shutter
    `miscalibration` (per-channel gain, §4.4), the CFA mosaic, shot + read noise (variance
    shot · x + read) and quantisation between the black and white levels (the inverse of eq.
    22). E[raw] = mosaic(camera · miscalibration), H×W float32; digital numbers H×W uint16."""
    expected = mosaic(camera * np.asarray(miscalibration, np.float32), sensor.pattern)
    noisy = add_noise(expected, sensor.shot, sensor.read, rng) if sensor.noise else expected
    return expected, to_dn(noisy, sensor.black, sensor.white)
