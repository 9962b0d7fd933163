"""Postprocessing of linear images for display (supplement §4.3 steps 7-9, and HDR curves).

Conventions: images are float32 torch tensors, H×W×3, linear; `display` images are in
[0, 1], display-encoded (sRGB). Exposure `white` is the linear value mapped to display white.
"""

import numpy as np
import torch

from rawtool.raw.cfa import demosaic_bilinear

SRGB_LINEAR_LIMIT = 0.0031308
CURVES = ("srgb", "reinhard", "log")
# Luminance weights of linear sRGB (the middle row of eq. 19).
LUMINANCE = (0.2126729, 0.7151522, 0.0721750)


def srgb_encode(z: torch.Tensor) -> torch.Tensor:
    """The sRGB curve, eq. 21: 12.92 z below 0.0031308, 1.055 z^(1/2.4) - 0.055 above."""
    z = torch.as_tensor(z, dtype=torch.float32)
    high = z.clamp_min(SRGB_LINEAR_LIMIT).pow_(1 / 2.4).mul_(1.055).sub_(0.055)
    return torch.where(z <= SRGB_LINEAR_LIMIT, z * 12.92, high)


def memory_order(z: torch.Tensor) -> torch.Tensor:
    """A 1-D view of `z` in storage order (no copy for permuted views of dense storage)."""
    order = sorted(range(z.ndim), key=lambda d: -z.stride(d))
    return z.permute(order).reshape(-1)


def percentile(z: torch.Tensor, p: float) -> float:
    """`numpy.percentile(z, p)` (linear interpolation between order statistics), exactly.

    For large images, selection instead of a full partition: a strided sample gives a bound
    `lo` just below the answer, one multi-threaded pass keeps the values at or above it, and
    only those are partitioned. Falls back to numpy when the bound misses (never wrong).
    """
    flat = memory_order(torch.as_tensor(z, dtype=torch.float32))
    n = flat.numel()
    if n >= 1 << 22:
        rank = p / 100 * (n - 1)
        k = int(np.floor(rank))
        lo = float(np.quantile(flat[:: n >> 18].numpy(), max(0.0, p / 100 - 0.003)))
        upper = flat[flat >= lo].numpy()
        below = n - upper.size
        k2 = min(k + 1, n - 1)
        if below <= k and k2 - below < upper.size:
            a, b = np.partition(upper, (k - below, k2 - below))[[k - below, k2 - below]]
            return float(a + (rank - k) * (b - a))
    return float(np.percentile(flat.numpy(), p))


def exposure_white(rgb: torch.Tensor, p: float = 97.0, exposure: float | None = None) -> float:
    """The linear value mapped to white: `exposure` if given, else the p-th percentile (eq. 25)."""
    white = float(exposure) if exposure is not None else percentile(rgb, p)
    if not np.isfinite(white) or white <= 0:
        raise ValueError(f"exposure white point {white} is not positive (an all-dark image?)")
    return white


def reinhard(z: torch.Tensor, white: float | None = None) -> torch.Tensor:
    """Reinhard et al. 2002 eq. 4 on luminance: L(1 + L/white²)/(1 + L), colour ratios kept.

    `z` is exposure-normalised linear RGB; `white` (default: the largest luminance) is the
    smallest luminance mapped to display white. Returns display-linear RGB (before eq. 21).
    """
    lum = (z * torch.tensor(LUMINANCE, dtype=z.dtype)).sum(-1, keepdim=True).clamp_min(0)
    white = float(lum.max()) if white is None else float(white)
    white = max(white, 1e-6)
    mapped = lum * (1 + lum / white**2) / (1 + lum)
    return z * torch.where(lum > 0, mapped / lum.clamp_min(1e-12), torch.ones_like(lum))


def log_curve(z: torch.Tensor, white: float | None = None, strength: float = 16.0) -> torch.Tensor:
    """Global log curve `log(1 + a z) / log(1 + a white)`, a = `strength`; display-encoded."""
    white = float(z.max()) if white is None else float(white)
    white = max(white, 1e-6)
    return torch.log1p(strength * z.clamp_min(0)) / np.log1p(strength * white)


def tonemap(rgb, curve: str = "srgb", p: float = 97.0, exposure: float | None = None,
            ev: float = 0.0, white: float | None = None) -> tuple[torch.Tensor, float]:
    """Linear RGB (step 6 output) → display image in [0, 1], and the exposure used.

    `srgb`: steps 7-9 exactly (eqs. 25-27). `reinhard` / `log`: the alternate HDR curves of
    §4.3's last paragraph, on the same exposure-normalised image. `ev` scales by 2^ev.
    """
    rgb = torch.as_tensor(rgb, dtype=torch.float32)
    scale = exposure_white(rgb, p, exposure)
    z = rgb * (2.0**ev / scale)
    if curve == "srgb":
        return srgb_encode(z.clamp_(0, 1)), scale
    if curve == "reinhard":
        return srgb_encode(reinhard(z, white).clamp_(0, 1)), scale
    if curve == "log":
        return log_curve(z, white).clamp_(0, 1), scale
    raise ValueError(f"unknown curve {curve!r}; expected one of {', '.join(CURVES)}")


def linear_rgb(bayer, pattern, raw_to_rgb) -> torch.Tensor:
    """Steps 4-6 of §4.3: bilinear demosaic, white balance and `C_all` (one fused pass).

    `bayer` is normalised (eq. 22) H×W; linear (already demosaiced) data are H×W×3 and
    skip the demosaic. Returns linear sRGB, H×W×3 float32.
    """
    x = torch.as_tensor(bayer, dtype=torch.float32)
    if x.ndim == 3:
        return x @ torch.as_tensor(raw_to_rgb, dtype=torch.float32).T
    return demosaic_bilinear(x, pattern, raw_to_rgb)


def quantize(display: torch.Tensor, bits: int = 8) -> np.ndarray:
    """Display image in [0, 1] → contiguous H×W×3 uint8 or uint16 (round to nearest)."""
    if bits not in (8, 16):
        raise ValueError("bits must be 8 or 16")
    top = (1 << bits) - 1
    out = torch.empty(display.shape, dtype=torch.uint8 if bits == 8 else torch.uint16)
    out.copy_(display.mul(top).add_(0.5).clamp_(0, top))  # truncation after +0.5 rounds
    return out.numpy()
