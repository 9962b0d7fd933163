"""`rawtool bounds`: near/far depth bounds per image and for the scene, and the scene normalisation.

Per registered image: the z-depths (along the camera axis) of the 3D points it observes,
keeping points with a small reprojection error and a long enough track; near/far are low/high
percentiles of them (0.1 and 99.9 by default, as LLFF's `imgs2poses`). The scene's near/far
follow NeRF's LLFF loader for near, 0.9 × the smallest per-image near, and take 1.1 × the largest
per-image far (LLFF's NDC rays run to infinity; ours stop at far, so far needs a margin too:
the far corners of a scene often carry no feature points).
`tighten` narrows both (1st/99th percentiles, no margin), after the supplement's observation
that COLMAP's bounds are often too wide; `near`/`far` override the scene values.

The training normalisation is detected from the camera distribution (forward-facing → NDC, as
the paper's captures; cameras around the scene → 360°, contracted) unless `layout` is given.
On a synthetic scene the bounds are compared with the true depth range of the visible
geometry (synth's depth maps), in the true units through the poses' similarity alignment.

Outputs in `bounds/`: `bounds.json` (per image and scene near/far, the normalisation) and
LLFF `poses_bounds.npy`.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from rawtool.cameras import Cameras
from rawtool.declare import Options, Record, Stage, option
from rawtool.errors import RawtoolError
from rawtool.geometry import camera_depths, depth_bounds, detect_layout, normalisation
from rawtool.io import colmap
from rawtool.scene import ARTIFACTS, COLMAP_SUFFIXES, Scene, StageWriter, manifests_input, write_json_atomic

DEFAULT_PERCENTILES = (0.1, 99.9)
TIGHT_PERCENTILES = (1.0, 99.0)
NEAR_MARGIN = 0.9  # NeRF's LLFF loader: near = 0.9 · min(near_i)
FAR_MARGIN = 1.1  # far = 1.1 · max(far_i): rays stop at far
MIN_POINTS = 20  # fewer filtered points than this in an image: use all of its points
MIN_TAIL = 3  # points at or beyond each bound (see geometry.depth_bounds)
TRIANGULATION_SIZE = 1600  # longest side for SIFT when triangulating shipped poses (as `poses`' default)


@dataclass
class BoundsOptions(Options):
    """Options of `rawtool bounds`."""

    percentiles: tuple[float, float] | None = option(
        None,
        "Per-image near/far percentiles of the point depths [default: 0.1 99.9, as LLFF; 1 99 with --tighten].",
        min=0,
        max=100,
        metavar="LOW HIGH",
    )
    near: float | None = option(
        None, "Override the scene's near bound (scene units of poses/cameras.json).", min=0, min_open=True
    )
    far: float | None = option(None, "Override the scene's far bound.", min=0, min_open=True)
    tighten: bool = option(
        False,
        "Tighter bounds: 1st/99th percentiles and no 0.9 near margin (COLMAP's bounds are often too wide, supplement).",
    )
    max_error: float = option(
        2.0,
        "Keep points with reprojection error up to this many pixels (at the SIFT image size).",
        min=0,
        min_open=True,
    )
    min_track_length: int = option(3, "Keep points seen in at least this many images.", min=1)
    layout: str = option(
        "auto",
        "Training normalisation: forward-facing (NDC) or 360° (contracted); auto detects it from the cameras.",
        choices=("auto", "forward", "360"),
    )

    def __post_init__(self):
        super().__post_init__()
        if self.percentiles is not None and not self.percentiles[0] < self.percentiles[1]:
            raise RawtoolError(f"--percentiles {self.percentiles[0]:g} {self.percentiles[1]:g}: need LOW < HIGH")
        if self.near is not None and self.far is not None and self.far <= self.near:
            raise RawtoolError(f"--far {self.far:g} must exceed --near {self.near:g}")


@dataclass
class BoundsOutput(Record):
    """What `bounds` hands on: the scene's near/far and its training space."""

    stage: ClassVar[str] = "bounds"
    near: float
    far: float
    layout: str  # "forward" (NDC) | "360" (contracted)


def image_bounds(
    c2w: np.ndarray, observed: dict, low: float, high: float, max_error_px: float, min_track_length: int
) -> dict:
    """Near/far of one image from the points it observes (`colmap.observed_points` entry)."""
    z = camera_depths(c2w, observed["xyz"])
    front = z > 0
    keep = front & (observed["error"] <= max_error_px) & (observed["track_length"] >= min_track_length)
    filtered = int(keep.sum()) >= MIN_POINTS
    use = keep if filtered else front
    if not use.any():
        return {"points": int(len(z)), "points_kept": 0, "near": None, "far": None, "filtered": False}
    near, far = depth_bounds(z[use], low, high, MIN_TAIL)
    return {"points": int(len(z)), "points_kept": int(use.sum()), "near": near, "far": far, "filtered": filtered}


def _truth_ranges(scene: Scene) -> dict | None:
    truth = scene.synth_truth()
    return None if truth is None else {v["name"]: v["depth_range"] for v in truth["views"]}


def percentiles_reason(low: float, high: float, cfg: BoundsOptions) -> str:
    why = f"per image near/far = the {low:g} / {high:g} percentiles of its point depths, each with ≥ {MIN_TAIL} points "
    if cfg.tighten and cfg.percentiles is None:
        return why + "beyond it (--tighten)"
    return why + ("beyond it (LLFF's imgs2poses)" if (low, high) == DEFAULT_PERCENTILES else "beyond it")


def point_filter_reason(max_error_px: float, cfg: BoundsOptions, unfiltered: int) -> str:
    """`unfiltered`: images with too few passing points, which keep all theirs."""
    why = (
        f"points with reprojection error ≤ {max_error_px:.3g} px (full-size pixels; {cfg.max_error:g} px at the "
        f"feature size) and tracks of ≥ {cfg.min_track_length} images"
    )
    return why + (f"; all points kept for {unfiltered} image(s) with < {MIN_POINTS} passing" if unfiltered else "")


def scene_bounds_reason(margin: float, far_margin: float, tighten: bool) -> str:
    why = f"near = {margin:g} × the smallest image near, far = {far_margin:g} × the largest image far"
    if tighten:
        return why + " (--tighten: no margin)"
    return why + (" (LLFF's near margin; far's as our rays stop at far)" if far_margin > 1 else "")


def layout_reason(layout: str, angle: float | None) -> str:
    """`angle`: the widest viewing direction from the mean, None when `--layout` set it."""
    if angle is None:
        why = "set by --layout"
    elif layout == "forward":
        why = (
            f"every camera looks within {angle:.1f}° of the mean viewing direction (≤ 45°): forward-facing, rays in "
            "NDC as the paper's captures"
        )
    else:
        why = (
            f"viewing directions spread up to {angle:.1f}° from their mean (> 45°): cameras around the scene, 360° "
            "unbounded (contracted)"
        )
    if layout == "forward":
        return why + "; recentred on the average pose, scaled by 1/(0.75·near)"
    return why + "; centred on the cameras' focus point, farthest camera at radius 1"


def run(scene: Scene, cfg: BoundsOptions | None = None) -> dict:
    """Near/far bounds per image and for SCENE, and its training normalisation; returns the manifest."""
    cfg = cfg or BoundsOptions()
    scene.require("poses")
    cams = json.loads(scene.artifact("poses", "cameras").read_text())
    views = cams["views"]
    if not views:
        raise RawtoolError(f"{scene.artifact('poses', 'cameras')}: no registered views; rerun `rawtool poses`")
    cameras = Cameras.from_json(cams, scene.artifact("poses", "cameras"))
    names, c2w = list(cameras.names), cameras.c2w
    low, high = cfg.percentiles or (TIGHT_PERCENTILES if cfg.tighten else DEFAULT_PERCENTILES)
    margin, far_margin = (1.0, 1.0) if cfg.tighten else (NEAR_MARGIN, FAR_MARGIN)

    with StageWriter(scene, "bounds", cfg.config()) as w:
        w.record_inputs(STAGE.inputs(scene))
        per_view = {}
        rec, feature_scale = None, cams.get("feature_scale", 1.0)
        if cams["model"] is not None:
            rec = colmap.read_model(scene.root / cams["model"])
        elif not cams.get("shipped_bounds") and (cfg.near is None or cfg.far is None):
            rec, feature_scale = _triangulated(scene, w, cameras, cams)
        if rec is not None:
            source = cams["model"] or ARTIFACTS["bounds"]["sparse"]
            observed = colmap.observed_points(rec)
            by_stem = {Path(n).stem: o for n, o in observed.items()}
            max_error_px = cfg.max_error / feature_scale
            for name, m in zip(names, c2w):
                per_view[name] = image_bounds(m, by_stem[name], low, high, max_error_px, cfg.min_track_length)
            w.decide("source", source, f"z-depths of the 3D points each image observes in {source}")
            w.decide("percentiles", [low, high], percentiles_reason(low, high, cfg))
            unfiltered = [n for n, b in per_view.items() if not b["filtered"]]
            w.decide(
                "point_filter",
                {"max_error_px": max_error_px, "min_track_length": cfg.min_track_length},
                point_filter_reason(max_error_px, cfg, len(unfiltered)),
            )
            for n in [n for n, b in per_view.items() if b["near"] is None]:
                w.warn(f"{n}: observes no 3D point in front of it; the scene bounds leave it out")
        elif cams.get("shipped_bounds"):
            far_margin = 1.0  # shipped bounds are used as they are
            for name in names:
                near, far = cams["shipped_bounds"][name]
                per_view[name] = {"points": None, "points_kept": None, "near": near, "far": far, "filtered": False}
            w.decide("source", "poses_bounds.npy", "the scene ships no 3D points: per image near/far as shipped")
        else:  # shipped poses without points, and --near/--far given: nothing to triangulate
            for name in names:
                per_view[name] = {"points": None, "points_kept": None, "near": cfg.near, "far": cfg.far}
                per_view[name]["filtered"] = False
            margin = far_margin = 1.0
            w.decide("source", "--near/--far", f"the scene's poses ({cams['source']}) come without 3D points")

        valid = [b for b in per_view.values() if b["near"] is not None]
        if not valid:
            raise RawtoolError(f"{scene.root / source}: no image observes any 3D point; rerun `rawtool poses`")
        near = margin * min(b["near"] for b in valid)
        far = far_margin * max(b["far"] for b in valid)
        w.decide("scene_bounds", [near, far], scene_bounds_reason(margin, far_margin, cfg.tighten))
        if cfg.near is not None or cfg.far is not None:
            near = cfg.near if cfg.near is not None else near
            far = cfg.far if cfg.far is not None else far
            if far <= near:
                raise RawtoolError(f"near {near:g} ≥ far {far:g}; pass both --near and --far")
            w.decide(
                "override", [near, far], "--near/--far replace the scene bounds and every image's poses_bounds.npy row"
            )
            for b in per_view.values():
                b["near"], b["far"] = near, far

        layout, angle = detect_layout(c2w) if cfg.layout == "auto" else (cfg.layout, None)
        norm = normalisation(c2w, layout, near)
        w.decide(
            "normalisation",
            {"layout": layout, "ndc": norm["ndc"], "scale": norm["scale"]},
            layout_reason(layout, angle),
        )

        w.figures.update({"views": len(names), "near": near, "far": far, "layout": layout})
        truth = _truth_ranges(scene)
        if truth is not None and "truth_alignment" in cams:
            w.figures.update(_against_truth(per_view, truth, cams["truth_alignment"]["scale"], near, far))
        if scene.poses_bounds.is_file() and cams["source"] != "poses_bounds.npy":
            _, shipped = colmap.read_poses_bounds(scene.poses_bounds)
            w.figures.update({"shipped_near": float(shipped[:, 0].min()), "shipped_far": float(shipped[:, 1].max())})
        write_json_atomic(
            w.path("bounds"),
            {
                "convention": "z-depths along each camera's viewing axis, in the units of poses/cameras.json",
                "scene": {"near": near, "far": far},
                "views": [{"name": n, **per_view[n]} for n in names],
                "normalisation": norm,
            },
        )
        _write_llff(w, cams, cameras, per_view, near, far, cfg)
        return w.commit(BoundsOutput(near, far, layout))


def _triangulated(scene: Scene, w: StageWriter, cameras: Cameras, cams: dict):
    """(model, feature scale) of 3D points triangulated on the shipped poses (`colmap.triangulate`:
    SIFT on the camera images at up to TRIANGULATION_SIZE px, every pair matched), written to
    bounds/sparse/0; a one-line error where the views have no camera images."""
    files = [scene.root / v["file"] for v in cams["views"]]
    folders = {f.parent for f in files}
    if len(folders) != 1 or any(f.suffix.lower() not in COLMAP_SUFFIXES for f in files):
        raise RawtoolError(
            f"{scene.artifact('poses', 'cameras')}: poses from {cams['source']} without 3D points, and no camera "
            "images (in one folder) to triangulate them from; pass --near and --far"
        )
    work = w.dir() / ".work"
    work.mkdir()
    rec = colmap.triangulate(cameras, folders.pop(), [f.name for f in files], work, TRIANGULATION_SIZE)
    colmap.write_model(rec, w.path("sparse"))
    shutil.rmtree(work)
    scale = min(1.0, TRIANGULATION_SIZE / max(cameras.width, cameras.height))
    w.decide(
        "triangulation",
        {
            "points3D": int(rec.num_points3D()),
            "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
        },
        f"the poses ({cams['source']}) come without 3D points: SIFT at ≤ {TRIANGULATION_SIZE} px, every image pair "
        "matched and verified, points triangulated by COLMAP with the poses and intrinsics fixed "
        f"(in {ARTIFACTS['bounds']['sparse']})",
    )
    return rec, scale


def _write_llff(w: StageWriter, cams: dict, cameras: Cameras, per_view, near, far, cfg) -> None:
    if cams["source"] == "poses_bounds.npy" and cfg.near is None and cfg.far is None:
        w.decide("poses_bounds", "left out", "the scene ships poses_bounds.npy and these bounds are its own")
        return
    rows = np.array(
        [
            [
                per_view[n]["near"] if per_view[n]["near"] is not None else near,
                per_view[n]["far"] if per_view[n]["far"] is not None else far,
            ]
            for n in cameras.names
        ]
    )
    colmap.write_poses_bounds(w.path("poses_bounds"), cameras, rows)
    w.decide(
        "poses_bounds",
        "written",
        f"LLFF rows for {len(cameras)} views sorted by name, hwf "
        f"{cameras.height}×{cameras.width}, focal {cameras.fx:.2f} px"
        + ("" if cameras.fx == cameras.fy else f" (fx; fy {cameras.fy:.2f} px)")
        + (
            ""
            if not any(cameras.distortion)
            else f"; LLFF stores no distortion (this {cameras.model} camera has k1={cameras.distortion[0]:.3g}): "
            "undistort the images for LLFF loaders, or use transforms.json"
        ),
    )


def _against_truth(per_view: dict, truth: dict, scale: float, near: float, far: float) -> dict:
    """Estimated bounds in the true units against the true depth ranges of the visible geometry."""
    names = [n for n, b in per_view.items() if b["near"] is not None and n in truth]
    true_near = min(truth[n][0] for n in names)
    true_far = max(truth[n][1] for n in names)
    enclosed = [per_view[n]["near"] * scale <= truth[n][0] and per_view[n]["far"] * scale >= truth[n][1] for n in names]
    for n in names:
        per_view[n]["true_near"], per_view[n]["true_far"] = truth[n]
    est_near, est_far = near * scale, far * scale
    near_err = [abs(per_view[n]["near"] * scale / truth[n][0] - 1) for n in names]
    far_err = [abs(per_view[n]["far"] * scale / truth[n][1] - 1) for n in names]
    return {
        "true_near": true_near,
        "true_far": true_far,
        "near_true_units": est_near,
        "far_true_units": est_far,
        "encloses_truth": bool(est_near <= true_near and est_far >= true_far),
        "width_ratio": (est_far - est_near) / (true_far - true_near),
        "views_enclosing_truth": float(np.mean(enclosed)),
        "view_near_rel_error": float(np.mean(near_err)),
        "view_far_rel_error": float(np.mean(far_err)),
    }


STAGE = Stage(
    "bounds",
    "near/far per image and scene, scene normalisation",
    BoundsOptions,
    run,
    inputs=manifests_input("poses"),
    upstream=("poses",),
    progress=False,
)
