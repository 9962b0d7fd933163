"""`rawtool train`: RawNeRF (or the LDR baseline) on an ingested, posed and bounded scene.

Reads the ingest, poses and bounds artifacts, holds out test views (every 8th, or named),
and runs `nerf.trainer.train` in the stage's temp folder so that an interrupted run resumes
from its last checkpoint. Decides, and records, only what the scene needs: exposure scaling
only with more than one shutter speed, the Bayer mask only for CFA data, the saturation mask
only when pixels saturated. Held-out PSNR is affine-aligned sRGB PSNR against the clean
ground truth when the scene has one (synthetic scenes), else against the noisy held-out frames.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field, fields

import numpy as np
import torch

from nerf import trainer
from nerf.views import render_view
from nerf.losses import training_mask
from nerf.rays import contracted_space_for, ndc_space_for
from rawtool.raw.align import aligned_srgb_psnr
from rawtool.raw.cfa import demosaic_bilinear
from rawtool.raw.tonemap import linear_rgb, tonemap
from rawtool.scene import Scene, StageWriter, fingerprint
from rawtool.stages.views import ground_truth, load_views, split

TRAIN_OPTIONS = ("steps", "time_budget", "device", "seed", "mode", "regulariser", "regulariser_weight",
                 "regulariser_anneal", "batch_rays", "eval_every_s", "checkpoint_every_s", "epsilon", "power")


@dataclass
class TrainOptions:
    """Options of `rawtool train` (the nerf TrainConfig fields it exposes, and the data split)."""

    steps: int = 3000
    time_budget: float | None = 150.0
    device: str = "cpu"
    seed: int = 0
    mode: str = "raw"
    regulariser: str = "weight_variance"
    regulariser_weight: float = 0.1
    regulariser_anneal: float = 0.0
    epsilon: float = 1e-3
    power: float = 1.0
    batch_rays: int = 2048
    eval_every_s: float = 30.0
    checkpoint_every_s: float = 30.0
    holdout_every: int = 8
    holdout: list = field(default_factory=list)
    border: int = 4
    eval_views: int = 3

    def train_config(self, space, width: int, height: int, snr: float | None = None) -> trainer.TrainConfig:
        """The trainer's configuration: these options, the field sized for the space, the
        image and the data's signal-to-noise ratio."""
        known = {f.name for f in fields(trainer.TrainConfig)}
        cfg = trainer.TrainConfig(**{k: getattr(self, k) for k in TRAIN_OPTIONS if k in known})
        return trainer.sized(cfg, *trainer.field_size(space, width, height, snr))


def signal_to_noise(frames: torch.Tensor, noise_profile) -> float | None:
    """Mean signal over its noise σ, x̄ / √(shot·x̄ + read), from the DNG NoiseProfile (first
    channel's pair); None without one."""
    if not noise_profile:
        return None
    shot, read = float(noise_profile[0]), float(noise_profile[1])
    mean = max(float(frames.float().mean()), 0.0)
    return mean / max(math.sqrt(shot * mean + read), 1e-12)


def stage_name(mode: str) -> str:
    """The stage folder of a run: `train` for RawNeRF, `train_ldr` for the LDR baseline (so
    the two can sit side by side for `rawtool eval`)."""
    return "train" if mode == "raw" else "train_ldr"


def run(scene: Scene, opts: TrainOptions, progress: bool = True) -> dict:
    """Train on the scene; returns the manifest (resuming an interrupted run of the same options)."""
    views = load_views(scene)
    ingest_m, bounds_m = scene.read_manifest("ingest"), scene.read_manifest("bounds")
    names, frame, cameras, pattern = views.names, views.frames, views.cameras, views.pattern
    train_idx, test_idx = split(names, opts.holdout_every, opts.holdout)
    linear = pattern is None
    h, w = views.bayer.shape[1:3]
    stack = torch.from_numpy(np.stack([views.noisy(i) for i in range(len(names))]))
    sat = torch.from_numpy(np.stack([np.asarray(views.saturated[f["index"]]) for f in frame]))
    if linear:
        sat = sat.any(-1)
    ratio, shutter, multi_exposure, raw_to_rgb = views.ratio, views.shutter, views.multi_exposure, views.raw_to_rgb

    if opts.mode == "ldr":
        # The LDR baseline: the postprocessed sRGB images, all at the reference frame's exposure.
        white = None
        targets = []
        for f, img in zip(frame, stack):
            rgb = linear_rgb(img, pattern, np.asarray(f["raw_to_rgb"])) / f["exposure_ratio"]
            srgb, white = tonemap(rgb, exposure=white)
            targets.append(srgb)
        targets = torch.stack(targets)
    else:
        targets = stack

    layout = views.layout
    space = ndc_space_for(cameras, views.near, views.far) if layout == "forward" else contracted_space_for(cameras)
    use_saturation = bool(sat.any())
    mask = training_mask(h, w, opts.border, sat if use_saturation else None)
    sel = torch.tensor(train_idx)
    data = trainer.TrainData(
        cameras=type(cameras)(cameras.c2w[sel], cameras.intrinsics[sel], cameras.distortion[sel], w, h),
        targets=targets[sel],
        mask=mask[sel] if mask.dim() == 3 else mask,
        pattern=pattern if (opts.mode == "raw" and not linear) else None,
        ratio=ratio[sel] if multi_exposure and opts.mode == "raw" else None,
        shutter=shutter[sel] if multi_exposure and opts.mode == "raw" else None,
    )

    truths = {i: ground_truth(scene, names[i]) for i in test_idx[: opts.eval_views]}
    against = "clean ground truth (synth)" if all(t is not None for t in truths.values()) else "noisy held-out frames"

    def reference(i):
        if truths[i] is not None:
            return truths[i]
        x = stack[i]
        return (x if linear else demosaic_bilinear(x, pattern)).numpy()

    def evaluate(model) -> float:
        scores = []
        for i in truths:
            pred = render_view(model, cameras, i, ratio=ratio[i] if data.ratio is not None else None,
                               shutter=shutter[i] if data.shutter is not None else None)
            if opts.mode == "ldr":
                truth, _ = tonemap(reference(i) @ raw_to_rgb.T.astype(np.float32) / float(ratio[i]))
                scores.append(aligned_srgb_psnr(pred, truth.numpy(), None))
            else:
                scores.append(aligned_srgb_psnr(pred, reference(i), raw_to_rgb))
        return float(np.mean(scores))

    snr = signal_to_noise(stack[train_idx], frame[0]["metadata"].get("noise_profile"))
    train_config = opts.train_config(space, w, h, snr)
    config = {**asdict(opts), "train_config": asdict(train_config)}
    upstream = [scene.stage_dir(s) / "manifest.json" for s in ("ingest", "poses", "bounds")]
    run_key = json.dumps({"config": config, "inputs": [fingerprint(p)["sha256"] for p in upstream]}, sort_keys=True)
    with StageWriter(scene, stage_name(opts.mode), config, resume_key=run_key) as wr:
        wr.record_inputs(upstream)
        wr.decide("exposure_scaling", data.ratio is not None,
                  ingest_m["decisions"]["exposure_scaling"]["why"] if opts.mode == "raw"
                  else "LDR baseline: targets already tonemapped at one exposure")
        wr.decide("bayer_mask", data.pattern is not None,
                  "loss on the measured CFA channel only (§6.2)" if data.pattern is not None
                  else ("linear DNG: all three channels measured" if linear else "LDR baseline on sRGB images"))
        wr.decide("saturation_mask", use_saturation,
                  f"{int(sat.sum())} saturated pixels left out of the loss" if use_saturation
                  else "no saturated pixels: no mask needed")
        wr.decide("space", layout, f"{bounds_m['decisions']['normalisation']['why']}")
        coarse = snr is not None and snr < trainer.LOW_SNR
        wr.decide("field_resolution", {"colour": list(train_config.resolution),
                                       "density_ratio": train_config.field_options.get("density_ratio")},
                  "no NoiseProfile: colour at the image's resolution" if snr is None else
                  f"SNR {snr:.1f} < {trainer.LOW_SNR:g}: a coarser colour grid that averages the noise" if coarse
                  else f"SNR {snr:.1f}: colour at the image's resolution")
        wr.decide("holdout", [names[i] for i in test_idx],
                  "named views" if opts.holdout else f"every {opts.holdout_every}th view")
        wr.decide("heldout_reference", against, f"held-out PSNR: affine-aligned (eqs. 29-30) sRGB against the {against}")
        resumed = wr.resumed and (wr.dir() / trainer.CHECKPOINT).is_file()
        bar = _progress_bar(opts, progress)
        t0 = time.perf_counter()
        result = trainer.train(data, space, train_config, wr.dir(), evaluate=evaluate,
                               progress=bar.update if bar else None)
        if bar:
            bar.close()
        noisy = [aligned_srgb_psnr((stack[i] if linear else demosaic_bilinear(stack[i], pattern)).numpy(),
                                   truths[i], raw_to_rgb) for i in truths if truths[i] is not None]
        wr.decide("resumed", resumed, "continued from the checkpoint of an interrupted run" if resumed
                  else "a fresh run")
        wr.timings["train_s"] = round(result.wall_s, 2)
        wr.timings["stage_s"] = round(time.perf_counter() - t0, 2)
        wr.figures.update({
            "steps": result.step, "train_seconds": round(result.wall_s, 1),
            "heldout_psnr": result.heldout_psnr, "noisy_input_psnr": float(np.mean(noisy)) if noisy else None,
            "skipped_steps": result.skipped_steps, "train_views": len(train_idx), "test_views": len(test_idx),
        })
        if result.skipped_steps:
            wr.warn(f"the NaN guard skipped {result.skipped_steps} steps")
        return wr.commit()


class _Bar:
    """A tqdm bar fed by the trainer's metrics rows."""

    def __init__(self, total: int, desc: str):
        from tqdm import tqdm

        self.bar = tqdm(total=total, desc=desc, unit="step", disable=None, leave=False)

    def update(self, row: dict) -> None:
        self.bar.n = int(row["step"])
        psnr = row.get("heldout_psnr")
        # The trainer's metrics rows hold formatted strings (the CSV's cells).
        self.bar.set_postfix(loss=f"{float(row['loss']):.3g}", train_psnr=f"{float(row['train_psnr']):.1f}",
                             heldout=f"{float(psnr):.1f}" if psnr not in (None, "") else "-", refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        self.bar.close()


def _progress_bar(opts: TrainOptions, enabled: bool):
    return _Bar(opts.steps, "train") if enabled else None
