"""The ray caster: first hits, view-independent shading and supersampled pixel integrals.

Conventions: see `cameras` (axes, pixel centres, rays whose parameter t is z-depth) and
`world` (primitives). Images are H×W×3 float32 linear sRGB radiance, depths H×W float32
z-depths along the camera's +z axis. A ray that hits nothing has radiance 0 and depth inf
(the layouts of `world.make_world` leave no such rays). Shading is Lambertian and
view-independent: albedo × texture × (ambient + directional × max(0, n·l)); emitters add
their constant radiance and light nothing.
"""

import numpy as np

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


def render_view(world, camera, supersample: int = 2, coverage: bool = False) -> tuple:
    """The clean view of `world` from `camera`: (rgb H×W×3, the mean radiance of
    supersample² stratified sub-pixel rays per pixel; depth H×W, the z-depth of the first
    hit of each pixel-centre ray, inf where it hits nothing), both float32; with `coverage`
    also the fraction (H×W float32) of each pixel's sub-pixel rays that hit a surface or an
    emitter (the foreground of a scene with nothing behind its objects)."""
    primitives = world.surfaces + world.emitters
    origin, dirs = camera_rays(camera, subpixel_offsets(supersample))
    dirs = dirs.reshape(-1, 3)
    t, index = first_hit(primitives, origin, dirs)
    rgb = shade(world, origin, dirs, t, index).reshape(camera.height, camera.width, -1, 3)
    _, centre_dirs = camera_rays(camera, np.zeros((1, 2)))
    depth, _ = first_hit(primitives, origin, centre_dirs.reshape(-1, 3))
    out = (rgb.mean(axis=2), depth.reshape(camera.height, camera.width).astype(np.float32))
    if coverage:
        hit = (index >= 0).reshape(camera.height, camera.width, -1)
        out = (*out, hit.mean(axis=2).astype(np.float32))
    return out
