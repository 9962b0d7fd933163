"""Advisory file locks (`flock`) that keep rawtool processes on one scene apart.

A lock is a file; `hold(path)` takes it exclusively (a stage writing its folder) or shared
(a stage reading an upstream folder), waiting for the holders with a one-line notice, or,
`wait=False`, refusing in one line that names them. The kernel drops a lock when its process
dies, so the lock file a killed run leaves behind is simply taken over by the next; a holder
deletes the file when it is done (the last one, for shared holders), after checking that the
file it locked is still the one at the path.

An exclusive holder writes `{pid, command, since}` into the file, which names it to those
that wait (`holders`; on Linux `/proc/locks` names shared holders too). Locks belong to open
files, so they also keep threads of one process apart; a thread holding a lock gets it again
at once (nested `hold`), and so do the processes it starts to do its work within `lent` (the
training ranks of `rawtool train --nproc`). The default of `wait` is the context's
(`waiting`), set by the command line's `--wait/--no-wait`.
"""

from __future__ import annotations

import contextlib
import contextvars
import datetime
import errno
import fcntl
import json
import os
import sys
import threading
from pathlib import Path

from rawtool.errors import RawtoolError

WAIT = contextvars.ContextVar("rawtool_lock_wait", default=True)
LENT = "RAWTOOL_LENT_LOCKS"  # environment: lock paths a parent process holds for this one
_HELD: dict[tuple[int, str], bool] = {}  # (thread, lock path) → shared, for the locks this process holds
_UNSUPPORTED = (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS)


class Busy(RawtoolError):
    """A lock another process holds, asked for with `wait=False`."""


@contextlib.contextmanager
def waiting(wait: bool):
    """Set the default of `hold`'s `wait` for the block."""
    token = WAIT.set(wait)
    try:
        yield
    finally:
        WAIT.reset(token)


def command_line() -> str:
    """This process's command, as manifests and lock files record it (`rawtool train SCENE`)."""
    name = Path(sys.argv[0]).name if sys.argv and sys.argv[0] else "python"
    return " ".join([name, *sys.argv[1:]])


@contextlib.contextmanager
def hold(path: Path, shared: bool = False, wait: bool | None = None, what: str | None = None):
    """Hold the lock file `path` for the block: exclusive, or `shared`. `what` names what it
    guards in notices and errors (default: the path)."""
    key = (threading.get_ident(), os.path.abspath(path))
    if key[1] in os.environ.get(LENT, "").split(os.pathsep):
        yield  # held by the process that started this one to do its work
        return
    if key in _HELD:
        if _HELD[key] and not shared:
            raise RuntimeError(f"{path}: held shared by this thread; an exclusive lock would deadlock")
        yield
        return
    fd = _acquire(Path(path), shared, WAIT.get() if wait is None else wait, what or str(path))
    _HELD[key] = shared
    try:
        yield
    finally:
        del _HELD[key]
        if fd is not None:
            _release(Path(path), fd, shared)


@contextlib.contextmanager
def lent():
    """Let the processes started in the block count this thread's locks as theirs (helpers of
    this run, e.g. training ranks, which would otherwise wait for their own parent)."""
    mine = [path for thread, path in _HELD if thread == threading.get_ident()]
    before = os.environ.get(LENT)
    os.environ[LENT] = os.pathsep.join([*mine, *([before] if before else [])])
    try:
        yield
    finally:
        if before is None:
            del os.environ[LENT]
        else:
            os.environ[LENT] = before


def _acquire(path: Path, shared: bool, wait: bool, what: str) -> int | None:
    mode = fcntl.LOCK_SH if shared else fcntl.LOCK_EX
    noticed = False
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as e:
            if shared and e.errno in (errno.EACCES, errno.EROFS):
                return None  # a folder nobody may write cannot change under its readers
            raise RawtoolError(
                f"{path}: cannot create the lock file ({e.strerror}); the scene folder must be writable"
            ) from None
        try:
            try:
                fcntl.flock(fd, mode | fcntl.LOCK_NB)
            except BlockingIOError:
                busy = f"{what}: {describe(holders(path))}"
                if not wait:
                    raise Busy(f"{busy}; rerun when it has finished (or without --no-wait, to wait)") from None
                if not noticed:
                    print(f"rawtool: waiting: {busy} (Ctrl-C to stop)", file=sys.stderr, flush=True)
                    noticed = True
                fcntl.flock(fd, mode)
        except OSError as e:
            os.close(fd)
            if e.errno not in _UNSUPPORTED:
                raise
            print(f"rawtool: warning: {path}: this file system has no locks ({e.strerror})", file=sys.stderr)
            return None
        except BaseException:
            os.close(fd)
            raise
        if _same_file(fd, path):
            break
        os.close(fd)  # the holder before us deleted the file we locked: lock the new one
    os.ftruncate(fd, 0)  # a dead holder's record goes
    if not shared:
        record = {"pid": os.getpid(), "command": command_line(), "since": _now()}
        os.pwrite(fd, (json.dumps(record) + "\n").encode(), 0)
    return fd


def _release(path: Path, fd: int, shared: bool) -> None:
    try:
        if shared:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # the last holder deletes the file
            except BlockingIOError:
                return
        if _same_file(fd, path):
            path.unlink()
    finally:
        os.close(fd)


def _same_file(fd: int, path: Path) -> bool:
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return False
    own = os.fstat(fd)
    return (st.st_dev, st.st_ino) == (own.st_dev, own.st_ino)


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


# -- who holds a lock --------------------------------------------------------------------------------


def holders(path: Path) -> list[dict]:
    """The live holders of a lock file: [{pid, command, since?, shared}], from /proc/locks where
    there is one, else from the exclusive holder's record; [] when none is known."""
    record = _record(path)
    locks = _proc_locks(path)
    if locks is None:
        alive = record and _alive(record.get("pid"))
        return [{**record, "shared": False}] if alive else []
    return [
        {**(record if record.get("pid") == pid else {"pid": pid, "command": _cmdline(pid)}), "shared": shared}
        for pid, shared in locks
    ]


def writer(path: Path) -> dict | None:
    """The process holding `path` exclusively, found without locking (for `rawtool status`)."""
    if not Path(path).is_file():
        return None
    return next((h for h in holders(path) if not h["shared"]), None)


def describe(found: list[dict]) -> str:
    """'being written by pid 12 (`rawtool train S`)', or read, as the holders found."""
    if not found:
        return "in use by another process"
    verb = "read" if all(h["shared"] for h in found) else "written"
    who = ", ".join(f"pid {h['pid']}" + (f" (`{h['command']}`)" if h.get("command") else "") for h in found[:3])
    return f"being {verb} by {who}"


def _record(path: Path) -> dict:
    try:
        record = json.loads(Path(path).read_text() or "{}")
    except (OSError, ValueError):
        return {}
    return record if isinstance(record, dict) else {}


def _proc_locks(path: Path) -> list[tuple[int, bool]] | None:
    """(pid, shared) of each flock granted on the file (waiters left out), once each (a read of
    /proc/locks while locks come and go can list one twice); None without /proc/locks. Matched
    by inode number alone: overlay file systems show the device of the layer below."""
    try:
        inode = os.stat(path).st_ino
        lines = Path("/proc/locks").read_text().splitlines()
    except FileNotFoundError:
        return [] if Path("/proc/locks").exists() else None
    except OSError:
        return None
    found = []
    for line in lines:
        fields = line.split()
        if len(fields) >= 6 and fields[1] == "FLOCK" and fields[5].rsplit(":", 1)[-1] == str(inode):
            found.append((int(fields[4]), fields[3] == "READ"))
    return list(dict.fromkeys(found))


def _cmdline(pid: int) -> str | None:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip() or None
    except OSError:
        return None


def _alive(pid) -> bool:
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
