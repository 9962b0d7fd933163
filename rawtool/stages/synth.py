"""`rawtool synth`: a synthetic raw scene with ground truth, unprocessed as §4.3 inverts.

Per view: render clean linear sRGB radiance, convert to white-balanced camera RGB through the
inverse colour transform and the white balance (raw = neutral ⊙ rownorm(CM·RGB→XYZ) rgb, the
inverse of eqs. 23-24), scale by the shutter time, apply the fast-shutter miscalibration of
§4.4, mosaic through the CFA, add shot + read noise, quantise between black and white level,
then write a real DNG, a camera-style JPEG and the ground truth (clean camera-RGB EXR at the
normalised raw scale before noise and miscalibration, z-depth EXR, cameras JSON).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from rawtool.cameras import Cameras
from rawtool.declare import Options, Stage, option
from rawtool.errors import RawtoolError
from rawtool.io import colmap
from rawtool.io.dng import write_dng
from rawtool.io.images import write_exr, write_jpeg, write_png
from rawtool.progress import progress as progress_bar
from rawtool.raw.cfa import mosaic, parse_cfa
from rawtool.raw.colour import neutral_for_d65, raw_to_rgb_matrix, rgb_to_raw_matrix
from rawtool.raw.levels import to_dn
from rawtool.raw.noise import add_noise, gaussian_blur, noise_profile
from rawtool.raw.tonemap import linear_rgb, tonemap
from rawtool.scene import Scene, StageWriter, write_json_atomic
from rawtool.synth.cameras import forward_facing_cameras, orbit_cameras
from rawtool.synth.render import render_view
from rawtool.synth.world import make_world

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
}
_PRESET = "the preset's"


@dataclass
class SynthOptions(Options):
    """Options of `rawtool synth`: a preset, and overrides of its parameters (None: the preset's)."""

    preset: str = option(
        "demo", "demo (small, clean), dark (dark, noisy, two shutter speeds, emitters) or 360.", choices=tuple(PRESETS)
    )
    views: int | None = option(None, f"Number of views [default: {_PRESET}].", min=1)
    width: int | None = option(None, f"Image width in pixels [default: {_PRESET}].", min=8)
    height: int | None = option(None, f"Image height in pixels [default: {_PRESET}].", min=8)
    layout: str | None = option(
        None, f"Forward-facing or 360° cameras [default: {_PRESET}].", choices=("forward", "360")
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
    optics_blur: float | None = option(
        None, f"σ in pixels of the lens's Gaussian PSF (0: a perfect lens, aliased) [default: {_PRESET}, 1.0].", min=0
    )
    seed: int | None = option(None, f"Random seed (geometry, textures, cameras, noise) [default: {_PRESET}, 0].")
    true_poses: bool = option(
        False,
        "Also write the true cameras and depth ranges as poses_bounds.npy (the "
        "LLFF layout), which `rawtool poses` reads instead of running COLMAP.",
    )
    force: bool = option(False, "Replace raw/ and images/ if the folder has them.")

    def resolve(self) -> Preset:
        """The preset with the overrides applied."""
        overrides = {
            f.name: getattr(self, f.name)
            for f in fields(Preset)
            if f.name in self.__dataclass_fields__ and getattr(self, f.name) is not None
        }
        return replace(PRESETS[self.preset], **overrides)


def view_name(i: int) -> str:
    return f"view_{i:03d}"


def run(scene: Scene, opts: SynthOptions | None = None, progress: bool = True) -> dict:
    """Make a synthetic raw scene with ground truth in SCENE (refusing to replace user data
    unless `force`)."""
    opts = opts or SynthOptions()
    cfg = opts.resolve()
    if not opts.force and (scene.raw_files() or scene.image_files()):
        raise RawtoolError(f"{scene.raw_dir}: already holds raw or image files; pass --force to replace them")
    pattern = parse_cfa(cfg.cfa)
    rng = np.random.default_rng(cfg.seed)
    world = make_world(cfg.layout, seed=cfg.seed, n_emitters=cfg.emitters)
    make_cameras = forward_facing_cameras if cfg.layout == "forward" else orbit_cameras
    cameras = make_cameras(cfg.views, cfg.width, cfg.height, seed=cfg.seed)
    neutral = neutral_for_d65(COLOR_MATRIX_D65)
    to_raw = rgb_to_raw_matrix(COLOR_MATRIX_D65, neutral)
    to_rgb = raw_to_rgb_matrix(COLOR_MATRIX_D65, neutral)
    shot, read = noise_profile(cfg.iso)
    t_ref = max(cfg.shutters)
    gain = np.asarray(cfg.miscalibration if cfg.miscalibration else [1.0, 1.0, 1.0], dtype=np.float32)
    black = np.full((2, 2), cfg.black_level, dtype=np.float64)

    config = {**opts.config(), "resolved": json.loads(json.dumps(asdict(cfg)))}
    with StageWriter(scene, "synth", config, targets=("raw", "images")) as w:
        records, depths, saturated, snr = [], [], 0, []
        for i, cam in enumerate(progress_bar(cameras, "synth", "view", progress)):
            name = view_name(i)
            shutter = cfg.shutters[i % len(cfg.shutters)]
            scale = cfg.brightness * shutter / t_ref
            miscal = gain if shutter < t_ref else np.ones(3, np.float32)
            rgb, depth = render_view(world, cam)
            if cfg.optics_blur > 0:  # a real sensor sees the scene through the lens's PSF
                rgb = gaussian_blur(rgb, cfg.optics_blur)
            clean = (rgb @ to_raw.T).astype(np.float32) * np.float32(scale)
            expected = mosaic(clean * miscal, pattern)
            noisy = add_noise(expected, shot, read, rng) if cfg.noise else expected
            dn = to_dn(noisy, black, cfg.white_level)
            if cfg.hot_pixels:
                ys = rng.integers(0, cfg.height, cfg.hot_pixels)
                xs = rng.integers(0, cfg.width, cfg.hot_pixels)
                dn[ys, xs] = cfg.white_level
            if cfg.saturated_row:
                dn[0, :] = cfg.white_level
            saturated += int((dn >= cfg.white_level).sum())
            snr.append(float(expected.mean() / np.sqrt(shot * max(expected.mean(), 0) + read)))
            write_dng(
                w.dir("raw") / f"{name}.dng",
                dn,
                cfa_pattern=pattern,
                black_level=black,
                white_level=cfg.white_level,
                as_shot_neutral=neutral,
                color_matrix1=COLOR_MATRIX_A,
                color_matrix2=COLOR_MATRIX_D65,
                exposure_time=shutter,
                iso=cfg.iso,
                noise_profile=[shot, read] * 3,
                model="synthetic",
            )
            jpeg_rgb = linear_rgb(dn, pattern, to_rgb, (black, cfg.white_level)).numpy()
            display, _ = tonemap(gaussian_blur(jpeg_rgb, cfg.jpeg_blur), bits=8)
            write_jpeg(w.dir("images") / f"{name}.jpg", display)
            exr_attrs = {"space": "camera_raw", "raw_to_rgb": to_rgb.tolist(), "view": name}
            write_exr(w.path("linear", view=name), clean, attributes=exr_attrs)
            write_exr(w.path("depth", view=name), depth)
            preview, _ = tonemap(clean @ to_rgb.T.astype(np.float32), bits=8)
            write_png(w.path("preview", view=name), preview)
            depths.append(depth)
            records.append(
                {
                    "name": name,
                    "camera": cam.to_json(),
                    "exposure_time": shutter,
                    "exposure_scale": scale,
                    "miscalibration": miscal.tolist(),
                    "depth_range": [float(depth.min()), float(depth.max())],
                }
            )
        all_depth = np.concatenate([d.ravel() for d in depths])
        cameras_json = {
            "convention": "c2w is camera-to-world, OpenCV axes (+x right, +y down, +z forward); "
            "pixel centres at (i + 0.5, j + 0.5)",
            "layout": cfg.layout,
            "cfa": cfg.cfa,
            "color_matrix": COLOR_MATRIX_D65.tolist(),
            "as_shot_neutral": neutral.tolist(),
            "raw_to_rgb": to_rgb.tolist(),
            "noise_profile": [shot, read],
            "ground_truth": "linear/*.exr: clean camera RGB at each view's normalised raw scale, through "
            f"the optics (Gaussian PSF, σ = {cfg.optics_blur} px), before noise and before the fast-shutter "
            "miscalibration (E[raw] = mosaic(gt · miscalibration))",
            "views": records,
        }
        write_json_atomic(w.path("cameras"), cameras_json)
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
            "true_poses",
            opts.true_poses,
            "poses_bounds.npy holds the true cameras (--true-poses)"
            if opts.true_poses
            else "no shipped poses: `rawtool poses` runs COLMAP",
        )
        w.figures.update(
            {
                "views": cfg.views,
                "width": cfg.width,
                "height": cfg.height,
                "depth_min": float(all_depth.min()),
                "depth_max": float(all_depth.max()),
                "mean_snr": float(np.mean(snr)),
                "saturated_pixels": saturated,
            }
        )
        manifest = w.commit()
    ship_true_poses(scene, records if opts.true_poses else None)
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
