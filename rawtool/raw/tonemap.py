"""Postprocessing of linear images for display (supplement §4.3 steps 7-9, and HDR curves).

Conventions: images are float32, H×W×3, linear, numpy arrays or torch tensors; `display`
images are in [0, 1], display-encoded (sRGB). Exposure `white` is the linear value mapped to
display white.

Where the C kernels are available, `linear_rgb_array`, `percentile`, `exposure_white` and
`tonemap(..., curve="srgb", bits=8 or 16)` of numpy arrays need numpy only: torch is imported
by the torch fallback, the HDR curves and what returns tensors (`linear_rgb`, `tonemap`
without `bits`).
"""

import functools

import numpy as np

from rawtool.raw import kernels
from rawtool.raw.cfa import demosaic_bilinear, demosaic_bilinear_array
from rawtool.raw.levels import normalise

SRGB_LINEAR_LIMIT = 0.0031308
# Segments of the interpolated sRGB table of the C kernel: 4.6e-3 codes of 16 bits at most
# from eq. 21 (h²/8 · max |f''| · 65535, h = 2^-16, at the curve's knee).
TABLE_SEGMENTS = 1 << 16
CURVES = ("srgb", "reinhard", "log")
# Luminance weights of linear sRGB (the middle row of eq. 19).
LUMINANCE = (0.2126729, 0.7151522, 0.0721750)


def srgb_encode(z):
    """The sRGB curve, eq. 21: 12.92 z below 0.0031308, 1.055 z^(1/2.4) - 0.055 above.

    Evaluated branch-free as `power(max(z, t)) + 12.92 min(z - t, 0)`: the power branch at
    the threshold t equals 12.92 t (the curve is continuous), so below t this is 12.92 z.
    float32, or float64 for a float64 `z`; a numpy array for a numpy array, else a tensor.
    """
    if isinstance(z, np.ndarray):
        z = z if z.dtype == np.float64 else z.astype(np.float32)
        out = np.maximum(z, z.dtype.type(SRGB_LINEAR_LIMIT)) ** z.dtype.type(1 / 2.4) * z.dtype.type(1.055)
        out -= z.dtype.type(0.055)
        out += z.dtype.type(12.92) * np.minimum(z - z.dtype.type(SRGB_LINEAR_LIMIT), 0)
        return out
    import torch

    z = torch.as_tensor(z)
    z = z if z.dtype == torch.float64 else z.float()
    out = z.clamp_min(SRGB_LINEAR_LIMIT).pow_(1 / 2.4).mul_(1.055).sub_(0.055)
    return out.add_((z - SRGB_LINEAR_LIMIT).clamp_max_(0), alpha=12.92)


def memory_order(z):
    """A 1-D view of `z` (a tensor, or a numpy array) in storage order (no copy for permuted
    views of dense storage)."""
    if not kernels.is_tensor(z):
        return np.ravel(z, order="K")
    order = sorted(range(z.ndim), key=lambda d: -z.stride(d))
    return z.permute(order).reshape(-1)


def _bracket(flat: np.ndarray, lo: float, hi: float):
    """(values below `lo`, NaNs, the values in [lo, hi]) of a 1-D float32 array in one pass
    (the C kernel on threads, else numpy); None when more than 1/16 fall inside."""
    lib = kernels.library()
    if lib is None:
        at_least = flat >= lo
        inside = flat[at_least & (flat <= hi)]
        below = np.count_nonzero(flat < lo)  # with `at_least`, what neither counts is NaN
        return (
            (below, flat.size - below - np.count_nonzero(at_least), inside) if inside.size <= flat.size // 16 else None
        )

    def band(a, b):
        counts, buffer = np.zeros(2, np.intp), np.empty((b - a) // 16, np.float32)
        k = lib.bracket(
            kernels.pointer(flat), int(a), int(b), lo, hi, kernels.pointer(counts), kernels.pointer(buffer), buffer.size
        )
        return counts, (buffer[:k] if k >= 0 else None)

    parts = kernels.in_bands(band, 0, flat.size)
    if any(inside is None for _, inside in parts):
        return None
    below, nans = (int(v) for v in sum(counts for counts, _ in parts))
    return below, nans, np.concatenate([inside for _, inside in parts])


def percentile(z, p: float) -> float:
    """`numpy.percentile(z, p)` (linear interpolation between order statistics), exactly.

    For large images, selection instead of a full partition: a strided sample gives a bracket
    [lo, hi] that holds the two order statistics needed; one pass counts the values below
    `lo` and keeps those inside (0.6 % of them), and only those are partitioned. Falls back
    to numpy when the bracket misses (never wrong, only slower). NaN anywhere gives NaN.
    `z` is a numpy array or a CPU tensor, of any storage order.
    """
    if kernels.is_tensor(z):
        flat = memory_order(z.float()).numpy()
    else:
        flat = memory_order(np.asarray(z, dtype=np.float32))
    flat = np.ascontiguousarray(flat)
    n = flat.size
    if n >= 1 << 22:
        rank = p / 100 * (n - 1)
        k = int(np.floor(rank))
        k2 = min(k + 1, n - 1)
        sample = flat[:: n >> 18]
        lo = float(np.quantile(sample, p / 100 - 0.003)) if p / 100 > 0.003 else -np.inf
        hi = float(np.quantile(sample, p / 100 + 0.003)) if p / 100 < 0.997 else np.inf
        found = _bracket(flat, lo, hi)
        if found is not None and found[1]:
            return float("nan")
        if found is not None and found[0] <= k and k2 - found[0] < found[2].size:
            below, _, inside = found
            a, b = np.partition(inside, (k - below, k2 - below))[[k - below, k2 - below]]
            return float(a + (rank - k) * (b - a))
    return float(np.percentile(flat, p))


def exposure_white(rgb, p: float = 97.0, exposure: float | None = None) -> float:
    """The linear value mapped to white: `exposure` if given, else the p-th percentile (eq. 25)."""
    white = float(exposure) if exposure is not None else percentile(rgb, p)
    if not np.isfinite(white) or white <= 0:
        raise ValueError(f"exposure white point {white} is not positive (an all-dark image?)")
    return white


@functools.lru_cache(maxsize=2)
def display_table(top: float) -> np.ndarray:
    """The C kernel's sRGB table: top · srgb(i / n) for i = 0 … n (eq. 21, in float64), and
    a copy of the last value (the interpolation's right end at 1)."""
    table = srgb_encode(np.arange(TABLE_SEGMENTS + 1, dtype=np.float64) / TABLE_SEGMENTS) * top
    return np.append(table, table[-1]).astype(np.float32)


def _display_codes_native(rgb, gain: float, bits: int):
    """round(top · srgb(clip(gain · rgb, 0, 1))) by the C kernel, as uint8/uint16 numpy
    (within 0.005 codes of eq. 21 before rounding); None where the kernel is unavailable.
    `rgb`: a float32 numpy array or CPU tensor."""
    lib = kernels.library()
    if lib is None or (kernels.is_tensor(rgb) and rgb.device.type != "cpu"):
        return None
    z = np.ascontiguousarray(rgb.numpy() if kernels.is_tensor(rgb) else rgb, dtype=np.float32)
    out = np.empty(z.shape, np.uint8 if bits == 8 else np.uint16)
    table = display_table(float((1 << bits) - 1))
    ptr = kernels.pointer
    kernels.in_bands(
        lambda a, b: lib.display_codes(ptr(z), int(a), int(b), gain, ptr(table), TABLE_SEGMENTS, ptr(out), bits // 8),
        0,
        z.size,
    )
    return out


def reinhard(z, white: float | None = None):
    """Reinhard et al. 2002 eq. 4 on luminance: L(1 + L/white²)/(1 + L), colour ratios kept.

    `z` is exposure-normalised linear RGB; `white` (default: the largest luminance) is the
    smallest luminance mapped to display white. Returns display-linear RGB (before eq. 21),
    a tensor.
    """
    import torch

    z = torch.as_tensor(z)
    lum = (z * torch.tensor(LUMINANCE, dtype=z.dtype)).sum(-1, keepdim=True).clamp_min(0)
    white = float(lum.max()) if white is None else float(white)
    white = max(white, 1e-6)
    mapped = lum * (1 + lum / white**2) / (1 + lum)
    return z * torch.where(lum > 0, mapped / lum.clamp_min(1e-12), torch.ones_like(lum))


def log_curve(z, white: float | None = None, strength: float = 16.0):
    """Global log curve `log(1 + a z) / log(1 + a white)`, a = `strength`; display-encoded (a tensor)."""
    import torch

    z = torch.as_tensor(z)
    white = float(z.max()) if white is None else float(white)
    white = max(white, 1e-6)
    return torch.log1p(strength * z.clamp_min(0)) / np.log1p(strength * white)


def _display(z, curve: str, white: float | None):
    """Exposure-normalised linear RGB → display values in [0, 1] by `curve` (may reuse `z`)."""
    if curve == "srgb":
        return srgb_encode(z.clamp_(0, 1)).clamp_(0, 1)
    if curve == "reinhard":
        return srgb_encode(reinhard(z, white).clamp_(0, 1)).clamp_(0, 1)
    return log_curve(z, white).clamp_(0, 1)


def tonemap(
    rgb,
    curve: str = "srgb",
    p: float = 97.0,
    exposure: float | None = None,
    ev: float = 0.0,
    white: float | None = None,
    bits: int | None = None,
    chunk_rows: int = 64,
):
    """Linear RGB (step 6 output) → display image, and the exposure used.

    `srgb`: steps 7-9 exactly (eqs. 25-27). `reinhard` / `log`: the alternate HDR curves of
    §4.3's last paragraph, on the same exposure-normalised image (`white` defaults to the
    image's largest value, found beforehand). `ev` scales by 2^ev. With `bits` (8 or 16)
    the result is quantised (round to nearest) into a contiguous H×W×3 numpy array of
    uint8/uint16; otherwise a float tensor in [0, 1]. `rgb` is a numpy array or a tensor.
    `srgb` with `bits` is one pass of the C kernel (`kernels.c`) where it is available (for a
    numpy `rgb`, without importing torch); the torch path works in row chunks (few enough to
    start few parallel regions, which stall on a busy machine; small enough to stay in cache).
    """
    if curve not in CURVES:
        raise ValueError(f"unknown curve {curve!r}; expected one of {', '.join(CURVES)}")
    if bits not in (None, 8, 16):
        raise ValueError("bits must be 8 or 16")
    rgb = rgb.float() if kernels.is_tensor(rgb) else np.asarray(rgb, dtype=np.float32)
    scale = exposure_white(rgb, p, exposure)
    gain = 2.0**ev / scale
    if curve == "srgb" and bits is not None:
        codes = _display_codes_native(rgb, gain, bits)
        if codes is not None:
            return codes, scale
    import torch

    rgb = torch.as_tensor(rgb)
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


def linear_rgb(bayer, pattern, raw_to_rgb, levels=None):
    """Steps 4-6 of §4.3: bilinear demosaic, white balance and `C_all` (one fused pass).

    `bayer` is an H×W mosaic, normalised (eq. 22) or, with `levels` = (black, white), raw
    digital numbers normalised on the fly (step 3 fused too); linear (already demosaiced)
    data are H×W×3 and skip the demosaic. Returns linear sRGB, H×W×3 float32, as a torch
    tensor (`linear_rgb_array`: the same as numpy, without torch where the C kernels are).
    """
    import torch

    if np.ndim(bayer) == 3:
        x = normalise(np.asarray(bayer), *levels) if levels is not None else bayer
        return torch.as_tensor(x, dtype=torch.float32) @ torch.as_tensor(raw_to_rgb, dtype=torch.float32).T
    return demosaic_bilinear(bayer, pattern, raw_to_rgb, levels)


def linear_rgb_array(bayer, pattern, raw_to_rgb, levels=None) -> np.ndarray:
    """`linear_rgb` as a numpy H×W×3 float32 array (a tensor `bayer` goes through
    `linear_rgb`). A mosaic takes the C kernel, or where it is unavailable the torch path;
    linear data are one matrix product in numpy."""
    if kernels.is_tensor(bayer):
        return linear_rgb(bayer, pattern, raw_to_rgb, levels).cpu().numpy()
    if np.ndim(bayer) == 3:
        x = normalise(np.asarray(bayer), *levels) if levels is not None else np.asarray(bayer, dtype=np.float32)
        x = np.asarray(x, dtype=np.float32)
        m = np.asarray(raw_to_rgb, dtype=np.float32)
        return (x.reshape(-1, 3) @ m.T).reshape(x.shape)
    return demosaic_bilinear_array(bayer, pattern, raw_to_rgb, levels)
