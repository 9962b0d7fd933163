"""Supplement §3.3: RawNeRF's loss against the alternatives the paper tried, on one dark
synthetic scene, each trained the same fixed number of steps: results/losses/.

    python pipelines/paper/losses.py [--full] [--steps N] [--scene DIR]

Rows: the (ε, p) sweep of eq. 18's weight (sg(ŷ) + ε)^-p (a cross through the paper's
ε = 1e-3, p = 1; --full: the whole 3 × 3 grid), reweighted L1, the negative log-likelihood
of the noise model (shot/read from the DNG NoiseProfile), plain L2 and L1, the log tone
curve before L2 and the unclipped sRGB curve before L2. Per row: held-out PSNR (affine-aligned
sRGB against the clean truth) at the end and at its best, training seconds, NaN-skipped
steps, and whether it diverged (no finite held-out figure, or the end more than 3 dB below
the run's best, or over 10 % of the steps skipped). The paper reports only words: reweighted
L2 at ε = 1e-3, p = 1 best; reweighted L1 and the NLL worse; plain L2/L1 diverging early in
very noisy scenes; the unclipped sRGB curve giving colour artefacts in dark regions; the
log curve before L2 diverging.
"""

import argparse
import json
import math
import shutil
import sys
import time
from pathlib import Path

from pipelines.paper.common import machine, plot_curves, rawtool, read_metrics, results_dir, write_table

# The paper's finding for each loss (§3.3; it gives no numbers).
PAPER = {
    "reweighted_l2": "best qualitative results at ε = 1e-3, p = 1",
    "reweighted_l1": "worse than reweighted L2",
    "nll": "worse than reweighted L2",
    "l2": "diverged early in training (very noisy scenes)",
    "l1": "diverged early in training (very noisy scenes)",
    "log_l2": "training diverged",
    "srgb_l2": "many colour artefacts in dark regions",
}
EPSILONS, POWERS = (1e-4, 1e-3, 1e-2), (0.5, 1.0, 2.0)


def variants(full: bool) -> list[tuple[str, dict]]:
    """(label, train options) per row."""
    grid = (
        [(e, p) for e in EPSILONS for p in POWERS]
        if full
        else [(e, 1.0) for e in EPSILONS]
        + [
            (1e-3, 0.5),
            (1e-3, 2.0),
        ]
    )
    rows = [(f"reweighted_l2 ε={e:g} p={p:g}", {"loss": "reweighted_l2", "epsilon": e, "power": p}) for e, p in grid]
    rows += [(name, {"loss": name}) for name in ("reweighted_l1", "nll", "l2", "l1", "log_l2", "srgb_l2")]
    return rows


def make_scene(scene: Path, full: bool) -> None:
    """The dark preset (ISO 3200, two shutters, hot pixels, the miscalibration) with true poses;
    smaller here than --full's (the preset's 32 views of 240×180)."""
    size = [] if full else ["--views", "16", "--width", "120", "--height", "90"]
    rawtool("synth", str(scene), "--preset", "dark", "--true-poses", "--force", *size)
    for stage in ("ingest", "poses", "bounds"):
        rawtool(stage, str(scene))


def diverged(final, best, skipped, steps) -> bool:
    return final is None or not math.isfinite(final) or final < best - 3.0 or skipped > 0.1 * steps


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--full", action="store_true", help="the paper-scale run: full dark preset, 3×3 grid, 3000 steps")
    ap.add_argument("--steps", type=int, default=None, help="steps per run [400; --full 3000]")
    ap.add_argument("--scene", type=Path, default=None, help="scene folder [results/losses/scene]")
    ap.add_argument("--only", nargs="*", default=None, help="run only these labels' first words (e.g. nll l2)")
    args = ap.parse_args(argv)
    steps = args.steps or (3000 if args.full else 400)
    out = results_dir("losses")
    scene = args.scene or out / "scene"
    if not (scene / "bounds" / "manifest.json").is_file():
        make_scene(scene, args.full)
    runs = out / "runs"
    rows, curves = [], {}
    todo = [(label, o) for label, o in variants(args.full) if not args.only or label.split()[0] in args.only]
    noisy = None
    for label, o in todo:
        flags = [x for k, v in o.items() for x in (f"--{k}", str(v))]
        t0 = time.perf_counter()
        rawtool("train", str(scene), "--steps", str(steps), "--time-budget", "0", "--eval-every", "5", *flags)
        wall = time.perf_counter() - t0
        keep = runs / label.replace(" ", "_").replace("=", "")
        shutil.rmtree(keep, ignore_errors=True)
        keep.mkdir(parents=True)
        for name in ("metrics.csv", "manifest.json"):
            shutil.copy2(scene / "train" / name, keep / name)
        m = json.loads((scene / "train" / "manifest.json").read_text())
        f = m["figures"]
        noisy = f.get("noisy_input_psnr")
        metrics = read_metrics(keep / "metrics.csv")
        held = [(r["wall_s"], r["heldout_psnr"]) for r in metrics if r["heldout_psnr"] is not None]
        finite = [p for _, p in held if math.isfinite(p)]
        final = f.get("heldout_psnr")
        best = max(finite) if finite else None
        curves[label] = ([t for t, _ in held], [p for _, p in held])
        bad = diverged(final, best or -math.inf, f["skipped_steps"], f["steps"])
        rows.append(
            [
                label,
                final,
                best,
                f["train_seconds"],
                round(wall, 1),
                f["skipped_steps"],
                "yes" if bad else "no",
                PAPER[o["loss"]],
            ]
        )
        print(f"  {label}: {final:.2f} dB after {f['steps']} steps, {f['skipped_steps']} skipped", flush=True)
    header = [
        "loss",
        "held-out PSNR (dB)",
        "best (dB)",
        "train s",
        "stage s",
        "NaN-skipped steps",
        "diverged",
        "paper (§3.3)",
    ]
    note = (
        f"{steps} steps each (`--time-budget 0`), dark preset "
        f"{'32 views 240×180' if args.full else '16 views 120×90'} with true poses; noisy input "
        f"{noisy:.2f} dB. Held-out PSNR: affine-aligned sRGB against the clean truth (train's figure). "
        f"Measured {machine()}."
    )
    text = write_table(out, "losses", header, rows, note)
    plot_curves(out / "losses.png", curves, f"§3.3 losses, dark preset, {steps} steps")
    print(text)
    print(f"wrote {out}/losses.csv, losses.md, losses.png, runs/*/metrics.csv")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
