"""Postprocessing of linear images for display (supplement §4.3 steps 7-9, and HDR curves).

Conventions: images are float32 torch tensors, H×W×3, linear; `display` images are in
[0, 1], display-encoded (sRGB). Exposure `white` is the linear value mapped to display white.
"""

import numpy as np
import torch

from rawtool.raw.cfa import demosaic_bilinear
from rawtool.raw.levels import normalise

SRGB_LINEAR_LIMIT = 0.0031308
CURVES = ("srgb", "reinhard", "log")
# Luminance weights of linear sRGB (the middle row of eq. 19).
LUMINANCE = (0.2126729, 0.7151522, 0.0721750)


def srgb_encode(z: torch.Tensor) -> torch.Tensor:
    """The sRGB curve, eq. 21: 12.92 z below 0.0031308, 1.055 z^(1/2.4) - 0.055 above.

    Evaluated branch-free as `power(max(z, t)) + 12.92 min(z - t, 0)`: the power branch at
    the threshold t equals 12.92 t (the curve is continuous), so below t this is 12.92 z.
    """
    z = torch.as_tensor(z, dtype=torch.float32)
    out = z.clamp_min(SRGB_LINEAR_LIMIT).pow_(1 / 2.4).mul_(1.055).sub_(0.055)
    return out.add_((z - SRGB_LINEAR_LIMIT).clamp_max_(0), alpha=12.92)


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


def _display(z: torch.Tensor, curve: str, white: float | None) -> torch.Tensor:
    """Exposure-normalised linear RGB → display values in [0, 1] by `curve` (may reuse `z`)."""
    if curve == "srgb":
        return srgb_encode(z.clamp_(0, 1)).clamp_(0, 1)
    if curve == "reinhard":
        return srgb_encode(reinhard(z, white).clamp_(0, 1)).clamp_(0, 1)
    return log_curve(z, white).clamp_(0, 1)


def tonemap(rgb, curve: str = "srgb", p: float = 97.0, exposure: float | None = None,
            ev: float = 0.0, white: float | None = None, bits: int | None = None,
            chunk_rows: int = 64):
    """Linear RGB (step 6 output) → display image, and the exposure used.

    `srgb`: steps 7-9 exactly (eqs. 25-27). `reinhard` / `log`: the alternate HDR curves of
    §4.3's last paragraph, on the same exposure-normalised image (`white` defaults to the
    image's largest value, found beforehand). `ev` scales by 2^ev. With `bits` (8 or 16)
    the result is quantised (round to nearest) into a contiguous H×W×3 numpy array of
    uint8/uint16; otherwise a float tensor in [0, 1]. Works in row chunks (few enough to start
    few parallel regions, which stall on a busy machine; small enough to stay in cache).
    """
    rgb = torch.as_tensor(rgb, dtype=torch.float32)
    if curve not in CURVES:
        raise ValueError(f"unknown curve {curve!r}; expected one of {', '.join(CURVES)}")
    if bits not in (None, 8, 16):
        raise ValueError("bits must be 8 or 16")
    scale = exposure_white(rgb, p, exposure)
    gain = 2.0**ev / scale
    if white is None and curve == "reinhard":
        white = float((rgb * torch.tensor(LUMINANCE)).sum(-1).max()) * gain
    elif white is None and curve == "log":
        white = float(rgb.max()) * gain
    dtype = torch.float32 if bits is None else (torch.uint8 if bits == 8 else torch.uint16)
    out = torch.empty(rgb.shape, dtype=dtype)
    top = None if bits is None else float((1 << bits) - 1)
    for r0 in range(0, rgb.shape[0], chunk_rows):
        d = _display(rgb[r0 : r0 + chunk_rows] * gain, curve, white)
        if top is not None:
            d = d.mul_(top).add_(0.5)  # in [0.5, top + 0.5]: truncation in copy_ rounds
        out[r0 : r0 + chunk_rows].copy_(d)
    return (out if bits is None else out.numpy()), scale


def linear_rgb(bayer, pattern, raw_to_rgb, levels=None) -> torch.Tensor:
    """Steps 4-6 of §4.3: bilinear demosaic, white balance and `C_all` (one fused pass).

    `bayer` is an H×W mosaic, normalised (eq. 22) or, with `levels` = (black, white), raw
    digital numbers normalised on the fly (step 3 fused too); linear (already demosaiced)
    data are H×W×3 and skip the demosaic. Returns linear sRGB, H×W×3 float32.
    """
    if np.ndim(bayer) == 3:
        x = normalise(np.asarray(bayer), *levels) if levels is not None else bayer
        return torch.as_tensor(x, dtype=torch.float32) @ torch.as_tensor(raw_to_rgb, dtype=torch.float32).T
    return demosaic_bilinear(bayer, pattern, raw_to_rgb, levels)
