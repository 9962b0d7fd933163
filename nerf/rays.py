"""Cameras, lens distortion, pixel rays, and the two ray spaces (NDC and contracted).

Conventions (used throughout `nerf/`):
- Cameras use OpenCV/COLMAP axes: +x right, +y down, +z forward. `c2w` is the 4×4
  camera-to-world matrix (columns: the camera's x, y, z axes and its centre, in world
  coordinates). Pixel (row j, column i) has its centre at (u, v) = (i + 0.5, j + 0.5).
- `intrinsics` are (fx, fy, cx, cy) in pixels; `distortion` is (k1, k2, p1, p2), OpenCV's
  radial and tangential terms (COLMAP's OPENCV model; its SIMPLE_RADIAL and RADIAL models are
  the cases k2 = p1 = p2 = 0 and p1 = p2 = 0: the caller converts camera models to these).
  Normalised image coordinates are (x, y) = ((u - cx)/fx, (v - cy)/fy) before distortion is
  applied.
- A ray is (origin, direction) with the direction *not* normalised: in camera coordinates it
  is (x, y, 1), so a world point o + t·d lies at z-depth t.
- Batches are (B, …) float32 tensors; `image` is the (B,) index of the camera.
- Sampling parameter `u ∈ [0, 1]` runs along a ray from its near to its far bound in a ray
  space (`NDCSpace` for forward-facing scenes, `ContractedSpace` for 360° scenes); a space maps
  `u` to field coordinates in the cube [-1, 1]³ and to metric interval lengths for rendering.
"""

from dataclasses import dataclass

import numpy as np
import torch

from nerf.poses import average_pose

UNDISTORT_ITERATIONS = 20


@dataclass
class Cameras:
    """N pinhole cameras with COLMAP-style distortion, all of one image size."""

    c2w: torch.Tensor  # (N, 4, 4)
    intrinsics: torch.Tensor  # (N, 4): fx, fy, cx, cy
    distortion: torch.Tensor  # (N, 4): k1, k2, p1, p2
    width: int
    height: int

    def __len__(self) -> int:
        return self.c2w.shape[0]

    def to(self, device) -> "Cameras":
        return Cameras(
            self.c2w.to(device), self.intrinsics.to(device), self.distortion.to(device), self.width, self.height
        )


def make_cameras(c2w, intrinsics, width: int, height: int, distortion=None) -> Cameras:
    """`Cameras` from array-likes (float64 poses are converted to float32)."""
    as_float = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float32))  # noqa: E731
    c2w = as_float(c2w).reshape(-1, 4, 4)
    intrinsics = as_float(intrinsics).reshape(-1, 4)
    distortion = torch.zeros(len(c2w), 4) if distortion is None else as_float(distortion).reshape(-1, 4)
    return Cameras(c2w, intrinsics, distortion, int(width), int(height))


def distort(x, y, k):
    """Apply OPENCV distortion to normalised coordinates: returns (x_d, y_d).

    x_d = x (1 + k1 r² + k2 r⁴) + 2 p1 x y + p2 (r² + 2 x²), and symmetrically for y;
    `k` is (…, 4) broadcastable against x and y with a trailing axis.
    """
    k1, k2, p1, p2 = k.unbind(-1)
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * k2)
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + 2 * p2 * x * y + p1 * (r2 + 2 * y * y)
    return xd, yd


def undistort(xd, yd, k, iterations: int = UNDISTORT_ITERATIONS):
    """Invert `distort` by fixed-point iteration x ← (x_d - tangential(x)) / radial(x).

    Converges for the mild distortion of real lenses (|k1| r² ≲ 0.3); starts at x = x_d.
    """
    k1, k2, p1, p2 = k.unbind(-1)
    x, y = xd, yd
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * k2)
        x = (xd - 2 * p1 * x * y - p2 * (r2 + 2 * x * x)) / radial
        y = (yd - 2 * p2 * x * y - p1 * (r2 + 2 * y * y)) / radial
    return x, y


def pixel_rays(cameras: Cameras, image, u, v):
    """World rays through pixel positions (u, v) (pixel units; centres at i + 0.5) of the
    cameras `image` (all (B,)). Returns origins (B, 3) and directions (B, 3) whose
    camera-frame z component is 1."""
    fx, fy, cx, cy = cameras.intrinsics[image].unbind(-1)
    x, y = undistort((u - cx) / fx, (v - cy) / fy, cameras.distortion[image])
    dirs_cam = torch.stack([x, y, torch.ones_like(x)], -1)
    c2w = cameras.c2w[image]
    dirs = (c2w[:, :3, :3] @ dirs_cam[..., None])[..., 0]
    return c2w[:, :3, 3], dirs


def pixel_centres(cameras: Cameras, flat_index):
    """(image, u, v) of flat pixel indices into an N×H×W stack (u, v at pixel centres)."""
    hw = cameras.height * cameras.width
    image = flat_index // hw
    rest = flat_index % hw
    row, col = rest // cameras.width, rest % cameras.width
    return image, col.float() + 0.5, row.float() + 0.5


def project(cameras: Cameras, image, points):
    """Pixel positions (B, 2) as (u, v) and z-depths (B,) of world points (B, 3) in cameras
    `image`, with distortion applied (the inverse of `pixel_rays`)."""
    w2c = torch.linalg.inv(cameras.c2w[image])
    p = (w2c[:, :3, :3] @ points[..., None])[..., 0] + w2c[:, :3, 3]
    z = p[:, 2]
    xd, yd = distort(p[:, 0] / z, p[:, 1] / z, cameras.distortion[image])
    fx, fy, cx, cy = cameras.intrinsics[image].unbind(-1)
    return torch.stack([fx * xd + cx, fy * yd + cy], -1), z


@dataclass
class NDCSpace:
    """Normalised device coordinates of a reference camera, for forward-facing scenes.

    The LLFF / mip-NeRF NDC (Mildenhall et al. 2020, appendix C) in OpenCV axes: a point at
    reference-camera coordinates (x, y, z), z ≥ `near`, maps to
        X = 2 (fx x/z + cx)/W - 1,   Y = 2 (fy y/z + cy)/H - 1,   Z = 1 - 2 near / z,
    i.e. its pixel position in the reference image scaled to [-1, 1] (Y grows downwards,
    unlike LLFF's, and a principal point off centre is allowed), and Z linear in disparity
    from -1 at the near plane to 1 at infinity. A ray starting on the near plane becomes the
    straight line o' + s d' with s = 1 - near/z ∈ [0, 1). Rays are sampled for
    s ∈ [s_near, s_far] (the scene's depth bounds `z_near`, `z_far`), linearly in `u`,
    hence linearly in disparity. Field coordinates: (X / margin, Y / margin, 2u - 1), with
    `margin` ≥ 1 making room for the training cameras that see past the reference frame.
    Intervals are measured in NDC (|d'| Δs), as NeRF does for LLFF scenes.
    """

    w2c: torch.Tensor  # (4, 4) world → reference camera
    intrinsics: tuple  # fx, fy, cx, cy of the reference camera
    width: int
    height: int
    near: float  # the near plane (world units, reference z); LLFF puts it at 0.75 × the nearest bound
    z_near: float
    z_far: float
    margin: float = 1.0

    @property
    def s_range(self) -> tuple[float, float]:
        return 1 - self.near / self.z_near, 1 - self.near / self.z_far

    def prepare(self, origins, dirs):
        """World rays → NDC rays (o', d'), origins moved onto the near plane first."""
        r, t = self.w2c[:3, :3].to(origins), self.w2c[:3, 3].to(origins)
        o = origins @ r.T + t
        d = dirs @ r.T
        d_z = d[:, 2].clamp_min(1e-6)  # forward-facing: every ray points away from the reference camera
        o = o + ((self.near - o[:, 2]) / d_z)[:, None] * d
        fx, fy, cx, cy = self.intrinsics
        ax, ay = 2 * fx / self.width, 2 * fy / self.height
        bx, by = 2 * cx / self.width - 1, 2 * cy / self.height - 1
        o_ndc = torch.stack([ax * o[:, 0] / o[:, 2] + bx, ay * o[:, 1] / o[:, 2] + by, 1 - 2 * self.near / o[:, 2]], -1)
        d_ndc = torch.stack(
            [
                ax * (d[:, 0] / d_z - o[:, 0] / o[:, 2]),
                ay * (d[:, 1] / d_z - o[:, 1] / o[:, 2]),
                2 * self.near / o[:, 2],
            ],
            -1,
        )
        return o_ndc, d_ndc

    def s_of_u(self, u):
        s0, s1 = self.s_range
        return s0 + u * (s1 - s0)

    def points(self, rays, u):
        """Field coordinates (B, S, 3) of samples `u` (B, S) on prepared rays."""
        o, d = rays
        p = o[:, None, :] + self.s_of_u(u)[..., None] * d[:, None, :]
        xy = p[..., :2] / self.margin
        return torch.cat([xy, (2 * u - 1)[..., None]], -1)

    def lengths(self, rays, u_start, u_end):
        """Interval lengths |d'| Δs (B, S)."""
        s0, s1 = self.s_range
        return (u_end - u_start) * (s1 - s0) * rays[1].norm(dim=-1, keepdim=True)

    def nominal_length(self, n_samples: int) -> float:
        """The interval length of S samples on the reference camera's central ray."""
        s0, s1 = self.s_range
        return 2 * (s1 - s0) / n_samples

    def depth(self, rays, u):
        """Reference-camera z-depth of samples `u`: z = near / (1 - s)."""
        return self.near / (1 - self.s_of_u(u)).clamp_min(1e-9)

    def to_dict(self) -> dict:
        return {
            "kind": "ndc",
            "w2c": self.w2c.tolist(),
            "intrinsics": list(self.intrinsics),
            "width": self.width,
            "height": self.height,
            "near": self.near,
            "z_near": self.z_near,
            "z_far": self.z_far,
            "margin": self.margin,
        }


def ndc_space_for(cameras: Cameras, z_near: float, z_far: float, near_fraction: float = 0.75) -> NDCSpace:
    """The NDC space of the cameras' average pose (intrinsics of camera 0), near plane at
    `near_fraction` × `z_near` (LLFF), with the margin that fits every camera's frustum
    between `z_near` and `z_far` (reference depths)."""
    ref = average_pose(cameras.c2w)
    space = NDCSpace(
        torch.linalg.inv(ref),
        tuple(cameras.intrinsics[0].tolist()),
        cameras.width,
        cameras.height,
        near_fraction * z_near,
        z_near,
        z_far,
    )
    corners_u = torch.tensor([0.0, cameras.width, 0.0, cameras.width])
    corners_v = torch.tensor([0.0, 0.0, cameras.height, cameras.height])
    n = len(cameras)
    image = torch.arange(n).repeat_interleave(4)
    o, d = pixel_rays(cameras, image, corners_u.repeat(n), corners_v.repeat(n))
    rays = space.prepare(o, d)
    u = torch.tensor([[0.0, 1.0]]).expand(len(o), 2)
    extent = space.points(rays, u)[..., :2].abs().max()
    space.margin = max(1.0, float(extent) * 1.02)
    return space


def contract(x):
    """mip-NeRF 360's contraction (Barron et al. 2022, eq. 10): x for |x| ≤ 1, else
    (2 - 1/|x|) x/|x|; maps all of space into the ball of radius 2."""
    norm = x.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return torch.where(norm <= 1, x, (2 - 1 / norm) * x / norm)


def contracted_distance(t):
    """g(t) = t for t ≤ 1, 2 - 1/t beyond: the contraction along a ray from the centre."""
    return torch.where(t <= 1, t, 2 - 1 / t.clamp_min(1e-12))


def uncontracted_distance(g):
    """The inverse of `contracted_distance` on [0, 2)."""
    return torch.where(g <= 1, g, 1 / (2 - g).clamp_min(1e-12))


@dataclass
class ContractedSpace:
    """Unbounded 360° scenes: world points are normalised, x ← (p - centre) / radius, then
    contracted (`contract`) into the ball of radius 2; field coordinates are contract(x)/2.

    Rays are unit-speed in normalised units. Samples are uniform in the contracted distance
    g(t) (`contracted_distance`) between the bounds t_near and t_far: linear inside the unit
    ball, linear in disparity beyond, like mip-NeRF 360's spacing. Intervals are metric (Δt).
    """

    centre: torch.Tensor  # (3,)
    radius: float
    t_near: float
    t_far: float = 1e6

    def prepare(self, origins, dirs):
        """World rays → normalised rays with unit directions."""
        return (origins - self.centre.to(origins)) / self.radius, torch.nn.functional.normalize(dirs, dim=-1)

    @property
    def g_range(self) -> tuple[float, float]:
        g = lambda t: t if t <= 1 else 2 - 1 / t  # noqa: E731
        return g(self.t_near), g(self.t_far)

    def t_of_u(self, u):
        g0, g1 = self.g_range
        return uncontracted_distance(g0 + u * (g1 - g0))

    def points(self, rays, u):
        o, d = rays
        return contract(o[:, None, :] + self.t_of_u(u)[..., None] * d[:, None, :]) / 2

    def lengths(self, rays, u_start, u_end):
        return self.t_of_u(u_end) - self.t_of_u(u_start)

    def nominal_length(self, n_samples: int) -> float:
        """The interval length of S samples inside the unit ball (where intervals are shortest)."""
        g0, g1 = self.g_range
        return (g1 - g0) / n_samples

    def depth(self, rays, u):
        """World distance along the unit-speed ray."""
        return self.t_of_u(u) * self.radius

    def to_dict(self) -> dict:
        return {
            "kind": "contracted",
            "centre": self.centre.tolist(),
            "radius": self.radius,
            "t_near": self.t_near,
            "t_far": self.t_far,
        }


def contracted_space_for(
    cameras: Cameras, near: float | None = None, far: float | None = None, centre=None, t_near: float = 0.05
) -> ContractedSpace:
    """Centre at `centre` (world (3,); default the mean camera centre), radius the farthest
    camera's distance from it (so the cameras sit inside the uncontracted unit ball, as in
    mip-NeRF 360). Rays run between the scene's `near` and `far` bounds (world units) when
    given, else from `t_near` normalised units to infinity: nothing lies closer to a camera
    than `near`, so no density there may explain one view alone (a floater), and no sample is
    spent beyond `far`. The bounds are z-depths: `far` is stretched to the distance along the
    most oblique ray (an image corner), `near` is a distance already."""
    centres = cameras.c2w[:, :3, 3]
    centre = centres.mean(0) if centre is None else torch.as_tensor(centre, dtype=centres.dtype)
    radius = float((centres - centre).norm(dim=-1).max().clamp_min(1e-6))
    t0 = t_near if near is None else near / radius
    if far is None:
        return ContractedSpace(centre, radius, t0)
    fx, fy, cx, cy = cameras.intrinsics.unbind(-1)
    half_x = torch.maximum(cx, cameras.width - cx) / fx
    half_y = torch.maximum(cy, cameras.height - cy) / fy
    stretch = float((1 + half_x**2 + half_y**2).sqrt().max())
    return ContractedSpace(centre, radius, t0, far * stretch / radius)


def space_from_dict(d: dict):
    """The space written by `to_dict`."""
    if d["kind"] == "ndc":
        return NDCSpace(
            torch.tensor(d["w2c"]),
            tuple(d["intrinsics"]),
            d["width"],
            d["height"],
            d["near"],
            d["z_near"],
            d["z_far"],
            d["margin"],
        )
    return ContractedSpace(torch.tensor(d["centre"]), d["radius"], d["t_near"], d["t_far"])
