"""The radiance model: ray space → samples → occupancy culling → field → volume rendering.

Conventions: rays are world (origins, dirs) (B, 3) as `rays.pixel_rays` gives them; `ratio`
and `shutter` (B,) are each ray's image exposure (see `exposure`). The field sees field
coordinates in [-1, 1]³; outputs are `render.Rendered` with depth in the sampling parameter u
(`space.depth` converts it).
"""

import math

import torch

from nerf.compiled import CpuCompiled
from nerf.exposure import ExposureCorrection, expose
from nerf.render import Rendered, composite, compositing_weights, log_transmittance, optical_thickness
from nerf.sampling import OccupancyGrid, importance_cuts, occupied_at, pack, split_at, subdivide

# Samples whose weight is below this get no colour evaluation (TensoRF's `rayMarch_weight_thres`).
COLOUR_WEIGHT_THRESHOLD = 1e-4
# Samples that light reaches with less than this transmittance get no gradient pass.
TRANSMITTANCE_THRESHOLD = 1e-4


def midpoints(origins, dirs, u_start, u_end, space):
    """Field points (B·K, 3) at the midpoints of the intervals [u_start, u_end] (B, K) on
    prepared rays (B, 3), and the intervals' lengths Δ (B·K,), laid out as the intervals."""
    u0, u1 = u_start.reshape(-1, 1), u_end.reshape(-1, 1)
    rays = (origins[:, None, :].expand(u_start.shape + (3,)), dirs[:, None, :].expand(u_start.shape + (3,)))
    rays = (rays[0].reshape(-1, 3), rays[1].reshape(-1, 3))
    return space.points(rays, 0.5 * (u0 + u1))[:, 0], space.lengths(rays, u0, u1)[:, 0]


def midpoint_samples_eager(origins, dirs, u_start, u_end, valid, space, field):
    """Samples at the midpoints of the intervals [u_start, u_end] (B, K) on prepared rays
    (B, 3), laid out as the intervals (no gathers): field points (B, K, 3), density σ and
    lengths Δ (B, K), both 0 where not `valid` (as `RadianceModel.padded` lays them out)."""
    points, delta = midpoints(origins, dirs, u_start, u_end, space)
    sigma = field.density(points).reshape(u_start.shape)
    zero = torch.zeros((), dtype=sigma.dtype, device=sigma.device)
    sigma, delta = torch.where(valid, sigma, zero), torch.where(valid, delta.reshape(u_start.shape), zero)
    return points.reshape(u_start.shape + (3,)), sigma, delta


def midpoint_density_eager(origins, dirs, u_start, u_end, valid, space, field):
    """`midpoint_samples`' σ and Δ alone (the points are not written)."""
    return midpoint_samples_eager(origins, dirs, u_start, u_end, valid, space, field)[1:]


# Rendering's density passes in one compiled loop each (points, the density lookup, lengths).
midpoint_samples = CpuCompiled(midpoint_samples_eager)
midpoint_density = CpuCompiled(midpoint_density_eager)


def split_density_eager(origins, dirs, u_start, u_end, valid, owner, sigma_coarse, fresh, space, field):
    """Field points (B, K + n, 3) at the midpoints of the pieces [u_start, u_end] that
    `sampling.split_at` cut from the coarse intervals, and their σ and Δ (B, K + n), 0 where
    not `valid`. A whole interval keeps its midpoint, so its σ is the coarse pass's
    (`sigma_coarse` (B, K) by `owner`); the field is looked up only at the pieces `fresh`
    (flat indices: those of the split intervals)."""
    points, delta = midpoints(origins, dirs, u_start, u_end, space)
    sigma = sigma_coarse.gather(1, owner).reshape(-1).index_put((fresh,), field.density(points[fresh]))
    zero = torch.zeros((), dtype=sigma.dtype, device=sigma.device)
    shape = u_start.shape
    sigma, delta = torch.where(valid, sigma.reshape(shape), zero), torch.where(valid, delta.reshape(shape), zero)
    return points.reshape(shape + (3,)), sigma, delta


# Rendering's fine density pass in one compiled loop.
split_density = CpuCompiled(split_density_eager)


def occupied_samples_eager(origins, dirs, u, space, occupied):
    """Whether the samples `u` (B, S) of prepared rays lie in occupied cells of the grid
    `occupied` (X, Y, Z) bool: (B, S) bool, False outside the cube."""
    return occupied_at(occupied, space.points((origins, dirs), u))


# The coarse occupancy test in one compiled loop (points, cell index, lookup).
occupied_samples = CpuCompiled(occupied_samples_eager)


def shade_eager(points, dirs, w, index, u_start, u_end, sigma, delta, field):
    """Colour at the samples `index` (flat indices into the (B, K) samples) and the
    composite of all (`render.composite`): rgb (B, 3), opacity (B,), depth (B,) in u."""
    b, k = w.shape
    colour = field.colour(points.reshape(-1, 3)[index], dirs[index // k])
    rgb = torch.zeros(b * k, 3, dtype=colour.dtype, device=colour.device).index_put((index,), colour)
    out = composite(w, rgb.reshape(b, k, 3), u_start, u_end, sigma, delta)
    return out.rgb, out.opacity, out.depth


# Rendering's colour lookups and compositing in one compiled loop (no gathers to flat samples and back).
shade = CpuCompiled(shade_eager)


class RadianceModel(torch.nn.Module):
    def __init__(
        self,
        space,
        field,
        occupancy: OccupancyGrid,
        exposure: ExposureCorrection | None = None,
        samples_per_ray: int = 64,
        importance_samples: int = 0,
    ):
        super().__init__()
        self.space = space
        self.field = field
        self.occupancy = occupancy
        self.exposure = exposure
        self.samples_per_ray = samples_per_ray
        self.importance_samples = importance_samples

    @property
    def n_coarse(self) -> int:
        """Coarse occupancy tests per ray: one per cell along the grid's longest axis, or one
        per sample when there are fewer samples."""
        return min(self.samples_per_ray, max(self.occupancy.resolution))

    @property
    def n_samples(self) -> int:
        """Samples per ray before culling: `samples_per_ray` rounded up to a multiple of
        `n_coarse`."""
        return self.n_coarse * math.ceil(self.samples_per_ray / self.n_coarse)

    def coarse_intervals(self, rays, n_rays: int, device):
        """The fine intervals (B, K) inside the occupied coarse ones, and their validity."""
        u_mid = ((torch.arange(self.n_coarse, device=device) + 0.5) / self.n_coarse).expand(n_rays, -1)
        with torch.no_grad():  # one compiled graph for training and rendering (grad mode is one of its guards)
            hit = occupied_samples(*rays, u_mid, self.space, self.occupancy.occupied)
        order, valid = pack(hit)
        return subdivide(order, valid, self.n_coarse, self.n_samples // self.n_coarse)

    def fine_samples(self, rays, n_rays: int, device, randomized: bool = False, generator=None):
        """`coarse_intervals`, and which of them light may reach (None: not known yet). With
        `importance_samples` = n, those intervals are then split at n points drawn from their
        compositing weights (`sampling.importance_cuts`, density at their midpoints, no
        gradient), so that the samples crowd where the coarse pass found surfaces; a piece is
        reached when the start of its interval is (transmittance above TRANSMITTANCE_THRESHOLD)."""
        u_start, u_end, valid = self.coarse_intervals(rays, n_rays, device)
        if not self.importance_samples or not valid.any():
            return u_start, u_end, valid, None
        with torch.no_grad():
            ray_id = torch.nonzero(valid)[:, 0]
            flat_rays = (rays[0][ray_id], rays[1][ray_id])
            u0, u1 = u_start[valid][:, None], u_end[valid][:, None]
            sigma = self.padded(self.field.density(self.space.points(flat_rays, 0.5 * (u0 + u1))[:, 0]), valid)
            delta = self.padded(self.space.lengths(flat_rays, u0, u1)[:, 0], valid)
            w = compositing_weights(sigma, delta)
            reached = log_transmittance(optical_thickness(sigma, delta)) > math.log(TRANSMITTANCE_THRESHOLD)
        cuts = importance_cuts(u_start, u_end, valid, w, self.importance_samples, randomized, generator)
        u_start, u_end, valid, owner, _ = split_at(u_start, u_end, valid, cuts)
        return u_start, u_end, valid, reached.gather(1, owner)

    def render_rays(
        self, origins, dirs, ratio=None, shutter=None, randomized: bool = False, generator=None
    ) -> Rendered:
        """Render rays; `ratio`/`shutter` apply the image's exposure (None: the reference's).
        Randomized: one uniform point per fine interval (stratified), else midpoints."""
        n, device = len(origins), origins.device
        rays = self.space.prepare(origins, dirs)
        u_start, u_end, valid, alive = self.fine_samples(rays, n, device, randomized, generator)
        ray_id = torch.nonzero(valid)[:, 0]
        u0, u1 = u_start[valid][:, None], u_end[valid][:, None]
        # Drawn on the generator's device (the trainer's is a CPU one), then moved: same stream on any device.
        frac = torch.rand(u0.shape, generator=generator).to(device) if randomized else 0.5
        flat_rays = (rays[0][ray_id], rays[1][ray_id])
        points = self.space.points(flat_rays, u0 + frac * (u1 - u0))[:, 0]
        delta = self.padded(self.space.lengths(flat_rays, u0, u1)[:, 0], valid)
        if alive is None or not torch.is_grad_enabled():
            with torch.no_grad():
                sigma = self.padded(self.field.density(points), valid)
                alive = log_transmittance(optical_thickness(sigma, delta)) > math.log(TRANSMITTANCE_THRESHOLD)
        if torch.is_grad_enabled():
            # Second pass, with gradients, only where light still arrives (early ray termination).
            alive_flat = alive[valid]
            valid = valid & alive
            points, ray_id = points[alive_flat], ray_id[alive_flat]
            sigma = self.padded(self.field.density(points), valid)
            delta = delta * valid
        w = compositing_weights(sigma, delta)
        needs_colour = w[valid].detach() > COLOUR_WEIGHT_THRESHOLD
        colour = self.field.colour(points[needs_colour], dirs[ray_id[needs_colour]])
        rgb = torch.zeros(len(points), 3, device=device).masked_scatter(needs_colour[:, None], colour)
        out = composite(w, self.padded(rgb, valid), u_start, u_end, sigma, delta)
        if ratio is not None:
            out.rgb = expose(out.rgb, ratio, shutter, self.exposure)
        return out

    def infer_rays(self, origins, dirs, ratio=None, shutter=None) -> Rendered:
        """`render_rays` without gradients at the intervals' midpoints, for rendering (under
        `torch.inference_mode`): the same samples, each pass fused in one loop over the padded
        (B, K) intervals (no gathers to flat samples and back): the coarse density
        (`midpoint_density`), the importance split's new pieces only (`split_density`: whole
        intervals keep their coarse σ), then colour and compositing (`shade`); equal to
        `render_rays` to float rounding."""
        rays = self.space.prepare(origins, dirs)
        u_start, u_end, valid = self.coarse_intervals(rays, len(origins), origins.device)
        if self.importance_samples and valid.any():
            sigma, delta = midpoint_density(*rays, u_start, u_end, valid, self.space, self.field)
            w = compositing_weights(sigma, delta)
            cuts = importance_cuts(u_start, u_end, valid, w, self.importance_samples, False)
            u_start, u_end, valid, owner, whole = split_at(u_start, u_end, valid, cuts)
            fresh = torch.nonzero((valid & ~whole).reshape(-1))[:, 0]
            points, sigma, delta = split_density(
                *rays, u_start, u_end, valid, owner, sigma, fresh, self.space, self.field
            )
        else:
            points, sigma, delta = midpoint_samples(*rays, u_start, u_end, valid, self.space, self.field)
        w = compositing_weights(sigma, delta)
        needs_colour = torch.nonzero((w > COLOUR_WEIGHT_THRESHOLD).reshape(-1))[:, 0]  # never padding: σ = Δ = 0
        rgb, opacity, depth = shade(points, dirs, w, needs_colour, u_start, u_end, sigma, delta, self.field)
        if ratio is not None:
            rgb = expose(rgb, ratio, shutter, self.exposure)
        return Rendered(rgb, opacity, depth, w, u_start, u_end)

    @staticmethod
    def padded(x, valid):
        """Flat per-sample values (N, …) laid out as (B, K, …) by `valid` (B, K), zeros elsewhere."""
        mask = valid.view(valid.shape + (1,) * (x.dim() - 1))
        return torch.zeros(valid.shape + x.shape[1:], device=x.device, dtype=x.dtype).masked_scatter(mask, x)

    def update_occupancy(self, generator=None) -> float:
        """Refresh the occupancy grid from the field's density; returns the occupied fraction."""
        step = self.space.nominal_length(self.n_samples)
        return self.occupancy.update(self.field.density, step, generator)

    @torch.inference_mode()
    def render_chunks(self, origins, dirs, ratio=None, shutter=None, chunk: int = 8192) -> dict:
        """Render many rays without gradients, `chunk` at a time (moved to the model's
        device): dict of rgb (B, 3), opacity (B,), depth (B,) in u, on that device."""
        parts = []
        device = self.occupancy.density.device
        move = lambda x: None if x is None else x.to(device)  # noqa: E731
        for i in range(0, len(origins), chunk):
            sl = slice(i, i + chunk)
            out = self.infer_rays(
                move(origins[sl]),
                move(dirs[sl]),
                move(None if ratio is None else ratio[sl]),
                move(None if shutter is None else shutter[sl]),
            )
            parts.append((out.rgb, out.opacity, out.depth))
        rgb, opacity, depth = (torch.cat(p) for p in zip(*parts))
        return {"rgb": rgb, "opacity": opacity, "depth": depth}
