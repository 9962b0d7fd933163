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

from nerf.compiled import CpuCompiled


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
        return occupied_at(self.occupied, points)


def occupied_at(occupied, points):
    """(…,) bool: the point lies in an occupied cell of the grid `occupied` (X, Y, Z) bool;
    False outside the cube. Pure (no shortcut on the grid's values), so it compiles."""
    index, inside = cell_index(points, occupied.shape)
    return occupied.reshape(-1)[index] & inside


def pack(keep):
    """Indices that move the kept samples of each ray (keep: (B, S) bool) to the front.

    Returns `order` (B, K) column indices into S (K = the most samples any ray keeps) and
    `valid` (B, K) bool; entries past a ray's count are padding (valid False, order pointing
    at that ray's last column). Kept samples keep their order along the ray: each goes to the
    place its running count gives (a scatter, not a sort).
    """
    count = keep.sum(-1)
    k = int(count.max()) if keep.numel() else 0
    place = torch.where(keep, torch.cumsum(keep, -1) - 1, k)  # the dropped ones to a spare column k
    columns = torch.arange(keep.shape[-1], device=keep.device).expand_as(keep)
    order = torch.full((len(keep), k + 1), keep.shape[-1] - 1, device=keep.device).scatter_(1, place, columns)
    valid = torch.arange(k, device=keep.device)[None, :] < count[:, None]
    return order[:, :k], valid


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
    b = len(w)
    if randomized:
        offset = torch.rand(b, n, generator=generator).to(w.device)
    else:
        offset = torch.full((b, n), 0.5, device=w.device)
    return inverse_cdf(u_start, u_end, valid, w, (torch.arange(n, device=w.device) + offset) / n, padding)


def inverse_cdf_eager(u_start, u_end, valid, w, q, padding: float):
    """The positions (B, n) where the CDF of `importance_cuts`' density reaches `q` (B, n)."""
    length = (u_end - u_start) * valid
    mass = w * valid + padding * length / length.sum(-1, keepdim=True).clamp_min(1e-12)
    cdf = torch.cumsum(mass, -1)
    cdf = cdf / cdf[:, -1:].clamp_min(1e-12)
    j = torch.searchsorted(cdf.contiguous(), q.contiguous(), right=True).clamp_max(w.shape[1] - 1)
    below = torch.where(j > 0, cdf.gather(1, (j - 1).clamp_min(0)), torch.zeros_like(q))
    frac = ((q - below) / (cdf.gather(1, j) - below).clamp_min(1e-12)).clamp(0, 1)
    return u_start.gather(1, j) + frac * (u_end.gather(1, j) - u_start.gather(1, j))


inverse_cdf = CpuCompiled(inverse_cdf_eager)


def split_at_eager(u_start, u_end, valid, cuts):
    """The kept intervals (B, K) split at `cuts` (B, n), positions inside them, sorted: returns
    the pieces' u_start, u_end, valid, the index (into K) of the interval each lies in, and
    whether it is that whole interval (no cut inside it), (B, K + n) each, sorted along each
    ray. Every interval start and every cut begins one piece, which ends at the next of them
    or at its interval's end, whichever comes first; the zero-length pieces (a cut on an
    interval's start or on another cut) and the padding are marked invalid and set to the
    empty interval [1, 1]. The two sorted rows are merged by counting (each element's place
    is its index plus how many of the other row precede it), not sorted."""
    big = torch.finfo(u_start.dtype).max
    starts = torch.where(valid, u_start, torch.full_like(u_start, big)).contiguous()
    cuts = cuts.contiguous()
    k, n = starts.shape[1], cuts.shape[1]
    cut_owner = torch.searchsorted(starts, cuts, right=True) - 1  # the interval starting at or before each cut
    start_place = torch.arange(k, device=cuts.device) + torch.searchsorted(cuts, starts)
    cut_place = torch.arange(n, device=cuts.device) + cut_owner + 1
    lo = torch.empty(len(starts), k + n, dtype=starts.dtype, device=starts.device)
    lo = lo.scatter_(1, start_place, starts).scatter_(1, cut_place, cuts)
    owner = torch.empty(lo.shape, dtype=torch.long, device=lo.device)
    owner = owner.scatter_(1, start_place, torch.arange(k, device=lo.device).expand_as(starts))
    owner = owner.scatter_(1, cut_place, cut_owner.clamp_min(0))
    following = torch.cat([lo[:, 1:], torch.full_like(lo[:, :1], big)], 1)
    start, end = starts.gather(1, owner), u_end.gather(1, owner)
    hi = torch.minimum(following, end)
    kept = valid.gather(1, owner) & (lo >= start) & (hi > lo)
    one = torch.ones_like(lo)  # padding: empty intervals, finite
    return torch.where(kept, lo, one), torch.where(kept, hi, one), kept, owner, kept & (lo == start) & (hi == end)


split_at = CpuCompiled(split_at_eager)
