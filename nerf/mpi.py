"""Multiplane images and synthetic defocus (supplement §7, Algorithm 1).

Conventions: an MPI is `colour` N×H×W×3 (linear HDR, *not* premultiplied) and `alpha`
N×H×W in [0, 1], planes indexed from back (0, farthest) to front (N-1), fronto-parallel at
disparities linear between 1/far and 1/near. Radii and shifts are in pixels; a shift
`(dx, dy)` moves content right and down. float32 torch tensors throughout.

Baking (`bake_mpi`): plane i stands for the slab of space between the disparities halfway to
its neighbours (the end planes for half slabs reaching the bounds), so that over-compositing
the planes is exactly the volume rendering of the field between the bounds, sampled with
`samples_per_plane` intervals per slab; a plane's alpha is the slab's opacity and its colour
the slab's alpha-weighted mean colour.
"""

from __future__ import annotations

import math

import torch

from nerf.rays import ContractedSpace
from nerf.render import compositing_weights, optical_thickness
from nerf.views import view_rays

BISECTION_STEPS = 40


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


def defocus(
    colour: torch.Tensor, alpha: torch.Tensor, i_focus: float, delta_r: float, delta_d=(0.0, 0.0)
) -> torch.Tensor:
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


def slab_disparities(near: float, far: float, n: int, samples_per_plane: int) -> torch.Tensor:
    """Interval edges, as disparities (n·samples_per_plane + 1,), from 1/far to 1/near: each
    plane's slab (see the module docstring) split into `samples_per_plane` equal parts."""
    d = 1.0 / plane_depths(near, far, n).double()
    edges = torch.cat([d[:1], 0.5 * (d[1:] + d[:-1]), d[-1:]])
    k = torch.linspace(0, 1, samples_per_plane + 1, dtype=torch.float64)[:-1]
    parts = edges[:-1, None] + k[None, :] * (edges[1:] - edges[:-1])[:, None]
    return torch.cat([parts.reshape(-1), edges[-1:]])


def u_at_depth(space, rays, depth: torch.Tensor) -> torch.Tensor:
    """The ray parameter u ∈ [0, 1] (B, S) where `space.depth(rays, u)` equals `depth` (B, S),
    by bisection (depth grows with u in every ray space); clamped to the sampled range."""
    lo = torch.zeros_like(depth)
    hi = torch.ones_like(depth)
    for _ in range(BISECTION_STEPS):
        mid = 0.5 * (lo + hi)
        below = space.depth(rays, mid) < depth
        lo = torch.where(below, mid, lo)
        hi = torch.where(below, hi, mid)
    return 0.5 * (lo + hi)


@torch.no_grad()
def bake_mpi(space, density_fn, colour_fn, origins, dirs, near: float, far: float, n: int, samples_per_plane: int = 4):
    """MPI planes of a radiance field along rays of one camera (B rays, `dirs` with camera-z 1).

    Plane depths are camera z-depths linear in disparity between `near` and `far`. A depth z
    along a ray is converted to the ray space's own depth (z itself in NDC, whose reference
    camera must be this one; the distance z·|d| for contracted spaces) and then to u.
    `density_fn(points)` and `colour_fn(points, dirs)` take field coordinates (P, 3).
    Returns colour (n, B, 3) and alpha (n, B), back to front.
    """
    b = len(origins)
    rays = space.prepare(origins, dirs)
    z = 1.0 / slab_disparities(near, far, n, samples_per_plane).flip(0).float()  # near → far
    along = z[None, :].expand(b, -1)
    if isinstance(space, ContractedSpace):
        along = along * dirs.norm(dim=-1, keepdim=True)
    u = u_at_depth(space, rays, along.contiguous())
    u_start, u_end = u[:, :-1], u[:, 1:]
    points = space.points(rays, 0.5 * (u_start + u_end))
    sigma = density_fn(points.reshape(-1, 3)).reshape(b, -1)
    delta = space.lengths(rays, u_start, u_end)
    tau = optical_thickness(sigma, delta).reshape(b, n, samples_per_plane)
    w = compositing_weights(sigma.reshape(b * n, -1), delta.reshape(b * n, -1)).reshape(b, n, samples_per_plane)
    alpha = -torch.expm1(-tau.sum(-1))  # (B, n), front (near) to back
    colour = torch.zeros(b, n, samples_per_plane, 3)
    needed = w > 1e-6
    if needed.any():
        idx = torch.nonzero(needed.reshape(b, -1))
        colour.reshape(b, -1, 3)[needed.reshape(b, -1)] = colour_fn(points[idx[:, 0], idx[:, 1]], dirs[idx[:, 0]])
    mean = (w[..., None] * colour).sum(2) / alpha.clamp_min(1e-12)[..., None]
    return mean.flip(1).permute(1, 0, 2).contiguous(), alpha.flip(1).T.contiguous()


def model_fields(model):
    """(density_fn, colour_fn) of a `nerf.model.RadianceModel`, empty space culled as the
    model's own renderer culls it (occupancy grid; nothing outside the field's cube)."""

    def density(points):
        keep = model.occupancy.is_occupied(points)
        sigma = torch.zeros(len(points))
        if keep.any():
            sigma[keep] = model.field.density(points[keep]).reshape(-1).float()
        return sigma

    return density, model.field.colour


@torch.no_grad()
def bake_model_mpi(
    model, cameras, index: int, near: float, far: float, n: int, samples_per_plane: int = 4, chunk: int = 4096
):
    """`bake_mpi` of a trained model through every pixel of camera `index`, `chunk` rays at a
    time: colour (n, H, W, 3) at the reference exposure and alpha (n, H, W)."""
    h, w = cameras.height, cameras.width
    density, colour = model_fields(model)
    colours, alphas = [], []
    for start in range(0, h * w, chunk):
        origins, dirs = view_rays(cameras, index, torch.arange(start, min(start + chunk, h * w)))
        c, a = bake_mpi(model.space, density, colour, origins, dirs, near, far, n, samples_per_plane)
        colours.append(c)
        alphas.append(a)
    return torch.cat(colours, 1).reshape(n, h, w, 3), torch.cat(alphas, 1).reshape(n, h, w)


def over_composite(colour: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """Back-to-front over-compositing of an MPI (H×W×3): `defocus` without blur or shift."""
    return defocus(colour, alpha, 0.0, 0.0)


def plane_weights(alpha: torch.Tensor) -> torch.Tensor:
    """Each plane's visible share of every pixel, alpha_i·∏_{j>i}(1 - alpha_j) (N×H×W)."""
    transmit = torch.cumprod(torch.cat([torch.ones_like(alpha[-1:]), (1 - alpha).flip(0)[:-1]]), 0).flip(0)
    return alpha * transmit
