"""The C kernels' build, cache, fallback and threading (their numerics: test_cfa, test_tonemap)."""

import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import needs_compiler

from rawtool.raw import kernels
from rawtool.raw.cfa import demosaic_bilinear, parse_cfa
from rawtool.raw.tonemap import percentile, tonemap


@pytest.fixture(autouse=True)
def compiler():
    needs_compiler()


def fresh_state(monkeypatch):
    monkeypatch.setattr(kernels, "_state", {"enabled": True, "library": None, "error": None, "pools": {}})


def test_built_once_into_the_cache_then_loaded(tmp_path, monkeypatch):
    monkeypatch.setenv("RAWTOOL_CACHE_DIR", str(tmp_path))
    fresh_state(monkeypatch)
    assert kernels.library() is not None and kernels.describe() == "C kernels"
    (built,) = tmp_path.glob("kernels-*.so")
    stamp = built.stat().st_mtime_ns
    fresh_state(monkeypatch)
    assert kernels.library() is not None
    assert [p.name for p in tmp_path.iterdir()] == [built.name] and built.stat().st_mtime_ns == stamp


def test_without_a_compiler_the_torch_path_gives_the_same_image(tmp_path, monkeypatch, capfd):
    rng = np.random.default_rng(0)
    dn = rng.integers(0, 4096, (21, 30)).astype(np.uint16)
    levels = (np.full((2, 2), 512.0), 4095)
    m = rng.normal(size=(3, 3))
    native = demosaic_bilinear(dn, parse_cfa("BGGR"), m, levels).numpy()
    monkeypatch.setenv("RAWTOOL_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CC", "no-such-cc")
    fresh_state(monkeypatch)
    slow = demosaic_bilinear(dn, parse_cfa("BGGR"), m, levels).numpy()
    assert kernels.library() is None and "no C compiler 'no-such-cc'" in kernels.describe()
    assert capfd.readouterr().err.count("C kernels unavailable") == 1  # one line, once
    np.testing.assert_allclose(native, slow, rtol=1e-5, atol=1e-5)
    assert not list(tmp_path.iterdir())  # nothing half built


def test_thread_bands_do_not_change_the_result():
    rng = np.random.default_rng(1)
    dn = rng.integers(0, 4096, (37, 23)).astype(np.uint16)
    rgb = (rng.random((1100, 1000, 4)) ** 3).astype(np.float32)  # ≥ 2^22 values: the bracket pass
    previous = kernels.set_num_threads(None)
    try:
        results = []
        for n in (1, 3, 8):
            kernels.set_num_threads(n)
            assert kernels.num_threads() == n
            results.append(
                (
                    demosaic_bilinear(dn, parse_cfa("GRBG")).numpy(),
                    percentile(rgb, 97),
                    tonemap(rgb[..., :3], exposure=0.5, bits=16)[0],
                )
            )
    finally:
        kernels.set_num_threads(previous)
    for got in results[1:]:
        assert np.array_equal(got[0], results[0][0]) and got[1] == results[0][1]
        assert np.array_equal(got[2], results[0][2])
    assert results[0][1] == np.percentile(rgb, 97)


def test_thread_count_from_the_environment_without_torch():
    """Precedence: set_num_threads, $RAWTOOL_THREADS, torch's count (only where torch is
    loaded), $OMP_NUM_THREADS (its first level), the CPUs this process may use."""
    code = (
        "import os, sys\n"
        "from rawtool.raw import kernels\n"
        "print(kernels.num_threads())\n"
        "kernels.set_num_threads(5)\n"
        "print(kernels.num_threads())\n"
        "assert 'torch' not in sys.modules\n"
    )
    affinity = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    base = {k: v for k, v in os.environ.items() if k not in ("RAWTOOL_THREADS", "OMP_NUM_THREADS")}
    for extra, expected in [
        ({}, affinity),
        ({"OMP_NUM_THREADS": "3,2"}, 3),
        ({"OMP_NUM_THREADS": "junk"}, affinity),
        ({"OMP_NUM_THREADS": "3", "RAWTOOL_THREADS": "7"}, 7),
    ]:
        out = subprocess.run(
            [sys.executable, "-c", code], env={**base, **extra}, capture_output=True, text=True, timeout=60, check=True
        ).stdout.split()
        assert out == [str(expected), "5"], (extra, out)


def test_thread_count_follows_torch_where_torch_is_loaded(monkeypatch):
    monkeypatch.delenv("RAWTOOL_THREADS", raising=False)
    previous, threads = kernels.set_num_threads(None), torch.get_num_threads()
    try:
        torch.set_num_threads(3)
        assert kernels.num_threads() == 3
        monkeypatch.setenv("RAWTOOL_THREADS", "2")
        assert kernels.num_threads() == 2
        kernels.set_num_threads(4)
        assert kernels.num_threads() == 4
    finally:
        torch.set_num_threads(threads)
        kernels.set_num_threads(previous)


def test_a_forked_child_can_still_run_the_kernels():
    code = (
        "import os, sys, numpy as np\n"
        "from rawtool.raw import kernels\n"
        "from rawtool.raw.cfa import demosaic_bilinear_array, parse_cfa\n"
        "kernels.set_num_threads(2)\n"
        "x = np.ones((40, 40), np.float32)\n"
        "for _ in range(3):  # idle pool threads, which the child does not have\n"
        "    demosaic_bilinear_array(x, parse_cfa('RGGB'))\n"
        "assert 'torch' not in sys.modules\n"
        "pid = os.fork()\n"
        "if pid == 0:\n"
        "    os._exit(0 if float(demosaic_bilinear_array(x, parse_cfa('RGGB')).sum()) == 4800 else 1)\n"
        "_, status = os.waitpid(pid, 0)\n"
        "raise SystemExit(os.waitstatus_to_exitcode(status))\n"
    )
    assert subprocess.run([sys.executable, "-c", code], timeout=30, env=os.environ).returncode == 0
