"""NeRF backend speed and accuracy against training time on a synthetic raw scene.

1. `--fields`: forward + backward throughput (samples/s) of the field encoders and of torch's
   `grid_sample` (TensoRF's own lookup), on random points.
2. Training the default configuration on the noisy raw Bayer data of `rawtool synth --preset
   demo` (or `--preset dark`), with the Bayer mask and the 4-pixel border mask, every 8th view
   held out: held-out PSNR against the clean ground truth (per-channel affine alignment in raw
   space, eqs. 29-30, then the §4.3 tonemap with the ground truth's 97th-percentile exposure,
   sRGB PSNR) every `--eval-every` training seconds, the PSNR of the noisy input itself
   (bilinear demosaic, same alignment and tonemap), the learned exposure gains when the scene
   has several shutter speeds, and the peak resident memory.

    python benchmarks/nerf_speed.py [--fields] [--preset demo] [--budget 180] [--threads 2]
                                    [--scene DIR] [--out DIR] [--set KEY=VALUE ...]

Timings depend on the machine's load (another job on a 2-core machine halves them or worse):
the script prints `uptime`'s load average with the figures.
"""

import argparse
import ast
import csv
import json
import os
import resource
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from nerf.losses import training_mask
from nerf.rays import make_cameras, ndc_space_for, pixel_centres, pixel_rays
from nerf.trainer import TrainConfig, TrainData, field_size, sized, train
from rawtool.io.images import read_exr, write_png
from rawtool.raw.align import align_raw, aligned_srgb_psnr, in_display_range, raw_to_display, truth_white
from rawtool.raw.cfa import demosaic_bilinear, parse_cfa
from rawtool.scene import Scene
from rawtool.stages import ingest, synth
from rawtool.stages.train import signal_to_noise


def load_average() -> str:
    return "load average " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


def make_scene(root: Path, preset: str) -> Path:
    if not (root / "ingest" / "bayer.npy").exists():
        scene = Scene(root)
        synth.run(scene, synth.config_for(preset), progress=False)
        ingest.run(scene, progress=False)
    return root


class Benchmark:
    """A synthetic scene split into training views and held-out views (every 8th)."""

    def __init__(self, root: Path, border: int = 4):
        gt = json.loads((root / "synth" / "gt" / "cameras.json").read_text())
        frames = json.loads((root / "ingest" / "frames.json").read_text())["frames"]
        views = gt["views"]
        cam = views[0]["camera"]
        self.width, self.height = cam["width"], cam["height"]
        cameras = make_cameras([v["camera"]["c2w"] for v in views],
                               [[v["camera"][k] for k in ("fx", "fy", "cx", "cy")] for v in views],
                               self.width, self.height)
        self.test = [i for i in range(len(views)) if i % 8 == 0]
        self.train = [i for i in range(len(views)) if i % 8]
        subset = lambda idx: make_cameras(cameras.c2w[idx], cameras.intrinsics[idx], self.width, self.height)  # noqa: E731
        bayer = torch.from_numpy(np.load(root / "ingest" / "bayer.npy"))
        saturated = torch.from_numpy(np.load(root / "ingest" / "saturated.npy"))
        ratio = torch.tensor([f["exposure_ratio"] for f in frames], dtype=torch.float32)
        shutter = torch.tensor([f["shutter_index"] for f in frames])
        several = len(set(shutter.tolist())) > 1
        self.pattern = parse_cfa(gt["cfa"])
        self.data = TrainData(subset(self.train), bayer[self.train],
                              training_mask(self.height, self.width, border, saturated[self.train]),
                              self.pattern.tolist(), ratio[self.train], shutter[self.train] if several else None)
        depth = [v["depth_range"] for v in views]
        self.space = ndc_space_for(cameras, 0.9 * min(d[0] for d in depth), 1.1 * max(d[1] for d in depth))
        self.test_cameras = subset(self.test)
        self.test_ratio = ratio[self.test]
        self.truth = [torch.from_numpy(read_exr(root / "synth" / "gt" / "linear" / f"view_{i:03d}.exr")[0])
                      for i in self.test]
        self.noisy = bayer[self.test]
        self.to_rgb = np.asarray(gt["raw_to_rgb"], dtype=np.float32)
        self.miscalibration = [v["miscalibration"] for v in views]
        self.noise_profile = frames[0]["metadata"].get("noise_profile")

    def srgb_psnr(self, raw_rgb, truth) -> float:
        """Affine-align camera RGB to the truth (eqs. 29-30), tonemap both alike, sRGB PSNR."""
        return aligned_srgb_psnr(np.asarray(raw_rgb, np.float32), np.asarray(truth, np.float32), self.to_rgb)

    def render(self, model, j: int) -> dict:
        pixels = torch.arange(self.height * self.width) + j * self.height * self.width
        image, u, v = pixel_centres(self.test_cameras, pixels)
        origins, dirs = pixel_rays(self.test_cameras, image, u, v)
        out = model.render_chunks(origins, dirs, self.test_ratio[image], None)
        return {k: x.reshape(self.height, self.width, -1) for k, x in out.items()}

    def heldout_psnr(self, model) -> float:
        return float(np.mean([self.srgb_psnr(self.render(model, j)["rgb"], t) for j, t in enumerate(self.truth)]))

    def contact_sheet(self, model, path: Path) -> None:
        """Held-out view 0: aligned render | truth above, depth (u) | opacity below, as a PNG."""
        out = self.render(model, 0)
        truth = self.truth[0].numpy()
        white = truth_white(truth, self.to_rgb)
        reference = raw_to_display(truth, self.to_rgb, white)
        fit = in_display_range(truth, self.to_rgb, white)
        render = raw_to_display(align_raw(out["rgb"].numpy(), truth, fit=fit), self.to_rgb, white)
        grey = lambda x: np.repeat(x.numpy(), 3, -1)  # noqa: E731
        sheet = np.concatenate([np.concatenate([render, reference], 1),
                                np.concatenate([grey(out["depth"]), grey(out["opacity"])], 1)])
        write_png(path, (np.clip(sheet, 0, 1) * 255 + 0.5).astype(np.uint8))

    def noisy_psnr(self) -> float:
        return float(np.mean([self.srgb_psnr(demosaic_bilinear(n, self.pattern).numpy(), t)
                              for n, t in zip(self.noisy, self.truth)]))


def field_throughput(n: int = 100_000, repeats: int = 3) -> None:
    """Samples/s of forward + backward for each encoder (density: 1 channel; colour: features)."""
    from nerf.fields import make_encoder
    points = torch.rand(n, 3) * 2 - 1
    configs = [("grid", (128, 96, 64), 1), ("vm", (256, 192, 128), 8), ("grid", (256, 192, 128), 12),
               ("vm", (256, 192, 128), 16), ("hash", (512, 512, 512), 16)]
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
    ap.add_argument("--scene", type=Path, help="an existing synthetic scene folder (after ingest)")
    ap.add_argument("--budget", type=float, default=180.0, help="training seconds")
    ap.add_argument("--eval-every", type=float, default=30.0, help="training seconds between held-out evaluations")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, help="training folder (default: a temporary one)")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="TrainConfig overrides")
    ap.add_argument("--no-train", action="store_true", help="only --fields")
    ap.add_argument("--png", type=Path, help="write a contact sheet of held-out view 0 here")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} threads, {load_average()}")
    if args.fields:
        field_throughput()
    if args.no_train:
        return
    with tempfile.TemporaryDirectory() as tmp:
        root = make_scene(args.scene or Path(tmp) / args.preset, args.preset)
        bench = Benchmark(root)
        print(f"scene {root}: {len(bench.train)} training views, {len(bench.test)} held out "
              f"({bench.width}×{bench.height}); noisy input: {bench.noisy_psnr():.2f} dB")
        overrides = {k: ast.literal_eval(v) for k, v in (s.split("=", 1) for s in args.set)}
        cfg = TrainConfig(time_budget=args.budget, steps=10**9, eval_every_s=args.eval_every)
        snr = signal_to_noise(bench.data.targets, bench.noise_profile)
        cfg = replace(sized(cfg, *field_size(bench.space, bench.width, bench.height, snr)), **overrides)
        print(f"SNR {snr:.1f}: colour grid {cfg.resolution}, density ratio {cfg.field_options['density_ratio']}")
        t0 = time.perf_counter()
        result = train(bench.data, bench.space, cfg, args.out or Path(tmp) / "train", evaluate=bench.heldout_psnr,
                       progress=lambda row: row["heldout_psnr"] and print(
                           f"  step {row['step']:>6}  {float(row['wall_s']):7.1f} s  held-out {row['heldout_psnr']} dB"
                           f"  train {row['train_psnr']} dB  samples/ray {row['samples_per_ray']}"
                           f"  occupied {row['occupied']}", flush=True), resume=False)
        print(f"trained {result.step} steps in {result.wall_s:.1f} s of training "
              f"({time.perf_counter() - t0:.1f} s with evaluations), {result.skipped_steps} skipped; "
              f"held-out {result.heldout_psnr:.2f} dB; {load_average()}")
        with open(result.checkpoint.with_name("metrics.csv"), newline="") as f:
            per_ray = np.mean([float(r["samples_per_ray"]) for r in csv.DictReader(f)])
        rays_per_s = result.step * cfg.batch_rays / result.wall_s
        print(f"throughput: {rays_per_s:.0f} rays/s, {rays_per_s * per_ray:.0f} samples/s "
              f"({per_ray:.1f} samples of nonzero weight per ray, mean over the run)")
        if result.model.exposure is not None:
            print("learned exposure gains per shutter:", result.model.exposure.gains().detach().numpy().round(4).tolist(),
                  "true:", sorted({tuple(m) for m in bench.miscalibration}))
        if args.png:
            bench.contact_sheet(result.model, args.png)
        print(f"peak memory {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
