"""What every `make` target of the paper's results shares: the results folder, tables written
as CSV and Markdown (atomically) and printed with the paper's figures beside ours, plots."""

import csv
import io
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

from rawtool.scene import atomic_path

ROOT = Path(__file__).resolve().parents[2]
RESULTS = Path(os.environ.get("RESULTS", ROOT / "results"))


def results_dir(name: str) -> Path:
    """results/NAME/ (RESULTS=DIR moves the parent), created."""
    out = RESULTS / name
    out.mkdir(parents=True, exist_ok=True)
    return out


def cell(value) -> str:
    """A table cell: floats to 2 decimals, None as an em dash."""
    if value is None:
        return "—"
    if isinstance(value, float):
        return f"{value:.2f}"
    return str(value)


def markdown(header: list, rows: list) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def write_text(path: Path, text: str) -> None:
    with atomic_path(Path(path)) as tmp:
        Path(tmp).write_text(text)


def write_table(out: Path, name: str, header: list, rows: list, note: str = "") -> str:
    """out/NAME.csv and out/NAME.md (the table, then `note`); returns the Markdown."""
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(header)
    writer.writerows([["" if v is None else v for v in row] for row in rows])
    write_text(out / f"{name}.csv", buf.getvalue())
    text = markdown(header, rows) + (f"\n{note}\n" if note else "")
    write_text(out / f"{name}.md", text)
    return text


def machine() -> str:
    """Date, machine and load, for the tables' notes."""
    load = os.getloadavg()
    cpu = platform.processor() or platform.machine()
    return (
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {os.cpu_count()} CPUs ({cpu}), "
        f"load {load[0]:.1f}/{load[1]:.1f}/{load[2]:.1f}"
    )


def rawtool(*args: str) -> None:
    """Run `python -m rawtool ARGS --quiet` (the worktree's rawtool, whatever is installed); a
    `train` gets the environment's TRAIN_ARGS too (e.g. "--device cuda")."""
    if args[0] == "train":
        args = (*args, *os.environ.get("TRAIN_ARGS", "").split())
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    subprocess.run([sys.executable, "-m", "rawtool", *args, "--quiet"], check=True, env=env, cwd=ROOT)


def read_metrics(path: Path) -> list[dict]:
    """A training run's metrics.csv as dicts of floats (empty cells: None)."""
    with open(path) as fh:
        return [{k: (float(v) if v not in ("", None) else None) for k, v in row.items()} for row in csv.DictReader(fh)]


def plot_curves(path: Path, curves: dict, title: str, ylabel: str = "held-out PSNR (dB)", xlabel="training s"):
    """One line per name → (xs, ys), written atomically as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=100)
    for name, (xs, ys) in curves.items():
        ax.plot(xs, ys, marker=".", label=name)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    with atomic_path(Path(path)) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
