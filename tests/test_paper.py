"""pipelines/paper: the scripts behind the `make` targets that reproduce the supplement's
results, at CI size (a 4-view 64×48 scene, seconds)."""

import csv
import json
import sys
from pathlib import Path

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
