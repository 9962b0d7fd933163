"""rawtool.geometry against closed forms and brute force, on random inputs."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rawtool import geometry as g
from rawtool.synth.cameras import LOOK_AT, forward_facing_cameras, look_at, orbit_cameras


def random_rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def axis_angle(axis, deg) -> np.ndarray:
    """Rodrigues' formula."""
    k = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    t = np.radians(deg)
    return np.eye(3) + np.sin(t) * kx + (1 - np.cos(t)) * kx @ kx


def c2w_stack(cameras) -> np.ndarray:
    return np.stack([c.c2w for c in cameras])


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), scale=st.floats(0.01, 100.0), n=st.integers(3, 30))
def test_umeyama_recovers_a_similarity(seed, scale, n):
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(n, 3))
    rot, trans = random_rotation(rng), rng.normal(size=3) * 10
    s, r, t = g.umeyama_similarity(src, scale * src @ rot.T + trans)
    assert s == pytest.approx(scale, rel=1e-6)
    np.testing.assert_allclose(r, rot, atol=1e-6)
    np.testing.assert_allclose(t, trans, atol=1e-5 * max(1.0, scale))


def test_umeyama_minimises_squared_error_and_never_reflects():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(20, 3))
    dst = src * np.array([1.0, 1.0, -1.0]) + rng.normal(scale=0.01, size=src.shape)  # a mirror image
    s, r, t = g.umeyama_similarity(src, dst)
    assert np.linalg.det(r) == pytest.approx(1.0)
    best = ((s * src @ r.T + t - dst) ** 2).sum()
    for _ in range(50):  # no nearby proper similarity does better
        r2 = axis_angle(rng.normal(size=3), rng.uniform(0, 5)) @ r
        assert ((s * src @ r2.T + t - dst) ** 2).sum() >= best - 1e-9
    with pytest.raises(ValueError):
        g.umeyama_similarity(np.zeros((3, 3)), np.ones((3, 3)))


def test_rotation_angle_matches_axis_angle():
    rng = np.random.default_rng(2)
    for deg in (0.0, 0.3, 17.0, 90.0, 179.0):
        base = random_rotation(rng)
        assert g.rotation_angle_deg(base, base @ axis_angle(rng.normal(size=3), deg)) == pytest.approx(deg, abs=1e-6)


def test_pose_errors_are_zero_for_a_similar_copy_and_measure_perturbations():
    cams = c2w_stack(forward_facing_cameras(12, 64, 48))
    rng = np.random.default_rng(3)
    rot, trans, scale = random_rotation(rng), rng.normal(size=3), 0.07
    est = g.transform_c2w(cams, scale, rot, trans)  # COLMAP's arbitrary frame
    e = g.pose_errors(est, cams)
    assert e["scale"] == pytest.approx(1 / scale)
    assert e["rotation_error_deg"].max() < 1e-6 and e["position_error"].max() < 1e-9
    assert e["spread"] == pytest.approx(g.spread(cams[:, :3, 3]))
    est[0, :3, :3] = est[0, :3, :3] @ axis_angle([0, 1, 0], 2.0)
    e = g.pose_errors(est, cams)
    # the fit includes orientations, so one perturbed camera of 12 moves it a little
    assert e["rotation_error_deg"][0] == pytest.approx(2.0, abs=0.2) and e["rotation_error_deg"][1:].max() < 0.2


def test_camera_depths_are_z_in_the_camera_frame():
    rng = np.random.default_rng(4)
    c2w = np.eye(4)
    c2w[:3, :3], c2w[:3, 3] = random_rotation(rng), rng.normal(size=3)
    points = rng.normal(size=(50, 3)) * 5
    brute = (np.linalg.inv(c2w) @ np.c_[points, np.ones(50)].T)[2]
    np.testing.assert_allclose(g.camera_depths(c2w, points), brute, atol=1e-12)


def test_depth_bounds_percentiles_and_tail_support():
    z = np.random.default_rng(5).uniform(1, 10, 20000)
    assert g.depth_bounds(z, 0.1, 99.9, min_tail=1) == pytest.approx(tuple(np.percentile(z, [0.1, 99.9])))
    # 20000 points: the 0.1 % tails hold 20 points, so a tail of 3 changes nothing
    assert g.depth_bounds(z, 0.1, 99.9) == pytest.approx(tuple(np.percentile(z, [0.1, 99.9])))
    few = np.r_[np.linspace(2, 5, 300), 40.0]  # one stray far point among a few hundred
    near, far = g.depth_bounds(few)
    assert g.depth_bounds(few, min_tail=1)[1] > 25 and far == pytest.approx(few[-3])  # 3 depths ≥ far
    assert near == pytest.approx(np.sort(few)[2])


def test_layout_detection():
    assert g.detect_layout(c2w_stack(forward_facing_cameras(20, 64, 48)))[0] == "forward"
    layout, angle = g.detect_layout(c2w_stack(orbit_cameras(20, 64, 48)))
    assert layout == "360" and angle > 60


def test_focus_point_of_an_orbit_is_its_centre():
    np.testing.assert_allclose(g.focus_point(c2w_stack(orbit_cameras(24, 64, 48))), LOOK_AT, atol=0.1)


def test_normalisation_forward_and_360():
    cams = c2w_stack(forward_facing_cameras(16, 64, 48))
    n = g.normalisation(cams, "forward", near=2.5)
    m = np.asarray(n["world_to_normalised"])
    assert n["ndc"] and n["scale"] == pytest.approx(1 / (0.75 * 2.5))
    mean_pose = g.average_pose(cams)
    centre = m @ np.r_[mean_pose[:3, 3], 1]
    np.testing.assert_allclose(centre[:3], 0, atol=1e-9)  # recentred on the average camera
    ahead = m @ np.r_[mean_pose[:3, 3] + 2.5 * mean_pose[:3, 2], 1]  # a point at the near bound
    np.testing.assert_allclose(ahead[:3], [0, 0, 1 / 0.75], atol=1e-9)
    orbit = c2w_stack(orbit_cameras(24, 64, 48))
    n = g.normalisation(orbit, "360", near=1.0)
    m = np.asarray(n["world_to_normalised"])
    radii = np.linalg.norm((np.c_[orbit[:, :3, 3], np.ones(24)] @ m.T)[:, :3], axis=1)
    assert not n["ndc"] and radii.max() == pytest.approx(1.0) and radii.min() > 0.8
    with pytest.raises(ValueError):
        g.normalisation(cams, "forward", near=0.0)


def test_average_pose_is_llffs_poses_avg_on_numpy_and_torch():
    """The one average pose (nerf.poses, re-exported here) against LLFF's own `poses_avg`
    (load_llff.py, in its OpenGL axes), on numpy arrays and on torch tensors alike."""
    import torch

    from nerf.poses import average_pose

    def normalize(x):
        return x / np.linalg.norm(x)

    def poses_avg(poses):  # LLFF's, verbatim but for the hwf column
        center = poses[:, :3, 3].mean(0)
        vec2 = normalize(poses[:, :3, 2].sum(0))
        up = poses[:, :3, 1].sum(0)
        vec0 = normalize(np.cross(up, vec2))
        vec1 = normalize(np.cross(vec2, vec0))
        return np.stack([vec0, vec1, vec2, center], 1)

    assert g.average_pose is average_pose
    cams = c2w_stack(forward_facing_cameras(16, 64, 48, seed=3))
    cams[:, :3, :3] = cams[:, :3, :3] @ axis_angle([0.2, 1, 0.1], 8)  # not all looking one way
    ours = g.average_pose(cams)
    np.testing.assert_allclose(g.c2w_to_opengl(ours)[:3], poses_avg(g.c2w_to_opengl(cams)), atol=1e-12)
    np.testing.assert_array_equal(ours[3], [0, 0, 0, 1])
    as_tensor = average_pose(torch.from_numpy(cams))
    assert isinstance(as_tensor, torch.Tensor) and as_tensor.dtype == torch.float64
    np.testing.assert_allclose(as_tensor.numpy(), ours, atol=1e-12)
    single = average_pose(torch.from_numpy(cams).float())
    assert single.dtype == torch.float32
    np.testing.assert_allclose(single.numpy(), ours, atol=1e-6)


def test_llff_round_trip_and_axes_of_a_known_pose():
    # A camera at (1, 2, 3) looking along world +x, image-down along world -z (z is up).
    c2w = look_at([1.0, 2.0, 3.0], [10.0, 2.0, 3.0])
    np.testing.assert_allclose(c2w[:3, :3], [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-12)
    blocks = g.c2w_to_llff(c2w[None], 480, 640, 500.0)
    # LLFF columns: down, right, backwards, centre, hwf
    np.testing.assert_allclose(blocks[0][:, 0], [0, 0, -1], atol=1e-12)  # down = world -z
    np.testing.assert_allclose(blocks[0][:, 1], [0, -1, 0], atol=1e-12)  # right = world -y
    np.testing.assert_allclose(blocks[0][:, 2], [-1, 0, 0], atol=1e-12)  # backwards = world -x
    np.testing.assert_allclose(blocks[0][:, 3:], [[1, 480], [2, 640], [3, 500]])
    back, hwf = g.llff_to_c2w(blocks)
    np.testing.assert_allclose(back[0], c2w, atol=1e-12)
    np.testing.assert_allclose(hwf[0], [480, 640, 500])
    gl = g.c2w_to_opengl(c2w)
    np.testing.assert_allclose(gl[:3, 1], [0, 0, 1], atol=1e-12)  # OpenGL up = world up
    np.testing.assert_allclose(gl[:3, 2], [-1, 0, 0], atol=1e-12)  # +Z points backwards


def test_transform_c2w_keeps_rotations_orthonormal():
    cams = c2w_stack(orbit_cameras(5, 64, 48))
    out = g.transform_c2w(cams, 3.0, axis_angle([1, 2, 3], 40), np.ones(3))
    for m in out:
        np.testing.assert_allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(out[:, :3, 3], 3.0 * cams[:, :3, 3] @ axis_angle([1, 2, 3], 40).T + 1, atol=1e-12)


def test_spiral_path_circles_the_average_pose_looking_at_the_focus_depth():
    cams = c2w_stack(forward_facing_cameras(16, 64, 48))
    near, far = 2.0, 8.0
    path = g.spiral_path(cams, near, far, 20)
    avg = g.average_pose(cams)
    assert path.shape == (20, 4, 4)
    for p in path:  # orthonormal, right-handed OpenCV axes
        np.testing.assert_allclose(p[:3, :3].T @ p[:3, :3], np.eye(3), atol=1e-9)
        assert np.linalg.det(p[:3, :3]) == pytest.approx(1.0)
    target = avg[:3, 3] + g.spiral_focus_depth(near, far) * avg[:3, 2]
    for p in path:
        to_target = target - p[:3, 3]
        np.testing.assert_allclose(p[:3, 2], to_target / np.linalg.norm(to_target), atol=1e-9)
    offsets = (path[:, :3, 3] - avg[:3, 3]) @ avg[:3, :3]
    radii = np.percentile(np.abs((cams[:, :3, 3] - avg[:3, 3]) @ avg[:3, :3]), 90, axis=0)
    assert np.all(np.abs(offsets) <= radii + 1e-9) and np.abs(offsets[:, 0]).max() == pytest.approx(radii[0])
    assert near < g.spiral_focus_depth(near, far) < far


def test_ellipse_path_orbits_the_focus_point():
    cams = c2w_stack(orbit_cameras(24, 64, 48))
    path = g.ellipse_path(cams, 30)
    focus = g.focus_point(cams)
    assert path.shape == (30, 4, 4)
    for p in path:
        to_focus = focus - p[:3, 3]
        np.testing.assert_allclose(p[:3, 2], to_focus / np.linalg.norm(to_focus), atol=1e-9)
    r_path = np.linalg.norm(path[:, :3, 3] - focus, axis=-1)
    r_cams = np.linalg.norm(cams[:, :3, 3] - focus, axis=-1)
    assert 0.8 * r_cams.min() < r_path.min() and r_path.max() < 1.2 * r_cams.max()
    # the cameras' up stays up
    assert np.all(path[:, :3, 1] @ cams[:, :3, 1].mean(0) > 0.5)
