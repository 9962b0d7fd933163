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
