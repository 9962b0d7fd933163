"""Full disks and file-size limits: one-line errors, and checks before large writes.

`full_disk_error` turns a write that failed for want of space (ENOSPC, EDQUOT; or any error
raised while the file system has less than `LOW_WATER` free, as C++ writers report it) or
past a file-size limit (EFBIG: `ulimit -f`, the file system's largest file) into the one
line the command line prints; `require_space` refuses a write of known size before it starts.
"""

from __future__ import annotations

import errno
import math
import os
import resource
import shutil
from pathlib import Path

from rawtool.errors import RawtoolError

MB = 1 << 20
LOW_WATER = MB  # less free than this when a write failed: the disk is full, whatever the error says
FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT)


class DiskFull(RawtoolError):
    """No space (or a file-size limit) for what a stage writes."""


def free_bytes(path: Path) -> int:
    """Bytes an unprivileged process may still write on the file system of `path` (or its nearest
    existing parent)."""
    path = Path(path)
    while not path.exists() and path != path.parent:
        path = path.parent
    return shutil.disk_usage(path).free


def device_of(path: Path) -> str:
    """The file system of `path` for people: 'DEVICE (mounted at MOUNT)', the device from
    /proc/self/mounts where there is one."""
    mount = Path(os.path.abspath(path))
    while not os.path.ismount(mount):
        mount = mount.parent
    device = None
    try:
        for line in Path("/proc/self/mounts").read_text().splitlines():
            fields = line.split()
            if len(fields) > 1 and fields[1].replace("\\040", " ") == str(mount):
                device = fields[0]  # the last line of a mount point is the one on top
    except OSError:
        pass
    return f"{device} (mounted at {mount})" if device else str(mount)


def megabytes(n: float) -> int:
    """Whole megabytes, rounded up (at least 1)."""
    return max(1, math.ceil(n / MB))


def require_space(path: Path, need: int, what: str) -> None:
    """Refuse, in one line, to write `need` bytes of `what` under `path` where fewer are free."""
    free = free_bytes(path)
    if free < need + LOW_WATER:
        raise DiskFull(
            f"no space left on {device_of(path)} for {what} ({megabytes(need)} MB, {free // MB} MB free); "
            f"free {megabytes(need + LOW_WATER - free)} MB and rerun"
        )


def full_disk_error(exc: BaseException, folders, written: int, expected: int | None = None) -> DiskFull | None:
    """The one-line error of `exc` when it comes from a full disk or a file-size limit while
    writing under `folders` (a stage's temp folders, `written` bytes in them), else None.
    Names the file (the error's, else the newest under `folders`) and the megabytes to free:
    the shortfall where the stage knew its size (`expected`), else what it had written."""
    folders = [Path(f) for f in folders if Path(f).exists()]
    code = getattr(exc, "errno", None) if isinstance(exc, OSError) else None
    if code not in (*FULL_ERRNOS, errno.EFBIG):
        if not folders or isinstance(exc, (KeyboardInterrupt, DiskFull)) or free_bytes(folders[0]) >= LOW_WATER:
            return None
        code = errno.ENOSPC
    file = getattr(exc, "filename", None) or _newest(folders) or (folders[0] if folders else "?")
    where = device_of(folders[0] if folders else file)
    if code == errno.EFBIG:
        soft, _ = resource.getrlimit(resource.RLIMIT_FSIZE)
        limit = "" if soft == resource.RLIM_INFINITY else f"`ulimit -f` allows {soft / MB:.3g} MB, "
        return DiskFull(
            f"file too large for {where} while writing {file} ({limit}or the file system's largest file); "
            "raise the limit and rerun"
        )
    short = (expected - written) if expected else written
    return DiskFull(f"no space left on {where} while writing {file}; free {megabytes(short)} MB and rerun")


def _newest(folders) -> Path | None:
    """The file modified last under `folders` (the one being written when a write failed)."""
    files = [p for f in folders for p in Path(f).rglob("*") if p.is_file()]
    return max(files, key=lambda p: p.stat().st_mtime_ns, default=None)
