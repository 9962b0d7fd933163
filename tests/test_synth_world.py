"""Tests for rawtool.synth: cameras, textures, primitives, layouts and the ray caster,
against closed-form or brute-force references."""

import dataclasses
import json

import numpy as np
import pytest

from rawtool.raw import kernels
from rawtool.synth import cameras, render, textures
from rawtool.synth.world import Box, Plane, Sphere, World, is_visible, make_world


@pytest.fixture(scope="module")
def forward_world():
    return make_world("forward", seed=1, n_emitters=3)


@pytest.fixture(scope="module")
def orbit_world():
    return make_world("360", seed=1)


def constant_texture(value=0.5):
    return np.full((4, 4, 3), value, dtype=np.float32)


def pixel_centre_dirs(camera):
    """World directions of the pixel-centre rays (H×W×3), written out independently."""
    j, i = np.mgrid[0 : camera.height, 0 : camera.width] + 0.5
    d_cam = np.stack([(i - camera.cx) / camera.fx, (j - camera.cy) / camera.fy, np.ones_like(i)], axis=-1)
    return np.einsum("ab,hwb->hwa", camera.c2w[:3, :3], d_cam)


def test_camera_json_round_trip():
    camera = cameras.forward_facing_cameras(3, 64, 48, seed=5)[1]
    d = json.loads(json.dumps(camera.to_json()))
    back = cameras.Camera.from_json(d)
    assert np.array_equal(back.c2w, camera.c2w)
    assert (back.fx, back.fy, back.cx, back.cy, back.width, back.height) == (
        camera.fx,
        camera.fy,
        camera.cx,
        camera.cy,
        camera.width,
        camera.height,
    )


@pytest.mark.parametrize("make", [cameras.forward_facing_cameras, cameras.orbit_cameras])
def test_cameras_look_at_the_centre(make):
    views = make(24, 240, 180, seed=3)
    centres = np.array([v.c2w[:3, 3] for v in views])
    assert len(views) == 24
    assert np.min(np.linalg.norm(centres[:, None] - centres[None], axis=-1) + 9 * np.eye(24)) > 1e-3
    for view in views:
        rotation = view.c2w[:3, :3]
        assert np.allclose(rotation.T @ rotation, np.eye(3)) and np.isclose(np.linalg.det(rotation), 1)
        uv, z = cameras.project(view, cameras.LOOK_AT)
        assert z[0] > 0
        assert np.linalg.norm(uv[0] - [120, 90]) < 0.05 * 240
        assert rotation[:, 1] @ cameras.WORLD_UP < 0  # image down is world down


def test_forward_cameras_are_a_small_planar_patch():
    views = cameras.forward_facing_cameras(24, 240, 180)
    centres = np.array([v.c2w[:3, 3] for v in views])
    distance = np.linalg.norm(cameras.FORWARD_EYE - cameras.LOOK_AT)
    spread = np.linalg.svd(centres - centres.mean(axis=0), compute_uv=False) / np.sqrt(24)
    assert spread[2] < 1e-9 * distance
    extent = np.ptp(centres, axis=0).max()
    assert 0.08 * distance < extent < 0.2 * distance


def test_orbit_cameras_surround_the_scene():
    views = cameras.orbit_cameras(24, 240, 180, seed=2)
    centres = np.array([v.c2w[:3, 3] for v in views])
    assert np.allclose(np.hypot(centres[:, 0], centres[:, 1]), cameras.ORBIT_RADIUS, atol=0.2)
    azimuths = np.sort(np.arctan2(centres[:, 1], centres[:, 0]))
    gaps = np.diff(np.r_[azimuths, azimuths[0] + 2 * np.pi])
    assert gaps.max() < 2 * 2 * np.pi / 24


def test_project_inverts_camera_rays():
    camera = cameras.orbit_cameras(5, 32, 24, seed=1)[2]
    origin, dirs = cameras.camera_rays(camera, [[0.0, 0.0], [0.3, -0.2]])
    t = np.random.default_rng(0).uniform(0.5, 20, size=dirs.shape[:-1])
    uv, z = cameras.project(camera, origin + t[..., None] * dirs)
    j, i = np.mgrid[0:24, 0:32] + 0.5
    expected = np.stack([np.stack([i, j], -1), np.stack([i + 0.3, j - 0.2], -1)], axis=2)
    assert np.allclose(uv, expected.reshape(-1, 2))
    assert np.allclose(z, t.ravel())


def test_sample_bilinear_hits_texels_wraps_and_interpolates():
    texture = np.random.default_rng(0).uniform(size=(5, 7, 3)).astype(np.float32)
    j, i = np.mgrid[0:5, 0:7]
    u, v = ((i + 0.5) / 7).ravel(), ((j + 0.5) / 5).ravel()
    assert np.allclose(textures.sample_bilinear(texture, u, v), texture.reshape(-1, 3))
    assert np.allclose(textures.sample_bilinear(texture, u + 1, v - 2), texture.reshape(-1, 3))
    middle = textures.sample_bilinear(texture, np.array([1.0 / 7]), np.array([0.5 / 5]))
    assert np.allclose(middle[0], (texture[0, 0] + texture[0, 1]) / 2)
    corner = textures.sample_bilinear(texture, np.array([0.0]), np.array([0.0]))
    assert np.allclose(corner[0], texture[[0, 0, -1, -1], [0, -1, 0, -1]].mean(axis=0))


def test_disc_radii_follow_the_inverse_cube_density():
    radii = textures.disc_radii(np.random.default_rng(0), 200_000, 2.0, 64.0)
    assert radii.min() >= 2.0 and radii.max() <= 64.0
    for r in (3.0, 8.0, 20.0):
        cdf = (2.0**-2 - r**-2) / (2.0**-2 - 64.0**-2)
        assert abs(np.mean(radii <= r) - cdf) < 0.005


def test_surface_texture_is_rich_bounded_and_deterministic():
    texture = textures.surface_texture(np.random.default_rng(4), 256, 384)
    assert texture.shape == (256, 384, 3) and texture.dtype == np.float32
    assert texture.min() >= textures.ALBEDO_MIN and texture.max() <= textures.ALBEDO_MAX
    assert np.array_equal(texture, textures.surface_texture(np.random.default_rng(4), 256, 384))
    y = render.luminance(texture)
    assert y.std() > 0.08
    edges = np.abs(np.diff(y, axis=1)) > 0.05
    assert 0.1 < edges.mean() < 0.7  # many sharp edges, but not white noise
    blocks = y.reshape(8, 32, 12, 32).mean(axis=(1, 3))
    assert blocks.std() > 0.02  # not a uniform grey at coarse scales


def test_lambertian_shading_closed_form():
    plane = Plane(
        origin=np.zeros(3),
        u_axis=np.array([1.0, 0, 0]),
        v_axis=np.array([0, 1.0, 0]),
        extent=(1.0, 1.0),
        texture=constant_texture(0.5),
        albedo=np.array([1.0, 0.8, 0.6]),
    )
    world = World(surfaces=[plane])
    points = np.random.default_rng(0).uniform(-3, 3, size=(10, 3)) * [1, 1, 0]
    irradiance = world.ambient + world.directional * max(world.light_direction[2], 0)
    assert np.allclose(render.diffuse_radiance(world, plane, points), 0.5 * plane.albedo * irradiance)
    facing_away = dataclasses.replace(plane, u_axis=np.array([0, 1.0, 0]), v_axis=np.array([1.0, 0, 0]))
    assert np.allclose(render.diffuse_radiance(world, facing_away, points), 0.5 * plane.albedo * world.ambient)


def test_sphere_and_plane_depths_are_closed_form():
    sphere = Sphere(centre=np.zeros(3), radius=1.0, rotation=np.eye(3), texture=constant_texture(), albedo=np.ones(3))
    normal = np.array([0.2, -1.0, 0.3]) / np.linalg.norm([0.2, -1.0, 0.3])
    u_axis = np.cross(normal, [0, 0, 1.0])
    u_axis /= np.linalg.norm(u_axis)
    plane = Plane(
        origin=np.array([0, 3.0, 0]),
        u_axis=u_axis,
        v_axis=np.cross(normal, u_axis),
        extent=(1.0, 1.0),
        texture=constant_texture(),
        albedo=np.ones(3),
    )
    eye = np.array([0.0, -5.0, 0.0])
    camera = cameras.camera_from_fov(cameras.look_at(eye, np.zeros(3)), 65, 49, 60.0)
    _, depth = render.render_view(World(surfaces=[plane, sphere]), camera, supersample=1)
    assert depth[24, 32] == pytest.approx(4.0)  # the centre ray meets the sphere head-on
    d = pixel_centre_dirs(camera)
    a, b, c = np.sum(d * d, -1), d @ eye, eye @ eye - 1.0
    disc = b**2 - a * c
    t_sphere = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
    t_plane = ((plane.origin - eye) @ normal) / (d @ normal)
    assert np.isinf(t_sphere).any() and np.isfinite(t_sphere).any()
    assert np.allclose(depth, np.minimum(t_sphere, t_plane), rtol=1e-5)


def test_rotated_box_depth_matches_ray_marching():
    rotation = cameras.look_at(np.zeros(3), [0.3, 1.0, 0.5], roll_deg=30)[:3, :3]
    box = Box(
        centre=np.array([0.2, 0.0, -0.1]),
        rotation=rotation,
        half_size=np.array([0.8, 0.4, 0.6]),
        texture=constant_texture(),
        albedo=np.ones(3),
    )
    eye = np.array([0.5, -4.0, 1.0])
    camera = cameras.camera_from_fov(cameras.look_at(eye, np.zeros(3)), 24, 18, 40.0)
    _, depth = render.render_view(World(surfaces=[box]), camera, supersample=1)
    t = np.linspace(0.0, 8.0, 4001)
    local = (eye + t[:, None, None, None] * pixel_centre_dirs(camera) - box.centre) @ rotation

    def first_inside(half_size):
        inside = np.all(np.abs(local) <= half_size, axis=-1)
        return np.where(inside.any(axis=0), t[np.argmax(inside, axis=0)], np.inf)

    # marching a slightly larger and a slightly smaller box brackets the true first hit
    t_outer, t_inner = first_inside(box.half_size + 0.01), first_inside(box.half_size - 0.01)
    assert np.isfinite(t_inner).sum() > 50 and np.isinf(t_outer).sum() > 50
    assert np.all(np.isfinite(depth)[np.isfinite(t_inner)]) and np.all(np.isinf(depth)[np.isinf(t_outer)])
    hit = np.isfinite(depth)
    assert np.all((t_outer[hit] <= depth[hit] + 1e-9) & (depth[hit] <= t_inner[hit] + 0.002))
    normals, u, v = box.surface(eye + depth[hit][:, None] * pixel_centre_dirs(camera)[hit])
    assert np.all(np.einsum("ij,ij->i", normals, pixel_centre_dirs(camera)[hit]) < 0)
    assert u.min() >= 0 and u.max() <= 1 and v.min() >= 0 and v.max() <= 1


def test_layouts_hold_4_to_6_separate_spheres_and_boxes(forward_world, orbit_world):
    for world in (forward_world, orbit_world):
        objects = [s for s in world.surfaces if not isinstance(s, Plane)]
        kinds = {type(o) for o in objects}
        assert 4 <= len(objects) <= 6 and kinds == {Sphere, Box}
        for i, a in enumerate(objects):
            for b in objects[:i]:
                assert np.linalg.norm(a.bounds()[0] - b.bounds()[0]) > a.bounds()[1] + b.bounds()[1]
    middle = cameras.camera_from_fov(cameras.look_at(cameras.FORWARD_EYE, cameras.LOOK_AT), 240, 180, 50.0)
    for o in forward_world.surfaces:
        if isinstance(o, Plane):
            continue
        [(u, v)], z = cameras.project(middle, o.bounds()[0])
        assert 0 < u < 240 and 0 < v < 180 and z[0] > 0


@pytest.mark.parametrize("layout, make", [("forward", cameras.forward_facing_cameras), ("360", cameras.orbit_cameras)])
def test_every_ray_of_a_layout_hits_a_lit_surface(layout, make, forward_world, orbit_world):
    world = dataclasses.replace(forward_world if layout == "forward" else orbit_world, emitters=[])
    for view in make(8, 96, 72, seed=7):
        rgb, depth = render.render_view(world, view, supersample=1)
        assert rgb.shape == (72, 96, 3) and rgb.dtype == np.float32 and depth.dtype == np.float32
        assert np.all(np.isfinite(depth)) and depth.min() > 1.0
        assert depth.max() < (8.0 if layout == "forward" else 17.0)
        assert rgb.min() >= 0.01 and rgb.max() <= 0.95  # the diffuse radiance range


def test_supersampling_is_the_mean_of_subpixel_renders(forward_world):
    camera = cameras.forward_facing_cameras(2, 40, 30)[1]
    rgb, depth = render.render_view(forward_world, camera, supersample=2)
    offsets = render.subpixel_offsets(2)
    assert sorted(map(tuple, offsets)) == [(-0.25, -0.25), (-0.25, 0.25), (0.25, -0.25), (0.25, 0.25)]
    subpixel = [
        render.render_view(
            forward_world, dataclasses.replace(camera, cx=camera.cx - du, cy=camera.cy - dv), supersample=1
        )
        for du, dv in offsets
    ]
    assert np.allclose(rgb, np.mean([s[0] for s in subpixel], axis=0), atol=1e-6)
    _, centre_depth = render.render_view(forward_world, camera, supersample=1)
    assert np.array_equal(depth, centre_depth)
    assert not np.allclose(rgb, subpixel[0][0])  # the sub-pixel renders differ


@pytest.mark.parametrize("threads", [1, 3])
def test_a_view_rendered_in_bands_equals_it_rendered_at_once(forward_world, threads):
    camera = cameras.forward_facing_cameras(2, 40, 31)[1]
    whole = render.render_view(forward_world, camera, coverage=True, band_rays=1 << 30)
    previous = kernels.set_num_threads(threads)
    try:  # 7 rows a band (7 · 40 · 4 rays): the last band holds 3 rows
        banded = render.render_view(forward_world, camera, coverage=True, band_rays=7 * 40 * 4)
    finally:
        kernels.set_num_threads(previous)
    for a, b in zip(whole, banded, strict=True):
        assert a.shape[:2] == (31, 40) and np.array_equal(a, b)


def test_emitters_are_100_to_1000_times_the_diffuse_radiance(forward_world):
    reference = forward_world.reference_radiance
    gains = [render.luminance(e.radiance) / reference for e in forward_world.emitters]
    assert len(gains) == 3 and all(100 <= g <= 1000 for g in gains)
    view = cameras.forward_facing_cameras(4, 240, 180)[0]
    rgb, _ = render.render_view(forward_world, view)
    y = render.luminance(rgb)
    assert 0.8 * reference < np.median(y) < 1.25 * reference
    brightest = rgb.reshape(-1, 3)[np.argmax(y)]
    assert any(np.allclose(brightest, e.radiance, rtol=1e-5) for e in forward_world.emitters)
    assert 100 * 0.8 < y.max() / np.median(y) < 1000 * 1.25


def test_emitters_are_seen_by_the_reference_views(forward_world):
    view = cameras.forward_facing_cameras(4, 240, 180)[0]
    rgb, _ = render.render_view(forward_world, view)
    for emitter in forward_world.emitters:
        [(u, v)], _ = cameras.project(view, emitter.centre)
        assert np.allclose(rgb[int(v), int(u)], emitter.radiance, rtol=1e-5)


def test_is_visible_detects_an_occluder():
    blocker = Sphere(
        centre=np.array([0.0, 2.0, 0.0]), radius=0.5, rotation=np.eye(3), texture=constant_texture(), albedo=np.ones(3)
    )
    world = World(surfaces=[blocker])
    eye = np.zeros(3)
    assert not is_visible(world, eye, np.array([0.0, 4.0, 0.0]), 0.05)
    assert is_visible(world, eye, np.array([0.0, 1.2, 0.0]), 0.05)
    assert is_visible(world, eye, np.array([2.0, 4.0, 0.0]), 0.05)


def test_emitter_gain_sets_the_radiance():
    world = make_world("360", seed=4, n_emitters=2, emitter_gain=(300.0, 300.0))
    for emitter in world.emitters:
        assert render.luminance(emitter.radiance) == pytest.approx(300 * world.reference_radiance)


def test_make_world_is_deterministic_by_seed():
    view = cameras.forward_facing_cameras(1, 48, 36)[0]
    first, again, other = (render.render_view(make_world("forward", seed=s), view, 1)[0] for s in (2, 2, 3))
    assert np.array_equal(first, again)
    assert not np.allclose(first, other)


def test_make_world_rejects_an_unknown_layout():
    with pytest.raises(ValueError, match="layout"):
        make_world("sideways")


def test_object_layout_writes_foreground_masks(tmp_path):
    """The "object" preset (Table 2's Lego-like scene): black beyond the objects, hemisphere
    views, and gt/mask/*.png exactly where the clean render has light (no lens blur)."""
    from rawtool.io.images import read_exr, read_image
    from rawtool.scene import Scene
    from rawtool.stages import synth

    scene = Scene(tmp_path / "obj")
    m = synth.run(scene, synth.SynthOptions(preset="object", views=3, width=48, height=48, optics_blur=0.0), False)
    assert m["decisions"]["masks"]["value"] is True
    for k in range(3):
        mask = read_image(scene.artifact("synth", "mask", view=f"view_{k:03d}"))[..., 0]
        clean, _ = read_exr(scene.artifact("synth", "linear", view=f"view_{k:03d}"))
        assert set(np.unique(mask)) == {0.0, 1.0}  # binary; both object and background in view
        assert 0.05 < (mask > 0).mean() < 0.9
        assert np.all(clean[mask == 0].max(-1) < clean[mask > 0].max(-1).mean())  # background: at most a partial pixel
        assert (clean.max(-1) == 0)[mask == 0].mean() > 0.9  # and mostly pure black
        assert np.all(clean.max(-1)[mask > 0] > 0)  # foreground: lit (ambient light everywhere)
    cams = json.loads(scene.artifact("synth", "cameras").read_text())
    eyes = np.array([v["camera"]["c2w"] for v in cams["views"]])[:, :3, 3]
    assert np.all(eyes[:, 2] > -0.2)  # the upper hemisphere around the object centre z = -0.2
    assert np.all(np.isfinite([v["depth_range"] for v in cams["views"]]))


def test_room_layouts_write_no_masks(tmp_path):
    from rawtool.scene import Scene
    from rawtool.stages import synth

    scene = Scene(tmp_path / "room")
    m = synth.run(scene, synth.SynthOptions(views=2, width=32, height=24), False)
    assert m["decisions"]["masks"]["value"] is False
    assert not (scene.root / "synth" / "gt" / "mask").exists()
