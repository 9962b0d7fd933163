"""Volume rendering along rays, numerically stable for any density and interval length.

Conventions: samples along the last axis, (B, S) per ray batch. `sigma` are densities ≥ 0,
`delta` metric interval lengths ≥ 0, `u_start`/`u_end` the intervals in the normalised
sampling parameter u ∈ [0, 1] (see `rays`), sorted along the ray and non-overlapping (gaps
allowed: padding samples have sigma = 0 or delta = 0). `w` are the compositing weights of
eq. 9, summing to ≤ 1 per ray; `rgb` (B, S, 3) sample colours.
"""

from dataclasses import dataclass

import torch

# Optical thickness above which a sample is opaque to float32 precision: exp(-TAU_MAX) = 0.
TAU_MAX = 1e3


def optical_thickness(sigma, delta):
    """τ = σ Δ, clamped to [0, TAU_MAX] so that σ → ∞ or Δ → ∞ stays finite (α = 1 exactly)."""
    return (sigma * delta).clamp(0.0, TAU_MAX)


def log_transmittance(tau):
    """log T_i = -Σ_{j<i} τ_j (exclusive cumulative sum, eq. 9's second factor in log space)."""
    return -(torch.cumsum(tau, -1) - tau)


def compositing_weights(sigma, delta):
    """w_i = (1 - exp(-Δ_i σ_i)) exp(-Σ_{j<i} Δ_j σ_j) (supplement eq. 9).

    α = -expm1(-τ) is exact for τ → 0; transmittance is exp of a log-space sum, so no
    product of many factors underflows and the gradient never divides by a transmittance.
    """
    tau = optical_thickness(sigma, delta)
    return -torch.expm1(-tau) * torch.exp(log_transmittance(tau))


@dataclass
class Rendered:
    """Per-ray outputs: `rgb` (B, 3), `opacity` (B,), expected `depth` in u (B,), the
    weights `w` (B, S) and their intervals (for the regularisers)."""

    rgb: torch.Tensor
    opacity: torch.Tensor
    depth: torch.Tensor
    w: torch.Tensor
    u_start: torch.Tensor
    u_end: torch.Tensor


def composite(w, rgb, u_start, u_end, sigma=None, delta=None) -> Rendered:
    """Colour Σ w c, opacity, and expected depth Σ w ū + (1 - opacity)·1 (the transparent
    remainder placed at the far bound u = 1, so rays that hit nothing have depth 1, not 0/0).

    Opacity is 1 - exp(-Σ τ) when sigma and delta are given (exact for tiny τ), else Σ w.
    """
    if sigma is not None:
        opacity = -torch.expm1(-optical_thickness(sigma, delta).sum(-1))
    else:
        opacity = w.sum(-1)
    colour = (w[..., None] * rgb).sum(-2)
    mid = 0.5 * (u_start + u_end)
    depth = (w * mid).sum(-1) + (1 - opacity).clamp_min(0)
    return Rendered(colour, opacity, depth, w, u_start, u_end)
