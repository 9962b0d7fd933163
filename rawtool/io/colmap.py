"""COLMAP through pycolmap (CPU SIFT), COLMAP models, and the LLFF / nerfstudio pose files.

Conventions: poses leave this module as 4×4 camera-to-world matrices in OpenCV/COLMAP axes
(+x right, +y down, +z forward; see `rawtool.geometry`). Intrinsics are a flat dict
`{model, width, height, fx, fy, cx, cy, k1, k2, p1, p2}` in pixels of the images COLMAP read
(zeros for distortion terms a model lacks). COLMAP image names are file names
(`view_000.jpg`); everything keyed by view uses the stem (`view_000`).
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pycolmap

from rawtool.errors import RawtoolError
from rawtool.geometry import c2w_to_llff, c2w_to_opengl, llff_to_c2w
from rawtool.scene import atomic_path

# Models with one shared intrinsics set that the exports below can express.
CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
_PARAM_NAMES = {  # COLMAP's parameter order per model → our intrinsics keys
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k1"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
}

# The options a mapping attempt may set: our name → (options object, attribute).
# "pipeline" is IncrementalPipelineOptions, "mapper" its .mapper, "sift" the extraction's .sift.
ATTEMPT_OPTIONS = {
    "init_min_num_inliers": ("mapper", "init_min_num_inliers", int),
    "init_min_tri_angle": ("mapper", "init_min_tri_angle", float),
    "init_max_error": ("mapper", "init_max_error", float),
    "abs_pose_min_num_inliers": ("mapper", "abs_pose_min_num_inliers", int),
    "abs_pose_max_error": ("mapper", "abs_pose_max_error", float),
    "abs_pose_min_inlier_ratio": ("mapper", "abs_pose_min_inlier_ratio", float),
    "filter_max_reproj_error": ("mapper", "filter_max_reproj_error", float),
    "filter_min_tri_angle": ("mapper", "filter_min_tri_angle", float),
    "min_num_matches": ("pipeline", "min_num_matches", int),
    "init_num_trials": ("pipeline", "init_num_trials", int),
    "sift_peak_threshold": ("sift", "peak_threshold", float),
    "sift_max_num_features": ("sift", "max_num_features", int),
}
FEATURE_OPTIONS = tuple(k for k, (where, _, _) in ATTEMPT_OPTIONS.items() if where == "sift")


@contextlib.contextmanager
def quiet_colmap(level: int = 3):
    """Raise COLMAP's log threshold (glog: 0 info, 1 warning, 2 error, 3 fatal) for the block:
    the stages report outcomes themselves, in one line each."""
    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = level
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


# -- feature extraction and matching -------------------------------------------------------------

def decoded_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image that decodes without error. Decoders fill a truncated JPEG
    with grey and only flag it, so that flag is checked too: COLMAP would match the grey."""
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        first = (oiio.geterror().strip().splitlines() or ["unknown format"])[0]
        raise RawtoolError(f"{path}: unreadable image ({first}); "
                           "remove it or replace it with a valid JPEG/PNG")
    try:
        pixels = inp.read_image(format="uint8")
        problem = inp.geterror() if inp.has_error else ("no pixel data" if pixels is None else "")
        spec = inp.spec()
    finally:
        inp.close()
    if problem:
        problem = problem.strip().splitlines()[0].split(' ("')[0]  # the first error, without the path
        raise RawtoolError(f"{path}: unreadable image ({problem}); remove it or replace it "
                           "with a valid JPEG/PNG")
    return int(spec.width), int(spec.height)


# -------------------------------------------------------------

def extract_features(database: Path, image_dir: Path, names: list[str], camera_model: str,
                     max_image_size: int, options: dict) -> None:
    """SIFT features of `names` in `image_dir` into `database`, one camera shared by all images.

    `max_image_size` (pixels, longest side; ≤ 0 for full size) downsamples for SIFT only:
    COLMAP scales keypoints back to the full image, so intrinsics stay in full-size pixels.
    `options` may set the `sift_*` keys of ATTEMPT_OPTIONS.
    """
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = int(max_image_size) if max_image_size and max_image_size > 0 else -1
    _apply(options, sift=extraction.sift)
    with quiet_colmap():
        pycolmap.extract_features(database, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                                  reader_options=reader, extraction_options=extraction,
                                  device=pycolmap.Device.cpu)


def sequential_pairs(n: int, overlap: int = 10, loop_period: int = 10) -> list[tuple[int, int]]:
    """Image pairs (i < j) for a capture in name order: each image with its `overlap`
    successors and with successors at quadratic offsets (i + 2^k, as COLMAP's sequential
    matcher), plus loop closure without a vocabulary tree: every `loop_period`-th image
    (a keyframe) with every other keyframe."""
    pairs = set()
    for i in range(n):
        for d in range(1, overlap + 1):
            if i + d < n:
                pairs.add((i, i + d))
        k = 0
        while i + (1 << k) < n and k < 32:
            pairs.add((i, i + (1 << k)))
            k += 1
    keyframes = list(range(0, n, max(1, loop_period)))
    for a in range(len(keyframes)):
        for b in range(a + 1, len(keyframes)):
            pairs.add((keyframes[a], keyframes[b]))
    return sorted(pairs)


def match_features(database: Path, names: list[str], matcher: str, seed: int, work_dir: Path,
                   overlap: int = 10, loop_period: int = 10) -> int:
    """Match and geometrically verify features in `database`: 'exhaustive' (every pair) or
    'sequential' (`sequential_pairs`); RANSAC seeded with `seed`. Returns the number of
    verified image pairs."""
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = int(seed)
    matching = pycolmap.FeatureMatchingOptions()
    with quiet_colmap():
        if matcher == "exhaustive":
            pycolmap.match_exhaustive(database, matching_options=matching, verification_options=verification,
                                      device=pycolmap.Device.cpu)
        elif matcher == "sequential":
            pair_file = Path(work_dir) / "pairs.txt"
            pair_file.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in sequential_pairs(len(names), overlap, loop_period)))
            pairing = pycolmap.ImportedPairingOptions()
            pairing.match_list_path = str(pair_file)
            pycolmap.match_image_pairs(database, matching_options=matching, pairing_options=pairing,
                                       verification_options=verification, device=pycolmap.Device.cpu)
        else:
            raise ValueError(f"unknown matcher {matcher!r}")
    return verified_pairs(database)


def verified_pairs(database: Path) -> int:
    """Image pairs with a verified two-view geometry (inlier matches; COLMAP also keeps rows
    for pairs that failed verification, which `num_verified_image_pairs` counts)."""
    with pycolmap.Database.open(database) as db:
        _, inliers = db.read_two_view_geometry_num_inliers()
    return sum(1 for n in inliers if n > 0)


# -- mapping ------------------------------------------------------------------------------------------

def map_incremental(database: Path, image_dir: Path, out_dir: Path, seed: int, options: dict):
    """COLMAP's incremental mapper with `random_seed=seed` and the mapper / pipeline keys of
    ATTEMPT_OPTIONS in `options`. Returns the reconstruction with the most registered images
    (then the lowest mean reprojection error), or None when no model was built (COLMAP
    returns an empty result, e.g. "no good initial image pair")."""
    pipeline = pycolmap.IncrementalPipelineOptions()
    pipeline.random_seed = int(seed)
    pipeline.mapper.random_seed = int(seed)
    pipeline.triangulation.random_seed = int(seed)
    _apply(options, pipeline=pipeline, mapper=pipeline.mapper)
    pycolmap.set_random_seed(int(seed))
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    with quiet_colmap():
        models = pycolmap.incremental_mapping(database, image_dir, out_dir, options=pipeline)
    if not models:
        return None
    return min(models.values(), key=lambda r: (-r.num_reg_images(), r.compute_mean_reprojection_error()))


def _apply(options: dict, **targets) -> None:
    for key, value in options.items():
        if key not in ATTEMPT_OPTIONS:
            raise RawtoolError(f"unknown COLMAP option {key!r}; known: {', '.join(ATTEMPT_OPTIONS)}")
        where, attr, kind = ATTEMPT_OPTIONS[key]
        if where in targets:
            setattr(targets[where], attr, kind(value))


# -- models ---------------------------------------------------------------------------------------------

def read_model(path: Path) -> pycolmap.Reconstruction:
    """A COLMAP model folder (binary or text `cameras`, `images`, `points3D`)."""
    path = Path(path)
    if not any((path / f"images{ext}").is_file() for ext in (".bin", ".txt")):
        raise RawtoolError(f"{path}: not a COLMAP model (no images.bin or images.txt)")
    try:
        return pycolmap.Reconstruction(path)
    except Exception as e:  # pycolmap raises plain RuntimeError/ValueError on corrupt files
        raise RawtoolError(f"{path}: unreadable COLMAP model ({e}); rerun `rawtool poses --force`")


def write_model(reconstruction: pycolmap.Reconstruction, path: Path) -> None:
    """Write a model as COLMAP binary files into `path` (a `sparse/0`-style folder)."""
    Path(path).mkdir(parents=True, exist_ok=True)
    reconstruction.write_binary(str(path))


def intrinsics(camera: pycolmap.Camera) -> dict:
    """Our intrinsics dict of a COLMAP camera (one of CAMERA_MODELS)."""
    model = camera.model_name
    if model not in _PARAM_NAMES:
        raise RawtoolError(f"camera model {model} is not supported; use one of {', '.join(CAMERA_MODELS)}")
    values = dict(zip(_PARAM_NAMES[model], map(float, camera.params)))
    if "f" in values:
        values["fx"] = values["fy"] = values.pop("f")
    out = {"model": model, "width": int(camera.width), "height": int(camera.height)}
    for key in ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"):
        out[key] = values.get(key, 0.0)
    return out


def model_poses(reconstruction: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
    """Camera-to-world 4×4 (OpenCV axes) of every registered image, by image name."""
    out = {}
    for image in reconstruction.images.values():
        if not image.has_pose:
            continue
        w2c = np.eye(4)
        w2c[:3] = image.cam_from_world().matrix()
        out[image.name] = np.linalg.inv(w2c)
    return out


def model_camera(reconstruction: pycolmap.Reconstruction) -> dict:
    """The intrinsics of a model's one camera (the first, when a shipped model has several)."""
    if reconstruction.num_cameras() == 0:
        raise RawtoolError("COLMAP model has no camera")
    return intrinsics(reconstruction.cameras[min(reconstruction.cameras)])


def observed_points(reconstruction: pycolmap.Reconstruction) -> dict[str, dict[str, np.ndarray]]:
    """Per registered image name, the 3D points it observes: `xyz` (M×3), `error` (M,,
    mean reprojection error in pixels) and `track_length` (M,)."""
    points = reconstruction.points3D
    out = {}
    for image in reconstruction.images.values():
        if not image.has_pose:
            continue
        ids = sorted({p.point3D_id for p in image.points2D if p.has_point3D()})
        pts = [points[i] for i in ids]
        out[image.name] = {
            "xyz": np.array([p.xyz for p in pts], dtype=np.float64).reshape(-1, 3),
            "error": np.array([p.error for p in pts], dtype=np.float64),
            "track_length": np.array([p.track.length() for p in pts], dtype=np.int64),
        }
    return out


# -- LLFF and nerfstudio files --------------------------------------------------------------------------

def write_poses_bounds(path: Path, c2w: np.ndarray, near_far: np.ndarray, height: int, width: int,
                       focal: float) -> None:
    """LLFF `poses_bounds.npy`: N×17 rows (3×5 `[R | t | hwf]` flattened row-major, rotation
    columns [down, right, backwards], then near, far). Rows must come sorted by image name."""
    blocks = c2w_to_llff(c2w, height, width, focal)
    rows = np.concatenate([blocks.reshape(len(blocks), 15), np.asarray(near_far, dtype=np.float64)], axis=1)
    with atomic_path(Path(path)) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, rows)


def read_poses_bounds(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(c2w N×4×4 in OpenCV axes, hwf N×3, near_far N×2) of an LLFF `poses_bounds.npy`."""
    try:
        rows = np.load(path)
    except (OSError, ValueError) as e:
        raise RawtoolError(f"{path}: unreadable ({e})")
    if rows.ndim != 2 or rows.shape[1] != 17:
        raise RawtoolError(f"{path}: expected N×17 LLFF rows, got shape {rows.shape}")
    c2w, hwf = llff_to_c2w(rows[:, :15])
    return c2w, hwf, rows[:, 15:17].copy()


def write_transforms_json(path: Path, camera: dict, frames: list[tuple[str, np.ndarray]],
                          extra: dict | None = None) -> None:
    """nerfstudio `transforms.json`: shared intrinsics (`fl_x, fl_y, cx, cy, w, h, k1, k2, p1,
    p2`, camera_model OPENCV) and per frame `file_path` (relative to the file's folder) and a 4×4
    `transform_matrix`, camera-to-world in OpenGL axes (+X right, +Y up, +Z back)."""
    obj = {
        "camera_model": "OPENCV",
        "fl_x": camera["fx"], "fl_y": camera["fy"], "cx": camera["cx"], "cy": camera["cy"],
        "w": camera["width"], "h": camera["height"],
        "k1": camera["k1"], "k2": camera["k2"], "p1": camera["p1"], "p2": camera["p2"],
        **(extra or {}),
        "frames": [{"file_path": fp, "transform_matrix": c2w_to_opengl(m).tolist()} for fp, m in frames],
    }
    with atomic_path(Path(path)) as tmp:
        tmp.write_text(json.dumps(obj, indent=2) + "\n")
