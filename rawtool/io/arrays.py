"""Stacks of frames in `.npy` files, written one frame at a time.

Frames go to the file with plain writes (not through a memory map), so writing N frames
needs the memory of one; readers memory-map the result (`numpy.load(path, mmap_mode='r')`).
"""

from pathlib import Path

import numpy as np


class NpyStackWriter:
    """Write an array of `shape` = (N, ...) frame by frame into a `.npy` file at `path`."""

    def __init__(self, path: Path, shape: tuple, dtype, resume: bool = False):
        """`resume`: keep the frames of an existing file of the same shape and dtype (an
        interrupted write); otherwise (or when it does not match) start a new file."""
        self.shape, self.dtype = tuple(shape), np.dtype(dtype)
        header = {"descr": np.lib.format.dtype_to_descr(self.dtype), "fortran_order": False, "shape": self.shape}
        self._frame_bytes = int(np.prod(self.shape[1:], dtype=np.int64)) * self.dtype.itemsize
        if resume and self._matches(path):
            self._file = open(path, "r+b")
            np.lib.format.read_magic(self._file)
            np.lib.format.read_array_header_1_0(self._file)
        else:
            self._file = open(path, "wb")
            np.lib.format.write_array_header_1_0(self._file, header)
        self._offset = self._file.tell()
        self._file.truncate(self._offset + self.shape[0] * self._frame_bytes)

    def _matches(self, path: Path) -> bool:
        try:
            existing = np.load(path, mmap_mode="r")
        except (OSError, ValueError):
            return False
        return existing.shape == self.shape and existing.dtype == self.dtype

    def write(self, index: int, frame: np.ndarray) -> None:
        frame = np.ascontiguousarray(frame, dtype=self.dtype)
        if frame.shape != self.shape[1:]:
            raise ValueError(f"frame shape {frame.shape} != {self.shape[1:]}")
        self._file.seek(self._offset + index * self._frame_bytes)
        self._file.write(frame.tobytes())
        self._file.flush()  # on disk before the caller records the frame as done

    def close(self) -> None:
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
