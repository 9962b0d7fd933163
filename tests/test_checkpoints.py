"""Checkpoints of a trained scene, damaged or hostile: a truncated or altered `train/checkpoint.pt`
is one line naming the file and the fix (against the size and SHA-256 the manifest records, or
torch's own error for a manifest without them), and a checkpoint carrying a pickled payload is
refused in one line by every command that loads one, the payload never run."""

import json
import os

import pytest
import torch
from conftest import assert_one_line_error, copy_scene, run_cli

from rawtool.scene import Scene, sha256_file

READERS = (("render", "--path", "test"), ("eval",), ("defocus", "--planes", "8"))


@pytest.fixture
def scene(trained_scene, tmp_path) -> Scene:
    return copy_scene(trained_scene, tmp_path / "s", "render", "eval", "defocus")


def nothing_written(scene: Scene, stage: str) -> bool:
    return not scene.stage_dir(stage).exists() and not [p for p in scene.root.iterdir() if p.name.startswith(".")]


def record_checkpoint(scene: Scene) -> None:
    """Make the train manifest's checksum that of the checkpoint now in place (as whoever
    swapped the file in could)."""
    path, manifest = scene.artifact("train", "checkpoint"), scene.stage_dir("train") / "manifest.json"
    m = json.loads(manifest.read_text())
    m["checksums"]["checkpoint.pt"] = {"size": path.stat().st_size, "sha256": sha256_file(path)}
    manifest.write_text(json.dumps(m))


def test_a_truncated_checkpoint_is_one_line_and_status_says_so(scene):
    path = scene.artifact("train", "checkpoint")
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    result = run_cli("render", scene.root, "--path", "test")
    assert_one_line_error(result, f"{path}: truncated or altered", f"rerun `rawtool train {scene.root}`")
    assert nothing_written(scene, "render")
    state, reasons = scene.state("train")
    assert state == "stale" and any("checkpoint.pt is truncated" in r for r in reasons)


def test_an_altered_byte_is_caught_by_the_recorded_hash(scene):
    path = scene.artifact("train", "checkpoint")
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF  # torch itself would load this file
    path.write_bytes(bytes(data))
    result = run_cli("render", scene.root, "--path", "test")
    assert_one_line_error(result, f"{path}: corrupt (its SHA-256 differs", "copy it again, or rerun `rawtool train")
    assert nothing_written(scene, "render")


def test_without_a_recorded_hash_torch_errors_are_one_line_too(scene):
    path = scene.artifact("train", "checkpoint")
    path.write_bytes(path.read_bytes()[:1000])
    record_checkpoint(scene)
    result = run_cli("render", scene.root, "--path", "test")
    assert_one_line_error(result, f"{path}: truncated or corrupt (PytorchStreamReader failed", "rerun `rawtool train")


class Payload:
    """Unpickled, it creates the file `marker` (what any code could do)."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch '{self.marker}'",))


@pytest.mark.parametrize("command", READERS, ids=[c[0] for c in READERS])
def test_a_checkpoint_carrying_code_is_refused_and_its_code_never_runs(scene, tmp_path, command):
    path, marker = scene.artifact("train", "checkpoint"), tmp_path / "payload ran"
    state = torch.load(path, weights_only=True)
    state["model"]["extra"] = Payload(marker)
    torch.save(state, path)
    record_checkpoint(scene)
    torch.load(path, weights_only=False)  # the payload is live: a plain unpickler runs it
    assert marker.exists()
    marker.unlink()
    result = run_cli(*command[:1], scene.root, *command[1:])
    assert_one_line_error(result, f"{path}: refused: it carries pickled code (posix.system)")
    assert not marker.exists() and nothing_written(scene, command[0])
