"""What a field can represent at its vertex pitch: the held-out truths resampled and scored.

Each clean held-out truth of a synthetic scene (`synth`, `synth --from-photos`) is shrunk by
k (bilinear with antialiasing: a box-like filter of k pixels) and enlarged back (bilinear),
then scored as `rawtool eval` scores renders (affine-aligned sRGB PSNR, eqs. 29-30). A field
whose vertices lie k pixels apart in the image cannot do much better than that figure, however
long it trains and however clean its data. For a trained forward-facing scene the script also
prints the colour grid's pitch in the reference view's pixels (NDC: margin × width / (X - 1)).

    python benchmarks/resolution_ceiling.py SCENE [SCENE ...] [--pitches 1.5,2,2.7,4,8]
"""

import argparse
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from nerf.trainer import read_checkpoint
from rawtool.raw.align import aligned_srgb_psnr
from rawtool.scene import Scene
from rawtool.stages.train import TrainOptions
from rawtool.stages.views import ground_truth, load_views, split


def resampled(image: np.ndarray, k: float) -> np.ndarray:
    """An H×W×3 image shrunk k× (antialiased bilinear) and enlarged back to H×W (bilinear)."""
    x = torch.from_numpy(np.ascontiguousarray(image, dtype=np.float32)).permute(2, 0, 1)[None]
    size = (max(1, round(x.shape[2] / k)), max(1, round(x.shape[3] / k)))
    small = F.interpolate(x, size=size, mode="bilinear", antialias=True, align_corners=False)
    return F.interpolate(small, size=x.shape[2:], mode="bilinear", align_corners=False)[0].permute(1, 2, 0).numpy()


def colour_pitch(scene: Scene) -> float | None:
    """The trained colour grid's vertex pitch in reference-view pixels (NDC scenes), else None."""
    path = scene.artifact("train", "checkpoint")
    if not path.is_file():
        return None
    state = read_checkpoint(path)
    space = state["space"]
    if space["kind"] != "ndc":
        return None
    return space["margin"] * space["width"] / (state["resolution"][0] - 1)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scenes", nargs="+", type=Path)
    ap.add_argument("--pitches", default="1.5,2,2.7,4,8", help="vertex pitches k in pixels, comma-separated")
    args = ap.parse_args()
    pitches = [float(k) for k in args.pitches.split(",")]
    print(f"{'scene':<16} {'view':<10} " + " ".join(f"k={k:<5g}" for k in pitches))
    for root in args.scenes:
        scene = Scene(root)
        views = load_views(scene)
        _, test = split(views.names, TrainOptions().holdout_every, [])  # `rawtool train`'s held-out views
        rows = []
        for i in test:
            truth = ground_truth(scene, views.names[i])
            if truth is None:
                raise SystemExit(f"{root}: no ground truth for {views.names[i]} (a synth scene is needed)")
            truth = truth[..., :3].astype(np.float32)
            rows.append([aligned_srgb_psnr(resampled(truth, k), truth, views.raw_to_rgb) for k in pitches])
            print(f"{root.name:<16} {views.names[i]:<10} " + " ".join(f"{v:7.2f}" for v in rows[-1]))
        print(f"{root.name:<16} {'mean':<10} " + " ".join(f"{v:7.2f}" for v in np.mean(rows, axis=0)))
        pitch = colour_pitch(scene)
        if pitch is not None:
            print(f"{root.name:<16} trained colour grid: one vertex every {pitch:.2f} px of the reference view")


if __name__ == "__main__":
    main()
