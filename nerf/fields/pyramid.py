"""A multi-resolution dense grid: dense volumes at `levels` resolutions, features summed.

Conventions: points (N, 3) in [-1, 1]³; `resolution` (X, Y, Z) is the finest level's vertex
count, each coarser level `scale`× fewer per axis (at least 2); all levels are blocks of one
table (in `interp`'s volume layout each, at the offsets of `volumes`), so a lookup is one
sparse product of 8·levels weights per point, and the features are the levels' sum (N, C).
Instant-NGP's multi-resolution idea without hashing: the coarse levels, each seen by many
rays, learn the image's low frequencies quickly while the finest adds the detail that a
single grid at its size learns slowly (each of its vertices seen by few rays).
"""

import torch

from nerf.fields.interp import interpolate, resample_volume, volume_lookup


def level_resolutions(resolution, levels: int, scale: float) -> list[tuple]:
    """Finest first: `resolution`, then each axis ÷ scale per level (at least 2 vertices)."""
    return [tuple(max(2, int(round(r / scale**level))) for r in resolution) for level in range(levels)]


class PyramidFeatures(torch.nn.Module):
    def __init__(self, resolution, components=1, levels=3, scale=2.0, init_scale=0.1, generator=None):
        super().__init__()
        self.levels, self.scale = int(levels), float(scale)
        self.resolution = tuple(int(r) for r in resolution)
        self.level_shapes = level_resolutions(self.resolution, self.levels, self.scale)
        # The coarsest level starts as a single grid does; the finer ones at zero (no detail yet).
        blocks = [torch.zeros(self.rows(shape), components) for shape in self.level_shapes]
        blocks[-1] = init_scale * torch.randn(self.rows(self.level_shapes[-1]), components, generator=generator)
        self.table = torch.nn.Parameter(torch.cat(blocks))

    @staticmethod
    def rows(shape) -> int:
        return shape[0] * shape[1] * shape[2]

    @property
    def volumes(self) -> list[tuple[int, tuple]]:
        """(first row, vertex shape) of each level's block of the table, finest first."""
        out, offset = [], 0
        for shape in self.level_shapes:
            out.append((offset, shape))
            offset += self.rows(shape)
        return out

    @property
    def out_features(self) -> int:
        return self.table.shape[1]

    def forward(self, points):
        index, weight = [], []
        for offset, shape in self.volumes:
            i, w = volume_lookup(points, shape)
            index.append(i + offset)
            weight.append(w)
        return interpolate(self.table, torch.cat(index, 1), torch.cat(weight, 1))

    def parameter_groups(self) -> dict:
        return {"grid": [self.table], "net": []}

    @torch.no_grad()
    def grow(self, resolution):
        """Resample every level to the pyramid of `resolution` (a new parameter: reset the optimiser)."""
        resolution = tuple(int(r) for r in resolution)
        shapes = level_resolutions(resolution, self.levels, self.scale)
        blocks = [
            resample_volume(self.table[offset : offset + self.rows(old)], old, new)
            for (offset, old), new in zip(self.volumes, shapes)
        ]
        self.table = torch.nn.Parameter(torch.cat(blocks))
        self.resolution, self.level_shapes = resolution, shapes
