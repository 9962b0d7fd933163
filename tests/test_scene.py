"""The scene directory: atomic stage writes, manifests, staleness, the status table."""

import json
import os

import pytest

from rawtool import scene as scene_module
from rawtool.errors import RawtoolError
from rawtool.scene import MANIFEST, Scene, StageWriter, atomic_path, exchange, fingerprint, same_file


def write_raw(scene, name, data=b"raw"):
    scene.raw_dir.mkdir(parents=True, exist_ok=True)
    p = scene.raw_dir / name
    p.write_bytes(data)
    return p


def test_writer_commits_manifest_and_outputs(tmp_path):
    scene = Scene(tmp_path / "s")
    f = write_raw(scene, "a.dng")
    with StageWriter(scene, "ingest", {"bin2x2": False}) as w:
        w.record_inputs([f])
        w.path("frames").write_text("{}")
        w.decide("exposure_scaling", False, "one shutter speed")
        w.figures["frames"] = 1
        m = w.commit()
    on_disk = json.loads((scene.stage_dir("ingest") / MANIFEST).read_text())
    assert on_disk == m
    assert m["outputs"] == ["frames.json"]
    assert m["decisions"]["exposure_scaling"] == {"value": False, "why": "one shutter speed"}
    assert m["inputs"]["raw/a.dng"]["sha256"] == fingerprint(f)["sha256"]
    assert scene.state("ingest") == ("done", [])
    assert not any(p.name.startswith(".") for p in scene.root.iterdir())


def test_interrupted_stage_leaves_previous_state(tmp_path):
    scene = Scene(tmp_path / "s")
    with StageWriter(scene, "ingest", {}) as w:
        w.path("frames").write_text("old")
        w.commit()
    with pytest.raises(KeyboardInterrupt):
        with StageWriter(scene, "ingest", {}) as w:
            w.path("frames").write_text("half written")
            raise KeyboardInterrupt
    assert scene.artifact("ingest", "frames").read_text() == "old"
    assert not (scene.root / ".ingest.partial").exists()


def test_staleness_changed_new_and_gone_inputs(tmp_path):
    scene = Scene(tmp_path / "s")
    a = write_raw(scene, "a.dng", b"one")
    with StageWriter(scene, "ingest", {}) as w:
        w.record_inputs([a])
        w.commit()
    with StageWriter(scene, "tonemap", {}) as w:
        w.record_inputs([scene.stage_dir("ingest") / MANIFEST])
        w.commit()
    assert scene.state("tonemap")[0] == "done"
    os.utime(a, ns=(0, 0))  # touched but same content: still done
    assert scene.state("ingest") == ("done", [])
    a.write_bytes(b"two")
    assert scene.state("ingest") == ("stale", ["input raw/a.dng changed"])
    assert scene.state("tonemap") == ("stale", ["upstream stage ingest is stale"])
    write_raw(scene, "b.dng")
    assert "new input raw/b.dng" in scene.state("ingest")[1]
    a.unlink()
    assert "input raw/a.dng is gone" in scene.state("ingest")[1]
    assert scene.status()["synth"]["state"] == "missing"


def test_require_names_the_command(tmp_path):
    scene = Scene(tmp_path / "s")
    with pytest.raises(RawtoolError, match=r"run `rawtool ingest .*` first"):
        scene.require("ingest")


def test_atomic_path_keeps_old_file_on_failure(tmp_path):
    target = tmp_path / "x.json"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("new")
            raise RuntimeError
    assert target.read_text() == "old" and list(tmp_path.iterdir()) == [target]
    assert same_file(target, fingerprint(target))


def test_exchange_swaps_two_folders_in_one_step(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    (a / "x").write_text("a")
    (b / "x").write_text("b")
    if not exchange(a, b):
        pytest.skip("no renameat2(RENAME_EXCHANGE) here: swap_in takes two renames")
    assert (a / "x").read_text() == "b" and (b / "x").read_text() == "a"


def test_a_multi_folder_swap_cut_short_is_reported_until_the_stage_reruns(tmp_path, monkeypatch):
    """synth swaps raw/, images/ and then synth/ in; a process dying between two of them
    leaves folders of two runs, which status says until synth has run again."""
    scene = Scene(tmp_path / "s")

    def synth(content):
        with StageWriter(scene, "synth", {}, targets=("raw", "images")) as w:
            (w.dir("raw") / "a.dng").write_text(content)
            (w.dir("images") / "a.jpg").write_text(content)
            w.path("cameras").write_text("{}")
            return w.commit()

    synth("old")
    first_swap_only = scene_module.swap_in

    def dies_after_the_first_swap(tmp, final, old):
        first_swap_only(tmp, final, old)
        raise KeyboardInterrupt

    monkeypatch.setattr(scene_module, "swap_in", dies_after_the_first_swap)
    with pytest.raises(KeyboardInterrupt):
        synth("new")
    monkeypatch.undo()
    assert (scene.raw_dir / "a.dng").read_text() == "new" and (scene.images_dir / "a.jpg").read_text() == "old"
    state, reasons = scene.state("synth")
    assert state == "stale"
    assert "interrupted while swapping in synth/, raw/, images/: they may come from two runs" in reasons
    synth("again")
    assert scene.state("synth") == ("done", []) and not scene.swap_marker("synth").exists()
