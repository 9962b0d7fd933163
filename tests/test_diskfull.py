"""Full disks and file-size limits, for real: a process under RLIMIT_FSIZE, and small tmpfs file
systems mounted in a user and mount namespace (`unshare -r -m`; those tests skip where the
system allows none). Each failure is one line naming the device, the file and what to free;
the stage's temp folder goes (a training run keeps its last checkpoint, and resumes), and the
previous state of the scene is intact."""

import json
import os
import resource
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import copy_scene, run_cli, small_settings

RAWTOOL = str(Path(sys.executable).with_name("rawtool"))
# NERF_COMPILE=0: the eager backward (compiling it costs a few-step training process 10 s)
ENV = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1]), "NERF_COMPILE": "0"}


def one_error_line(stderr: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("rawtool: error: ") and "Traceback" not in stderr, stderr
    return lines[0]


def test_a_file_size_limit_is_one_line_and_leaves_the_previous_ingest(photos_scene, tmp_path):
    scene = copy_scene(photos_scene, tmp_path / "s")
    assert run_cli("ingest", scene.root, "-q").exit_code == 0
    before = {p.name: p.read_bytes() for p in scene.stage_dir("ingest").iterdir()}
    limit = lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, 100_000))  # noqa: E731
    r = subprocess.run(
        [RAWTOOL, "ingest", scene.root, "--bin", "-q"], capture_output=True, text=True, env=ENV, preexec_fn=limit
    )
    assert r.returncode == 2
    line = one_error_line(r.stderr)
    assert line.startswith("rawtool: error: file too large for ")
    assert f"while writing {scene.temp_dir('ingest')}/bayer.npy (`ulimit -f` allows 0.0954 MB" in line
    assert {p.name: p.read_bytes() for p in scene.stage_dir("ingest").iterdir()} == before
    assert not [p for p in scene.root.iterdir() if p.name.startswith(".")]


@pytest.fixture(scope="module")
def small_filesystems(tmp_path_factory):
    """Run python code with a tmpfs of a given size mounted at `mnt` (a user and mount namespace)."""
    probe = tmp_path_factory.mktemp("probe")
    r = subprocess.run(["unshare", "-r", "-m", "mount", "-t", "tmpfs", "tmpfs", str(probe)], capture_output=True)
    if shutil.which("unshare") is None or r.returncode != 0:
        pytest.skip("no user and mount namespaces here (unshare -r -m): no small file system to fill")

    def run(size_kb: int, code: str) -> dict:
        mnt = tmp_path_factory.mktemp("mnt")
        prelude = f"import json, os, shutil, subprocess\nmnt = {str(mnt)!r}\nRAWTOOL = {RAWTOOL!r}\n"
        script = f"mount -t tmpfs -o size={size_kb}k tmpfs {shlex.quote(str(mnt))} && exec {sys.executable} -c "
        r = subprocess.run(
            ["unshare", "-r", "-m", "sh", "-c", script + shlex.quote(prelude + code)],
            capture_output=True,
            text=True,
            env=ENV,
        )
        assert r.returncode == 0, r.stderr
        return json.loads(r.stdout.splitlines()[-1])

    return run


FILL = """
def fill(leave: int):
    free = shutil.disk_usage(mnt).free
    with open(os.path.join(mnt, "filler"), "wb") as f:
        f.write(bytes(max(free - leave, 0)))

def rawtool(*args):
    r = subprocess.run([RAWTOOL, *args], capture_output=True, text=True)
    return {"rc": r.returncode, "stderr": r.stderr, "stdout": r.stdout}

def hidden(root):
    return sorted(n for n in os.listdir(root) if n.startswith("."))
"""


def test_ingest_refuses_before_writing_when_its_arrays_do_not_fit(small_filesystems, photos_scene):
    out = small_filesystems(
        1024,
        FILL
        + f"""
scene = os.path.join(mnt, "s")
shutil.copytree({str(photos_scene.root / "raw")!r}, os.path.join(scene, "raw"))
result = rawtool("ingest", scene, "-q")
print(json.dumps({{**result, "hidden": hidden(scene), "listing": sorted(os.listdir(scene))}}))
""",
    )
    assert out["rc"] == 2 and out["hidden"] == [] and out["listing"] == ["raw"]
    line = one_error_line(out["stderr"])
    assert "no space left on tmpfs (mounted at " in line and "for the arrays of 10 frame(s) (1 MB, 0 MB free)" in line
    assert line.endswith("MB and rerun")


def test_a_full_disk_while_rendering_keeps_the_previous_render(small_filesystems, trained_scene):
    out = small_filesystems(
        8192,
        FILL
        + f"""
scene = os.path.join(mnt, "s")
shutil.copytree({str(trained_scene.root)!r}, scene, ignore=shutil.ignore_patterns("render", "eval", "defocus"))
first = rawtool("render", scene, "--path", "test", "-q")
manifest = open(os.path.join(scene, "render", "manifest.json")).read()
fill(20_000)
second = rawtool("render", scene, "--path", "test", "--path", "spiral", "--frames", "3", "-q")
same = open(os.path.join(scene, "render", "manifest.json")).read() == manifest
print(json.dumps({{"first": first, "second": second, "same": same, "hidden": hidden(scene)}}))
""",
    )
    assert out["first"]["rc"] == 0 and out["second"]["rc"] == 2
    line = one_error_line(out["second"]["stderr"])
    assert "no space left on tmpfs (mounted at " in line and "while writing " in line and ".render.partial" in line
    assert out["same"] and out["hidden"] == []


def test_a_full_disk_while_training_keeps_its_last_checkpoint_and_resumes(small_filesystems, trained_scene):
    settings = [a for k, v in small_settings().items() for a in ("--set", f"{k}={v!r}")]
    args = ["--steps", "30", "--time-budget", "0", "--batch-rays", "256", "--checkpoint-every", "0.001", "-q"]
    args += ["--eval-views", "1", *settings]
    out = small_filesystems(
        16384,
        FILL
        + f"""
scene = os.path.join(mnt, "s")
shutil.copytree({str(trained_scene.root)!r}, scene, ignore=shutil.ignore_patterns("render", "eval", "defocus"))
manifest = open(os.path.join(scene, "train", "manifest.json")).read()
size = os.path.getsize(os.path.join(scene, "train", "checkpoint.pt"))
fill(int(1.5 * size))
full = rawtool("train", scene, *{args!r})
kept = sorted(os.listdir(os.path.join(scene, ".train.partial")))
same = open(os.path.join(scene, "train", "manifest.json")).read() == manifest
os.remove(os.path.join(mnt, "filler"))
again = rawtool("train", scene, *{args!r}, "--json")
print(json.dumps({{"full": full, "kept": kept, "same": same, "again": again, "hidden": hidden(scene)}}))
""",
    )
    assert out["full"]["rc"] == 2 and out["same"]
    line = one_error_line(out["full"]["stderr"])
    assert "no space left on tmpfs (mounted at " in line and ".train.partial/.checkpoint.pt.tmp" in line
    assert line.endswith("MB and rerun (the run resumes where it stopped)")
    assert "checkpoint.pt" in out["kept"] and not [n for n in out["kept"] if n.startswith(".checkpoint")]
    assert out["again"]["rc"] == 0, out["again"]["stderr"]
    resumed = json.loads(out["again"]["stdout"])
    assert resumed["decisions"]["resumed"]["value"] is True and resumed["figures"]["steps"] == 30
    assert out["hidden"] == []
