"""Supplement §7: a focus pull and an aperture sweep of synthetic defocus on the dark preset,
from the cached multiplane image: results/defocus_figure/contact_sheet.png and defocus.mp4.

    python pipelines/paper/defocus_figure.py [--full] [--scene DIR]

Uses the dark scene trained by `make fig6` (its Bayer-masked RawNeRF run) when there is one,
else makes and trains its own. `rawtool defocus` bakes the MPI once (defocus/mpi.npz) and
reuses it for every frame: a focus pull far → near at aperture Δr = 1, then apertures
Δr = 0 … 3 focused on the middle plane. Row 1 of the sheet: the pull; row 2: the sweep. The
table gives each frame's sharpness (mean squared Laplacian of its luminance): the pull moves
the sharp band, a wider aperture blurs everything off the focus plane. The paper shows such
renders in its video; it has no numbers for them.
"""

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from pipelines.paper.common import RESULTS, machine, rawtool, results_dir, write_table

APERTURES = (0.0, 0.5, 1.0, 2.0, 3.0)
PULL_FRAMES = 12
PLANES = 32


def sharpness(image: np.ndarray) -> float:
    """Mean squared 4-neighbour Laplacian of the luminance (higher: sharper)."""
    lum = np.asarray(image, np.float64)[..., :3].mean(-1)
    lap = -4 * lum[1:-1, 1:-1] + lum[:-2, 1:-1] + lum[2:, 1:-1] + lum[1:-1, :-2] + lum[1:-1, 2:]
    return float((lap**2).mean())


def main(argv: list[str]) -> int:
    from rawtool.io.images import read_image, video_encoder, write_mp4, write_png

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--full", action="store_true", help="paper scale: 64 planes, a 48-frame pull")
    ap.add_argument("--scene", type=Path, default=None, help="a trained scene [results/fig6/scene, else its own]")
    ap.add_argument("--steps", type=int, default=800, help="training steps when it trains its own scene")
    args = ap.parse_args(argv)
    out = results_dir("defocus_figure")
    t0 = time.perf_counter()
    scene = args.scene or RESULTS / "fig6" / "scene"
    if not (scene / "train" / "manifest.json").is_file():
        scene = out / "scene"
        if not (scene / "train" / "manifest.json").is_file():
            size = [] if args.full else ["--views", "24", "--width", "160", "--height", "120"]
            rawtool("synth", str(scene), "--preset", "dark", "--true-poses", "--force", *size)
            for stage in ("ingest", "poses", "bounds"):
                rawtool(stage, str(scene))
            rawtool("train", str(scene), "--steps", str(args.steps), "--time-budget", "0", "--epsilon", "1e-2")
    planes, pull = (64, 48) if args.full else (PLANES, PULL_FRAMES)
    common = ["--planes", str(planes)]
    rawtool("defocus", str(scene), *common, "--aperture", "1.0", "--focus-pull", str(pull))
    d = scene / "defocus"
    pull_frames = [read_image(p)[..., :3] for p in sorted((d / "focus_pull" / "png").glob("*.png"))]
    baked = json.loads((d / "manifest.json").read_text())["decisions"]["mpi"]["value"]
    sweep = []
    for a in APERTURES:
        rawtool("defocus", str(scene), *common, "--aperture", str(a), "--focus-plane", str(planes / 2))
        sweep.append(read_image(d / "defocus.png")[..., :3])
        reused = json.loads((d / "manifest.json").read_text())["decisions"]["mpi"]["value"]
    picks = np.linspace(0, len(pull_frames) - 1, len(APERTURES)).round().astype(int)
    sheet = np.concatenate([np.concatenate([pull_frames[i] for i in picks], 1), np.concatenate(sweep, 1)], 0)
    write_png(out / "contact_sheet.png", (np.clip(sheet, 0, 1) * 255 + 0.5).astype(np.uint8))
    frames = [(np.clip(f, 0, 1) * 255 + 0.5).astype(np.uint8) for f in pull_frames + sweep]
    video = "defocus.mp4" if video_encoder() else None
    if video:
        write_mp4(out / video, frames, fps=6)
    rows = [["focus pull", f"frame {i} of {len(pull_frames)}", 1.0, sharpness(f)] for i, f in enumerate(pull_frames)]
    rows += [["aperture sweep", f"plane {planes / 2:g}", a, sharpness(f)] for a, f in zip(APERTURES, sweep)]
    rows = [[r[0], r[1], r[2], f"{r[3]:.3g}"] for r in rows]
    text = write_table(
        out,
        "defocus",
        ["sequence", "focus", "aperture Δr (px/plane)", "sharpness"],
        rows,
        f"Scene {scene}, {planes} MPI planes (first call: {baked}; later calls: {reused}). Sheet: row 1 the pull "
        f"(frames {', '.join(map(str, picks))}), row 2 apertures {', '.join(map(str, APERTURES))}. "
        f"{'MP4: ' + video if video else 'no ffmpeg: no MP4'}. Total {time.perf_counter() - t0:.0f} s. "
        f"Measured {machine()}.",
    )
    print(text)
    print(f"wrote {out}/contact_sheet.png, {video or '(no MP4)'}, defocus.csv|md")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
