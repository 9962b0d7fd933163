"""Locks: real rawtool processes racing on one scene. A second writer of a stage waits with one
notice, `--no-wait` refuses in one line naming the holder, a killed holder's lock is taken
over, `status` never waits, and readers never see an upstream folder half swapped in."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_one_line_error, copy_scene, run_cli, small_settings

from rawtool import locks

RAWTOOL = str(Path(sys.executable).with_name("rawtool"))
# NERF_COMPILE=0: the eager backward (compiling it costs a few-step training process 10 s)
ENV = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1]), "NERF_COMPILE": "0"}


def start(*args) -> subprocess.Popen:
    return subprocess.Popen([RAWTOOL, *map(str, args)], stderr=subprocess.PIPE, text=True, env=ENV)


def holder_of(lock: Path, timeout: float = 60.0) -> dict:
    """The record of the process holding `lock` exclusively, once it holds it."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        found = locks.writer(lock)
        if found and found.get("command"):
            return found
        time.sleep(0.05)
    raise AssertionError(f"{lock}: nobody took it within {timeout} s")


def hold_in_another_process(lock: Path, shared: bool = False) -> subprocess.Popen:
    """A python process holding `lock` until killed (prints `held` once it does)."""
    code = (
        "import sys, time; from rawtool import locks\n"
        f"with locks.hold({str(lock)!r}, shared={shared}):\n"
        "    print('held', flush=True); time.sleep(600)"
    )
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=ENV)
    assert p.stdout.readline().strip() == "held"
    return p


def hidden_entries(root: Path) -> list[str]:
    return sorted(p.name for p in root.iterdir() if p.name.startswith("."))


def test_a_second_poses_waits_and_no_wait_names_the_holder(photos_scene, tmp_path):
    scene = copy_scene(photos_scene, tmp_path / "s")
    first = start("poses", scene.root, "-q")
    held = holder_of(scene.lock_file("poses"))
    assert held["pid"] == first.pid and held["command"] == f"rawtool poses {scene.root} -q"
    second = start("poses", scene.root, "-q")
    refused = run_cli("poses", scene.root, "--no-wait")
    holder = f"pid {first.pid} (`rawtool poses {scene.root} -q`)"
    assert_one_line_error(refused, f"{scene.stage_dir('poses')}/: being written by {holder}")
    assert first.wait(timeout=300) == 0, first.stderr.read()
    assert second.wait(timeout=300) == 0
    notices = second.stderr.read().splitlines()
    assert [ln for ln in notices if ln.startswith("rawtool: waiting:")] == [
        f"rawtool: waiting: {scene.stage_dir('poses')}/: being written by pid {first.pid} "
        f"(`rawtool poses {scene.root} -q`) (Ctrl-C to stop)"
    ]
    manifest = json.loads((scene.stage_dir("poses") / "manifest.json").read_text())
    assert manifest["figures"]["registered"] == 10 and manifest["command"] == f"rawtool poses {scene.root} -q"
    assert hidden_entries(scene.root) == []


def test_two_trainings_started_together_both_finish(trained_scene, tmp_path):
    """The issue's second race: one used to die on the other's temp files."""
    scene = copy_scene(trained_scene, tmp_path / "s", "train*", ".train*")
    settings = [a for k, v in small_settings().items() for a in ("--set", f"{k}={v!r}")]
    args = ("train", scene.root, "--steps", 10, "--time-budget", 0, "--batch-rays", 256, "--eval-views", 1, "-q")
    args += tuple(settings)
    runs = [start(*args), start(*args)]
    errors = [p.communicate(timeout=300)[1] for p in runs]
    assert [p.returncode for p in runs] == [0, 0], errors
    assert sum("rawtool: waiting:" in e for e in errors) == 1, errors
    assert json.loads((scene.stage_dir("train") / "manifest.json").read_text())["figures"]["steps"] == 10
    assert hidden_entries(scene.root) == []


def test_the_lock_of_a_killed_process_is_taken_over(trained_scene, tmp_path):
    scene = copy_scene(trained_scene, tmp_path / "s")
    holder = hold_in_another_process(scene.lock_file("bounds"))
    assert_one_line_error(run_cli("bounds", scene.root, "--no-wait"), f"pid {holder.pid}")
    holder.kill()
    holder.wait()
    assert scene.lock_file("bounds").is_file()  # left behind by the killed process
    assert "running now" not in " ".join(scene.state("bounds")[1])
    assert run_cli("bounds", scene.root, "--no-wait", "-q").exit_code == 0
    assert hidden_entries(scene.root) == []


def test_status_never_waits_and_readers_wait_for_the_writer(trained_scene, tmp_path):
    scene = copy_scene(trained_scene, tmp_path / "s")
    holder = hold_in_another_process(scene.lock_file("ingest"))
    try:
        t0 = time.perf_counter()
        status = run_cli("status", scene.root, "--json")
        assert status.exit_code == 0 and time.perf_counter() - t0 < 10
        assert f"running now: pid {holder.pid}" in json.loads(status.stdout)["stages"]["ingest"]["reasons"][0]
        refused = run_cli("tonemap", scene.root, "--no-wait")  # reads ingest/
        assert_one_line_error(refused, f"{scene.stage_dir('ingest')}/: being written by pid {holder.pid}")
        assert not scene.stage_dir("tonemap").exists() and hidden_entries(scene.root) == [".ingest.lock"]
    finally:
        holder.kill()
        holder.wait()
    assert run_cli("tonemap", scene.root, "--no-wait", "-q").exit_code == 0


def test_readers_never_see_an_upstream_folder_half_swapped(tiny_scene, tmp_path):
    """A process re-ingests the scene again and again, with and without --bin (other array
    sizes), while this one reads: under the read lock the manifest and the arrays always agree,
    and without it the folder is never missing (the swap is one step)."""
    scene = copy_scene(tiny_scene, tmp_path / "s")
    assert run_cli("ingest", scene.root, "-q").exit_code == 0
    code = (
        "from rawtool.scene import Scene; from rawtool.stages import ingest\n"
        f"scene = Scene({str(scene.root)!r})\n"
        "for i in range(8):\n"
        "    ingest.STAGE.call(scene.root, ingest.IngestOptions(bin2x2=i % 2 == 0))\n"
    )
    writer = subprocess.Popen([sys.executable, "-c", code], env=ENV)
    reads, shapes = 0, set()
    while writer.poll() is None:
        assert scene.read_manifest("ingest") is not None
        with scene.reading("ingest"):
            m = scene.require("ingest")
            bayer = np.load(scene.artifact("ingest", "bayer"), mmap_mode="r")
            assert bayer.shape[1:] == (m["figures"]["height"], m["figures"]["width"])
            shapes.add(bayer.shape)
        reads += 1
    assert writer.returncode == 0 and reads > 10 and len(shapes) == 2


def test_a_lock_held_by_another_thread_is_waited_for(tmp_path):
    """Locks belong to open files: two threads of one process exclude each other too."""
    import threading

    lock, order = tmp_path / ".x.lock", []

    def hold(name, seconds):
        with locks.hold(lock):
            order.append(f"{name} in")
            time.sleep(seconds)
            order.append(f"{name} out")

    first = threading.Thread(target=hold, args=("a", 0.3))
    first.start()
    time.sleep(0.1)
    hold("b", 0)
    first.join()
    assert order == ["a in", "a out", "b in", "b out"] and not lock.exists()


def test_holders_are_named_from_proc_locks(tmp_path):
    if not Path("/proc/locks").exists():
        pytest.skip("no /proc/locks: only exclusive holders are named (from the lock file)")
    lock = tmp_path / ".x.lock"
    reader = hold_in_another_process(lock, shared=True)
    try:
        found = locks.holders(lock)
        assert [(h["pid"], h["shared"]) for h in found] == [(reader.pid, True)]
        assert locks.writer(lock) is None
        assert locks.describe(found).startswith(f"being read by pid {reader.pid} (`")
    finally:
        reader.send_signal(signal.SIGKILL)
        reader.wait()
