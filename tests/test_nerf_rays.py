"""nerf.rays: distortion round trips, rays against projection and
against the scene generator, NDC and contraction properties."""

import math

import numpy as np
import pytest
import torch

from nerf.poses import average_pose
from nerf.rays import (
    ContractedSpace,
    NDCSpace,
    contract,
    contracted_distance,
    contracted_space_for,
    distort,
    make_cameras,
    ndc_space_for,
    pixel_centres,
    pixel_rays,
    project,
    space_from_dict,
    uncontracted_distance,
    undistort,
)
from rawtool.synth.cameras import camera_rays, forward_facing_cameras, look_at

# (fx, fy, cx, cy), (k1, k2, p1, p2) of lenses as COLMAP's distorted models hold them
# (rawtool.cameras converts the models; tests/test_cameras.py checks it against pycolmap).
MODELS = {
    "SIMPLE_RADIAL": ([300.0, 300.0, 120.0, 90.0], [-0.12, 0.0, 0.0, 0.0]),
    "RADIAL": ([300.0, 300.0, 120.0, 90.0], [-0.12, 0.03, 0.0, 0.0]),
    "OPENCV": ([300.0, 310.0, 118.0, 92.0], [-0.12, 0.03, 1e-3, -2e-3]),
}


def random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def random_cameras(rng, n, model="OPENCV", width=240, height=180):
    c2w = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        c2w[i, :3, :3] = random_rotation(rng)
        c2w[i, :3, 3] = rng.normal(size=3)
    intrinsics, distortion = MODELS[model]
    return make_cameras(c2w, [intrinsics] * n, width, height, [distortion] * n)


@pytest.mark.parametrize("model", sorted(MODELS))
def test_undistort_inverts_distort(model):
    k = torch.tensor(MODELS[model][1])
    x, y = torch.meshgrid(torch.linspace(-0.6, 0.6, 41), torch.linspace(-0.45, 0.45, 31), indexing="ij")
    xd, yd = distort(x, y, k)
    xu, yu = undistort(xd, yd, k)
    assert float((xu - x).abs().max()) < 1e-5 and float((yu - y).abs().max()) < 1e-5


def test_opencv_distortion_formula():
    k1, k2, p1, p2 = 0.1, -0.05, 0.01, 0.02
    x, y = 0.3, -0.2
    r2 = x * x + y * y
    xd, yd = distort(torch.tensor(x), torch.tensor(y), torch.tensor([k1, k2, p1, p2]))
    assert math.isclose(
        float(xd), x * (1 + k1 * r2 + k2 * r2**2) + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), rel_tol=1e-6
    )
    assert math.isclose(
        float(yd), y * (1 + k1 * r2 + k2 * r2**2) + 2 * p2 * x * y + p1 * (r2 + 2 * y * y), rel_tol=1e-6
    )


@pytest.mark.parametrize("model", sorted(MODELS))
def test_rays_and_projection_round_trip(model):
    rng = np.random.default_rng(3)
    cams = random_cameras(rng, 5, model)
    n = 2000
    image = torch.randint(0, 5, (n,))
    u, v = torch.rand(n) * cams.width, torch.rand(n) * cams.height
    depth = torch.rand(n) * 10 + 0.5
    o, d = pixel_rays(cams, image, u, v)
    uv, z = project(cams, image, o + depth[:, None] * d)
    assert float((uv[:, 0] - u).abs().max()) < 2e-3 and float((uv[:, 1] - v).abs().max()) < 2e-3
    torch.testing.assert_close(z, depth, rtol=1e-4, atol=1e-4)


def test_pixel_rays_match_the_scene_generator():
    cam = forward_facing_cameras(3, 40, 30, seed=1)[2]
    cams = make_cameras([cam.c2w], [[cam.fx, cam.fy, cam.cx, cam.cy]], cam.width, cam.height)
    origin, dirs = camera_rays(cam, [[0.0, 0.0]])
    image, u, v = pixel_centres(cams, torch.arange(40 * 30))
    o, d = pixel_rays(cams, image, u, v)
    np.testing.assert_allclose(d.numpy(), dirs.reshape(-1, 3), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(o.numpy(), np.broadcast_to(origin, (1200, 3)), rtol=1e-6, atol=1e-6)


def ndc_of_points(space: NDCSpace, points):
    """Direct NDC of world points (the formula in NDCSpace's docstring)."""
    p = points @ space.w2c[:3, :3].T + space.w2c[:3, 3]
    fx, fy, cx, cy = space.intrinsics
    x = 2 * (fx * p[:, 0] / p[:, 2] + cx) / space.width - 1
    y = 2 * (fy * p[:, 1] / p[:, 2] + cy) / space.height - 1
    return torch.stack([x, y, 1 - 2 * space.near / p[:, 2]], -1), p[:, 2]


def forward_scene():
    cams = [forward_facing_cameras(6, 48, 36, seed=0)[i] for i in range(6)]
    return make_cameras([c.c2w for c in cams], [[c.fx, c.fy, c.cx, c.cy] for c in cams], 48, 36)


def test_ndc_rays_are_straight_lines_through_the_ndc_of_world_points():
    cams = forward_scene()
    space = ndc_space_for(cams, 2.0, 9.0)
    image, u, v = pixel_centres(cams, torch.randint(0, 6 * 48 * 36, (300,)))
    o, d = pixel_rays(cams, image, u, v)
    rays = space.prepare(o, d)
    ref_z = (o @ space.w2c[:3, :3].T + space.w2c[:3, 3])[:, 2]
    for t in (2.5, 4.0, 8.5):
        ndc, z = ndc_of_points(space, o + t * d)
        s = 1 - space.near / z
        u_param = (s - space.s_range[0]) / (space.s_range[1] - space.s_range[0])
        field = space.points(rays, u_param[:, None])[:, 0]
        torch.testing.assert_close(field[:, :2] * space.margin, ndc[:, :2], rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(field[:, 2], 2 * u_param - 1)
        torch.testing.assert_close(space.depth(rays, u_param), z, rtol=1e-4, atol=1e-4)
    assert bool((ref_z < space.near).all())  # cameras behind the near plane: rays were moved onto it


def test_ndc_margin_holds_every_training_frustum():
    cams = forward_scene()
    space = ndc_space_for(cams, 2.0, 9.0)
    image, u, v = pixel_centres(cams, torch.arange(6 * 48 * 36))
    o, d = pixel_rays(cams, image, u, v)
    pts = space.points(space.prepare(o, d), torch.linspace(0, 1, 9).expand(len(o), 9))
    assert float(pts.abs().max()) <= 1.0 + 1e-6
    assert space.margin > 1.0


def test_ndc_of_the_reference_camera_is_its_image_grid():
    c2w = look_at([0, -4, 0], [0, 0, 0])
    cams = make_cameras([c2w], [[50.0, 50.0, 24.0, 18.0]], 48, 36)
    space = NDCSpace(torch.linalg.inv(cams.c2w[0]), (50.0, 50.0, 24.0, 18.0), 48, 36, 1.0, 2.0, 10.0)
    image, u, v = pixel_centres(cams, torch.arange(48 * 36))
    rays = space.prepare(*pixel_rays(cams, image, u, v))
    pts = space.points(rays, torch.tensor([0.0, 0.5, 1.0]).expand(len(u), 3))
    torch.testing.assert_close(pts[..., 0], (2 * u / 48 - 1)[:, None].expand(-1, 3), rtol=0, atol=1e-5)
    torch.testing.assert_close(pts[..., 1], (2 * v / 36 - 1)[:, None].expand(-1, 3), rtol=0, atol=1e-5)


def test_contraction_properties():
    x = torch.randn(5000, 3, dtype=torch.float64) * torch.logspace(-2, 4, 5000, dtype=torch.float64)[:, None]
    c = contract(x)
    inside = x.norm(dim=-1) <= 1
    torch.testing.assert_close(c[inside], x[inside])
    assert float(c.norm(dim=-1).max()) < 2
    # radial and monotone: |contract(x)| = g(|x|), directions kept
    torch.testing.assert_close(c.norm(dim=-1), contracted_distance(x.norm(dim=-1)))
    torch.testing.assert_close(torch.nn.functional.normalize(c, dim=-1), torch.nn.functional.normalize(x, dim=-1))
    t = torch.linspace(0, 50, 1001, dtype=torch.float64)
    g = contracted_distance(t)
    assert bool((g[1:] > g[:-1]).all())
    torch.testing.assert_close(uncontracted_distance(g), t)
    # continuous at the unit sphere
    e = torch.tensor([[1 - 1e-9, 0, 0], [1 + 1e-9, 0, 0]], dtype=torch.float64)
    assert float((contract(e)[0] - contract(e)[1]).abs().max()) < 1e-8


def test_contracted_space_points_and_lengths():
    rng = np.random.default_rng(0)
    cams = random_cameras(rng, 8, "SIMPLE_RADIAL")
    space = contracted_space_for(cams)
    space.t_far = 100.0
    assert float(((cams.c2w[:, :3, 3] - space.centre).norm(dim=-1) / space.radius).max()) <= 1 + 1e-6
    centre_ray = (torch.zeros(1, 3), torch.tensor([[0.0, 0.0, 1.0]]))
    u = torch.linspace(0, 1, 33)[None]
    pts = space.points(centre_ray, u)
    torch.testing.assert_close(2 * pts[0, :, 2], contracted_distance(space.t_of_u(u))[0], rtol=1e-5, atol=1e-5)
    assert float(pts.abs().max()) <= 1.0
    lengths = space.lengths(centre_ray, u[:, :-1], u[:, 1:])
    torch.testing.assert_close(lengths.sum(), torch.tensor(space.t_far - space.t_near), rtol=1e-4, atol=0)


def test_average_pose_and_space_round_trip():
    cams = forward_scene()
    pose = average_pose(cams.c2w)
    torch.testing.assert_close(pose[:3, :3].T @ pose[:3, :3], torch.eye(3), rtol=0, atol=1e-5)
    assert float(torch.linalg.det(pose[:3, :3])) > 0
    assert pose.dtype == cams.c2w.dtype and pose[3].tolist() == [0, 0, 0, 1]
    ndc = ndc_space_for(cams, 2.0, 9.0)
    torch.testing.assert_close(ndc.w2c, torch.linalg.inv(pose))  # the NDC reference camera is the average pose
    again = space_from_dict(ndc.to_dict())
    assert again.to_dict() == ndc.to_dict()
    c = ContractedSpace(torch.tensor([1.0, 2.0, 3.0]), 2.5, 0.1)
    assert space_from_dict(c.to_dict()).to_dict() == c.to_dict()


def test_contracted_space_runs_between_the_scene_bounds():
    rng = np.random.default_rng(1)
    cams = random_cameras(rng, 6, "SIMPLE_RADIAL")
    space = contracted_space_for(cams, near=0.3, far=40.0)
    ray = space.prepare(cams.c2w[:1, :3, 3], torch.tensor([[0.3, -0.2, 1.0]]))
    depth = space.depth(ray, torch.tensor([[0.0, 1.0]]))  # world distances along the ray
    fx, fy, cx, cy = cams.intrinsics[0].tolist()  # random_cameras: one shared camera
    corner = math.sqrt(1 + (max(cx, cams.width - cx) / fx) ** 2 + (max(cy, cams.height - cy) / fy) ** 2)
    torch.testing.assert_close(depth, torch.tensor([[0.3, 40.0 * corner]]), rtol=1e-4, atol=0)
    assert contracted_space_for(cams).t_far == ContractedSpace(space.centre, space.radius, 0.05).t_far  # unbounded
