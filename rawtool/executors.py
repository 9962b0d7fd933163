"""Where `rawtool batch` runs its stages: a local process pool, or a Ray cluster.

The unit of work is a *task*: one stage of one scene (`run_stage`), run in a worker process
under the scene's lock, skipped when its folder is done and not stale, its output captured.
A scene's *chain* is its tasks in pipeline order; a task after a failed one does not run. A
scene folder on shared storage is the only data the tasks exchange: each returns an `Outcome`
(state, seconds, the one-line error, the captured log). Both executors yield
(scene index, stage index, outcome) as tasks finish.
"""

from __future__ import annotations

import contextlib
import fcntl
import io
import os
import sys
import time
import traceback
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from rawtool.errors import RawtoolError

# The scene's batch lock: two batches never run a stage of one scene at the same time. A
# per-stage lock in the StageWriter (the reliability issue) would make it finer.
LOCK = ".batch.lock"


@dataclass
class Outcome:
    """How a task ended: `done` (it ran), `skipped` (done and not stale), `failed` (with the
    one-line `error`) or `not run` (an earlier stage of the scene failed); `why` it ran
    (missing, or the reasons it was stale); `log` its stdout and stderr."""

    state: str
    seconds: float = 0.0
    error: str | None = None
    why: list = field(default_factory=list)
    log: str = ""


@dataclass(frozen=True)
class Chain:
    """A scene's tasks: its folder and (command, options) per stage, in order."""

    root: str
    stages: tuple


def stage_folder(command: str, options) -> str:
    """The scene folder a command writes (`train --mode ldr` writes `train_ldr`)."""
    from rawtool.stages.train import stage_name

    return stage_name(options.mode) if command == "train" else command


@contextlib.contextmanager
def scene_lock(root: Path):
    """Hold the scene's batch lock (flock: waits for another batch's task, and is released
    when its process ends, however it ends)."""
    with open(Path(root) / LOCK, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def use_threads(count: int) -> None:
    """Run this process's CPU work (torch, OpenMP, the C kernels) on `count` threads."""
    for name in ("OMP_NUM_THREADS", "RAWTOOL_THREADS"):
        os.environ[name] = str(count)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(count)


def run_stage(root: str, command: str, options, threads: int, previous: Outcome | None = None) -> Outcome:
    """One task: `rawtool COMMAND ROOT` with `options` on `threads` threads, unless the
    `previous` task of the scene failed or the stage is done and not stale."""
    from rawtool.scene import Scene
    from rawtool.stages import declaration

    if previous is not None and previous.state in ("failed", "not run"):
        return Outcome("not run")
    use_threads(threads)
    scene = Scene(root)
    log = io.StringIO()
    reasons, t0 = [], time.perf_counter()
    with scene_lock(scene.root):
        try:
            state, reasons = scene.state(stage_folder(command, options))
            if state == "done":
                return Outcome("skipped")
            with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
                declaration(command).call(scene.root, options)
            error = None
        except RawtoolError as e:
            error = e.message
        except Exception as e:  # a bug: its traceback goes to the log, its first line to the table
            traceback.print_exc(file=log)
            error = f"{type(e).__name__}: {e}".splitlines()[0]
    seconds = round(time.perf_counter() - t0, 3)
    return Outcome("failed" if error else "done", seconds, error, reasons or ["missing"], log.getvalue())


def crashed(e: BaseException) -> Outcome:
    """The outcome of a task whose worker process died (or that the executor lost)."""
    return Outcome("failed", error=f"worker lost: {type(e).__name__}: {e}".splitlines()[0])


def run_local(chains: list[Chain], jobs: int, threads: int) -> Iterator[tuple[int, int, Outcome]]:
    """The chains on a pool of `jobs` processes, `jobs` scenes at a time, each scene's tasks
    one after another (so that scenes finish early and in order); `threads` per task."""
    import multiprocessing
    from collections import deque
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    context = multiprocessing.get_context("spawn")  # no fork of a process with threads
    pool = ProcessPoolExecutor(jobs, mp_context=context)
    waiting, running = deque(range(len(chains))), {}

    def submit(i: int, k: int, previous: Outcome | None) -> None:
        nonlocal pool
        command, options = chains[i].stages[k]
        args = (run_stage, chains[i].root, command, options, threads, previous)
        try:
            running[pool.submit(*args)] = (i, k)
        except BrokenProcessPool:  # a worker died (a crash in native code): go on with a new pool
            pool.shutdown(wait=False)
            pool = ProcessPoolExecutor(jobs, mp_context=context)
            running[pool.submit(*args)] = (i, k)

    try:
        while waiting and len(running) < jobs:
            submit(waiting.popleft(), 0, None)
        while running:
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in finished:
                i, k = running.pop(future)
                try:
                    outcome = future.result()
                except BrokenProcessPool as e:
                    outcome = crashed(e)
                yield i, k, outcome
                if k + 1 < len(chains[i].stages):
                    submit(i, k + 1, outcome)
                elif waiting:
                    submit(waiting.popleft(), 0, None)
    finally:
        pool.shutdown(cancel_futures=True)


def gpus_for(options) -> float:
    """GPUs a task asks Ray for: one per process where a stage runs on `--device cuda`."""
    return getattr(options, "nproc", 1) if getattr(options, "device", None) == "cuda" else 0


def check_address(address: str) -> None:
    """A one-line error unless something listens at HOST:PORT (Ray itself would retry for minutes)."""
    import socket

    host, _, port = address.rpartition(":")
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except (OSError, ValueError) as e:
        raise RawtoolError(f"--ray-address {address}: no Ray cluster answers there ({e})") from None


def run_on_ray(chains: list[Chain], address: str | None, cpus: int) -> Iterator[tuple[int, int, Outcome]]:
    """The chains as Ray task graphs (each task depends on the scene's previous one) on the
    cluster at `address` (None: a local Ray for this batch; an initialised Ray is used as it
    is), asking `cpus` CPUs per task and `gpus_for` its options."""
    if address is None:  # the local Ray's servers on 127.0.0.1 only (read when ray is imported)
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    elif address != "auto":
        check_address(address)
    try:
        import ray
    except ImportError:
        raise RawtoolError("--executor ray: Ray is not installed; pip install 'rawtool[ray]'") from None
    owner = not ray.is_initialized()
    if owner:
        ray.init(address=address or "local", include_dashboard=False, logging_level="warning")
    try:
        task = ray.remote(run_stage)
        refs = {}
        for i, chain in enumerate(chains):
            previous = None
            for k, (command, options) in enumerate(chain.stages):
                resources = {"num_cpus": cpus, "num_gpus": gpus_for(options)}
                previous = task.options(name=f"{Path(chain.root).name}:{command}", **resources).remote(
                    chain.root, command, options, cpus, previous
                )
                refs[previous] = (i, k)
        pending = list(refs)
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                try:
                    outcome = ray.get(ready[0])
                except ray.exceptions.RayError as e:
                    outcome = crashed(e)
                yield *refs[ready[0]], outcome
        except BaseException:  # Ctrl-C: the cluster drops what this batch has not finished
            for ref in pending:
                ray.cancel(ref)
            raise
    finally:
        if owner:
            ray.shutdown()
