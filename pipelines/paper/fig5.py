"""Supplement §6.1 / Fig. 5: LDR NeRF trained on the camera's JPEGs (images/, processed and
denoised as a phone app does) against LDR NeRF on our pipeline's sRGB (§4.3) against
RawNeRF, on one dark scene with the same steps: results/fig5/.

    python pipelines/paper/fig5.py [--full] [--steps N]

The dark preset with true poses; `rawtool train --mode ldr --ldr-source jpeg`, `--mode ldr`
and the raw mode. Held-out views scored as `rawtool eval` (affine-aligned: LDR runs per sRGB
plane against the tonemapped truth, RawNeRF per channel in raw, then §4.3), PSNR and SSIM.
The paper shows pictures only: LDR NeRF on the phone's JPEGs has pervasive colour noise, on
our LDR images it is muddier in the dark but more reasonable, RawNeRF alone recovers the colours.
"""

import argparse
import shutil
import sys
import time

import numpy as np

from pipelines.paper.common import dark_scene, machine, panel_png, rawtool, render_heldout, results_dir, write_table

RUNS = (
    ("LDR NeRF on camera JPEGs", "train_ldr", ["--mode", "ldr", "--ldr-source", "jpeg"]),
    ("LDR NeRF on our sRGB (§4.3)", "train_ldr", ["--mode", "ldr"]),
    ("RawNeRF", "train", ["--epsilon", "1e-2"]),
)


def main(argv: list[str]) -> int:
    from rawtool.raw.align import psnr, ssim

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--full", action="store_true", help="paper scale: the dark preset's 32 views of 240×180, 20000 steps"
    )
    ap.add_argument("--steps", type=int, default=None, help="training steps per run [700; --full 20000]")
    args = ap.parse_args(argv)
    steps = args.steps or (20000 if args.full else 700)
    out = results_dir("fig5")
    scene = out / "scene"
    t0 = time.perf_counter()
    dark_scene(scene, args.full)
    rows, renders = [], {}
    for label, stage, flags in RUNS:
        rawtool("train", str(scene), "--steps", str(steps), "--time-budget", "0", *flags)
        views = render_heldout(scene, stage)
        renders[label] = views
        keep = out / label.split(" (")[0].replace(" ", "_").lower()
        shutil.rmtree(keep, ignore_errors=True)
        shutil.copytree(scene / stage, keep, ignore=shutil.ignore_patterns("*.pt"))
        p = np.mean([psnr(v["render"], v["truth"]) for v in views.values()])
        s = np.mean([ssim(v["render"], v["truth"]) for v in views.values()])
        rows.append([label, float(p), float(s)])
    first = renders[RUNS[-1][0]]
    rows.insert(
        0,
        [
            "noisy input",
            float(np.mean([psnr(v["noisy"], v["truth"]) for v in first.values()])),
            float(np.mean([ssim(v["noisy"], v["truth"]) for v in first.values()])),
        ],
    )
    for name, v in first.items():
        panel_png(
            out / f"panel_{name}.png",
            [v["noisy"]] + [renders[label][name]["render"] for label, _, _ in RUNS] + [v["truth"]],
        )
    text = write_table(
        out,
        "fig5",
        ["method", "held-out PSNR (dB)", "SSIM"],
        rows,
        f"Dark preset, {'32 views 240×180' if args.full else '24 views 160×120'}, true poses, {steps} steps each. "
        "Affine-aligned sRGB as `rawtool eval` (no crop). Panels: noisy | LDR on JPEGs | LDR on our sRGB | RawNeRF "
        f"| truth. Total {time.perf_counter() - t0:.0f} s. Measured {machine()}.",
    )
    print(text)
    print(f"wrote {out}/fig5.csv|md, panel_*.png")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
