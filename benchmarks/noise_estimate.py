"""Noise estimated from the data (DNGs without a NoiseProfile tag): accuracy, speed, and what it
is worth to training.

1. Accuracy: `rawtool synth --no-noise-profile` scenes at several ISOs and brightnesses, then
   `rawtool ingest`, which fits shot and read noise per frame (`rawtool.raw.noise`); printed:
   the scene estimate (median over frames) per channel against the truth synth used
   (`noise_profile(iso)`, plus the 1/12 DN² of quantisation in read), and the spread of the
   per-frame estimates. A clean (`--no-noise`) scene: the shot noise found where there is none.
2. Speed: `estimate_noise` on a 12 MP frame (4032×3024, smooth signal + ISO 800 noise).
3. End to end: the dark preset (`synth --preset dark --true-poses`) twice from the same seed,
   with the tag and without it (`--no-noise-profile`), each through ingest → poses → bounds →
   `rawtool train --steps 600 --time-budget 0 --epsilon 1e-2`; printed: held-out PSNR of both
   runs and of the noisy input, the field each chose and the noise model behind it.
   `--unsized` adds a third run on the untagged scene with the field sized as when no noise
   model is known (the behaviour before the estimate).

    python benchmarks/noise_estimate.py [--root DIR] [--steps 600] [--skip-accuracy] [--skip-train] [--unsized]
"""

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from rawtool.raw.noise import add_noise, estimate_noise, noise_profile
from rawtool.scene import Scene
from rawtool.stages import bounds, ingest, poses, synth, train

QUANTUM = 1 / (4095 - 528)  # synth's levels: one digital number in normalised units
ACCURACY_CASES = [  # (label, synth options)
    ("ISO 400, brightness 0.5", {"iso": 400, "brightness": 0.5}),
    ("ISO 400, brightness 0.1", {"iso": 400, "brightness": 0.1}),
    ("ISO 3200, brightness 0.5", {"iso": 3200, "brightness": 0.5}),
    ("ISO 3200, brightness 0.05", {"iso": 3200, "brightness": 0.05}),
    ("ISO 1600, dark-preset extras", {"preset": "dark", "iso": 1600}),
]


def load_average() -> str:
    return "load average " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


def truth(iso: float) -> tuple[float, float]:
    shot, read = noise_profile(iso)
    return shot, read + QUANTUM**2 / 12


def percent(estimate: float, true: float) -> str:
    return f"{100 * (estimate / true - 1):+6.1f} %"


def accuracy(root: Path, views: int) -> None:
    print(f"1. accuracy: scene estimate (joint fit of {views} frames, 240×180) against the truth")
    for label, options in ACCURACY_CASES:
        scene = Scene(root / label.replace(" ", "_").replace(",", ""))
        opts = {"views": views, "noise_profile": False, "force": True, **options}
        synth.run(scene, synth.SynthOptions(**opts), progress=False)
        manifest = ingest.run(scene, progress=False)
        frames = json.loads(scene.artifact("ingest", "frames").read_text())
        shot, read = truth(options["iso"])
        record = ingest.IngestOutput.read(scene)
        print(
            f"  {label}: truth shot {shot:.4g}, read {read:.4g}; model {record.noise_model!r}, "
            f"{manifest['timings']['noise_estimate_s'] / views * 1e3:.0f} ms/frame"
        )
        estimate = frames["noise"]["estimate"]
        for channel, pair in [*estimate["channels"].items(), ("all", estimate["all"])]:
            per_frame = [f["noise_estimate"]["all" if channel == "all" else "channels"] for f in frames["frames"]]
            fits = [f if channel == "all" else f[channel] for f in per_frame]
            spread = np.std([f["shot"] / shot - 1 for f in fits if f["shot"] is not None]) * 100
            print(
                f"    {channel:>3}: shot {pair[0]:.4g} ({percent(pair[0], shot)}), read {pair[1]:.4g} "
                f"({percent(pair[1], read)}); per-frame shot spread ±{spread:.0f} %"
            )
    scene = Scene(root / "clean")
    synth.run(scene, synth.SynthOptions(views=views, noise=False, noise_profile=False, force=True), progress=False)
    ingest.run(scene, progress=False)
    estimate = json.loads(scene.artifact("ingest", "frames").read_text())["noise"]["estimate"]
    shot400 = noise_profile(400)[0]
    found = ", ".join(f"{c} {p[0]:.2g}" for c, p in [*estimate["channels"].items(), ("all", estimate["all"])])
    print(
        f"  clean (--no-noise): shot found {found} (ISO 400's is {shot400:.3g}; ISO 100's {noise_profile(100)[0]:.3g})"
    )


def speed(repeats: int = 5) -> None:
    h, w = 3024, 4032
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    signal = (0.05 + 0.4 * (xx / w) * (0.5 + 0.5 * np.sin(yy / 300))).astype(np.float32)
    shot, read = noise_profile(800)
    mosaic = add_noise(signal, shot, read, np.random.default_rng(0))
    pattern = np.array([[0, 1], [1, 2]])
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fit = estimate_noise(mosaic, pattern)["all"]
        times.append(time.perf_counter() - t0)
    print(
        f"2. speed: 12 MP frame {np.median(times):.2f} s (median of {repeats}; {load_average()}); "
        f"shot {percent(fit['shot'], shot)}, read {percent(fit['read'], read)}"
    )


def end_to_end(root: Path, steps: int, unsized: bool) -> None:
    print(f"3. dark preset, true poses, {steps} steps, --epsilon 1e-2 (the same seed and pixels; tag or not)")
    runs = {}
    for label, tag in (("tagged", True), ("untagged", False)):
        scene = Scene(root / f"dark_{label}")
        if scene.read_manifest("bounds") is None:
            opts = synth.SynthOptions(preset="dark", true_poses=True, noise_profile=tag, force=True)
            synth.run(scene, opts, progress=False)
            ingest.run(scene, progress=False)
            poses.run(scene, progress=False)
            bounds.run(scene)
        runs[label] = scene
    shot, read = truth(3200)
    frames = json.loads(runs["untagged"].artifact("ingest", "frames").read_text())
    estimate = frames["noise"]["estimate"]
    print(f"  truth shot {shot:.4g}, read {read:.4g}; estimate (joint fit of {estimate['frames']} frames):")
    for channel, pair in [*estimate["channels"].items(), ("all", estimate["all"])]:
        print(f"    {channel:>3}: shot {pair[0]:.4g} ({percent(pair[0], shot)}), ", end="")
        print(f"read {pair[1]:.4g} ({percent(pair[1], read)})")
    base = dict(steps=steps, time_budget=0, epsilon=1e-2)
    jobs = [("tagged", runs["tagged"], {}), ("untagged", runs["untagged"], {})]
    if unsized:
        from nerf import trainer

        p = train.prepare(runs["untagged"], train.TrainOptions(**base))
        cfg = trainer.sized(p.config, *trainer.field_size(p.space, p.data.cameras.width, p.data.cameras.height, None))
        fixed = {
            "resolution": cfg.resolution,
            "initial_resolution": cfg.initial_resolution,
            "field_options": cfg.field_options,
        }
        jobs.append(("untagged, field sized as without a noise model", runs["untagged"], fixed))
    results = {}
    for label, scene, settings in jobs:
        t0 = time.perf_counter()
        m = train.run(scene, train.TrainOptions(**base, trainer=settings), progress=False)
        f, d = m["figures"], m["decisions"]
        results[label] = f["heldout_psnr"]
        print(
            f"  {label}: held-out {f['heldout_psnr']:.2f} dB (noisy input {f['noisy_input_psnr']:.2f} dB), "
            f"field {d['field_resolution']['value']['colour']}: {d['field_resolution']['why']}; "
            f"{time.perf_counter() - t0:.0f} s"
        )
    print(f"  untagged − tagged: {results['untagged'] - results['tagged']:+.2f} dB; {load_average()}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, help="folder for the scenes (default: a temporary one)")
    parser.add_argument("--views", type=int, default=8, help="views of each accuracy scene")
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--skip-accuracy", action="store_true")
    parser.add_argument("--skip-train", action="store_true")
    parser.add_argument(
        "--unsized", action="store_true", help="also train with the field sized as without a noise model"
    )
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = args.root or Path(tmp)
        if not args.skip_accuracy:
            accuracy(root / "accuracy", args.views)
            speed()
        if not args.skip_train:
            end_to_end(root, args.steps, args.unsized)


if __name__ == "__main__":
    main()
