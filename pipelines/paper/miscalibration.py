"""Supplement §4.4 / Fig. 3: shutter-speed miscalibration, measured from raw data (eq. 28)
and learned by RawNeRF's per-shutter gains: results/miscalibration/.

    python pipelines/paper/miscalibration.py [--full] [--steps N]

Part 1 (a tripod sweep, no training): one view of the synthetic forward scene written as real
DNGs at 7 shutter speeds 1/30 … 1/2000 s (3 frames each, ISO 400), with a planted per-channel
gain that decays log-linearly in shutter time from 1 at the longest to (0.89, 0.93, 0.75) at
the fastest. Eq. 28 per Bayer position (R, G1, G2, B) from the DNGs' pixels, at the true
black level 528 and at 528 ± 2, ± 4 (Fig. 3's "surrounding values"): plot and table.
Part 2 (training): the dark preset at three shutters (1/30, 1/60, 1/120 s; the two fast
ones carry the planted (0.89, 0.93, 0.75), as `synth` plants it), true poses, RawNeRF trained
at ε = 1e-3 and 1e-2 with each frame weighted by its precision (the default), and at ε = 1e-3
with every frame weighted alike (`--set exposure_weighting=False`); its learned per-channel gains
against the planted ones, per shutter.
"""

import argparse
import json
import sys
import time
from fractions import Fraction
from pathlib import Path

import numpy as np

from pipelines.paper.common import machine, rawtool, results_dir, write_table

PLANTED = np.array([0.89, 0.93, 0.75])
SWEEP = (1 / 30, 1 / 60, 1 / 125, 1 / 250, 1 / 500, 1 / 1000, 1 / 2000)
FRAMES = 3
OFFSETS = (-4, -2, 0, 2, 4)
TRAIN_SHUTTERS = ("1/30", "1/60", "1/120")
# (ε, frames weighted by their precision), and each run's column label.
RUNS = {(1e-3, True): "ε=0.001", (1e-2, True): "ε=0.01", (1e-3, False): "ε=0.001 unweighted"}


def planted_gain(t: float, times=SWEEP) -> np.ndarray:
    """1 at the longest shutter, PLANTED at the fastest, log-linear in t between."""
    f = np.log(max(times) / t) / np.log(max(times) / min(times))
    return np.exp(f * np.log(PLANTED))


def write_sweep(folder: Path, width: int, height: int) -> list[tuple[Path, float]]:
    """The tripod sweep's DNGs (the synth scene's sensor and numerics); (path, shutter) each."""
    from rawtool.io.dng import write_dng
    from rawtool.stages.synth import COLOR_MATRIX_A, COLOR_MATRIX_D65, Preset, make_sensor
    from rawtool.synth.cameras import forward_facing_cameras
    from rawtool.synth.render import render_view
    from rawtool.synth.unprocess import camera_to_dn, linear_to_camera
    from rawtool.synth.world import make_world

    cfg = Preset(iso=400, width=width, height=height)
    sensor = make_sensor(cfg)
    linear, _ = render_view(make_world("forward"), forward_facing_cameras(1, width, height)[0])
    rng = np.random.default_rng(0)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for t in SWEEP:
        clean = linear_to_camera(linear, sensor, 0.8 * t / max(SWEEP))
        for k in range(FRAMES):
            _, dn = camera_to_dn(clean, sensor, planted_gain(t).astype(np.float32), rng)
            path = folder / f"t{round(1 / t):05d}_{k}.dng"
            write_dng(
                path,
                dn,
                cfa_pattern=sensor.pattern,
                black_level=sensor.black,
                white_level=cfg.white_level,
                as_shot_neutral=sensor.neutral,
                color_matrix1=COLOR_MATRIX_A,
                color_matrix2=COLOR_MATRIX_D65,
                exposure_time=t,
                iso=cfg.iso,
                noise_profile=[sensor.shot, sensor.read] * 3,
            )
            out.append((path, t))
    return out


def eq28_from_dngs(files) -> dict:
    """offset → (times, names, eq. 28 ratios (N, 4)) from the DNGs' own pixels and tags."""
    from rawtool.io.dng import read_metadata, read_pixels
    from rawtool.raw.calibration import bayer_means, brightness_ratio, position_names

    metas = [read_metadata(p) for p, _ in files]
    pixels = [read_pixels(p, m) for (p, _), m in zip(files, metas)]
    times = np.array([m.exposure_time for m in metas])
    black = float(np.asarray(metas[0].black_level).mean())
    names = position_names(metas[0].cfa_pattern)
    return {
        k: (times, names, brightness_ratio(np.stack([bayer_means(px, black + k) for px in pixels]), times))
        for k in OFFSETS
    }


def plot_eq28(path: Path, measured: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rawtool.scene import atomic_path

    fig, axes = plt.subplots(1, len(OFFSETS), figsize=(3 * len(OFFSETS), 3.2), dpi=100, sharey=True)
    colours = {"R": "tab:red", "G1": "tab:green", "G2": "olive", "B": "tab:blue"}
    for ax, k in zip(axes, OFFSETS):
        times, names, ratio = measured[k]
        order = np.argsort(times)
        for c, name in enumerate(names):
            ax.semilogx(1 / times[order], ratio[order, c], ".-", color=colours[name], label=name)
        ax.axhline(1, color="grey", lw=0.5)
        ax.set_title(f"black {528 + k}" + (" (true)" if k == 0 else ""))
        ax.set_xlabel("1 / shutter (s⁻¹)")
    axes[0].set_ylabel("eq. 28")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def learned_gains(scene: Path) -> tuple[list, np.ndarray]:
    """(shutter speeds, (n_shutters, 3) learned gains) of the scene's RawNeRF run."""
    from nerf import trainer

    state, _, _ = trainer.latest_checkpoint(scene / "train")
    model = state["model"]
    gains = (1 + model["exposure.offset"] * model["exposure.learned"]).numpy()
    speeds = json.loads((scene / "ingest" / "manifest.json").read_text())["figures"]["shutter_speeds"]
    return speeds, gains


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--full", action="store_true", help="paper scale: 12 MP sweep, the dark preset's full size")
    ap.add_argument("--steps", type=int, default=None, help="training steps per run [800; --full 20000]")
    ap.add_argument("--sweep-only", action="store_true", help="part 1 only (the eq. 28 sweep, seconds; no training)")
    args = ap.parse_args(argv)
    out = results_dir("miscalibration")
    t0 = time.perf_counter()
    w, h = (4032, 3024) if args.full else (240, 180)
    measured = eq28_from_dngs(write_sweep(out / "sweep", w, h))
    plot_eq28(out / "eq28.png", measured)
    times, names, ratio = measured[0]
    rows = []
    for t in SWEEP:
        sel = np.isclose(times, t)
        est = ratio[sel].mean(0)
        g = planted_gain(t)
        want = np.array([g[0], g[1], g[1], g[2]])
        rows.append(
            [f"1/{round(1 / t)}"]
            + [f"{e:.4f} ({p:.4f})" for e, p in zip(est, want)]
            + [f"{np.abs(est - want).max():.4f}"]
        )
    part1 = write_table(
        out,
        "eq28",
        ["shutter"] + [f"{n}: eq. 28 (planted)" for n in names] + ["max abs error"],
        rows,
        f"Eq. 28 from the DNGs at the true black level 528, {FRAMES} frames per shutter averaged, "
        f"{w}×{h}, ISO 400. The paper's Fig. 3 (iPhone X) shows the same shape: 1 at the longest shutter, "
        "decaying at different rates per channel; ±k DN of black bends the curves further (eq28.png).",
    )
    print(part1)
    sweep_s = time.perf_counter() - t0
    if args.sweep_only:
        return 0

    steps = args.steps or (20000 if args.full else 800)
    scene = out / "scene"
    if not (scene / "bounds" / "manifest.json").is_file():
        size = [] if args.full else ["--views", "24", "--width", "120", "--height", "90"]
        shutters = [x for s in TRAIN_SHUTTERS for x in ("--shutter", repr(float(Fraction(s))))]
        rawtool("synth", str(scene), "--preset", "dark", "--true-poses", "--force", *shutters, *size)
        for stage in ("ingest", "poses", "bounds"):
            rawtool(stage, str(scene))
    learned = {}
    for eps, weighted in RUNS:
        weighting = ["--set", f"exposure_weighting={weighted}"]
        rawtool("train", str(scene), "--steps", str(steps), "--time-budget", "0", "--epsilon", str(eps), *weighting)
        speeds, learned[eps, weighted] = learned_gains(scene)
    rows = []
    t_ref = max(speeds)
    for s, t in enumerate(speeds):
        planted = np.ones(3) if t == t_ref else PLANTED
        for c, name in enumerate("RGB"):
            row = [f"1/{round(1 / t)}", name, float(planted[c])]
            for run in RUNS:
                row += [f"{learned[run][s, c]:.4f}", f"{100 * (learned[run][s, c] / planted[c] - 1):+.2f} %"]
            rows.append(row)
    header = ["shutter", "channel", "planted"]
    for label in RUNS.values():
        header += [f"learned {label}", f"error {label}"]
    part2 = write_table(
        out,
        "learned_gains",
        header,
        rows,
        f"Dark preset, {'32 views 240×180' if args.full else '24 views 120×90'}, shutters "
        f"{', '.join(TRAIN_SHUTTERS)} (the longest is the reference: its gain is fixed at 1), {steps} steps per run, "
        f"true poses. Sweep {sweep_s:.0f} s, total {time.perf_counter() - t0:.0f} s. Measured {machine()}.",
    )
    print(part2)
    print(f"wrote {out}/eq28.csv|md|png, learned_gains.csv|md")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
