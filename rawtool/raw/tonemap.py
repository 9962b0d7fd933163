"""Postprocessing of linear images for display (supplement §4.3 steps 7-9, and HDR curves).

Conventions: images are float32 torch tensors, H×W×3, linear; `display` images are in
[0, 1], display-encoded (sRGB). Exposure `white` is the linear value mapped to display white.
"""

import numpy as np
import torch

from rawtool.raw.cfa import demosaic_bilinear
from rawtool.raw.kernels import CompiledKernel, empty_hugepages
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

    For large images, selection instead of a full partition: a strided sample gives a bracket
    [lo, hi] that holds the two order statistics needed; one pass counts the values below
    `lo` and keeps those inside (0.6 % of them), and only those are partitioned. Falls back
    to numpy when the bracket misses (never wrong, only slower).
    """
    flat = memory_order(torch.as_tensor(z, dtype=torch.float32)).numpy()
    n = flat.size
    if n >= 1 << 22:
        rank = p / 100 * (n - 1)
        k = int(np.floor(rank))
        k2 = min(k + 1, n - 1)
        sample = flat[:: n >> 18]
        lo = float(np.quantile(sample, p / 100 - 0.003)) if p / 100 > 0.003 else -np.inf
        hi = float(np.quantile(sample, p / 100 + 0.003)) if p / 100 < 0.997 else np.inf
        at_least_lo = flat >= lo
        below = n - np.count_nonzero(at_least_lo)
        inside = flat[at_least_lo & (flat <= hi)]
        if below <= k and k2 - below < inside.size:
            a, b = np.partition(inside, (k - below, k2 - below))[[k - below, k2 - below]]
            return float(a + (rank - k) * (b - a))
    return float(np.percentile(flat, p))


def exposure_white(rgb: torch.Tensor, p: float = 97.0, exposure: float | None = None) -> float:
    """The linear value mapped to white: `exposure` if given, else the p-th percentile (eq. 25)."""
    white = float(exposure) if exposure is not None else percentile(rgb, p)
    if not np.isfinite(white) or white <= 0:
        raise ValueError(f"exposure white point {white} is not positive (an all-dark image?)")
    return white


def _srgb_codes(z: torch.Tensor, gain: torch.Tensor, top: float) -> torch.Tensor:
    """round(top · srgb(clip(gain · z, 0, 1))) as int32 (eq. 21), for one compiled pass.

    The power is `exp2(log2(z) / 2.4)`: a quarter faster than `pow` compiled and, like it,
    within 1e-6 relative of the exact curve, so a code differs from `srgb_encode`'s (and
    from the exactly rounded one) at most by one (tested on every code's threshold).
    int32, not uint16: inductor vectorises conversions to the one, not the other.
    """
    d = (z * gain).clamp(0, 1)
    power = torch.exp2(torch.log2(d.clamp_min(SRGB_LINEAR_LIMIT)) * (1 / 2.4))
    d = power.mul(1.055).sub(0.055) + (d - SRGB_LINEAR_LIMIT).clamp_max(0) * 12.92
    return (d.clamp(0, 1) * top + 0.5).to(torch.int32)


_srgb_codes_kernel = CompiledKernel(_srgb_codes)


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
    few parallel regions, which stall on a busy machine; small enough to stay in cache); with
    `srgb` and `bits`, inside `compiled_kernels`, each chunk is one compiled pass.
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
    out = empty_hugepages(rgb.shape, dtype)
    top = None if bits is None else float((1 << bits) - 1)
    fused = curve == "srgb" and top is not None and rgb.device.type == "cpu"
    gain_t = torch.tensor(gain, dtype=torch.float32)
    for r0 in range(0, rgb.shape[0], chunk_rows):
        codes = _srgb_codes_kernel(rgb[r0 : r0 + chunk_rows], gain_t, top) if fused else None
        if codes is not None:  # one compiled pass per chunk, then narrow and interleave
            for c in range(3):  # plane by plane: twice as fast as one permuted copy
                out[r0 : r0 + chunk_rows, :, c].copy_(codes[..., c])
            continue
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
