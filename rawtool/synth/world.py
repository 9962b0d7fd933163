"""Scene descriptions: textured diffuse primitives, emissive spheres, a light, and the layouts.

Conventions: the world frame and units are those of `cameras` (metres, right-handed, +z up,
look-at centre at the origin). A ray batch is (origin (3,), dirs N×3) with unnormalised
directions; `intersect` returns the ray parameter t (N,) of a primitive's first hit with
t > T_MIN, inf where the ray misses it. `surface(points)` gives, at hit points (N×3), unit
normals (N×3) and texture coordinates u, v (N,) into the primitive's `texture` (see
`textures`). Rotations are 3×3 local-to-world matrices. Radiance is linear sRGB; `albedo`
is an RGB scale on the texture. Shading (in `render`) is view-independent: Lambertian
albedo × texture × (ambient + directional × max(0, n·l)); emitters have constant radiance.

Layouts (see `make_world`): "forward" is a textured floor (z = -1) and back wall (y = 3)
with 4-6 objects between y = -1.4 and y = 2, in front of `cameras.forward_facing_cameras`;
"360" is a closed textured room x, y ∈ [-6, 6], z ∈ [-1, 4] with 4-6 objects standing over
floor points within 1.6 m of the z axis, around which `cameras.orbit_cameras` circle; "object"
(the supplement's Lego scene, §5.3) is 3-5 objects within 0.8 m of the z axis and nothing
else (rays that miss them see black), seen by `cameras.hemisphere_cameras`. Object centres lie
between the floor and z = 0.5; emitters float in free space near the objects.
"""

from dataclasses import dataclass, field

import numpy as np

from rawtool.synth import cameras, render
from rawtool.synth.textures import surface_texture

T_MIN = 1e-6
FLOOR_Z = -1.0
OBJECT_TEXEL = 0.01  # metres per texel on objects
MAX_TRIES = 10000
LIGHT_DIRECTION = np.array([-0.35, -0.55, 1.0]) / np.linalg.norm([-0.35, -0.55, 1.0])


@dataclass(frozen=True)
class Layout:
    """A layout's room (box [room_low, room_high], the faces kept as (axis, side 0 = low /
    1 = high), texel size in metres) and the box in which emitters are placed."""

    room_low: tuple
    room_high: tuple
    faces: tuple
    room_texel: float
    emitter_low: tuple
    emitter_high: tuple


LAYOUTS = {
    "forward": Layout(
        (-5.0, -2.0, FLOOR_Z), (5.0, 3.0, 3.0), ((2, 0), (1, 1)), 0.0125, (-2.0, -1.2, -0.8), (2.0, 2.5, 1.0)
    ),
    "360": Layout(
        (-6.0, -6.0, FLOOR_Z),
        (6.0, 6.0, 4.0),
        ((0, 0), (0, 1), (1, 0), (1, 1), (2, 0), (2, 1)),
        0.02,
        (-2.0, -2.0, -0.8),
        (2.0, 2.0, 1.2),
    ),
    "object": Layout((-1.0, -1.0, FLOOR_Z), (1.0, 1.0, 0.5), (), 0.02, (-1.2, -1.2, -0.8), (1.2, 1.2, 0.8)),
}


def ray_sphere(origin, dirs, centre, radius: float) -> np.ndarray:
    """The first ray parameter t > T_MIN where rays (origin, dirs) meet a sphere; inf if none."""
    oc = np.asarray(origin) - centre
    a = np.einsum("ij,ij->i", dirs, dirs)
    b = dirs @ oc
    c = oc @ oc - radius**2
    disc = b**2 - a * c
    root = np.sqrt(np.maximum(disc, 0.0))
    near, far = (-b - root) / a, (-b + root) / a
    t = np.where(near > T_MIN, near, np.where(far > T_MIN, far, np.inf))
    return np.where(disc >= 0, t, np.inf)


@dataclass
class Plane:
    """An infinite two-sided plane through `origin` spanned by orthonormal `u_axis`, `v_axis`;
    its normal (used for shading from either side) is u_axis × v_axis. The texture covers
    `extent` (metres along u, v) from `origin` and repeats beyond it."""

    origin: np.ndarray
    u_axis: np.ndarray
    v_axis: np.ndarray
    extent: tuple
    texture: np.ndarray
    albedo: np.ndarray

    @property
    def normal(self) -> np.ndarray:
        """The unit normal u_axis × v_axis."""
        return np.cross(self.u_axis, self.v_axis)

    def intersect(self, origin, dirs) -> np.ndarray:
        """Ray parameters t of the hits (inf where parallel or behind)."""
        denom = dirs @ self.normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((self.origin - origin) @ self.normal) / denom
        return np.where(np.isfinite(t) & (t > T_MIN), t, np.inf)

    def surface(self, points):
        """Normals and planar texture coordinates at points on the plane."""
        offset = points - self.origin
        normals = np.broadcast_to(self.normal, points.shape)
        return normals, offset @ self.u_axis / self.extent[0], offset @ self.v_axis / self.extent[1]

    def bounds(self):
        """The bounding sphere (centre, radius): infinite."""
        return self.origin, np.inf


@dataclass
class Sphere:
    """A sphere with a latitude-longitude texture whose poles lie on its local ±z axis."""

    centre: np.ndarray
    radius: float
    rotation: np.ndarray
    texture: np.ndarray
    albedo: np.ndarray

    def intersect(self, origin, dirs) -> np.ndarray:
        """Ray parameters t of the first hits."""
        return ray_sphere(origin, dirs, self.centre, self.radius)

    def surface(self, points):
        """Outward normals; u = longitude / 2π + 1/2, v = colatitude / π (local frame)."""
        normals = (points - self.centre) / self.radius
        local = normals @ self.rotation
        u = np.arctan2(local[:, 1], local[:, 0]) / (2 * np.pi) + 0.5
        v = np.arccos(np.clip(local[:, 2], -1.0, 1.0)) / np.pi
        return normals, u, v

    def bounds(self):
        """The bounding sphere (centre, radius)."""
        return self.centre, self.radius

    def texture_shape(self, texel: float) -> tuple[int, int]:
        """The (height, width) of a lat-long texture with `texel` metres per texel at the equator."""
        width = int(round(2 * np.pi * self.radius / texel))
        return width // 2, width


@dataclass
class Box:
    """A box with half-sizes `half_size` along the columns of `rotation`. Its texture is a
    3×2 grid of square tiles, one per face, each spanning the box's largest dimension, so
    texels are square on every face."""

    centre: np.ndarray
    rotation: np.ndarray
    half_size: np.ndarray
    texture: np.ndarray
    albedo: np.ndarray

    def intersect(self, origin, dirs) -> np.ndarray:
        """Ray parameters t of the first hits (slab method in the box frame)."""
        o_local = (np.asarray(origin) - self.centre) @ self.rotation
        d_local = dirs @ self.rotation
        with np.errstate(divide="ignore", invalid="ignore"):
            t_low = (-self.half_size - o_local) / d_local
            t_high = (self.half_size - o_local) / d_local
        near, far = np.fmin(t_low, t_high), np.fmax(t_low, t_high)  # fmin/fmax skip 0/0's nan
        t_enter = np.maximum(np.maximum(near[:, 0], near[:, 1]), near[:, 2])
        t_exit = np.minimum(np.minimum(far[:, 0], far[:, 1]), far[:, 2])
        t = np.where(t_enter > T_MIN, t_enter, t_exit)
        return np.where((t_enter <= t_exit) & (t > T_MIN), t, np.inf)

    def surface(self, points):
        """Outward face normals and tile texture coordinates."""
        local = (points - self.centre) @ self.rotation
        axis = np.argmax(np.abs(local) / self.half_size, axis=1)
        rows = np.arange(len(points))
        side = local[rows, axis] > 0
        normals = self.rotation[:, axis].T * np.where(side, 1.0, -1.0)[:, None]
        scale = 2 * self.half_size.max()
        s = (local[rows, (axis + 1) % 3] + 0.5 * scale) / scale
        t = (local[rows, (axis + 2) % 3] + 0.5 * scale) / scale
        face = 2 * axis + side
        return normals, (face % 3 + s) / 3, (face // 3 + t) / 2

    def bounds(self):
        """The bounding sphere (centre, radius)."""
        return self.centre, float(np.linalg.norm(self.half_size))

    def texture_shape(self, texel: float) -> tuple[int, int]:
        """The (height, width) of the 3×2-tile texture with `texel` metres per texel."""
        tile = int(round(2 * self.half_size.max() / texel))
        return 2 * tile, 3 * tile


@dataclass
class Emitter:
    """A small sphere of constant radiance `radiance` (RGB), not shaded."""

    centre: np.ndarray
    radius: float
    radiance: np.ndarray

    def intersect(self, origin, dirs) -> np.ndarray:
        """Ray parameters t of the first hits."""
        return ray_sphere(origin, dirs, self.centre, self.radius)

    def bounds(self):
        """The bounding sphere (centre, radius)."""
        return self.centre, self.radius


@dataclass
class World:
    """Diffuse `surfaces` (Plane, Sphere, Box), `emitters`, and a directional light:
    `light_direction` (unit, towards the light), `ambient` and `directional` strengths.
    `reference_radiance` is the median diffuse luminance seen by the layout's reference
    views, the unit of the emitters' gains."""

    surfaces: list
    emitters: list = field(default_factory=list)
    light_direction: np.ndarray = field(default_factory=LIGHT_DIRECTION.copy)
    ambient: float = 0.35
    directional: float = 0.65
    reference_radiance: float = float("nan")
    layout: str = "custom"


def room_face(rng, low, high, axis: int, side: int, texel: float) -> Plane:
    """The inward-facing textured plane of face (`axis`, `side` 0 = low / 1 = high) of the
    box [low, high], its texture covering the face at `texel` metres per texel."""
    low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    a, b = (axis + 1) % 3, (axis + 2) % 3  # e_a × e_b = e_axis
    u, v = (a, b) if side == 0 else (b, a)
    origin = low.copy()
    origin[axis] = high[axis] if side else low[axis]
    extent = (high[u] - low[u], high[v] - low[v])
    size = [max(8, int(round(e / texel))) for e in extent]
    return Plane(
        origin=origin,
        u_axis=np.eye(3)[u],
        v_axis=np.eye(3)[v],
        extent=extent,
        texture=surface_texture(rng, size[1], size[0]),
        albedo=random_albedo(rng),
    )


def random_albedo(rng) -> np.ndarray:
    """An RGB albedo scale near grey, in [0.75, 1]."""
    return rng.uniform(0.75, 1.0, size=3)


def yaw_rotation(angle: float) -> np.ndarray:
    """The rotation by `angle` radians about +z."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def random_rotation(rng) -> np.ndarray:
    """A uniformly random rotation (QR of a Gaussian matrix, sign-fixed, det +1)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def random_sphere(rng, xy) -> Sphere:
    """An untextured sphere of radius 0.25-0.55 m over floor point `xy`, resting on the
    floor or floating up to z = 0.5, with a random texture orientation."""
    radius = rng.uniform(0.25, 0.55)
    centre = np.array([*xy, rng.uniform(FLOOR_Z + radius, 0.5)])
    return Sphere(centre=centre, radius=radius, rotation=random_rotation(rng), texture=None, albedo=random_albedo(rng))


def random_box(rng, xy) -> Box:
    """An untextured box of half-sizes 0.15-0.4 × 0.15-0.4 × 0.2-0.6 m resting on the floor
    over floor point `xy`, with a random yaw."""
    half = np.array([rng.uniform(0.15, 0.4), rng.uniform(0.15, 0.4), rng.uniform(0.2, 0.6)])
    return Box(
        centre=np.array([*xy, FLOOR_Z + half[2]]),
        rotation=yaw_rotation(rng.uniform(0, np.pi)),
        half_size=half,
        texture=None,
        albedo=random_albedo(rng),
    )


def is_clear(bounds, others, gap: float = 0.1) -> bool:
    """Whether a bounding sphere (centre, radius) keeps `gap` from those of `others`."""
    centre, radius = bounds
    return all(np.linalg.norm(centre - c) >= radius + r + gap for c, r in (o.bounds() for o in others))


def place_objects(rng, n: int, propose_xy) -> list:
    """`n` ≥ 2 non-overlapping random spheres and boxes (at least one of each), the k-th over
    floor point `propose_xy(rng, k)`."""
    makers = (random_sphere, random_box)
    kinds = rng.permutation(np.concatenate([[0, 1], rng.integers(0, 2, n - 2)]))
    objects = []
    for index, kind in enumerate(kinds):
        for _ in range(MAX_TRIES):
            candidate = makers[kind](rng, propose_xy(rng, index))
            if is_clear(candidate.bounds(), objects):
                candidate.texture = surface_texture(rng, *candidate.texture_shape(OBJECT_TEXEL))
                objects.append(candidate)
                break
        else:
            raise RuntimeError(f"could not place object {index} without overlap")
    return objects


def forward_objects(rng) -> list:
    """4-6 objects at distinct depths, one per band of y in [-1.4, 2], each within the
    central 70 % of the default forward view's width at its depth."""
    n = int(rng.integers(4, 7))
    bands = np.linspace(-1.4, 2.0, n + 1)

    def propose_xy(rng, index):
        y = rng.uniform(bands[index], bands[index + 1])
        half_width = 0.7 * (y - cameras.FORWARD_EYE[1]) * np.tan(np.deg2rad(cameras.DEFAULT_FOV_DEG) / 2)
        return rng.uniform(-half_width, half_width), y

    return place_objects(rng, n, propose_xy)


def orbit_objects(rng) -> list:
    """4-6 objects over floor points within 1.6 m of the z axis."""

    def propose_xy(rng, index):
        angle, distance = rng.uniform(0, 2 * np.pi), 1.6 * np.sqrt(rng.uniform())
        return distance * np.cos(angle), distance * np.sin(angle)

    return place_objects(rng, int(rng.integers(4, 7)), propose_xy)


def object_objects(rng) -> list:
    """3-5 objects over floor points within 0.8 m of the z axis (a compact cluster)."""

    def propose_xy(rng, index):
        angle, distance = rng.uniform(0, 2 * np.pi), 0.8 * np.sqrt(rng.uniform())
        return distance * np.cos(angle), distance * np.sin(angle)

    return place_objects(rng, int(rng.integers(3, 6)), propose_xy)


CAMERAS = {
    "forward": cameras.forward_facing_cameras,
    "360": cameras.orbit_cameras,
    "object": cameras.hemisphere_cameras,
}
OBJECTS = {"forward": forward_objects, "360": orbit_objects, "object": object_objects}


def reference_cameras(layout: str) -> list:
    """Four small views of the layout: they measure its typical diffuse radiance and must
    see every emitter."""
    return CAMERAS[layout](4, 64, 48)


def is_visible(world: World, eye, centre, radius: float) -> bool:
    """Whether the segment from `eye` to the near side of a sphere at `centre` is unoccluded."""
    direction = (centre - eye)[None]
    t, _ = render.first_hit(world.surfaces, eye, direction)
    return bool(t[0] > 1.0 - radius / np.linalg.norm(direction))


def in_image(camera, point, margin: float = 0.1) -> bool:
    """Whether `point` projects in front of `camera`, at least `margin` × the image size
    inside its borders."""
    uv, z = cameras.project(camera, point)
    size = np.array([camera.width, camera.height])
    return bool(z[0] > 0 and np.all((uv[0] > margin * size) & (uv[0] < (1 - margin) * size)))


def random_emitters(rng, world: World, objects, n: int, gain_range, views) -> list:
    """`n` emitters of radius 0.04-0.08 m in the layout's emitter box, clear of `objects` and
    of each other, inside the image of at least one of `views` and unoccluded from all their
    centres. Luminance = gain × `world.reference_radiance`, gain log-uniform in `gain_range`;
    the colour is a random tint."""
    layout = LAYOUTS[world.layout]
    emitters = []
    for _ in range(MAX_TRIES):
        if len(emitters) == n:
            break
        centre, radius = rng.uniform(layout.emitter_low, layout.emitter_high), rng.uniform(0.04, 0.08)
        if (
            is_clear((centre, radius), objects + emitters)
            and any(in_image(view, centre) for view in views)
            and all(is_visible(world, view.c2w[:3, 3], centre, radius) for view in views)
        ):
            gain = np.exp(rng.uniform(*np.log(gain_range)))
            tint = rng.uniform(0.7, 1.0, size=3)
            radiance = tint / render.luminance(tint) * gain * world.reference_radiance
            emitters.append(Emitter(centre=centre, radius=radius, radiance=radiance))
    if len(emitters) < n:
        raise RuntimeError(f"could place only {len(emitters)} of {n} emitters")
    return emitters


def make_world(layout: str = "forward", seed: int = 0, n_emitters: int = 0, emitter_gain=(100.0, 1000.0)) -> World:
    """A random scene of `layout` ("forward", "360" or "object", see the module docstring), with
    `n_emitters` emissive spheres whose luminance is 100-1000× (log-uniform in
    `emitter_gain`) its typical diffuse radiance `reference_radiance`."""
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; expected one of {', '.join(LAYOUTS)}")
    rng = np.random.default_rng(seed)
    spec = LAYOUTS[layout]
    room = [room_face(rng, spec.room_low, spec.room_high, axis, side, spec.room_texel) for axis, side in spec.faces]
    objects = OBJECTS[layout](rng)
    world = World(surfaces=room + objects, layout=layout)
    views = reference_cameras(layout)
    diffuse = np.stack([render.render_view(world, view, supersample=1)[0] for view in views])
    lit = render.luminance(diffuse)
    world.reference_radiance = float(np.median(lit[lit > 0]))  # of the surfaces seen (not the black beyond)
    world.emitters = random_emitters(rng, world, objects, n_emitters, emitter_gain, views)
    return world
