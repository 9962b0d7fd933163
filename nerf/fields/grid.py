"""A dense voxel grid of features (DVGO / Plenoxels style), trilinearly interpolated.

Conventions: points (N, 3) in the cube [-1, 1]³; the resolution (X, Y, Z) counts vertices;
the table is (X·Y·Z, C) in `interp`'s volume layout; features (N, C).
"""

import torch

from nerf.fields.interp import interpolate, resample_volume, trilinear, trilinear_eager, volume_lookup


class GridFeatures(torch.nn.Module):
    def __init__(self, resolution, components: int = 1, init_scale: float = 0.1, generator=None):
        super().__init__()
        self.resolution = tuple(int(r) for r in resolution)
        n = self.resolution[0] * self.resolution[1] * self.resolution[2]
        self.table = torch.nn.Parameter(init_scale * torch.randn(n, components, generator=generator))
        # The vertex counts as a tensor for compiled loops: a value read at run time, so that a
        # grown grid does not compile them again (Python ints on a module are traced as constants).
        self.register_buffer("vertices", torch.tensor(self.resolution), persistent=False)

    @property
    def volumes(self) -> list[tuple[int, tuple]]:
        """(first row, vertex shape) of the table's one volume."""
        return [(0, self.resolution)]

    @property
    def out_features(self) -> int:
        return self.table.shape[1]

    def forward(self, points):
        if torch.compiler.is_compiling():  # traced into a compiled render loop (`model.midpoint_density`)
            return trilinear_eager(self.table, points, *self.vertices)
        if not torch.is_grad_enabled():  # rendering and training's no-gradient passes: one fused loop
            return trilinear(self.table, points, *self.vertices)
        index, weight = volume_lookup(points, self.resolution)
        return interpolate(self.table, index, weight)

    def parameter_groups(self) -> dict:
        return {"grid": [self.table], "net": []}

    @torch.no_grad()
    def grow(self, resolution):
        """Resample the table to `resolution` (a new parameter: reset the optimiser)."""
        resolution = tuple(int(r) for r in resolution)
        self.table = torch.nn.Parameter(resample_volume(self.table, self.resolution, resolution))
        self.resolution = resolution
        self.vertices = torch.tensor(resolution, device=self.table.device)
