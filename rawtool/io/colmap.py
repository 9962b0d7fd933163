"""COLMAP through pycolmap (CPU SIFT), COLMAP models, and the LLFF / nerfstudio pose files.

Conventions: cameras enter and leave this module as `rawtool.cameras.Cameras` (one COLMAP
camera model and its parameters in COLMAP's order, 4×4 camera-to-world poses in OpenCV/COLMAP
axes, +x right, +y down, +z forward), in pixels of the images COLMAP read. COLMAP image names
are file names (`view_000.jpg`); everything keyed by view uses the stem (`view_000`).
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from rawtool.cameras import CAMERA_MODELS, Cameras  # noqa: F401  (CAMERA_MODELS: the models `poses` offers)
from rawtool.errors import RawtoolError
from rawtool.geometry import c2w_to_llff, c2w_to_opengl, llff_to_c2w
from rawtool.scene import atomic_path

if TYPE_CHECKING:
    import pycolmap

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
    import pycolmap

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
    from rawtool.io.images import decode_pixels, is_heif, open_image, read_frame

    if is_heif(path):  # COLMAP reads none: `rawtool poses` gives it JPEGs of them
        return read_frame(path).shape[1::-1]
    inp = open_image(path)
    try:
        decode_pixels(inp, path, "uint8")
        spec = inp.spec()
    finally:
        inp.close()
    return int(spec.width), int(spec.height)


# -------------------------------------------------------------


def extract_features(
    database: Path, image_dir: Path, names: list[str], camera_model: str, max_image_size: int, options: dict
) -> None:
    """SIFT features of `names` in `image_dir` into `database`, one camera shared by all images.

    `max_image_size` (pixels, longest side; ≤ 0 for full size) downsamples for SIFT only:
    COLMAP scales keypoints back to the full image, so intrinsics stay in full-size pixels.
    `options` may set the `sift_*` keys of ATTEMPT_OPTIONS.
    """
    import pycolmap

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = int(max_image_size) if max_image_size and max_image_size > 0 else -1
    _apply(options, sift=extraction.sift)
    with quiet_colmap():
        pycolmap.extract_features(
            database,
            image_dir,
            image_names=names,
            camera_mode=pycolmap.CameraMode.SINGLE,
            reader_options=reader,
            extraction_options=extraction,
            device=pycolmap.Device.cpu,
        )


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


def match_features(
    database: Path, names: list[str], matcher: str, seed: int, work_dir: Path, overlap: int = 10, loop_period: int = 10
) -> int:
    """Match and geometrically verify features in `database`: 'exhaustive' (every pair) or
    'sequential' (`sequential_pairs` of `names`, in their order); RANSAC seeded with `seed`.
    Returns the number of verified image pairs."""
    import pycolmap

    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = int(seed)
    matching = pycolmap.FeatureMatchingOptions()
    with quiet_colmap():
        if matcher == "exhaustive":
            pycolmap.match_exhaustive(
                database, matching_options=matching, verification_options=verification, device=pycolmap.Device.cpu
            )
        elif matcher == "sequential":
            with ids_as_names(database) as ids:
                pair_file = Path(work_dir) / "pairs.txt"
                pairs = sequential_pairs(len(names), overlap, loop_period)
                pair_file.write_text("".join(f"{ids[names[i]]} {ids[names[j]]}\n" for i, j in pairs))
                pairing = pycolmap.ImportedPairingOptions()
                pairing.match_list_path = str(pair_file)
                pycolmap.match_image_pairs(
                    database,
                    matching_options=matching,
                    pairing_options=pairing,
                    verification_options=verification,
                    device=pycolmap.Device.cpu,
                )
        else:
            raise ValueError(f"unknown matcher {matcher!r}")
    return verified_pairs(database)


@contextlib.contextmanager
def ids_as_names(database: Path):
    """Rename the database's images to their ids for the block (yielding image name → id name),
    and back after it: COLMAP splits a pair list's lines at spaces, so `IMG 0001.jpg` would
    match nothing there."""
    import pycolmap

    with pycolmap.Database.open(database) as db:
        images = db.read_all_images()
        names = {image.image_id: image.name for image in images}
        for image in images:
            image.name = str(image.image_id)
            db.update_image(image)
    try:
        yield {name: str(image_id) for image_id, name in names.items()}
    finally:
        with pycolmap.Database.open(database) as db:
            for image in db.read_all_images():
                image.name = names[image.image_id]
                db.update_image(image)


def verified_pairs(database: Path) -> int:
    """Image pairs with a verified two-view geometry (inlier matches; COLMAP also keeps rows
    for pairs that failed verification, which `num_verified_image_pairs` counts)."""
    import pycolmap

    with pycolmap.Database.open(database) as db:
        _, inliers = db.read_two_view_geometry_num_inliers()
    return sum(1 for n in inliers if n > 0)


# -- mapping ------------------------------------------------------------------------------------------


def map_incremental(database: Path, image_dir: Path, out_dir: Path, seed: int, options: dict):
    """COLMAP's incremental mapper with `random_seed=seed` and the mapper / pipeline keys of
    ATTEMPT_OPTIONS in `options`. Returns the reconstruction with the most registered images
    (then the lowest mean reprojection error), or None when no model was built (COLMAP
    returns an empty result, e.g. "no good initial image pair")."""
    import pycolmap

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
    import pycolmap

    path = Path(path)
    if not any((path / f"images{ext}").is_file() for ext in (".bin", ".txt")):
        raise RawtoolError(f"{path}: not a COLMAP model (no images.bin or images.txt)")
    try:
        return pycolmap.Reconstruction(path)
    except Exception as e:  # pycolmap raises plain RuntimeError/ValueError on corrupt files
        raise RawtoolError(f"{path}: unreadable COLMAP model ({e}); rerun `rawtool poses --force`") from e


def write_model(reconstruction: pycolmap.Reconstruction, path: Path) -> None:
    """Write a model as COLMAP binary files into `path` (a `sparse/0`-style folder)."""
    Path(path).mkdir(parents=True, exist_ok=True)
    reconstruction.write_binary(str(path))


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


def model_cameras(reconstruction: pycolmap.Reconstruction) -> Cameras:
    """The registered images of a model as `Cameras` of its one camera (the first, when a
    shipped model has several), views named by image stem, in name order."""
    if reconstruction.num_cameras() == 0:
        raise RawtoolError("COLMAP model has no camera")
    camera = reconstruction.cameras[min(reconstruction.cameras)]
    poses = {Path(n).stem: m for n, m in model_poses(reconstruction).items()}
    names = sorted(poses)
    return Cameras(
        camera.model_name,
        camera.width,
        camera.height,
        tuple(camera.params),
        np.stack([poses[n] for n in names]) if names else np.zeros((0, 4, 4)),
        names,
    )


def model_camera(reconstruction: pycolmap.Reconstruction) -> dict:
    """The cameras.json `camera` dict of a model's camera (`Cameras.camera_json`)."""
    return model_cameras(reconstruction).camera_json()


def model_from_cameras(cameras: Cameras, image_names=None) -> pycolmap.Reconstruction:
    """A COLMAP model (no 3D points) of the cameras: camera 1, image i + 1 named
    `image_names[i]` (default: the view names) with its pose."""
    import pycolmap

    names = list(image_names) if image_names is not None else list(cameras.names)
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(
        pycolmap.Camera(
            model=cameras.model, width=cameras.width, height=cameras.height, params=list(cameras.params), camera_id=1
        )
    )
    for i, (name, c2w) in enumerate(zip(names, cameras.c2w)):
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=name, camera_id=1, image_id=i + 1), pycolmap.Rigid3d(np.linalg.inv(c2w)[:3])
        )
    return rec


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


def write_poses_bounds(path: Path, cameras: Cameras, near_far: np.ndarray) -> None:
    """LLFF `poses_bounds.npy` of the cameras: N×17 rows (3×5 `[R | t | hwf]` flattened
    row-major, rotation columns [down, right, backwards], hwf the image height, width and fx;
    then near, far). LLFF has no principal point, fy or distortion terms. Rows must come sorted
    by image name."""
    blocks = c2w_to_llff(cameras.c2w, cameras.height, cameras.width, cameras.fx)
    rows = np.concatenate([blocks.reshape(len(blocks), 15), np.asarray(near_far, dtype=np.float64)], axis=1)
    with atomic_path(Path(path)) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, rows)


def read_poses_bounds(path: Path) -> tuple[Cameras, np.ndarray]:
    """(cameras, near_far N×2) of an LLFF `poses_bounds.npy`: a PINHOLE camera of the first
    row's hwf (as LLFF's loader: focal f, principal point at the image centre), views named by
    row index ("0", "1", …: LLFF rows follow sorted image names, which the file does not hold)."""
    try:
        rows = np.load(path)
    except (OSError, ValueError) as e:
        raise RawtoolError(f"{path}: unreadable ({e})") from e
    if rows.ndim != 2 or rows.shape[1] != 17 or len(rows) == 0:
        raise RawtoolError(f"{path}: expected N×17 LLFF rows, got shape {rows.shape}")
    c2w, hwf = llff_to_c2w(rows[:, :15])
    h, w, f = (float(x) for x in hwf[0])
    cameras = Cameras(
        "PINHOLE", int(round(w)), int(round(h)), (f, f, w / 2, h / 2), c2w, [str(i) for i in range(len(rows))]
    )
    return cameras, rows[:, 15:17].copy()


def write_transforms_json(path: Path, cameras: Cameras, file_paths: list[str], extra: dict | None = None) -> None:
    """nerfstudio `transforms.json` of the cameras: shared intrinsics (`fl_x, fl_y, cx, cy, w,
    h, k1, k2, p1, p2`, camera_model OPENCV, which holds every model of CAMERA_MODELS) and per
    view `file_path` (relative to the file's folder) and a 4×4 `transform_matrix`,
    camera-to-world in OpenGL axes (+X right, +Y up, +Z back)."""
    if len(file_paths) != len(cameras):
        raise ValueError(f"{len(cameras)} cameras but {len(file_paths)} file paths")
    k1, k2, p1, p2 = cameras.distortion
    obj = {
        "camera_model": "OPENCV",
        "fl_x": cameras.fx,
        "fl_y": cameras.fy,
        "cx": cameras.cx,
        "cy": cameras.cy,
        "w": cameras.width,
        "h": cameras.height,
        "k1": k1,
        "k2": k2,
        "p1": p1,
        "p2": p2,
        **(extra or {}),
        "frames": [
            {"file_path": fp, "transform_matrix": c2w_to_opengl(m).tolist()} for fp, m in zip(file_paths, cameras.c2w)
        ],
    }
    with atomic_path(Path(path)) as tmp:
        tmp.write_text(json.dumps(obj, indent=2) + "\n")


TRANSFORMS_MODELS = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE")  # camera_model values read (none: pinhole)
_INTRINSICS = ("camera_model", "fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "k2", "k3", "k4", "p1", "p2")


def read_transforms_json(path: Path) -> tuple[Cameras, list[str]]:
    """(cameras, file paths as written) of a nerfstudio / instant-ngp `transforms.json`: its
    frames (`read_transforms_frames`) as one shared camera (`transforms_cameras`)."""
    return transforms_cameras(read_transforms_frames(path), path)


def read_transforms_frames(path: Path) -> list[dict]:
    """The frames of a nerfstudio / instant-ngp `transforms.json`, each {terms, c2w, file_path}:
    the camera `terms` (model, w, h, fx, fy, cx, cy and, for OPENCV, k1, k2, p1, p2) from the
    top-level intrinsics, each overridden by a frame's own; `fl_x` or, failing it, instant-ngp's
    `camera_angle_x` (fl_x = w / (2 tan(angle / 2))), `fl_y` (else `camera_angle_y`, else fl_x),
    `cx, cy` (default the centre), `w, h`, OpenCV's `k1, k2, p1, p2`; an OPENCV camera (or any
    distortion) becomes an OPENCV camera, else PINHOLE. `transform_matrix` (camera-to-world in
    OpenGL axes, 3×4 or 4×4) → `c2w` in OpenCV axes, and `file_path` (relative to the file's
    folder). One-line errors for everything else."""
    path = Path(path)
    try:
        obj = json.loads(path.read_text())
        frames = obj["frames"]
        if not isinstance(frames, list) or not frames:
            raise ValueError("no frames")
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise RawtoolError(f"{path}: unreadable transforms.json ({type(e).__name__}: {e}); {_TRANSFORMS_FIX}") from None
    out = []
    for i, frame in enumerate(frames):
        try:
            terms = _transform_intrinsics({**obj, **frame}, path)
            m = np.asarray(frame["transform_matrix"], dtype=np.float64)
            if m.shape not in ((4, 4), (3, 4)) or not np.isfinite(m).all():
                raise ValueError(f"transform_matrix of shape {m.shape}")
            file_path = str(frame["file_path"])
        except (KeyError, TypeError, ValueError) as e:
            raise RawtoolError(f"{path}: frame {i}: {type(e).__name__}: {e}; {_TRANSFORMS_FIX}") from None
        c2w = c2w_to_opengl(np.vstack([m[:3], [0, 0, 0, 1]]))  # OpenGL ↔ OpenCV: the same flip
        out.append({"terms": terms, "c2w": c2w, "file_path": file_path})
    return out


def transforms_cameras(frames: list[dict], path: Path) -> tuple[Cameras, list[str]]:
    """(cameras, file paths) of `read_transforms_frames`' frames, which must share one camera;
    views are named by the file stems. `path` names the file in errors."""
    terms = frames[0]["terms"]
    for i, frame in enumerate(frames):
        mine = frame["terms"]
        if mine.keys() != terms.keys() or any(
            abs(mine[k] - terms[k]) > 1e-9 * max(1.0, abs(terms[k])) for k in terms if k != "model"
        ):
            raise RawtoolError(f"{path}: frame {i} has other intrinsics than frame 0; rawtool needs one shared camera")
    files = [f["file_path"] for f in frames]
    names = [Path(f).stem for f in files]
    if len(set(names)) != len(names):
        raise RawtoolError(f"{path}: two frames name one image; one pose per image")
    terms = dict(terms)
    model = terms.pop("model")
    width, height = int(terms.pop("w")), int(terms.pop("h"))
    return Cameras.from_terms(model, width, height, terms, np.stack([f["c2w"] for f in frames]), names), files


_TRANSFORMS_FIX = "write it as nerfstudio does (ns-process-data) or remove it to run COLMAP"


def _transform_intrinsics(d: dict, path: Path) -> dict:
    """The camera terms of one frame of a transforms.json (see `read_transforms_json`)."""
    kind = d.get("camera_model", "PINHOLE")
    if kind not in TRANSFORMS_MODELS:
        raise ValueError(f"camera_model {kind!r} is not supported (only {', '.join(TRANSFORMS_MODELS)})")
    w, h = float(d["w"]), float(d["h"])
    fx = float(d["fl_x"]) if "fl_x" in d else w / (2 * np.tan(float(d["camera_angle_x"]) / 2))
    fy = (
        float(d["fl_y"])
        if "fl_y" in d
        else (h / (2 * np.tan(float(d["camera_angle_y"]) / 2)) if "camera_angle_y" in d else fx)
    )
    distortion = {k: float(d.get(k, 0.0)) for k in ("k1", "k2", "p1", "p2")}
    if float(d.get("k3", 0.0)) or float(d.get("k4", 0.0)):
        raise ValueError("k3/k4 distortion is not supported (OpenCV's k1, k2, p1, p2 only)")
    model = "OPENCV" if kind == "OPENCV" or any(distortion.values()) else "PINHOLE"
    terms = {
        "model": model,
        "w": w,
        "h": h,
        "fx": fx,
        "fy": fy,
        "cx": float(d.get("cx", w / 2)),
        "cy": float(d.get("cy", h / 2)),
    }
    return terms | (distortion if model == "OPENCV" else {})


def triangulate(cameras: Cameras, image_dir: Path, names: list[str], work: Path, max_image_size: int, seed: int = 0):
    """3D points seen from known cameras: SIFT features of the images `names` (file names in
    `image_dir`, in the cameras' order), every pair matched and verified, then COLMAP's point
    triangulator with these poses and intrinsics held fixed (no bundle adjustment of them).
    Returns the model (cameras as given, the points it triangulated)."""
    import pycolmap

    database = Path(work) / "triangulation.db"
    extract_features(database, image_dir, names, cameras.model, max_image_size, {})
    if not match_features(database, names, "exhaustive", seed, work):
        raise RawtoolError(f"{image_dir}: no two of the {len(names)} images share features; pass --near and --far")
    by_name = dict(zip(names, cameras.c2w))
    with pycolmap.Database.open(database) as db:
        images = db.read_all_images()
        camera_id = db.read_all_cameras()[0].camera_id
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(
        pycolmap.Camera(
            model=cameras.model,
            width=cameras.width,
            height=cameras.height,
            params=list(cameras.params),
            camera_id=camera_id,
        )
    )
    for image in images:
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=image.name, camera_id=camera_id, image_id=image.image_id),
            pycolmap.Rigid3d(np.linalg.inv(by_name[image.name])[:3]),
        )
    out = Path(work) / "triangulated"
    out.mkdir(parents=True, exist_ok=True)
    pycolmap.set_random_seed(int(seed))
    with quiet_colmap():
        return pycolmap.triangulate_points(rec, database, image_dir, out)
