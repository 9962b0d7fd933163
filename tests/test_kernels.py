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
    threads = torch.get_num_threads()
    try:
        results = []
        for n in (1, 3, 8):
            torch.set_num_threads(n)
            results.append((demosaic_bilinear(dn, parse_cfa("GRBG")).numpy(), percentile(rgb, 97),
                            tonemap(rgb[..., :3], exposure=0.5, bits=16)[0]))
    finally:
        torch.set_num_threads(threads)
    for got in results[1:]:
        assert np.array_equal(got[0], results[0][0]) and got[1] == results[0][1]
        assert np.array_equal(got[2], results[0][2])
    assert results[0][1] == np.percentile(rgb, 97)


def test_a_forked_child_can_still_run_the_kernels():
    code = ("import os, numpy as np, torch\n"
            "from rawtool.raw.cfa import demosaic_bilinear, parse_cfa\n"
            "torch.set_num_threads(2)\n"
            "x = np.ones((40, 40), np.float32)\n"
            "for _ in range(3):  # idle pool threads, which the child does not have\n"
            "    demosaic_bilinear(x, parse_cfa('RGGB'))\n"
            "pid = os.fork()\n"
            "if pid == 0:\n"
            "    os._exit(0 if float(demosaic_bilinear(x, parse_cfa('RGGB')).sum()) == 4800 else 1)\n"
            "_, status = os.waitpid(pid, 0)\n"
            "raise SystemExit(os.waitstatus_to_exitcode(status))\n")
    assert subprocess.run([sys.executable, "-c", code], timeout=30, env=os.environ).returncode == 0
