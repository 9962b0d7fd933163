"""Supplement §6.2 / Fig. 6: the Bayer-masked loss (only the measured channel supervised)
against all three channels of the bilinearly demosaicked raw frames, with hot pixels in the
scene: results/fig6/.

    python pipelines/paper/fig6.py [--full] [--steps N]

The dark preset (ISO 3200, two shutters, the miscalibration) with 200 hot pixels per frame
(the preset has 20), true poses; RawNeRF trained alike twice (`rawtool train`, and with
`--demosaic`). Per method on the held-out views (affine-aligned sRGB, as `rawtool eval`):
PSNR, SSIM, and the colour noise in flat dark regions: the variance of the chroma error
(render − truth, each pixel's RGB minus its mean) over pixels whose truth is dark (luminance
below its 30th percentile) and flat (3×3 standard deviation of the truth's luminance below
its 30th percentile). The paper shows it only as a picture: bright colour noise with
demosaicked supervision where the noise is extreme, absent with the Bayer mask.
"""

import argparse
import shutil
import sys
import time

import numpy as np

from pipelines.paper.common import dark_scene, machine, panel_png, rawtool, render_heldout, results_dir, write_table

HOT_PIXELS = 200


def flat_dark(truth: np.ndarray, q: float = 30.0) -> np.ndarray:
    """H×W bool: dark (luminance below its q-th percentile) and flat (3×3 std below its q-th)."""
    lum = truth.mean(-1)
    pad = np.pad(lum, 1, mode="edge")
    windows = np.stack([pad[i : i + lum.shape[0], j : j + lum.shape[1]] for i in range(3) for j in range(3)])
    std = windows.std(0)
    return (lum < np.percentile(lum, q)) & (std < np.percentile(std, q))


def chroma_error_variance(render: np.ndarray, truth: np.ndarray, region: np.ndarray) -> float:
    """Variance over `region` of the chroma error: (render − truth) minus its per-pixel mean over RGB."""
    err = np.asarray(render, np.float64) - truth
    chroma = err - err.mean(-1, keepdims=True)
    return float(chroma[region].var(0).sum())


def main(argv: list[str]) -> int:
    from rawtool.raw.align import psnr, ssim

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--full", action="store_true", help="paper scale: the dark preset's 32 views of 240×180, 20000 steps"
    )
    ap.add_argument("--steps", type=int, default=None, help="training steps per run [800; --full 20000]")
    args = ap.parse_args(argv)
    steps = args.steps or (20000 if args.full else 800)
    out = results_dir("fig6")
    scene = out / "scene"
    t0 = time.perf_counter()
    dark_scene(scene, args.full, "--hot-pixels", str(HOT_PIXELS))
    tiles, rows = {}, []
    # demosaicked first, so that the scene's train/ ends with the Bayer-masked run (defocus-figure reuses it)
    for label, flags in (("demosaicked, all 3 channels", ["--demosaic"]), ("Bayer mask (§6.2)", [])):
        rawtool("train", str(scene), "--steps", str(steps), "--time-budget", "0", "--epsilon", "1e-2", *flags)
        keep = out / ("train_demosaic" if flags else "train_bayer")
        shutil.rmtree(keep, ignore_errors=True)
        shutil.copytree(scene / "train", keep, ignore=shutil.ignore_patterns("*.pt"))
        views = render_heldout(scene)
        tiles[label] = views
        p = np.mean([psnr(v["render"], v["truth"]) for v in views.values()])
        s = np.mean([ssim(v["render"], v["truth"]) for v in views.values()])
        c = np.mean([chroma_error_variance(v["render"], v["truth"], flat_dark(v["truth"])) for v in views.values()])
        rows.append([label, float(p), float(s), f"{c:.3g}"])
    noisy = next(iter(tiles.values()))
    n = np.mean([chroma_error_variance(v["noisy"], v["truth"], flat_dark(v["truth"])) for v in noisy.values()])
    rows.insert(
        0,
        [
            "noisy input",
            float(np.mean([psnr(v["noisy"], v["truth"]) for v in noisy.values()])),
            float(np.mean([ssim(v["noisy"], v["truth"]) for v in noisy.values()])),
            f"{n:.3g}",
        ],
    )
    for name, v in noisy.items():
        demo, bayer = (tiles[k][name]["render"] for k in tiles)
        panel_png(out / f"panel_{name}.png", [v["noisy"], demo, bayer, v["truth"]])
    text = write_table(
        out,
        "fig6",
        ["supervision", "held-out PSNR (dB)", "SSIM", "chroma error variance, flat dark regions"],
        rows,
        f"Dark preset with {HOT_PIXELS} hot pixels per frame, "
        f"{'32 views 240×180' if args.full else '24 views 160×120'}, "
        f"true poses, {steps} steps each (`--epsilon 1e-2`). Affine-aligned sRGB (as `rawtool eval`, no crop). "
        f"Paper (Fig. 6, qualitative): demosaicked supervision shows bright colour noise in very noisy areas; the "
        f"Bayer mask does not. Panels: noisy | demosaicked | Bayer mask | truth. Total "
        f"{time.perf_counter() - t0:.0f} s. Measured {machine()}.",
    )
    print(text)
    print(f"wrote {out}/fig6.csv|md, panel_*.png")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
