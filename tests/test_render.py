"""`rawtool render` on a tiny trained scene: statistics, EXR files, chunking, paths, video, errors."""

import json

import numpy as np
import pytest
from conftest import assert_one_line_error, make_scene, run_cli

from nerf.views import render_image, resize_cameras
from rawtool.cameras import Cameras
from rawtool.io import images
from rawtool.io.images import read_exr, read_image, video_encoder, write_exr
from rawtool.stages import ingest, render
from rawtool.stages.views import ground_truth, load_trained


@pytest.fixture(scope="module")
def rendered(trained_scene):
    opts = render.RenderOptions(paths=("train", "test", "auto"), frames=6)
    return trained_scene, render.run(trained_scene, opts, progress=False)


def test_render_at_training_poses_reproduces_the_targets_statistics(rendered):
    """Each training view's render has the clean truth's per-channel means (within 10 % of the
    image's mean level) and its noisy frame's overall mean (the model was fitted to those)."""
    scene, m = rendered
    views, run = load_trained(scene)
    for i in run.train:
        name = views.names[i]
        rgb, attrs = read_exr(scene.artifact("render", "camera", set="train", frame=name))
        truth = ground_truth(scene, name)
        np.testing.assert_allclose(rgb.mean((0, 1)), truth.mean((0, 1)), atol=0.1 * truth.mean())
        assert rgb.mean() == pytest.approx(views.noisy(i).mean(), rel=0.1)
        assert attrs["space"] == "camera_raw" and np.allclose(attrs["raw_to_rgb"], views.raw_to_rgb)
    assert m["figures"]["frames"] == {"train": 7, "test": 1, "spiral": 6}
    assert m["figures"]["rays_per_s"] > 0


def test_rendered_views_carry_the_true_cameras(rendered):
    """True poses shipped: synth's cameras → poses_bounds.npy → poses/cameras.json → the views
    (`rawtool.cameras.Cameras` → `to_nerf`) → the render's EXR attributes."""
    scene, _ = rendered
    truth = Cameras.from_synth_views(json.loads(scene.artifact("synth", "cameras").read_text())["views"])
    for name in ("view_000", "view_003"):
        kind = "test" if name == "view_000" else "train"
        _, attrs = read_exr(scene.artifact("render", "camera", set=kind, frame=name))
        np.testing.assert_allclose(np.asarray(attrs["c2w"]), truth.select([name]).c2w[0], atol=1e-5)
        np.testing.assert_allclose(attrs["intrinsics"], truth.intrinsics, rtol=1e-6)


def test_outputs_per_frame_and_linear_exr_is_colour_corrected(rendered):
    scene, m = rendered
    name = "view_000"
    camera, _ = read_exr(scene.artifact("render", "camera", set="test", frame=name))
    linear, attrs = read_exr(scene.artifact("render", "linear", set="test", frame=name))
    np.testing.assert_allclose(linear, camera @ load_trained(scene)[0].raw_to_rgb.T, rtol=1e-5, atol=1e-6)
    assert attrs["space"] == "linear_srgb"
    depth, _ = read_exr(scene.artifact("render", "depth", set="test", frame=name))
    opacity, _ = read_exr(scene.artifact("render", "opacity", set="test", frame=name))
    assert depth.shape == opacity.shape == (48, 64, 1)
    views = load_trained(scene)[0]
    assert views.near * 0.9 < np.median(depth) < views.far * 1.1  # reference z-depth within the bounds
    assert 0 <= opacity.min() and opacity.max() <= 1 + 1e-6
    png = read_image(scene.artifact("render", "png", set="test", frame=name))
    assert png.shape == (48, 64, 3) and 0.1 < png.mean() < 0.9


def test_exr_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    hdr = (rng.random((7, 9, 3)) * 1000).astype(np.float32)
    write_exr(tmp_path / "f.exr", hdr, attributes={"space": "camera_raw", "raw_to_rgb": np.eye(3).tolist()})
    back, attrs = read_exr(tmp_path / "f.exr")
    assert np.array_equal(back, hdr) and attrs == {"space": "camera_raw", "raw_to_rgb": np.eye(3).tolist()}
    write_exr(tmp_path / "h.exr", hdr, half=True)
    np.testing.assert_allclose(read_exr(tmp_path / "h.exr")[0], hdr, rtol=1e-3)  # half: 11-bit mantissa
    depth = rng.random((5, 4)).astype(np.float32)
    write_exr(tmp_path / "d.exr", depth)
    assert np.array_equal(read_exr(tmp_path / "d.exr")[0][..., 0], depth)


def test_render_exr_holds_exactly_what_was_rendered(rendered):
    scene, m = rendered
    views, run = load_trained(scene)
    model = run.load_model().eval()
    out = render_image(model, views.cameras, views.index("view_000"))
    camera, _ = read_exr(scene.artifact("render", "camera", set="test", frame="view_000"))
    assert np.array_equal(camera, out["rgb"])


def test_chunked_and_unchunked_renders_are_identical(trained_scene):
    views, run = load_trained(trained_scene)
    model = run.load_model().eval()
    cams = resize_cameras(views.cameras, 40, 30)
    whole = render_image(model, cams, 2, chunk=40 * 30)
    for chunk in (97, 256):
        parts = render_image(model, cams, 2, chunk=chunk)
        for k in ("rgb", "opacity", "depth"):
            np.testing.assert_allclose(parts[k], whole[k], rtol=1e-6, atol=1e-7, err_msg=k)


def test_tonemap_rerenders_a_render_exr(rendered, tmp_path):
    scene, m = rendered
    exr = scene.artifact("render", "camera", set="test", frame="view_000")
    r = run_cli("tonemap", exr, "-o", tmp_path / "x.png", "--exposure", m["figures"]["exposure_white"])
    assert r.exit_code == 0, r.output
    assert "camera-RGB EXR" in r.output
    np.testing.assert_allclose(
        read_image(tmp_path / "x.png"),
        read_image(scene.artifact("render", "png", set="test", frame="view_000")),
        atol=1.5 / 255,
    )


def test_video_decision_follows_the_encoder(rendered, trained_scene, monkeypatch):
    scene, m = rendered
    video = scene.artifact("render", "video", set="spiral")
    assert m["decisions"]["video"]["value"] == (video_encoder() or [None])[0]
    assert video.is_file() == (video_encoder() is not None)
    monkeypatch.setattr(images, "video_encoder", lambda: None)  # render imports it when it runs
    m2 = render.run(trained_scene, render.RenderOptions(paths=("auto",), frames=3, downscale=2), progress=False)
    assert m2["decisions"]["video"]["value"] is None and "PNG sequence" in m2["decisions"]["video"]["why"]
    assert not scene.artifact("render", "video", set="spiral").exists()
    assert len(list((scene.stage_dir("render") / "spiral" / "png").glob("*.png"))) == 3
    assert m2["figures"]["width"] == 32 and m2["figures"]["height"] == 24


def test_named_views_and_size(trained_scene):
    """`--view` alone renders only the named views (not the default sets besides)."""
    r = run_cli("render", trained_scene.root, "--view", "view_003", "--size", 20, 16, "-q", "--json")
    assert r.exit_code == 0, r.output
    m = json.loads(r.output)
    assert m["figures"]["frames"] == {"views": 1}
    both = render.RenderOptions(paths=("test",), views=("view_003",))
    assert both.frame_paths() == ("test", "views") and render.RenderOptions().frame_paths() == ("test", "auto")
    rgb, _ = read_exr(trained_scene.artifact("render", "camera", set="views", frame="view_003"))
    assert rgb.shape == (16, 20, 3)
    r = run_cli("render", trained_scene.root, "--view", "nope", "-q")
    assert_one_line_error(r, "no posed view named 'nope'")


def test_commands_before_training_fail_in_one_line(tmp_path):
    scene = make_scene(tmp_path / "s", views=3, width=32, height=24)
    ingest.run(scene, progress=False)
    for command in ("render", "eval", "defocus"):
        assert_one_line_error(
            run_cli(command, scene.root, "-q"), "train/manifest.json: missing", f"rawtool train {scene.root}"
        )
    assert not [p for p in scene.root.iterdir() if p.name.startswith(".")]


def test_every_new_command_has_help():
    for cmd in ("render", "eval", "defocus"):
        r = run_cli(cmd, "--help")
        assert r.exit_code == 0 and "Usage" in r.output
