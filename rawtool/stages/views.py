"""The views of a posed scene, and of a trained one: cameras, the train/test split, exposures,
noisy frames, ground truth and the display exposure. Shared by `train`, `render`, `eval` and
`defocus` (not a stage itself: it reads upstream artifacts only through `Scene`).

Conventions: views are those of `poses/cameras.json` that match an ingested frame (by name,
case-folded: `scene.view_key`), in that order, named as posed; `cameras` are
`nerf.rays.Cameras` at the ingested frames' size; indices below index that list. Noisy frames
are the ingested, normalised Bayer mosaics (H×W, or H×W×3 for linear DNGs) at their own
exposure; `ratio` is t_i / t_max (1 for the longest shutter).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from nerf.rays import Cameras
from rawtool.errors import RawtoolError
from rawtool.io.images import read_exr
from rawtool.raw.align import truth_white
from rawtool.scene import Scene, files_line, view_key
from rawtool.stages.bounds import BoundsOutput
from rawtool.stages.ingest import IngestOutput
from rawtool.stages.poses import PosesOutput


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


def ground_truth(scene: Scene, name: str) -> np.ndarray | None:
    """The clean camera-RGB view `name` of a synthetic scene (H×W×3), or None."""
    path = scene.artifact("synth", "linear", view=name)
    return read_exr(path)[0] if path.is_file() else None


@dataclass
class PosedViews:
    """The posed, ingested views of a scene (see the module's conventions)."""

    names: list
    frames: list  # ingest records, one per view
    cameras: Cameras
    bayer: np.ndarray  # all ingested frames (memory-mapped); `noisy(i)` picks a view's
    saturated: np.ndarray  # their saturation masks (memory-mapped)
    pattern: tuple | None  # CFA pattern, None for linear DNGs
    raw_to_rgb: np.ndarray  # camera RGB → linear sRGB of the first view
    multi_exposure: bool
    layout: str  # "forward" | "360"
    near: float
    far: float
    left_out: str | None = None  # the one warning line of `left_out_message`, when views were left out

    @property
    def ratio(self) -> torch.Tensor:
        return torch.tensor([f["exposure_ratio"] for f in self.frames])

    @property
    def shutter(self) -> torch.Tensor:
        return torch.tensor([f["shutter_index"] for f in self.frames])

    def index(self, name: str) -> int:
        if name not in self.names:
            raise RawtoolError(f"no posed view named {name!r}; views are {', '.join(self.names[:5])}…")
        return self.names.index(name)

    def noisy(self, i: int) -> np.ndarray:
        """The ingested frame of view i (normalised, at its own exposure)."""
        return np.array(self.bayer[self.frames[i]["index"]], dtype=np.float32)

    def exposure(self, i: int) -> tuple[float | None, int | None]:
        """(ratio, shutter) to render view i at its own exposure (None, None: one exposure)."""
        if not self.multi_exposure:
            return None, None
        return float(self.frames[i]["exposure_ratio"]), int(self.frames[i]["shutter_index"])

    def display_white(self, i: int, p: float = 97.0) -> float:
        """The display exposure of renders at the reference exposure: the p-th percentile of
        view i's colour-corrected linear image scaled to the reference exposure (the official
        code's choice, its training image 0)."""
        reference = self.noisy(i) / np.float32(self.frames[i]["exposure_ratio"])
        return truth_white(reference, np.asarray(self.frames[i]["raw_to_rgb"]), self.pattern, p)


def left_out_message(images: list[str], frames: list[str]) -> str | None:
    """The warning line of the posed images without a raw frame and the raw frames without a
    posed image (files, as the scene names them), None when there are none."""
    kinds = ((images, "posed image(s) without a raw frame"), (frames, "raw frame(s) without a posed image"))
    return files_line(kinds, "left out of training")


def load_views(scene: Scene) -> PosedViews:
    """The posed views of an ingested, posed and bounded scene: those with both a pose and a
    raw frame (`left_out` names the others)."""
    bayer, saturated, frames, _ = scene.load_ingest()
    posed = PosesOutput.cameras(scene)
    scene.require("bounds")
    path = scene.artifact("poses", "cameras")
    limits = BoundsOutput.read(scene)
    by_key = {view_key(f["name"]): f for f in frames}  # IMG_1234.DNG is the view of img_1234.jpg
    names = [n for n in posed.names if view_key(n) in by_key]
    files = {v["name"]: v.get("file", v["name"]) for v in json.loads(path.read_text())["views"]}
    posed_keys = {view_key(n) for n in posed.names}
    left_out = left_out_message(
        [files.get(n, n) for n in posed.names if view_key(n) not in by_key],
        [f["file"] for f in frames if view_key(f["name"]) not in posed_keys],
    )
    if len(names) < 2:
        raise RawtoolError(
            f"{path}: fewer than 2 posed views match the ingested frames; rerun `rawtool poses {scene.root}`"
        )
    records = [by_key[view_key(n)] for n in names]
    h, w = bayer.shape[1:3]
    linear = bayer.ndim == 4
    # Intrinsics are in pixels of the images COLMAP read; the raw frames may be larger or binned.
    cameras = posed.select(names).scaled(w, h).to_nerf()
    return PosedViews(
        names=names,
        frames=records,
        cameras=cameras,
        bayer=bayer,
        saturated=saturated,
        pattern=None if linear else tuple(map(tuple, records[0]["metadata"]["cfa_pattern"])),
        raw_to_rgb=np.asarray(records[0]["raw_to_rgb"], dtype=np.float32),
        multi_exposure=IngestOutput.read(scene).exposure_scaling,
        layout=limits.layout,
        near=limits.near,
        far=limits.far,
        left_out=left_out,
    )


@dataclass
class TrainedRun:
    """A finished training run (`train` or `train_ldr`) of the scene's views."""

    stage: str
    manifest: dict
    checkpoint: Path
    mode: str  # "raw" | "ldr"
    train: list  # view indices
    test: list
    command: str  # the command that trains it again

    def load_model(self, device: str = "cpu"):
        """The trained model; a one-line error for a checkpoint that is not one (truncated,
        corrupt, or carrying pickled code, which is never run)."""
        from nerf.trainer import CheckpointError, load_model

        try:
            return load_model(self.checkpoint, device)
        except CheckpointError as e:
            raise RawtoolError(f"{self.checkpoint}: {e}; rerun `{self.command}`") from None


def trained_run(scene: Scene, views: PosedViews, stage: str = "train") -> TrainedRun:
    """The run of `stage`: its manifest, checkpoint and split (a one-line error when missing)."""
    from rawtool.stages.train import TrainOutput

    m = scene.require(stage)
    record = TrainOutput.read(scene, stage)
    checkpoint = scene.verified(stage, "checkpoint")
    test = [views.names.index(n) for n in record.holdout if n in views.names]
    train = [i for i in range(len(views.names)) if i not in set(test)]
    return TrainedRun(stage, m, checkpoint, record.mode, train, test, scene.command_for(stage))


def load_trained(scene: Scene, stage: str = "train") -> tuple[PosedViews, TrainedRun]:
    """The posed views and the training run: `train` is required first, so that a scene
    without one is told to train."""
    scene.require(stage)
    views = load_views(scene)
    return views, trained_run(scene, views, stage)


def check_device(device: str) -> None:
    """A one-line error when `--device cuda` is asked for where torch sees no GPU."""
    import torch

    if device == "cuda" and not torch.cuda.is_available():
        raise RawtoolError("--device cuda: torch sees no CUDA device here; use --device cpu")
