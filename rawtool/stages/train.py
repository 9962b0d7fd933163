"""`rawtool train`: RawNeRF (or the LDR baseline) on an ingested, posed and bounded scene.

Reads the ingest, poses and bounds records, holds out test views (every 8th, or named), and
runs `nerf.trainer.train` in the stage's temp folder so that an interrupted run resumes from
its last checkpoint. Decides, and records, only what the scene needs: exposure scaling only
with more than one shutter speed, the Bayer mask only for CFA data, the saturation mask only
when pixels saturated. Held-out PSNR is affine-aligned sRGB PSNR against the clean ground
truth when the scene has one (synthetic scenes), else against the noisy held-out frames.
`prepare` builds the training data for this stage, for the benchmarks and for the tests: one
data path. torch and nerf are imported where used, so that the declaration loads fast.

Data-parallel training (`nerf.distributed`): under torchrun (`torchrun --nproc-per-node N -m
rawtool train SCENE`, across machines with a shared scene folder) every rank prepares the data
and trains; rank 0 alone writes the stage folder, and tells the others where its checkpoint
is. `--nproc N` starts the N ranks on this machine with torchrun's own launcher.
"""

from __future__ import annotations

import ast
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields, replace
from typing import ClassVar

import numpy as np

from nerf.config import EPSILON, POWER, RGB_LOSSES, TrainConfig, default_regulariser_weight
from rawtool import locks
from rawtool.declare import Options, Record, Stage, option
from rawtool.errors import RawtoolError
from rawtool.scene import Scene, StageWriter, fingerprint, manifests_input

MODES = ("raw", "ldr")


def parse_settings(items) -> dict:
    """`--set KEY=VALUE` values (Python literals) → {TrainConfig field: value}."""
    out = {}
    for item in items:
        key, eq, value = item.partition("=")
        if not eq:
            raise RawtoolError(f"--set {item!r}: expected KEY=VALUE, e.g. samples_per_ray=64")
        try:
            out[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            out[key] = value
    return out


def _same_kind(value, default) -> bool:
    """A `--set` value fits a TrainConfig field of this default (an int where a float is due)."""
    if isinstance(default, bool) or default is None:
        return isinstance(value, bool) or default is None
    if isinstance(default, float):
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if isinstance(default, (tuple, list)):
        return isinstance(value, (tuple, list))
    return isinstance(value, type(default)) and not isinstance(value, bool)


def interval(default: float, between: str, flag: str):
    """An option of training seconds between two events (> 0)."""
    return option(default, f"Training seconds between {between}.", min=0, min_open=True, flags=(flag,))


# Pixels per held-out view scored during training (larger views are scored at 1/k size, `eval_factor`).
EVAL_PIXELS = 65536


@dataclass
class TrainOptions(Options):
    """Options of `rawtool train`: the training run's main settings (defaults from the nerf
    `TrainConfig`: one source) and the data split; `trainer` sets any other TrainConfig field."""

    steps: int = option(
        TrainConfig.steps, "Training steps (the schedule's length; with --time-budget, whichever ends first).", min=1
    )
    # The command line trains for a time; the backend's default is steps only (the reproducible run).
    time_budget: float = option(150.0, "Seconds of training; the schedule ends with the budget (0: steps only).", min=0)
    device: str = option(TrainConfig.device, "Torch device.", choices=("cpu", "cuda"))
    seed: int = option(TrainConfig.seed, "Random seed (reproducible with --time-budget 0).")
    mode: str = option(
        TrainConfig.mode,
        "raw: RawNeRF on the raw data; ldr: the LDR-NeRF baseline on postprocessed sRGB images (into train_ldr/).",
        choices=MODES,
    )
    regulariser: str = option(
        TrainConfig.regulariser,
        "Weight regulariser (supplement §3.2).",
        choices=("weight_variance", "distortion", "none"),
    )
    regulariser_weight: float | None = option(
        TrainConfig.regulariser_weight,
        "Its weight relative to the rendering loss [default: 0.1 raw, 0.01 ldr, whose sRGB loss is ~10× smaller].",
        min=0,
    )
    regulariser_anneal: float = option(
        TrainConfig.regulariser_anneal,
        "Fraction of training over which the weight ramps 0 → 1 (0: constant).",
        min=0,
        max=1,
    )
    loss: str = option(
        TrainConfig.loss,
        "Raw mode's rendering loss: reweighted_l2 (eq. 3, the paper's) or a §3.3 alternative: reweighted_l1, "
        "l2, l1, log_l2 (log tone curve, then L2), srgb_l2 (unclipped sRGB curve, then L2), nll (Gaussian "
        "likelihood of the noise model: shot/read from the DNG NoiseProfile or ingest's estimate).",
        choices=RGB_LOSSES,
    )
    epsilon: float = option(
        EPSILON,
        "ε of the reweighted loss's weight (sg(ŷ) + ε)^-p (eq. 18); 1e-2 helped the dark preset, not darker data.",
        min=0,
        min_open=True,
    )
    power: float = option(POWER, "p of that weight (eq. 18).", min=0)
    demosaic: bool = option(
        False,
        "Raw mode on CFA data: supervise all three channels of the bilinearly demosaicked frames instead of "
        "the measured channel only (the Bayer mask of §6.2; supplement Fig. 6's comparison).",
    )
    ldr_source: str = option(
        "pipeline",
        "--mode ldr targets: pipeline (the raw frames postprocessed by §4.3, one exposure) or jpeg (the "
        "scene's camera JPEGs in images/, as a standard NeRF would use; supplement Fig. 5).",
        choices=("pipeline", "jpeg"),
    )
    batch_rays: int = option(TrainConfig.batch_rays, "Rays per training step.", min=1)
    eval_every_s: float = interval(
        TrainConfig.eval_every_s,
        f"held-out evaluations (or more: they may take {TrainConfig.eval_overhead:.0%} of the run, "
        "`--set eval_overhead`)",
        "--eval-every",
    )
    checkpoint_every_s: float = interval(
        TrainConfig.checkpoint_every_s,
        "checkpoints (an interrupted run resumes from the last; or more: they may take "
        f"{TrainConfig.checkpoint_overhead:.0%} of the run, `--set checkpoint_overhead`)",
        "--checkpoint-every",
    )
    holdout_every: int = option(8, "Hold out every N-th view.", min=2)
    holdout: tuple[str, ...] = option((), "Hold out this view (repeatable; overrides --holdout-every).")
    border: int = option(4, "Pixels left out of the loss at each image border.", min=0)
    downscale: int = option(
        1,
        "Train on the frames binned F× (Bayer-block binning, as `ingest --downscale`: noise ÷ F², intrinsics "
        "scaled); held-out views are still scored against the full-size references.",
        min=1,
    )
    eval_views: int = option(3, "Held-out views scored during training (the first N).", min=1)
    eval_pixels: int = option(
        EVAL_PIXELS,
        "Held-out views are scored during training at 1/k size with at most this many pixels "
        "(k×k block means of the references; 0: full size, as `rawtool eval`).",
        min=0,
    )
    nproc: int = option(
        1,
        "Processes training together on this machine (DDP: each renders 1/N of every batch; one per GPU "
        "with --device cuda), as `torchrun --nproc-per-node N -m rawtool train` would start them.",
        min=1,
    )
    trainer: dict = option(
        {},
        "Any other nerf TrainConfig field, e.g. samples_per_ray=64 (repeatable; Python literals).",
        flags=("--set",),
        metavar="KEY=VALUE",
        parse=parse_settings,
    )

    def __post_init__(self):
        super().__post_init__()
        known, own = {f.name for f in fields(TrainConfig)}, {f.name for f in fields(TrainOptions)}
        for key in self.trainer:
            if key not in known:
                raise RawtoolError(f"--set {key}: not a TrainConfig field; see nerf/config.py")
            if key in own:
                raise RawtoolError(f"--set {key}: use --{key.replace('_', '-')}")
            if not _same_kind(self.trainer[key], getattr(TrainConfig(), key)):
                kind = type(getattr(TrainConfig(), key)).__name__
                raise RawtoolError(f"--set {key}={self.trainer[key]!r}: expected {kind}, as its default")

    def train_config(self, space, width: int, height: int, snr: float | None, noise=None) -> TrainConfig:
        """The trainer's configuration: these options, fitted to the space, the image and the
        data's signal-to-noise ratio (`trainer.for_data`: the field's size, the averaging), the
        noise model's (shot, read) in raw mode (the nll loss, the exposure weighting), then the
        `trainer` settings."""
        from nerf import trainer

        shared = {f.name for f in fields(TrainConfig)} & {f.name for f in fields(TrainOptions)}
        cfg = TrainConfig(**{k: getattr(self, k) for k in shared})
        cfg = replace(cfg, time_budget=self.time_budget or None)
        if noise and self.mode == "raw":
            cfg = replace(cfg, noise=tuple(float(v) for v in noise))
        return replace(trainer.for_data(cfg, space, width, height, snr), **self.trainer)


@dataclass
class TrainOutput(Record):
    """What `train` hands on: the run's mode and its held-out views (render, eval, defocus)."""

    stage: ClassVar[str] = "train"
    mode: str
    holdout: list
    steps: int
    heldout_psnr: float | None
    heldout_reference: str  # what held-out PSNR is measured against


def stage_name(mode: str) -> str:
    """The stage folder of a run: `train` for RawNeRF, `train_ldr` for the LDR baseline (so
    the two can sit side by side for `rawtool eval`)."""
    return "train" if mode == "raw" else "train_ldr"


def camera_jpeg(scene: Scene, name: str, width: int, height: int) -> np.ndarray:
    """The camera image images/NAME.jpg (or .png, .heic) as stored, sRGB float32 H×W×3 for
    `--ldr-source jpeg`; one line naming the file when it is missing or of another size than
    the raw frames."""
    from rawtool.io.images import read_photo

    path = next((p for p in scene.image_files() if p.stem == name), None)
    if path is None:
        raise RawtoolError(f"{scene.images_dir / name}.jpg: no camera JPEG for this view; use --ldr-source pipeline")
    rgb = read_photo(path)
    if rgb.shape[:2] != (height, width):
        raise RawtoolError(
            f"{path}: {rgb.shape[1]}×{rgb.shape[0]}, the raw frames are {width}×{height}; "
            "resize the JPEGs or use --ldr-source pipeline"
        )
    return rgb.astype(np.float32)


def signal_to_noise(level: float, noise_profile) -> float | None:
    """The mean signal x̄ (`level`) over its noise σ, x̄ / √(shot·x̄ + read), from the scene's
    (shot, read) (`IngestOutput.noise_profile`: the DNG NoiseProfile, or the estimate from the
    data); None without one."""
    if not noise_profile:
        return None
    shot, read = float(noise_profile[0]), float(noise_profile[1])
    mean = max(float(level), 0.0)
    return mean / max(math.sqrt(shot * mean + read), 1e-12)


# -- reasons: what each decision says, as small pure functions -------------------------------
def exposure_reason(mode: str, multi_exposure: bool) -> str:
    if mode == "ldr":
        return "LDR baseline: targets already tonemapped at one exposure"
    return (
        "several shutter speeds: each view rendered at its exposure ratio, per-shutter gains learned (§4.4)"
        if multi_exposure
        else "one shutter speed: no exposure scaling"
    )


def exposure_weighting_reason(cfg: TrainConfig, multi_exposure: bool, fastest: float = 1.0) -> str:
    """Why each value is (or is not) weighted by its frame's precision (`losses.exposure_weight`);
    `fastest` is the smallest exposure ratio."""
    if not multi_exposure or cfg.mode == "ldr":
        return "one exposure: every frame weighted alike"
    if cfg.loss == "nll":
        return "the nll loss weighs each value by the noise model itself"
    if not cfg.noise:
        return "no noise model (no NoiseProfile tag, no estimate from the data): every frame weighted alike"
    if not cfg.exposure_weighting:
        return "off (--set exposure_weighting=False): every frame weighted alike"
    return (
        "several shutter speeds: each value weighted by its frame's precision, r·(shot·ŷ + r·read)/(shot·ŷ + read) "
        f"for exposure ratio r (the fastest frames: {fastest * fastest:.3g} read-limited to {fastest:.3g} "
        "shot-limited; on a dark 360° capture at 1/30 and 1/120 s 17.05 dB against 13.34 unweighted)"
    )


def bayer_mask_reason(mode: str, linear: bool, demosaic: bool = False) -> str:
    if mode == "ldr":
        return "LDR baseline on sRGB images"
    if demosaic and not linear:
        return "--demosaic: all three channels of the bilinearly demosaicked frames supervised (Fig. 6), no mask"
    return "linear DNG: all three channels measured" if linear else "loss on the measured CFA channel only (§6.2)"


def regulariser_reason(cfg: TrainConfig, opts: TrainOptions) -> str:
    if cfg.regulariser == "none":
        return "no weight regulariser (--regulariser none)"
    if opts.regulariser_weight is not None:
        return f"{cfg.regulariser}, weight {opts.regulariser_weight:g} (--regulariser-weight)"
    weight = default_regulariser_weight(cfg.mode, cfg.loss)
    loss = "sRGB L2" if cfg.mode == "ldr" else cfg.loss
    return (
        f"{cfg.regulariser}, weight {weight:g}, the default for {cfg.mode} mode's {loss}: relative to the "
        "rendering loss (RawNeRF's reweighted L2 ~10× the LDR baseline's sRGB L2, and the raw mode's srgb_l2)"
    )


def saturation_reason(saturated: int) -> str:
    return f"{saturated} saturated pixels left out of the loss" if saturated else "no saturated pixels: no mask needed"


def field_reason(
    snr: float | None,
    low_snr: float,
    settings: dict,
    noise_model: str | None = None,
    tv: float = 0.0,
    layout: str = "forward",
) -> str:
    """Why the field has its size; `noise_model` says where the SNR's noise came from (ingest's
    `noise_model`: the NoiseProfile tag or the estimate from the data); `tv` the total-variation
    weight on the grids (`nerf.trainer.field_size` gives LOW_SNR_TV to noisy data)."""
    if "resolution" in settings:
        return "set by --set resolution=…"
    if layout == "forward":
        cap = "x, y at the image's pixels (longest side ≤ 256: 504 px gained 0.1 dB on fern for 1.4× the step time)"
        coarse_z = ", 16 in disparity"
    else:
        cap = "256³ over the contracted cube, density 128³ (on the 360 preset +1 dB over 128³ at 1000 steps)"
        coarse_z = ""
    if snr is None:
        return f"no NoiseProfile tag and no noise estimated from the data: colour {cap}"
    source = f" (noise: {noise_model})" if noise_model else ""
    if snr < low_snr:
        return (
            f"SNR {snr:.1f}{source} < {low_snr:g}: colour {cap}{coarse_z}, total variation {tv:g} on both"
            " grids to average the noise (on dark fern +0.85 dB over a 4× coarser colour grid)"
        )
    return f"SNR {snr:.1f}{source}: colour {cap}"


def averaging_reason(cfg: TrainConfig, snr: float | None, low_snr: float, settings: dict) -> str:
    """The `averaging` decision's why (`nerf.trainer.average_from` decides by the SNR)."""
    if cfg.average_from is not None:
        why = (
            f"the mean of the iterates from {100 * cfg.average_from:g} % of the run on: Adam's last steps jitter "
            "with the noise of the rays each vertex saw last (after 180 s: dark fern +0.2 dB, a dark 360° "
            "capture +0.7, the dark preset +1.2)"
        )
    elif snr is None or snr < low_snr:
        why = "the last iterate"
    else:
        why = f"the last iterate: SNR {snr:.1f} ≥ {low_snr:g}, little noise to average"
    return why + set_by_hand(("average_from",), settings)


def set_by_hand(keys, settings: dict) -> str:
    """The suffix naming which of a decision's `keys` `--set` overrode ("" when none)."""
    set_here = sorted(k for k in keys if k in settings)
    return f"; {', '.join(set_here)} set by --set" if set_here else ""


def sampling_reason(layout: str, settings: dict) -> str:
    """The `sampling` decision's why; the 360° figures are `trainer.SAMPLING_360`'s."""
    from nerf.trainer import SAMPLING_360 as s

    if layout == "forward":
        return "NDC: samples uniform in disparity, culled by the occupancy grid"
    return (
        f"360°: {s['samples_per_ray']} samples uniform in the contracted distance between the scene's bounds, "
        f"culled by a {s['occupancy_resolution'][0]}³ occupancy grid, then {s['importance_samples']} more drawn "
        f"from their weights (on the 360 preset +1.8 dB at 1000 steps; half of 64 + 32, +1.2 dB after 180 s "
        "by training more steps); cells culled below "
        f"{100 * s['occupancy_alpha']:g} % opacity per sample, not NDC's 1 % (which culled the far wall of the "
        "360 preset before it formed: +2.6 dB at 470 steps)" + set_by_hand(s, settings)
    )


def learning_rate_reason(layout: str, settings: dict) -> str:
    """The `learning_rate` decision's why; the 360° rates are `trainer.LR_360`'s."""
    from nerf.trainer import LR_360

    ndc = f"{TrainConfig.lr_grid:g}"
    if layout == "forward":
        why = f"NDC: Adam at {ndc} on the grids (0.2 biased the dark preset's exposure gains by up to 4 %)"
    else:
        why = (
            f"360°: Adam at {LR_360['lr_grid']:g} on the grids, not NDC's {ndc} (on the 360 preset +0.4 to +1.3 dB "
            "after 180 s: the density settles sooner and more cells are culled, so more steps fit)"
        )
    return why + set_by_hand(LR_360, settings)


def downscale_reason(factor: int, width: int, height: int) -> str:
    if factor == 1:
        return "trained on the frames as ingested"
    return (
        f"trained on the frames binned {factor}× ({width}×{height}; Bayer blocks, noise ÷ {factor**2}, intrinsics "
        "scaled); held out views scored against the full-size references"
    )


def holdout_reason(opts: TrainOptions) -> str:
    return "named views" if opts.holdout else f"every {opts.holdout_every}th view"


def ranks_reason(world: int, device: str) -> str:
    if world == 1:
        return "one process"
    backend = "NCCL" if device == "cuda" else "gloo"
    return f"{world} ranks ({backend}): each renders 1/{world} of every batch, gradients averaged (one process's step)"


def eval_factor(width: int, height: int, pixels: int = EVAL_PIXELS) -> int:
    """The smallest integer k with (width/k)·(height/k) ≤ `pixels`."""
    k = max(1, math.ceil(math.sqrt(width * height / pixels)))
    while (width // k) * (height // k) > pixels:
        k += 1
    return k


def block_mean(image: np.ndarray, k: int) -> np.ndarray:
    """Means of the k×k blocks of an H×W(×C) image (the bottom and right remainders left out)."""
    if k == 1:
        return image
    h, w = image.shape[0] // k * k, image.shape[1] // k * k
    blocks = image[:h, :w].reshape(h // k, k, w // k, k, *image.shape[2:])
    return blocks.mean(axis=(1, 3), dtype=np.float64).astype(np.float32)


def schedule_reason(cfg: TrainConfig) -> str:
    def spacing(every: float, share: float, what: str, which: str) -> str:
        rule = f"{what} every {every:g} training seconds"
        return f"{rule}, at least {1 / share:g}× the {which} one's wall time apart" if share > 0 else rule

    return (
        spacing(cfg.eval_every_s, cfg.eval_overhead, "held-out scores", "cheapest")
        + "; "
        + spacing(cfg.checkpoint_every_s, cfg.checkpoint_overhead, "checkpoints", "last")
        + "; both once more at the end (this process's counts)"
    )


def eval_size_reason(size: tuple, width: int, height: int) -> str:
    if size == (width, height):
        return "held-out views scored at full size"
    return (
        f"held-out views scored during training at {size[0]}×{size[1]} (block means of the references; "
        f"{width}×{height} views would cost more than the training): `rawtool eval` scores at full size"
    )


@dataclass
class Prepared:
    """Everything a training run of the scene needs (see `prepare`)."""

    data: object  # nerf.trainer.TrainData of the training views
    space: object  # the scene's NDC or contracted space
    config: TrainConfig
    evaluate: Callable  # model → mean held-out PSNR (aligned sRGB)
    names: list
    train: list  # view indices
    test: list
    snr: float | None
    noise_model: str  # where snr's (shot, read) came from (IngestOutput.noise_model)
    saturated: int
    linear: bool
    multi_exposure: bool
    layout: str
    against: str  # what held-out PSNR is measured against
    noisy_psnr: float | None  # the noisy input's PSNR on the scored held-out views (with a truth)
    eval_size: tuple  # (width, height) at which held-out views are scored during training
    left_out: str | None  # the warning naming posed images without raw frames and the reverse


def training_space(cameras, layout: str, near: float, far: float):
    """The ray space of a layout (`bounds`' decision): NDC of the average pose for "forward",
    else the contracted space between the bounds, centred on the cameras' focus point as
    `bounds` normalises 360° scenes."""
    from nerf.rays import contracted_space_for, ndc_space_for
    from rawtool.geometry import focus_point

    if layout == "forward":
        return ndc_space_for(cameras, near, far)
    return contracted_space_for(cameras, near, far, focus_point(cameras.c2w.numpy()))


def prepare(scene: Scene, opts: TrainOptions) -> Prepared:
    """The training data, space, configuration and held-out scoring of a run on the scene."""
    import torch

    from nerf import trainer
    from nerf.losses import training_mask
    from nerf.views import render_view, resize_cameras
    from rawtool.raw.align import aligned_srgb, psnr, ssim
    from rawtool.raw.cfa import bin_bayer, demosaic_bilinear, demosaic_bilinear_array
    from rawtool.raw.tonemap import linear_rgb, tonemap
    from rawtool.stages.ingest import IngestOutput
    from rawtool.stages.views import ground_truth, load_views, split

    views = load_views(scene)
    names, frame, cameras, pattern = views.names, views.frames, views.cameras, views.pattern
    train_idx, test_idx = split(names, opts.holdout_every, list(opts.holdout))
    linear = pattern is None
    h, w = views.bayer.shape[1:3]
    rows = [frame[i]["index"] for i in train_idx]  # the training views' rows of the ingested arrays

    def saturated(row: int) -> np.ndarray:  # one frame's (H, W) saturation mask
        s = np.asarray(views.saturated[row])
        return s.any(-1) if linear else s

    ratio, shutter, raw_to_rgb = views.ratio, views.shutter, views.raw_to_rgb
    raw_mode, multi = opts.mode == "raw", views.multi_exposure
    f = opts.downscale
    if f > 1 and (linear or not raw_mode or opts.demosaic):
        raise RawtoolError(f"--downscale {f}: Bayer-block binning needs CFA data, --mode raw and no --demosaic")

    # The training targets. Raw frames as ingested are read in place from the memory-mapped burst
    # (`TrainData.rows`: a 12 MP burst is not copied); the other modes build arrays of the training
    # views only. Copy-on-write, so that torch gets a writable array while the file is never written.
    target_rows, train_sat, tw, th = None, None, w, h
    if raw_mode and f == 1 and not (opts.demosaic and not linear):
        targets = torch.from_numpy(np.load(scene.artifact("ingest", "bayer"), mmap_mode="c"))
        target_rows = torch.tensor(rows)
    elif raw_mode and f == 1:  # --demosaic
        targets = torch.stack([demosaic_bilinear(torch.from_numpy(views.noisy(i)), pattern) for i in train_idx])
    elif raw_mode:  # each 2f×2f block one CFA tile (`bin_bayer`); the cameras cover the blocks binned
        pairs = [bin_bayer(views.noisy(i), f, saturated(r)) for i, r in zip(train_idx, rows)]
        targets = torch.from_numpy(np.stack([b for b, _ in pairs]))
        train_sat = np.stack([s for _, s in pairs])
        th, tw = targets.shape[1:3]
    elif opts.ldr_source == "jpeg":
        targets = torch.from_numpy(np.stack([camera_jpeg(scene, names[i], w, h) for i in train_idx]))
    else:  # the LDR baseline: the postprocessed sRGB images, all at the reference frame's exposure
        white, srgb = None, []
        for i in train_idx:
            image, white = tonemap(
                linear_rgb(views.noisy(i), pattern, np.asarray(frame[i]["raw_to_rgb"])) / frame[i]["exposure_ratio"],
                exposure=white,
            )
            srgb.append(image)
        targets = torch.stack(srgb)
    if train_sat is None and any(saturated(r).any() for r in rows):
        train_sat = np.stack([saturated(r) for r in rows])

    space = training_space(cameras, views.layout, views.near, views.far)
    sel = torch.tensor(train_idx)
    train_cams = resize_cameras(
        type(cameras)(cameras.c2w[sel], cameras.intrinsics[sel], cameras.distortion[sel], tw * f, th * f), tw, th
    )
    mask = training_mask(th, tw, opts.border, train_sat if train_sat is not None and train_sat.any() else None)
    data = trainer.TrainData(
        cameras=train_cams,
        targets=targets,
        mask=mask,
        pattern=pattern if (raw_mode and not linear and not opts.demosaic) else None,
        ratio=ratio[sel] if multi and raw_mode else None,
        shutter=shutter[sel] if multi and raw_mode else None,
        rows=target_rows,
    )

    # Held-out views are scored during training at 1/k size (k×k block means of the references,
    # one ray per block centre): a few 12 MP renders every 30 s would cost more than the training.
    k = eval_factor(w, h, opts.eval_pixels or w * h)
    small = resize_cameras(
        type(cameras)(cameras.c2w, cameras.intrinsics, cameras.distortion, w // k * k, h // k * k), w // k, h // k
    )
    truths = {i: ground_truth(scene, names[i]) for i in test_idx[: opts.eval_views]}
    has_truth = all(t is not None for t in truths.values())
    truths = {i: None if t is None else block_mean(t[..., :3], k) for i, t in truths.items()}
    noisy_rgb = {
        i: block_mean(views.noisy(i) if linear else demosaic_bilinear_array(views.noisy(i), pattern), k) for i in truths
    }

    def evaluate(model) -> dict:
        scores = []
        for i, truth in truths.items():
            reference = truth if truth is not None else noisy_rgb[i]
            pred = render_view(
                model,
                small,
                i,
                ratio=ratio[i] if data.ratio is not None else None,
                shutter=shutter[i] if data.shutter is not None else None,
            )
            if raw_mode:
                pair = aligned_srgb(pred, reference, raw_to_rgb)
            else:
                display, _ = tonemap(reference @ raw_to_rgb.T.astype(np.float32) / float(ratio[i]))
                pair = aligned_srgb(pred, display.numpy(), None)
            scores.append((psnr(*pair), ssim(*pair)))
        return {"psnr": float(np.mean([s[0] for s in scores])), "ssim": float(np.mean([s[1] for s in scores]))}

    ingested = IngestOutput.read(scene)
    if opts.loss == "nll" and raw_mode and not ingested.noise_profile:
        raise RawtoolError(
            f"{scene.root / 'ingest'}: --loss nll needs a noise model "
            "(a DNG NoiseProfile or ingest's estimate) and ingest found none; choose another --loss"
        )
    profile = ingested.noise_profile and [v / f**2 for v in ingested.noise_profile]  # binning: noise ÷ F²
    level = float(targets.mean()) if f > 1 else np.mean([views.bayer[r].mean(dtype=np.float64) for r in rows])
    snr = signal_to_noise(level, profile)
    noisy = [psnr(*aligned_srgb(noisy_rgb[i], t, raw_to_rgb)) for i, t in truths.items() if t is not None]
    return Prepared(
        data,
        space,
        opts.train_config(space, tw, th, snr, profile),
        evaluate,
        names,
        train_idx,
        test_idx,
        snr,
        ingested.noise_model,
        sum(int(np.count_nonzero(saturated(fr["index"]))) for fr in frame),
        linear,
        multi,
        views.layout,
        "clean ground truth (synth)" if has_truth else "noisy held-out frames",
        float(np.mean(noisy)) if noisy else None,
        (w // k, h // k),
        views.left_out,
    )


def run(scene: Scene, opts: TrainOptions, progress: bool = True) -> dict | None:
    """Train RawNeRF on SCENE (resumes an interrupted run); metrics.csv and checkpoints in
    SCENE/train/ (SCENE/train_ldr/ with --mode ldr)."""
    from nerf import distributed
    from rawtool.stages.views import check_device

    check_device(opts.device)
    world = distributed.world_size(opts.nproc)
    if opts.batch_rays % world:
        raise RawtoolError(f"--batch-rays {opts.batch_rays}: not a multiple of the {world} ranks (equal shares)")
    if world > 1 and not distributed.launched():
        return launch(scene, opts, progress)
    with distributed.joined(opts.device) as (rank, world):
        return train_rank(scene, opts, progress and rank == 0, rank, world)


def train_rank(scene: Scene, opts: TrainOptions, progress: bool, rank: int, world: int) -> dict | None:
    """This rank's part of `run`: rank 0 writes the stage (and returns its manifest), the
    others train beside it (and return None)."""
    from nerf import distributed, trainer

    loading = time.perf_counter()
    with scene.reading(*STAGE.read_folders()):  # held while the data loads, not while it trains
        p = prepare(scene, opts)
        upstream = {scene.rel(f): fingerprint(f) for f in STAGE.inputs(scene)}
    loading = time.perf_counter() - loading
    data, cfg = p.data, p.config
    if rank > 0:
        trainer.train(data, p.space, cfg, distributed.share(None))
        return None
    config = {**opts.config(), "train_config": json.loads(json.dumps(asdict(cfg)))}
    same_run = {k: v for k, v in config.items() if k != "nproc"}  # a run resumes on any number of processes
    run_key = json.dumps({"config": same_run, "inputs": [fp["sha256"] for fp in upstream.values()]}, sort_keys=True)
    with StageWriter(
        scene,
        stage_name(opts.mode),
        config,
        inputs=upstream,
        resume_key=run_key,
        progress_files=(trainer.CHECKPOINT, trainer.PREVIOUS),
    ) as wr:
        if world > 1:
            distributed.share(str(wr.dir()))
        _, resume_from, problems = trainer.latest_checkpoint(wr.dir())
        for problem in problems:
            wr.warn(problem)
        if p.left_out:
            wr.warn(p.left_out)
        wr.decide("exposure_scaling", data.ratio is not None, exposure_reason(opts.mode, p.multi_exposure))
        fastest = float(data.ratio.min()) if data.ratio is not None else 1.0
        wr.decide(
            "exposure_weighting",
            trainer.frames_weighted(cfg, data),
            exposure_weighting_reason(cfg, p.multi_exposure, fastest),
        )
        wr.decide("bayer_mask", data.pattern is not None, bayer_mask_reason(opts.mode, p.linear, opts.demosaic))
        if opts.mode == "ldr":
            wr.decide(
                "ldr_targets",
                opts.ldr_source,
                "the camera JPEGs of images/ (Fig. 5)"
                if opts.ldr_source == "jpeg"
                else "the raw frames postprocessed by §4.3 at the first frame's exposure",
            )
        wr.decide("saturation_mask", p.saturated > 0, saturation_reason(p.saturated))
        wr.decide(
            "space",
            p.layout,
            "forward-facing: rays in NDC" if p.layout == "forward" else "360°: the contracted space of mip-NeRF 360",
        )
        wr.decide(
            "field_resolution",
            {"colour": list(cfg.resolution), "density_ratio": cfg.field_options.get("density_ratio")},
            field_reason(p.snr, trainer.LOW_SNR, opts.trainer, p.noise_model, cfg.tv_weight, p.layout),
        )
        wr.decide(
            "sampling",
            {k: getattr(cfg, k) for k in trainer.SAMPLING_360},
            sampling_reason(p.layout, opts.trainer),
        )
        wr.decide(
            "learning_rate",
            {k: getattr(cfg, k) for k in trainer.LR_360},
            learning_rate_reason(p.layout, opts.trainer),
        )
        wr.decide("averaging", cfg.average_from, averaging_reason(cfg, p.snr, trainer.LOW_SNR, opts.trainer))
        weight = trainer.regulariser_weight(cfg, 1.0)
        wr.decide("regulariser", {"kind": cfg.regulariser, "weight": weight}, regulariser_reason(cfg, opts))
        wr.decide("holdout", [p.names[i] for i in p.test], holdout_reason(opts))
        wr.decide(
            "downscale", opts.downscale, downscale_reason(opts.downscale, data.cameras.width, data.cameras.height)
        )
        wr.decide("ranks", world, ranks_reason(world, opts.device))
        width, height = data.cameras.width, data.cameras.height
        wr.decide("heldout_size", list(p.eval_size), eval_size_reason(p.eval_size, width, height))
        wr.decide(
            "heldout_reference", p.against, f"held-out PSNR: affine-aligned (eqs. 29-30) sRGB against the {p.against}"
        )
        resumed = wr.resumed and resume_from is not None
        bar = _Bar(opts.steps, "train") if progress else None
        t0 = time.perf_counter()
        result = trainer.train(data, p.space, cfg, wr.dir(), evaluate=p.evaluate, progress=bar.update if bar else None)
        if bar:
            bar.close()
        wr.decide(
            "resumed", resumed, "continued from the checkpoint of an interrupted run" if resumed else "a fresh run"
        )
        wr.decide(
            "schedule",
            {"evaluations": result.overhead["evaluations"], "checkpoints": result.overhead["checkpoints"]},
            schedule_reason(cfg),
        )
        wr.timings["load_s"] = round(loading, 2)
        wr.timings["train_s"] = round(result.wall_s, 2)
        wr.timings.update({k: round(v, 2) for k, v in result.overhead.items() if k.endswith("_s")})
        wr.timings["stage_s"] = round(time.perf_counter() - t0, 2)
        wr.figures.update(
            {
                "steps": result.step,
                "train_seconds": round(result.wall_s, 1),
                "heldout_psnr": result.heldout_psnr,
                "heldout_ssim": result.heldout_ssim,
                "noisy_input_psnr": p.noisy_psnr,
                "skipped_steps": result.skipped_steps,
                "train_views": len(p.train),
                "test_views": len(p.test),
            }
        )
        if result.skipped_steps:
            wr.warn(f"the NaN guard skipped {result.skipped_steps} steps")
        return wr.commit(
            TrainOutput(opts.mode, [p.names[i] for i in p.test], result.step, result.heldout_psnr, p.against),
            checksums=("checkpoint",),
        )


def folders_written(opts: TrainOptions) -> tuple[str, ...]:
    """The stage folder a training run writes (and locks): under torchrun only rank 0 writes it."""
    return (stage_name(opts.mode),) if os.environ.get("RANK", "0") == "0" else ()


def launch(scene: Scene, opts: TrainOptions, progress: bool) -> dict:
    """`run` on `opts.nproc` ranks on this machine, started by torch's elastic launcher (what
    torchrun runs; rendezvous on 127.0.0.1); rank 0's manifest."""
    import uuid

    import torch
    from torch.distributed.elastic.multiprocessing.api import SignalException
    from torch.distributed.launcher.api import LaunchConfig, elastic_launch

    if opts.device == "cuda" and torch.cuda.device_count() < opts.nproc:
        gpus = torch.cuda.device_count()
        raise RawtoolError(f"--nproc {opts.nproc}: this machine has {gpus} GPU(s), one per process")
    config = LaunchConfig(
        min_nodes=1,
        max_nodes=1,
        nproc_per_node=opts.nproc,
        run_id=str(uuid.uuid4()),
        rdzv_backend="c10d",
        rdzv_endpoint="127.0.0.1:0",
        max_restarts=0,
    )
    try:
        with locks.lent():  # the ranks write the stage this process holds
            result = elastic_launch(config, rank_main)(str(scene.root), opts, progress)[0]
    except SignalException as e:  # Ctrl-C: the launcher passed it on to the ranks, which checkpointed
        raise KeyboardInterrupt from e
    if isinstance(result, str):
        raise RawtoolError(result)
    return result


def rank_main(root: str, opts: TrainOptions, progress: bool):
    """One rank started by `launch`: `run` on its share of the CPU threads. An expected failure
    comes back as its message, for the launcher to say in one line (such failures come before
    any collective, on every rank alike; anything else stops the other ranks too)."""
    import os

    import torch

    if opts.device == "cpu":
        torch.set_num_threads(max(1, len(os.sched_getaffinity(0)) // int(os.environ["LOCAL_WORLD_SIZE"])))
    try:
        return run(Scene(root), opts, progress)
    except RawtoolError as e:
        return e.message


class _Bar:
    """A tqdm bar fed by the trainer's metrics rows."""

    def __init__(self, total: int, desc: str):
        from tqdm import tqdm

        self.bar = tqdm(total=total, desc=desc, unit="step", disable=None, leave=False)

    def update(self, row: dict) -> None:
        self.bar.n = int(row["step"])
        psnr = row.get("heldout_psnr")
        # The trainer's metrics rows hold formatted strings (the CSV's cells).
        self.bar.set_postfix(
            loss=f"{float(row['loss']):.3g}",
            train_psnr=f"{float(row['train_psnr']):.1f}",
            heldout=f"{float(psnr):.1f}" if psnr not in (None, "") else "-",
            refresh=False,
        )
        self.bar.refresh()

    def close(self) -> None:
        self.bar.close()


_UPSTREAM = ("ingest", "poses", "bounds")
STAGE = Stage(
    "train",
    "RawNeRF (or the LDR baseline) trained on the scene",
    TrainOptions,
    run,
    inputs=manifests_input(*_UPSTREAM),
    upstream=_UPSTREAM,
    writes=lambda where, opts: folders_written(opts),
    read_lock=False,
)
# The LDR baseline's folder: the same declaration, written by `rawtool train --mode ldr`.
LDR = replace(STAGE, name="train_ldr", summary="the LDR-NeRF baseline, for comparison", command="train --mode ldr")
