"""What a field can represent at its vertex pitch: the held-out truths resampled and scored.

Each clean held-out truth of a synthetic scene (`synth`, `synth --from-photos`) is shrunk by
k (bilinear with antialiasing: a box-like filter of k pixels) and enlarged back (bilinear),
then scored as `rawtool eval` scores renders (affine-aligned sRGB PSNR, eqs. 29-30). A field
whose vertices lie k pixels apart in the image cannot do much better than that figure, however
long it trains and however clean its data. For a trained forward-facing scene the script also
prints the colour grid's pitch in the reference view's pixels (NDC: margin × width / (X - 1)).

With `--renders`, the trained model (`train/checkpoint.pt`) renders the held-out views and
`--train-views N` of its training views at full size, and each render is matched against the
truth blurred by Gaussians of σ in `--sigmas` pixels: the σ it matches best says how blurred
the render is, the blurred truth's own PSNR how much of the render's error that blur explains,
and the render's PSNR against the blurred truth what remains (colour, noise, geometry). A
training view as blurred as a held-out one is underfitted, not a failure to generalise.

    python benchmarks/resolution_ceiling.py SCENE [SCENE ...] [--pitches 1.5,2,2.7,4,8]
                                            [--renders] [--train-views 3] [--sigmas 0,0.5,0.75,1,1.25,1.5,2]
"""

import argparse
import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from nerf.trainer import read_checkpoint
from rawtool.raw.align import aligned_srgb_psnr
from rawtool.raw.noise import gaussian_blur
from rawtool.scene import Scene
from rawtool.stages.train import TrainOptions
from rawtool.stages.views import ground_truth, load_views, split


def resampled(image: np.ndarray, k: float) -> np.ndarray:
    """An H×W×3 image shrunk k× (antialiased bilinear) and enlarged back to H×W (bilinear)."""
    x = torch.from_numpy(np.ascontiguousarray(image, dtype=np.float32)).permute(2, 0, 1)[None]
    size = (max(1, round(x.shape[2] / k)), max(1, round(x.shape[3] / k)))
    small = F.interpolate(x, size=size, mode="bilinear", antialias=True, align_corners=False)
    return F.interpolate(small, size=x.shape[2:], mode="bilinear", align_corners=False)[0].permute(1, 2, 0).numpy()


def blur_fit(render: np.ndarray, truth: np.ndarray, raw_to_rgb, sigmas) -> tuple[float, float, float]:
    """(σ, PSNR of the render against the truth blurred by σ, PSNR of that blurred truth
    against the truth) for the σ of `sigmas` that the render matches best (affine-aligned sRGB
    PSNR, as `rawtool eval`)."""
    blurred = [gaussian_blur(truth, s) for s in sigmas]
    scores = [aligned_srgb_psnr(render, b, raw_to_rgb) for b in blurred]
    best = int(np.argmax(scores))
    return sigmas[best], scores[best], aligned_srgb_psnr(blurred[best], truth, raw_to_rgb)


def render_blur(scene: Scene, train_views: int, sigmas) -> None:
    """Per held-out view and `train_views` training views (spread over the set): the render's
    PSNR and its `blur_fit`."""
    from nerf.views import render_image
    from rawtool.stages.views import load_trained

    views, run = load_trained(scene)
    model = run.load_model("cpu").eval()
    train = run.train[:: max(1, math.ceil(len(run.train) / train_views))][:train_views] if train_views else []
    print(f"{'scene':<16} {'view':<10} {'set':<9} render dB | best σ px | vs blurred truth | blurred truth alone")
    for kind, indices in (("held-out", run.test), ("training", train)):
        for i in indices:
            truth = ground_truth(scene, views.names[i])
            if truth is None:
                raise SystemExit(f"{scene.root}: no ground truth for {views.names[i]} (a synth scene is needed)")
            truth = truth[..., :3].astype(np.float32)
            ratio, shutter = views.exposure(i)
            render = render_image(model, views.cameras, i, ratio, shutter)["rgb"]
            score = aligned_srgb_psnr(render, truth, views.raw_to_rgb)
            sigma, matched, alone = blur_fit(render, truth, views.raw_to_rgb, sigmas)
            print(
                f"{scene.root.name:<16} {views.names[i]:<10} {kind:<9} {score:9.2f} | {sigma:8.2f} |"
                f" {matched:16.2f} | {alone:8.2f}"
            )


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
    ap.add_argument("--renders", action="store_true", help="also fit the trained model's blur (see above)")
    ap.add_argument("--train-views", type=int, default=3, help="training views to render with --renders")
    ap.add_argument("--sigmas", default="0,0.5,0.75,1,1.25,1.5,2", help="Gaussian σ in pixels, comma-separated")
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
        if args.renders:
            render_blur(scene, args.train_views, [float(s) for s in args.sigmas.split(",")])


if __name__ == "__main__":
    main()
