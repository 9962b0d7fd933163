"""Supplement Table 2 (§5.3): the simulated shutter-speed sweep on a Lego-like synthetic
object, noisy input vs LDR NeRF vs RawNeRF: results/table2/.

    python pipelines/paper/table2.py [--full] [--rig forward|hemisphere] [--shutters inf 1/30 1/240] [--steps N]

The scene is the world of `rawtool synth --preset object` (a cluster of objects on black).
With `--rig hemisphere` it is that command's scene itself (views on the upper hemisphere,
--no-noise; its clean linear EXRs in camera RGB and its foreground masks are the data); with
`--rig forward` (the default: 2000 steps of the NDC space fit this CPU's time; the contracted
space trains, but slower) the same world is rendered here by synth's functions from
forward-facing cameras (NDC space).
As §5.3, there is no mosaic, demosaic or quantisation: at shutter t each view is x·L·t plus
Gaussian shot + read noise of a real sensor model at ISO 3200 (`rawtool.raw.noise`:
variance shot·s + read at signal s), in float, unclipped. The light level L is set once so
that the noisy input at 1/7 s scores the paper's 20.16 dB; the other shutters follow from
the noise model alone. "∞" is the clean data. Per shutter two models are trained alike from
the same views and steps (nerf.trainer, true cameras): RawNeRF on the linear data
(reweighted L2, ε = 1e-3) and LDR NeRF on it postprocessed to clipped sRGB (plain L2).
Scores on held-out views, in sRGB at the truth's exposure (97th percentile of a training
view's truth), not affine-aligned: PSNR unmasked (the supplement's Table 2) and over the
foreground mask (the main text's), SSIM.
"""

import argparse
import json
import math
import sys
import time
from fractions import Fraction
from pathlib import Path

import numpy as np

from pipelines.paper.common import machine, plot_curves, rawtool, read_metrics, results_dir, write_table

# The supplement's Table 2 (unmasked sRGB PSNR, dB), by shutter ("inf" = ∞).
SHUTTERS = ("inf", "1/7", "1/15", "1/30", "1/60", "1/120", "1/240")
PAPER = {
    "noisy input": (None, 20.16, 16.90, 13.81, 10.83, 8.06, 5.95),
    "LDR NeRF": (38.06, 24.66, 21.39, 18.27, 15.31, 12.47, 10.13),
    "RawNeRF": (36.85, 36.82, 36.65, 36.27, 35.62, 34.33, 32.37),
}
ISO = 3200
CALIBRATION_PSNR = 20.16  # the paper's noisy input at 1/7 s
HOLDOUT_EVERY = 7


def shutter_seconds(label: str) -> float:
    return math.inf if label == "inf" else float(Fraction(label))


def srgb(linear_cam, raw_to_rgb, white):
    """Camera RGB → clipped display sRGB at the exposure `white` (§4.3 steps 6-9)."""
    from rawtool.raw.tonemap import tonemap

    image, _ = tonemap(np.asarray(linear_cam, np.float32) @ raw_to_rgb.T.astype(np.float32), exposure=white)
    return np.asarray(image, np.float32)


def noisy_view(clean, gain: float, shot: float, read: float, seed: int):
    """One view at exposure `gain` (= L·t): x·gain + N(0, shot·x·gain + read), float, unclipped."""
    from rawtool.raw.noise import add_noise

    return add_noise(clean * gain, shot, read, np.random.default_rng(seed))


def light_level(clean, raw_to_rgb, white, shot, read, target_db=CALIBRATION_PSNR, t=1 / 7) -> float:
    """L such that the noisy views at shutter t score `target_db` (unmasked sRGB PSNR, bisection in log L)."""
    from rawtool.raw.align import psnr

    truth = [srgb(c, raw_to_rgb, white) for c in clean]

    def score(level):
        g = level * t
        return np.mean(
            [
                psnr(srgb(noisy_view(c, g, shot, read, k) / g, raw_to_rgb, white), s)
                for k, (c, s) in enumerate(zip(clean, truth))
            ]
        )

    lo, hi = -8.0, 8.0
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if score(math.exp(mid)) < target_db else (lo, mid)
    return math.exp(0.5 * (lo + hi))


def make_scene(scene: Path, full: bool) -> None:
    size = (
        ["--views", "160", "--width", "400", "--height", "400"]
        if full
        else ["--views", "28", "--width", "64", "--height", "64"]
    )
    rawtool("synth", str(scene), "--preset", "object", "--no-noise", "--optics-blur", "0", "--force", *size)


def forward_views(n: int, size: int):
    """The object scene's world seen by forward-facing cameras instead of the hemisphere (the
    NDC space, which trains well on a CPU): rendered here with synth's functions, as `load`
    returns a synth scene (clean camera RGB at the preset's brightness, coverage masks)."""
    from rawtool.cameras import Cameras
    from rawtool.stages.synth import PRESETS, foreground_mask, make_sensor
    from rawtool.synth.cameras import forward_facing_cameras
    from rawtool.synth.render import render_view
    from rawtool.synth.unprocess import linear_to_camera
    from rawtool.synth.world import make_world

    cfg = PRESETS["object"]
    sensor = make_sensor(cfg)
    world = make_world("object")
    clean, masks, depths, records = [], [], [], []
    for i, cam in enumerate(forward_facing_cameras(n, size, size)):
        rgb, depth, coverage = render_view(world, cam, coverage=True)
        clean.append(linear_to_camera(rgb, sensor, cfg.brightness))
        masks.append(foreground_mask(coverage)[..., 0] > 0)
        depths.append(depth[np.isfinite(depth)])
        records.append({"name": f"view_{i:03d}", "camera": cam.to_json()})
    seen = np.concatenate(depths)
    bounds = ("forward", 0.9 * float(seen.min()), 1.1 * float(seen.max()))
    cams = Cameras.from_synth_views(records).to_nerf()
    names = [r["name"] for r in records]
    return names, cams, np.stack(clean), np.stack(masks), np.asarray(sensor.raw_to_rgb, np.float64), bounds


def load(scene: Path):
    """Cameras (nerf), clean views (N, H, W, 3 camera RGB), masks (N, H, W bool), raw→sRGB."""
    from rawtool.cameras import Cameras
    from rawtool.io.images import read_exr, read_image

    doc = json.loads((scene / "synth" / "gt" / "cameras.json").read_text())
    names = [v["name"] for v in doc["views"]]
    cams = Cameras.from_synth_views(doc["views"]).to_nerf()
    clean = np.stack([read_exr(scene / "synth" / "gt" / "linear" / f"{n}.exr")[0][..., :3] for n in names])
    masks = np.stack([read_image(scene / "synth" / "gt" / "mask" / f"{n}.png")[..., 0] > 0.5 for n in names])
    return names, cams, clean.astype(np.float32), masks, np.asarray(doc["raw_to_rgb"], np.float64)


def scores(pred_srgb, truth_srgb, masks) -> dict:
    from rawtool.raw.align import psnr, ssim

    keys = ("psnr", "psnr_masked", "ssim", "ssim_masked")
    out = {k: [] for k in keys}
    for p, t, m in zip(pred_srgb, truth_srgb, masks):
        out["psnr"].append(psnr(p, t))
        out["psnr_masked"].append(psnr(p, t, m))
        out["ssim"].append(ssim(p, t))
        out["ssim_masked"].append(ssim(p, t, m))
    return {k: float(np.mean(v)) for k, v in out.items()}


def train_one(
    method, targets, cams, train_idx, test_idx, truth_srgb, masks, raw_to_rgb, white, gain, steps, out_dir, bounds, snr
):
    """Train one model; returns (held-out sRGB renders, its metrics rows). `bounds`: ("forward"
    or "360", near, far); `snr` the raw data's signal to noise (None: clean), which sizes the
    field and averages the iterates as `rawtool train` does (`trainer.for_data`)."""
    import torch

    from nerf import trainer
    from nerf.config import TrainConfig
    from nerf.rays import Cameras
    from nerf.views import render_view
    from rawtool.raw.align import psnr
    from rawtool.stages.train import training_space

    sel = torch.tensor(train_idx)
    train_cams = Cameras(cams.c2w[sel], cams.intrinsics[sel], cams.distortion[sel], cams.width, cams.height)
    space = training_space(train_cams, *bounds)  # as `rawtool train` builds it
    raw = method == "RawNeRF"
    data = trainer.TrainData(cameras=train_cams, targets=torch.from_numpy(targets[train_idx]))
    cfg = TrainConfig(steps=steps, mode="raw" if raw else "ldr", eval_every_s=10.0, checkpoint_every_s=1e9)
    cfg = trainer.for_data(cfg, space, cams.width, cams.height, snr)

    def display(model, i):
        pred = render_view(model, cams, i)
        return srgb(pred / gain, raw_to_rgb, white) if raw else np.clip(pred, 0, 1)

    def evaluate(model):
        with torch.no_grad():
            return float(np.mean([psnr(display(model, i), truth_srgb[k]) for k, i in enumerate(test_idx[:2])]))

    result = trainer.train(data, space, cfg, out_dir, evaluate=evaluate, resume=False)
    result.model.eval()
    with torch.no_grad():
        renders = np.stack([display(result.model, i) for i in test_idx])
    return renders, read_metrics(Path(out_dir) / trainer.METRICS), result


def panel(images: list, path: Path) -> None:
    from rawtool.io.images import write_png

    row = np.concatenate([np.clip(im, 0, 1) for im in images], axis=1)
    write_png(path, (row * 255 + 0.5).astype(np.uint8))


def main(argv: list[str]) -> int:

    from rawtool.raw.noise import noise_profile
    from rawtool.stages.train import signal_to_noise

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--full", action="store_true", help="paper scale: 160 views of 400×400, every shutter, 20000 steps")
    ap.add_argument("--shutters", nargs="*", default=None, help="shutter labels [inf 1/30 1/240; --full: all seven]")
    ap.add_argument("--steps", type=int, default=None, help="training steps per model [2000; --full 20000]")
    ap.add_argument("--views", type=int, default=448, help="forward rig: views (every 7th held out) [448; --full 160]")
    ap.add_argument("--scene", type=Path, default=None, help="scene folder [results/table2/scene]")
    ap.add_argument(
        "--rig",
        choices=("hemisphere", "forward"),
        default="forward",
        help="cameras: forward-facing (NDC; default) or the hemisphere of `synth --preset object` (360°, the "
        "contracted space: 21.5 dB at ∞ after 300 steps)",
    )
    args = ap.parse_args(argv)
    shutters = args.shutters or (list(SHUTTERS) if args.full else ["inf", "1/30", "1/240"])
    unknown = [s for s in shutters if s not in SHUTTERS]
    if unknown:
        print(f"table2: --shutters {unknown[0]}: not one of {' '.join(SHUTTERS)}")
        return 2
    steps = args.steps or (20000 if args.full else 2000)
    out = results_dir("table2")
    scene = args.scene or out / "scene"
    if args.rig == "forward":
        names, cams, clean, masks, raw_to_rgb, bounds = forward_views(*((160, 400) if args.full else (args.views, 64)))
    else:
        if not (scene / "synth" / "manifest.json").is_file():
            make_scene(scene, args.full)
        (names, cams, clean, masks, raw_to_rgb) = load(scene)
        depth = json.loads((scene / "synth" / "manifest.json").read_text())["figures"]
        bounds = ("360", 0.9 * depth["depth_min"], 1.1 * depth["depth_max"])  # `bounds`' margins on the true depths
    test_idx = [i for i in range(len(names)) if i % HOLDOUT_EVERY == 0]
    train_idx = [i for i in range(len(names)) if i % HOLDOUT_EVERY]
    _, white = (None, float(np.percentile(clean[train_idx[0]] @ raw_to_rgb.T, 97)))
    shot, read = noise_profile(ISO)
    level = light_level(clean[train_idx[:4]], raw_to_rgb, white, shot, read)
    truth = np.stack([srgb(clean[i], raw_to_rgb, white) for i in test_idx])
    test_masks = masks[test_idx]
    results, curves, t_all = {}, {}, time.perf_counter()
    for label in shutters:
        t = shutter_seconds(label)
        gain = 1.0 if math.isinf(t) else level * t
        linear = (
            clean
            if math.isinf(t)
            else np.stack([noisy_view(c, gain, shot, read, 1000 + k) for k, c in enumerate(clean)])
        )
        noisy_srgb = np.stack([srgb(linear[i] / gain, raw_to_rgb, white) for i in range(len(names))])
        snr = None if math.isinf(t) else signal_to_noise(linear[train_idx].mean(), (shot, read))
        if not math.isinf(t):
            results[("noisy input", label)] = scores(noisy_srgb[test_idx], truth, test_masks)
        for method, targets in (("LDR NeRF", noisy_srgb), ("RawNeRF", linear)):
            t0 = time.perf_counter()
            renders, metrics, result = train_one(
                method,
                targets,
                cams,
                train_idx,
                test_idx,
                truth,
                test_masks,
                raw_to_rgb,
                white,
                gain,
                steps,
                out / "runs" / f"{method.replace(' ', '_')}_{label.replace('/', '-')}",
                bounds,
                snr,
            )
            s = scores(renders, truth, test_masks)
            s.update(seconds=result.wall_s, stage_s=time.perf_counter() - t0, skipped=result.skipped_steps)
            results[(method, label)] = s
            rows = [r for r in metrics if r["heldout_psnr"] is not None]
            curves[f"{method} {label}"] = ([r["wall_s"] for r in rows], [r["heldout_psnr"] for r in rows])
            results[(method, label)]["render"] = renders[0]
            print(
                f"  {method} at {label}: {s['psnr']:.2f} dB unmasked, {s['psnr_masked']:.2f} masked, "
                f"{result.wall_s:.0f} s",
                flush=True,
            )
        panel(
            [
                noisy_srgb[test_idx[0]],
                results[("LDR NeRF", label)]["render"],
                results[("RawNeRF", label)]["render"],
                truth[0],
            ],
            out / f"panel_{label.replace('/', '-')}.png",
        )
    methods = ("noisy input", "LDR NeRF", "RawNeRF")
    cols = [SHUTTERS.index(s) for s in shutters]

    def table(key, paper):
        rows = []
        for m in methods:
            row = [m]
            for label, c in zip(shutters, cols):
                ours = results.get((m, label), {}).get(key)
                theirs = PAPER[m][c] if paper else None
                row.append(
                    f"{ours:.2f}" + (f" ({theirs:.2f})" if theirs is not None else "")
                    if ours is not None
                    else ("—" if theirs is None else f"— ({theirs:.2f})")
                )
            rows.append(row)
        return rows

    header = ["method"] + [("∞" if s == "inf" else s) for s in shutters]
    first, last = shutters[0], shutters[-1]
    drops = {
        m: results[(m, first)]["psnr"] - results[(m, last)]["psnr"]
        for m in ("LDR NeRF", "RawNeRF")
        if (m, first) in results
    }
    paper_drop = {m: PAPER[m][SHUTTERS.index(first)] - PAPER[m][SHUTTERS.index(last)] for m in drops}
    size = f"{len(train_idx)} training / {len(test_idx)} held-out {args.rig} views of {cams.width}×{cams.height}"
    note = (
        f"Ours (paper's in brackets). {size}, {steps} steps per model, ISO {ISO}, light level L = {level:.4g} "
        f"(noisy input at 1/7 s set to {CALIBRATION_PSNR} dB). Drop {('∞' if first == 'inf' else first)} → {last}: "
        + ", ".join(f"{m} {d:.2f} dB (paper {paper_drop[m]:.2f})" for m, d in drops.items())
        + f". Total {time.perf_counter() - t_all:.0f} s. Measured {machine()}."
    )
    text = write_table(out, "table2_unmasked", header, table("psnr", True), note)
    text += "\nMasked PSNR (foreground only; the main text's Table 2, whose numbers the supplement does not list):\n\n"
    text += write_table(out, "table2_masked", header, table("psnr_masked", False))
    text += "\nSSIM unmasked / masked:\n\n"
    ssim_rows = [
        [m]
        + [
            f"{results[(m, s)]['ssim']:.3f} / {results[(m, s)]['ssim_masked']:.3f}" if (m, s) in results else "—"
            for s in shutters
        ]
        for m in methods
    ]
    text += write_table(out, "table2_ssim", header, ssim_rows)
    time_rows = [
        [m, s, results[(m, s)]["seconds"], results[(m, s)]["skipped"]]
        for m in ("LDR NeRF", "RawNeRF")
        for s in shutters
    ]
    write_table(out, "table2_runs", ["method", "shutter", "train s", "skipped steps"], time_rows)
    plot_curves(out / "table2_curves.png", curves, "Table 2: held-out PSNR (unmasked, 2 views) by training time")
    print(text)
    print(f"wrote {out}/table2_*.csv|md, table2_curves.png, panel_*.png (noisy | LDR NeRF | RawNeRF | truth)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
