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


def dark_scene(scene: Path, full: bool, *synth_flags: str) -> None:
    """The dark preset with true poses through synth → ingest → poses → bounds, unless already
    there; reduced to 24 views of 160×120 unless `full` (Figs. 5 and 6)."""
    if (scene / "bounds" / "manifest.json").is_file():
        return
    size = [] if full else ["--views", "24", "--width", "160", "--height", "120"]
    rawtool("synth", str(scene), "--preset", "dark", "--true-poses", "--force", *synth_flags, *size)
    for stage in ("ingest", "poses", "bounds"):
        rawtool(stage, str(scene))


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
    for k, (name, (xs, ys)) in enumerate(curves.items()):
        ax.plot(xs, ys, marker=".", label=name, color=plt.cm.tab20(k % 20), ls="-" if k < 10 else "--")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    with atomic_path(Path(path)) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def render_heldout(scene, stage: str = "train") -> dict:
    """Held-out views of the run in SCENE/STAGE rendered and affine-aligned as `rawtool eval`
    does (per RGGB plane in raw, then §4.3 at the truth's exposure; the LDR baseline per sRGB
    plane): name → {"render", "truth", "noisy"} display sRGB H×W×3 float."""
    import numpy as np

    from nerf.views import render_image
    from rawtool.raw.align import align_raw, align_srgb, in_display_range, raw_to_display, truth_white
    from rawtool.scene import Scene
    from rawtool.stages.views import ground_truth, load_views, trained_run

    scene = Scene(scene)
    views = load_views(scene)
    run = trained_run(scene, views, stage)
    model = run.load_model().eval()
    out = {}
    for i in run.test:
        name = views.names[i]
        truth = ground_truth(scene, name)[..., :3]
        pattern = views.pattern
        raw_to_rgb = np.asarray(views.frames[i]["raw_to_rgb"], np.float32)
        white = truth_white(truth, raw_to_rgb, None)
        truth_srgb = raw_to_display(truth, raw_to_rgb, white, None)
        fit = in_display_range(truth, raw_to_rgb, white, None)
        ratio, shutter = views.exposure(i)
        raw = run.mode == "raw"
        pred = render_image(model, views.cameras, i, *((ratio, shutter) if raw else (None, None)))["rgb"]
        render = (
            raw_to_display(align_raw(pred, truth, None, fit), raw_to_rgb, white, None)
            if raw
            else align_srgb(pred, truth_srgb)
        )
        noisy = raw_to_display(align_raw(views.noisy(i), truth, pattern, fit), raw_to_rgb, white, pattern)
        out[name] = {"render": np.asarray(render), "truth": np.asarray(truth_srgb), "noisy": np.asarray(noisy)}
    return out


def panel_png(path, tiles: list) -> None:
    """Display images side by side (clipped to [0, 1]) as one 8-bit PNG."""
    import numpy as np

    from rawtool.io.images import write_png

    row = np.concatenate([np.clip(np.asarray(t, np.float32), 0, 1) for t in tiles], axis=1)
    write_png(path, (row * 255 + 0.5).astype(np.uint8))
