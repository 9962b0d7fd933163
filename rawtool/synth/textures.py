"""Procedural albedo textures and their bilinear lookup.

Conventions: a texture is an H×W×3 float32 array of linear albedo in [ALBEDO_MIN, ALBEDO_MAX];
it is periodic (it tiles without seams), and is addressed by texture coordinates (u, v) in
[0, 1), u along the width and v along the height, with texel (j, i) centred at
((i + 0.5)/W, (j + 0.5)/H); coordinates outside [0, 1) wrap around. Sizes (radii, periods)
are in texels.

The pattern is "dead leaves" (Lee, Mumford & Huang 2001, "Occlusion models for natural
images"): many overlapping discs whose radii follow the scale-invariant density ∝ r⁻³, with
random colours and a random stacking order, modulated by multi-octave value noise. It has
edges, corners (occlusion T-junctions) and blobs at every scale, which is what SIFT needs.
"""

from functools import cache

import numpy as np

ALBEDO_MIN = 0.04
ALBEDO_MAX = 0.95


def disc_radii(rng, n: int, r_min: float, r_max: float) -> np.ndarray:
    """`n` radii drawn from the density ∝ r⁻³ on [r_min, r_max] (inverse-CDF sampling)."""
    lo, hi = r_min**-2.0, r_max**-2.0
    return (lo - rng.uniform(size=n) * (lo - hi)) ** -0.5


@cache
def disc_offsets(radius: int) -> np.ndarray:
    """The (dy, dx) integer offsets (K×2, read-only) of the texels inside a disc of `radius`."""
    dy, dx = np.mgrid[-radius : radius + 1, -radius : radius + 1]
    inside = dy**2 + dx**2 <= radius**2 + radius  # the +radius rounds the outline
    offsets = np.stack([dy[inside], dx[inside]], axis=-1)
    offsets.flags.writeable = False
    return offsets


def random_colours(rng, n: int) -> np.ndarray:
    """`n` colours (N×3): log-uniform brightness in [ALBEDO_MIN, ALBEDO_MAX] per channel, then
    desaturated towards their mean by a random amount, so both vivid and grey leaves occur."""
    rgb = np.exp(rng.uniform(np.log(ALBEDO_MIN), np.log(ALBEDO_MAX), size=(n, 3)))
    grey = rng.uniform(0.0, 0.8, size=(n, 1))
    return (1 - grey) * rgb + grey * rgb.mean(axis=1, keepdims=True)


def mean_disc_area(r_min: float, r_max: float) -> float:
    """The mean area π E[r²] of a disc with radius density ∝ r⁻³ on [r_min, r_max]."""
    return np.pi * 2 * np.log(r_max / r_min) / (r_min**-2.0 - r_max**-2.0)


def dead_leaves(
    rng, height: int, width: int, r_min: float = 3.0, r_max: float = 64.0, coverage: float = 4.0, n_layers: int = 16
) -> np.ndarray:
    """A periodic H×W×3 dead-leaves image: discs with radii ∝ r⁻³ on [r_min, r_max] whose
    total area is `coverage` × the image area, painted in a random order over a random
    background colour.

    For speed the random order is kept between `n_layers` layers, painted in turn; within a
    layer the discs are painted grouped by integer radius, one vectorised write of disc
    labels per group."""
    n_discs = max(1, int(coverage * height * width / mean_disc_area(r_min, r_max)))
    radii = np.rint(disc_radii(rng, n_discs, r_min, r_max)).astype(np.int64)
    centres = np.stack([rng.integers(0, height, n_discs), rng.integers(0, width, n_discs)], -1)
    layers = rng.integers(0, n_layers, n_discs)
    colours = random_colours(rng, n_discs + 1).astype(np.float32)  # the last is the background
    labels = np.full(height * width, n_discs, dtype=np.int32)
    order = np.lexsort((radii, layers))
    group_keys = layers[order] * (radii.max() + 1) + radii[order]
    group_starts = np.flatnonzero(np.diff(group_keys, prepend=-1))
    for group in np.split(order, group_starts[1:]):
        offsets = disc_offsets(int(radii[group[0]]))
        ys = (centres[group, None, 0] + offsets[None, :, 0]) % height
        xs = (centres[group, None, 1] + offsets[None, :, 1]) % width
        labels[ys * width + xs] = group[:, None]
    return colours[labels].reshape(height, width, 3)


def periodic_upsample_matrix(n_out: int, n_in: int) -> np.ndarray:
    """The n_out×n_in matrix that linearly interpolates a periodic signal of `n_in` samples
    at `n_out` evenly spaced points."""
    position = np.arange(n_out) * n_in / n_out
    left = np.floor(position).astype(np.int64)
    frac = position - left
    matrix = np.zeros((n_out, n_in), dtype=np.float32)
    rows = np.arange(n_out)
    matrix[rows, left % n_in] += 1 - frac
    matrix[rows, (left + 1) % n_in] += frac
    return matrix


def value_noise(rng, height: int, width: int, periods=(3, 6, 12, 24), amplitude: float = 0.5) -> np.ndarray:
    """Periodic multi-octave value noise (H×W float32, zero mean, roughly in ±amplitude):
    per octave, uniform random values on a grid of spacing `period` texels, bilinearly
    interpolated; octaves are weighted equally."""
    noise = np.zeros((height, width), dtype=np.float32)
    for period in periods:
        rows, cols = max(1, round(height / period)), max(1, round(width / period))
        grid = rng.uniform(-1.0, 1.0, size=(rows, cols)).astype(np.float32)
        noise += periodic_upsample_matrix(height, rows) @ grid @ periodic_upsample_matrix(width, cols).T
    return amplitude / len(periods) * noise


def surface_texture(rng, height: int, width: int) -> np.ndarray:
    """The albedo texture of one surface (H×W×3 float32 in [ALBEDO_MIN, ALBEDO_MAX]):
    dead leaves × (1 + value noise), so flat leaves carry fine detail too."""
    leaves = dead_leaves(rng, height, width)
    shade = 1.0 + value_noise(rng, height, width)[..., None]
    return np.clip(leaves * shade, ALBEDO_MIN, ALBEDO_MAX)


def sample_bilinear(texture: np.ndarray, u, v) -> np.ndarray:
    """Bilinear lookup (N×3 float32) of `texture` at texture coordinates u, v (N,),
    wrapping around at the borders."""
    height, width = texture.shape[:2]
    x = np.asarray(u) * width - 0.5
    y = np.asarray(v) * height - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx = (x - x0).astype(np.float32)[:, None]
    fy = (y - y0).astype(np.float32)[:, None]
    x0 = x0.astype(np.int64) % width
    x1 = (x0 + 1) % width
    row0 = (y0.astype(np.int64) % height) * width
    row1 = (row0 + width) % (height * width)
    texels = texture.reshape(-1, 3)
    top = np.take(texels, row0 + x0, axis=0) * (1 - fx) + np.take(texels, row0 + x1, axis=0) * fx
    bottom = np.take(texels, row1 + x0, axis=0) * (1 - fx) + np.take(texels, row1 + x1, axis=0) * fx
    return top * (1 - fy) + bottom * fy
