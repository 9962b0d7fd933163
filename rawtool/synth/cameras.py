"""Pinhole cameras for the synthetic scenes: poses, intrinsics, pixel rays and projection.

Conventions: world units are metres in a right-handed frame with +z up; the scene's look-at
centre is `LOOK_AT` (the origin). Cameras use OpenCV/COLMAP axes: +x right, +y down, +z
forward (the viewing direction). `c2w` is the 4×4 float64 camera-to-world matrix whose
columns are the camera's x, y, z axes and centre in world coordinates. Intrinsics are in
pixels; pixel (row j, column i) has its centre at (u, v) = (i + 0.5, j + 0.5). Ray directions
are *not* normalised: in camera coordinates they are ((u - cx)/fx, (v - cy)/fy, 1), so the ray
parameter t of a hit is its z-depth. `fov_deg` is always the horizontal field of view; pixels
are square (fx = fy).

Layouts: forward-facing cameras sit around `FORWARD_EYE`, 4 m in front of the look-at centre
(on the -y side) and 0.6 m above it, looking along +y; orbit cameras sit on a ring of radius
`ORBIT_RADIUS` at height `ORBIT_HEIGHT` around the z axis; hemisphere cameras (the "object"
layout, NeRF's Blender scenes) lie on the upper hemisphere of radius `HEMISPHERE_RADIUS`
around `OBJECT_CENTRE`, looking at it.
"""

from dataclasses import dataclass

import numpy as np

LOOK_AT = np.array([0.0, 0.0, 0.0])
WORLD_UP = np.array([0.0, 0.0, 1.0])
FORWARD_EYE = np.array([0.0, -4.0, 0.6])
FORWARD_SPREAD = (0.6, 0.45)  # width, height of the region of camera centres, metres
ORBIT_RADIUS = 4.0
ORBIT_HEIGHT = 1.2
DEFAULT_FOV_DEG = 50.0
OBJECT_CENTRE = np.array([0.0, 0.0, -0.2])
HEMISPHERE_RADIUS = 3.5
HEMISPHERE_ELEVATION_DEG = (15.0, 70.0)


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera: pose `c2w` (4×4) and intrinsics in pixels."""

    c2w: np.ndarray
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def to_json(self) -> dict:
        """A JSON-ready dict of plain lists, floats and ints."""
        return {
            "c2w": np.asarray(self.c2w, dtype=np.float64).tolist(),
            "fx": float(self.fx),
            "fy": float(self.fy),
            "cx": float(self.cx),
            "cy": float(self.cy),
            "width": int(self.width),
            "height": int(self.height),
        }

    @classmethod
    def from_json(cls, d) -> "Camera":
        """The camera written by `to_json`."""
        return cls(
            c2w=np.asarray(d["c2w"], dtype=np.float64).reshape(4, 4),
            fx=float(d["fx"]),
            fy=float(d["fy"]),
            cx=float(d["cx"]),
            cy=float(d["cy"]),
            width=int(d["width"]),
            height=int(d["height"]),
        )


def look_at(eye, target, up=WORLD_UP, roll_deg: float = 0.0) -> np.ndarray:
    """The 4×4 c2w of a camera at `eye` whose +z axis points at `target`, +y as close to
    `-up` as possible, then rolled by `roll_deg` about its +z axis."""
    eye = np.asarray(eye, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    roll = np.deg2rad(roll_deg)
    right, down = (np.cos(roll) * right + np.sin(roll) * down, -np.sin(roll) * right + np.cos(roll) * down)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, down, forward, eye
    return c2w


def camera_from_fov(c2w, width: int, height: int, fov_deg: float) -> Camera:
    """A camera with horizontal field of view `fov_deg`, square pixels, centred principal point."""
    focal = 0.5 * width / np.tan(np.deg2rad(fov_deg) / 2)
    return Camera(
        c2w=np.asarray(c2w, dtype=np.float64),
        fx=focal,
        fy=focal,
        cx=width / 2,
        cy=height / 2,
        width=int(width),
        height=int(height),
    )


def camera_rays(camera: Camera, offsets, rows: slice = slice(None)) -> tuple[np.ndarray, np.ndarray]:
    """World-space rays through every pixel of image `rows`, shifted by sub-pixel `offsets`
    (S×2, (du, dv) from the pixel centre). Returns (origin (3,), directions H×W×S×3, H the
    rows') with camera-frame z-component 1."""
    offsets = np.asarray(offsets, dtype=np.float64).reshape(-1, 2)
    u = np.arange(camera.width) + 0.5
    v = np.arange(camera.height)[rows] + 0.5
    x = (u[None, :, None] + offsets[None, None, :, 0] - camera.cx) / camera.fx
    y = (v[:, None, None] + offsets[None, None, :, 1] - camera.cy) / camera.fy
    x, y = np.broadcast_arrays(x, y)
    dirs_cam = np.stack([x, y, np.ones_like(x)], axis=-1)
    dirs = dirs_cam.reshape(-1, 3) @ camera.c2w[:3, :3].T  # 2-D matmul: far faster
    return camera.c2w[:3, 3].copy(), dirs.reshape(dirs_cam.shape)


def project(camera: Camera, points) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N×2, (u, v)) and z-depths (N,) of world points (N×3)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    w2c = np.linalg.inv(camera.c2w)
    p_cam = points @ w2c[:3, :3].T + w2c[:3, 3]
    z = p_cam[:, 2]
    uv = np.stack([camera.fx * p_cam[:, 0] / z + camera.cx, camera.fy * p_cam[:, 1] / z + camera.cy], axis=-1)
    return uv, z


def jittered_grid(n: int, aspect: float, rng) -> np.ndarray:
    """`n` distinct points in [-0.5, 0.5]² (N×2), one per cell of a near-square grid of
    cells with width/height ratio `aspect`, jittered inside their cells."""
    cols = int(np.ceil(np.sqrt(n * aspect)))
    rows = int(np.ceil(n / cols))
    cells = np.stack(np.unravel_index(np.arange(n), (rows, cols)), axis=-1)[:, ::-1]
    jitter = rng.uniform(-0.3, 0.3, size=(n, 2))
    return (cells + 0.5 + jitter) / np.array([cols, rows]) - 0.5


def forward_facing_cameras(
    n: int, width: int, height: int, fov_deg: float = DEFAULT_FOV_DEG, seed: int = 0
) -> list[Camera]:
    """`n` handheld-style forward-facing cameras (LLFF/RawNeRF captures): centres on a
    jittered grid in the plane through `FORWARD_EYE` facing the scene, spanning
    `FORWARD_SPREAD` (about 15 % × 11 % of the 4 m distance), each aimed at `LOOK_AT` plus a
    small random offset (σ ≈ 0.6° per axis) and rolled by up to ±1°."""
    rng = np.random.default_rng(seed)
    base = look_at(FORWARD_EYE, LOOK_AT)
    grid = jittered_grid(n, FORWARD_SPREAD[0] / FORWARD_SPREAD[1], rng) * np.array(FORWARD_SPREAD)
    cameras = []
    for dx, dy in grid:
        eye = FORWARD_EYE + dx * base[:3, 0] + dy * base[:3, 1]
        target = LOOK_AT + rng.normal(scale=0.04, size=3)
        c2w = look_at(eye, target, roll_deg=rng.uniform(-1.0, 1.0))
        cameras.append(camera_from_fov(c2w, width, height, fov_deg))
    return cameras


def orbit_cameras(n: int, width: int, height: int, fov_deg: float = DEFAULT_FOV_DEG, seed: int = 0) -> list[Camera]:
    """`n` cameras evenly spaced (with small jitter) on a 360° ring of radius `ORBIT_RADIUS`
    at height `ORBIT_HEIGHT` around the z axis (radius and height jittered by ±0.15 m), each
    aimed at `LOOK_AT` plus a small random offset and rolled by up to ±1°."""
    rng = np.random.default_rng(seed)
    angles = 2 * np.pi * (np.arange(n) + rng.uniform(-0.15, 0.15, size=n)) / n
    radii = ORBIT_RADIUS + rng.uniform(-0.15, 0.15, size=n)
    heights = ORBIT_HEIGHT + rng.uniform(-0.15, 0.15, size=n)
    cameras = []
    for angle, radius, z in zip(angles, radii, heights):
        eye = np.array([radius * np.cos(angle), radius * np.sin(angle), z])
        target = LOOK_AT + rng.normal(scale=0.04, size=3)
        c2w = look_at(eye, target, roll_deg=rng.uniform(-1.0, 1.0))
        cameras.append(camera_from_fov(c2w, width, height, fov_deg))
    return cameras


def hemisphere_cameras(
    n: int, width: int, height: int, fov_deg: float = DEFAULT_FOV_DEG, seed: int = 0
) -> list[Camera]:
    """`n` cameras on the upper hemisphere of radius `HEMISPHERE_RADIUS` around
    `OBJECT_CENTRE`: a Fibonacci spiral in the band of elevations `HEMISPHERE_ELEVATION_DEG`
    (even in area), azimuths jittered by ±0.15 of their spacing, each aimed at the centre
    and rolled by up to ±1°."""
    rng = np.random.default_rng(seed)
    lo, hi = np.sin(np.deg2rad(HEMISPHERE_ELEVATION_DEG))
    k = np.arange(n) + 0.5
    elevation = np.arcsin(lo + (hi - lo) * k / n)
    azimuth = k * np.pi * (3 - np.sqrt(5)) + rng.uniform(-0.15, 0.15, size=n) * 2 * np.pi / n
    cameras = []
    for a, e in zip(azimuth, elevation):
        eye = OBJECT_CENTRE + HEMISPHERE_RADIUS * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
        c2w = look_at(eye, OBJECT_CENTRE, roll_deg=rng.uniform(-1.0, 1.0))
        cameras.append(camera_from_fov(c2w, width, height, fov_deg))
    return cameras
