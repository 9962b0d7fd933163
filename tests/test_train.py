"""`rawtool train` and `rawtool report` end to end on a small synthetic scene (real COLMAP, real training)."""

import csv
import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import make_scene

from rawtool.scene import Scene
from rawtool.stages import bounds, ingest, poses, report, train

RAWTOOL = str(Path(sys.executable).with_name("rawtool"))


@pytest.fixture(scope="module")
def posed(tmp_path_factory):
    """12 views of the demo scene at 160×120: synth → ingest → poses → bounds."""
    scene = make_scene(tmp_path_factory.mktemp("train") / "s", views=12, width=160, height=120)
    ingest.run(scene, progress=False)
    poses.run(scene, progress=False)
    bounds.run(scene)
    return scene


def test_short_training_reaches_a_psnr_floor_and_records_its_decisions(posed):
    """250 steps on 10 noisy 160×120 views with COLMAP's poses; held-out views 0 and 8 (view 0
    extrapolates: it is the end of the camera path). Steps, not seconds, so that the floor does
    not move with the machine's load: 20.45 dB here (2026-12-22), ~40 s on 2 cores (the demo
    preset's 24 views at 240×180 pass 30 dB in 3 minutes, see benchmarks/nerf_speed.py)."""
    opts = train.TrainOptions(steps=250, time_budget=None, eval_every_s=2.0)  # the first early on a fast host too
    m = train.run(posed, opts, progress=True)  # the bar is fed every row (hidden off a TTY)
    f, d = m["figures"], m["decisions"]
    assert d["exposure_scaling"]["value"] is False and "one shutter speed" in d["exposure_scaling"]["why"]
    assert d["bayer_mask"]["value"] is True and d["saturation_mask"]["value"] is False
    assert d["learning_rate"]["value"] == {"lr_grid": 0.1, "lr_density": 0.1}  # NDC: TrainConfig's rates
    assert d["averaging"]["value"] is None and "≥ 12, little noise" in d["averaging"]["why"]  # SNR 16.6
    assert d["holdout"]["value"] == ["view_000", "view_008"] and d["heldout_reference"]["value"].startswith("clean")
    assert f["train_views"] == 10 and f["skipped_steps"] == 0 and f["steps"] == 250
    assert f["heldout_psnr"] > 19.5
    with open(posed.artifact("train", "metrics")) as fh:
        rows = list(csv.DictReader(fh))
    assert {"step", "wall_s", "loss", "train_psnr", "heldout_psnr"} <= set(rows[0])
    held = [float(r["heldout_psnr"]) for r in rows if r["heldout_psnr"]]
    assert len(held) >= 2 and held[-1] > held[0] + 3  # learning between the evaluations
    assert posed.artifact("train", "checkpoint").is_file()
    out = report.run(posed)
    png, text = out["plot"], out["table"]
    assert Path(png).stat().st_size > 5000 and "held-out dB" in text


def test_training_stops_at_its_time_budget(posed, tmp_path):
    scene = Scene(tmp_path / "copy")
    shutil.copytree(posed.root, scene.root, ignore=shutil.ignore_patterns("train*", ".train*"))
    m = train.run(scene, train.TrainOptions(steps=100000, time_budget=5.0, eval_every_s=2.0), progress=False)
    with open(scene.artifact("train", "metrics")) as fh:
        rows = list(csv.DictReader(fh))
    assert 0 < m["figures"]["steps"] < 100000 and float(rows[-1]["wall_s"]) <= 5.0 * 1.2
    assert m["figures"]["heldout_psnr"] is not None


def test_interrupted_training_resumes(posed, tmp_path):
    args = [
        RAWTOOL,
        "train",
        str(posed.root),
        "--steps",
        "400",
        "--time-budget",
        "0",
        "--seed",
        "3",
        "-q",
        "--eval-every",
        "1000",
        "--checkpoint-every",
        "3",
    ]
    p = subprocess.Popen(args, stderr=subprocess.PIPE, text=True)
    partial = posed.root / ".train.partial" / "checkpoint.pt"
    deadline = time.time() + 120
    while time.time() < deadline and not partial.exists() and p.poll() is None:
        time.sleep(0.5)
    time.sleep(1.0)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130 and "resume" in err
    assert partial.exists()
    r = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    m = json.loads((posed.stage_dir("train") / "manifest.json").read_text())
    assert m["decisions"]["resumed"]["value"] is True and m["figures"]["steps"] == 400
    assert not (posed.root / ".train.partial").exists()


def test_raw_training_reads_the_ingested_burst_in_place(posed):
    """Raw mode samples its targets from the memory-mapped ingest/bayer.npy itself (the tensor's
    memory lies in the file's mapping: a 12 MP burst is not copied) through `TrainData.rows`, the
    training views' rows, and draws the same rays and targets as from a stack of those frames."""
    from dataclasses import replace

    import numpy as np
    import torch

    from nerf.trainer import mean_level, sample_batch
    from rawtool.stages.views import load_views

    p = train.prepare(posed, train.TrainOptions(eval_views=1))
    views = load_views(posed)
    assert p.data.rows.tolist() == [views.frames[i]["index"] for i in p.train] and len(p.test) == 2
    path = str(posed.artifact("ingest", "bayer").resolve())
    maps = [line.split() for line in Path("/proc/self/maps").read_text().splitlines() if line.endswith(path)]
    spans = [[int(a, 16) for a in m[0].split("-")] for m in maps]
    assert any(lo <= p.data.targets.data_ptr() < hi for lo, hi in spans), "targets are not the file's mapping"
    stacked = replace(p.data, targets=torch.from_numpy(np.stack([views.noisy(i) for i in p.train])), rows=None)
    for a, b in zip(*(sample_batch(d, 4096, torch.Generator().manual_seed(5), "cpu") for d in (p.data, stacked))):
        assert a is None and b is None or torch.equal(a, b)
    levels = [mean_level(d, generator=torch.Generator().manual_seed(2)) for d in (p.data, stacked)]
    assert levels[0] == levels[1] > 0


def test_train_downscale_bins_the_training_frames(tmp_path):
    """`train --downscale 2`: the training targets are the ingested frames binned (Bayer blocks,
    `bin_bayer`), the cameras' intrinsics halved, and the SNR the field is sized by is that of
    the binned data (noise ÷ 4: about twice the full-size SNR); held-out scoring stays full size."""
    import numpy as np

    from rawtool.raw.cfa import bin_bayer

    scene = make_scene(tmp_path / "s", views=4, width=64, height=48, true_poses=True, iso=3200)
    ingest.run(scene, progress=False)
    poses.run(scene, progress=False)
    bounds.run(scene)
    full = train.prepare(scene, train.TrainOptions(holdout=("view_000",)))
    half = train.prepare(scene, train.TrainOptions(holdout=("view_000",), downscale=2))
    assert tuple(half.data.targets.shape) == (3, 24, 32) and (half.data.cameras.width, half.data.cameras.height) == (
        32,
        24,
    )
    first = full.data.targets[full.data.rows[0]].numpy()  # the first training view's frame, read in place
    np.testing.assert_allclose(half.data.targets[0].numpy(), bin_bayer(first, 2)[0])
    np.testing.assert_allclose(
        half.data.cameras.intrinsics.numpy(), full.data.cameras.intrinsics.numpy() / 2, rtol=1e-6
    )
    assert 1.8 < half.snr / full.snr < 2.2, (full.snr, half.snr)
    assert half.eval_size == full.eval_size == (64, 48)


def test_frames_of_several_shutter_speeds_are_weighted_by_their_precision(tmp_path):
    """Two shutter speeds and ingest's noise model (the DNG NoiseProfile): the run takes the
    noise model and records the `exposure_weighting` decision with the fastest frames' weight
    range (exposure ratio r = 30/250 = 0.12: r² read-limited to r shot-limited)."""
    scene = make_scene(tmp_path / "s", views=5, width=64, height=48, true_poses=True, shutters=[1 / 30, 1 / 250])
    ingest.run(scene, progress=False)
    poses.run(scene, progress=False)
    bounds.run(scene)
    m = train.run(scene, train.TrainOptions(steps=5, time_budget=0, holdout_every=4), progress=False)
    d = m["decisions"]["exposure_weighting"]
    assert d["value"] is True and "0.0144 read-limited to 0.12 shot-limited" in d["why"], d
    assert len(m["config"]["train_config"]["noise"]) == 2 and m["decisions"]["exposure_scaling"]["value"] is True
