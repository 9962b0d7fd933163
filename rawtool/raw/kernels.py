"""Compiled kernels for the raw pipeline's per-pixel passes, and huge-page buffers.

TorchInductor fuses a pass over a 12 MP image into one C++ loop (2-3× faster than eager
torch here), but compiling costs seconds once per process: kernels run compiled only inside
`compiled_kernels` (or with RAWTOOL_COMPILE=1), and fall back to eager where compilation fails.
"""

import contextlib
import ctypes
import ctypes.util
import os

import torch

_compile = {"wanted": False}


@contextlib.contextmanager
def compiled_kernels(enabled: bool = True):
    """Inside, `CompiledKernel`s run compiled (TorchInductor) instead of the eager paths.

    Off by default: compiling costs ~7 s once per process (TorchInductor's start-up; C++
    builds are cached on disk), which only a batch of frames earns back (a 12 MP frame
    takes ~0.3 s compiled against ~0.9 s eager on one core). `RAWTOOL_COMPILE=1` turns it
    on everywhere, `RAWTOOL_COMPILE=0` off everywhere (overriding this switch).
    """
    previous = _compile["wanted"]
    _compile["wanted"] = enabled
    try:
        yield
    finally:
        _compile["wanted"] = previous


class CompiledKernel:
    """`fn` compiled by TorchInductor into one fused C++ loop on first use (for any image size),
    when wanted (see `compiled_kernels`); None otherwise or where compilation fails, and the
    caller takes its eager path. Pattern and curve constants are Python values, so each
    pattern compiles once. A kernel keeps the thread count of its first call."""

    def __init__(self, fn):
        self.fn = fn
        self.compiled = None
        self.failed = False

    def __call__(self, *args):
        env = os.environ.get("RAWTOOL_COMPILE")
        if self.failed or env == "0" or not (_compile["wanted"] or env == "1"):
            return None
        if self.compiled is None:
            self.compiled = torch.compile(self.fn, dynamic=True)
        try:
            return self.compiled(*args)
        except Exception:  # no C++ compiler, or an unsupported platform: stay correct, lose speed
            self.failed = True
            return None


_LIBC = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True) if os.name == "posix" else None
_MADV_HUGEPAGE = 14


def empty_hugepages(shape, dtype=torch.float32) -> torch.Tensor:
    """`torch.empty`, with Linux transparent huge pages requested for large buffers.

    A fresh 145 MB image costs ~35k page faults on first touch (70 ms on one core here, as
    much as computing it); 2 MB pages cut that to a few dozen. Elsewhere: plain `torch.empty`.
    """
    t = torch.empty(shape, dtype=dtype)
    nbytes = t.numel() * t.element_size()
    if _LIBC is not None and nbytes >= 1 << 23 and hasattr(_LIBC, "madvise"):
        start = (t.data_ptr() + 4095) & ~4095
        end = (t.data_ptr() + nbytes) & ~4095
        _LIBC.madvise(ctypes.c_void_p(start), ctypes.c_size_t(end - start), _MADV_HUGEPAGE)
    return t
