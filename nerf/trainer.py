"""The training loop: random ray batches, Adam with a log-linear schedule, clipping, a NaN guard,
coarse-to-fine growth, occupancy updates, the iterates' mean (`average_from`), atomic
checkpoints, resume, and `metrics.csv`.

Conventions: `TrainData` holds the training images: `targets` are normalised raw Bayer
mosaics (N, H, W) with their CFA `pattern` (2×2 channel indices, see `losses`), or RGB images
(N, H, W, 3) (linear raw RGB, or tonemapped sRGB for the LDR baseline), camera i's image row i,
or row `rows[i]` when `rows` is given (targets then a larger array read in place, such as a
memory-mapped burst that holds the held-out frames too); `mask` (N, H, W), per camera, or
(H, W) bool marks trainable pixels (border and saturation, `losses.training_mask`). Exposure
per image: `ratio` = t_i / t_max and `shutter` = index of its shutter speed among the
distinct ones (`exposure`); both None for LDR targets.

Progress p ∈ [0, 1] drives the learning rate, the coarse-to-fine growth, the regulariser's
annealing and where the averaging starts: p = max(step / steps, train_seconds / time_budget);
occupancy updates go by step.
Training seconds exclude held-out evaluation and checkpoint writing, so `wall_s` in `metrics.csv` is training time; a
step-limited run is bit-reproducible for a seed, a time-limited one is not.
Files in `out_dir`: `checkpoint.pt`, `checkpoint.prev.pt` while training (the one before, so
that a checkpoint damaged later still leaves one to resume from; see `save_checkpoint`) and
`metrics.csv`, one row per `log_every` steps: step, wall_s, loss, train_psnr (of the batch
against its noisy targets, peak 1), heldout_psnr and heldout_ssim (when `evaluate` ran), lr, samples_per_ray
(after culling), occupied (fraction of the occupancy grid), skipped_steps (NaN guard).
Under torchrun the ranks share each batch (`nerf.distributed`; `batch_rays` a multiple of the
number of ranks) and rank 0 writes the files.
Checkpoints hold tensors and plain data only, with their `digest` (`state_digest`), and are
read with torch's weights-only unpickler: a file carrying pickled code is refused, never run.
"""

import csv
import errno
import hashlib
import io
import math
import os
import pickle
import re
import signal
import threading
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch

from nerf import distributed, losses
from nerf.averaging import IterateAverage
from nerf.config import TrainConfig, default_regulariser_weight
from nerf.exposure import ExposureCorrection
from nerf.fields import make_field
from nerf.fields.heads import colour_shift_for
from nerf.model import RadianceModel
from nerf.optim import FieldOptimizer
from nerf.rays import Cameras, pixel_centres, pixel_rays, space_from_dict
from nerf.sampling import OccupancyGrid

CHECKPOINT = "checkpoint.pt"
PREVIOUS = "checkpoint.prev.pt"
METRICS = "metrics.csv"
METRIC_COLUMNS = (
    "step",
    "wall_s",
    "loss",
    "train_psnr",
    "heldout_psnr",
    "heldout_ssim",
    "lr",
    "samples_per_ray",
    "occupied",
    "skipped_steps",
)


@dataclass
class TrainData:
    cameras: Cameras
    targets: torch.Tensor
    mask: torch.Tensor | None = None
    pattern: tuple | None = None
    ratio: torch.Tensor | None = None
    shutter: torch.Tensor | None = None
    rows: torch.Tensor | None = None  # targets' row of each camera's image (None: camera i's is row i)

    def pixels(self, flat: torch.Tensor) -> torch.Tensor:
        """Flat (camera, pixel) indices → indices of the pixels of `targets` (flattened per pixel)."""
        if self.rows is None:
            return flat
        hw = self.cameras.height * self.cameras.width
        return self.rows[flat // hw] * hw + flat % hw

    @property
    def n_shutters(self) -> int:
        return 1 if self.shutter is None else int(self.shutter.max()) + 1

    @property
    def reference_shutter(self) -> int:
        """The shutter index of the longest exposure (ratio 1)."""
        return 0 if self.shutter is None else int(self.shutter[torch.argmax(self.ratio)])


@dataclass
class TrainResult:
    model: RadianceModel
    step: int
    wall_s: float
    skipped_steps: int
    heldout_psnr: float | None
    heldout_ssim: float | None
    checkpoint: Path
    # wall seconds beside the training steps, and how many: warm_up_s, evaluation_s, evaluations,
    # checkpoint_s, checkpoints (this process's, a resumed run's since it resumed)
    overhead: dict


def mse_to_psnr(mse: float) -> float:
    """10 log10(1 / mse) (peak 1); inf for a perfect match."""
    return math.inf if mse <= 0 else -10 * math.log10(mse)


def progress_fraction(cfg: TrainConfig, step: int, seconds: float) -> float:
    p = step / cfg.steps
    if cfg.time_budget:
        p = max(p, seconds / cfg.time_budget)
    return min(p, 1.0)


def learning_rate_factor(cfg: TrainConfig, step: int, p: float) -> float:
    """Log-linear decay 1 → `lr_final_ratio` over progress p, times mip-NeRF's sine warm-up
    from 0.01 over `warmup_steps` (the official schedule, 1e-3 → 1e-5 after 2500 steps)."""
    decay = math.exp(p * math.log(cfg.lr_final_ratio))
    warm = 0.01 + 0.99 * math.sin(0.5 * math.pi * min(1.0, step / max(cfg.warmup_steps, 1)))
    return decay * warm


def resolution_at(cfg: TrainConfig, p: float) -> tuple:
    """Coarse-to-fine: past k of the `growth` fractions of training progress p, each axis is
    initial·(final/initial)^(k/len(growth)) (TensoRF's log-linear voxel-count schedule). In
    progress, not steps, so that a slow run on a time budget still grows: on the `360` preset
    (2.6 steps/s) growth at step 500 never came in 180 s."""
    k = sum(p >= g for g in cfg.growth)
    frac = k / len(cfg.growth) if cfg.growth else 1.0
    return tuple(int(round(a * (b / a) ** frac)) for a, b in zip(cfg.initial_resolution, cfg.resolution))


# Below this signal-to-noise ratio the grids are smoothed by total variation (see `field_size`).
LOW_SNR = 12.0
# The total-variation weight (`losses.grid_tv`, colour and density grids) of noisy data.
LOW_SNR_TV = 0.1
# Noisy data ends on the mean of its iterates from this share of the run on (`nerf.averaging`;
# the grids grow at 1/6). 180 s, `rawtool eval`: dark LLFF fern (SNR 3.0) 20.81 → 20.99 dB
# (seed 0; from 0.5 20.90, from 0.17 20.96) and 20.71 → 20.95 (seed 1); the `dark` preset 24.93
# → 26.11; a dark one-shutter 360° capture 19.45 → 20.11; dark monstree 14.96 → 14.85 (seed-level).
# The bright `360` preset lost (28.01 → 27.47: the mean of its 256³ grid cost 18 % of the steps,
# and a field still far from its fit is ahead of its mean).
AVERAGE_FROM = 0.25


def average_from(snr: float | None) -> float | None:
    """The progress from which a run averages its iterates: AVERAGE_FROM for noisy data (SNR
    below LOW_SNR), else None (the last iterate)."""
    return AVERAGE_FROM if snr is not None and snr < LOW_SNR else None


def field_size(space, width: int, height: int, snr: float | None = None, longest: int = 256):
    """(colour resolution, density_ratio, tv_weight) for a space, an image size and the data's SNR.

    In NDC, x and y follow the reference image's pixels (its longest side capped at
    `longest`): colour at that resolution with 64 vertices in disparity, density at half of
    it. Noisy data (SNR = mean signal / its noise σ below LOW_SNR) keeps the colour's x and y
    but 16 in disparity, density at (x/2, y/2, 64), and a total-variation penalty of weight
    LOW_SNR_TV on both grids, so that neighbouring vertices average the noise instead of
    fitting it. Measured on LLFF fern as a dark raw burst (SNR 3.0, 504×378, 1000 steps,
    held-out full-size PSNR, noisy input 14.76 dB): colour (64, 48, 16) without TV (the earlier
    rule: coarser by SNR / LOW_SNR, at most 4×) 18.94 dB, (128, 96, 16) 18.70, (128, 96, 16)
    + TV 0.1 19.21, + TV 1.0 18.53, (256, 192, 16) + TV 0.1 19.79. On the clean scene 504 px
    wide scored 20.83 dB against 20.72 at 256 for 1.4× the step time: the cap stays 256.
    Dark preset (SNR 3.2, benchmarks/nerf_speed.py), without TV: colour (256, 192, 64) 12.9 dB
    after 180 s; (128, 96, 16) 17.4 dB after 180 s as it fits the noise.

    A contracted 360° cube gets `longest` per axis, density at half, with SAMPLING_360's
    samples (a finer grid needs samples closer than its cells: see there); noisy data gets the
    same total variation as in NDC (carried over, not measured on 360° scenes)."""
    if space.to_dict()["kind"] != "ndc":
        return (longest,) * 3, 0.5, 0.0 if snr is None or snr >= LOW_SNR else LOW_SNR_TV
    scale = min(1.0, longest / max(width, height))
    x, y = max(2, round(width * scale)), max(2, round(height * scale))
    if snr is None or snr >= LOW_SNR:
        return (x, y, 64), 0.5, 0.0
    return (x, y, 16), (0.5, 0.5, 4.0), LOW_SNR_TV


# Sampling in the contracted 360° space. Measured on the `360` preset (28 views of 240×180,
# true poses, 1000 steps, held-out PSNR; noisy input 28.94 dB): the NDC defaults (32 samples,
# occupancy 64³, colour 128³) 18.49 dB; 64 samples and occupancy 128³ 19.79; + 32 importance
# samples 20.33; rays between the scene's bounds and centred on the focus point 18.95 (seed 0)
# and 20.70 (seed 1), so ±1 dB is run-to-run spread at this length; + colour 256³ 21.31 dB
# (SSIM 0.51 → 0.69), each step ~2.7× the first's. Without importance samples a finer grid lost
# (colour VM 384³ 11.5 dB, density 128³ 16.7 dB): 32 samples along a ray lie 2 cells of 128³
# apart, and the vertices between them never learn. Cells are culled only below 0.1 % opacity
# per sample (the NDC default's 1 % culled the room's far wall at the first updates, before its
# density formed, and RawNeRF explained it with a layer in front: 470 steps, `rawtool eval`,
# 20.45 dB at 1 %, 23.01 at 0.1 %, 23.08 at 0.01 %, 23.12 never culled at 1.35× the step time).
# Those were fixed-step comparisons. At a fixed time half the samples win, by training more
# steps: 32 + 16 importance samples against 64 + 32, 180 s, COLMAP poses, `rawtool eval`:
# 26.64 against 25.39 dB (seed 0) and 27.58 against 26.43 (seed 1), with 1.3-1.7× the steps;
# dark monstree 14.78 against 14.48.
SAMPLING_360 = {
    "samples_per_ray": 32,
    "occupancy_resolution": (128, 128, 128),
    "importance_samples": 16,
    "occupancy_alpha": 1e-3,
}


# Adam's rate on the grids in the contracted 360° space; NDC keeps TrainConfig's 0.1 (there 0.2
# biased the dark preset's learned exposure gains by up to 4 %). 180 s, COLMAP poses, `rawtool
# eval`, rates 0.1 / 0.2 / 0.3: the `360` preset 26.76 and 27.18 (two runs) / 27.68 / 28.09 dB
# (seed 0) and 27.71 / 27.90 / 28.14 (seed 1); dark monstree 14.96 / 15.03 / 15.03; the `object`
# preset at a fixed 300 steps 24.00 / 25.40 / 25.62 dB in 48.4 / 35.8 / 27.2 s. The density
# settles sooner, so the occupancy grid culls more (32 samples per ray against 35-39 at the
# end) and more steps fit.
LR_360 = {"lr_grid": 0.3, "lr_density": 0.3}


def space_settings(space) -> dict:
    """TrainConfig fields that a contracted 360° space changes (SAMPLING_360's sampling and
    LR_360's rates); none in NDC (the defaults, tuned there)."""
    return {} if space.to_dict()["kind"] == "ndc" else {**SAMPLING_360, **LR_360}


def sized(cfg: TrainConfig, resolution, density_ratio=0.5, tv_weight: float = 0.0) -> TrainConfig:
    """`cfg` with the final colour `resolution`, an initial one at half of it (coarse-to-fine),
    the density grid at `density_ratio` × the colour's and `tv_weight` on both grids."""
    return replace(
        cfg,
        resolution=tuple(resolution),
        initial_resolution=tuple(max(2, r // 2) for r in resolution),
        field_options={**cfg.field_options, "density_ratio": density_ratio},
        tv_weight=tv_weight,
        tv_density_weight=tv_weight,
    )


def for_data(cfg: TrainConfig, space, width: int, height: int, snr: float | None) -> TrainConfig:
    """`cfg` fitted to a scene as `rawtool train` fits it: the field sized for the space, the
    image and the SNR (`field_size`), the iterates averaged on noisy data (`average_from`), and
    the space's sampling and rates (`space_settings`)."""
    cfg = sized(cfg, *field_size(space, width, height, snr))
    return replace(cfg, average_from=average_from(snr), **space_settings(space))


def regulariser_weight(cfg: TrainConfig, p: float) -> float:
    """The regulariser's weight at training progress `p` (`default_regulariser_weight` when unset)."""
    ramp = min(1.0, p / cfg.regulariser_anneal) if cfg.regulariser_anneal > 0 else 1.0
    weight = cfg.regulariser_weight
    if weight is None:
        weight = default_regulariser_weight(cfg.mode, cfg.loss)
    return weight * ramp


def grid_penalty(cfg: TrainConfig, field_, generator=None):
    """`tv_weight` × the colour grid's and `tv_density_weight` × the density grid's total
    variation (`losses.grid_tv`) on `tv_vertices` random vertices of each of their volumes
    (dense grids and pyramids only; a pyramid's levels summed); 0 when both weights are 0."""
    total = 0.0
    for weight, encoder in ((cfg.tv_weight, field_.colour_encoder), (cfg.tv_density_weight, field_.density_encoder)):
        if weight <= 0 or not hasattr(encoder, "volumes"):
            continue
        for offset, shape in encoder.volumes:
            rows = torch.randint(0, shape[0] * shape[1] * shape[2], (cfg.tv_vertices,), generator=generator)
            total = total + weight * losses.grid_tv(encoder.table, shape, rows.to(encoder.table.device), offset)
    return total


def build_model(
    cfg: TrainConfig, space, n_shutters: int, reference_shutter: int, resolution=None, generator=None
) -> RadianceModel:
    options = {
        "density": cfg.density_encoder,
        "colour": cfg.colour_encoder,
        "colour_activation": "exp" if cfg.mode == "raw" else "sigmoid",
        **cfg.field_options,
    }
    if resolution is None:
        resolution = cfg.initial_resolution if cfg.growth else cfg.resolution
    field_ = make_field(tuple(resolution), generator=generator, **options)
    exposure = ExposureCorrection(n_shutters, reference_shutter) if n_shutters > 1 and cfg.mode == "raw" else None
    occupancy = OccupancyGrid(cfg.occupancy_resolution, cfg.occupancy_alpha)
    return RadianceModel(space, field_, occupancy, exposure, cfg.samples_per_ray, cfg.importance_samples).to(cfg.device)


def mean_level(data: TrainData, samples: int = 65536, generator=None) -> float:
    """The mean target value at the reference exposure (target / ratio) over random pixels."""
    hw = data.cameras.height * data.cameras.width
    flat = torch.randint(0, len(data.cameras) * hw, (samples,), generator=generator)
    pixels = data.pixels(flat)
    if data.targets.dim() == 4:
        level = data.targets.reshape(-1, 3)[pixels].float().mean(-1)
    else:
        level = data.targets.reshape(-1)[pixels]
    if data.ratio is not None:
        level = level / data.ratio[flat // hw]
    return float(level.float().mean())


# Tables with more rows than this get row-sparse Adam (`nerf.optim`). Measured on clean LLFF fern
# (1000 steps, full-size held-out PSNR): at (256, 192, 64) dense 20.72 dB, row-sparse 20.54 dB
# for a step time within the machine's noise; at (512, 384, 64) row-sparse steps take 0.63× as long.
SPARSE_TABLE_ROWS = 4 * 2**20


def make_optimizer(cfg: TrainConfig, model: RadianceModel, row_sparse: bool = True) -> FieldOptimizer:
    """Adam (β = 0.9, 0.99; ε = 1e-15): row-sparse on the density and colour tables of more than
    SPARSE_TABLE_ROWS rows (when `row_sparse`: not under torchrun, whose all-reduce averages
    dense gradients), dense on the others, the networks and the exposure gains; each group's
    `base_lr` is what the schedule scales."""
    groups = model.field.parameter_groups()
    group = lambda params, lr: {"params": params, "lr": lr, "base_lr": lr}  # noqa: E731
    sparse, dense = [], []
    for key, lr in (("density", cfg.lr_density), ("grid", cfg.lr_grid), ("net", cfg.lr_net)):
        for big in (True, False):
            params = [q for q in groups[key] if (row_sparse and key != "net" and q.shape[0] > SPARSE_TABLE_ROWS) == big]
            if params:
                (sparse if big else dense).append(group(params, lr))
    if model.exposure is not None:
        dense.append(group(list(model.exposure.parameters()), cfg.lr_net))
    return FieldOptimizer(sparse, dense)


def exposure_weighting(cfg: TrainConfig) -> bool:
    """Whether a raw run's values are weighted by their frame's precision
    (`losses.exposure_weight`): asked for, with a noise model and a loss other than nll (which
    weighs by the noise model itself). It acts only on rays with an exposure ratio (several
    shutter speeds)."""
    return cfg.exposure_weighting and cfg.mode == "raw" and len(cfg.noise) == 2 and cfg.loss != "nll"


def frames_weighted(cfg: TrainConfig, data: TrainData) -> bool:
    """Whether a run on `data` weights its frames by their precision: `exposure_weighting`,
    and several shutter speeds (exposure ratios). Fixed for the run."""
    return exposure_weighting(cfg) and data.ratio is not None


def sample_batch(data: TrainData, n: int, generator, device, shard: tuple[int, int] = (0, 1)):
    """`n` random trainable pixels: rays, targets (n, 3), channel mask (n, 3), exposure; with
    `shard` (rank, world), that rank's n / world of them (every rank draws the same n)."""
    cams = data.cameras
    total = len(cams) * cams.height * cams.width
    # One image's mask (H, W) or one per image (N, H, W), indexed in place: expanding an (H, W) mask to
    # N images copied N·H·W bytes on every step (240 MB for twenty 12 MP frames).
    mask = None if data.mask is None else data.mask.reshape(-1)
    chosen = torch.empty(0, dtype=torch.long)
    while len(chosen) < n:
        draw = torch.randint(0, total, (2 * n,), generator=generator)
        chosen = torch.cat([chosen, draw if mask is None else draw[mask[draw % mask.numel()]]])
    rank, world = shard
    flat = chosen[rank * n // world : (rank + 1) * n // world]
    image, u, v = pixel_centres(cams, flat)
    origins, dirs = pixel_rays(cams, image, u, v)
    pixels = data.pixels(flat)
    if data.targets.dim() == 3:
        value = data.targets.reshape(-1)[pixels].float()
        channel_mask = losses.bayer_one_hot(data.pattern, v.long(), u.long())
        target = value[:, None] * channel_mask
    else:
        target = data.targets.reshape(-1, 3)[pixels].float()
        channel_mask = torch.ones_like(target)
    ratio = None if data.ratio is None else data.ratio[image].float()
    shutter = None if data.shutter is None else data.shutter[image].long()
    move = lambda x: None if x is None else x.to(device)  # noqa: E731
    return tuple(move(x) for x in (origins, dirs, target, channel_mask, ratio, shutter))


def clip_gradients(grads: list, clip_value: float, clip_norm: float) -> bool:
    """Clip gradient tensors in place by value, then by their global norm (the official code's
    order; torch's clip_grad_norm_ scale max_norm / (norm + 1e-6)). Returns False, leaving them
    untouched, when any is NaN or infinite (the step is to be skipped). One pass per tensor
    for each of the test (a sum, which NaN and ±inf reach; a finite sum past float32's 3.4e38
    counts as infinite), the clamp, the norm and the scaling."""
    if not grads or not bool(torch.isfinite(torch.stack([g.sum() for g in grads])).all()):
        return False
    if clip_value > 0:
        torch._foreach_clamp_min_(grads, -clip_value)
        torch._foreach_clamp_max_(grads, clip_value)
    if clip_norm > 0:
        norm = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
        scale = clip_norm / (float(norm) + 1e-6)
        if scale < 1:
            torch._foreach_mul_(grads, scale)
    return True


class StopRequest:
    """Turns SIGINT into a flag the loop checks between steps, so a Ctrl-C lands on a step
    boundary and is followed by a checkpoint (then KeyboardInterrupt is raised)."""

    def __init__(self):
        self.requested = False
        self.previous = None

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self.previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum, frame):
        self.requested = True

    def __exit__(self, *exc):
        if self.previous is not None:
            signal.signal(signal.SIGINT, self.previous)


class CheckpointError(Exception):
    """A checkpoint that cannot be used: truncated, corrupt, or carrying pickled code."""


def state_digest(state) -> str:
    """SHA-256 of a checkpoint's content: every tensor's dtype, shape and bytes and every plain
    value, in key order (the `digest` entry left out), as saved and as loaded back."""
    h = hashlib.sha256()

    def walk(x):
        if isinstance(x, torch.Tensor):
            t = x.detach().cpu().contiguous().reshape(-1)
            h.update(f"T{t.dtype}{tuple(x.shape)}".encode())
            h.update(t.view(torch.uint8).numpy().tobytes())
        elif isinstance(x, dict):
            h.update(b"{")
            for k in sorted(x, key=repr):
                if k != "digest":
                    h.update(repr(k).encode())
                    walk(x[k])
            h.update(b"}")
        elif isinstance(x, (list, tuple)):
            h.update(b"[" if isinstance(x, list) else b"(")
            for v in x:
                walk(v)
            h.update(b"]")
        else:
            h.update(f"{type(x).__name__}:{x!r};".encode())

    walk(state)
    return h.hexdigest()


def save_checkpoint(path: Path, state: dict) -> None:
    """Write `state` and its digest to `path`, keeping the checkpoint there as PREVIOUS until
    the new one is on disk in full: serialised in memory, written to a temp file beside it,
    synced and read back (the bytes must match), then renamed into place. At any moment of
    a kill, `path` or PREVIOUS holds a whole checkpoint; disk space peaks at two of them."""
    buffer = io.BytesIO()
    torch.save({**state, "digest": state_digest(state)}, buffer)
    data = buffer.getvalue()
    path = Path(path)
    previous, tmp = path.with_name(PREVIOUS), path.with_name(f".{path.name}.tmp{os.getpid()}")
    if path.exists():
        previous.unlink(missing_ok=True)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if tmp.read_bytes() != data:
            raise OSError(errno.EIO, "the checkpoint read back differs from what was written", str(tmp))
        if path.exists():
            os.replace(path, previous)
        os.replace(tmp, path)
    except OSError as e:
        e.filename = e.filename or str(tmp)  # a failed write names no file: name the one it was
        raise
    finally:
        tmp.unlink(missing_ok=True)


def read_checkpoint(path, device: str = "cpu") -> dict:
    """A checkpoint's state: tensors and plain data only (torch's weights-only unpickler), its
    digest checked where it has one. CheckpointError, in words, otherwise."""
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except FileNotFoundError:
        raise CheckpointError("missing") from None
    except pickle.UnpicklingError as e:
        found = re.search(r"GLOBAL ([\w.]+)", str(e))  # a class or function to call: code
        if found:
            raise CheckpointError(
                f"refused: it carries pickled code ({found.group(1)}), and checkpoints may hold only tensors "
                "and plain data"
            ) from None
        problem = re.search(r"WeightsUnpickler error:\s*([^\n]+)", str(e))
        detail = problem.group(1)[:120] if problem else "unpickling failed"
        raise CheckpointError(f"truncated or corrupt ({detail})") from None
    except (RuntimeError, EOFError, ValueError, OSError) as e:
        raise CheckpointError(f"truncated or corrupt ({str(e).splitlines()[0][:120] or type(e).__name__})") from None
    if not isinstance(state, dict) or "model" not in state:
        raise CheckpointError("not a checkpoint of this trainer (no model state)")
    if "digest" in state and state["digest"] != state_digest(state):
        raise CheckpointError("corrupt (its content does not match its digest)")
    return state


def latest_checkpoint(out_dir) -> tuple[dict | None, Path | None, list[str]]:
    """(state, path) of the newest usable checkpoint in `out_dir` (CHECKPOINT, else PREVIOUS;
    None, None without one) and one line for each unusable one before it."""
    problems = []
    candidates = [p for p in (Path(out_dir) / CHECKPOINT, Path(out_dir) / PREVIOUS) if p.is_file()]
    for i, path in enumerate(candidates):
        try:
            state = read_checkpoint(path)
        except CheckpointError as e:
            later = candidates[i + 1 :]
            problems.append(
                f"{path}: {e}; " + (f"resuming from {later[0].name}" if later else "training starts afresh")
            )
            continue
        return state, path, problems
    return None, None, problems


def load_model(path, device: str = "cpu") -> RadianceModel:
    """The model of a checkpoint, ready to render (CheckpointError for a file that is not one)."""
    state = read_checkpoint(path, device)
    try:
        cfg = TrainConfig(**{**state["config"], "device": device})
        model = build_model(
            cfg, space_from_dict(state["space"]), state["n_shutters"], state["reference_shutter"], state["resolution"]
        )
        model.load_state_dict(state["model"])
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"not a checkpoint of this trainer ({type(e).__name__}: {str(e)[:120]})") from None
    return model


class MetricsLog:
    """`metrics.csv`, rewritten atomically with every appended row (a few hundred rows at most)."""

    def __init__(self, path: Path, rows: list[dict]):
        self.path, self.rows = path, rows

    @classmethod
    def resume(cls, path: Path, last_step: int) -> "MetricsLog":
        """The log of a resumed run: rows past the checkpoint's step are dropped."""
        rows = []
        if path.exists():
            with open(path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) <= last_step]
        return cls(path, rows)

    def append(self, row: dict) -> None:
        self.rows.append(row)
        tmp = self.path.with_name(f".{self.path.name}.tmp{os.getpid()}")
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, METRIC_COLUMNS)
            writer.writeheader()
            writer.writerows(self.rows)
        os.replace(tmp, self.path)


def format_row(step, seconds, totals, heldout, lr, skipped, occupied) -> dict:
    """`heldout`: the scores of an evaluation at this step ({"psnr", optional "ssim"}), or None."""
    n = max(totals["count"], 1)
    scores = heldout or {}
    return {
        "step": step,
        "wall_s": f"{seconds:.3f}",
        "loss": f"{totals['loss'] / n:.6g}",
        "train_psnr": f"{mse_to_psnr(totals['mse'] / n):.3f}",
        "heldout_psnr": f"{scores['psnr']:.3f}" if "psnr" in scores else "",
        "heldout_ssim": f"{scores['ssim']:.4f}" if "ssim" in scores else "",
        "lr": f"{lr:.4g}",
        "samples_per_ray": f"{totals['samples'] / n:.2f}",
        "occupied": f"{occupied:.4f}",
        "skipped_steps": skipped,
    }


WARM_UP_RAYS = 61


def spaced(every: float, wall: float, share: float) -> float:
    """Training seconds until the next evaluation or checkpoint: `every`, or more, so that one
    costing `wall` seconds takes at most `share` of training (0: no such limit)."""
    return max(every, wall / share) if share > 0 else every


def warm_up(model: RadianceModel, data: TrainData, optimizer, device) -> None:
    """A forward and backward pass on a few rays before the clock starts, so that compiling the
    CPU kernels (`compiled.CpuCompiled`, tens of seconds on a loaded 2-core machine without a
    warm inductor cache) is not counted as training time. Its own random stream; the
    gradients are dropped, so a run is the same with or without it. WARM_UP_RAYS is a prime,
    a size no grid or sample count has: the compiler unifies equal sizes (64 rays and a 64³
    occupancy grid), and the first real batch would then compile again on the clock."""
    generator = torch.Generator().manual_seed(0)
    origins, dirs, _, _, ratio, shutter = sample_batch(data, WARM_UP_RAYS, generator, device)
    out = model.render_rays(origins, dirs, ratio, shutter, randomized=True, generator=generator)
    if out.rgb.requires_grad:
        out.rgb.sum().backward()
    optimizer.zero_grad()
    optimizer.discard()


def train(
    data: TrainData, space, cfg: TrainConfig, out_dir, evaluate=None, progress=None, resume: bool = True
) -> TrainResult:
    """Train (or resume from `out_dir/checkpoint.pt`) and return the model.

    `evaluate(model)` gives the held-out scores, {"psnr": dB} and optionally "ssim" (or the PSNR
    alone, a float), called every `eval_every_s` training seconds and at the end; `progress(row)`
    receives each metrics row (for a progress bar).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = out_dir / CHECKPOINT
    generator = torch.Generator().manual_seed(cfg.seed)
    rank, world = distributed.rank_and_world()
    jitter = generator if world == 1 else torch.Generator()  # each rank's own sample jitter
    state, resumed_from, _ = latest_checkpoint(out_dir) if resume else (None, None, [])
    if rank == 0 and resumed_from is not None and resumed_from != ckpt_path:
        ckpt_path.unlink(missing_ok=True)  # unusable: the next checkpoint must not keep it as the previous one
    if state is not None:
        model = build_model(cfg, space, data.n_shutters, data.reference_shutter, state["resolution"])
        model.load_state_dict(state["model"])
        optimizer = make_optimizer(cfg, model, row_sparse=world == 1)
        if "optimizer" in state:  # absent from a finished run's checkpoint: nothing is left to train
            optimizer.load_state_dict(state["optimizer"])
        generator.set_state(state["generator"])
        step, seconds, skipped, totals = state["step"], state["seconds"], state["skipped"], state["totals"]
        occupied, heldout = state["occupied"], state["heldout"]
        log = MetricsLog.resume(out_dir / METRICS, step)
    else:
        model = build_model(cfg, space, data.n_shutters, data.reference_shutter, generator=generator)
        activation = "exp" if cfg.mode == "raw" else "sigmoid"
        model.field.head.shift.fill_(colour_shift_for(mean_level(data, generator=generator), activation))
        optimizer = make_optimizer(cfg, model, row_sparse=world == 1)
        step, seconds, skipped, occupied, heldout = 0, 0.0, 0, 1.0, None
        totals = {"loss": 0.0, "mse": 0.0, "samples": 0.0, "count": 0}
        log = MetricsLog(out_dir / METRICS, [])
    regulariser = losses.REGULARISERS.get(cfg.regulariser)
    rgb_loss = losses.rgb_loss(cfg.loss if cfg.mode == "raw" else "l2", cfg.epsilon, cfg.power, cfg.noise)
    weighting = frames_weighted(cfg, data)  # fixed for the run: decided once
    average = IterateAverage(model)
    if state is not None and "average" in state:
        average.load_state_dict(state["average"])
    last_eval = last_ckpt = seconds
    ckpt_interval, eval_interval, cheapest = cfg.checkpoint_every_s, cfg.eval_every_s, math.inf
    overhead = {"warm_up_s": 0.0, "evaluation_s": 0.0, "evaluations": 0, "checkpoint_s": 0.0, "checkpoints": 0}

    def spent(kind: str, started: float) -> float:
        """Add the wall time since `started` to `overhead[kind_s]`, count it, return it."""
        wall = time.perf_counter() - started
        overhead[f"{kind}_s"] += wall
        overhead[f"{kind}s"] += 1
        return wall

    def checkpoint(final: bool):
        """Save the run; the final checkpoint leaves out Adam's moments, which only a resumed
        run needs."""
        nonlocal ckpt_interval
        if rank > 0:
            return
        started = time.perf_counter()
        save_checkpoint(
            ckpt_path,
            {
                "model": model.state_dict(),
                **({} if final or average.count == 0 else {"average": average.state_dict()}),
                "resolution": model.field.resolution,
                **({} if final else {"optimizer": optimizer.state_dict()}),
                "generator": generator.get_state(),
                "step": step,
                "seconds": seconds,
                "skipped": skipped,
                "totals": totals,
                "occupied": occupied,
                "heldout": heldout,
                "config": asdict(cfg),
                "space": space.to_dict(),
                "n_shutters": data.n_shutters,
                "reference_shutter": data.reference_shutter,
            },
        )
        ckpt_interval = spaced(cfg.checkpoint_every_s, spent("checkpoint", started), cfg.checkpoint_overhead)

    def run_evaluation():
        nonlocal heldout, eval_interval, cheapest
        if evaluate is not None and rank == 0:
            started = time.perf_counter()
            model.eval()
            # Eagerly: compiling the render loops took 10-25 s in the first evaluation on the
            # `360` preset, where eager scoring costs ~3.5 s more than compiled, and
            # `eval_overhead` allows a run only a few (4 in 600 s on a 12 MP capture).
            with torch.compiler.set_stance("force_eager"), average.applied():
                scores = evaluate(model)
            heldout = {k: float(v) for k, v in (scores if isinstance(scores, dict) else {"psnr": scores}).items()}
            model.train()
            cheapest = min(spent("evaluation", started), cheapest)  # not one slowed by other work
            eval_interval = spaced(cfg.eval_every_s, cheapest, cfg.eval_overhead)
        return heldout

    started = time.perf_counter()
    warm_up(model, data, optimizer, cfg.device)
    overhead["warm_up_s"] = time.perf_counter() - started
    with StopRequest() as stop:
        while progress_fraction(cfg, step, seconds) < 1.0:
            t0 = time.perf_counter()
            p = progress_fraction(cfg, step, seconds)
            target_res = resolution_at(cfg, p)
            if target_res != model.field.resolution:
                model.field.grow(target_res)
                optimizer = make_optimizer(cfg, model, row_sparse=world == 1)
                average = IterateAverage(model)  # the grown tables are new parameters
            if step >= cfg.occupancy_start and step % cfg.occupancy_every == 0:
                occupied = model.update_occupancy(generator)
            lr_factor = learning_rate_factor(cfg, step, p)
            for group in optimizer.param_groups:
                group["lr"] = group["base_lr"] * lr_factor
            origins, dirs, target, mask, ratio, shutter = sample_batch(
                data, cfg.batch_rays, generator, cfg.device, (rank, world)
            )
            if world > 1:
                jitter.manual_seed(distributed.rank_seed(cfg.seed, step))
            out = model.render_rays(origins, dirs, ratio, shutter, randomized=True, generator=jitter)
            weights = mask * losses.exposure_weight(out.rgb, ratio, *cfg.noise) if weighting else mask
            loss = rgb_loss(out.rgb, target, weights)
            if regulariser is not None and regulariser_weight(cfg, p) > 0:
                loss = loss + regulariser_weight(cfg, p) * regulariser(out.w, out.u_start, out.u_end).mean()
            loss = loss + grid_penalty(cfg, model.field, generator)
            optimizer.zero_grad()
            loss.backward()
            figures = (
                float(loss.detach()),
                float(losses.masked_mean((out.rgb.detach() - target).square(), mask)),
                float((out.w > 0).sum()) / len(origins),
                float(stop.requested),
            )
            if world > 1:  # the whole batch's gradients and figures, and a Ctrl-C on any rank, on every rank
                figures = distributed.average([q for g in optimizer.param_groups for q in g["params"]], figures)
            loss_value, mse, samples, stopping = figures
            if math.isfinite(loss_value) and clip_gradients(optimizer.gradients(), cfg.clip_value, cfg.clip_norm):
                optimizer.step()
                if cfg.average_from is not None and p >= cfg.average_from:
                    average.update()
                totals["loss"] += loss_value
                totals["mse"] += mse
                totals["samples"] += samples
                totals["count"] += 1
            else:
                optimizer.discard()
                skipped += 1
            step += 1
            seconds += time.perf_counter() - t0
            if world > 1:
                seconds = distributed.from_rank0(seconds)
            finished = progress_fraction(cfg, step, seconds) >= 1.0
            if finished and average.count > 0:  # the mean becomes the model, its occupancy refreshed
                average.commit()
                occupied = model.update_occupancy(generator)
            evaluated = None
            if finished or (cfg.eval_every_s > 0 and seconds - last_eval >= eval_interval):
                evaluated, last_eval = run_evaluation(), seconds
            if step % cfg.log_every == 0 or finished or evaluated is not None:
                row = format_row(step, seconds, totals, evaluated, optimizer.param_groups[0]["lr"], skipped, occupied)
                if rank == 0:
                    log.append(row)
                totals = {"loss": 0.0, "mse": 0.0, "samples": 0.0, "count": 0}
                if progress is not None:
                    progress(row)
            requested = stop.requested if world == 1 else stopping > 0
            if finished or requested or seconds - last_ckpt >= ckpt_interval:
                checkpoint(final=finished)
                last_ckpt = seconds
            if requested:
                raise KeyboardInterrupt
    if rank == 0:
        (out_dir / PREVIOUS).unlink(missing_ok=True)  # the final checkpoint is written in full
    scores = heldout or {}
    return TrainResult(model, step, seconds, skipped, scores.get("psnr"), scores.get("ssim"), ckpt_path, overhead)
