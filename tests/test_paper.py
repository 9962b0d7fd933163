"""pipelines/paper: the scripts behind the `make` targets that reproduce the supplement's
results, at CI size (a 4-view 64×48 scene, seconds)."""

import csv
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import make_scene

from rawtool.stages import bounds, ingest, poses, train

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pipelines.paper import scene_index  # noqa: E402


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """synth (two shutters, ISO 800, true poses) → ingest → poses → bounds → 5 training steps."""
    root = tmp_path_factory.mktemp("paper") / "scenes"
    scene = make_scene(
        root / "tiny", views=5, width=64, height=48, true_poses=True, shutters=[1 / 30, 1 / 250], iso=800
    )
    ingest.run(scene, progress=False)
    poses.run(scene, progress=False)
    bounds.run(scene)
    train.run(scene, train.TrainOptions(steps=5, time_budget=0, holdout_every=4, loss="nll"), progress=False)
    (root / "not_a_scene").mkdir()
    return scene


def test_scene_index_rows_come_from_the_manifests(trained, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(scene_index, "results_dir", lambda name: tmp_path)
    assert scene_index.main([str(trained.root.parent)]) == 0
    tm = json.loads((trained.root / "train" / "manifest.json").read_text())
    near, far = (
        json.loads((trained.root / "bounds" / "manifest.json").read_text())["output"][k] for k in ("near", "far")
    )
    with open(tmp_path / "scene_index.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 1  # not_a_scene is no scene folder
    row = rows[0]
    assert row["scene"] == "tiny" and row["images"] == "5" and row["size"] == "64×48"
    assert row["shutter speed (1/s)"] == "30, 250" and row["ISO"] == "800" and row["camera"] == "rawtool synthetic"
    assert row["registered"] == "5" and row["near–far"] == f"{near:.2f}–{far:.2f}"
    assert row["steps"] == "5" and float(row["held-out PSNR (dB)"]) == pytest.approx(tm["figures"]["heldout_psnr"])
    assert tm["config"]["train_config"]["noise"]  # --loss nll took ingest's (shot, read)
    assert tm["decisions"]["exposure_weighting"] == {
        "value": False,
        "why": "the nll loss weighs each value by the noise model itself",
    }
    out = capsys.readouterr().out
    assert "| tiny |" in out and "candle" in out  # ours, and the paper's table beside it
    assert (tmp_path / "scene_index.md").read_text().startswith("| scene |")


def test_scene_index_refuses_a_missing_folder(tmp_path, capsys):
    assert scene_index.main([str(tmp_path / "nowhere")]) == 2
    assert "not a folder" in capsys.readouterr().out


def test_capture_times_parse_exif_and_span():
    t = scene_index.parse_time("2022:03:04 20:21:05\x00")
    assert t.hour == 20 and t.second == 5 and scene_index.parse_time("garbage") is None
    assert scene_index.span_text(213.4) == "3:33"


def test_table2_light_level_meets_its_target_and_the_noise_follows_the_model():
    from pipelines.paper import table2
    from rawtool.raw.align import psnr

    g = np.random.default_rng(0)
    clean = g.uniform(0.0, 0.3, (2, 32, 32, 3)).astype(np.float32)
    raw_to_rgb, white, shot, read = np.eye(3), 0.25, 2e-3, 4e-5
    level = table2.light_level(clean, raw_to_rgb, white, shot, read, target_db=18.0)
    gain = level / 7
    got = np.mean(
        [
            psnr(
                table2.srgb(table2.noisy_view(c, gain, shot, read, k) / gain, raw_to_rgb, white),
                table2.srgb(c, raw_to_rgb, white),
            )
            for k, c in enumerate(clean)
        ]
    )
    assert got == pytest.approx(18.0, abs=0.05)
    flat = np.full((256, 256, 3), 0.1, np.float32)
    y = table2.noisy_view(flat, 2.0, shot, read, 1)
    assert y.mean() == pytest.approx(0.2, abs=1e-3)  # unbiased: no clip, no quantisation
    assert y.var() == pytest.approx(shot * 0.2 + read, rel=0.03)


def test_fig6_chroma_error_ignores_grey_errors():
    from pipelines.paper import fig6

    g = np.random.default_rng(1)
    truth = np.full((40, 40, 3), 0.05)
    truth[:, 20:] = 0.8  # a bright half: not dark
    region = fig6.flat_dark(truth, q=60)
    assert region[:, :19].any() and not region[:, 21:].any()
    grey = truth + g.normal(0, 0.05, (40, 40, 1))  # the same error in R, G and B: no colour noise
    colour = truth + g.normal(0, 0.05, (40, 40, 3))
    assert fig6.chroma_error_variance(grey, truth, region) < 1e-12
    assert fig6.chroma_error_variance(colour, truth, region) == pytest.approx(2 * 0.05**2, rel=0.2)


def test_miscalibration_sweep_recovers_the_planted_decay(tmp_path, monkeypatch):
    """`make miscalibration`'s part 1 end to end (real DNGs written and read back, seconds)."""
    from pipelines.paper import miscalibration

    monkeypatch.setattr(miscalibration, "results_dir", lambda name: tmp_path)
    assert miscalibration.main(["--sweep-only"]) == 0
    with open(tmp_path / "eq28.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["shutter"] for r in rows] == ["1/30", "1/60", "1/125", "1/250", "1/500", "1/1000", "1/2000"]
    assert all(float(r["max abs error"]) < 0.01 for r in rows)
    blue = float(rows[-1]["B: eq. 28 (planted)"].split()[0])
    assert blue == pytest.approx(0.75, abs=0.01)  # the planted fastest gain, measured from the pixels
    assert (tmp_path / "eq28.png").stat().st_size > 10000 and len(list((tmp_path / "sweep").glob("*.dng"))) == 21


def test_demosaicked_and_jpeg_supervision_are_what_train_trains_on(trained, tmp_path):
    """`train --demosaic` (Fig. 6) drops the Bayer mask for all three demosaicked channels;
    `--mode ldr --ldr-source jpeg` (Fig. 5) trains on images/ and a JPEG of another size is refused."""
    from conftest import copy_scene

    from rawtool.errors import RawtoolError
    from rawtool.io.images import read_image, write_jpeg
    from rawtool.scene import Scene

    scene = copy_scene(trained, tmp_path / "s", "train*", ".train*")
    m = train.run(scene, train.TrainOptions(steps=2, time_budget=0, holdout_every=4, demosaic=True), progress=False)
    assert m["decisions"]["bayer_mask"]["value"] is False and "demosaicked" in m["decisions"]["bayer_mask"]["why"]
    opts = train.TrainOptions(steps=2, time_budget=0, holdout_every=4, mode="ldr", ldr_source="jpeg")
    m = train.run(scene, opts, progress=False)
    assert m["decisions"]["ldr_targets"]["value"] == "jpeg"
    p = train.prepare(Scene(scene.root), opts)
    jpeg = read_image(scene.images_dir / "view_001.jpg")[..., :3]
    k = p.names.index("view_001")
    assert np.allclose(p.data.targets[p.train.index(k)].numpy(), jpeg)
    write_jpeg(scene.images_dir / "view_001.jpg", np.zeros((10, 12, 3), np.uint8))
    with pytest.raises(RawtoolError, match="view_001.jpg: 12×10, the raw frames are 64×48"):
        train.prepare(Scene(scene.root), opts)
