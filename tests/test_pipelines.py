"""pipelines/: the batch script over scene folders, as users run it from a shell."""

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_batch_runs_good_scenes_and_reports_bad_ones(tmp_path, tiny_scene):
    good, bad = tmp_path / "good", tmp_path / "bad"
    shutil.copytree(tiny_scene.raw_dir, good / "raw")
    (bad / "raw").mkdir(parents=True)
    (bad / "raw" / "x.dng").write_text("not a raw file")
    env = {"RAWTOOL": str(Path(sys.executable).with_name("rawtool")), "PATH": "/usr/bin:/bin"}
    p = subprocess.run(
        ["bash", str(ROOT / "pipelines" / "batch.sh"), str(tmp_path), "ingest", "tonemap"],
        capture_output=True,
        text=True,
        env=env,
    )
    assert p.returncode == 1, p.stderr
    assert "FAILED" in p.stderr and "x.dng" in p.stderr
    rows = {line.split()[0]: line.split()[1:] for line in p.stdout.splitlines()[1:]}
    assert rows == {"good": ["done", "done"], "bad": ["missing", "missing"]}
    assert (good / "tonemap" / "view_000.png").is_file()
