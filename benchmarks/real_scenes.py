"""Held-out error against training time on scenes this project did not make.

Real photo sets (`../shared/data/multiview`) unprocessed into raw scenes with ground truth
(`rawtool synth --from-photos`, Brooks et al. 2019) at a dark level where the noisy input
scores ~14-15 dB and nearly clean (`--no-noise`: the field's ceiling), and the `360` preset;
each through ingest → poses (COLMAP; the preset's true poses) → bounds → train → eval.
RawNeRF and the LDR-NeRF baseline (`--mode ldr`) train alike for `--budget` seconds; the
held-out views are scored at full size every `--eval-every` training seconds (not thinned
to `eval_overhead`'s share of the run, as `rawtool train` thins them; affine-aligned
sRGB PSNR and SSIM against the clean truth, eqs. 29-30, as `rawtool eval`), and `rawtool
eval` writes the panels (noisy input | LDR baseline | RawNeRF | truth) at the end.

    python benchmarks/real_scenes.py [--scenes fern-dark,fern-clean,...] [--budget 180]
                                     [--root DIR] [--set KEY=VALUE ...]

Scenes are kept under `--root` (default benchmarks/.real_scenes) and reused by later runs.
Timings depend on the machine's load: the load average is printed with the figures.
"""

import argparse
import csv
import os
import time
from pathlib import Path

from rawtool.scene import Scene
from rawtool.stages import bounds, evaluate, ingest, poses, synth, train

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "multiview"
DARK = {"iso": 3200, "brightness": 0.13}
# name: (photo folder under DATA or None for the preset, synth options, methods, goal over the noisy input)
SCENES = {
    "fern-dark": ("llff_fern/images_8", DARK, ("raw", "ldr"), 8.0),
    "fern-clean": ("llff_fern/images_8", {"noise": False}, ("raw",), None),
    "castle-dark": ("sceaux_castle/images", {**DARK, "downscale": 6}, ("raw", "ldr"), 8.0),
    "castle-clean": ("sceaux_castle/images", {"noise": False, "downscale": 6}, ("raw",), None),
    "monstree-dark": ("monstree", {**DARK, "downscale": 8, "orientation": "stored"}, ("raw", "ldr"), 6.0),
    "360": (None, {"preset": "360", "true_poses": True}, ("raw", "ldr"), 3.0),
}
CHECKPOINTS = (30, 60, 120, 180)


def load_average() -> str:
    return "load average " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


def make_scene(root: Path, name: str) -> Scene:
    """synth → ingest → poses → bounds, unless already done."""
    folder, options, _, _ = SCENES[name]
    scene = Scene(root / name)
    if scene.read_manifest("bounds") is None:
        source = {"from_photos": DATA / folder} if folder else {}
        synth.run(scene, synth.SynthOptions(**source, **options, force=True), progress=False)
        ingest.run(scene, progress=False)
        poses.run(scene, progress=False)
        bounds.run(scene)
    return scene


def curve(scene: Scene, mode: str) -> list[dict]:
    """The held-out rows of a run's metrics.csv: training seconds, PSNR, SSIM."""
    stage = train.stage_name(mode)
    with open(scene.artifact(stage, "metrics"), newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["heldout_psnr"]]
    return [{"s": float(r["wall_s"]), "psnr": float(r["heldout_psnr"]), "ssim": float(r["heldout_ssim"])} for r in rows]


def at(points: list[dict], seconds: float) -> dict | None:
    """The last evaluation at or before `seconds` of training (5 % late allowed)."""
    before = [p for p in points if p["s"] <= seconds * 1.05]
    return before[-1] if before else None


def run_scene(root: Path, name: str, budget: float, every: float, settings: dict) -> list[dict]:
    scene = make_scene(root, name)
    own = {k: settings.pop(k) for k in list(settings) if k in train.TrainOptions.__dataclass_fields__}
    results = []
    for mode in SCENES[name][2]:
        opts = train.TrainOptions(
            steps=10**9,
            time_budget=budget,
            eval_every_s=every,
            eval_pixels=0,
            mode=mode,
            **own,
            trainer={"eval_overhead": 0.0, **settings},  # the whole curve, whatever its scoring costs
        )
        t0 = time.perf_counter()
        m = train.run(scene, opts, progress=False)
        results.append(
            {
                "scene": name,
                "mode": mode,
                "noisy": m["figures"]["noisy_input_psnr"],
                "steps": m["figures"]["steps"],
                "wall": time.perf_counter() - t0,
                "curve": curve(scene, mode),
                "field": m["decisions"]["field_resolution"]["value"],
            }
        )
    e = evaluate.run(scene, progress=False)
    for r in results:
        key = "rawnerf" if r["mode"] == "raw" else "ldr_baseline"
        r["eval"] = (e["figures"].get(f"{key}_psnr"), e["figures"].get(f"{key}_ssim"))
        r["noisy_eval"] = (e["figures"]["noisy_input_psnr"], e["figures"]["noisy_input_ssim"])
        r["panels"] = str(scene.root / "eval" / "panels")
    return results


def report(results: list[dict], budget: float) -> None:
    marks = [c for c in CHECKPOINTS if c <= budget] or [budget]
    head = " | ".join(f"{c:>4.0f} s" + " " * 8 for c in marks)
    print(f"\n{'scene':<14} {'method':<7} {'noisy input':<16} | {head} | eval (full size) | steps | wall/budget")
    for r in results:
        cells = []
        for c in marks:
            p = at(r["curve"], c)
            cells.append(f"{p['psnr']:5.2f} ({p['ssim']:.3f})" if p else " " * 13)
        noisy_psnr, noisy_ssim = r["noisy_eval"]
        psnr, ssim = r["eval"]
        print(
            f"{r['scene']:<14} {r['mode']:<7} {noisy_psnr:5.2f} ({noisy_ssim:.3f})   | {' | '.join(cells)} | "
            f"{psnr:5.2f} ({ssim:.3f})    | {r['steps']:>5} | {r['wall'] / budget:.2f}"
        )
    print("\ngoals (after the budget):")
    by = {(r["scene"], r["mode"]): r for r in results}
    for name, (_, _, _, gain) in SCENES.items():
        raw, ldr = by.get((name, "raw")), by.get((name, "ldr"))
        if raw is None:
            continue
        noisy, psnr = raw["noisy_eval"][0], raw["eval"][0]
        line = f"  {name}: RawNeRF {psnr:.2f} dB, noisy input {noisy:.2f} dB ({psnr - noisy:+.2f} dB"
        line += f"; goal {gain:+.0f})" if gain is not None else "; clean: goal ≥ 24 dB)" if "clean" in name else ")"
        if ldr is not None:
            line += f"; LDR baseline {ldr['eval'][0]:.2f} dB ({psnr - ldr['eval'][0]:+.2f} dB)"
        print(line)
    print(f"panels: {', '.join(sorted({r['panels'] for r in results}))}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="fern-dark,fern-clean,castle-dark,360", help=f"of {', '.join(SCENES)}")
    ap.add_argument("--budget", type=float, default=180.0, help="training seconds per run")
    ap.add_argument("--eval-every", type=float, default=30.0, help="training seconds between held-out scores")
    ap.add_argument("--root", type=Path, default=Path(__file__).resolve().parent / ".real_scenes")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="train options, as `rawtool train --set`")
    args = ap.parse_args()
    names = args.scenes.split(",")
    unknown = [n for n in names if n not in SCENES]
    if unknown:
        ap.error(f"unknown scene(s) {', '.join(unknown)}; expected {', '.join(SCENES)}")
    if not DATA.is_dir() and any(SCENES[n][0] for n in names):
        ap.error(f"{DATA} not found: the photo scenes need ../shared/data/multiview beside the checkout")
    import torch

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {load_average()}")
    results = []
    for name in names:
        results += run_scene(args.root, name, args.budget, args.eval_every, train.parse_settings(args.set))
        print(f"{name} done; {load_average()}", flush=True)
    report(results, args.budget)


if __name__ == "__main__":
    main()
