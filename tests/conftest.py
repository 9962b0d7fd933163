"""Shared fixtures: small synthetic scenes made once per session, and the real-data folder."""

import os
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner

from rawtool.cli import main
from rawtool.scene import Scene
from rawtool.stages import synth

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def shared_data(*parts) -> Path:
    """A path under ../shared/data, or skip the test when that folder is absent."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"{p} not present (../shared is beside the repository only in CI and dev sessions)")
    return p


def needs_compiler():
    """Skip a test of the C kernels where no C compiler is installed (they then fall back)."""
    if shutil.which(os.environ.get("CC") or "cc") is None:
        pytest.skip("no C compiler: rawtool's C kernels are not built here")


def make_scene(root: Path, preset="demo", **overrides) -> Scene:
    scene = Scene(root)
    synth.run(scene, synth.config_for(preset, **overrides), progress=False)
    return scene


@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory) -> Scene:
    """4 views, 64×48, one shutter speed, ISO 400 (noisy)."""
    return make_scene(tmp_path_factory.mktemp("tiny"), views=4, width=64, height=48)


@pytest.fixture(scope="session")
def clean_bracketed_scene(tmp_path_factory) -> Scene:
    """4 views, 2 shutter speeds, miscalibrated fast shutter, BGGR, no noise, ISO 800."""
    return make_scene(tmp_path_factory.mktemp("clean"), views=4, width=48, height=40, iso=800, noise=False,
                      shutters=[1 / 30, 1 / 120], miscalibration=[0.89, 0.93, 0.75], cfa="BGGR")


def run_cli(*args):
    """Invoke the `rawtool` command line in-process; returns click's Result (stderr apart)."""
    return CliRunner().invoke(main, [str(a) for a in args])


def assert_one_line_error(result, *needles):
    """An expected failure: exit code 2, one `rawtool: error:` line naming `needles`, no traceback."""
    assert result.exit_code == 2, result.output
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("rawtool: error: "), result.stderr
    assert "Traceback" not in result.output
    for n in needles:
        assert n in lines[0], lines[0]


def ship_true_poses(scene: Scene) -> None:
    """Write the synthetic cameras as the scene's LLFF `poses_bounds.npy`, so that `poses`
    reads them instead of running COLMAP (fast and exact, for tests past the poses stage)."""
    import json

    import numpy as np

    from rawtool.io import colmap

    gt = json.loads(scene.artifact("synth", "cameras").read_text())
    c2w = np.stack([v["camera"]["c2w"] for v in gt["views"]])
    near_far = np.array([[0.9 * v["depth_range"][0], 1.1 * v["depth_range"][1]] for v in gt["views"]])
    cam = gt["views"][0]["camera"]
    colmap.write_poses_bounds(scene.poses_bounds, c2w, near_far, cam["height"], cam["width"], cam["fx"])


def train_small(scene: Scene, steps: int = 120, mode: str = "raw", seed: int = 0) -> dict:
    """`rawtool train` on a tiny configuration (low resolution, few samples): seconds, not minutes."""
    from dataclasses import replace

    from rawtool.stages import train
    from test_nerf_trainer import SMALL

    def small_config(opts, *sizing):  # sizing: space, width, height, snr (unused: SMALL is tiny)
        return replace(SMALL, steps=opts.steps, batch_rays=opts.batch_rays, growth=(steps // 3,), seed=opts.seed,
                       mode=opts.mode, time_budget=None)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(train.TrainOptions, "train_config", small_config)
        opts = train.TrainOptions(steps=steps, time_budget=None, batch_rays=512, eval_views=1, mode=mode, seed=seed)
        return train.run(scene, opts, progress=False)


@pytest.fixture(scope="session")
def trained_scene(tmp_path_factory) -> Scene:
    """8 views, 64×48, true poses shipped, trained for a few seconds (view_000 held out)."""
    from rawtool.stages import bounds, ingest, poses

    scene = make_scene(tmp_path_factory.mktemp("trained") / "s", views=8, width=64, height=48)
    ship_true_poses(scene)
    ingest.run(scene, progress=False)
    poses.run(scene, progress=False)
    bounds.run(scene)
    train_small(scene)
    return scene
