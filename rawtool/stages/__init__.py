"""One module per stage, each ending with its declaration `STAGE` (`rawtool.declare.Stage`).

`MODULES` names the command line's commands (in the order `rawtool --help` lists them) and the
module that declares each; a command's module is imported only when that command runs, so
`rawtool tonemap FILE.dng` loads the tonemap stage alone. `stages()` is the table of scene
folders in pipeline order (what `rawtool status` shows), built from the declarations.
"""

from __future__ import annotations

import importlib

MODULES = {
    "synth": "synth",
    "ingest": "ingest",
    "tonemap": "tonemap",
    "poses": "poses",
    "bounds": "bounds",
    "train": "train",
    "report": "report",
    "render": "render",
    "eval": "evaluate",
    "defocus": "defocus",
    "status": "status",
    "batch": "batch",
}
PIPELINE = ("synth", "ingest", "poses", "bounds", "train", "train_ldr", "tonemap", "render", "eval", "defocus")


def declaration(command: str):
    """The `Stage` declared for a command (importing its module)."""
    return importlib.import_module(f"rawtool.stages.{MODULES[command]}").STAGE


def stages() -> dict:
    """Scene folder name → its declaration, in pipeline order (`train_ldr`: the LDR baseline's
    folder, declared beside `train`)."""
    from rawtool.stages.train import LDR

    return {name: LDR if name == "train_ldr" else declaration(name) for name in PIPELINE}
