"""A multiresolution hash encoding (Müller et al. 2022, Instant-NGP) in pure torch.

Conventions: points (N, 3) in [-1, 1]³. L levels of resolutions growing geometrically from
`base_resolution` to the finest of `resolution`; each level a table of 2^log2_table rows of
F features (dense indexing where the level fits, hashing with Instant-NGP's primes
otherwise), all levels in one table. The L·F interpolated values go through a
one-hidden-layer MLP to C features (N, C). Multi-resolution by construction: `grow` keeps
the tables and only records the resolution.
"""

import math

import torch

from nerf.fields.heads import seeded_linear
from nerf.fields.interp import interpolate, volume_lookup

PRIMES = (1, 2654435761, 805459861)


def level_resolutions(base: int, finest: int, levels: int) -> list[int]:
    growth = math.exp((math.log(finest) - math.log(base)) / max(levels - 1, 1))
    return [int(math.floor(base * growth**level)) for level in range(levels)]


def hashed_lookup(points, resolution: int, table_size: int):
    """Index (N, 8) into a level's table (dense when it fits, else spatially hashed) and weights."""
    index, weight = volume_lookup(points, (resolution,) * 3)
    if resolution**3 <= table_size:
        return index, weight
    k = index % resolution
    j = (index // resolution) % resolution
    i = index // (resolution * resolution)
    hashed = (i * PRIMES[0]) ^ (j * PRIMES[1]) ^ (k * PRIMES[2])
    return hashed % table_size, weight


class HashFeatures(torch.nn.Module):
    def __init__(
        self,
        resolution,
        components: int = 16,
        levels: int = 16,
        features: int = 2,
        log2_table: int = 19,
        base_resolution: int = 16,
        hidden: int = 64,
        generator=None,
    ):
        super().__init__()
        self.resolution = tuple(int(r) for r in resolution)
        self.levels = level_resolutions(base_resolution, max(self.resolution), levels)
        self.table_size = 2**log2_table
        self.table = torch.nn.Parameter(
            (torch.rand(levels * self.table_size, features, generator=generator) * 2 - 1) * 1e-4
        )
        self.mlp = torch.nn.Sequential(
            seeded_linear(levels * features, hidden, generator),
            torch.nn.ReLU(),
            seeded_linear(hidden, components, generator),
        )

    @property
    def out_features(self) -> int:
        return self.mlp[-1].out_features

    def forward(self, points):
        idx, wts = [], []
        for level, res in enumerate(self.levels):
            index, weight = hashed_lookup(points, res, self.table_size)
            idx.append(index + level * self.table_size)
            wts.append(weight)
        n, width = len(points), len(self.levels) * self.table.shape[1]
        index = torch.stack(idx, 1).reshape(n * len(self.levels), 8)
        weight = torch.stack(wts, 1).reshape(n * len(self.levels), 8)
        return self.mlp(interpolate(self.table, index, weight).reshape(n, width))

    def parameter_groups(self) -> dict:
        return {"grid": [self.table], "net": list(self.mlp.parameters())}

    def grow(self, resolution):
        """Record the new resolution; the hash levels already span it."""
        self.resolution = tuple(int(r) for r in resolution)
