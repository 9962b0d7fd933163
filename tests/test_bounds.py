"""`rawtool bounds` on the scenes test_poses.py posed (shared session fixtures): against the
synthetic ground truth, against LLFF's own fern bounds, and its options."""

import json

import numpy as np
import pytest
from conftest import assert_one_line_error, run_cli
from test_poses import demo_posed, fern_posed  # noqa: F401  (session fixtures)

from rawtool import geometry as g
from rawtool.cameras import Cameras
from rawtool.io import colmap
from rawtool.io.images import write_png
from rawtool.scene import Scene
from rawtool.stages import bounds as stage
from rawtool.stages import poses
from rawtool.synth.cameras import orbit_cameras


@pytest.fixture(scope="module")
def demo_bounds(demo_posed):  # noqa: F811
    scene, _ = demo_posed
    return scene, stage.run(scene)


def test_bounds_enclose_the_true_depth_range_within_2x(demo_bounds):
    scene, m = demo_bounds
    f = m["figures"]
    assert f["encloses_truth"] and f["near_true_units"] <= f["true_near"] and f["far_true_units"] >= f["true_far"]
    assert f["width_ratio"] <= 2.0
    assert f["view_near_rel_error"] < 0.15 and f["view_far_rel_error"] < 0.15  # per image, before the margin
    assert f["layout"] == "forward" and f["views"] == 12
    b = json.loads(scene.artifact("bounds", "bounds").read_text())
    assert b["scene"] == {"near": f["near"], "far": f["far"]}
    for v in b["views"]:
        assert v["near"] < v["far"] and v["points_kept"] >= stage.MIN_POINTS and "true_near" in v
    for key in ("source", "percentiles", "point_filter", "scene_bounds", "normalisation", "poses_bounds"):
        assert key in m["decisions"], key
    assert m["decisions"]["percentiles"]["value"] == [0.1, 99.9]
    assert m["decisions"]["normalisation"]["value"]["ndc"] is True
    assert b["normalisation"]["scale"] == pytest.approx(1 / (0.75 * f["near"]))


def test_poses_bounds_rows_match_cameras_and_bounds(demo_bounds):
    scene, _ = demo_bounds
    llff, near_far = colmap.read_poses_bounds(scene.artifact("bounds", "poses_bounds"))
    cams = json.loads(scene.artifact("poses", "cameras").read_text())
    b = json.loads(scene.artifact("bounds", "bounds").read_text())
    np.testing.assert_allclose(llff.c2w, np.stack([v["c2w"] for v in cams["views"]]), atol=1e-12)
    hwf = np.load(scene.artifact("bounds", "poses_bounds"))[:, [4, 9, 14]]  # every row's, as LLFF stores it
    np.testing.assert_allclose(hwf, np.tile([180, 240, cams["camera"]["fx"]], (12, 1)))
    assert (llff.width, llff.height, llff.fx) == (240, 180, cams["camera"]["fx"])
    assert (
        "LLFF stores no distortion (this SIMPLE_RADIAL camera has k1="
        in scene.read_manifest("bounds")["decisions"]["poses_bounds"]["why"]
    )
    np.testing.assert_allclose(near_far, [[v["near"], v["far"]] for v in b["views"]])


def test_status_lists_poses_and_bounds_in_pipeline_order(demo_bounds):
    scene, _ = demo_bounds
    st = json.loads(run_cli("status", scene.root, "--json").output)["stages"]
    names = list(st)
    assert names.index("ingest") < names.index("poses") < names.index("bounds")
    assert st["poses"]["state"] == "done" and st["bounds"]["state"] == "done"


def test_tighten_and_overrides(demo_posed, demo_bounds):  # noqa: F811
    scene, default = demo_bounds
    tight = stage.run(scene, stage.BoundsOptions(tighten=True))
    assert tight["decisions"]["percentiles"]["value"] == [1.0, 99.0]
    assert (
        tight["figures"]["near"] > default["figures"]["near"] and tight["figures"]["far"] <= default["figures"]["far"]
    )
    m = stage.run(scene, stage.BoundsOptions(near=30.0, far=150.0, layout="360"))
    assert (m["figures"]["near"], m["figures"]["far"]) == (30.0, 150.0)
    assert m["decisions"]["override"]["value"] == [30.0, 150.0]
    assert (
        m["decisions"]["normalisation"]["value"]["layout"] == "360"
        and "--layout" in m["decisions"]["normalisation"]["why"]
    )
    _, near_far = colmap.read_poses_bounds(scene.artifact("bounds", "poses_bounds"))
    assert (near_far == [30.0, 150.0]).all()
    r = run_cli("bounds", scene.root, "--near", 5, "--far", 2)
    assert_one_line_error(r, "--far")
    assert scene.read_manifest("bounds")["figures"]["near"] == 30.0  # the failed run changed nothing
    stage.run(scene)  # leave the default bounds for other tests


def test_fern_bounds_agree_with_llff_within_15_percent(fern_posed):  # noqa: F811
    scene, _, reference = fern_posed
    m = stage.run(scene)
    ref, ref_near_far = colmap.read_poses_bounds(reference)
    cams = json.loads(scene.artifact("poses", "cameras").read_text())
    est = np.stack([np.asarray(v["c2w"]) for v in cams["views"]])
    scale = g.pose_errors(est, ref.c2w)["scale"]  # our units → LLFF's
    b = json.loads(scene.artifact("bounds", "bounds").read_text())
    ours = np.array([[v["near"], v["far"]] for v in b["views"]]) * scale
    rel = np.abs(ours / ref_near_far - 1)
    assert rel.max() < 0.15, rel
    assert m["figures"]["layout"] == "forward"


def test_bounds_needs_poses(tmp_path):
    (tmp_path / "s").mkdir()
    assert_one_line_error(run_cli("bounds", tmp_path / "s"), "run `rawtool poses")


def test_shipped_llff_bounds_and_360_detection(tmp_path):
    """An orbit of cameras shipped as poses_bounds.npy: bounds as shipped, 360° detected."""
    scene = Scene(tmp_path / "orbit")
    scene.images_dir.mkdir(parents=True)
    c2w = np.stack([c.c2w for c in orbit_cameras(6, 80, 60)])
    shipped = np.column_stack([np.linspace(1.0, 1.5, 6), np.linspace(8.0, 9.0, 6)])
    orbit = Cameras("PINHOLE", 80, 60, (70.0, 70.0, 40.0, 30.0), c2w, [f"v{i}" for i in range(6)])
    colmap.write_poses_bounds(scene.poses_bounds, orbit, shipped)
    for i in range(6):
        write_png(scene.images_dir / f"v{i}.png", np.zeros((60, 80, 3), np.uint8))
    poses.run(scene, progress=False)
    r = run_cli("bounds", scene.root, "--json")
    assert r.exit_code == 0, r.output
    m = json.loads(r.output)
    assert m["decisions"]["source"]["value"] == "poses_bounds.npy"
    assert m["figures"]["near"] == pytest.approx(0.9) and m["figures"]["far"] == pytest.approx(9.0)
    assert m["figures"]["layout"] == "360" and m["decisions"]["normalisation"]["value"]["ndc"] is False
    assert m["decisions"]["poses_bounds"]["value"] == "left out"
    assert not scene.artifact("bounds", "poses_bounds").exists()
    assert scene.state("bounds")[0] == "done"
    shipped[0, 0] = 0.5
    colmap.write_poses_bounds(scene.poses_bounds, orbit, shipped)
    assert scene.state("poses")[0] == "stale" and scene.state("bounds")[0] == "stale"
