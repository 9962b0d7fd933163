"""The scene directory: atomic stage writes, manifests, staleness, the status table."""

import json
import os

import pytest

from rawtool.errors import RawtoolError
from rawtool.scene import MANIFEST, Scene, StageWriter, atomic_path, fingerprint, same_file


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
