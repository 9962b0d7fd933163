"""Image metrics: PSNR and the affine colour alignment of supplement §5.2 (eqs. 29-30).

Conventions: images are float tensors (…, C) with channels last (H×W×3 colour, or any
shape with a channel axis); `peak` is the signal's maximum (1 for normalised raw and sRGB).
"""

import math

import torch


def mse_to_psnr(mse: float, peak: float = 1.0) -> float:
    """10 log10(peak² / mse); inf for a perfect match."""
    return math.inf if mse <= 0 else 10 * math.log10(peak * peak / mse)


def psnr(x, y, peak: float = 1.0) -> float:
    """PSNR between two images of the same shape."""
    return mse_to_psnr(float((torch.as_tensor(x, dtype=torch.float64) - torch.as_tensor(y, dtype=torch.float64))
                             .square().mean()), peak)


def affine_fit(x, y):
    """Per-channel least squares a x + b ≈ y (eqs. 29-30): a = Cov(x, y)/Var(x), b = ȳ - a x̄,
    over all pixels of each channel. x is the ground truth. Returns a, b of shape (C,)."""
    x = torch.as_tensor(x, dtype=torch.float64).reshape(-1, x.shape[-1])
    y = torch.as_tensor(y, dtype=torch.float64).reshape(-1, y.shape[-1])
    mx, my = x.mean(0), y.mean(0)
    a = ((x * y).mean(0) - mx * my) / ((x * x).mean(0) - mx * mx).clamp_min(1e-30)
    a = torch.where(a.abs() < 1e-12, torch.full_like(a, 1e-12), a)  # a constant y: no inverse
    return a, my - a * mx


def affine_align(y, x):
    """`y` matched to the ground truth `x`: (y - b)/a with a, b from `affine_fit(x, y)` (§5.2)."""
    a, b = affine_fit(x, y)
    return ((torch.as_tensor(y, dtype=torch.float64) - b) / a).to(torch.float32)
