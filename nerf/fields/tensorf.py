"""TensoRF's vector-matrix (VM) factorisation (Chen et al. 2022) as a feature encoder.

Conventions: points (N, 3) in the cube [-1, 1]³ (field coordinates, see `rays`); the
resolution (X, Y, Z) counts vertices per axis. Each of the three planes XY, XZ, YZ carries
C components and is paired with a line along the remaining axis; a component's value at a
point is plane(a, b) · line(c), and the features are the 3·C values (N, 3C), pair-major.
The three planes are stored as one table (rows of plane XY, then XZ, then YZ, each in
`interp`'s layout), likewise the lines, so a lookup is one `interpolate` call per table.
`grow` resamples them (coarse-to-fine training, TensoRF §4.3).
"""

import torch

from nerf.fields.interp import interpolate, line_lookup, plane_lookup, resample_plane

# (plane axes a, b; line axis c)
PAIRS = ((0, 1, 2), (0, 2, 1), (1, 2, 0))


def plane_shapes(resolution):
    return [(resolution[a], resolution[b]) for a, b, _ in PAIRS]


def line_shapes(resolution):
    return [(resolution[c], 1) for _, _, c in PAIRS]


def block_offsets(shapes) -> list[int]:
    offsets = [0]
    for na, nb in shapes:
        offsets.append(offsets[-1] + na * nb)
    return offsets


def resample_blocks(table, shapes, new_shapes):
    """A table of stacked plane blocks resampled block by block."""
    offsets = block_offsets(shapes)
    return torch.cat(
        [resample_plane(table[offsets[i] : offsets[i + 1]], shapes[i], new_shapes[i]) for i in range(len(shapes))]
    )


class VMFeatures(torch.nn.Module):
    def __init__(self, resolution, components: int = 16, init_scale: float = 0.1, generator=None):
        super().__init__()
        self.resolution = tuple(int(r) for r in resolution)
        self.components = components
        rows = block_offsets(plane_shapes(self.resolution))[-1]
        lines = block_offsets(line_shapes(self.resolution))[-1]
        self.planes = torch.nn.Parameter(init_scale * torch.randn(rows, components, generator=generator))
        self.lines = torch.nn.Parameter(init_scale * torch.randn(lines, components, generator=generator))

    @property
    def out_features(self) -> int:
        return 3 * self.components

    def lookups(self, points):
        """Plane and line (index, weight) of every point, rows (point, pair): (3N, 4), (3N, 2)."""
        r, dev = self.resolution, points.device
        a, b, c = (torch.tensor([p[i] for p in PAIRS], device=dev) for i in range(3))
        res = torch.tensor(r, device=dev)
        p_off = torch.tensor(block_offsets(plane_shapes(r))[:3], device=dev)
        l_off = torch.tensor(block_offsets(line_shapes(r))[:3], device=dev)
        plane_idx, plane_w = plane_lookup(points[:, a], points[:, b], res[a], res[b])
        line_idx, line_w = line_lookup(points[:, c], res[c])
        plane_idx = plane_idx + p_off[:, None]
        line_idx = line_idx + l_off[:, None]
        return plane_idx.flatten(0, 1), plane_w.flatten(0, 1), line_idx.flatten(0, 1), line_w.flatten(0, 1)

    def forward(self, points):
        pi, pw, li, lw = self.lookups(points)
        out = interpolate(self.planes, pi, pw) * interpolate(self.lines, li, lw)
        return out.reshape(len(points), self.out_features)

    def parameter_groups(self) -> dict:
        return {"grid": [self.planes, self.lines], "net": []}

    @torch.no_grad()
    def grow(self, resolution):
        """Resample planes and lines to `resolution` (new parameters: reset the optimiser)."""
        new, old = tuple(int(r) for r in resolution), self.resolution
        self.planes = torch.nn.Parameter(resample_blocks(self.planes, plane_shapes(old), plane_shapes(new)))
        self.lines = torch.nn.Parameter(resample_blocks(self.lines, line_shapes(old), line_shapes(new)))
        self.resolution = new
