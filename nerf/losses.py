"""RawNeRF's losses and masks (supplement §3, §6.2) and the ray-weight regularisers.

Conventions: predictions `pred` and targets `target` are (B, 3) linear colours per ray;
`mask` (B, 3) is 1 where a channel is supervised (the Bayer one-hot of §6.2 for raw mosaics,
all ones for RGB images) and 0 elsewhere. Per-ray weights `w` and intervals
`u_start`/`u_end` follow `render` (B, S, sorted along the last axis). A CFA `pattern` is a
2×2 array of channel indices (0 = R, 1 = G, 2 = B); pixel (row y, column x) measured
`pattern[y % 2, x % 2]`. Losses are means over the supervised entries (the official code
normalises by the mask sum); regularisers are means over rays.
"""

import torch

from nerf.config import EPSILON, POWER, RGB_LOSSES
from nerf.fields.interp import interpolate

# Floor of the loss weight's denominator: keeps ε → 0 with ŷ → 0 finite (1e-8 ≪ any ε used).
MIN_DENOMINATOR = 1e-8


def masked_mean(x, mask):
    """Σ mask·x / max(Σ mask, 1)."""
    return (x * mask).sum() / mask.sum().clamp_min(1.0)


def reweighted_l2(pred, target, mask, epsilon: float = EPSILON, power: float = POWER):
    """The reweighted L2 loss, supplement eq. 3 with eq. 18's weight:
    mean over the mask of [ (ŷ - y) / (sg(ŷ) + ε)^p ]².

    Its gradient is the linearisation (eq. 8) of the gradient of the tonemapped L2 loss
    (eq. 1) with ψ(z) = log(z + ε) for p = 1; ε = 1e-3 and p = 1 are the paper's choice.
    sg(ŷ) is clamped at 0 (a negative prediction never shrinks the denominator below ε).
    """
    denom = (pred.detach().clamp_min(0) + epsilon).clamp_min(MIN_DENOMINATOR)
    return masked_mean(((pred - target) / denom.pow(power)).square(), mask)


def l2(pred, target, mask):
    """Plain L2 (the LDR NeRF baseline's loss on tonemapped sRGB targets)."""
    return masked_mean((pred - target).square(), mask)


def reweighted_l1(pred, target, mask, epsilon: float = EPSILON, power: float = POWER):
    """§3.3's reweighted L1: mean over the mask of |ŷ - y| / (sg(ŷ) + ε)^p (eq. 18's weight)."""
    denom = (pred.detach().clamp_min(0) + epsilon).clamp_min(MIN_DENOMINATOR)
    return masked_mean((pred - target).abs() / denom.pow(power), mask)


def l1(pred, target, mask):
    """Plain L1: mean over the mask of |ŷ - y|."""
    return masked_mean((pred - target).abs(), mask)


def log_l2(pred, target, mask, epsilon: float = EPSILON):
    """The log tone curve applied before L2 (§3.3, eq. 1 with ψ(z) = log(z + ε)):
    mean over the mask of [log(ŷ + ε) - log(y + ε)]², both arguments floored at
    MIN_DENOMINATOR (noisy raw targets go below -ε, where the log is undefined)."""
    a = (pred + epsilon).clamp_min(MIN_DENOMINATOR).log()
    b = (target + epsilon).clamp_min(MIN_DENOMINATOR).log()
    return masked_mean((a - b).square(), mask)


# sRGB's linear segment ends at this value (eq. 21).
SRGB_KNEE = 0.0031308


def srgb_unclipped(z):
    """The sRGB curve of eq. 21 without its clip to [0, 1] (§3.3): 12.92 z at and below the
    knee (negative values included), 1.055 z^(1/2.4) - 0.055 above it (beyond 1 too)."""
    power = 1.055 * z.clamp_min(SRGB_KNEE).pow(1 / 2.4) - 0.055
    return torch.where(z <= SRGB_KNEE, 12.92 * z, power)


def srgb_l2(pred, target, mask):
    """L2 between the unclipped sRGB curves of prediction and target (§3.3)."""
    return masked_mean((srgb_unclipped(pred) - srgb_unclipped(target)).square(), mask)


def noise_nll(pred, target, mask, shot: float, read: float):
    """Negative log-likelihood of the camera's noise model (§3.3), y ~ N(ŷ, σ²(ŷ)) with
    σ²(ŷ) = shot · max(ŷ, 0) + read (the DNG NoiseProfile, normalised raw units): mean over
    the mask of ½ [(ŷ - y)² / σ² + log σ²] (the constant ½ log 2π left out). σ² is floored
    at MIN_DENOMINATOR and keeps its gradient (the full likelihood, not a reweighting)."""
    var = (shot * pred.clamp_min(0) + read).clamp_min(MIN_DENOMINATOR)
    return masked_mean(0.5 * ((pred - target).square() / var + var.log()), mask)


def rgb_loss(name: str, epsilon: float = EPSILON, power: float = POWER, noise=None):
    """The rendering loss `name` (one of RGB_LOSSES) as a function (pred, target, mask);
    `noise` (shot, read) is required by "nll"."""
    if name == "reweighted_l2":
        return lambda y, t, m: reweighted_l2(y, t, m, epsilon, power)
    if name == "reweighted_l1":
        return lambda y, t, m: reweighted_l1(y, t, m, epsilon, power)
    if name == "log_l2":
        return lambda y, t, m: log_l2(y, t, m, epsilon)
    if name == "nll":
        if not noise:
            raise ValueError("the nll loss needs the noise model's (shot, read)")
        shot, read = (float(v) for v in noise)
        return lambda y, t, m: noise_nll(y, t, m, shot, read)
    plain = {"l2": l2, "l1": l1, "srgb_l2": srgb_l2}
    if name not in plain:
        raise ValueError(f"unknown loss {name!r}; one of {', '.join(RGB_LOSSES)}")
    return plain[name]


def exposure_weight(pred, ratio, shot: float, read: float):
    """(B, 3) weight of each supervised value by its frame's precision (§4.4's several shutter
    speeds): the noise variance of the same radiance measured at the longest shutter over that of
    this frame's value scaled to the longest shutter. With ŷ = r·x (x the radiance at the longest
    shutter, `ratio` r ≤ 1 per ray) and σ²(ŷ) = shot·ŷ + read, y/r has variance σ²(r·x)/r², so
    the weight is r²·σ²(x)/σ²(r·x) = r·(shot·ŷ + r·read)/(shot·ŷ + read): 1 at the longest
    shutter, r for shot-limited and r² for read-limited fast frames. Without it the losses of eq. 3
    weigh a 1/120 s frame as a 1/30 s one, though scaled to 1/30 s it is 4-16× as noisy.
    ŷ (detached, clamped at 0) is the exposed prediction, as eq. 18's sg(ŷ); where σ² = 0 (no
    noise at all) the shot-limited r."""
    y = pred.detach().clamp_min(0)
    r = ratio[:, None].to(y.dtype)
    var = shot * y + read
    return r * torch.where(var > 0, (shot * y + r * read) / var.clamp_min(1e-30), 1.0)


def bayer_one_hot(pattern, row, col):
    """(B, 3) one-hot of the channel each pixel measured (§6.2), any 2×2 pattern."""
    pattern = torch.as_tensor(pattern, device=row.device).long()
    channel = pattern[row % 2, col % 2]
    return torch.nn.functional.one_hot(channel, 3).float()


def border_mask(height: int, width: int, border: int = 4):
    """(H, W) bool, False within `border` pixels of the edges (§6.2's 4-pixel border mask)."""
    m = torch.zeros(height, width, dtype=torch.bool)
    m[border : height - border, border : width - border] = True
    return m


def training_mask(height: int, width: int, border: int = 4, saturated=None):
    """Pixels to train on: inside the border and, when `saturated` ((N, H, W) bool, from
    ingest) is given, not saturated. Returns (H, W) or (N, H, W) bool."""
    m = border_mask(height, width, border)
    return m if saturated is None else m & ~torch.as_tensor(saturated, dtype=torch.bool)


def weight_variance(w, u_start, u_end, normalise: bool = True):
    """The weight variance regulariser, supplement eqs. 9-17, O(S) per ray:
    t̄ = Σ w_i (t_i + t_{i-1})/2 (eq. 13) and
    L_w = Σ w_i [(t_i - t̄)² + (t_i - t̄)(t_{i-1} - t̄) + (t_{i-1} - t̄)²] / 3 (eq. 17),
    with t_{i-1}, t_i = u_start, u_end. With `normalise` the weights are first divided by
    their sum (the probability distribution p_w of eq. 10, w_i/(Δ_i Σw) on each interval), so
    the loss is a pure spread penalty; without, p_w = w_i/Δ_i as eqs. 11-17 write it, which a
    ray also lowers by becoming transparent. Returns (B,)."""
    if normalise:
        w = w / w.sum(-1, keepdim=True).clamp_min(1e-6)
    mean = (w * 0.5 * (u_start + u_end)).sum(-1, keepdim=True)
    a, b = u_end - mean, u_start - mean
    return (w * (a * a + a * b + b * b) / 3).sum(-1)


def distortion(w, u_start, u_end):
    """mip-NeRF 360's distortion loss (Barron et al. 2022, eq. 15) in O(S) via prefix sums:
    Σ_{i,j} w_i w_j |m_i - m_j| + (1/3) Σ_i w_i² Δ_i, with midpoints m and lengths Δ in u.
    For sorted midpoints the double sum is 2 Σ_i w_i (m_i W_{<i} - (wm)_{<i}). Returns (B,)."""
    mid = 0.5 * (u_start + u_end)
    wm = w * mid
    w_before = torch.cumsum(w, -1) - w
    wm_before = torch.cumsum(wm, -1) - wm
    pairwise = 2 * (w * (mid * w_before - wm_before)).sum(-1)
    return pairwise + (w * w * (u_end - u_start)).sum(-1) / 3


REGULARISERS = {"weight_variance": weight_variance, "distortion": distortion}


def grid_tv(table, resolution, vertices=None, offset: int = 0):
    """Total variation of a dense grid table (X·Y·Z, C) in `interp`'s volume layout (vertex
    (i, j, k) is row (i·Y + j)·Z + k): the mean over `vertices` (int64 rows; None: all) of
    Σ over the three axes and the channels of the squared forward difference to the next
    vertex (0 at the last vertex of an axis, which has none). Plenoxels' TV on a random subset
    of cells: cheap, and 0 for a constant grid (empty or opaque alike). The volume may be a
    block of a larger table, starting at row `offset` (`PyramidFeatures`' levels). The 3·N
    differences are one `interpolate` (weights +1 at the neighbour, -1 at the vertex; a vertex
    with no neighbour on an axis is its own), so a step scatters the gradient once per grid,
    and a row-sparse table's gradient stays sparse."""
    nx, ny, nz = (int(r) for r in resolution)
    if vertices is None:
        vertices = torch.arange(nx * ny * nz, device=table.device)
    if len(vertices) == 0:
        return table.sum() * 0.0
    i, j, k = vertices // (ny * nz), (vertices // nz) % ny, vertices % nz
    neighbours = torch.cat(
        [
            torch.where(inside, vertices + step, vertices)
            for inside, step in ((i < nx - 1, ny * nz), (j < ny - 1, nz), (k < nz - 1, 1))
        ]
    )
    index = torch.stack([neighbours, vertices.repeat(3)], -1) + offset
    weight = torch.tensor([1.0, -1.0], dtype=table.dtype, device=table.device).repeat(len(index), 1)
    return interpolate(table, index, weight).square().sum() / len(vertices)
