"""`rawtool batch` over 3 tiny scenes, one of them broken (a truncated DNG), on the local
process pool and on a real local Ray cluster (started here on 127.0.0.1, stopped after)."""

import contextlib
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import assert_one_line_error, make_scene, run_cli

from rawtool.executors import LOCK, scene_lock

RAWTOOL = str(Path(sys.executable).with_name("rawtool"))
STAGES = ("ingest", "poses", "bounds", "train")
TINY_TRAINING = [
    "--train.steps=8",
    "--train.time-budget=0",
    "--train.batch-rays=128",
    "--train.eval-views=1",
    "--train.set=resolution=(16, 12, 8)",
    "--train.set=initial_resolution=(8, 6, 4)",
    "--train.set=samples_per_ray=8",
]
TRUNCATED = "view_001.dng: file is truncated"


@pytest.fixture(scope="module")
def template(tmp_path_factory):
    """A scene with its true poses (poses reads them: no COLMAP run)."""
    return make_scene(tmp_path_factory.mktemp("batch") / "t", views=4, width=64, height=48, true_poses=True).root


@pytest.fixture
def scenes(template, tmp_path, monkeypatch):
    """SCENES/good1, good2, broken (one DNG cut in half)."""
    monkeypatch.setenv("NERF_COMPILE", "0")  # seconds of TorchInductor per worker process, for tiny grids
    root = tmp_path / "scenes"
    for name in ("good1", "good2", "broken"):
        shutil.copytree(template, root / name)
    dng = root / "broken" / "raw" / "view_001.dng"
    dng.write_bytes(dng.read_bytes()[: dng.stat().st_size // 2])
    (root / "notes").mkdir()  # not a scene: no raw/ or images/
    return root


def table(output: str) -> dict:
    """scene → (the states of its stages, its line) in the batch's table (a header, a line per
    scene, a summary)."""
    states = {"done", "skipped", "failed", "-"}
    lines = output.strip().splitlines()[1:-1]
    return {ln.split()[0]: ([w for w in ln.split()[1:] if w in states][: len(STAGES)], ln) for ln in lines}


def assert_first_run(result):
    assert result.exit_code == 1, result.output
    rows = table(result.output)
    assert set(rows) == {"good1", "good2", "broken"}
    assert rows["good1"][0] == rows["good2"][0] == ["done"] * 4
    cells, line = rows["broken"]
    assert cells == ["failed", "-", "-", "-"] and "ingest: " in line and TRUNCATED in line


def assert_rerun_skips(stdout: str, root: Path):
    result = json.loads(stdout)
    scenes = {Path(k).name: v for k, v in result["scenes"].items()}
    for name in ("good1", "good2"):
        assert [scenes[name][s]["state"] for s in STAGES] == ["skipped"] * 4
    assert scenes["broken"]["ingest"]["state"] == "failed" and TRUNCATED in scenes["broken"]["ingest"]["error"]
    assert result["failed"] == [str(root / "broken")]


def test_local_batch_runs_the_good_scenes_reports_the_broken_one_and_skips_on_rerun(scenes):
    first = run_cli("batch", scenes, "--stages", ",".join(STAGES), "--jobs", 2, *TINY_TRAINING)
    assert_first_run(first)
    assert (scenes / "good1" / "train" / "checkpoint.pt").is_file()
    assert "rawtool ingest" in (scenes / "broken" / "batch.log").read_text()
    again = run_cli("batch", scenes, "--stages", ",".join(STAGES), "--json")
    assert again.exit_code == 1
    assert_rerun_skips(again.stdout, scenes)


def test_a_stale_stage_reruns_and_the_stages_still_done_are_skipped(scenes):
    good = scenes / "good1"
    assert run_cli("batch", good, "--stages", "ingest,poses,bounds").exit_code == 0
    view0, view1 = good / "raw" / "view_000.dng", good / "raw" / "view_001.dng"
    view0.write_bytes(view1.read_bytes())  # another picture: ingest is stale; poses read the JPEGs
    result = json.loads(run_cli("batch", good, "--stages", "bounds,ingest", "--stages", "poses", "--json").stdout)
    assert result["stages"] == ["ingest", "poses", "bounds"]  # pipeline order
    row = result["scenes"][str(good)]
    assert [row[s]["state"] for s in ("ingest", "poses", "bounds")] == ["done", "skipped", "skipped"]
    assert row["ingest"]["why"] == ["input raw/view_000.dng changed"]


def test_a_batch_waits_for_another_batch_holding_the_scene(scenes):
    """The scene lock: while it is held (as a batch running a stage holds it), a batch's task
    waits at it and writes nothing; once released, the task runs."""
    good = scenes / "good2"
    lock = str((good / LOCK).resolve())
    with scene_lock(good):
        batch = subprocess.Popen([RAWTOOL, "batch", str(good), "--stages", "ingest", "--quiet"], stdout=subprocess.PIPE)
        deadline = time.monotonic() + 60
        while lock not in open_files(descendants()):  # the task has opened the lock file: it waits
            assert time.monotonic() < deadline and batch.poll() is None
            time.sleep(0.1)
        time.sleep(0.5)
        assert batch.poll() is None and not (good / "ingest").exists()
    assert batch.wait(timeout=60) == 0
    assert (good / "ingest" / "manifest.json").is_file()


def test_batch_usage_errors_are_one_line(tmp_path, scenes):
    assert_one_line_error(run_cli("batch", tmp_path / "nowhere"), "no such folder")
    assert_one_line_error(run_cli("batch", scenes / "notes"), "no scene in it")
    assert_one_line_error(run_cli("batch", scenes, "--stages", "ingest,synth"), "--stages synth")
    assert_one_line_error(run_cli("batch", scenes, "--train.steps", "0"), "--train.steps")
    assert_one_line_error(run_cli("batch", scenes, "--train.set", "nonsense=1"), "--set nonsense")
    nobody = ("--ray-address", "127.0.0.1:1")
    assert_one_line_error(run_cli("batch", scenes, "--executor", "ray", *nobody), "127.0.0.1:1: no Ray cluster")


def descendants() -> set[int]:
    """Process ids of this process's descendants (a batch's workers, Ray's servers)."""
    children = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(stat.parent.name))
    found, todo = set(), [os.getpid()]
    while todo:
        kids = children.get(todo.pop(), [])
        found.update(kids)
        todo += kids
    return found


def open_files(pids) -> set[str]:
    """What the processes' file descriptors point at (paths, `socket:[INODE]`)."""
    targets = set()
    for pid in pids:
        for fd in Path(f"/proc/{pid}/fd").glob("*"):
            with contextlib.suppress(OSError):
                targets.add(os.readlink(fd))
    return targets


def listening_addresses(pids) -> set[str]:
    """The local addresses (hex, as /proc/net/tcp* show them) the processes listen on."""
    inodes = {t[8:-1] for t in open_files(pids) if t.startswith("socket:[")}
    found = set()
    for table_file in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table_file).read_text().splitlines()[1:]:
            fields = line.split()
            if fields[3] == "0A" and fields[9] in inodes:  # LISTEN
                found.add(fields[1].rsplit(":", 1)[0])
    return found


LOOPBACK = {"0100007F", "0000000000000000FFFF00000100007F"}  # 127.0.0.1, ::ffff:127.0.0.1


@pytest.fixture(scope="module")
def ray_cluster():
    """A local Ray of 2 CPUs whose servers listen on 127.0.0.1 only; its GCS address."""
    saved = {k: os.environ.get(k) for k in ("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "NERF_COMPILE")}
    # Servers on 127.0.0.1 (read when ray is imported); workers inherit both.
    os.environ.update(RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0", NERF_COMPILE="0")
    ray = pytest.importorskip("ray")
    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level="warning")
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()
        for k, v in saved.items():
            os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)


def test_ray_batch_runs_the_good_scenes_reports_the_broken_one_and_skips_on_rerun(scenes, ray_cluster):
    addresses = listening_addresses(descendants() | {os.getpid()})
    assert addresses and addresses <= LOOPBACK, addresses
    first = run_cli("batch", scenes, "--stages", ",".join(STAGES), "--executor", "ray", *TINY_TRAINING)
    assert_first_run(first)
    # Again from another process, a driver joining the cluster by its address.
    again = subprocess.run(
        [RAWTOOL, "batch", str(scenes), "--stages", ",".join(STAGES), "--executor", "ray"]
        + ["--ray-address", ray_cluster, "--json"],
        capture_output=True,
        text=True,
    )
    assert again.returncode == 1, again.stderr
    assert_rerun_skips(again.stdout, scenes)


def test_ray_executor_without_ray_says_so_in_one_line(tmp_path, scenes):
    code = (
        "import sys; sys.modules['ray'] = None\n"
        "from rawtool.cli import main\n"
        f"main(['batch', {str(scenes)!r}, '--executor', 'ray'])"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.strip() == (
        "rawtool: error: --executor ray: Ray is not installed; pip install 'rawtool[ray]'"
    )
