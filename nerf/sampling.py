"""Stratified samples along rays, an occupancy grid for empty-space skipping, and packing.

Empty-space skipping is two-level: one coarse test per occupancy cell along each ray
(`pack` keeps the occupied coarse intervals), then `subdivide` places the fine samples only
inside those, so the cost of a ray follows its occupied length, not its full length.

Conventions: samples are intervals [u_start, u_end] of the normalised ray parameter
u ∈ [0, 1] (see `rays`), (B, S) per ray batch, sorted along the last axis; `points` are
field coordinates (…, 3) in the cube [-1, 1]³. The occupancy grid has shape (X, Y, Z) over that
cube (cell centres at -1 + (i + ½)·2/X, …); a point outside the cube is never occupied.
"""

import math

import torch


def stratified(n_rays: int, n_samples: int, randomized: bool = True, generator=None, device="cpu"):
    """S equal intervals per ray covering [0, 1], and one point in each: uniformly random
    inside its interval when `randomized` (stratified sampling, NeRF eq. 2), else the
    midpoint. Returns (u_start, u_end, u_point), each (B, S)."""
    edges = torch.linspace(0.0, 1.0, n_samples + 1, device=device)
    u_start = edges[:-1].expand(n_rays, n_samples)
    u_end = edges[1:].expand(n_rays, n_samples)
    if randomized:
        frac = torch.rand(n_rays, n_samples, generator=generator).to(device)
    else:
        frac = torch.full((n_rays, n_samples), 0.5, device=device)
    return u_start, u_end, u_start + frac * (u_end - u_start)


def cell_index(points, resolution):
    """Flat cell index (…,) of points in the cube, and whether each point lies inside it."""
    res = torch.tensor(resolution, device=points.device)
    cell = ((points + 1) * 0.5 * res).floor().long()
    inside = ((cell >= 0) & (cell < res)).all(-1)
    cell = torch.minimum(cell.clamp_min(0), res - 1)
    return (cell[..., 0] * resolution[1] + cell[..., 1]) * resolution[2] + cell[..., 2], inside


class OccupancyGrid(torch.nn.Module):
    """Which cells of the cube may hold density (TensoRF's alpha mask / Instant-NGP's
    occupancy grid, in pure torch). Starts all occupied. `update` keeps a running maximum of
    the density at one random point per cell, decayed each update, and marks a cell occupied
    when it could make a sample of length `step` at least `alpha` opaque or its density is
    above the grid's mean (Instant-NGP's threshold, which culls from the first update on)."""

    def __init__(self, resolution=(64, 64, 64), alpha: float = 1e-3, decay: float = 0.5):
        super().__init__()
        self.resolution = tuple(int(r) for r in resolution)
        self.alpha = alpha
        self.decay = decay
        self.register_buffer("density", torch.full(self.resolution, float("inf")))
        self.register_buffer("occupied", torch.ones(self.resolution, dtype=torch.bool))

    def cell_points(self, generator=None):
        """One uniformly random point inside each cell, (X·Y·Z, 3)."""
        axes = [torch.arange(r, device=self.density.device, dtype=torch.float32) for r in self.resolution]
        grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        jitter = torch.rand(grid.shape, generator=generator).to(grid.device)  # a CPU generator, any device
        return (grid + jitter) / torch.tensor(self.resolution, device=grid.device) * 2 - 1

    @torch.no_grad()
    def update(self, density_fn, step: float, generator=None, chunk: int = 1 << 18) -> float:
        """Re-estimate occupancy from `density_fn` (points → σ); returns the occupied fraction.
        `step` is the metric length of a typical sample interval."""
        points = self.cell_points(generator)
        sigma = torch.cat([density_fn(p) for p in points.split(chunk)]).reshape(self.resolution)
        previous = torch.where(torch.isinf(self.density), torch.zeros_like(sigma), self.density)
        self.density = torch.maximum(previous * self.decay, sigma)
        threshold = min(-math.log1p(-self.alpha) / step, float(self.density.mean()))
        self.occupied = self.density > threshold
        return self.occupied.float().mean().item()

    def is_occupied(self, points):
        """(…,) bool: the point lies in an occupied cell of the cube (before the first
        culling update every cell is, and only the cube test is made)."""
        if bool(self.occupied.all()):
            return (points.abs() <= 1).all(-1)
        index, inside = cell_index(points, self.resolution)
        return self.occupied.reshape(-1)[index] & inside


def pack(keep):
    """Indices that move the kept samples of each ray (keep: (B, S) bool) to the front.

    Returns `order` (B, K) column indices into S (K = the most samples any ray keeps) and
    `valid` (B, K) bool; entries past a ray's count are padding (valid False, order pointing
    at that ray's last column). Sorting is stable, so samples keep their order along the ray.
    """
    count = keep.sum(-1)
    k = int(count.max()) if keep.numel() else 0
    order = torch.argsort((~keep).to(torch.uint8), dim=-1, stable=True)[:, :k]
    valid = torch.arange(k, device=keep.device)[None, :] < count[:, None]
    return order, valid


def subdivide(order, valid, n_coarse: int, m: int):
    """Fine intervals inside kept coarse ones: coarse interval j = [j, j + 1]/n_coarse (its
    index given by `order` (B, K)) split into m equal parts. Returns u_start, u_end and
    valid, each (B, K·m), sorted along each ray."""
    k = torch.arange(m, device=order.device)
    start = (order[..., None] * m + k) / (n_coarse * m)
    valid = valid[..., None].expand(-1, -1, m)
    start, valid = start.flatten(1), valid.flatten(1)
    return start, start + 1.0 / (n_coarse * m), valid


def importance_cuts(u_start, u_end, valid, w, n: int, randomized: bool = True, generator=None, padding: float = 0.01):
    """`n` positions per ray drawn from the piecewise-constant density of the coarse weights
    `w` over the kept intervals (NeRF's hierarchical sampling, eq. 5, by inverse transform):
    interval j holds probability (w_j + padding·Δ_j/ΣΔ) / Σ(…), uniform inside it, so a ray
    whose weights are all 0 is sampled uniformly over its kept length. Stratified (one uniform
    draw per 1/n of the CDF) when `randomized`, else at the strata's midpoints. Returns (B, n)
    sorted along each ray."""
    length = (u_end - u_start) * valid
    mass = w * valid + padding * length / length.sum(-1, keepdim=True).clamp_min(1e-12)
    cdf = torch.cumsum(mass, -1)
    cdf = cdf / cdf[:, -1:].clamp_min(1e-12)
    b = len(w)
    if randomized:
        offset = torch.rand(b, n, generator=generator).to(w.device)
    else:
        offset = torch.full((b, n), 0.5, device=w.device)
    q = (torch.arange(n, device=w.device) + offset) / n
    j = torch.searchsorted(cdf.contiguous(), q.contiguous(), right=True).clamp_max(w.shape[1] - 1)
    below = torch.where(j > 0, cdf.gather(1, (j - 1).clamp_min(0)), torch.zeros_like(q))
    frac = ((q - below) / (cdf.gather(1, j) - below).clamp_min(1e-12)).clamp(0, 1)
    return u_start.gather(1, j) + frac * (u_end.gather(1, j) - u_start.gather(1, j))


def split_at(u_start, u_end, valid, cuts):
    """The kept intervals (B, K) split at `cuts` (B, n), positions inside them: returns the
    sub-intervals' u_start, u_end, valid and the index (into K) of the interval each lies in,
    (B, ≤ K + n) each, sorted along each ray, with the
    zero-length pieces and the gaps between non-adjacent kept intervals marked invalid (and
    set to the empty interval [1, 1], as every padding entry)."""
    big = torch.finfo(u_start.dtype).max
    ends = torch.where(valid, u_end, torch.full_like(u_end, big))
    starts = torch.where(valid, u_start, torch.full_like(u_start, big))
    edges = torch.sort(torch.cat([starts, ends, cuts], -1), -1).values
    lo, hi = edges[:, :-1], edges[:, 1:]
    # A piece is kept when its midpoint lies inside a kept interval (the one starting at or before it).
    mid = 0.5 * (lo + hi)
    owner = (torch.searchsorted(starts.contiguous(), mid.contiguous(), right=True) - 1).clamp_min(0)
    inside = (mid >= starts.gather(1, owner)) & (mid < ends.gather(1, owner))
    keep = inside & (hi > lo) & (hi < big)
    order, kept = pack(keep)
    one = torch.ones_like(kept, dtype=lo.dtype)  # padding: empty intervals at the far end, finite
    lo, hi = torch.where(kept, lo.gather(1, order), one), torch.where(kept, hi.gather(1, order), one)
    return lo, hi, kept, owner.gather(1, order)
