"""`rawtool poses`: camera poses by COLMAP (pycolmap, CPU SIFT), retried until enough images register.

Inputs: `images/*` (camera JPEGs), or where a scene has none, previews made from the ingested
raw frames by the §4.3 postprocessing. A scene that ships poses (`sparse/0`, or only
`poses_bounds.npy`, the RawNeRF dataset layout) is read instead of running COLMAP, unless
`force`.

COLMAP runs as the paper's users run it by hand, automated: one shared camera, exhaustive
matching for small scenes and sequential matching (with keyframe loop closure) for large ones,
incremental mapping with an explicit seed; when fewer than `min_registered` of the images
register, it retries with new seeds and, on later attempts, relaxed low-light options (fewer
initial inliers, a smaller initial triangulation angle, a lower SIFT peak threshold). It keeps
the best model (most registered images, then lowest reprojection error). Every attempt is in
the manifest. On a synthetic scene each attempt is scored against the ground-truth cameras.

Outputs in `poses/`: `sparse/0/` (COLMAP binary model), `cameras.json` (our poses: c2w in
OpenCV axes, shared intrinsics and distortion), `transforms.json` (nerfstudio), and
`previews/*.jpg` when COLMAP ran on previews.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from rawtool import orientation
from rawtool.cameras import Cameras
from rawtool.declare import Options, Record, Stage, option
from rawtool.errors import RawtoolError
from rawtool.geometry import pose_errors
from rawtool.io import colmap
from rawtool.io.images import write_jpeg
from rawtool.progress import progress as progress_bar
from rawtool.raw.tonemap import linear_rgb, tonemap
from rawtool.scene import Scene, StageWriter, files_line, one_per_view, poses_inputs, view_key, write_json_atomic
from rawtool.stages.ingest import IngestOutput

MIN_IMAGES = 3
EXHAUSTIVE_MAX_IMAGES = 100  # above this, exhaustive matching's N² pairs cost more than they give
CONVENTION = (
    "c2w is camera-to-world, OpenCV/COLMAP axes (+x right, +y down, +z forward); "
    "intrinsics in pixels of the images COLMAP read, pixel centres at (i + 0.5, j + 0.5); "
    "distortion as COLMAP/OpenCV k1, k2 (radial), p1, p2 (tangential)"
)

# Options per attempt (NOTES.md §2, low-light failures): attempt 1 is COLMAP's defaults;
# attempt 2 relaxes the initial pair as LLFF did for forward-facing captures (4°), attempt 3
# further; attempts 4 and on also lower the SIFT peak threshold, which helps dim, low-contrast
# JPEGs (on very noisy ones it adds noise features: hence last). The last entry repeats.
RELAXATION = (
    {},
    {"init_min_num_inliers": 30, "init_min_tri_angle": 4.0, "abs_pose_min_num_inliers": 15},
    {"init_min_num_inliers": 15, "init_min_tri_angle": 2.0, "abs_pose_min_num_inliers": 10},
    {
        "init_min_num_inliers": 15,
        "init_min_tri_angle": 2.0,
        "abs_pose_min_num_inliers": 10,
        "sift_peak_threshold": 0.004,
    },
    {
        "init_min_num_inliers": 15,
        "init_min_tri_angle": 2.0,
        "abs_pose_min_num_inliers": 10,
        "sift_peak_threshold": 0.002,
    },
)


class PosesFailed(RawtoolError):
    """COLMAP registered too few images in every attempt; `attempts` holds their records."""

    def __init__(self, message: str, attempts: list):
        super().__init__(message)
        self.attempts = attempts


@dataclass
class PosesOptions(Options):
    """Options of `rawtool poses`."""

    camera_model: str = option(
        "SIMPLE_RADIAL", "COLMAP camera model, one camera shared by all images.", choices=colmap.CAMERA_MODELS
    )
    matcher: str = option(
        "auto",
        "Image pairs to match: auto = exhaustive up to 100 images, else sequential with loop closure.",
        choices=("auto", "exhaustive", "sequential"),
    )
    seed: int = option(0, "Random seed of attempt 1 (attempt k uses seed + k - 1).")
    attempts: int = option(5, "Mapping attempts before giving up.", min=1)
    min_registered: float = option(
        1.0, "Share of the images that must register (1 = all); below it, retry.", min=0, max=1, min_open=True
    )
    max_image_size: int = option(
        1600, "Longest side in pixels for SIFT (keypoints are scaled back); 0 = full size.", min=0
    )
    options: dict = option(
        {},
        "A COLMAP option for one attempt (a number) or all (default), e.g. "
        "1:init_min_num_inliers=50; repeatable. Keys: init_min_num_inliers, init_min_tri_angle, "
        "abs_pose_min_num_inliers, sift_peak_threshold, … (see README).",
        flags=("--option",),
        metavar="[ATTEMPT:]KEY=VALUE",
        parse=lambda v: parse_options(v),
    )
    force: bool = option(False, "Run COLMAP even when the scene ships poses (sparse/0, poses_bounds.npy).")


@dataclass
class PosesOutput(Record):
    """What `poses` hands on; `cameras(scene)` reads the registered views' cameras."""

    stage: ClassVar[str] = "poses"
    source: str  # "colmap" | "sparse/0" | "transforms.json" | "poses_bounds.npy"
    registered: list
    unregistered: list

    @staticmethod
    def cameras(scene: Scene) -> Cameras:
        """The cameras of the registered views (`poses/cameras.json`), in its order."""
        path = scene.artifact("poses", "cameras")
        scene.require("poses")
        return Cameras.from_json(json.loads(path.read_text()), path)


def parse_options(items) -> dict:
    """`--option` values `[ATTEMPT:]KEY=VALUE` (ATTEMPT a number or `all`, default all) → the
    `options` of PosesOptions."""
    out: dict = {}
    for item in items or ():
        target, _, assignment = item.rpartition(":") if ":" in item else ("all", "", item)
        key, eq, value = assignment.partition("=")
        if not eq or key not in colmap.ATTEMPT_OPTIONS or not (target == "all" or target.isdigit()):
            raise RawtoolError(
                f"--option {item!r}: expected [ATTEMPT:]KEY=VALUE with ATTEMPT a number or "
                f"'all' and KEY one of {', '.join(colmap.ATTEMPT_OPTIONS)}"
            )
        kind = colmap.ATTEMPT_OPTIONS[key][2]
        try:
            out.setdefault(target, {})[key] = kind(value)
        except ValueError:
            raise RawtoolError(f"--option {item!r}: {value!r} is not a valid {kind.__name__}") from None
    return out


def attempt_options(cfg: PosesOptions, index: int) -> dict:
    """The COLMAP options of attempt `index` (0-based): the relaxation step, then `--option`s."""
    opts = dict(RELAXATION[min(index, len(RELAXATION) - 1)])
    opts.update(cfg.options.get("all", {}))
    opts.update(cfg.options.get(str(index + 1), {}))
    return opts


def _say(progress: bool, line: str) -> None:
    if progress:
        print(f"poses: {line}", file=sys.stderr, flush=True)


# -- inputs -------------------------------------------------------------------------------------------


def _check_images(files: list[Path]) -> tuple[int, int]:
    """Every image decodes and all share one size (one camera); returns (width, height)."""
    return _one_size({f: colmap.decoded_size(f) for f in files})


def _one_size(sizes: dict, how: str = "") -> tuple[int, int]:
    """The one (width, height) of `sizes` (file → size, `how` says in which orientation); a
    one-line error naming the first file of another size."""
    first = next(iter(sizes))
    for f, size in sizes.items():
        if size != sizes[first]:
            raise RawtoolError(
                f"{f}: size {size[0]}×{size[1]}{how} differs from {first.name} "
                f"({sizes[first][0]}×{sizes[first][1]}); one shared camera needs one image size"
            )
    return sizes[first]


def image_turns(scene: Scene, files: list[Path]) -> dict[str, dict]:
    """Per camera image (by file name), how to turn it into its raw frame's pixel orientation:
    {turn (an EXIF code, `orientation.to_raw`), tag (the image's EXIF Orientation), raw_tag (its
    raw frame's Orientation, None without a raw frame: the image is taken as stored, as COLMAP
    reads it); detected: the correlation, for a quarter turn told from the pixels
    (`untagged_turn`)}. The raw frame is the one of the same stem, in any case. One-line errors
    for an image whose turned shape does not fit its raw frame's, or images of several sizes."""
    from rawtool.io.dng import read_layout
    from rawtool.io.images import image_header

    raws = {view_key(p.stem): p for p in scene.raw_files()}
    turns, sizes = {}, {}
    for f in files:
        width, height, tag = image_header(f)
        raw = raws.get(view_key(f.stem))
        if raw is None:
            turns[f.name] = {"turn": 1, "tag": tag, "raw_tag": None}
            sizes[f] = (width, height)
            continue
        raw_w, raw_h, raw_tag = read_layout(raw, scene.sidecar(raw))
        turn = orientation.to_raw(tag, raw_tag)
        w, h = orientation.oriented_size(width, height, turn)
        entry = {"turn": turn, "tag": tag, "raw_tag": raw_tag}
        if abs(w / h - raw_w / raw_h) > 0.01 * raw_w / raw_h:
            entry = untagged_turn(scene, f, raw, entry, (w, h), (raw_w, raw_h))
            w, h = h, w
        turns[f.name] = entry
        sizes[f] = (w, h)
    _one_size(sizes, " (in its raw frame's orientation)")
    return turns


# An untagged quarter turn is taken from the pixels when its correlation is at least this, and
# this much above the other turn's (measured: the right turn 0.92-0.99, the wrong one -0.24 to
# 0.47, on the test scene and on dark fern and monstree unprocessed by synth --from-photos).
TURN_MIN_CORRELATION, TURN_MIN_MARGIN = 0.5, 0.25


def untagged_turn(scene: Scene, image: Path, raw: Path, entry: dict, size, raw_size) -> dict:
    """`entry` of an image whose pixels were turned a quarter without a tag saying so (its shape
    once turned by the tags is the raw frame's transposed): the extra quarter turn told from the
    pixels (`orientation.best_turn` against the raw frame's mosaic), recorded with its
    correlation. One line naming the file when the pixels do not tell."""
    from rawtool.io.dng import read_metadata, read_pixels
    from rawtool.io.images import is_heif, read_frame

    kind = "HEIC" if is_heif(image) else "JPEG"
    (w, h), (raw_w, raw_h) = size, raw_size
    problem = (
        f"{image}: {w}×{h} once turned into its raw frame's orientation ({kind} Orientation {entry['tag']}, "
        f"{raw.name} Orientation {entry['raw_tag']}), but {raw.name} is {raw_w}×{raw_h}"
    )
    if abs(h / w - raw_w / raw_h) > 0.01 * raw_w / raw_h:
        raise RawtoolError(f"{problem}: not a turn of it; give the camera image of this raw frame")
    meta = read_metadata(raw, scene.sidecar(raw))
    pixels = read_pixels(raw, meta)
    grey = pixels.mean(-1) if pixels.ndim == 3 else pixels  # LinearRaw; a mosaic's CFA averages out in the boxes
    candidates = [orientation.compose(entry["turn"], q) for q in (6, 8)]
    code, scores = orientation.best_turn(read_frame(image).mean(-1), grey, candidates)
    best, other = max(scores), min(scores)
    if best < TURN_MIN_CORRELATION or best - other < TURN_MIN_MARGIN:
        raise RawtoolError(
            f"{problem}: the {kind} was turned without an EXIF tag saying so, and its pixels do not tell which "
            f"way (rank correlation {scores[0]:.2f} / {scores[1]:.2f} for the two quarter turns); re-export it "
            "with its tag, or give the DNG its Orientation"
        )
    return {**entry, "turn": code, "detected": round(best, 3)}


def unmatched_warning(scene: Scene, files: list[Path]) -> str | None:
    """The one warning line naming the camera images without a raw frame and the raw frames
    without a camera image (matched by stem, case aside), None when all match or the scene has
    no raw frames."""
    raws = scene.raw_files()
    if not raws or not files:
        return None
    image_keys, raw_keys = {view_key(f.stem) for f in files}, {view_key(r.stem) for r in raws}
    return files_line(
        (
            ([scene.rel(f) for f in files if view_key(f.stem) not in raw_keys], "camera image(s) without a raw frame"),
            ([scene.rel(r) for r in raws if view_key(r.stem) not in image_keys], "raw frame(s) without a camera image"),
        ),
        "not matched by name (case aside), so left out of training",
    )


def orientation_reason(turns: dict[str, dict]) -> str:
    """The `orientation` decision's why: which images were turned, and the tags seen."""
    tags = sorted({(t["tag"], t["raw_tag"]) for t in turns.values()}, key=str)
    seen = ", ".join(f"image {a} / raw {'-' if b is None else b}" for a, b in tags)
    turned = [n for n, t in turns.items() if t["turn"] != 1]
    if not turned:
        return (
            f"every image's pixels are stored in its raw frame's orientation (Orientation tags: {seen}): "
            "COLMAP reads them as they are"
        )
    detected = {n: t["detected"] for n, t in turns.items() if "detected" in t}
    told = ", ".join(f"{n} ({c:.2f})" for n, c in list(detected.items())[:8]) + (", …" if len(detected) > 8 else "")
    return (
        f"{len(turned)} of {len(turns)} image(s) stored in another orientation than their raw frame's pixels "
        f"(Orientation tags: {seen}): turned into it in poses/images/ (the others linked there), as COLMAP "
        "reads pixels as stored and the poses must fit the raw data"
        + (
            f"; {len(detected)} turned a quarter without a tag saying so, the turn told from the pixels (rank "
            f"correlation with the raw frame: {told})"
            if detected
            else ""
        )
    )


def _turned_images(w: StageWriter, files: list[Path], turns: dict[str, dict]) -> list[Path]:
    """The images as COLMAP can read them, in their raw frames' pixel orientation: the originals
    when none needs a turn and none is HEIC/HEIF (which COLMAP does not read), else all of them
    in poses/images/ (turned ones re-encoded, HEIC ones written as NAME.jpg, JPEG quality 95;
    the others hard-linked, or copied where links fail). Records the `converted` decision."""
    from rawtool.io.images import is_heif, read_frame, write_png

    converted = {f.name: f"{f.stem}.jpg" for f in files if is_heif(f)}
    w.decide("converted", converted, converted_reason(len(files), converted))
    if not converted and all(t["turn"] == 1 for t in turns.values()):
        return files
    out = []
    for f in files:
        target = w.path("images", file=converted.get(f.name, f.name))
        turn = turns[f.name]["turn"]
        if turn == 1 and f.name not in converted:
            try:
                os.link(f, target)
            except OSError:
                shutil.copyfile(f, target)
        else:
            pixels = orientation.exif_orient(read_frame(f), turn)
            (write_png if f.suffix.lower() == ".png" else write_jpeg)(target, pixels)
        out.append(target)
    return out


def converted_reason(n_images: int, converted: dict[str, str]) -> str:
    """The `converted` decision's why: which camera images COLMAP got as JPEG copies."""
    if not converted:
        return f"all {n_images} image(s) are JPEG/PNG, which COLMAP reads"
    names = ", ".join(list(converted)[:8]) + (", …" if len(converted) > 8 else "")
    return (
        f"{len(converted)} of {n_images} image(s) are HEIC/HEIF ({names}), which COLMAP does not read: decoded "
        "(pillow-heif) and written as JPEG (quality 95) into poses/images/, turned into their raw frames' "
        "orientation where `orientation` says (the others linked there)"
    )


def _make_previews(scene: Scene, w: StageWriter, progress: bool) -> list[Path]:
    """8-bit sRGB JPEGs of the ingested frames (§4.3 postprocessing, exposure at p97)."""
    bayer, _, frames, _ = scene.load_ingest()
    out = []
    for r in progress_bar(frames, "previews", "frame", progress):
        rgb = linear_rgb(np.array(bayer[r["index"]]), r["metadata"].get("cfa_pattern"), np.asarray(r["raw_to_rgb"]))
        display, _ = tonemap(rgb, bits=8)
        path = w.path("previews", view=r["name"])
        write_jpeg(path, display)
        out.append(path)
    return out


# -- ground truth -----------------------------------------------------------------------------------


def _truth(scene: Scene) -> dict | None:
    """Ground-truth cameras by view name, and the scene extent, when `synth` made the scene."""
    truth = scene.synth_truth()
    if truth is None:
        return None
    views = truth["views"]
    cameras = Cameras.from_synth_views(views)
    return {"c2w": dict(zip(cameras.names, cameras.c2w)), "extent": max(v["depth_range"][1] for v in views)}


def score_against_truth(poses: dict[str, np.ndarray], truth: dict) -> dict | None:
    """Rotation (degrees) and position errors (fractions of the true camera spread and of the
    scene extent, the largest true depth) after a similarity alignment on the camera centres and axes."""
    names = sorted(n for n in poses if n in truth["c2w"])
    if len(names) < 3:
        return None
    e = pose_errors(np.stack([poses[n] for n in names]), np.stack([truth["c2w"][n] for n in names]))
    rot, pos = e["rotation_error_deg"], e["position_error"]
    return {
        "rotation_error_deg": float(rot.mean()),
        "rotation_error_max_deg": float(rot.max()),
        "position_error_spread": float(pos.mean() / e["spread"]),
        "position_error_max_spread": float(pos.max() / e["spread"]),
        "position_error_extent": float(pos.mean() / truth["extent"]),
        "alignment": {
            "scale": e["scale"],
            "rotation": e["rotation"],
            "translation": e["translation"],
            "spread": e["spread"],
            "extent": truth["extent"],
            "per_view": {
                n: {"rotation_error_deg": float(r), "position_error": float(p)} for n, r, p in zip(names, rot, pos)
            },
        },
    }


# -- outputs ----------------------------------------------------------------------------------------


def _write_cameras(
    w: StageWriter, scene: Scene, cameras: Cameras, files: dict[str, Path], source: str, model: str | None, extra: dict
) -> list[str]:
    """cameras.json and transforms.json for the views of `files` that `cameras` poses, in name
    order; returns the others (unregistered)."""
    posed_names = set(cameras.names)
    registered = sorted(n for n in files if n in posed_names)
    unregistered = sorted(n for n in files if n not in posed_names)
    posed = cameras.select(registered)
    rel = {n: _final_rel(scene, w, files[n]) for n in registered}
    write_json_atomic(
        w.path("cameras"),
        {
            "convention": CONVENTION,
            "source": source,
            "model": model,
            **posed.to_json(files=rel),
            "unregistered": unregistered,
            **extra,
        },
    )
    stage_final = scene.stage_dir("poses")
    colmap.write_transforms_json(
        w.path("transforms"),
        posed,
        [Path(os.path.relpath(scene.root / rel[n], stage_final)).as_posix() for n in registered],
    )
    return unregistered


def _final_rel(scene: Scene, w: StageWriter, path: Path) -> str:
    """Scene-relative path of a file, as it will be once the stage's temp folder is swapped in."""
    try:
        return (Path("poses") / Path(path).relative_to(w.dir())).as_posix()
    except ValueError:
        return scene.rel(path)


# -- shipped poses ------------------------------------------------------------------------------------


def _transforms_cameras(scene: Scene, w: StageWriter, images: dict[str, Path]):
    """(cameras, files by view, cameras.json extras) of the scene's `transforms.json`: each
    frame's camera turned into its raw frame's pixel orientation (`transforms_turns`), its views
    matched to the camera images (else the raw frames) by stem, case aside, named as the images,
    the intrinsics scaled to the images' size (the images turned as for COLMAP, `image_turns`,
    so that `bounds` triangulates on pixels the cameras fit)."""
    path = scene.transforms_json
    frames = colmap.read_transforms_frames(path)
    turns = transforms_turns(scene, path, frames, images)
    for frame, t in zip(frames, turns):
        if t is not None:
            frame["terms"], frame["c2w"] = orientation.turn_camera(frame["terms"], frame["c2w"], t["turn"])
    shipped, file_paths = colmap.transforms_cameras(frames, path)
    pool = images or {p.stem: p for p in scene.raw_files()}
    by_key = {view_key(n): n for n in pool}
    names = [by_key.get(view_key(n), n) for n in shipped.names]
    cameras = shipped.renamed(names)
    missing = [f for n, f in zip(names, file_paths) if n not in pool]
    if len(missing) == len(names):
        where = scene.images_dir if images else scene.raw_dir
        raise RawtoolError(f"{path}: none of its {len(names)} frames ({file_paths[0]}, …) names a file in {where}")
    image_turned = 0
    if images:
        image_turn = image_turns(scene, list(images.values()))
        image_turned = sum(t["turn"] != 1 for t in image_turn.values())
        pool = {f.stem: f for f in _turned_images(w, list(images.values()), image_turn)}
        width, height = _check_images([pool[n] for n in names if n in pool])
        if abs(height / shipped.height - width / shipped.width) > 0.01:
            raise RawtoolError(
                f"{path}: w×h {shipped.width}×{shipped.height} (in the raw frames' orientation) has another "
                f"aspect ratio than the images ({width}×{height})"
            )
        cameras = cameras.scaled(width, height)
    w.decide("colmap", "skipped", f"the scene ships {path.name} (another tool's poses); pass --force to run COLMAP")
    w.decide(
        "orientation",
        {n: t["turn"] for n, t in zip(names, turns) if t is not None and t["turn"] != 1},
        transforms_orientation_reason(path.name, turns, image_turned),
    )
    scale = cameras.width / shipped.width
    w.decide(
        "intrinsics",
        cameras.model,
        f"from {path.name}: fx {shipped.fx:.6g}, fy {shipped.fy:.6g}, cx {shipped.cx:.6g}, cy {shipped.cy:.6g} px "
        f"at {shipped.width}×{shipped.height} (in the raw frames' orientation)"
        + (f", scaled ×{scale:.4g} to the {cameras.width}×{cameras.height} images" if scale != 1 else "")
        + f"; distortion k1, k2, p1, p2 = {', '.join(f'{v:.4g}' for v in cameras.distortion)}",
    )
    w.decide(
        "sparse_model",
        "left out",
        "the file ships no 3D points: `bounds` triangulates matched features on these poses (or takes --near/--far)",
    )
    if missing:
        w.warn(f"{path}: {len(missing)} frame(s) name no file of the scene ({', '.join(missing[:8])}); left out")
    return cameras, pool, {"shipped_files": dict(zip(names, file_paths))}


def _fits(size: tuple, turn: int, raw_size: tuple) -> bool:
    """Whether an image of `size` (w, h) turned by `turn` has the aspect ratio of `raw_size`
    (within 1 %: a tool may have downscaled it)."""
    w, h = orientation.oriented_size(*size, turn)
    return abs(w / h - raw_size[0] / raw_size[1]) <= 0.01 * raw_size[0] / raw_size[1]


def transforms_turns(scene: Scene, path: Path, frames: list[dict], images: dict[str, Path]) -> list[dict | None]:
    """Per frame of a transforms.json, how to turn its camera into its raw frame's pixel
    orientation: {turn (an EXIF rotation code), seen, tag (the JPEG's Orientation, None without
    one), raw_tag}, None for a frame without a raw frame (taken as it is). The exporting tool saw
    the image either `stored` (the JPEG's pixels, or the raw frame's, as COLMAP and nerfstudio
    read them: turn `to_raw(tag, raw_tag)`) or `displayed` (EXIF applied, as phone apps and
    Polycam show it: turn `to_raw(1, raw_tag)`); the camera's w×h, turned, must have the raw
    frame's aspect ratio. Where both fit with different turns (180° tags), the frames the size
    tells about decide which the tool did (else `displayed`). One-line errors for a size no turn
    explains and for mirror-image orientations."""
    from rawtool.io.dng import read_layout
    from rawtool.io.images import image_header

    raws = {view_key(p.stem): p for p in scene.raw_files()}
    jpegs = {view_key(n): f for n, f in images.items()}
    found: list = []
    for i, frame in enumerate(frames):
        key = view_key(Path(frame["file_path"]).stem)
        raw = raws.get(key)
        if raw is None:
            found.append(None)
            continue
        raw_w, raw_h, raw_tag = read_layout(raw, scene.sidecar(raw))
        tag = image_header(jpegs[key])[2] if key in jpegs else None
        size = (frame["terms"]["w"], frame["terms"]["h"])
        ways = {
            "stored": orientation.to_raw(raw_tag if tag is None else tag, raw_tag),
            "displayed": orientation.to_raw(1, raw_tag),
        }
        fits = {seen: turn for seen, turn in ways.items() if _fits(size, turn, (raw_w, raw_h))}
        where = f"{path}: frame {i} ({frame['file_path']})"
        tags = f"Orientation {raw_tag}" + ("" if tag is None else f", its JPEG's {tag}")
        if not fits:
            turned = _fits(size, 6, (raw_w, raw_h))
            raise RawtoolError(
                f"{where}: w×h {size[0]:g}×{size[1]:g} is "
                + (
                    f"{raw.name}'s {raw_w}×{raw_h} ({tags}) turned by 90°, but no EXIF Orientation says which way; "
                    "tag the JPEG or the raw frame (6: shown turned 90° clockwise, 8: anticlockwise)"
                    if turned
                    else f"neither {raw.name}'s {raw_w}×{raw_h} ({tags}) nor that turned by its EXIF Orientation; "
                    "re-export the poses for these images (uncropped)"
                )
            )
        found.append({"fits": fits, "tag": tag, "raw_tag": raw_tag, "where": where, "tags": tags})
    told = [next(iter(f["fits"])) for f in found if f is not None and len(f["fits"]) == 1]
    prefer = "stored" if told.count("stored") > told.count("displayed") else "displayed"
    out: list = []
    for f in found:
        if f is None:
            out.append(None)
            continue
        seen = prefer if prefer in f["fits"] else next(iter(f["fits"]))
        if f["fits"][seen] not in orientation.QUARTER_TURNS:
            raise RawtoolError(
                f"{f['where']}: its image is a mirror image of the raw frame's pixels ({f['tags']}); rawtool turns "
                "cameras by rotations only: re-export the images unmirrored"
            )
        out.append({"turn": f["fits"][seen], "seen": seen, "tag": f["tag"], "raw_tag": f["raw_tag"]})
    return out


def transforms_orientation_reason(name: str, turns: list[dict | None], image_turned: int) -> str:
    """The `orientation` decision's why for a shipped transforms.json: which cameras were turned
    into their raw frames' pixel orientation, as what the tool saw, the tags seen."""
    known = [t for t in turns if t is not None]
    tags = sorted({(t["tag"], t["raw_tag"]) for t in known}, key=str)
    seen = ", ".join(f"JPEG {'-' if a is None else a} / raw {b}" for a, b in tags) or "no raw frames"
    turned = [t for t in known if t["turn"] != 1]
    how = sorted({t["seen"] for t in turned})
    images = (
        f"; {image_turned} camera image(s) turned into it too, in poses/images/ (the others linked there)"
        if image_turned
        else ""
    )
    if not turned:
        return (
            f"every {name} camera describes its raw frame's pixels as stored (Orientation tags: {seen}): "
            f"read as it is{images}"
        )
    return (
        f"{len(turned)} of {len(turns)} {name} camera(s) describe the image as {' or '.join(how)} "
        f"(w×h of the raw frame turned; Orientation tags: {seen}): intrinsics, distortion and rotation about "
        f"the optical axis turned into the raw frame's pixel orientation{images}"
    )


def _run_shipped(scene: Scene, cfg: PosesOptions) -> dict:
    """Poses from the scene's own `sparse/0`, `transforms.json` or `poses_bounds.npy` (in that
    order of preference): no COLMAP run."""
    images = {p.stem: p for p in scene.image_files()}
    with StageWriter(scene, "poses", cfg.config()) as w:
        w.record_inputs(poses_inputs(scene))
        extra, model_figures = {}, {}
        if scene.sparse_dir.is_dir():
            rec = colmap.read_model(scene.sparse_dir)
            cameras = colmap.model_cameras(rec)
            files = images or {Path(n).stem: scene.images_dir / n for n in colmap.model_poses(rec)}
            source, model = "sparse/0", scene.rel(scene.sparse_dir)
            w.decide(
                "colmap",
                "skipped",
                f"the scene ships a COLMAP model ({model}: {len(cameras)} images); pass --force to run COLMAP anyway",
            )
            w.decide("sparse_model", "left out", f"not copied: later stages read the scene's own {model}")
            model_figures = {
                "points3D": int(rec.num_points3D()),
                "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
            }
        elif scene.transforms_json.is_file():
            cameras, files, extra = _transforms_cameras(scene, w, images)
            source, model = "transforms.json", None
        else:
            llff, near_far = colmap.read_poses_bounds(scene.poses_bounds)
            names = sorted(images) or [p.stem for p in scene.raw_files()]
            if len(names) != len(llff):
                where = scene.images_dir if images else scene.raw_dir
                raise RawtoolError(
                    f"{scene.poses_bounds}: {len(llff)} poses but {len(names)} images in {where}; "
                    "LLFF rows follow sorted image names"
                )
            cameras = llff.renamed(names)
            if images:
                width, height = _check_images([images[n] for n in names])
                if abs(height / llff.height - width / llff.width) > 0.01:
                    raise RawtoolError(
                        f"{scene.poses_bounds}: hwf {llff.height}×{llff.width} has another "
                        f"aspect ratio than the images ({width}×{height})"
                    )
                cameras = cameras.scaled(width, height)
            scale = cameras.width / llff.width
            files = images or {p.stem: p for p in scene.raw_files()}
            source, model = "poses_bounds.npy", None
            extra["shipped_bounds"] = {n: [float(a), float(b)] for n, (a, b) in zip(names, near_far)}
            w.decide("colmap", "skipped", "the scene ships LLFF poses_bounds.npy; pass --force to run COLMAP anyway")
            w.decide(
                "intrinsics",
                cameras.model,
                f"from the LLFF hwf column (focal {llff.fx:g} px at "
                f"{llff.width} wide"
                + (f", scaled ×{scale:.4g} to the {cameras.width}×{cameras.height} images)" if scale != 1 else ")")
                + "; no distortion",
            )
            w.decide("sparse_model", "left out", "the scene ships no 3D points; `bounds` uses the shipped near/far")
        unregistered = _write_cameras(w, scene, cameras, files, source, model, extra)
        unmatched = unmatched_warning(scene, list(images.values()))
        if unmatched:
            w.warn(unmatched)
        if unregistered:
            w.warn(
                f"{len(unregistered)} image(s) not in the shipped poses ({', '.join(unregistered)}); "
                "excluded from training downstream"
            )
        w.figures.update({"registered": len(files) - len(unregistered), "images": len(files), **model_figures})
        return w.commit(PosesOutput(source, sorted(n for n in files if n not in unregistered), unregistered))


# -- COLMAP ----------------------------------------------------------------------------------------------


def camera_model_reason(model: str) -> str:
    why = f"one {model} camera shared by all images"
    return why + (" (COLMAP's default, one radial distortion term)" if model == "SIMPLE_RADIAL" else "")


def matcher_reason(matcher: str, chosen: bool, n_images: int) -> str:
    """`chosen`: set by --matcher rather than by the image count."""
    if chosen:
        return "chosen by --matcher"
    if matcher == "exhaustive":
        return f"{n_images} images ≤ {EXHAUSTIVE_MAX_IMAGES}: every pair matched"
    return (
        f"{n_images} images > {EXHAUSTIVE_MAX_IMAGES}: neighbours in name order + keyframe loop closure "
        "(every 10th image; no vocabulary tree offline)"
    )


def feature_size_reason(size: int, width: int, height: int, downscaled: bool) -> str:
    if downscaled:
        return (
            f"SIFT on images downscaled to {size} px (longest side of {width}×{height}); keypoints scaled back, "
            "intrinsics in full-size pixels"
        )
    return f"SIFT at full size ({width}×{height})"


def run(scene: Scene, cfg: PosesOptions | None = None, progress: bool = True) -> dict:
    """Estimate camera poses of SCENE with COLMAP (or read the poses it ships); returns the manifest."""
    cfg = cfg or PosesOptions()
    if not scene.root.is_dir():
        raise RawtoolError(f"{scene.root}: no such scene folder")
    shipped = scene.sparse_dir.is_dir() or scene.poses_bounds.is_file() or scene.transforms_json.is_file()
    if shipped and not cfg.force:
        return _run_shipped(scene, cfg)

    files = scene.image_files()
    one_per_view(files)
    use_previews = not files
    if use_previews:
        if not scene.raw_files():
            raise RawtoolError(
                f"{scene.images_dir}: no images (and no raw/*.dng to make previews from); put the camera JPEGs there"
            )
        n_images = IngestOutput.read(scene).frames
    else:
        n_images = len(files)
    if n_images < MIN_IMAGES:
        where = scene.images_dir if files else scene.raw_dir
        raise RawtoolError(f"{where}: {n_images} image(s); poses need at least {MIN_IMAGES} overlapping views")
    turns = image_turns(scene, files) if files else {}

    matcher = (
        cfg.matcher if cfg.matcher != "auto" else ("exhaustive" if n_images <= EXHAUSTIVE_MAX_IMAGES else "sequential")
    )
    truth = _truth(scene)
    config = cfg.config()

    with StageWriter(scene, "poses", config) as w:
        w.record_inputs(poses_inputs(scene))
        if use_previews:
            files = _make_previews(scene, w, progress)
            width, height = _check_images(files)
            w.decide(
                "images",
                "previews",
                f"no images/*.jpg: COLMAP ran on {len(files)} sRGB previews of the "
                "ingested raw frames (§4.3 postprocessing, exposure at the 97th percentile), in poses/previews/",
            )
        else:
            w.decide("images", "images", f"{len(files)} camera images in {scene.rel(scene.images_dir)}/")
            unmatched = unmatched_warning(scene, files)
            if unmatched:
                w.warn(unmatched)
            files = _turned_images(w, files, turns)
            width, height = _check_images(files)
            w.decide(
                "orientation", {n: t["turn"] for n, t in turns.items() if t["turn"] != 1}, orientation_reason(turns)
            )
        if shipped:
            w.decide("colmap", "forced", "the scene ships poses, but --force asked for a COLMAP run")
        image_dir = files[0].parent
        by_stem = {f.stem: f for f in files}
        names = [f.name for f in files]
        work = w.dir() / ".work"
        work.mkdir()

        longest = max(width, height)
        feature_scale = min(1.0, cfg.max_image_size / longest) if cfg.max_image_size and cfg.max_image_size > 0 else 1.0
        w.decide("camera_model", cfg.camera_model, camera_model_reason(cfg.camera_model))
        w.decide("matcher", matcher, matcher_reason(matcher, cfg.matcher != "auto", n_images))
        w.decide(
            "feature_size",
            round(longest * feature_scale),
            feature_size_reason(round(longest * feature_scale), width, height, feature_scale < 1),
        )

        features: dict = {}
        attempts, best = [], None  # best: ((registered, -reprojection error), model, attempt number)
        need = int(np.ceil(cfg.min_registered * len(files) - 1e-9))
        for k in range(cfg.attempts):
            record, rec = _attempt(k, cfg, image_dir, names, matcher, work, features, truth)
            attempts.append(record)
            key = (record["registered"], -(record["mean_reprojection_error_px"] or 0.0))
            if rec is not None and (best is None or key > best[0]):
                best = (key, rec, k + 1)
            _say(
                progress,
                f"attempt {k + 1}/{cfg.attempts} (seed {record['seed']}, {_describe(record['options'])}): "
                f"{record['registered']}/{len(files)} registered"
                + (f", {record['mean_reprojection_error_px']:.2f} px" if rec is not None else f" ({record['failure']})")
                + f", {record['seconds']:.1f} s",
            )
            if best is not None and best[0][0] >= need:
                break
        if best is None or best[0][0] < need:
            raise PosesFailed(_failure_message(scene, attempts, len(files), need, features), attempts)
        best_key, best, best_attempt = best

        colmap.write_model(best, w.path("sparse"))
        shutil.rmtree(work)
        cameras = colmap.model_cameras(best)
        extra = {"feature_scale": feature_scale}
        score = score_against_truth(dict(zip(cameras.names, cameras.c2w)), truth) if truth is not None else None
        if score:
            extra["truth_alignment"] = score["alignment"]
        unregistered = _write_cameras(w, scene, cameras, by_stem, "colmap", "poses/sparse/0", extra)
        if unregistered:
            w.warn(
                f"{_final_rel(scene, w, image_dir)}: COLMAP could not register {len(unregistered)} of {len(files)} "
                "images "
                f"({', '.join(by_stem[n].name for n in unregistered)}); excluded from training downstream"
            )
        w.decide(
            "attempts",
            attempts,
            f"{len(attempts)} attempt(s); kept attempt {best_attempt} "
            f"({best_key[0]}/{len(files)} registered, {-best_key[1]:.3f} px), "
            f"{need}/{len(files)} required (--min-registered {cfg.min_registered:g})",
        )
        if unregistered:
            w.decide(
                "unregistered",
                unregistered,
                f"{len(unregistered)} image(s) COLMAP could not register: "
                "listed in cameras.json, left out of transforms.json and of training",
            )
        w.timings.update({f"attempt_{a['attempt']}_s": a["seconds"] for a in attempts})
        w.figures.update(
            {
                "registered": best_key[0],
                "images": len(files),
                "attempts": len(attempts),
                "mean_reprojection_error_px": -best_key[1],
                "points3D": int(best.num_points3D()),
                "focal_px": cameras.fx,
            }
        )
        if score:
            w.figures.update({k: v for k, v in score.items() if k != "alignment"})
        elif truth is None:
            w.decide("ground_truth", None, "no true cameras (not a procedural synth scene): pose errors not measured")
        return w.commit(PosesOutput("colmap", sorted(n for n in by_stem if n in cameras.names), unregistered))


STAGE = Stage(
    "poses",
    "camera poses (COLMAP, retried) + LLFF / nerfstudio exports",
    PosesOptions,
    run,
    inputs=poses_inputs,
    reads=("synth", "ingest"),
)


def _attempt(
    k: int,
    cfg: PosesOptions,
    image_dir: Path,
    names: list[str],
    matcher: str,
    work: Path,
    features: dict,
    truth: dict | None,
):
    """One mapping attempt (0-based `k`): features and matches (reused while the SIFT options
    stay the same), then incremental mapping. Returns (the attempt's record, model or None)."""
    seed = cfg.seed + k
    opts = attempt_options(cfg, k)
    feature_opts = {o: opts[o] for o in colmap.FEATURE_OPTIONS if o in opts}
    fkey = json.dumps(feature_opts, sort_keys=True)
    record = {"attempt": k + 1, "seed": seed, "options": opts}
    t0 = time.perf_counter()
    if fkey not in features:
        db = work / f"database_{len(features)}.db"
        colmap.extract_features(db, image_dir, names, cfg.camera_model, cfg.max_image_size, feature_opts)
        t1 = time.perf_counter()
        pairs = colmap.match_features(db, names, matcher, seed, work)
        features[fkey] = {"path": db, "match_seed": seed, "first_attempt": k + 1, "pairs": pairs}
        record.update(extract_s=round(t1 - t0, 3), match_s=round(time.perf_counter() - t1, 3), features="new")
    else:
        record.update(extract_s=0.0, match_s=0.0, features=f"reused from attempt {features[fkey]['first_attempt']}")
    db = features[fkey]
    record.update(match_seed=db["match_seed"], verified_pairs=db["pairs"])
    t2 = time.perf_counter()
    rec = colmap.map_incremental(db["path"], image_dir, work / f"attempt_{k + 1}", seed, opts) if db["pairs"] else None
    record["map_s"] = round(time.perf_counter() - t2, 3)
    record["seconds"] = round(time.perf_counter() - t0, 3)
    record["registered"] = int(rec.num_reg_images()) if rec is not None else 0
    record["mean_reprojection_error_px"] = float(rec.compute_mean_reprojection_error()) if rec is not None else None
    record["points3D"] = int(rec.num_points3D()) if rec is not None else 0
    if rec is None:
        record["failure"] = "no verified image pairs" if not db["pairs"] else "no model (no good initial image pair)"
    elif truth is not None:
        score = score_against_truth({Path(n).stem: m for n, m in colmap.model_poses(rec).items()}, truth)
        record.update({key: v for key, v in (score or {}).items() if key != "alignment"})
    return record, rec


def _describe(opts: dict) -> str:
    return "COLMAP defaults" if not opts else ", ".join(f"{k}={v:g}" for k, v in opts.items())


def _failure_message(scene: Scene, attempts: list, n: int, need: int, features: dict) -> str:
    counts = ", ".join(f"attempt {a['attempt']}: {a['registered']}" for a in attempts)
    where = scene.images_dir if scene.image_files() else scene.raw_dir
    if all(d["pairs"] == 0 for d in features.values()):
        return (
            f"{where}: no two of the {n} images overlap (COLMAP verified no image pair in {len(attempts)} "
            "attempt(s)); the views must show the same scene from nearby viewpoints"
        )
    best = max(a["registered"] for a in attempts)
    if best >= MIN_IMAGES:
        hint = (
            f"pass --min-registered {math.floor(100 * best / n) / 100:.2f} to keep the best model and train "
            "without the other "
            f"{n - best} image(s), or --attempts {len(attempts) + 5} to try more seeds"
        )
    else:
        hint = (
            "try --option all:init_min_num_inliers=15 --option all:init_min_tri_angle=2 --attempts 10, "
            "or sharper / brighter images (a larger --max-image-size)"
        )
    return f"{where}: only {best}/{n} images registered, {need} required ({counts}); {hint}"
