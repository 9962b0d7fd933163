"""`rawtool status`: each stage of a scene, done / stale / missing (reads only; never blocks)."""

from __future__ import annotations

from dataclasses import dataclass

from rawtool.declare import Options, Stage, fmt
from rawtool.errors import RawtoolError
from rawtool.scene import Scene, stage_table


@dataclass
class StatusOptions(Options):
    """`rawtool status` has no options."""


def run(scene: Scene, opts: StatusOptions | None = None) -> dict:
    """Show each stage of SCENE: done / stale / missing, with time and key figures."""
    if not scene.root.is_dir():
        raise RawtoolError(f"{scene.root}: no such scene folder")
    return {"scene": str(scene.root), "stages": scene.status()}


def describe(result: dict) -> None:
    """One line per stage (its state, finish time, seconds and first figures), then its reasons."""
    table = stage_table()
    for name, s in result["stages"].items():
        m = s["manifest"]
        line = f"{name:<8} {s['state']:<8}"
        if m:
            figures = ", ".join(f"{k}={fmt(v)}" for k, v in list(m["figures"].items())[:5])
            line += f" {m['finished']}  {m['timings'].get('total_s', 0):7.1f} s  {figures}"
        elif name != "synth":
            line += f" run `{table[name].command_for(result['scene'])}`"
        print(line.rstrip())
        for r in s["reasons"]:
            print(f"{'':17}{r}")


STAGE = Stage(
    "status",
    "each stage of the scene: done / stale / missing",
    StatusOptions,
    run,
    progress=False,
    describe=describe,
)
