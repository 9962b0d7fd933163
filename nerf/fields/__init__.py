"""Radiance fields: maps from points in the cube [-1, 1]³ to density and linear colour.

A `Field` pairs a density encoder with a colour encoder, each one of `ENCODERS` (a dense
grid, a dense multi-resolution grid, TensoRF's VM factorisation, a hash grid), and a
`ColourHead`. `density(points)` gives σ (N,), `colour(points, dirs)` linear colour (N, 3);
they are separate calls so that colour is evaluated only where a sample's compositing weight
matters (TensoRF's trick).
`resolution` (X, Y, Z) is the colour encoder's; the density encoder runs at
`density_ratio` × that (a number, or one per axis). `grow(resolution)` resamples both (coarse-to-fine);
`parameter_groups()` splits the 'density' and colour 'grid' tables from 'net' weights (each
with its own learning rate).

Choice of the default, measured on this project's 2-core Xeon (torch 2.13, float32, one
thread while the other core was busy with other jobs, load average ~2; forward + backward of
100k random points; `benchmarks/nerf_speed.py --fields` reprints it):

| encoder (resolution)               | density fwd+bwd | colour fwd+bwd (16·3 / 12 / 16 ch.) |
|------------------------------------|-----------------|--------------------------------------|
| VM (256, 192, 128), 8 components   | 228 ms          | 314 ms                               |
| dense grid (128, 96, 64), 1 ch.    | 34 ms           | 163 ms (12 ch.)                      |
| dense grid (256, 192, 128), 1 ch.  | 53 ms           | 418 ms (12 ch.)                      |
| hash grid (16 levels, 2^19)        | 1489 ms         | 1359 ms                              |
| `grid_sample` VM, 48 ch., 6 lookups| —               | 3600 ms (131k points, two threads)   |

Density is needed at every sample and colour only at the few with weight > 1e-4; what decides
is error against training time, measured with `benchmarks/nerf_speed.py` (demo preset, 21
noisy 240×180 views, true poses, 2 threads, held-out affine-aligned sRGB PSNR):

| colour encoder                         | steps/s | after 60 s | after 90 s |
|----------------------------------------|---------|------------|------------|
| VM (256, 192, 128), 16 components      | ~4      | 21.0 dB    | 21.5 dB    |
| dense grid (256, 192, 64), 3 channels  | ~9      | 22.1 dB    | —          |

(both on the scene before synth had a lens PSF, where even the clean demosaic scores 21.7 dB;
with the PSF the dense grid reaches 28.8 dB after 60 s and 30.3 dB after 180 s with COLMAP's
poses.) The VM's backward pass is a 16-channel scatter of 12 lookups per sample, the dense
grid's a 3-channel scatter of 8; the VM generalises no better in 3 minutes. So the default is
a dense density grid at half resolution (one channel) and a dense RGB grid at full
resolution, coloured through a 3×3 linear head and exp (view-independent, `sh_degree` 0).
The multi-resolution grid (`pyramid`) gained 0.4 dB on clean LLFF fern at 1300 steps for ~1.2×
the step time and nothing on its dark version (README, `rawtool train`): not the default.
"""

import torch

from nerf.fields.grid import GridFeatures
from nerf.fields.hashgrid import HashFeatures
from nerf.fields.heads import ColourHead, density_activation
from nerf.fields.pyramid import PyramidFeatures
from nerf.fields.tensorf import VMFeatures

ENCODERS = {"grid": GridFeatures, "pyramid": PyramidFeatures, "vm": VMFeatures, "hash": HashFeatures}


def scaled(resolution, ratio) -> tuple:
    """`resolution` × `ratio` (a number, or one per axis), at least 2 per axis."""
    ratios = ratio if isinstance(ratio, (tuple, list)) else (ratio,) * len(resolution)
    return tuple(max(2, int(round(r * q))) for r, q in zip(resolution, ratios))


def make_encoder(name: str, resolution, components: int, generator=None, **options):
    if name not in ENCODERS:
        raise ValueError(f"unknown encoder {name!r}; expected one of {', '.join(ENCODERS)}")
    return ENCODERS[name](resolution, components, generator=generator, **options)


class Field(torch.nn.Module):
    def __init__(
        self,
        resolution=(256, 192, 128),
        density: str = "grid",
        colour: str = "vm",
        density_components: int = 1,
        colour_components: int = 16,
        density_ratio=0.5,
        sh_degree: int = 0,
        colour_activation: str = "exp",
        density_shift: float = -4.0,
        density_scale: float = 100.0,
        density_options=None,
        colour_options=None,
        generator=None,
    ):
        super().__init__()
        self.resolution = tuple(int(r) for r in resolution)
        self.density_ratio, self.density_shift, self.density_scale = density_ratio, density_shift, density_scale
        self.density_encoder = make_encoder(
            density, scaled(self.resolution, density_ratio), density_components, generator, **(density_options or {})
        )
        if density in ("grid", "pyramid"):
            with torch.no_grad():
                self.density_encoder.table.zero_()  # uniform initial fog
        self.colour_encoder = make_encoder(
            colour, self.resolution, colour_components, generator, **(colour_options or {})
        )
        self.head = ColourHead(self.colour_encoder.out_features, sh_degree, colour_activation, generator)

    def density(self, points):
        """σ = scale · softplus(Σ density features + shift) (N,)."""
        raw = self.density_encoder(points).sum(-1)
        return density_activation(raw, self.density_shift, self.density_scale)

    def colour(self, points, dirs):
        return self.head(self.colour_encoder(points), dirs)

    def parameter_groups(self) -> dict:
        d, c = self.density_encoder.parameter_groups(), self.colour_encoder.parameter_groups()
        return {"density": d["grid"], "grid": c["grid"], "net": d["net"] + c["net"] + list(self.head.parameters())}

    def grow(self, resolution):
        self.resolution = tuple(int(r) for r in resolution)
        self.density_encoder.grow(scaled(self.resolution, self.density_ratio))
        self.colour_encoder.grow(self.resolution)


def make_field(resolution, generator=None, **options) -> Field:
    """A `Field` at `resolution` with the given options (see `Field`)."""
    return Field(resolution, generator=generator, **options)
