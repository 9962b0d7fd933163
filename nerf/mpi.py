"""Multiplane images and synthetic defocus (supplement §7, Algorithm 1).

Conventions: an MPI is `colour` N×H×W×3 (linear HDR, *not* premultiplied) and `alpha`
N×H×W in [0, 1], planes indexed from back (0, farthest) to front (N-1), fronto-parallel at
disparities linear between 1/far and 1/near. Radii and shifts are in pixels; a shift
`(dx, dy)` moves content right and down. float32 torch tensors throughout.
"""

from __future__ import annotations

import math

import torch


def plane_depths(near: float, far: float, n: int) -> torch.Tensor:
    """Depths of N planes linear in disparity, back (far) to front (near)."""
    disparity = torch.linspace(1.0 / far, 1.0 / near, n, dtype=torch.float64)
    return (1.0 / disparity).float()


def focus_index(depth: float, near: float, far: float, n: int) -> float:
    """The (fractional) plane index whose disparity is that of `depth`."""
    t = (1.0 / depth - 1.0 / far) / (1.0 / near - 1.0 / far)
    return float(t * (n - 1))


def disc_kernel(radius: float) -> torch.Tensor:
    """`blurkernel(r)`: a disc of `radius` pixels with anti-aliased edge, summing to 1.

    Each tap's weight is its pixel's approximate coverage, clamp(r + 1/2 - distance, 0, 1);
    radius 0 gives the identity (a single tap).
    """
    half = int(math.ceil(radius + 0.5)) if radius > 0 else 0
    ax = torch.arange(-half, half + 1, dtype=torch.float32)
    dist = torch.sqrt(ax[:, None] ** 2 + ax[None, :] ** 2)
    k = (radius + 0.5 - dist).clamp(0, 1) if radius > 0 else torch.ones(1, 1)
    return k / k.sum()


def fft_convolve(images: torch.Tensor, kernel: torch.Tensor) -> torch.Tensor:
    """Linear ('same'-size, zero-padded) 2-D convolution of C×H×W images with a centred kernel, by FFT."""
    _, h, w = images.shape
    kh, kw = kernel.shape
    if kh == 1 and kw == 1:
        return images * kernel[0, 0]
    fh, fw = h + kh - 1, w + kw - 1
    spectrum = torch.fft.rfft2(images, s=(fh, fw)) * torch.fft.rfft2(kernel, s=(fh, fw))
    full = torch.fft.irfft2(spectrum, s=(fh, fw))
    return full[:, kh // 2 : kh // 2 + h, kw // 2 : kw // 2 + w]


def translate_bilinear(images: torch.Tensor, shift) -> torch.Tensor:
    """`translate`: out(x, y) = in(x - dx, y - dy) with bilinear resampling, zero outside (C×H×W)."""
    dx, dy = float(shift[0]), float(shift[1])
    if dx == 0 and dy == 0:
        return images
    _, h, w = images.shape
    x = torch.arange(w, dtype=torch.float32) - dx
    y = torch.arange(h, dtype=torch.float32) - dy
    x0, y0 = torch.floor(x), torch.floor(y)
    fx, fy = x - x0, y - y0
    padded = torch.nn.functional.pad(images, (1, 1, 1, 1))

    def gather(yi, xi):
        yi = (yi.long() + 1).clamp(0, h + 1)
        xi = (xi.long() + 1).clamp(0, w + 1)
        return padded[:, yi][:, :, xi]

    top = gather(y0, x0) * (1 - fx) + gather(y0, x0 + 1) * fx
    bottom = gather(y0 + 1, x0) * (1 - fx) + gather(y0 + 1, x0 + 1) * fx
    return top * (1 - fy)[:, None] + bottom * fy[:, None]


def defocus(colour: torch.Tensor, alpha: torch.Tensor, i_focus: float, delta_r: float,
            delta_d=(0.0, 0.0)) -> torch.Tensor:
    """Algorithm 1: blur each plane by a disc of radius Δr·|i - i_focus|, shift it by Δd·i,
    composite back to front over the result. Colour is premultiplied by alpha before the
    blur, so the accumulation adds it without another alpha factor. Returns H×W×3.
    """
    n, h, w = alpha.shape
    out = torch.zeros((3, h, w), dtype=torch.float32)
    for i in range(n):
        kernel = disc_kernel(delta_r * abs(i - i_focus))
        rgba = torch.cat([colour[i].permute(2, 0, 1) * alpha[i], alpha[i][None]], 0)
        rgba = translate_bilinear(fft_convolve(rgba, kernel), (delta_d[0] * i, delta_d[1] * i))
        out = rgba[:3] + (1 - rgba[3:]) * out
    return out.permute(1, 2, 0)
