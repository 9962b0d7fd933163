"""NeRF backend speed and accuracy against training time on a synthetic raw scene.

1. `--fields`: forward + backward throughput (samples/s) of the field encoders and of torch's
   `grid_sample` (TensoRF's own lookup), on random points.
2. `rawtool train` itself (the stage's `run`, the same call as the command line) on the noisy
   raw data of `rawtool synth --preset demo --true-poses` (or `--preset dark`): its true
   cameras are shipped as `poses_bounds.npy`, which `poses` reads instead of running COLMAP.
   Held-out PSNR against the clean ground truth (affine-aligned sRGB, eqs. 29-30) every
   `--eval-every` training seconds (all of them: `eval_overhead` 0), the noisy input's PSNR,
   throughput, the learned exposure gains when the scene has several shutter speeds, and the
   peak resident memory.

    python benchmarks/nerf_speed.py [--fields] [--preset demo] [--budget 180] [--threads 2]
                                    [--scene DIR] [--set KEY=VALUE ...]

Timings depend on the machine's load (another job on a 2-core machine halves them or worse):
the script prints `uptime`'s load average with the figures.
"""

import argparse
import csv
import json
import os
import resource
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from rawtool.scene import Scene
from rawtool.stages import bounds, ingest, poses, synth, train


def load_average() -> str:
    return "load average " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


def make_scene(root: Path, preset: str) -> Scene:
    """synth --true-poses → ingest → poses (reads the true poses) → bounds, unless already done."""
    scene = Scene(root)
    if scene.read_manifest("bounds") is None:
        synth.run(scene, synth.SynthOptions(preset=preset, true_poses=True, force=True), progress=False)
        ingest.run(scene, progress=False)
        poses.run(scene, progress=False)
        bounds.run(scene)
    return scene


def field_throughput(n: int = 100_000, repeats: int = 3) -> None:
    """Samples/s of forward + backward for each encoder (density: 1 channel; colour: features)."""
    from nerf.fields import make_encoder

    points = torch.rand(n, 3) * 2 - 1
    configs = [
        ("grid", (128, 96, 64), 1),
        ("vm", (256, 192, 128), 8),
        ("grid", (256, 192, 128), 12),
        ("vm", (256, 192, 128), 16),
        ("hash", (512, 512, 512), 16),
    ]
    for name, res, components in configs:
        encoder = make_encoder(name, res, components)
        encoder(points).sum().backward()
        t0 = time.perf_counter()
        for _ in range(repeats):
            encoder(points).sum().backward()
        dt = (time.perf_counter() - t0) / repeats
        print(f"  {name:5s} {str(res):16s} {encoder.out_features:3d} features: {n / dt / 1e3:8.0f}k samples/s")
    planes = torch.randn(3, 1, 48, 256, 256, requires_grad=True)
    lines = torch.randn(3, 1, 48, 256, 1, requires_grad=True)

    def grid_sample_vm():
        out = 0
        for i, (a, b, c) in enumerate(((0, 1, 2), (0, 2, 1), (1, 2, 0))):
            f = torch.nn.functional.grid_sample(planes[i], points[:, [a, b]].view(1, -1, 1, 2), align_corners=True)
            g = torch.stack([torch.zeros(n), points[:, c]], -1).view(1, -1, 1, 2)
            out = out + f * torch.nn.functional.grid_sample(lines[i], g, align_corners=True)
        return out

    grid_sample_vm().sum().backward()
    t0 = time.perf_counter()
    grid_sample_vm().sum().backward()
    print(f"  grid_sample VM (256², 48 features): {n / (time.perf_counter() - t0) / 1e3:8.0f}k samples/s")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fields", action="store_true", help="measure the field encoders' throughput first")
    ap.add_argument("--preset", default="demo", help="rawtool synth preset (demo, dark)")
    ap.add_argument("--scene", type=Path, help="a scene folder to use (made there when it has no bounds yet)")
    ap.add_argument("--budget", type=float, default=180.0, help="training seconds")
    ap.add_argument("--eval-every", type=float, default=30.0, help="training seconds between held-out evaluations")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="train options or TrainConfig fields, as `rawtool train --set`",
    )
    ap.add_argument("--no-train", action="store_true", help="only --fields")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} threads, {load_average()}")
    if args.fields:
        field_throughput()
    if args.no_train:
        return
    with tempfile.TemporaryDirectory() as tmp:
        scene = make_scene(args.scene or Path(tmp) / args.preset, args.preset)
        settings = train.parse_settings(args.set)
        own = {k: settings.pop(k) for k in list(settings) if k in train.TrainOptions.__dataclass_fields__}
        every = {"eval_overhead": 0.0}  # every point of the curve, whatever its scoring costs
        opts = train.TrainOptions(
            **{"steps": 10**9, "time_budget": args.budget, "eval_every_s": args.eval_every, **own},
            trainer={**every, **settings},
        )
        t0 = time.perf_counter()
        m = train.run(scene, opts, progress=False)
        f, d = m["figures"], m["decisions"]
        print(
            f"scene {scene.root}: {f['train_views']} training views, {f['test_views']} held out; "
            f"noisy input: {f['noisy_input_psnr']:.2f} dB; field {d['field_resolution']['value']} "
            f"({d['field_resolution']['why']})"
        )
        with open(scene.artifact("train", "metrics"), newline="") as fh:
            rows = list(csv.DictReader(fh))
        for r in rows:
            if r["heldout_psnr"]:
                print(
                    f"  step {r['step']:>6}  {float(r['wall_s']):7.1f} s  held-out {r['heldout_psnr']} dB"
                    f"  train {r['train_psnr']} dB  samples/ray {r['samples_per_ray']}  occupied {r['occupied']}"
                )
        print(
            f"trained {f['steps']} steps in {f['train_seconds']:.1f} s of training "
            f"({time.perf_counter() - t0:.1f} s with evaluations), {f['skipped_steps']} skipped; "
            f"held-out {f['heldout_psnr']:.2f} dB; {load_average()}"
        )
        per_ray = np.mean([float(r["samples_per_ray"]) for r in rows])
        cfg = m["config"]["train_config"]
        rays_per_s = f["steps"] * cfg["batch_rays"] / f["train_seconds"]
        print(
            f"throughput: {rays_per_s:.0f} rays/s, {rays_per_s * per_ray:.0f} samples/s "
            f"({per_ray:.1f} samples of nonzero weight per ray, mean over the run)"
        )
        from nerf.trainer import load_model

        model = load_model(scene.artifact("train", "checkpoint"))
        if model.exposure is not None:
            truth = json.loads(scene.artifact("synth", "cameras").read_text())["views"]
            print(
                "learned exposure gains per shutter:",
                model.exposure.gains().detach().numpy().round(4).tolist(),
                "true:",
                sorted({tuple(v["miscalibration"]) for v in truth}),
            )
        print(f"peak memory {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
