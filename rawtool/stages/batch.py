"""`rawtool batch`: stages over many scenes, on a local process pool or a Ray cluster.

Scenes are the folders given that hold `raw/` or `images/`, or else the sub-folders of a folder
given that do. Each scene's stages run in pipeline order as tasks (`rawtool.executors`): a
stage done and not stale is skipped, a stale one reruns, and a failing scene stops there
while the others go on. The stages' own options pass through as `--STAGE.OPTION`
(`--train.time-budget 300`, `--train.set samples_per_ray=16`), parsed and checked as
`rawtool STAGE --help` shows them. Each task's output is appended to `SCENE/batch.log`. The
result is a table, scene × stage (done with its seconds, skipped, failed, not run) with each
failure's one-line error; the exit status is the number of failed scenes (at most 100).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from rawtool.declare import Options, Stage, option
from rawtool.errors import RawtoolError
from rawtool.scene import Scene, utc_now
from rawtool.stages import PIPELINE

STAGES = ("ingest", "tonemap", "poses", "bounds", "train", "render", "eval", "defocus")
DEFAULT_STAGES = ("ingest", "poses", "bounds", "train", "render", "eval")
LOG = "batch.log"  # in each scene folder
MAX_EXIT = 100  # the exit status counts failed scenes up to this


def stage_list(values) -> tuple[str, ...]:
    """`--stages` values (comma-separated, repeatable) → the stages in pipeline order."""
    names = {n.strip() for v in values for n in v.split(",") if n.strip()}
    unknown = sorted(names - set(STAGES))
    if unknown:
        raise RawtoolError(f"--stages {unknown[0]}: not a stage batch runs; choose from {', '.join(STAGES)}")
    if not names:
        raise RawtoolError("--stages: name at least one stage")
    return tuple(sorted(names, key=PIPELINE.index))


@dataclass
class BatchOptions(Options):
    """Options of `rawtool batch`; `passed` holds each stage's options (`--STAGE.OPTION`)."""

    stages: tuple[str, ...] = option(
        DEFAULT_STAGES, "Stages to run, comma-separated; they run in pipeline order.", metavar="STAGE,..."
    )
    executor: str = option(
        "local", "local: a pool of processes on this machine; ray: tasks on a Ray cluster.", choices=("local", "ray")
    )
    jobs: int = option(1, "Scenes at a time on the local executor (one process each).", min=1)
    cpus: int | None = option(
        None,
        "CPU threads per task, and the CPUs it asks Ray for [default: local: this machine's CPUs / --jobs; ray: 1].",
        min=1,
    )
    ray_address: str | None = option(
        None, "The Ray cluster: auto (the one `ray start` made) or HOST:PORT [default: a local Ray for this batch]."
    )
    passed: dict = field(default_factory=dict)

    def __post_init__(self):
        from rawtool.stages import declaration

        super().__post_init__()
        self.stages = stage_list(self.stages)
        self.passed = {name: self.passed.get(name) or declaration(name).options() for name in self.stages}


def is_scene(path: Path) -> bool:
    scene = Scene(path)
    return scene.raw_dir.is_dir() or scene.images_dir.is_dir()


def find_scenes(paths) -> list[Path]:
    """The scene folders among `paths` and their sub-folders, each once, in the order given."""
    found = []
    for path in map(Path, paths):
        if not path.is_dir():
            raise RawtoolError(f"{path}: no such folder")
        inside = [path] if is_scene(path) else sorted(p for p in path.iterdir() if p.is_dir() and is_scene(p))
        if not inside:
            raise RawtoolError(f"{path}: no scene in it (a folder holding raw/ or images/)")
        found += [p for p in inside if p.resolve() not in {f.resolve() for f in found}]
    return found


def available_cpus() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def append_log(root: Path, command: str, outcome) -> None:
    """A ran task's captured output, after a header line, at the end of SCENE/batch.log."""
    if outcome.state in ("done", "failed"):
        with open(root / LOG, "a") as f:
            f.write(f"== {utc_now()} rawtool {command} {root}: {outcome.state} in {outcome.seconds:.1f} s\n")
            f.write(outcome.log)


def now_running(table: dict, stages) -> str:
    """The compact status: each unfinished scene's next stage, and how many failed."""
    busy = [f"{Path(root).name}:{stages[len(row)]}" for root, row in table.items() if len(row) < len(stages)]
    failed = sum(any(o["state"] == "failed" for o in row.values()) for row in table.values())
    return " ".join(busy) + (f" | {failed} failed" if failed else "")


def run(paths, opts: BatchOptions | None = None, progress: bool = True) -> dict:
    """Run stages over many scenes: SCENES_DIR (its sub-folders holding raw/ or images/) or SCENE
    folders. Skips what is done and not stale, goes on past a failing scene, ends with a table
    scene × stage; the exit status is the number of failed scenes. Any stage's option passes
    through as --STAGE.OPTION (--train.time-budget 300, --train.set samples_per_ray=16: see
    `rawtool STAGE --help`)."""
    import time

    from tqdm import tqdm

    from rawtool.executors import Chain, run_local, run_on_ray

    opts = opts or BatchOptions()
    roots = find_scenes(paths)
    chains = [Chain(str(r), tuple((c, opts.passed[c]) for c in opts.stages)) for r in roots]
    if opts.executor == "ray":
        results = run_on_ray(chains, opts.ray_address, opts.cpus or 1)
    else:
        results = run_local(chains, opts.jobs, opts.cpus or max(1, available_cpus() // opts.jobs))
    table = {str(r): {} for r in roots}
    t0 = time.perf_counter()
    total = len(chains) * len(opts.stages)
    with tqdm(total=total, desc="batch", unit="task", disable=None if progress else True, leave=False) as bar:
        for i, k, outcome in results:
            command = opts.stages[k]
            append_log(roots[i], command, outcome)
            table[str(roots[i])][command] = {
                "state": outcome.state,
                "seconds": outcome.seconds,
                "error": outcome.error,
                "why": outcome.why,
            }
            bar.set_postfix_str(now_running(table, opts.stages), refresh=False)
            bar.update()
    scenes = {root: {s: row[s] for s in opts.stages} for root, row in table.items()}
    return {
        "executor": opts.executor,
        "stages": list(opts.stages),
        "scenes": scenes,
        "failed": [root for root, row in scenes.items() if any(o["state"] == "failed" for o in row.values())],
        "wall_s": round(time.perf_counter() - t0, 2),
    }


def cell(outcome: dict) -> str:
    if outcome["state"] == "done":
        return f"done {outcome['seconds']:.1f}s"
    return "-" if outcome["state"] == "not run" else outcome["state"]


def describe(result: dict) -> None:
    """The table: one row per scene, one column per stage, then the failure's one-line error."""
    stages, scenes = result["stages"], result["scenes"]
    names = {root: Path(root).name for root in scenes}
    if len(set(names.values())) < len(names):
        names = {root: root for root in scenes}
    width = max(len("scene"), *map(len, names.values()))
    cells = {root: [cell(row[s]) for s in stages] for root, row in scenes.items()}
    widths = [max(len(s), *(len(c[j]) for c in cells.values())) for j, s in enumerate(stages)]
    print("  ".join([f"{'scene':<{width}}", *(f"{s:<{w}}" for s, w in zip(stages, widths)), "error"]))
    for root, row in scenes.items():
        error = next((f"{s}: {row[s]['error']}" for s in stages if row[s]["state"] == "failed"), "")
        line = "  ".join([f"{names[root]:<{width}}", *(f"{c:<{w}}" for c, w in zip(cells[root], widths)), error])
        print(line.rstrip())
    n, failed = len(scenes), len(result["failed"])
    print(f"{n} scene(s): {n - failed} succeeded, {failed} failed in {result['wall_s']:.1f} s; logs in SCENE/{LOG}")


STAGE = Stage(
    "batch",
    "stages over many scenes, on a local process pool or a Ray cluster",
    BatchOptions,
    run,
    argument="scenes",
    describe=describe,
    many=True,
    passes=STAGES,
    exit_code=lambda result: min(len(result["failed"]), MAX_EXIT),
)
