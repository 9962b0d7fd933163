"""`rawtool poses` with real pycolmap runs (CPU): synthetic scenes against ground truth, the retry
path on the dark preset, real photos, shipped poses, exports and bad input.

COLMAP runs once per scene (session fixtures, shared with test_bounds.py); scenes are small
(12 views of 240×180, real photos downscaled for SIFT) to keep the suite fast on 2 cores.
"""

import json
import shutil

import numpy as np
import pytest
from conftest import assert_one_line_error, make_scene, run_cli, shared_data

from rawtool import geometry as g
from rawtool.cameras import Cameras
from rawtool.io import colmap
from rawtool.io.images import write_jpeg, write_png
from rawtool.scene import Scene
from rawtool.stages import bounds, ingest
from rawtool.stages import poses as stage
from rawtool.synth.cameras import forward_facing_cameras

DARK_FORCED_FAILURE = {"1": {"init_min_num_inliers": 100000}}  # attempt 1 cannot find an initial pair


def assert_nothing_written(root):
    assert not (root / "poses").exists()
    assert not [p for p in root.iterdir() if p.name.startswith(".")]


def copy_images(src, scene_root, pattern="*"):
    (scene_root / "images").mkdir(parents=True)
    for f in sorted(src.glob(pattern)):
        shutil.copy(f, scene_root / "images" / f.name)
    return Scene(scene_root)


# -- shared fixtures (test_bounds.py imports them) -------------------------------------------------
# A session fixture imported into a second module gets a second cache there; `_once` keeps one
# COLMAP run per scene for the whole session.
_RUNS: dict = {}


def _once(key, make):
    if key not in _RUNS:
        _RUNS[key] = make()
    return _RUNS[key]


@pytest.fixture(scope="session")
def demo_posed(tmp_path_factory):
    """The demo preset with 12 views, posed with the sequential matcher (forced)."""

    def make():
        scene = make_scene(tmp_path_factory.mktemp("demo_poses"), "demo", views=12)
        return scene, stage.run(scene, stage.PosesOptions(matcher="sequential"), progress=False)

    return _once("demo", make)


@pytest.fixture(scope="session")
def dark_posed(tmp_path_factory):
    """The dark preset with 16 views, darkened to brightness 0.15; attempt 1 is made to fail for
    real, 40 % must register (the 1/30 s half of the views does; the 1/120 s half is too noisy
    for SIFT at that brightness)."""
    scene = make_scene(tmp_path_factory.mktemp("dark_poses"), "dark", views=16, brightness=0.15)
    cfg = stage.PosesOptions(min_registered=0.4, options=DARK_FORCED_FAILURE)
    return scene, stage.run(scene, cfg, progress=False)


@pytest.fixture(scope="session")
def fern_posed(tmp_path_factory):
    """LLFF fern at 1/8 size (504×378), without its poses_bounds.npy (so COLMAP runs)."""
    src = shared_data("multiview", "llff_fern")

    def make():
        scene = copy_images(src / "images_8", tmp_path_factory.mktemp("fern") / "fern")
        return scene, stage.run(scene, progress=False), src / "poses_bounds.npy"

    return _once("fern", make)


# -- synthetic scenes against ground truth -------------------------------------------------------------


def test_demo_registers_all_views_accurately(demo_posed):
    scene, m = demo_posed
    f = m["figures"]
    assert f["registered"] == f["images"] == 12
    assert f["rotation_error_max_deg"] < 0.5
    assert f["position_error_spread"] < 0.01 and f["position_error_max_spread"] < 0.02
    assert f["mean_reprojection_error_px"] < 1.0
    attempt = m["decisions"]["attempts"]["value"][0]
    assert attempt["seed"] == 0 and attempt["options"] == {} and attempt["registered"] == 12
    assert attempt["seconds"] > 0 and attempt["rotation_error_deg"] == f["rotation_error_deg"]
    assert m["decisions"]["matcher"]["value"] == "sequential" and "--matcher" in m["decisions"]["matcher"]["why"]
    assert m["decisions"]["camera_model"]["value"] == "SIMPLE_RADIAL"
    assert m["timings"]["attempt_1_s"] == attempt["seconds"]
    assert not m["warnings"]


def test_outputs_agree_with_each_other_and_the_model(demo_posed):
    scene, _ = demo_posed
    rec = colmap.read_model(scene.artifact("poses", "sparse"))
    assert rec.num_reg_images() == 12
    cams = json.loads(scene.artifact("poses", "cameras").read_text())
    assert cams["source"] == "colmap" and cams["model"] == "poses/sparse/0" and cams["unregistered"] == []
    model = colmap.model_poses(rec)
    assert cams["camera"] == colmap.model_cameras(rec).camera_json() and cams["camera"]["model"] == "SIMPLE_RADIAL"
    assert cams["camera"]["fx"] == cams["camera"]["fy"] == rec.cameras[1].params[0]
    assert cams["camera"]["k1"] == rec.cameras[1].params[3]  # COLMAP's k
    for v in cams["views"]:
        np.testing.assert_allclose(v["c2w"], model[v["name"] + ".jpg"], atol=1e-9)
        assert (scene.root / v["file"]).is_file()
    tf = json.loads(scene.artifact("poses", "transforms").read_text())
    assert tf["w"] == 240 and tf["h"] == 180 and tf["fl_x"] == cams["camera"]["fx"] and tf["k1"] == cams["camera"]["k1"]
    for frame, v in zip(tf["frames"], cams["views"]):
        assert (scene.stage_dir("poses") / frame["file_path"]).resolve() == (scene.root / v["file"]).resolve()
        gl = np.asarray(frame["transform_matrix"])
        cv = np.asarray(v["c2w"])
        np.testing.assert_allclose(gl[:3, 0], cv[:3, 0])  # right
        np.testing.assert_allclose(gl[:3, 1], -cv[:3, 1])  # up = -down
        np.testing.assert_allclose(gl[:3, 2], -cv[:3, 2])  # back = -forward
        np.testing.assert_allclose(gl[:3, 3], cv[:3, 3])
    assert not (scene.stage_dir("poses") / ".work").exists()


def test_dark_preset_retries_after_a_real_failure(dark_posed):
    scene, m = dark_posed
    attempts = m["decisions"]["attempts"]["value"]
    first = attempts[0]
    assert first["registered"] == 0 and first["failure"].startswith("no model")
    assert first["options"]["init_min_num_inliers"] == 100000 and first["seconds"] > 0
    assert len(attempts) >= 2 and [a["seed"] for a in attempts] == list(range(len(attempts)))
    assert attempts[1]["options"]["init_min_tri_angle"] == 4.0  # relaxed on the retry
    assert attempts[1]["features"] == "reused from attempt 1"
    last = attempts[-1]
    assert last["registered"] >= 7 and m["figures"]["registered"] == max(a["registered"] for a in attempts)
    for a in attempts:
        assert {"seed", "options", "registered", "mean_reprojection_error_px", "seconds", "match_seed"} <= set(a)
    assert "rotation_error_deg" in last  # scored against the ground truth per attempt
    # the dark fast-shutter JPEGs do not register: listed, warned about, left out of transforms.json
    cams = json.loads(scene.artifact("poses", "cameras").read_text())
    tf = json.loads(scene.artifact("poses", "transforms").read_text())
    assert len(cams["unregistered"]) == 16 - m["figures"]["registered"] > 0
    assert len(m["warnings"]) == 1 and "excluded from training" in m["warnings"][0]
    assert all(f"{n}.jpg" in m["warnings"][0] for n in cams["unregistered"])
    assert len(tf["frames"]) == len(cams["views"]) == m["figures"]["registered"]
    assert m["decisions"]["unregistered"]["value"] == cams["unregistered"]


def test_failure_after_all_attempts_is_one_line_and_keeps_the_previous_model(dark_posed):
    scene, before = dark_posed
    r = run_cli("poses", scene.root, "-q", "--attempts", 2, "--option", "all:init_min_num_inliers=100000")
    assert_one_line_error(r, "registered", "attempt 1: 0, attempt 2: 0", "--option")
    after = json.loads((scene.stage_dir("poses") / "manifest.json").read_text())
    assert after == before
    assert not [p for p in scene.root.iterdir() if p.name.startswith(".")]


def test_previews_from_raw_frames_when_a_scene_has_no_jpegs(tmp_path):
    scene = make_scene(tmp_path / "s", "demo", views=8)
    shutil.rmtree(scene.images_dir)
    r = run_cli("poses", scene.root)
    assert_one_line_error(r, "run `rawtool ingest")
    ingest.run(scene, progress=False)
    m = stage.run(scene, stage.PosesOptions(attempts=2), progress=False)
    assert m["decisions"]["images"]["value"] == "previews"
    assert m["figures"]["registered"] == 8 and m["figures"]["rotation_error_max_deg"] < 1.0
    assert list(m["inputs"]) == ["ingest/manifest.json"]
    cams = json.loads(scene.artifact("poses", "cameras").read_text())
    assert cams["views"][0]["file"] == "poses/previews/view_000.jpg"
    assert (scene.root / cams["views"][0]["file"]).is_file()
    assert scene.state("poses")[0] == "done"


# -- real photos ------------------------------------------------------------------------------------------


def test_sceaux_castle_registers_all_11_images(tmp_path):
    scene = copy_images(shared_data("multiview", "sceaux_castle", "images"), tmp_path / "sceaux")
    m = stage.run(scene, stage.PosesOptions(max_image_size=800), progress=False)
    assert m["figures"]["registered"] == m["figures"]["images"] == 11
    assert m["decisions"]["matcher"]["value"] == "exhaustive"
    assert m["decisions"]["feature_size"]["value"] == 800
    cams = json.loads(scene.artifact("poses", "cameras").read_text())
    assert cams["camera"]["width"] > 2000 and cams["feature_scale"] < 0.3  # intrinsics at full size
    assert m["decisions"]["ground_truth"]["value"] is None


def test_fern_camera_centres_agree_with_llff(fern_posed):
    scene, m, reference = fern_posed
    assert m["figures"]["registered"] == 20
    ref, _ = colmap.read_poses_bounds(reference)
    cams = json.loads(scene.artifact("poses", "cameras").read_text())
    assert [v["name"] for v in cams["views"]] == [f"image{i:03d}" for i in range(20)]  # LLFF rows: name order
    est = np.stack([np.asarray(v["c2w"]) for v in cams["views"]])
    e = g.pose_errors(est, ref.c2w)
    assert e["position_error"].max() / e["spread"] < 0.02
    assert e["rotation_error_deg"].max() < 1.0
    assert cams["camera"]["fx"] * 8 == pytest.approx(ref.fx, rel=0.05)  # images_8: 1/8 of LLFF's focal
    assert np.load(reference)[0, 14] == ref.fx  # hwf's f


# -- shipped poses ----------------------------------------------------------------------------------------


def test_shipped_sparse_model_skips_colmap(demo_posed, tmp_path):
    src, _ = demo_posed
    scene = copy_images(src.images_dir, tmp_path / "shipped")
    shutil.copytree(src.artifact("poses", "sparse"), scene.sparse_dir)
    r = run_cli("poses", scene.root, "--json")
    assert r.exit_code == 0, r.output
    m = json.loads(r.output)
    assert m["decisions"]["colmap"]["value"] == "skipped" and "--force" in m["decisions"]["colmap"]["why"]
    assert m["decisions"]["sparse_model"]["value"] == "left out"
    assert not scene.artifact("poses", "sparse").exists()
    assert m["figures"]["registered"] == 12 and "sparse/0/images.bin" in m["inputs"]
    cams = json.loads(scene.artifact("poses", "cameras").read_text())
    assert cams["model"] == "sparse/0"
    b = bounds.run(scene)
    assert b["decisions"]["source"]["value"] == "sparse/0" and b["figures"]["views"] == 12
    assert scene.artifact("bounds", "poses_bounds").is_file()
    (scene.images_dir / "view_000.jpg").write_bytes((scene.images_dir / "view_001.jpg").read_bytes())
    assert scene.state("poses")[0] == "stale"


def test_shipped_poses_bounds_only(tmp_path):
    """A RawNeRF-style scene with only poses_bounds.npy: poses and bounds come from it."""
    scene = Scene(tmp_path / "llff")
    scene.images_dir.mkdir(parents=True)
    cams = forward_facing_cameras(4, 80, 60)
    c2w = np.stack([c.c2w for c in cams])
    shipped = Cameras("PINHOLE", 800, 600, (700.0, 700.0, 400.0, 300.0), c2w, [f"im{i}" for i in range(4)])
    colmap.write_poses_bounds(scene.poses_bounds, shipped, np.tile([2.0, 9.0], (4, 1)))
    for i in range(4):
        write_png(scene.images_dir / f"im{i}.png", np.zeros((60, 80, 3), np.uint8))
    m = stage.run(scene, progress=False)
    assert m["decisions"]["colmap"]["value"] == "skipped" and m["figures"]["registered"] == 4
    out = json.loads(scene.artifact("poses", "cameras").read_text())
    assert out["camera"]["fx"] == pytest.approx(70.0) and out["camera"]["width"] == 80
    assert out["camera"] == shipped.scaled(80, 60).camera_json()  # the hwf camera, scaled to the images
    assert out["camera"]["model"] == "PINHOLE" and (out["camera"]["cx"], out["camera"]["cy"]) == (40.0, 30.0)
    assert [v["name"] for v in out["views"]] == ["im0", "im1", "im2", "im3"]
    assert "scaled ×0.1" in m["decisions"]["intrinsics"]["why"]
    np.testing.assert_allclose(out["views"][2]["c2w"], c2w[2], atol=1e-12)
    assert out["shipped_bounds"]["im3"] == [2.0, 9.0]


# -- exports in their consumers' conventions ------------------------------------------------------------------


def test_poses_bounds_loads_as_llff_does(tmp_path):
    # camera at (1, 2, 3) looking along world +x with world +z up (OpenCV c2w columns right, down, forward)
    c2w = np.eye(4)
    c2w[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=float)
    c2w[:3, 3] = [1, 2, 3]
    camera = Cameras("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0), c2w[None], ["a"])
    colmap.write_poses_bounds(tmp_path / "pb.npy", camera, np.array([[0.5, 20.0]]))
    rows = np.load(tmp_path / "pb.npy")
    assert rows.shape == (1, 17)
    # LLFF's load_llff_data: reshape to 3×5, then [x, y, z] = [down, right, back] → [right, up, back] (OpenGL)
    p = rows[:, :15].reshape(-1, 3, 5)
    bds = rows[:, 15:]
    p = np.concatenate([p[:, :, 1:2], -p[:, :, 0:1], p[:, :, 2:]], 2)
    np.testing.assert_allclose(p[0, :, 0], [0, -1, 0])  # right: world -y (looking along +x, z up)
    np.testing.assert_allclose(p[0, :, 1], [0, 0, 1])  # up: world +z
    np.testing.assert_allclose(-p[0, :, 2], [1, 0, 0])  # viewing direction: world +x
    np.testing.assert_allclose(p[0, :, 3], [1, 2, 3])
    np.testing.assert_allclose(p[0, :, 4], [480, 640, 500])
    np.testing.assert_allclose(bds[0], [0.5, 20.0])
    back, nf = colmap.read_poses_bounds(tmp_path / "pb.npy")
    np.testing.assert_allclose(back.c2w[0], c2w, atol=1e-12)
    assert back.camera_json() == camera.camera_json() and (nf == [[0.5, 20.0]]).all()


def test_transforms_json_loads_as_nerfstudio_does(tmp_path):
    c2w = np.eye(4)
    c2w[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=float)
    camera = Cameras("OPENCV", 64, 48, (50.0, 51.0, 32.0, 24.0, 0.01, 0.0, 0.0, 0.0), c2w[None], ["a"])
    colmap.write_transforms_json(tmp_path / "transforms.json", camera, ["../images/a.jpg"])
    tf = json.loads((tmp_path / "transforms.json").read_text())
    assert (tf["fl_x"], tf["fl_y"], tf["cx"], tf["cy"], tf["w"], tf["h"], tf["k1"]) == (
        50.0,
        51.0,
        32.0,
        24.0,
        64,
        48,
        0.01,
    )
    assert tf["camera_model"] == "OPENCV" and tf["frames"][0]["file_path"] == "../images/a.jpg"
    # nerfstudio's OPENCV holds COLMAP's one-term SIMPLE_RADIAL: its k is k1
    simple = Cameras("SIMPLE_RADIAL", 64, 48, (50.0, 32.0, 24.0, -0.02), c2w[None], ["a"])
    colmap.write_transforms_json(tmp_path / "simple.json", simple, ["../images/a.jpg"])
    tf = json.loads((tmp_path / "simple.json").read_text())
    assert (tf["fl_x"], tf["fl_y"], tf["k1"], tf["k2"], tf["p1"], tf["p2"]) == (50.0, 50.0, -0.02, 0.0, 0.0, 0.0)
    m = np.asarray(tf["frames"][0]["transform_matrix"])
    # nerfstudio: OpenGL camera axes; a camera looks along -Z (its third column negated)
    np.testing.assert_allclose(-m[:3, 2], [1, 0, 0])
    np.testing.assert_allclose(m[:3, 1], [0, 0, 1])
    np.testing.assert_allclose(m[:3, 0], [0, -1, 0])


def test_sequential_pairs_cover_neighbours_and_close_loops():
    pairs = colmap.sequential_pairs(120, overlap=5, loop_period=10)
    assert all(i < j for i, j in pairs) and len(set(pairs)) == len(pairs)
    assert (0, 5) in pairs and (0, 6) not in pairs and (0, 8) in pairs  # neighbours, then quadratic offsets
    assert (0, 110) in pairs and (30, 100) in pairs  # keyframe loop closure
    assert len(pairs) < 120 * 119 / 2 / 4


# -- options and bad input --------------------------------------------------------------------------------


def test_option_parsing():
    assert stage.parse_options(["1:init_min_num_inliers=50", "sift_peak_threshold=0.004"]) == {
        "1": {"init_min_num_inliers": 50},
        "all": {"sift_peak_threshold": 0.004},
    }
    cfg = stage.PosesOptions(options={"2": {"init_min_tri_angle": 1.0}})
    assert stage.attempt_options(cfg, 0) == {}
    assert stage.attempt_options(cfg, 1)["init_min_tri_angle"] == 1.0
    assert stage.attempt_options(cfg, 9) == stage.RELAXATION[-1]
    for bad in ("nonsense=1", "x:init_min_num_inliers=1", "init_min_num_inliers=many", "init_min_num_inliers"):
        with pytest.raises(stage.RawtoolError):
            stage.parse_options([bad])


def test_help():
    for cmd in ("poses", "bounds"):
        r = run_cli(cmd, "--help")
        assert r.exit_code == 0 and "Usage" in r.output


def noise_image(seed, w=160, h=120):
    return (np.random.default_rng(seed).uniform(0, 255, (h, w, 3))).astype(np.uint8)


def test_fewer_than_three_images(tmp_path):
    root = tmp_path / "two"
    (root / "images").mkdir(parents=True)
    for i in range(2):
        write_jpeg(root / "images" / f"{i}.jpg", noise_image(i))
    assert_one_line_error(run_cli("poses", root), "2 image(s)", "at least 3")
    assert_nothing_written(root)


def test_unreadable_image(tmp_path):
    root = tmp_path / "broken"
    (root / "images").mkdir(parents=True)
    for i in range(3):
        write_jpeg(root / "images" / f"{i}.jpg", noise_image(i))
    (root / "images" / "1.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    assert_one_line_error(run_cli("poses", root), "1.jpg", "unreadable")
    assert_nothing_written(root)
    good = (root / "images" / "2.jpg").read_bytes()
    (root / "images" / "1.jpg").write_bytes(good[: len(good) // 2])  # truncated: decodes to grey
    assert_one_line_error(run_cli("poses", root), "1.jpg", "unreadable", "Premature end")
    assert_nothing_written(root)


def test_images_without_overlap(tmp_path):
    root = tmp_path / "apart"
    (root / "images").mkdir(parents=True)
    for i in range(3):
        write_jpeg(root / "images" / f"{i}.jpg", noise_image(10 + i))
    assert_one_line_error(run_cli("poses", root, "-q", "--attempts", 2), "no two of the 3 images overlap")
    assert_nothing_written(root)
    # a shipped model does not stop --force from running COLMAP (and failing the same way)
    (root / "sparse" / "0").mkdir(parents=True)
    assert_one_line_error(run_cli("poses", root, "-q", "--attempts", 1, "--force"), "overlap")
    assert not (root / "poses").exists()


def test_no_images_at_all(tmp_path):
    (tmp_path / "empty").mkdir()
    assert_one_line_error(run_cli("poses", tmp_path / "empty"), "no images")
    assert_one_line_error(run_cli("poses", tmp_path / "missing"), "no such scene folder")


# -- orientation -------------------------------------------------------------------------------------


def set_dng_orientation(path, code: int) -> None:
    """Overwrite a DNG's Orientation tag in place (synth writes one, 1)."""
    import tifffile

    with tifffile.TiffFile(path, mode="r+b") as tif:
        tif.pages.first.tags["Orientation"].overwrite(code)


def write_tagged_jpeg(path, pixels, code: int) -> None:
    """A JPEG whose EXIF Orientation is `code` (how a phone stores a portrait shot)."""
    import OpenImageIO as oiio

    out = oiio.ImageOutput.create(str(path))
    spec = oiio.ImageSpec(pixels.shape[1], pixels.shape[0], 3, "uint8")
    spec.attribute("Orientation", code)
    spec.attribute("Compression", "jpeg:95")
    assert out.open(str(path), spec) and out.write_image(np.ascontiguousarray(pixels)) and out.close()


def test_turned_and_tagged_jpegs_give_the_poses_of_unturned_ones(photos_scene, tmp_path):
    """A phone's mix: portrait shots whose raw frames are tagged Orientation 6 (pixels in the
    sensor's landscape), their JPEGs either turned upright by the app (pixels rotated, no tag)
    or stored as the sensor's with tag 6, and one JPEG turned the other way yet tagged so that it
    shows as stored. COLMAP, which reads pixels as stored, is given every image in its raw
    frame's pixel orientation, so the poses are those of the untouched scene (the known rotation
    undone before COLMAP: no rotation left between the two; COLMAP on the re-encoded JPEGs differs
    from run to run by ~2 %), and fit the raw data."""
    from conftest import copy_scene

    from rawtool.io.images import image_header, read_frame
    from rawtool.orientation import exif_orient

    plain = copy_scene(photos_scene, tmp_path / "plain")
    mixed = copy_scene(photos_scene, tmp_path / "mixed")
    expected = {}
    for k, jpg in enumerate(sorted(mixed.images_dir.glob("*.jpg"))):
        stored = read_frame(jpg)
        if k % 3 == 1:  # upright pixels, no tag: turned back by 8 (90° anticlockwise)
            set_dng_orientation(mixed.raw_dir / f"{jpg.stem}.dng", 6)
            write_jpeg(jpg, exif_orient(stored, 6))
            expected[jpg.name] = 8
        elif k % 3 == 2:  # the sensor's pixels with tag 6: as they are
            set_dng_orientation(mixed.raw_dir / f"{jpg.stem}.dng", 6)
            write_tagged_jpeg(jpg, stored, 6)
        elif k == 3:  # turned anticlockwise, tagged 6: shows as stored, and the raw frame is untagged
            write_tagged_jpeg(jpg, exif_orient(stored, 8), 6)
            expected[jpg.name] = 6
    assert image_header(mixed.images_dir / "view_001.jpg")[:2] == (120, 160)
    pinhole = stage.PosesOptions(camera_model="SIMPLE_PINHOLE")  # synth's lens: no focal-distortion trade-off
    a = stage.run(plain, pinhole, progress=False)
    b = stage.run(mixed, pinhole, progress=False)
    assert b["decisions"]["orientation"]["value"] == expected, b["decisions"]["orientation"]
    assert "orientation" in a["decisions"] and a["decisions"]["orientation"]["value"] == {}
    assert a["figures"]["registered"] == b["figures"]["registered"] == 10
    ca, cb = (stage.PosesOutput.cameras(s) for s in (plain, mixed))
    assert (cb.width, cb.height) == (160, 120)  # COLMAP saw the raw frames' landscape pixels
    assert abs(cb.fx / ca.fx - 1) < 0.04, (ca.fx, cb.fx)  # two runs agree to 1.6-1.7 % here
    e = g.pose_errors(cb.select(ca.names).c2w, ca.c2w)
    assert e["rotation_error_deg"].max() < 1.0, e["rotation_error_deg"]  # 0.2-0.4° here; a wrong turn: 90-180°
    assert e["position_error"].max() < 0.04 * e["spread"]  # 1.1-1.9 % here
    turned = mixed.stage_dir("poses") / "images" / "view_001.jpg"
    assert image_header(turned)[:2] == (160, 120)
    assert json.loads(mixed.artifact("poses", "cameras").read_text())["views"][1]["file"] == "poses/images/view_001.jpg"


@pytest.mark.parametrize("code", [6, 8])
def test_the_turn_of_a_jpeg_turned_without_a_tag_is_told_from_its_pixels(photos_scene, code):
    """A camera JPEG whose pixels an app turned a quarter (either way) and left untagged: of the two
    quarter turns that fit its raw frame's shape, the one that undoes it correlates with the raw
    mosaic (0.9+) and the other does not; a JPEG of another view's content does not tell."""
    from rawtool.io.dng import read_metadata, read_pixels
    from rawtool.io.images import read_frame
    from rawtool.orientation import best_turn, exif_orient, inverse

    raw = photos_scene.raw_dir / "view_002.dng"
    mosaic = read_pixels(raw, read_metadata(raw)).astype(np.float64)
    grey = mosaic.reshape(60, 2, 80, 2).sum((1, 3))
    jpeg = read_frame(photos_scene.images_dir / "view_002.jpg").mean(-1)
    turned, scores = best_turn(exif_orient(jpeg, code), grey, [6, 8])
    assert turned == inverse(code) and max(scores) > 0.85 and min(scores) < 0.5, scores
    flat = np.full((160, 120), 0.5)
    assert max(best_turn(flat, grey, [6, 8])[1]) < 0.5


def test_a_jpeg_turned_without_a_tag_is_turned_back(photos_scene, tmp_path):
    """poses turns it back before COLMAP sees it, and says so; a JPEG turned whose pixels do not
    tell the way (a flat grey one) is one line, nothing written."""
    from conftest import copy_scene

    from rawtool.io.images import image_header, read_frame
    from rawtool.orientation import exif_orient

    scene = copy_scene(photos_scene, tmp_path / "s")
    jpg = scene.images_dir / "view_002.jpg"
    original = read_frame(jpg)
    write_jpeg(jpg, exif_orient(original, 6))
    m = stage.run(scene, stage.PosesOptions(camera_model="SIMPLE_PINHOLE"), progress=False)
    assert m["decisions"]["orientation"]["value"] == {"view_002.jpg": 8}
    assert "told from the pixels" in m["decisions"]["orientation"]["why"]
    back = scene.stage_dir("poses") / "images" / "view_002.jpg"
    assert image_header(back)[:2] == (160, 120)
    assert np.abs(read_frame(back).astype(int) - original).mean() < 4  # two JPEG encodings apart
    assert m["figures"]["registered"] == 10

    scene = copy_scene(photos_scene, tmp_path / "flat")
    write_jpeg(scene.images_dir / "view_002.jpg", np.full((160, 120, 3), 128, np.uint8))
    r = run_cli("poses", scene.root)
    assert_one_line_error(r, "view_002.jpg: 120×160 once turned into its raw frame's orientation", "do not tell")
    assert_nothing_written(scene.root)


# -- poses from another tool: transforms.json ---------------------------------------------------------


def test_transforms_json_round_trip_and_bounds_by_triangulation(photos_scene, tmp_path):
    """poses' own transforms.json export, shipped in a scene, is read instead of running COLMAP:
    the same cameras within 1e-6 (intrinsics, distortion, camera-to-world). It ships no 3D
    points, so bounds triangulates matched features on those poses (COLMAP's point
    triangulator, poses fixed) and finds per-image bounds close to those of the COLMAP model;
    with --near/--far it needs no points."""
    from conftest import copy_scene

    ran = copy_scene(photos_scene, tmp_path / "ran")
    stage.run(ran, stage.PosesOptions(), progress=False)
    first = bounds.run(ran)
    shipped = copy_scene(photos_scene, tmp_path / "shipped")
    shutil.copy(ran.artifact("poses", "transforms"), shipped.root / "transforms.json")
    m = stage.run(shipped, stage.PosesOptions(), progress=False)
    assert m["output"]["source"] == "transforms.json" and m["decisions"]["colmap"]["value"] == "skipped"
    a, b = stage.PosesOutput.cameras(ran), stage.PosesOutput.cameras(shipped)
    assert a.names == b.names and (a.width, a.height) == (b.width, b.height)
    np.testing.assert_allclose(b.intrinsics + b.distortion, a.intrinsics + a.distortion, atol=1e-6)
    np.testing.assert_allclose(b.c2w, a.c2w, atol=1e-6)
    second = bounds.run(shipped)
    assert second["decisions"]["source"]["value"] == "sparse/0" and (shipped.stage_dir("bounds") / "sparse/0").is_dir()
    assert second["decisions"]["triangulation"]["value"]["points3D"] > 100
    views = lambda s: {v["name"]: v for v in json.loads(s.artifact("bounds", "bounds").read_text())["views"]}  # noqa: E731
    va, vb = views(ran), views(shipped)
    for n in va:
        assert abs(vb[n]["near"] / va[n]["near"] - 1) < 0.05 and abs(vb[n]["far"] / va[n]["far"] - 1) < 0.05, n
    assert abs(second["output"]["near"] / first["output"]["near"] - 1) < 0.05
    given = bounds.run(shipped, bounds.BoundsOptions(near=1.5, far=9.0))
    assert given["decisions"]["source"]["value"] == "--near/--far" and given["output"]["near"] == 1.5


def _project(cam: dict, c2w, points):
    """Pixels (u, v) of world points seen by an OpenCV camera (`cam`: fx, fy, cx, cy, k1, k2,
    p1, p2; c2w in OpenCV axes): the model written out here, apart from rawtool's."""
    p = (np.linalg.inv(c2w) @ np.c_[points, np.ones(len(points))].T)[:3]
    x, y = p[0] / p[2], p[1] / p[2]
    r2 = x * x + y * y
    radial = 1 + cam["k1"] * r2 + cam["k2"] * r2 * r2
    xd = x * radial + 2 * cam["p1"] * x * y + cam["p2"] * (r2 + 2 * x * x)
    yd = y * radial + cam["p1"] * (r2 + 2 * y * y) + 2 * cam["p2"] * x * y
    return np.stack([cam["fx"] * xd + cam["cx"], cam["fy"] * yd + cam["cy"]], axis=1)


def _pixel_map(code: int, W: int, H: int) -> np.ndarray:
    """The affine map (3×3, homogeneous) of pixel coordinates (u, v) that `exif_orient(·, code)`
    applies to a W×H image, read off an index image: where three pixel centres go."""
    from rawtool.orientation import exif_orient

    index = np.arange(W * H).reshape(H, W)
    moved = exif_orient(index, code)
    src = np.array([[0.5, 0.5], [1.5, 0.5], [0.5, 1.5]])
    dst = np.array([np.argwhere(moved == index[int(v), int(u)])[0][::-1] + 0.5 for u, v in src])
    return np.vstack([np.linalg.solve(np.c_[src, np.ones(3)], dst).T, [0, 0, 1]])


@pytest.mark.parametrize("code", [1, 3, 6, 8])
def test_a_turned_camera_sees_points_where_the_turned_image_has_them(code):
    """`turn_camera` by each rotation code: a point that the camera sees at raw pixel
    coordinates (u, v) the turned camera sees where `exif_orient` moves (u, v) (the affine map
    of pixel centres read off an index image turned by it), distortion included, to 1e-9 px;
    mirror codes are refused."""
    from rawtool.orientation import exif_orient, turn_camera

    rng = np.random.default_rng(code)
    W, H = 64, 48
    cam = {"w": W, "h": H, "fx": 50.0, "fy": 55.0, "cx": 35.3, "cy": 21.9, "k1": 0.05, "k2": -0.01}
    cam |= {"p1": 2e-3, "p2": -3e-3}
    q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    c2w = np.eye(4)
    c2w[:3, :3], c2w[:3, 3] = q * np.sign(np.linalg.det(q)), rng.normal(size=3)  # a rotation, det 1
    local = np.c_[rng.uniform(-0.5, 0.5, (40, 2)), rng.uniform(2, 4, 40)]
    points = (c2w[:3, :3] @ local.T).T + c2w[:3, 3]
    turned, c2w_t = turn_camera(cam, c2w, code)
    assert (turned["w"], turned["h"]) == exif_orient(np.zeros((H, W)), code).shape[::-1]
    uv, uvt = _project(cam, c2w, points), _project(turned, c2w_t, points)
    assert ((uv > 0) & (uv < [W, H])).all(1).sum() > 20  # most points in view
    np.testing.assert_allclose(uvt, np.c_[uv, np.ones(len(uv))] @ _pixel_map(code, W, H)[:2].T, atol=1e-9)
    assert np.isclose(np.linalg.det(c2w_t[:3, :3]), 1) and np.allclose(c2w_t[:3, 2], c2w[:3, 2])
    with pytest.raises(ValueError, match="mirror"):
        turn_camera(cam, c2w, code + 1 if code != 8 else 7)


def test_transforms_json_of_turned_images_imports_in_the_raw_orientation(tiny_scene, tmp_path):
    """A phone capture mixing orientations, posed by another tool: views 1 and 3 are portrait
    shots (raw frames and JPEGs tagged Orientation 6, pixels in the sensor's landscape) that the
    tool saw as displayed, so their cameras are 48×64 with their own intrinsics; view 2's JPEG
    was turned anticlockwise and tagged 6 (it shows as its untagged raw frame) and the tool read
    its stored pixels. The export is made here by an independent formula (K' = A·K·Rᵀ, A the
    pixel map of `exif_orient` read off an index image, checked by projecting points); the
    import gives back the true raw-orientation cameras within 1e-6, projects points to the same
    raw pixels, and turns view 2's JPEG for `bounds`."""
    from conftest import copy_scene

    from rawtool.io.images import image_header, read_frame
    from rawtool.orientation import exif_orient

    scene = copy_scene(tiny_scene, tmp_path / "s")
    exported = {"view_001": 6, "view_002": 8, "view_003": 6}  # how the tool's image is the raw frame turned
    for name in exported:
        jpg = scene.images_dir / f"{name}.jpg"
        if name == "view_002":
            write_tagged_jpeg(jpg, exif_orient(read_frame(jpg), 8), 6)
        else:
            set_dng_orientation(scene.raw_dir / f"{name}.dng", 6)
            write_tagged_jpeg(jpg, read_frame(jpg), 6)
    truth = Cameras.from_synth_views(scene.synth_truth()["views"])
    W, H = truth.width, truth.height
    fx, fy, cx, cy = truth.intrinsics  # synth's: fx = fy, centred; moved so that a swap shows
    cam = {"fx": fx, "fy": 1.05 * fy, "cx": cx + 3.3, "cy": cy - 2.1, "k1": 0.05, "k2": -0.01, "p1": 2e-3, "p2": -3e-3}
    K = np.array([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1]])
    # camera axes of the turned image (x', y') = (−y, x) for 6 (clockwise), (y, −x) for 8, and the
    # tangential terms regrouped in them: p' = (p2, −p1), (−p2, p1)
    axes = {6: np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]), 8: np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1.0]])}
    tangential = {6: (cam["p2"], -cam["p1"]), 8: (-cam["p2"], cam["p1"])}
    gl = np.diag([1.0, -1, -1, 1])  # OpenCV ↔ OpenGL camera axes
    rng = np.random.default_rng(0)
    frames, points = [], {}
    for name, c2w in zip(truth.names, truth.c2w):
        local = np.c_[rng.uniform(-0.3, 0.3, (6, 2)), rng.uniform(2, 4, 6)]
        points[name] = (c2w[:3, :3] @ local.T).T + c2w[:3, 3]
        frame = {"file_path": f"images/{name}.jpg", "transform_matrix": (c2w @ gl).tolist()}
        if name in exported:
            code, R = exported[name], axes[exported[name]]
            A = _pixel_map(code, W, H)
            Kd = A @ K @ R.T
            assert np.allclose(Kd, np.triu(Kd)) and (np.diag(Kd) > 0).all()  # R is the camera's turn
            shown = {"fx": Kd[0, 0], "fy": Kd[1, 1], "cx": Kd[0, 2], "cy": Kd[1, 2], "k1": cam["k1"], "k2": cam["k2"]}
            shown |= dict(zip(("p1", "p2"), tangential[code]))
            c2w_d = c2w.copy()
            c2w_d[:3, :3] = c2w[:3, :3] @ R.T
            uv, uvd = _project(cam, c2w, points[name]), _project(shown, c2w_d, points[name])
            np.testing.assert_allclose(uvd, np.c_[uv, np.ones(len(uv))] @ A[:2].T, atol=1e-9)
            frame |= {"w": H, "h": W, "fl_x": shown["fx"], "fl_y": shown["fy"], "cx": shown["cx"], "cy": shown["cy"]}
            frame |= {k: shown[k] for k in ("k1", "k2", "p1", "p2")} | {"transform_matrix": (c2w_d @ gl).tolist()}
        frames.append(frame)
    top = {"camera_model": "OPENCV", "w": W, "h": H, "fl_x": cam["fx"], "fl_y": cam["fy"], "cx": cam["cx"]}
    top |= {"cy": cam["cy"]} | {k: cam[k] for k in ("k1", "k2", "p1", "p2")}
    scene.transforms_json.write_text(json.dumps(top | {"frames": frames}))
    m = stage.run(scene, stage.PosesOptions(), progress=False)
    decision = m["decisions"]["orientation"]
    assert decision["value"] == {"view_001": 8, "view_002": 6, "view_003": 8}, decision
    why = decision["why"]
    assert "3 of 4" in why and "as displayed or stored" in why and "1 camera image(s) turned into it" in why
    got = stage.PosesOutput.cameras(scene)
    assert got.names == truth.names and (got.width, got.height) == (W, H) and got.model == "OPENCV"
    np.testing.assert_allclose(got.intrinsics + got.distortion, tuple(cam.values()), atol=1e-6)
    np.testing.assert_allclose(got.c2w, truth.c2w, atol=1e-6)
    terms = dict(zip(("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"), got.intrinsics + got.distortion))
    for name, c2w_got, c2w in zip(got.names, got.c2w, truth.c2w):
        np.testing.assert_allclose(_project(terms, c2w_got, points[name]), _project(cam, c2w, points[name]), atol=1e-6)
    files = {v["name"]: v["file"] for v in json.loads(scene.artifact("poses", "cameras").read_text())["views"]}
    assert files["view_002"] == "poses/images/view_002.jpg" and files["view_001"] == "poses/images/view_001.jpg"
    assert image_header(scene.root / files["view_002"])[:2] == (W, H)  # in the raw frame's orientation


def test_transforms_json_sizes_no_turn_explains_are_one_line(tiny_scene, tmp_path):
    """A camera size that is neither the raw frame's nor its turn by an EXIF tag, one turned
    90° with no tag saying which way, and a mirror-image tag: one line each, nothing written."""
    from conftest import copy_scene

    scene = copy_scene(tiny_scene, tmp_path / "s")
    frames = [{"file_path": f"images/view_00{i}.jpg", "transform_matrix": np.eye(4).tolist()} for i in range(4)]
    for size, needles in (
        ((50, 50), ("frame 0 (images/view_000.jpg)", "w×h 50×50 is neither view_000.dng's 64×48", "re-export")),
        ((48, 64), ("w×h 48×64 is view_000.dng's 64×48", "turned by 90°, but no EXIF Orientation says which way")),
    ):
        obj = {"fl_x": 50.0, "w": size[0], "h": size[1], "frames": frames}
        scene.transforms_json.write_text(json.dumps(obj))
        assert_one_line_error(run_cli("poses", scene.root), *needles)
        assert_nothing_written(scene.root)
    set_dng_orientation(scene.raw_dir / "view_000.dng", 2)
    scene.transforms_json.write_text(json.dumps({"fl_x": 50.0, "w": 64, "h": 48, "frames": frames}))
    assert_one_line_error(run_cli("poses", scene.root), "frame 0", "mirror image", "Orientation 2")
    assert_nothing_written(scene.root)


def test_instant_ngp_transforms_json_reads_its_angle_and_3x4_matrices(tmp_path):
    """instant-ngp's variant: camera_angle_x instead of fl_x, no camera_model (pinhole), 3×4
    matrices, file paths without an extension; bad ones are one line naming the file."""
    c2w = np.eye(4)[:3]
    obj = {"camera_angle_x": 2 * np.arctan(32 / 40), "w": 64, "h": 48, "frames": []}
    obj["frames"] = [
        {"file_path": f"./images/v{i}", "transform_matrix": (c2w + [[0, 0, 0, i]] * 3).tolist()} for i in range(3)
    ]
    (tmp_path / "transforms.json").write_text(json.dumps(obj))
    cams, files = colmap.read_transforms_json(tmp_path / "transforms.json")
    assert cams.model == "PINHOLE" and cams.names == ("v0", "v1", "v2") and files[0] == "./images/v0"
    np.testing.assert_allclose(cams.intrinsics, (40, 40, 32, 24))
    np.testing.assert_allclose(cams.c2w[1, :3, :3], np.diag([1, -1, -1]))  # OpenGL axes → OpenCV
    obj["frames"][1]["fl_x"] = 41.0
    (tmp_path / "transforms.json").write_text(json.dumps(obj))
    with pytest.raises(Exception, match="frame 1 has other intrinsics"):
        colmap.read_transforms_json(tmp_path / "transforms.json")
    obj["camera_model"] = "OPENCV_FISHEYE"
    (tmp_path / "transforms.json").write_text(json.dumps(obj))
    with pytest.raises(Exception, match="OPENCV_FISHEYE"):
        colmap.read_transforms_json(tmp_path / "transforms.json")
