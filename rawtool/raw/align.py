"""Affine colour alignment (supplement eqs. 29-30) and image metrics.

Conventions: `x` is the ground truth, `y` the image matched to it, both H×W×C (colour last)
or H×W mosaics (aligned per 2×2 CFA plane, i.e. per RGGB plane with the greens apart).
Metrics take display images in [0, 1]. Raw images are camera RGB (H×W×3) or Bayer mosaics
(H×W, with their CFA `pattern`); `raw_to_rgb` is the 3×3 camera RGB → linear sRGB matrix.
"""

import numpy as np

from rawtool.raw.cfa import demosaic_bilinear, mosaic
from rawtool.raw.tonemap import exposure_white, linear_rgb, tonemap


def affine_fit(x: np.ndarray, y: np.ndarray, fit: np.ndarray | None = None) -> tuple[float, float]:
    """Least-squares `a x + b ≈ y` over all elements (those where `fit` is True, when given):
    a = Cov(x, y)/Var(x) (eq. 29), b = ȳ - a x̄ (eq. 30).

    A constant ground truth (Var(x) = 0) fits an offset only (a = 1).
    """
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if fit is not None and np.any(fit):
        x, y = x[fit], y[fit]
    x, y = x.ravel(), y.ravel()
    mx, my = x.mean(), y.mean()
    var = np.mean((x - mx) ** 2)
    a = np.mean((x - mx) * (y - my)) / var if var > 0 else 1.0
    return float(a), float(my - a * mx)


def affine_align(y: np.ndarray, x: np.ndarray, fit: np.ndarray | None = None) -> np.ndarray:
    """`y` matched to `x` per channel (last axis): (y - b) / a with (a, b) from `affine_fit`
    over the pixels of `fit` (H×W bool; None: all).

    Where the fit has no slope (|a| tiny: `y` carries no signal of `x`), the channel is
    matched by its mean only, rather than amplified without bound.
    """
    y = np.asarray(y, np.float32)
    out = np.empty_like(y)
    for c in range(y.shape[-1]):
        a, b = affine_fit(x[..., c], y[..., c], fit)
        if abs(a) < 1e-8:
            a, b = 1.0, float(np.mean(y[..., c]) - np.mean(x[..., c]))
        out[..., c] = (y[..., c] - b) / a
    return out


def affine_align_bayer(y: np.ndarray, x: np.ndarray, fit: np.ndarray | None = None) -> np.ndarray:
    """Raw-domain alignment of H×W mosaics, per 2×2 CFA plane (the supplement's RGGB planes),
    fitted over the pixels of `fit` (H×W bool; None: all)."""
    out = np.empty(np.shape(y), np.float32)
    for py in range(2):
        for px in range(2):
            plane = (slice(py, None, 2), slice(px, None, 2))
            out[plane] = affine_align(
                np.asarray(y)[plane][..., None],
                np.asarray(x)[plane][..., None],
                None if fit is None else np.asarray(fit)[plane],
            )[..., 0]
    return out


def psnr(x: np.ndarray, y: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Peak signal-to-noise ratio (peak 1) in dB, over `mask` (H×W bool) when given; inf when equal."""
    err = (np.asarray(x, np.float64) - np.asarray(y, np.float64)) ** 2
    if mask is not None:
        err = err[np.asarray(mask, bool)]
    mse = float(err.mean())
    return float("inf") if mse == 0 else float(-10 * np.log10(mse))


def ssim(x: np.ndarray, y: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Structural similarity of two H×W×3 display images (scikit-image, Gaussian window, σ = 1.5),
    the SSIM map's mean over `mask` (H×W bool) when given."""
    from skimage.metrics import structural_similarity  # scipy.ndimage: 0.3 s to import, for SSIM only

    value, full = structural_similarity(
        np.asarray(x, np.float64),
        np.asarray(y, np.float64),
        data_range=1.0,
        channel_axis=-1,
        gaussian_weights=True,
        sigma=1.5,
        use_sample_covariance=False,
        full=True,
    )
    if mask is None:
        return float(value)
    return float(full.mean(-1)[np.asarray(mask, bool)].mean())


def align_raw(pred: np.ndarray, truth: np.ndarray, pattern=None, fit: np.ndarray | None = None) -> np.ndarray:
    """A raw image matched to a raw ground truth in the truth's own domain (eqs. 29-30).

    A mosaic truth (H×W): the prediction (camera RGB, or a mosaic) is mosaicked through
    `pattern` and aligned per RGGB plane (the supplement's choice for raw outputs). A camera-RGB
    truth (H×W×3, e.g. a synthetic view): the prediction (demosaiced bilinearly if a mosaic)
    is aligned per colour channel. The fit runs over the pixels of `fit` (H×W bool, e.g.
    `in_display_range`; None: all). Returns an image shaped like `truth`.
    """
    pred, truth = np.asarray(pred, np.float32), np.asarray(truth, np.float32)
    if truth.ndim == 2:
        return affine_align_bayer(pred if pred.ndim == 2 else mosaic(pred, np.asarray(pattern)), truth, fit)
    if pred.ndim == 2:
        pred = demosaic_bilinear(pred, pattern).numpy()
    return affine_align(pred, truth, fit)


def in_display_range(truth: np.ndarray, raw_to_rgb, white: float, pattern=None) -> np.ndarray:
    """H×W bool: pixels whose truth the display exposure `white` does not clip (every linear
    sRGB channel ≤ white). The alignment is fitted over these only: eqs. 29-30 over all pixels
    let a few HDR highlights 100-1000× brighter than the rest (emitters, or pixels the input
    clipped at its white level) set the gain of the whole image, although the sRGB metrics
    clip them to 1 anyway. All pixels when fewer than 1 % qualify."""
    rgb = linear_rgb(np.ascontiguousarray(truth, dtype=np.float32), pattern, np.asarray(raw_to_rgb, np.float32))
    keep = np.asarray(rgb).max(-1) <= white
    return keep if keep.mean() >= 0.01 else np.ones_like(keep)


def raw_to_display(raw: np.ndarray, raw_to_rgb, white: float, pattern=None) -> np.ndarray:
    """The standard postprocessing (§4.3 steps 4-9) of a raw image with a given exposure
    `white`: float H×W×3 sRGB in [0, 1]."""
    rgb = linear_rgb(np.ascontiguousarray(raw, dtype=np.float32), pattern, np.asarray(raw_to_rgb, np.float32))
    return tonemap(rgb, exposure=white)[0].numpy()


def truth_white(truth: np.ndarray, raw_to_rgb, pattern=None, p: float = 97.0) -> float:
    """The display exposure of a raw ground truth: the p-th percentile of its linear sRGB (eq. 25)."""
    rgb = linear_rgb(np.ascontiguousarray(truth, dtype=np.float32), pattern, np.asarray(raw_to_rgb, np.float32))
    return exposure_white(rgb, p)


def align_srgb(pred_srgb: np.ndarray, truth_srgb: np.ndarray) -> np.ndarray:
    """An sRGB output (the LDR baseline) matched per RGB plane to the sRGB truth, clipped to [0, 1]."""
    return np.clip(affine_align(pred_srgb, truth_srgb), 0, 1)


def aligned_srgb(
    pred: np.ndarray, truth: np.ndarray, raw_to_rgb: np.ndarray | None, p: float = 97.0
) -> tuple[np.ndarray, np.ndarray]:
    """A render and its ground truth as the display images that are compared (H×W×3 sRGB).

    Raw renders (`raw_to_rgb` given: H×W×3 camera RGB) are aligned per colour channel in the
    raw domain (eqs. 29-30, fitted where the truth is in the display range), then both go
    through the postprocessing of §4.3 with the truth's exposure (its p-th percentile); sRGB
    renders (`raw_to_rgb` None, the LDR baseline) are aligned per channel in sRGB against the
    sRGB truth.
    """
    if raw_to_rgb is None:
        return align_srgb(pred, truth), np.asarray(truth, np.float32)
    white = truth_white(truth, raw_to_rgb, None, p)
    fit = in_display_range(truth, raw_to_rgb, white)
    return raw_to_display(align_raw(pred, truth, fit=fit), raw_to_rgb, white), raw_to_display(truth, raw_to_rgb, white)


def aligned_srgb_psnr(pred: np.ndarray, truth: np.ndarray, raw_to_rgb: np.ndarray | None, p: float = 97.0) -> float:
    """Affine-aligned sRGB PSNR of a render against its ground truth (see `aligned_srgb`)."""
    return psnr(*aligned_srgb(pred, truth, raw_to_rgb, p))
