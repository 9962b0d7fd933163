"""Kill at any moment: each stage SIGKILLed at seeded random moments of its run, rerun after each
kill (the next kill may cut the rerun short), then run to its end. Checked after every kill:
`status` answers and tells the truth (a stage it calls done has every output its manifest
lists, at the recorded size; an interrupted run's temp folder is reported), and the stage's
folder is the previous run's or a complete new one. At the end: the outputs equal an
uninterrupted run's, and no temp folder, lock or hidden file is left. Equal means the same
bytes or pixels, except for train (the same model within float tolerance, as its resume is)
and poses (COLMAP's multi-threaded runs differ from one another by about 2 % in focal length
even with fixed seeds: the same images registered, and poses that agree within 1° and 5 % of
the camera spread after a similarity alignment).

Runs are forked from a server that has imported rawtool, torch and pycolmap once, so that a
kill point costs the stage's work, not its start-up (and with `NERF_COMPILE=0`: the eager
backward, where compiling it would cost each few-step training run 10 s). `RAWTOOL_KILL_POINTS`
sets the kills per stage (default 3; `RAWTOOL_KILL_POINTS=25` for the long sweep the README
reports).
"""

import csv
import json
import multiprocessing
import multiprocessing.forkserver
import os
import signal
import sys
import time

import numpy as np
import pytest
import torch
from conftest import copy_scene, small_settings

from rawtool.geometry import pose_errors
from rawtool.io.images import read_exr, read_image
from rawtool.scene import MANIFEST, Scene
from rawtool.stages.poses import PosesOutput

POINTS = int(os.environ.get("RAWTOOL_KILL_POINTS", "3"))
TRAIN = ["--steps", "24", "--time-budget", "0", "--batch-rays", "256", "--checkpoint-every", "0.1", "--eval-views", "1"]
TRAIN += ["--eval-every", "1000"] + [a for k, v in small_settings().items() for a in ("--set", f"{k}={v!r}")]
COMMANDS = {  # stage → its command's arguments after the scene
    "synth": ["--views", "4", "--width", "64", "--height", "48", "--force"],
    "ingest": [],
    "tonemap": [],
    "poses": [],
    "bounds": [],
    "train": TRAIN,
    "render": ["--path", "test", "--path", "spiral", "--frames", "3"],
    "eval": [],
    "defocus": ["--planes", "8", "--samples-per-plane", "2"],
}


def command(args) -> None:
    """The child: `rawtool ARGS` as its own process would run it, its output discarded."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    os.dup2(devnull, 2)
    from rawtool.cli import main

    sys.argv = ["rawtool", *args]
    main(args, prog_name="rawtool")


@pytest.fixture(scope="module")
def fork():
    """Start `rawtool ARGS` forked from a server with the heavy modules imported."""
    context = multiprocessing.get_context("forkserver")
    heavy = ["torch", "pycolmap", "rawtool.cli", "rawtool.stages.views", "rawtool.stages.evaluate", "nerf.mpi"]
    heavy += ["rawtool.stages.tonemap", "rawtool.stages.synth"]
    context.set_forkserver_preload([*heavy, __name__])
    before = os.environ.get("NERF_COMPILE")
    os.environ["NERF_COMPILE"] = "0"  # the server's environment, which its children inherit
    try:
        multiprocessing.forkserver.ensure_running()
    finally:
        os.environ.pop("NERF_COMPILE") if before is None else os.environ.update(NERF_COMPILE=before)

    def start(*args):
        p = context.Process(target=command, args=([str(a) for a in args],))
        p.start()
        return p

    return start


@pytest.fixture(scope="module")
def pipeline(photos_scene, tmp_path_factory):
    """A scene through every stage (the folders each sweep starts from)."""
    from rawtool.cli import main

    scene = copy_scene(photos_scene, tmp_path_factory.mktemp("kill") / "base")
    for stage in ("ingest", "tonemap", "poses", "bounds", "train", "render", "eval", "defocus"):
        with pytest.raises(SystemExit) as done:
            main([stage, str(scene.root), "-q", *COMMANDS[stage]], prog_name="rawtool")
        assert done.value.code in (0, None), stage
    return scene


def run_to_end(fork, stage, scene) -> float:
    t0 = time.perf_counter()
    p = fork(stage, scene.root, "-q", *COMMANDS[stage])
    p.join(600)
    assert p.exitcode == 0, f"{stage} exited {p.exitcode}"
    return time.perf_counter() - t0


def assert_status_truthful(scene: Scene, stage: str) -> None:
    """`status` answers; a stage it calls done is complete; a temp folder left is reported."""
    status = scene.status()[stage]
    folder = scene.stage_dir(stage)
    if (folder / MANIFEST).is_file():
        m = json.loads((folder / MANIFEST).read_text())
        complete = all((folder / rel).is_file() or (scene.root / rel).is_file() for rel in m["outputs"])
        complete &= all((folder / r).stat().st_size == c["size"] for r, c in m.get("checksums", {}).items())
        assert complete, f"{stage}: the folder in place is incomplete"
    else:
        assert status["state"] == "missing"
    if scene.temp_dir(stage).is_dir():
        assert any(r.startswith("an interrupted run left") for r in status["reasons"]), status
    assert not any(r.startswith("running now") for r in status["reasons"])


def leftovers(scene: Scene, stage: str) -> list[str]:
    hidden = [p.name for p in scene.root.iterdir() if p.name.startswith(".")]
    return hidden + [str(p) for p in scene.stage_dir(stage).rglob(".*")]


@pytest.mark.parametrize("stage", list(COMMANDS))
def test_killed_at_random_moments_then_rerun_equals_an_uninterrupted_run(stage, fork, pipeline, tmp_path):
    where = (tmp_path / "reference" / "s", tmp_path / "killed" / "s")  # one name: eval's panels show it
    if stage == "synth":
        reference, scene = (Scene(p) for p in where)
    else:
        reference, scene = (copy_scene(pipeline, p) for p in where)
    seconds = run_to_end(fork, stage, reference)
    rng = np.random.default_rng(sorted(COMMANDS).index(stage))
    killed = attempts = 0
    while killed < POINTS and attempts < 4 * POINTS:  # POINTS kills that land in a run
        attempts += 1
        t0 = time.perf_counter()
        p = fork(stage, scene.root, "-q", *COMMANDS[stage])
        p.join(rng.uniform(0.0, seconds))
        if p.exitcode is None:
            p.kill()  # SIGKILL
            p.join()
        else:  # over before its kill: the next kills are drawn within this run's length
            seconds = time.perf_counter() - t0
        assert p.exitcode in (-signal.SIGKILL, 0)
        killed += p.exitcode == -signal.SIGKILL
        assert_status_truthful(scene, stage)
    assert killed >= min(POINTS, 1), f"no kill landed in {attempts} runs"
    run_to_end(fork, stage, scene)
    assert_status_truthful(scene, stage)
    assert leftovers(scene, stage) == []
    assert_same_outputs(reference, scene, stage)


def assert_same_outputs(a: Scene, b: Scene, stage: str) -> None:
    """The stage's outputs in both scenes hold the same content (see the module docstring)."""
    ma, mb = (json.loads((s.stage_dir(stage) / MANIFEST).read_text()) for s in (a, b))
    assert ma["outputs"] == mb["outputs"]
    if stage == "poses":
        assert ma["output"] == mb["output"]  # the same views registered
        errors = pose_errors(*(PosesOutput.cameras(s).c2w for s in (a, b)))
        assert errors["rotation_error_deg"].max() < 1.0
        assert errors["position_error"].max() < 0.05 * errors["spread"]
        return
    for rel in ma["outputs"]:
        pa, pb = ((s.stage_dir(stage) / rel) if (s.stage_dir(stage) / rel).is_file() else s.root / rel for s in (a, b))
        assert same_content(pa, pb, str(a.root).encode(), str(b.root).encode()), rel


def same_content(a, b, root_a: bytes, root_b: bytes) -> bool:
    """Equal bytes (the scene's own path aside, which frames.json records), else equal content."""
    if a.read_bytes().replace(root_a, root_b) == b.read_bytes():
        return True
    if a.suffix == ".exr":
        return np.array_equal(read_exr(a)[0], read_exr(b)[0])
    if a.suffix in (".png", ".jpg"):
        return np.array_equal(read_image(a), read_image(b))
    if a.suffix == ".npy":
        return np.array_equal(np.load(a), np.load(b))
    if a.suffix == ".npz":
        with np.load(a) as x, np.load(b) as y:
            return all(np.allclose(x[k], y[k], rtol=1e-4, atol=1e-5) for k in x.files if k != "key")
    if a.name == "checkpoint.pt":
        x, y = (torch.load(p, weights_only=True)["model"] for p in (a, b))
        return x.keys() == y.keys() and all(torch.allclose(x[k], y[k], rtol=1e-4, atol=1e-5) for k in x)
    if a.name == "metrics.csv":
        rows = [list(csv.DictReader(open(p))) for p in (a, b)]
        keep = ("step", "loss", "train_psnr", "heldout_psnr")
        return [[r[k] for k in keep] for r in rows[0]] == [[r[k] for k in keep] for r in rows[1]]
    return False
