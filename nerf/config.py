"""The training run's options as plain data (no torch import: the command line reads the
defaults from here, so `rawtool train --help` and `rawtool status` start fast)."""

from dataclasses import dataclass
from dataclasses import field as dataclass_field

# ε and p of the reweighted loss's weight (sg(ŷ) + ε)^-p (supplement eq. 18).
EPSILON = 1e-3
POWER = 1.0
# The weight regulariser's weight by mode, relative to each mode's rendering loss (supplement
# §3.2: 1e-2 … 1e-1). The LDR baseline's sRGB L2 is ~10× smaller than RawNeRF's reweighted L2,
# and at 0.1 the regulariser won on the `360` preset: all weight right in front of each camera,
# held-out 6.7 dB after 600 steps, against 18.7 dB at 0.01 and 19.0 dB without (400 steps).
# The raw mode's `srgb_l2` loss is on the LDR scale too: on the `360` preset (470 steps) it
# collapsed at 0.1 (8.3 dB, all weight in front of the cameras) and trained at 0.01 (17.0 dB).
REGULARISER_WEIGHTS = {"raw": 0.1, "ldr": 0.01}
# The raw mode's rendering losses (`nerf.losses.rgb_loss`): the reweighted L2 of eq. 3 and the
# alternatives of supplement §3.3.
RGB_LOSSES = ("reweighted_l2", "reweighted_l1", "l2", "l1", "log_l2", "srgb_l2", "nll")


def default_regulariser_weight(mode: str, loss: str) -> float:
    """REGULARISER_WEIGHTS' entry for a run: the LDR baseline's for the losses on the sRGB scale
    (its own L2, and the raw mode's `srgb_l2`), RawNeRF's for the others."""
    return REGULARISER_WEIGHTS["ldr" if mode == "ldr" or loss == "srgb_l2" else "raw"]


@dataclass
class TrainConfig:
    """Every option of a training run (defaults: the fast CPU configuration for RawNeRF)."""

    steps: int = 3000
    time_budget: float | None = None  # seconds of training; the schedule then ends with the budget (None: steps)
    batch_rays: int = 2048
    seed: int = 0
    device: str = "cpu"
    mode: str = "raw"  # "raw": reweighted L2 on raw data, exp colour; "ldr": plain L2 on sRGB, sigmoid colour
    loss: str = "reweighted_l2"  # raw mode's rendering loss, one of RGB_LOSSES (ldr: always plain L2)
    noise: tuple = ()  # (shot, read) of the data, normalised raw units: the "nll" loss's noise model
    # Several shutter speeds and a noise model: weight each frame's values by their precision
    # (`losses.exposure_weight`) in every raw loss but nll, which weighs by the noise model itself.
    exposure_weighting: bool = True
    epsilon: float = EPSILON
    power: float = POWER
    regulariser: str = "weight_variance"  # or "distortion" or "none"
    regulariser_weight: float | None = None  # None: default_regulariser_weight(mode, loss)
    regulariser_anneal: float = 0.0  # fraction of training over which its weight ramps 0 → 1 (0: none)
    tv_weight: float = 0.0  # total variation of the colour grid (`losses.grid_tv`, on `tv_vertices` random vertices)
    tv_density_weight: float = 0.0  # the same on the density grid
    tv_vertices: int = 16384
    lr_density: float = 0.1
    lr_grid: float = 0.1
    lr_net: float = 0.01
    lr_final_ratio: float = 0.05
    # Progress from which the parameters' running mean is kept and is the final model
    # (`nerf.averaging`; after the last growth); None: the last iterate
    average_from: float | None = None
    warmup_steps: int = 20
    clip_value: float = 0.1
    clip_norm: float = 0.1
    density_encoder: str = "grid"
    colour_encoder: str = "grid"
    field_options: dict = dataclass_field(default_factory=lambda: {"colour_components": 3})
    resolution: tuple = (256, 192, 64)
    initial_resolution: tuple = (128, 96, 32)
    # Fractions of the run (`trainer.progress_fraction`: of its steps or its time budget) at which
    # the resolution steps up; 1/6 is step 500 of the default 3000.
    growth: tuple = (1 / 6,)
    samples_per_ray: int = 32
    importance_samples: int = 0  # points per ray drawn from the coarse weights, splitting the intervals (0: none)
    occupancy_resolution: tuple = (64, 64, 64)
    occupancy_alpha: float = 1e-2
    occupancy_every: int = 16
    occupancy_start: int = 32
    log_every: int = 50
    eval_every_s: float = 30.0  # training seconds between `evaluate` calls (0: only at the end)
    checkpoint_every_s: float = 30.0  # training seconds between checkpoints (always one at the end)
    # ... and at least the last checkpoint's wall time / this apart, so that writing them takes
    # at most this share of training (a 12 MP model's 640 MB took ~6 s each: 20 % of a run
    # checkpointing every 30 s); 0: no such limit
    checkpoint_overhead: float = 0.05
    # Held-out evaluations likewise: at least the cheapest one's wall time / this apart in
    # training seconds (the `360` preset's 3 views took ~3.5 s each compiled: 12 % of a run
    # scoring every 30 s); the final one always runs; 0: no such limit
    eval_overhead: float = 0.05
