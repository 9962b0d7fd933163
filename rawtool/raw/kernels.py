"""The raw pipeline's per-pixel passes in C (`kernels.c`), built once per machine, run on threads.

Built on first use with the system's C compiler (`$CC`, else `cc`) into a cache folder
(`$RAWTOOL_CACHE_DIR`, else `$XDG_CACHE_HOME/rawtool` or `~/.cache/rawtool`), keyed by the
source, the compiler and the flags, and loaded with ctypes in about a millisecond afterwards.
Each call splits its rows over `num_threads()` Python threads (ctypes releases the GIL).
Where no compiler works, `library()` is None and callers take their torch path;
`RAWTOOL_NATIVE=0` (or `native_kernels(False)`) forces that path.

This module and the C paths of its callers need numpy only: a process that tonemaps or
ingests DNGs with the kernels never imports torch (1.5 s of a 12 MP tonemap's start-up).
"""

import contextlib
import ctypes
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

SOURCE = Path(__file__).with_name("kernels.c")
FLAGS = ("-O3", "-std=c99", "-shared", "-fPIC")
_state = {"enabled": True, "library": None, "error": None, "pools": {}}
_threads = {"count": None}  # set by `set_num_threads`

_P, _I, _F, _D = ctypes.c_void_p, ctypes.c_int, ctypes.c_float, ctypes.c_ssize_t
SIGNATURES = {
    "demosaic_rows": (None, [_P, _I, _D, _I, _I, _P, _P, _P, _I, _I, _P, _P]),
    "display_codes": (None, [_P, _D, _D, _F, _P, _I, _P, _I]),
    "bracket": (_D, [_P, _D, _D, _F, _F, _P, _P, _D]),
}


def cache_dir() -> Path:
    """Where built kernels are kept."""
    if os.environ.get("RAWTOOL_CACHE_DIR"):
        return Path(os.environ["RAWTOOL_CACHE_DIR"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "rawtool"


def _build() -> Path:
    """Compile kernels.c into the cache (temp file, then rename: concurrent builds are safe)."""
    cc = os.environ.get("CC") or "cc"
    if shutil.which(cc) is None:
        raise OSError(f"no C compiler {cc!r} on PATH (set CC)")
    version = subprocess.run([cc, "--version"], capture_output=True, text=True).stdout.split("\n")[0]
    key = hashlib.sha256("\0".join([SOURCE.read_text(), cc, version, *FLAGS]).encode()).hexdigest()[:16]
    target = cache_dir() / f"kernels-{key}.so"
    if not target.exists():
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
        os.close(fd)
        try:
            done = subprocess.run([cc, *FLAGS, str(SOURCE), "-o", tmp], capture_output=True, text=True)
            if done.returncode:
                raise OSError(f"{cc} failed on {SOURCE}: {(done.stderr.strip().splitlines() or ['?'])[-1]}")
            os.replace(tmp, target)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    return target


def library():
    """The loaded kernels (with argument types set), built on first use; None where disabled or
    where building failed (the reason is in `describe()`, and a one-line warning on stderr)."""
    if os.environ.get("RAWTOOL_NATIVE") == "0" or not _state["enabled"]:
        return None
    if _state["library"] is None and _state["error"] is None:
        try:
            lib = ctypes.CDLL(str(_build()))
            for name, (restype, argtypes) in SIGNATURES.items():
                getattr(lib, name).restype = restype
                getattr(lib, name).argtypes = argtypes
            _state["library"] = lib
        except OSError as e:
            _state["error"] = str(e)
            print(f"rawtool: C kernels unavailable ({e}); using the slower torch path", file=sys.stderr)
    return _state["library"]


def describe() -> str:
    """Which implementation runs the per-pixel passes, for manifests."""
    if library() is not None:
        return "C kernels"
    if os.environ.get("RAWTOOL_NATIVE") == "0":
        return "torch (RAWTOOL_NATIVE=0)"
    return f"torch ({'switched off' if not _state['enabled'] else _state['error']})"


@contextlib.contextmanager
def native_kernels(enabled: bool = True):
    """Inside, the C kernels are used (the default) or not (the torch paths)."""
    previous = _state["enabled"]
    _state["enabled"] = enabled
    try:
        yield
    finally:
        _state["enabled"] = previous


def _env_count(name: str) -> int | None:
    """A positive integer environment variable (OpenMP's `OMP_NUM_THREADS` may list one
    count per nesting level, "4,2": the first), else None."""
    value = os.environ.get(name, "").split(",")[0].strip()
    return int(value) if value.isdigit() and int(value) > 0 else None


def num_threads() -> int:
    """How many threads the kernels split a call over, the first of: `set_num_threads(n)`;
    `$RAWTOOL_THREADS`; torch's `torch.get_num_threads()` where torch is already loaded (a
    training or benchmark process, which sets it; torch is never imported for this);
    `$OMP_NUM_THREADS`; the CPUs this process may run on (`os.sched_getaffinity`, else
    `os.cpu_count()`). The results never depend on it (only the speed)."""
    count = _threads["count"] or _env_count("RAWTOOL_THREADS")
    if count is None and "torch" in sys.modules:
        count = sys.modules["torch"].get_num_threads()
    if count is None:
        count = _env_count("OMP_NUM_THREADS")
    if count is None:
        count = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, int(count or 1))


def set_num_threads(count: int | None) -> int | None:
    """Fix the kernels' thread count for this process (None: back to `num_threads()`'s
    defaults); returns the previous setting."""
    previous, _threads["count"] = _threads["count"], None if count is None else max(1, int(count))
    return previous


def in_bands(fn, start: int, stop: int) -> list:
    """`fn(a, b)` over [start, stop) split into one band per thread, run in parallel; the results."""
    n = max(1, min(num_threads(), stop - start))
    edges = np.linspace(start, stop, n + 1).astype(int)
    if n == 1:
        return [fn(start, stop)]
    pool = _state["pools"].get(n) or _state["pools"].setdefault(n, ThreadPoolExecutor(n))
    return list(pool.map(fn, edges[:-1], edges[1:]))


if hasattr(os, "register_at_fork"):  # a forked child has none of the pools' threads
    os.register_at_fork(after_in_child=_state["pools"].clear)


def is_tensor(x) -> bool:
    """Whether `x` is a torch tensor, without importing torch (none exists before it loads)."""
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


def pointer(a: np.ndarray) -> int:
    """The address of an array's first element (for the ctypes calls)."""
    return a.ctypes.data
