"""The ray caster: first hits, view-independent shading and supersampled pixel integrals.

Conventions: see `cameras` (axes, pixel centres, rays whose parameter t is z-depth) and
`world` (primitives). Images are H×W×3 float32 linear sRGB radiance, depths H×W float32
z-depths along the camera's +z axis. A ray that hits nothing has radiance 0 and depth inf
(the layouts of `world.make_world` leave no such rays). Shading is Lambertian and
view-independent: albedo × texture × (ambient + directional × max(0, n·l)); emitters add
their constant radiance and light nothing.
"""

import numpy as np

from rawtool.raw import kernels
from rawtool.synth.cameras import camera_rays
from rawtool.synth.textures import sample_bilinear

LUMINANCE_WEIGHTS = np.array([0.2126, 0.7152, 0.0722])  # ITU-R BT.709 / sRGB


def luminance(rgb) -> np.ndarray:
    """Relative luminance Y of linear sRGB (…×3 → …)."""
    return np.asarray(rgb) @ LUMINANCE_WEIGHTS


def subpixel_offsets(supersample: int) -> np.ndarray:
    """The centres (S×2, S = supersample², (du, dv) from the pixel centre) of a
    supersample × supersample grid of equal cells over the pixel: a stratified sample."""
    steps = (np.arange(supersample) + 0.5) / supersample - 0.5
    dv, du = np.meshgrid(steps, steps, indexing="ij")
    return np.stack([du.ravel(), dv.ravel()], axis=-1)


def rays_near_sphere(origin, unit_dirs, centre, radius: float):
    """The rays (origin, unit_dirs N×3) that may meet the sphere (centre, radius): an index
    array, or slice(None) for all of them."""
    to_centre = np.asarray(centre) - origin
    distance_sq = to_centre @ to_centre
    if distance_sq <= radius**2:
        return slice(None)
    along = unit_dirs @ to_centre
    return np.flatnonzero((along > 0) & (distance_sq - along**2 <= radius**2))


def first_hit(primitives, origin, dirs) -> tuple[np.ndarray, np.ndarray]:
    """The nearest hit of rays (origin, dirs N×3) among `primitives`: ray parameters t (N,),
    inf for a miss, and the primitive indices (N,), -1 for a miss. Each primitive is tested
    only against the rays that meet its bounding sphere."""
    unit_dirs = dirs / np.sqrt(np.einsum("ij,ij->i", dirs, dirs))[:, None]
    t_best = np.full(len(dirs), np.inf)
    index = np.full(len(dirs), -1)
    for k, primitive in enumerate(primitives):
        rays = rays_near_sphere(origin, unit_dirs, *primitive.bounds())
        t = primitive.intersect(origin, dirs[rays])
        closer = t < t_best[rays]
        rays = np.flatnonzero(closer) if isinstance(rays, slice) else rays[closer]
        t_best[rays], index[rays] = t[closer], k
    return t_best, index


def diffuse_radiance(world, surface, points) -> np.ndarray:
    """Lambertian radiance (N×3) leaving `surface` at `points` under the world's light."""
    normals, u, v = surface.surface(points)
    irradiance = world.ambient + world.directional * np.maximum(normals @ world.light_direction, 0.0)
    albedo = surface.albedo * sample_bilinear(surface.texture, u, v)
    return albedo * irradiance[:, None]


def shade(world, origin, dirs, t, index) -> np.ndarray:
    """Radiance (N×3 float32) along rays whose first hits are (t, index) from `first_hit`
    over `world.surfaces + world.emitters`."""
    rgb = np.zeros((len(dirs), 3), dtype=np.float32)
    n_surfaces = len(world.surfaces)
    for k, primitive in enumerate(world.surfaces + world.emitters):
        rays = np.flatnonzero(index == k)
        if len(rays) == 0:
            continue
        if k < n_surfaces:
            points = origin + t[rays, None] * np.take(dirs, rays, axis=0)
            rgb[rays] = diffuse_radiance(world, primitive, points)
        else:
            rgb[rays] = primitive.radiance
    return rgb


def render_rows(world, camera, offsets, rows: slice) -> tuple:
    """`render_view`'s (rgb, depth, coverage) of image `rows` with sub-pixel `offsets`."""
    primitives = world.surfaces + world.emitters
    origin, dirs = camera_rays(camera, offsets, rows)
    shape = dirs.shape[:2]
    dirs = dirs.reshape(-1, 3)
    t, index = first_hit(primitives, origin, dirs)
    rgb = shade(world, origin, dirs, t, index).reshape(*shape, -1, 3)
    _, centre_dirs = camera_rays(camera, np.zeros((1, 2)), rows)
    depth, _ = first_hit(primitives, origin, centre_dirs.reshape(-1, 3))
    hit = (index >= 0).reshape(*shape, -1)
    return rgb.mean(axis=2), depth.reshape(shape).astype(np.float32), hit.mean(axis=2).astype(np.float32)


def render_view(world, camera, supersample: int = 2, coverage: bool = False, band_rays: int = 1 << 20) -> tuple:
    """The clean view of `world` from `camera`: (rgb H×W×3, the mean radiance of
    supersample² stratified sub-pixel rays per pixel; depth H×W, the z-depth of the first
    hit of each pixel-centre ray, inf where it hits nothing), both float32; with `coverage`
    also the fraction (H×W float32) of each pixel's sub-pixel rays that hit a surface or an
    emitter (the foreground of a scene with nothing behind its objects). Rendered in bands of
    rows of about `band_rays` rays each, one per thread at a time (`kernels.in_bands`), so
    memory stays bounded at any image size (a 12 MP view at once held ~7 GB)."""
    offsets = subpixel_offsets(supersample)
    rows = max(1, band_rays // (camera.width * len(offsets)))
    bands = [slice(r, min(r + rows, camera.height)) for r in range(0, camera.height, rows)]
    parts = kernels.in_bands(
        lambda a, b: [render_rows(world, camera, offsets, band) for band in bands[a:b]], 0, len(bands)
    )
    rgb, depth, hit = (np.concatenate([band[k] for part in parts for band in part]) for k in range(3))
    return (rgb, depth, hit) if coverage else (rgb, depth)
