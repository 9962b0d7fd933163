"""rawtool.cameras: its one table of COLMAP camera models against pycolmap, cameras.json ↔
Cameras ↔ COLMAP binary models (pycolmap) for every model, `scaled` against the pixel grid of a
resampled image, `to_nerf` against pycolmap's own projection, and a torch-free import."""

import json
import subprocess
import sys

import numpy as np
import pycolmap
import pytest
import torch

from nerf.rays import pixel_rays, project
from rawtool.cameras import CAMERA_MODELS, MODEL_PARAMS, Cameras
from rawtool.errors import RawtoolError
from rawtool.io import colmap
from rawtool.synth.cameras import forward_facing_cameras

WIDTH, HEIGHT = 240, 180
PARAMS = {  # COLMAP order
    "SIMPLE_PINHOLE": (300.0, 121.0, 89.0),
    "PINHOLE": (300.0, 310.0, 121.0, 89.0),
    "SIMPLE_RADIAL": (300.0, 121.0, 89.0, -0.12),
    "RADIAL": (300.0, 121.0, 89.0, -0.12, 0.03),
    "OPENCV": (300.0, 310.0, 118.0, 92.0, -0.12, 0.03, 1e-3, -2e-3),
}
DISTORTED = ("SIMPLE_RADIAL", "RADIAL", "OPENCV")
README_CAMERA_KEYS = ["model", "width", "height", "fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"]


def random_c2w(rng, n):
    c2w = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        q, r = np.linalg.qr(rng.normal(size=(3, 3)))
        q = q * np.sign(np.diag(r))
        c2w[i, :3, :3] = q if np.linalg.det(q) > 0 else -q
        c2w[i, :3, 3] = rng.normal(size=3) * 2
    return c2w


def cameras_of(model, n=4, seed=0):
    return Cameras(
        model,
        WIDTH,
        HEIGHT,
        PARAMS[model],
        random_c2w(np.random.default_rng(seed), n),
        [f"view_{i:03d}" for i in range(n)],
    )


def points_in_view(cameras, i, n, rng):
    """World points (n×3) that view i sees inside its image, at z-depths 1…10."""
    u, v = rng.uniform(0, cameras.width, n), rng.uniform(0, cameras.height, n)
    fx, fy, cx, cy = cameras.intrinsics
    z = rng.uniform(1, 10, n)
    cam = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], -1)  # pinhole: distortion moves them a little
    return cam @ cameras.c2w[i, :3, :3].T + cameras.c2w[i, :3, 3]


def pycolmap_camera(cameras):
    return pycolmap.Camera(model=cameras.model, width=cameras.width, height=cameras.height, params=list(cameras.params))


def pycolmap_pixels(cameras, i, points):
    """Pixels of world points in view i by pycolmap's own camera model."""
    w2c = np.linalg.inv(cameras.c2w[i])
    return pycolmap_camera(cameras).img_from_cam(points @ w2c[:3, :3].T + w2c[:3, 3])


# -- the table --------------------------------------------------------------------------------------


@pytest.mark.parametrize("model", CAMERA_MODELS)
def test_parameter_table_is_colmaps(model):
    ref = pycolmap.Camera.create_from_model_name(1, model, 100.0, 64, 48)
    assert ref.params_info == ", ".join(MODEL_PARAMS[model])
    cam = pycolmap_camera(cameras_of(model))
    ours = cameras_of(model)
    assert (ours.fx, ours.fy) == (cam.focal_length_x, cam.focal_length_y)
    assert (ours.cx, ours.cy) == (cam.principal_point_x, cam.principal_point_y)
    extra = [float(cam.params[i]) for i in cam.extra_params_idxs()]
    assert [d for d in ours.distortion if d] == [e for e in extra if e]


def test_derived_terms_of_each_model():
    one = np.eye(4)[None]
    assert Cameras("SIMPLE_PINHOLE", 4, 4, [5, 1, 2], one, ["a"]).intrinsics == (5, 5, 1, 2)
    assert Cameras("SIMPLE_PINHOLE", 4, 4, [5, 1, 2], one, ["a"]).distortion == (0, 0, 0, 0)
    assert Cameras("PINHOLE", 4, 4, [5, 6, 1, 2], one, ["a"]).intrinsics == (5, 6, 1, 2)
    assert cameras_of("SIMPLE_RADIAL").distortion == (-0.12, 0, 0, 0)
    assert cameras_of("RADIAL").distortion == (-0.12, 0.03, 0, 0)
    opencv = cameras_of("OPENCV")
    assert opencv.intrinsics + opencv.distortion == PARAMS["OPENCV"]
    assert cameras_of("RADIAL").intrinsics == (300, 300, 121, 89)
    with pytest.raises(RawtoolError, match="FISHEYE"):
        Cameras("FISHEYE", 4, 4, [1], one, ["a"])
    with pytest.raises(RawtoolError, match="4 parameters"):
        Cameras("PINHOLE", 4, 4, [5, 1, 2], one, ["a"])
    with pytest.raises(RawtoolError, match="names"):
        Cameras("PINHOLE", 4, 4, [5, 5, 1, 2], one, ["a", "b"])


# -- cameras.json ↔ Cameras ↔ COLMAP binary model ------------------------------------------------------


@pytest.mark.parametrize("model", CAMERA_MODELS)
def test_round_trip_cameras_json_and_colmap_binary_model(model, tmp_path):
    cams = cameras_of(model)
    files = {n: f"images/{n}.jpg" for n in cams.names}
    written = json.loads(json.dumps(cams.to_json(files)))  # as it lies in poses/cameras.json
    assert list(written["camera"]) == README_CAMERA_KEYS
    assert all(list(v) == ["name", "file", "c2w"] for v in written["views"])
    from_json = Cameras.from_json(written)
    assert (from_json.model, from_json.params, from_json.names) == (model, PARAMS[model], cams.names)
    np.testing.assert_array_equal(from_json.c2w, cams.c2w)

    colmap.write_model(colmap.model_from_cameras(from_json, [f"{n}.jpg" for n in cams.names]), tmp_path / "0")
    assert (tmp_path / "0" / "cameras.bin").is_file() and (tmp_path / "0" / "images.bin").is_file()
    rec = pycolmap.Reconstruction(tmp_path / "0")  # pycolmap's own reading of the binary model
    (cam,) = rec.cameras.values()
    assert cam.model_name == model and (cam.width, cam.height) == (WIDTH, HEIGHT)
    assert tuple(cam.params) == PARAMS[model]
    for image in rec.images.values():
        i = cams.names.index(image.name.removesuffix(".jpg"))
        np.testing.assert_allclose(image.projection_center(), cams.c2w[i, :3, 3], atol=1e-12)
        np.testing.assert_allclose(image.viewing_direction(), cams.c2w[i, :3, 2], atol=1e-12)

    back = colmap.model_cameras(colmap.read_model(tmp_path / "0"))
    assert (back.model, back.width, back.height, back.params, back.names) == (
        model,
        WIDTH,
        HEIGHT,
        PARAMS[model],
        cams.names,
    )
    np.testing.assert_allclose(back.c2w, cams.c2w, atol=1e-12)
    again = back.to_json(files)
    assert again["camera"] == written["camera"]
    for a, b in zip(again["views"], written["views"]):
        assert (a["name"], a["file"]) == (b["name"], b["file"])
        np.testing.assert_allclose(a["c2w"], b["c2w"], atol=1e-12)


def test_an_existing_cameras_json_reads_and_writes_back_the_same():
    """A poses/cameras.json as `rawtool poses` wrote it before this type existed."""
    c2w = [[0.99, 0.0, -0.141067, 0.3], [0.0, 1.0, 0.0, -0.1], [0.141067, 0.0, 0.99, 0.05], [0.0, 0.0, 0.0, 1.0]]
    old = {
        "convention": "c2w is camera-to-world, …",
        "source": "colmap",
        "model": "poses/sparse/0",
        "camera": {
            "model": "SIMPLE_RADIAL",
            "width": 240,
            "height": 180,
            "fx": 251.25,
            "fy": 251.25,
            "cx": 120.0,
            "cy": 90.0,
            "k1": -0.0105,
            "k2": 0.0,
            "p1": 0.0,
            "p2": 0.0,
        },
        "views": [
            {"name": "view_000", "file": "images/view_000.jpg", "c2w": c2w},
            {"name": "view_001", "file": "images/view_001.jpg", "c2w": c2w},
        ],
        "unregistered": [],
        "feature_scale": 1.0,
    }
    cams = Cameras.from_json(old)
    assert cams.model == "SIMPLE_RADIAL" and cams.params == (251.25, 120.0, 90.0, -0.0105)
    assert cams.to_json({v["name"]: v["file"] for v in old["views"]}) == {
        "camera": old["camera"],
        "views": old["views"],
    }
    with pytest.raises(RawtoolError, match="poses/cameras.json: malformed"):
        Cameras.from_json({"camera": {"model": "PINHOLE"}, "views": []}, "poses/cameras.json")


def test_select_renamed_and_synth_views():
    cams = cameras_of("OPENCV", n=5)
    sub = cams.select(["view_003", "view_001"])
    assert sub.names == ("view_003", "view_001") and sub.params == cams.params
    np.testing.assert_array_equal(sub.c2w, cams.c2w[[3, 1]])
    with pytest.raises(RawtoolError, match="view_009"):
        cams.select(["view_009"])
    assert cams.renamed("abcde").names == tuple("abcde")
    truth = forward_facing_cameras(3, 64, 48, seed=2)
    views = [{"name": f"v{i}", "camera": c.to_json()} for i, c in enumerate(truth)]
    gt = Cameras.from_synth_views(views)
    assert gt.model == "PINHOLE" and gt.intrinsics == (truth[0].fx, truth[0].fy, truth[0].cx, truth[0].cy)
    np.testing.assert_array_equal(gt.c2w, np.stack([c.c2w for c in truth]))
    views[2]["camera"]["fx"] += 1
    with pytest.raises(RawtoolError, match="v2"):
        Cameras.from_synth_views(views)


def test_llff_poses_bounds_round_trip(tmp_path):
    cams = cameras_of("OPENCV", n=3)
    colmap.write_poses_bounds(tmp_path / "pb.npy", cams, np.tile([1.0, 9.0], (3, 1)))
    rows = np.load(tmp_path / "pb.npy")
    np.testing.assert_array_equal(rows[:, [4, 9, 14]], np.tile([HEIGHT, WIDTH, cams.fx], (3, 1)))  # hwf
    back, near_far = colmap.read_poses_bounds(tmp_path / "pb.npy")
    assert back.model == "PINHOLE" and back.intrinsics == (cams.fx, cams.fx, WIDTH / 2, HEIGHT / 2)
    assert back.names == ("0", "1", "2") and (near_far == [1.0, 9.0]).all()
    np.testing.assert_allclose(back.c2w, cams.c2w, atol=1e-12)


# -- scaled ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("model", CAMERA_MODELS)
@pytest.mark.parametrize("size", [(120, 90), (480, 360), (100, 81)])
def test_scaled_maps_pixels_as_the_resampled_image(model, size):
    """A point's pixel in the image resampled to W'×H' is (u·W'/W, v·H'/H): pixel edges at 0
    and at the image size stay put. Projections by pycolmap, at both sizes."""
    rng = np.random.default_rng(7)
    cams = cameras_of(model)
    scaled = cams.scaled(*size)
    assert (scaled.width, scaled.height) == size and scaled.names == cams.names
    sx, sy = size[0] / WIDTH, size[1] / HEIGHT
    for i in range(len(cams)):
        points = points_in_view(cams, i, 50, rng)
        np.testing.assert_allclose(
            pycolmap_pixels(scaled, i, points), pycolmap_pixels(cams, i, points) * [sx, sy], rtol=1e-12, atol=1e-9
        )
    if sx == sy:  # COLMAP's own rescaling agrees (it averages the scales of one focal length)
        ref = pycolmap_camera(cams)
        ref.rescale(*size)
        assert scaled.model == model
        np.testing.assert_allclose(scaled.params, ref.params, rtol=1e-12)
    else:  # one focal length cannot hold two scales: the model that can, nothing rounded
        two_focal = {"SIMPLE_PINHOLE": "PINHOLE", "SIMPLE_RADIAL": "OPENCV", "RADIAL": "OPENCV"}
        assert scaled.model == two_focal.get(model, model)
    back = scaled.scaled(WIDTH, HEIGHT)
    np.testing.assert_allclose(back.intrinsics + back.distortion, cams.intrinsics + cams.distortion, rtol=1e-12)


# -- to_nerf ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("model", CAMERA_MODELS)
def test_to_nerf_projects_like_pycolmap(model, tmp_path):
    """The NeRF backend's cameras put a world point at the pixel where pycolmap's projection
    (the binary model's image pose and camera) puts it; and their ray through that pixel
    passes through the point."""
    rng = np.random.default_rng(11)
    cams = cameras_of(model, n=3)
    nerf_cams = cams.to_nerf()
    assert nerf_cams.c2w.dtype == torch.float32 and (nerf_cams.width, nerf_cams.height) == (WIDTH, HEIGHT)
    torch.testing.assert_close(nerf_cams.intrinsics, torch.tensor([cams.intrinsics] * 3))
    torch.testing.assert_close(nerf_cams.distortion, torch.tensor([cams.distortion] * 3))
    colmap.write_model(colmap.model_from_cameras(cams), tmp_path)
    rec = pycolmap.Reconstruction(tmp_path)
    for image in rec.images.values():
        i = cams.names.index(image.name)
        points = points_in_view(cams, i, 40, rng)
        ref = np.stack([image.project_point(p) for p in points])
        np.testing.assert_allclose(ref, pycolmap_pixels(cams, i, points), atol=1e-9)
        index = torch.full((len(points),), i)
        uv, z = project(nerf_cams, index, torch.tensor(points, dtype=torch.float32))
        np.testing.assert_allclose(uv.numpy(), ref, atol=2e-3)
        origins, dirs = pixel_rays(nerf_cams, index, torch.tensor(ref[:, 0]).float(), torch.tensor(ref[:, 1]).float())
        np.testing.assert_allclose((origins + z[:, None] * dirs).numpy(), points, atol=2e-4 * 10)


def test_scaled_to_nerf_is_what_the_views_of_a_binned_scene_get():
    """views.load_views: cameras.json at the JPEG size, raw frames binned 2×2."""
    cams = cameras_of("SIMPLE_RADIAL")
    binned = cams.scaled(WIDTH // 2, HEIGHT // 2).to_nerf()
    fx, fy, cx, cy = cams.intrinsics
    torch.testing.assert_close(binned.intrinsics[0], torch.tensor([fx / 2, fy / 2, cx / 2, cy / 2]))
    torch.testing.assert_close(binned.distortion[0], torch.tensor([-0.12, 0.0, 0.0, 0.0]))


def test_cameras_and_bounds_import_without_torch():
    code = (
        "import sys; import rawtool.cameras, rawtool.geometry, rawtool.stages.bounds; "
        "assert 'torch' not in sys.modules, 'torch imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
