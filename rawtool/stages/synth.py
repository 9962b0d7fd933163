"""`rawtool synth`: a synthetic raw scene with ground truth, unprocessed as §4.3 inverts.

Per view: render clean linear sRGB radiance (or, with `--from-photos`, take a photo's:
decoded, turned by its EXIF orientation, inverse sRGB curve, resized in linear light),
convert to white-balanced camera RGB through the inverse colour transform and the white
balance (raw = neutral ⊙ rownorm(CM·RGB→XYZ) rgb, the inverse of eqs. 23-24), scale by the
shutter time, apply the fast-shutter miscalibration of §4.4, mosaic through the CFA, add shot
+ read noise, quantise between black and white level, then write a real DNG, a camera-style
JPEG (from photos: the photo itself) and the ground truth (clean camera-RGB EXR at the
normalised raw scale before noise and miscalibration, cameras JSON; z-depth EXR and true
cameras for procedural scenes only). Both sources share `write_raw_view`; its numerics are
`rawtool.synth.unprocess`.
"""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np

from rawtool.cameras import Cameras
from rawtool.declare import Options, Stage, option
from rawtool.errors import RawtoolError
from rawtool.io import colmap
from rawtool.io.dng import write_dng
from rawtool.io.images import image_header, read_photo, write_exr, write_jpeg, write_png
from rawtool.orientation import exif_orient, oriented_size
from rawtool.progress import progress as progress_bar
from rawtool.raw.cfa import parse_cfa
from rawtool.raw.noise import gaussian_blur, noise_profile
from rawtool.raw.tonemap import linear_rgb, tonemap
from rawtool.scene import HEIF_SUFFIXES, Scene, StageWriter, sha256_file, write_json_atomic
from rawtool.synth.render import render_view
from rawtool.synth.unprocess import (
    Sensor,
    camera_to_dn,
    linear_to_camera,
    resize,
    srgb_decode,
)
from rawtool.synth.world import CAMERAS, make_world

# A real camera's D65 ColorMatrix2 and its D65 illuminant A ColorMatrix1 (Canon EOS 350D DNG).
COLOR_MATRIX_D65 = np.array([[0.6018, -0.0617, -0.0965], [-0.8645, 1.5881, 0.2975], [-0.1530, 0.1719, 0.7642]])
COLOR_MATRIX_A = np.array([[0.6159, -0.0945, -0.0745], [-0.6846, 1.3563, 0.3684], [-0.0802, 0.1086, 0.7555]])


@dataclass
class Preset:
    """Every parameter of a synthetic scene (the presets below; `SynthOptions` overrides them)."""

    views: int = 24
    width: int = 240
    height: int = 180
    layout: str = "forward"
    shutters: tuple = (1 / 60,)
    iso: float = 400.0
    brightness: float = 0.5  # normalised raw value of a white diffuse surface at the longest shutter
    emitters: int = 0
    cfa: str = "RGGB"
    black_level: int = 528
    white_level: int = 4095
    hot_pixels: int = 0
    saturated_row: bool = False
    miscalibration: tuple | None = None  # per-channel gain of the fast shutters (§4.4)
    noise: bool = True  # False: quantisation only (the "∞ shutter" clean case of Table 2)
    noise_profile: bool = True  # False: the DNGs carry no NoiseProfile tag (ingest estimates the noise)
    optics_blur: float = 1.0  # σ in pixels of the lens + anti-aliasing filter's Gaussian PSF
    jpeg_blur: float = 0.7
    seed: int = 0


PRESETS = {
    "demo": Preset(),
    "dark": Preset(
        views=32,
        shutters=(1 / 30, 1 / 120),
        iso=3200,
        brightness=0.3,
        emitters=3,
        hot_pixels=20,
        saturated_row=True,
        miscalibration=(0.89, 0.93, 0.75),
        jpeg_blur=1.5,
    ),
    "360": Preset(views=32, layout="360"),
    # The supplement's Lego-like scene (§5.3): one cluster of objects on black, hemisphere views.
    "object": Preset(views=40, width=120, height=120, layout="object"),
}
_PRESET = "the preset's"
ORIENTATIONS = ("exif", "stored")
PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png", *HEIF_SUFFIXES)  # HEIC/HEIF: phones' photos, through pillow-heif
C2W_CONVENTION = (
    "c2w is camera-to-world, OpenCV axes (+x right, +y down, +z forward); pixel centres at (i + 0.5, j + 0.5)"
)


@dataclass
class SynthOptions(Options):
    """Options of `rawtool synth`: a preset, and overrides of its parameters (None: the preset's)."""

    preset: str = option(
        "demo",
        "demo (small, clean), dark (dark, noisy, two shutter speeds, emitters), 360 (a room seen from a ring of "
        "cameras) or object (objects on black seen from a hemisphere, the supplement's §5.3 scene).",
        choices=tuple(PRESETS),
    )
    views: int | None = option(
        None, f"Number of views (--from-photos: photos, spread evenly in name order) [default: {_PRESET}; all].", min=1
    )
    width: int | None = option(
        None,
        f"Image width in pixels (--from-photos: the height follows the aspect) [default: {_PRESET}; the photos'].",
        min=8,
    )
    height: int | None = option(None, f"Image height in pixels [default: {_PRESET}; the photos'].", min=8)
    layout: str | None = option(
        None,
        f"Forward-facing, 360° cameras in a room, or an object on black seen from a hemisphere [default: {_PRESET}].",
        choices=("forward", "360", "object"),
    )
    shutters: tuple[float, ...] | None = option(
        None,
        f"Shutter time in seconds; repeat for a multi-exposure scene [default: {_PRESET}].",
        min=0,
        min_open=True,
        flags=("--shutter",),
    )
    iso: float | None = option(None, f"ISO (sets shot and read noise) [default: {_PRESET}].", min=0, min_open=True)
    brightness: float | None = option(
        None,
        f"Normalised raw value of a white surface at the longest shutter [default: {_PRESET}].",
        min=0,
        min_open=True,
    )
    emitters: int | None = option(
        None, f"Small emitters 100-1000× brighter than the diffuse surfaces [default: {_PRESET}].", min=0
    )
    cfa: str | None = option(None, f"Bayer pattern [default: {_PRESET}].", choices=("RGGB", "BGGR", "GRBG", "GBRG"))
    hot_pixels: int | None = option(None, f"Number of stuck-at-white pixels per frame [default: {_PRESET}].", min=0)
    saturated_row: bool | None = option(None, f"Saturate the first row (as iPhone raws) [default: {_PRESET}].")
    miscalibration: tuple[float, float, float] | None = option(
        None,
        f"Per-channel gain of the fast shutters (§4.4), e.g. 0.89 0.93 0.75 [default: {_PRESET}].",
        min=0,
        min_open=True,
        metavar="R G B",
    )
    noise: bool | None = option(None, f"Shot + read noise; --no-noise: quantisation only [default: {_PRESET}, on].")
    noise_profile: bool | None = option(
        None, "Write the NoiseProfile tag; --no-noise-profile leaves it out (ingest then estimates it) [default: on]."
    )
    optics_blur: float | None = option(
        None,
        f"σ in pixels of the lens's Gaussian PSF (0: a perfect lens, aliased) [default: {_PRESET}, 1.0; "
        "0 with --from-photos].",
        min=0,
    )
    seed: int | None = option(None, f"Random seed (geometry, textures, cameras, noise) [default: {_PRESET}, 0].")
    true_poses: bool = option(
        False,
        "Also write the true cameras and depth ranges as poses_bounds.npy (the "
        "LLFF layout), which `rawtool poses` reads instead of running COLMAP.",
    )
    force: bool = option(False, "Replace raw/ and images/ if the folder has them.")
    from_photos: Path | None = option(
        None,
        "Unprocess a folder of photos (JPEG/PNG/HEIC, Brooks et al. 2019) instead of rendering a procedural scene: "
        "one view per photo, with ground truth but no true geometry; the preset and options set the sensor.",
        metavar="DIR",
    )
    downscale: float | None = option(
        None, "With --from-photos: shrink the photos by this factor (or give --width or --height).", min=1
    )
    orientation: str = option(
        "exif",
        "With --from-photos: exif turns each photo as its EXIF Orientation says (as viewers show it); "
        "stored keeps the pixels as stored (the sensor's orientation: one size for mixed portrait/landscape shots).",
        choices=ORIENTATIONS,
    )

    def __post_init__(self):
        super().__post_init__()
        if self.from_photos is None:
            photo_only = [flag for flag, on in PHOTO_ONLY.items() if on(self)]
            if photo_only:
                raise RawtoolError(f"{photo_only[0]}: only with --from-photos DIR")
            return
        procedural = [(flag, why) for flag, (on, why) in PROCEDURAL_ONLY.items() if on(self)]
        if procedural:
            raise RawtoolError(f"{procedural[0][0]}: {procedural[0][1]}; leave it out with --from-photos")
        if self.downscale is not None and (self.width is not None or self.height is not None):
            raise RawtoolError("--downscale with --width/--height: give one way of sizing the photos")

    def resolve(self) -> Preset:
        """The preset with the overrides applied (with --from-photos: no lens blur unless asked,
        the photo went through a real lens)."""
        overrides = {
            f.name: getattr(self, f.name)
            for f in fields(Preset)
            if f.name in self.__dataclass_fields__ and getattr(self, f.name) is not None
        }
        if self.from_photos is not None:
            overrides.setdefault("optics_blur", 0.0)
        return replace(PRESETS[self.preset], **overrides)


# Options of one scene source only (flag → whether it was given).
PHOTO_ONLY = {
    "--downscale": lambda o: o.downscale is not None,
    "--orientation": lambda o: o.orientation != "exif",
}
PROCEDURAL_ONLY = {  # flag → (given, why photos refuse it)
    "--true-poses": (
        lambda o: o.true_poses,
        "photos have no true cameras (`rawtool poses` runs COLMAP on them)",
    ),
    "--layout": (lambda o: o.layout is not None, "the photos' cameras are where they were taken"),
    "--emitters": (lambda o: o.emitters is not None, "emitters are objects of the procedural scene"),
}


def view_name(i: int) -> str:
    return f"view_{i:03d}"


def make_sensor(cfg: Preset) -> Sensor:
    """The sensor of a scene: the Canon 350D's D65 colour matrix and neutral, the CFA, the
    levels, and the ISO's shot and read noise (`noise_profile`)."""
    shot, read = noise_profile(cfg.iso)
    black = np.full((2, 2), cfg.black_level, dtype=np.float64)
    return Sensor(COLOR_MATRIX_D65, parse_cfa(cfg.cfa), black, cfg.white_level, shot, read, cfg.noise)


def view_exposure(cfg: Preset, i: int) -> tuple[float, float, np.ndarray]:
    """(shutter, exposure scale, miscalibration) of view i: the shutters in turn; the scale is
    brightness × shutter / the longest shutter; the fast shutters get the miscalibration (§4.4)."""
    shutter = cfg.shutters[i % len(cfg.shutters)]
    t_ref = max(cfg.shutters)
    gain = np.asarray(cfg.miscalibration if cfg.miscalibration else [1.0, 1.0, 1.0], dtype=np.float32)
    return shutter, cfg.brightness * shutter / t_ref, gain if shutter < t_ref else np.ones(3, np.float32)


@dataclass
class RawView:
    """A view as `write_raw_view` wrote it."""

    record: dict  # its entry in gt/cameras.json (name, exposure_time, exposure_scale, miscalibration)
    snr: float  # mean signal over the noise σ at that signal
    saturated: int  # pixels at the white level


def write_raw_view(
    w: StageWriter, name: str, linear: np.ndarray, sensor: Sensor, cfg: Preset, i: int, rng: np.random.Generator
) -> tuple[RawView, np.ndarray]:
    """The per-view raw pipeline of both scene sources: view i's linear sRGB radiance through
    the lens PSF, unprocessed to camera RGB at its exposure (the ground truth), then
    miscalibrated, mosaicked, noisy, quantised, with the sensor artefacts asked for; writes its
    DNG, its ground truth (`gt/linear/NAME.exr`) and preview. Returns the view's summary and its
    H×W uint16 digital numbers (as in the DNG; not kept in the summary, so a 12 MP burst's
    summaries stay small)."""
    shutter, scale, miscal = view_exposure(cfg, i)
    if cfg.optics_blur > 0:  # a real sensor sees the scene through the lens's PSF
        linear = gaussian_blur(linear, cfg.optics_blur)
    clean = linear_to_camera(linear, sensor, scale)
    expected, dn = camera_to_dn(clean, sensor, miscal, rng)
    if cfg.hot_pixels:
        ys = rng.integers(0, dn.shape[0], cfg.hot_pixels)
        xs = rng.integers(0, dn.shape[1], cfg.hot_pixels)
        dn[ys, xs] = cfg.white_level
    if cfg.saturated_row:
        dn[0, :] = cfg.white_level
    write_dng(
        w.dir("raw") / f"{name}.dng",
        dn,
        cfa_pattern=sensor.pattern,
        black_level=sensor.black,
        white_level=cfg.white_level,
        as_shot_neutral=sensor.neutral,
        color_matrix1=COLOR_MATRIX_A,
        color_matrix2=COLOR_MATRIX_D65,
        exposure_time=shutter,
        iso=cfg.iso,
        noise_profile=[sensor.shot, sensor.read] * 3 if cfg.noise_profile else None,
        model="synthetic",
    )
    to_rgb = sensor.raw_to_rgb
    exr_attrs = {"space": "camera_raw", "raw_to_rgb": to_rgb.tolist(), "view": name}
    write_exr(w.path("linear", view=name), clean, attributes=exr_attrs)
    preview, _ = tonemap(clean @ to_rgb.T.astype(np.float32), bits=8)
    write_png(w.path("preview", view=name), preview)
    mean = float(expected.mean())
    record = {"name": name, "exposure_time": shutter, "exposure_scale": scale, "miscalibration": miscal.tolist()}
    snr = mean / float(np.sqrt(sensor.shot * max(mean, 0) + sensor.read))
    return RawView(record, snr, int((dn >= cfg.white_level).sum())), dn


def foreground_mask(coverage: np.ndarray) -> np.ndarray:
    """The 8-bit foreground mask of a view: 255 where at least half of the pixel's sub-pixel
    rays hit something (`render_view`'s coverage), else 0."""
    return np.where(coverage >= 0.5, 255, 0).astype(np.uint8)[..., None]


def cameras_document(sensor: Sensor, cfg: Preset, records: list, ground_truth: str, **source) -> dict:
    """gt/cameras.json: the sensor, what the ground truth is, the views (`source`: the keys
    that say where the views come from and whether their true cameras are known)."""
    return {
        **source,
        "cfa": cfg.cfa,
        "color_matrix": COLOR_MATRIX_D65.tolist(),
        "as_shot_neutral": sensor.neutral.tolist(),
        "raw_to_rgb": sensor.raw_to_rgb.tolist(),
        "noise_profile": [sensor.shot, sensor.read],
        "ground_truth": ground_truth,
        "views": records,
    }


def decide_sensor(w: StageWriter, cfg: Preset, sensor: Sensor) -> None:
    """The decisions both scene sources record: exposures, miscalibration, colour and noise."""
    w.decide(
        "exposure_levels",
        len(set(cfg.shutters)),
        f"shutters {', '.join(f'1/{1 / s:.0f} s' for s in cfg.shutters)} assigned to views in turn",
    )
    w.decide(
        "miscalibration",
        cfg.miscalibration,
        "per-channel gains applied to fast-shutter views (§4.4)"
        if cfg.miscalibration
        else "none: a perfectly calibrated sensor",
    )
    w.decide(
        "colour_matrix",
        COLOR_MATRIX_D65.tolist(),
        "linear sRGB → camera RGB through a real camera's D65 ColorMatrix2 (Canon EOS 350D; the inverse of "
        f"C_all, eq. 20) and its D65 neutral {np.round(sensor.neutral, 4).tolist()} as AsShotNeutral (the inverse "
        "white balance, eq. 23)",
    )
    w.decide(
        "noise", {"iso": cfg.iso, "shot": sensor.shot, "read": sensor.read} if cfg.noise else None, noise_reason(cfg)
    )


def noise_reason(cfg: Preset) -> str:
    if not cfg.noise:
        return (
            f"--no-noise: quantisation only (the clean ∞-shutter case); the DNG NoiseProfile still holds ISO "
            f"{cfg.iso:g}'s shot and read noise"
        )
    return (
        f"shot + read noise of ISO {cfg.iso:g}: variance = shot · x + read (normalised raw), stored as the "
        "DNG NoiseProfile"
    )


def sensor_figures(cfg: Preset, views: list[RawView]) -> dict:
    """The figures both scene sources record."""
    return {
        "views": len(views),
        "width": cfg.width,
        "height": cfg.height,
        "mean_snr": float(np.mean([v.snr for v in views])),
        "saturated_pixels": sum(v.saturated for v in views),
    }


def refuse_replacing(scene: Scene, opts: SynthOptions) -> None:
    if not opts.force and (scene.raw_files() or scene.image_files()):
        raise RawtoolError(f"{scene.raw_dir}: already holds raw or image files; pass --force to replace them")


def run(scene: Scene, opts: SynthOptions | None = None, progress: bool = True) -> dict:
    """Make a synthetic raw scene with ground truth in SCENE, procedural or from photos
    (refusing to replace user data unless `force`)."""
    opts = opts or SynthOptions()
    refuse_replacing(scene, opts)
    if opts.from_photos is not None:
        return run_photos(scene, opts, progress)
    cfg = opts.resolve()
    sensor = make_sensor(cfg)
    rng = np.random.default_rng(cfg.seed)
    world = make_world(cfg.layout, seed=cfg.seed, n_emitters=cfg.emitters)
    cameras = CAMERAS[cfg.layout](cfg.views, cfg.width, cfg.height, seed=cfg.seed)
    masks = cfg.layout == "object"

    config = {**opts.config(), "resolved": json.loads(json.dumps(asdict(cfg)))}
    with StageWriter(scene, "synth", config, targets=("raw", "images")) as w:
        views = []
        for i, cam in enumerate(progress_bar(cameras, "synth", "view", progress)):
            name = view_name(i)
            rgb, depth, coverage = render_view(world, cam, coverage=True)
            view, dn = write_raw_view(w, name, rgb, sensor, cfg, i, rng)
            if masks:
                write_png(w.path("mask", view=name), foreground_mask(coverage))
            jpeg_rgb = linear_rgb(dn, sensor.pattern, sensor.raw_to_rgb, (sensor.black, cfg.white_level)).numpy()
            display, _ = tonemap(gaussian_blur(jpeg_rgb, cfg.jpeg_blur), bits=8)
            write_jpeg(w.dir("images") / f"{name}.jpg", display)
            write_exr(w.path("depth", view=name), depth)
            seen = depth[np.isfinite(depth)]
            view.record.update(camera=cam.to_json(), depth_range=[float(seen.min()), float(seen.max())])
            views.append(view)
        records = [v.record for v in views]
        ground_truth = (
            "linear/*.exr: clean camera RGB at each view's normalised raw scale, through "
            f"the optics (Gaussian PSF, σ = {cfg.optics_blur} px), before noise and before the fast-shutter "
            "miscalibration (E[raw] = mosaic(gt · miscalibration)); depth/*.exr: z-depth"
        )
        doc = cameras_document(
            sensor, cfg, records, ground_truth, source="procedural", true_cameras=True, convention=C2W_CONVENTION
        )
        write_json_atomic(w.path("cameras"), {**doc, "layout": cfg.layout})
        decide_sensor(w, cfg, sensor)
        w.decide(
            "masks",
            masks,
            "gt/mask/*.png: foreground (255) where at least half of a pixel's sub-pixel rays hit an object, "
            "background (0) where it sees the black beyond (masked metrics, Table 2)"
            if masks
            else "none: every ray hits a surface of the room",
        )
        w.decide(
            "true_poses",
            opts.true_poses,
            "poses_bounds.npy holds the true cameras (--true-poses)"
            if opts.true_poses
            else "no shipped poses: `rawtool poses` runs COLMAP",
        )
        w.figures.update(sensor_figures(cfg, views))
        ranges = np.array([r["depth_range"] for r in records])
        w.figures.update({"depth_min": float(ranges[:, 0].min()), "depth_max": float(ranges[:, 1].max())})
        manifest = w.commit()
    ship_true_poses(scene, records if opts.true_poses else None)
    return manifest


# -- from photos ---------------------------------------------------------------------------------


@dataclass
class Photo:
    """A source photo, from its header."""

    path: Path
    name: str  # its view name: the file's stem, with characters other than [A-Za-z0-9._-] as "_"
    stored: tuple[int, int]  # (width, height) as stored
    orientation: int  # its EXIF Orientation tag (1 when absent)
    turned: int  # the orientation applied: the tag (--orientation exif), else 1

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) as unprocessed."""
        return oriented_size(*self.stored, self.turned)


def photo_view_name(path: Path) -> str:
    """A photo's view name: its stem, with runs of characters other than [A-Za-z0-9._-] as "_"
    (a space breaks COLMAP's pair lists)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", path.stem)


def find_photos(folder: Path, views: int | None, orientation: str) -> tuple[list[Photo], int]:
    """(the photos to unprocess, the folder's photo count): the JPEG/PNG/HEIC files of `folder` in name
    order (`views` of them spread evenly), checked from their headers: distinct view names and
    one size once oriented. One-line errors naming the file and the fix."""
    if not folder.is_dir():
        raise RawtoolError(f"{folder}: not a folder; --from-photos takes a folder of JPEG/PNG/HEIC photos")
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in PHOTO_SUFFIXES)
    if not files:
        raise RawtoolError(
            f"{folder}: no JPEG, PNG or HEIC photos (*.jpg, *.jpeg, *.png, *.heic, *.heif); "
            "give --from-photos the folder that holds them"
        )
    total = len(files)
    if views is not None:
        if views > total:
            raise RawtoolError(f"--views {views}: {folder} holds {total} photos; ask for at most {total}")
        files = [files[i] for i in np.round(np.linspace(0, total - 1, views)).astype(int)]
    photos, by_name = [], {}
    for f in files:
        name = photo_view_name(f)
        if name in by_name:
            raise RawtoolError(f"{f}: its view name {name!r} is also {by_name[name].name}'s; rename one of them")
        by_name[name] = f
        width, height, tag = image_header(f)
        photos.append(Photo(f, name, (width, height), tag, tag if orientation == "exif" else 1))
    for p in photos[1:]:
        if p.size != photos[0].size:
            raise RawtoolError(mixed_sizes_message(p, photos[0], orientation))
    return photos, total


def mixed_sizes_message(photo: Photo, first: Photo, orientation: str) -> str:
    """The one-line error of a photo whose size differs from the first one's."""
    shown = f" as its EXIF orientation {photo.turned} shows it" if photo.turned != 1 else ""
    fix = "leave the photos of another size out of the folder"
    if orientation == "exif" and photo.stored == first.stored:
        fix = "--orientation stored keeps every photo in the sensor's orientation, or leave the others out"
    (w, h), (fw, fh) = photo.size, first.size
    return (
        f"{photo.path}: {w}×{h}{shown} differs from {first.path.name} ({fw}×{fh}); "
        f"one shared camera needs one image size: {fix}"
    )


def photo_output_size(
    size: tuple[int, int], width: int | None, height: int | None, downscale: float | None
) -> tuple[int, int]:
    """The scene's (width, height) from the photos' `size`: shrunk by `downscale`, or to
    `width` and/or `height` (one given: the other keeps the aspect), else the photos' own."""
    pw, ph = size
    asked = f"--downscale {downscale:g}" if downscale is not None else ""
    asked = asked or " ".join(f"--{k} {v}" for k, v in (("width", width), ("height", height)) if v is not None)
    if downscale is not None:
        w, h = round(pw / downscale), round(ph / downscale)
    elif width is not None and height is not None:
        if abs(height - width * ph / pw) > 1:
            raise RawtoolError(
                f"--width {width} --height {height}: aspect {width / height:.3f} differs from the photos' "
                f"{pw / ph:.3f} ({pw}×{ph}); give one of them, the other follows"
            )
        w, h = width, height
    elif width is not None:
        w, h = width, round(ph * width / pw)
    elif height is not None:
        w, h = round(pw * height / ph), height
    else:
        w, h = pw, ph
    if w > pw or h > ph:
        raise RawtoolError(f"{asked}: {w}×{h} is larger than the photos ({pw}×{ph}); they are only shrunk, ask less")
    if min(w, h) < 8:
        raise RawtoolError(f"{asked}: {w}×{h} is smaller than 8 pixels a side; shrink the photos less")
    return w, h


def copies_photo(photo: Photo, size: tuple[int, int]) -> bool:
    """Whether images/NAME.jpg can be the photo's own file: a JPEG at the scene's size whose
    stored pixels are the DNG's (no EXIF turn, which readers may or may not apply)."""
    return photo.path.suffix.lower() in (".jpg", ".jpeg") and photo.stored == size and photo.orientation == 1


def photo_to_linear(photo: Photo, size: tuple[int, int]) -> np.ndarray:
    """A photo's linear sRGB at the scene's size: decoded, turned as decided, the inverse sRGB
    curve (eq. 21), resized in linear light (antialiased Lanczos-3), clipped to [0, 1]."""
    display = exif_orient(read_photo(photo.path), photo.turned)
    return np.clip(resize(srgb_decode(display), *size), 0, 1)


def orientation_reason(orientation: str, photos: list[Photo]) -> str:
    tags = {}
    for p in photos:
        tags[p.orientation] = tags.get(p.orientation, 0) + 1
    counts = ", ".join(f"{n}× {t}" for t, n in sorted(tags.items()))
    if set(tags) == {1}:
        return "no photo carries an EXIF Orientation other than 1 (as stored)"
    if orientation == "exif":
        return f"each photo turned as its EXIF Orientation says (tags: {counts}); DNG and JPEG in that orientation"
    return f"--orientation stored: the pixels as stored, in the sensor's orientation; EXIF tags ignored ({counts})"


def resize_reason(source: tuple[int, int], size: tuple[int, int]) -> str:
    if source == size:
        return f"the photos' own size, {size[0]}×{size[1]}"
    return (
        f"{source[0]}×{source[1]} → {size[0]}×{size[1]} in linear light (after the inverse sRGB curve) by a Lanczos-3 "
        "filter widened by the shrink factor (antialiased), clipped to [0, 1]; images/ re-encoded at that size"
    )


def run_photos(scene: Scene, opts: SynthOptions, progress: bool = True) -> dict:
    """`synth --from-photos`: each photo unprocessed into a raw view (Brooks et al. 2019) by the
    per-view raw pipeline of procedural scenes, with its ground truth; the photo itself as
    images/NAME.jpg (a phone's RAW+JPEG), and no true geometry."""
    folder = Path(opts.from_photos)
    photos, total = find_photos(folder, opts.views, opts.orientation)
    source_size = photos[0].size
    size = photo_output_size(source_size, opts.width, opts.height, opts.downscale)
    cfg = replace(opts.resolve(), views=len(photos), width=size[0], height=size[1])
    sensor = make_sensor(cfg)
    rng = np.random.default_rng(cfg.seed)
    resolved = {k: v for k, v in asdict(cfg).items() if k not in ("layout", "emitters")}
    config = {**opts.config(), "resolved": json.loads(json.dumps(resolved))}
    with StageWriter(scene, "synth", config, targets=("raw", "images")) as w:
        views, copied = [], 0
        for i, photo in enumerate(progress_bar(photos, "synth", "photo", progress)):
            linear = photo_to_linear(photo, size)
            view, _ = write_raw_view(w, photo.name, linear, sensor, cfg, i, rng)
            view.record["photo"] = photo.path.name
            jpeg = w.dir("images") / f"{photo.name}.jpg"
            if copies_photo(photo, size):
                shutil.copyfile(photo.path, jpeg)
                copied += 1
            else:
                write_jpeg(jpeg, tonemap(linear, exposure=1.0, bits=8)[0])
            views.append(view)
        ground_truth = (
            "linear/*.exr: clean camera RGB at each view's normalised raw scale, unprocessed from its photo "
            "(inverse sRGB curve, inverse C_all and white balance), before noise and before the fast-shutter "
            "miscalibration (E[raw] = mosaic(gt · miscalibration)); no true cameras or depth: the photos' "
            "geometry is unknown"
        )
        doc = cameras_document(
            sensor,
            cfg,
            [v.record for v in views],
            ground_truth,
            source="photos",
            true_cameras=False,
            photos=str(folder),
        )
        write_json_atomic(w.path("cameras"), doc)
        w.decide(
            "source_photos",
            {
                "folder": str(folder.resolve()),
                "photos": [
                    {
                        "file": p.path.name,
                        "view": p.name,
                        "stored_size": list(p.stored),
                        "orientation": p.orientation,
                        "sha256": sha256_file(p.path),
                    }
                    for p in photos
                ],
            },
            f"{len(photos)} of the {total} photos in {folder}"
            + (", spread evenly in name order (--views)" if len(photos) < total else ""),
        )
        w.decide("orientation", opts.orientation, orientation_reason(opts.orientation, photos))
        w.decide(
            "resize",
            None if size == source_size else {"from": list(source_size), "to": list(size), "filter": "lanczos3"},
            resize_reason(source_size, size),
        )
        w.decide(
            "unprocessing",
            "inverse sRGB curve (eq. 21), inverse C_all and white balance",
            "photos taken as sRGB-encoded (colour profiles ignored); a white photo pixel (sRGB 1) becomes camera RGB "
            f"= the neutral × {cfg.brightness:g} (--brightness) at the longest shutter",
        )
        decide_sensor(w, cfg, sensor)
        w.decide(
            "images",
            {"copied": copied, "re_encoded": len(photos) - copied},
            "images/NAME.jpg: the photo itself (a phone's RAW+JPEG), copied where it is a JPEG at the DNG's size "
            "and orientation, else re-encoded there (JPEG quality 95), so COLMAP's intrinsics fit the DNGs",
        )
        w.decide(
            "true_poses",
            False,
            "photos have no true cameras or depth (cameras.json: true_cameras false); `rawtool poses` runs COLMAP",
        )
        w.figures.update(sensor_figures(cfg, views))
        w.figures.update({"source_width": source_size[0], "source_height": source_size[1], "photos_in_folder": total})
        manifest = w.commit()
    ship_true_poses(scene, None)
    return manifest


def ship_true_poses(scene: Scene, records: list | None) -> None:
    """Write the views' true cameras as the scene's `poses_bounds.npy` (near/far 0.9× and 1.1×
    their depth range), or remove one an earlier `synth --true-poses` wrote (None)."""
    if records is None:
        scene.poses_bounds.unlink(missing_ok=True)
        return
    near_far = np.array([[0.9 * r["depth_range"][0], 1.1 * r["depth_range"][1]] for r in records])
    colmap.write_poses_bounds(scene.poses_bounds, Cameras.from_synth_views(records), near_far)


STAGE = Stage("synth", "synthetic raw scene with ground truth", SynthOptions, run)
