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


# Clean views at two shutter speeds, the fast one miscalibrated (§4.4).
BRACKETED = {"noise": False, "shutters": [1 / 30, 1 / 120], "miscalibration": [0.89, 0.93, 0.75]}


def make_scene(root: Path, preset="demo", **overrides) -> Scene:
    """`rawtool synth` of a preset with overrides (e.g. views=4, true_poses=True)."""
    scene = Scene(root)
    synth.run(scene, synth.SynthOptions(preset=preset, **overrides), progress=False)
    return scene


@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory) -> Scene:
    """4 views, 64×48, one shutter speed, ISO 400 (noisy)."""
    return make_scene(tmp_path_factory.mktemp("tiny"), views=4, width=64, height=48)


@pytest.fixture(scope="session")
def photos_scene(tmp_path_factory) -> Scene:
    """10 views, 160×120, with JPEGs that COLMAP registers in seconds (synth only: copy it)."""
    return make_scene(tmp_path_factory.mktemp("photos") / "s", views=10, width=160, height=120)


def copy_scene(scene: Scene, root: Path, *leave_out: str) -> Scene:
    """A copy of a scene folder without the named top-level entries (shell patterns)."""
    shutil.copytree(scene.root, root, ignore=shutil.ignore_patterns(*leave_out) if leave_out else None)
    return Scene(root)


@pytest.fixture(scope="session")
def clean_bracketed_scene(tmp_path_factory) -> Scene:
    """4 views, 2 shutter speeds, miscalibrated fast shutter, BGGR, no noise, ISO 800."""
    return make_scene(tmp_path_factory.mktemp("clean"), views=4, width=48, height=40, iso=800, cfa="BGGR", **BRACKETED)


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


def small_settings() -> dict:
    """`rawtool train --set` values for a tiny field (low resolution, few samples): seconds, not minutes."""
    return {
        "samples_per_ray": 16,
        "initial_resolution": (16, 12, 8),
        "resolution": (32, 24, 16),
        "growth": (1 / 3,),
        "occupancy_resolution": (16, 16, 16),
        "occupancy_start": 8,
        "occupancy_every": 8,
        "log_every": 10,
        "warmup_steps": 5,
        "field_options": {"colour_components": 4},
    }


def train_small(scene: Scene, steps: int = 120, mode: str = "raw", seed: int = 0) -> dict:
    """`rawtool train` (the stage's own call) with a tiny field."""
    from rawtool.stages import train

    opts = train.TrainOptions(
        steps=steps,
        time_budget=0,
        batch_rays=512,
        eval_views=1,
        mode=mode,
        seed=seed,
        checkpoint_every_s=1e9,
        trainer=small_settings(),
    )
    return train.run(scene, opts, progress=False)


@pytest.fixture(scope="session")
def trained_scene(tmp_path_factory) -> Scene:
    """8 views, 64×48, true poses shipped, trained for a few seconds (view_000 held out)."""
    from rawtool.stages import bounds, ingest, poses

    scene = make_scene(tmp_path_factory.mktemp("trained") / "s", views=8, width=64, height=48, true_poses=True)
    ingest.run(scene, progress=False)
    poses.run(scene, progress=False)
    bounds.run(scene)
    train_small(scene)
    return scene
