"""Commands import only what they need: the declarations, `status`, `--help` (of `batch` too,
which loads every stage's declaration) and the raw stages (ingest, poses, bounds) never import
torch (1.7 s of start-up on this machine)."""

import json
import subprocess
import sys

from conftest import make_scene

CHILD = """
import sys
from rawtool.cli import main
try:
    main({args}, standalone_mode=False)
finally:
    print("TORCH" if "torch" in sys.modules else "NO-TORCH")
"""


def imports_torch(*args) -> bool:
    r = subprocess.run(
        [sys.executable, "-c", CHILD.format(args=json.dumps([str(a) for a in args]))], capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr
    return r.stdout.strip().splitlines()[-1] == "TORCH"


def test_the_raw_stages_and_status_never_import_torch(tmp_path):
    root = make_scene(tmp_path / "s", views=3, width=48, height=32, true_poses=True).root
    assert not imports_torch("ingest", root, "-q")
    assert not imports_torch("poses", root, "-q")
    assert not imports_torch("bounds", root)
    assert not imports_torch("status", root)
    assert not imports_torch("train", "--help")
    assert not imports_torch("batch", "--help")
