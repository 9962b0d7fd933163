"""Sensor noise for unprocessing (synthetic scenes): heteroscedastic Gaussian shot + read noise.

Conventions: values are normalised raw (eq. 22 units, white = 1). The model is the DNG
NoiseProfile's: variance = shot · x + read, for signal x ≥ 0 (Brooks et al. 2019, §3.1).
"""

import numpy as np

# A 12-bit sensor with a 15 000 e- full well at base ISO 100 and 3 e- read noise; gain ∝ ISO.
FULL_WELL_ELECTRONS = 15000.0
READ_ELECTRONS = 3.0
BASE_ISO = 100.0
ADC_VARIANCE = (0.5 / 3567.0) ** 2  # half a digital number of a 12-bit range


def noise_profile(iso: float) -> tuple[float, float]:
    """(shot, read) variance coefficients at an ISO: shot = g / full well, read = (g·r / full well)² + ADC."""
    gain = iso / BASE_ISO
    shot = gain / FULL_WELL_ELECTRONS
    read = (gain * READ_ELECTRONS / FULL_WELL_ELECTRONS) ** 2 + ADC_VARIANCE
    return shot, read


def add_noise(clean: np.ndarray, shot: float, read: float, rng: np.random.Generator) -> np.ndarray:
    """Clean signal + N(0, shot · max(x, 0) + read), float32."""
    std = np.sqrt(shot * np.maximum(clean, 0) + read)
    return (clean + std * rng.standard_normal(clean.shape)).astype(np.float32)


def gaussian_blur(image: np.ndarray, sigma: float) -> np.ndarray:
    """Separable Gaussian blur of an H×W×C image with edge clamping (a phone app's light denoise)."""
    if sigma <= 0:
        return image
    radius = max(1, int(np.ceil(3 * sigma)))
    k = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    k /= k.sum()
    out = np.asarray(image, dtype=np.float32)
    for axis in (0, 1):
        padded = np.pad(out, [(radius, radius) if a == axis else (0, 0) for a in range(out.ndim)], mode="edge")
        out = sum(w * np.take(padded, np.arange(i, i + out.shape[axis]), axis=axis) for i, w in enumerate(k))
    return out.astype(np.float32)
