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
import time
from dataclasses import asdict, dataclass, field, fields

import numpy as np
import torch

from nerf import trainer
from nerf.views import render_view
from nerf.losses import training_mask
from nerf.rays import colmap_camera, contracted_space_for, make_cameras, ndc_space_for
from rawtool.errors import RawtoolError
from rawtool.io.images import read_exr
from rawtool.raw.align import aligned_srgb_psnr
from rawtool.raw.cfa import demosaic_bilinear
from rawtool.raw.tonemap import linear_rgb, tonemap
from rawtool.scene import Scene, StageWriter, fingerprint

TRAIN_OPTIONS = ("steps", "time_budget", "device", "seed", "mode", "regulariser", "regulariser_weight",
                 "regulariser_anneal", "batch_rays", "eval_every_s", "checkpoint_every_s")


@dataclass
class TrainOptions:
    """Options of `rawtool train` (the nerf TrainConfig fields it exposes, and the data split)."""

    steps: int = 3000
    time_budget: float | None = 150.0
    device: str = "cpu"
    seed: int = 0
    mode: str = "raw"
    regulariser: str = "weight_variance"
    regulariser_weight: float = 1e-2
    regulariser_anneal: float = 0.0
    batch_rays: int = 4096
    eval_every_s: float = 30.0
    checkpoint_every_s: float = 30.0
    holdout_every: int = 8
    holdout: list = field(default_factory=list)
    border: int = 4
    eval_views: int = 3

    def train_config(self) -> trainer.TrainConfig:
        known = {f.name for f in fields(trainer.TrainConfig)}
        return trainer.TrainConfig(**{k: getattr(self, k) for k in TRAIN_OPTIONS if k in known})


def split(names: list[str], every: int, named: list[str]) -> tuple[list[int], list[int]]:
    """(train, test) indices: the named views, else every `every`-th view (0, 8, 16, …)."""
    test = [i for i, n in enumerate(names) if n in set(named)] if named else list(range(0, len(names), every))
    unknown = set(named) - set(names)
    if unknown:
        raise RawtoolError(f"--holdout: no registered view named {sorted(unknown)[0]!r}")
    train = [i for i in range(len(names)) if i not in set(test)]
    if not train:
        raise RawtoolError("every view is held out; hold out fewer (--holdout-every, --holdout)")
    return train, test


def _cameras(poses: dict, views: list[dict], width: int, height: int):
    cam = poses["camera"]
    params = {"SIMPLE_PINHOLE": ["fx", "cx", "cy"], "PINHOLE": ["fx", "fy", "cx", "cy"],
              "SIMPLE_RADIAL": ["fx", "cx", "cy", "k1"], "RADIAL": ["fx", "cx", "cy", "k1", "k2"],
              "OPENCV": ["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"]}[cam["model"]]
    intr, dist = colmap_camera(cam["model"], [cam[p] for p in params])
    # Intrinsics are in pixels of the images COLMAP read; the raw frames may be larger or binned.
    sx, sy = width / cam["width"], height / cam["height"]
    intr = [intr[0] * sx, intr[1] * sy, intr[2] * sx, intr[3] * sy]
    c2w = np.stack([np.asarray(v["c2w"]) for v in views])
    return make_cameras(c2w, np.tile(intr, (len(views), 1)), width, height, np.tile(dist, (len(views), 1)))


def _ground_truth(scene: Scene, name: str):
    path = scene.artifact("synth", "linear", view=name)
    return read_exr(path)[0] if path.is_file() else None


def run(scene: Scene, opts: TrainOptions, progress: bool = True) -> dict:
    """Train on the scene; returns the manifest (resuming an interrupted run of the same options)."""
    bayer, saturated, frames, ingest_m = scene.load_ingest()
    scene.require("poses")
    bounds_m = scene.require("bounds")
    poses = json.loads(scene.artifact("poses", "cameras").read_text())
    bounds = json.loads(scene.artifact("bounds", "bounds").read_text())
    by_name = {f["name"]: f for f in frames}
    views = [v for v in poses["views"] if v["name"] in by_name]
    if len(views) < 2:
        raise RawtoolError(f"{scene.artifact('poses', 'cameras')}: fewer than 2 posed views match "
                           f"the ingested frames; rerun `rawtool poses {scene.root}`")
    names = [v["name"] for v in views]
    train_idx, test_idx = split(names, opts.holdout_every, opts.holdout)
    linear = bayer.ndim == 4
    h, w = bayer.shape[1:3]
    cameras = _cameras(poses, views, w, h)
    frame = [by_name[n] for n in names]
    stack = torch.from_numpy(np.stack([np.asarray(bayer[f["index"]]) for f in frame]))
    sat = torch.from_numpy(np.stack([np.asarray(saturated[f["index"]]) for f in frame]))
    if linear:
        sat = sat.any(-1)
    pattern = None if linear else tuple(map(tuple, frame[0]["metadata"]["cfa_pattern"]))
    ratio = torch.tensor([f["exposure_ratio"] for f in frame])
    shutter = torch.tensor([f["shutter_index"] for f in frame])
    multi_exposure = bool(ingest_m["decisions"]["exposure_scaling"]["value"])
    raw_to_rgb = np.asarray(frame[0]["raw_to_rgb"])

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

    layout = bounds["normalisation"]["layout"]
    near, far = bounds["scene"]["near"], bounds["scene"]["far"]
    space = ndc_space_for(cameras, near, far) if layout == "forward" else contracted_space_for(cameras)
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

    truths = {i: _ground_truth(scene, names[i]) for i in test_idx[: opts.eval_views]}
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

    config = {**asdict(opts), "train_config": asdict(opts.train_config())}
    upstream = [scene.stage_dir(s) / "manifest.json" for s in ("ingest", "poses", "bounds")]
    run_key = json.dumps({"config": config, "inputs": [fingerprint(p)["sha256"] for p in upstream]}, sort_keys=True)
    with StageWriter(scene, "train", config, resume_key=run_key) as wr:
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
        wr.decide("holdout", [names[i] for i in test_idx],
                  "named views" if opts.holdout else f"every {opts.holdout_every}th view")
        wr.decide("heldout_reference", against, f"held-out PSNR: affine-aligned (eqs. 29-30) sRGB against the {against}")
        resumed = wr.resumed and (wr.dir() / trainer.CHECKPOINT).is_file()
        bar = _progress_bar(opts, progress)
        t0 = time.perf_counter()
        result = trainer.train(data, space, opts.train_config(), wr.dir(), evaluate=evaluate,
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
        self.bar.set_postfix(loss=f"{row['loss']:.3g}", train_psnr=f"{row['train_psnr']:.1f}",
                             heldout=f"{psnr:.1f}" if psnr not in (None, "") else "-", refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        self.bar.close()


def _progress_bar(opts: TrainOptions, enabled: bool):
    return _Bar(opts.steps, "train") if enabled else None
