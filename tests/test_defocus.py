"""`rawtool defocus` on a tiny trained scene: the cached MPI, Algorithm 1 on it, options and errors."""

import json

import numpy as np
import pytest
import torch
from conftest import assert_one_line_error, run_cli

from nerf.mpi import defocus, over_composite
from nerf.poses import average_pose
from nerf.rays import make_cameras, ndc_space_for
from nerf.trainer import state_digest
from nerf.views import render_image
from rawtool.io.images import read_exr, read_image
from rawtool.scene import sha256_file
from rawtool.stages import defocus as stage
from rawtool.stages.views import load_trained


def cached_mpi(scene):
    with np.load(scene.artifact("defocus", "mpi")) as f:
        return torch.from_numpy(f["colour"]), torch.from_numpy(f["alpha"])


def test_mpi_is_cached_until_the_checkpoint_changes(trained_scene):
    opts = stage.DefocusOptions(planes=12, samples_per_plane=2)
    first = stage.run(trained_scene, opts, progress=False)
    assert first["decisions"]["mpi"]["value"] == "baked" and "bake_s" in first["timings"]
    again = stage.run(trained_scene, stage.DefocusOptions(planes=12, samples_per_plane=2, aperture=1.0), progress=False)
    assert again["decisions"]["mpi"]["value"] == "reused" and "bake_s" not in again["timings"]
    other = stage.run(trained_scene, stage.DefocusOptions(planes=10, samples_per_plane=2), progress=False)
    assert other["decisions"]["mpi"]["value"] == "baked"
    # a changed checkpoint (the colour of every sample doubled), as a new training run writes it, is baked anew
    path, manifest = trained_scene.artifact("train", "checkpoint"), trained_scene.stage_dir("train") / "manifest.json"
    original, original_manifest = path.read_bytes(), manifest.read_text()
    try:
        state = torch.load(path, weights_only=True)
        key = next(k for k in state["model"] if k.endswith("head.shift"))
        state["model"][key] = state["model"][key] + np.log(2.0)
        torch.save({**state, "digest": state_digest(state)}, path)
        m = json.loads(original_manifest)
        m["checksums"]["checkpoint.pt"] = {"size": path.stat().st_size, "sha256": sha256_file(path)}
        manifest.write_text(json.dumps(m))
        c0, _ = cached_mpi(trained_scene)
        changed = stage.run(trained_scene, stage.DefocusOptions(planes=10, samples_per_plane=2), progress=False)
        assert changed["decisions"]["mpi"]["value"] == "baked" and "changed" in changed["decisions"]["mpi"]["why"]
        c1, a1 = cached_mpi(trained_scene)
        lit = a1 > 1e-3
        ratio = (c1[lit] / c0[lit].clamp_min(1e-9)).median()
        assert float(ratio) == pytest.approx(2.0, rel=0.02)
    finally:
        path.write_bytes(original)
        manifest.write_text(original_manifest)


def test_output_is_algorithm_1_on_the_cached_mpi(trained_scene):
    m = stage.run(
        trained_scene,
        stage.DefocusOptions(planes=12, samples_per_plane=2, aperture=0.8, shift=(0.3, -0.2), focus_plane=4.0),
        progress=False,
    )
    colour, alpha = cached_mpi(trained_scene)
    got, attrs = read_exr(trained_scene.artifact("defocus", "exr"))
    np.testing.assert_allclose(got, defocus(colour, alpha, 4.0, 0.8, (0.3, -0.2)).numpy(), rtol=1e-6, atol=1e-7)
    assert attrs["space"] == "camera_raw" and m["figures"]["focus_plane"] == 4.0
    assert m["decisions"]["focus"]["why"] == "--focus-plane"
    assert read_image(trained_scene.artifact("defocus", "png")).shape == (48, 64, 3)


def test_zero_aperture_is_the_all_in_focus_image_and_matches_the_model(trained_scene):
    stage.run(trained_scene, stage.DefocusOptions(planes=24, samples_per_plane=4, aperture=0.0), progress=False)
    np.testing.assert_array_equal(
        read_image(trained_scene.artifact("defocus", "png")), read_image(trained_scene.artifact("defocus", "sharp"))
    )
    colour, alpha = cached_mpi(trained_scene)
    views, run = load_trained(trained_scene)
    reference = average_pose(views.cameras.c2w)
    with np.load(trained_scene.artifact("defocus", "mpi")) as f:
        assert json.loads(str(f["key"]))["pose"] == reference.tolist()  # baked at the average pose…
    torch.testing.assert_close(torch.linalg.inv(reference), ndc_space_for(views.cameras, views.near, views.far).w2c)
    cams = make_cameras(reference[None], views.cameras.intrinsics[:1], 64, 48)  # …the NDC reference camera
    direct = render_image(run.load_model().eval(), cams, 0)["rgb"]
    composite = over_composite(colour, alpha).numpy()
    assert np.abs(composite - direct).mean() / direct.mean() < 0.02  # the MPI holds the model's picture


def test_focus_depth_and_pull(trained_scene):
    views, _ = load_trained(trained_scene)
    z = float(np.sqrt(views.near * views.far))
    m = stage.run(
        trained_scene, stage.DefocusOptions(planes=8, samples_per_plane=1, focus_depth=z, focus_pull=3), progress=False
    )
    assert m["figures"]["focus_depth"] == pytest.approx(z, rel=1e-5) and m["figures"]["pull_frames"] == 3
    assert sorted(p.name for p in (trained_scene.stage_dir("defocus") / "focus_pull" / "png").iterdir()) == [
        "frame_000.png",
        "frame_001.png",
        "frame_002.png",
    ]


def test_bad_focus_options_fail_in_one_line(trained_scene):
    r = run_cli("defocus", trained_scene.root, "--focus-plane", 2, "--focus-depth", 3, "-q")
    assert_one_line_error(r, "give one of them")
    assert_one_line_error(run_cli("defocus", trained_scene.root, "--focus-plane", 99, "-q"), "outside")
