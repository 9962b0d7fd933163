"""`rawtool report`: error against run time from `train/metrics.csv` (or `train_ldr/`), as a plot and a table."""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass

from rawtool.declare import Options, Stage, option
from rawtool.errors import RawtoolError
from rawtool.scene import Scene, atomic_path
from rawtool.stages.train import MODES, TrainOutput, stage_name


@dataclass
class ReportOptions(Options):
    """Options of `rawtool report`."""

    mode: str = option("raw", "raw: the RawNeRF run (train/); ldr: the LDR baseline (train_ldr/).", choices=MODES)


def read_metrics(scene: Scene, stage: str = "train") -> list[dict]:
    """The rows of the stage's metrics.csv as floats (empty cells → nan)."""
    scene.require(stage)
    path = scene.artifact(stage, "metrics")
    if not path.is_file():
        raise RawtoolError(f"{path}: missing; rerun `rawtool train {scene.root}`")
    with open(path) as f:
        return [{k: float(v) if v not in ("", None) else math.nan for k, v in row.items()} for row in csv.DictReader(f)]


def table(rows: list[dict], lines: int = 10) -> str:
    """A short text table: about `lines` rows evenly spaced in time, the held-out rows included."""
    held = [r for r in rows if not math.isnan(r.get("heldout_psnr", math.nan))]
    step = max(1, len(rows) // lines)
    chosen = sorted({id(r): r for r in rows[::step] + held + rows[-1:]}.values(), key=lambda r: r["step"])
    out = [f"{'step':>7} {'seconds':>8} {'loss':>10} {'train dB':>9} {'held-out dB':>12}"]
    for r in chosen:
        h = r.get("heldout_psnr", math.nan)
        out.append(
            f"{r['step']:7.0f} {r['wall_s']:8.1f} {r['loss']:10.4g} {r['train_psnr']:9.2f} "
            f"{'' if math.isnan(h) else f'{h:.2f}':>12}"
        )
    return "\n".join(out)


def plot(scene: Scene, rows: list[dict], stage: str = "train") -> str:
    """Write the stage's report.png: PSNR (train batch and held-out) against training seconds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = scene.require(stage)
    record = TrainOutput.read(scene, stage)
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    t = [r["wall_s"] for r in rows]
    ax.plot(t, [r["train_psnr"] for r in rows], lw=1, alpha=0.6, label="train batch (vs noisy targets)")
    held = [(r["wall_s"], r["heldout_psnr"]) for r in rows if not math.isnan(r.get("heldout_psnr", math.nan))]
    if held:
        ax.plot(*zip(*held), "o-", lw=2, label=f"held-out, aligned sRGB (vs {record.heldout_reference})")
    noisy = m["figures"].get("noisy_input_psnr")
    if noisy:
        ax.axhline(noisy, color="grey", ls="--", label=f"noisy input {noisy:.1f} dB")
    ax.set_xlabel("training time (s)")
    ax.set_ylabel("PSNR (dB)")
    ax.set_title(f"{scene.root.name}: error against run time ({record.mode}, {m['config']['device']})")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out = scene.artifact(stage, "report")
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return str(out)


def run(scene: Scene, opts: ReportOptions | None = None) -> dict:
    """Plot error against run time of SCENE's training (train/report.png) and print a table."""
    stage = stage_name((opts or ReportOptions()).mode)
    rows = read_metrics(scene, stage)
    if not rows:
        raise RawtoolError(f"{scene.artifact(stage, 'metrics')}: no rows yet")
    return {"plot": plot(scene, rows, stage), "table": table(rows), "rows": rows}


def describe(result: dict) -> None:
    print(result["table"])
    print(f"plot: {result['plot']}")


STAGE = Stage(
    "report",
    "error against run time of a training run (plot and table)",
    ReportOptions,
    run,
    progress=False,
    describe=describe,
)
