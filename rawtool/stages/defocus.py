"""`rawtool defocus`: synthetic defocus from a multiplane image of the trained model (§7).

The MPI is baked at the reference pose (the average pose of the posed views: the NDC
reference camera of forward-facing training), with `planes` fronto-parallel planes linear in
disparity between the scene's near and far bounds, colour in linear HDR camera RGB at the
reference exposure (`nerf.mpi.bake_model_mpi`). It is cached as `defocus/mpi.npz` with a key
of the checkpoint's content hash and the baking options, and reused while both are unchanged.

Then Algorithm 1 (`nerf.mpi.defocus`): focus at a plane (`focus_plane`, fractional allowed), a
depth (`focus_depth`, scene units) or, by default, the median depth of the image centre;
`aperture` Δr is the blur radius in pixels per plane of distance from the focus plane;
`shift` Δd the lateral shift in pixels per plane index. `focus_pull` N > 0 adds a sequence
with the focus swept from the farthest plane to the nearest. Outputs: `defocus.exr` (camera
RGB, `raw_to_rgb` attribute), `defocus.png`, `all_in_focus.png` (no blur, no shift) and, for a
pull, `focus_pull/exr|png/frame_NNN.*` and `focus_pull.mp4` when an ffmpeg is available.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass

import numpy as np

from rawtool.declare import Stage, option
from rawtool.errors import RawtoolError
from rawtool.scene import Scene, StageWriter, manifests_input, sha256_file
from rawtool.stages.render import PictureOptions, exposure_reason, output_size, video_reason

# The share of the image (per side) around its centre whose median depth is the default focus.
CENTRE_WINDOW = 0.2


@dataclass
class DefocusOptions(PictureOptions):
    """Options of `rawtool defocus` (after the shared picture options)."""

    planes: int = option(32, "MPI planes, linear in disparity between the bounds.", min=2)
    samples_per_plane: int = option(4, "Density samples per plane's slab when baking the MPI.", min=1)
    focus_plane: float | None = option(None, "Focus on this plane index (0 = farthest; fractional allowed).", min=0)
    focus_depth: float | None = option(
        None, "Focus at this depth (scene units) [default: median depth of the image centre].", min=0, min_open=True
    )
    aperture: float = option(
        0.5, "Δr: blur radius in pixels per plane of distance from the focus plane (0: all in focus).", min=0
    )
    shift: tuple[float, float] = option(
        (0.0, 0.0), "Δd: lateral camera shift in pixels per plane index.", metavar="DX DY"
    )
    focus_pull: int = option(0, "Also render this many frames with the focus swept from far to near (+ MP4).", min=0)
    chunk: int = option(4096, "Rays per chunk when baking (bounds the memory).", min=1)

    def __post_init__(self):
        super().__post_init__()
        if self.focus_plane is not None and self.focus_depth is not None:
            raise RawtoolError("--focus-plane and --focus-depth: give one of them")


def default_focus(alpha) -> float:
    """The median over the image's central window of each pixel's expected plane index (alpha:
    planes × H × W tensor)."""
    import torch

    from nerf.mpi import plane_weights

    n, h, w = alpha.shape
    weights = plane_weights(alpha)
    index = (weights * torch.arange(n, dtype=torch.float32)[:, None, None]).sum(0) / weights.sum(0).clamp_min(1e-6)
    dy, dx = max(1, int(h * CENTRE_WINDOW / 2)), max(1, int(w * CENTRE_WINDOW / 2))
    return float(index[h // 2 - dy : h // 2 + dy, w // 2 - dx : w // 2 + dx].median())


def bake_reason(cached: bool) -> str:
    """Why the MPI is baked anew (`cached`: a cached MPI exists, with another key)."""
    return "the checkpoint or the baking options changed since the cached MPI" if cached else "no cached MPI"


def load_cached_mpi(path, key: str):
    """(colour, alpha) of a cached MPI whose key is `key`, else None."""
    import torch

    if not path.is_file():
        return None
    try:
        with np.load(path) as f:
            if str(f["key"]) != key:
                return None
            return torch.from_numpy(f["colour"]), torch.from_numpy(f["alpha"])
    except (OSError, ValueError, KeyError):
        return None


def run(scene: Scene, opts: DefocusOptions | None = None, progress: bool = True) -> dict:
    """Synthetic defocus of SCENE (supplement §7): bake a multiplane image once, then Algorithm 1."""
    import torch

    from nerf.mpi import bake_model_mpi, defocus, focus_index, plane_depths
    from nerf.poses import average_pose
    from nerf.rays import make_cameras
    from nerf.views import resize_cameras
    from rawtool.io.images import video_encoder, write_exr, write_mp4, write_png
    from rawtool.progress import progress as progress_bar
    from rawtool.raw.tonemap import tonemap
    from rawtool.stages.views import check_device, load_trained

    opts = opts or DefocusOptions()
    check_device(opts.device)
    views, trained = load_trained(scene)
    if trained.mode != "raw":
        raise RawtoolError(
            f"{scene.stage_dir('train')}: an LDR-baseline model has no HDR colour to defocus; "
            f"train RawNeRF (`rawtool train {scene.root}`)"
        )
    width, height = output_size(views.cameras.width, views.cameras.height, opts.size, opts.downscale)
    reference = average_pose(views.cameras.c2w)
    cams = resize_cameras(
        make_cameras(reference[None], views.cameras.intrinsics[:1], views.cameras.width, views.cameras.height),
        width,
        height,
    )
    near, far = views.near, views.far
    key = json.dumps(
        {
            "checkpoint": sha256_file(trained.checkpoint),
            "planes": opts.planes,
            "samples_per_plane": opts.samples_per_plane,
            "size": [width, height],
            "near": near,
            "far": far,
            "pose": reference.tolist(),
        },
        sort_keys=True,
    )
    white = opts.exposure if opts.exposure is not None else views.display_white(trained.train[0])
    raw_to_rgb = views.raw_to_rgb
    with StageWriter(scene, "defocus", opts.config()) as wr:
        wr.record_inputs(STAGE.inputs(scene))
        cached_path = scene.artifact("defocus", "mpi")
        cached = load_cached_mpi(cached_path, key)
        t0 = time.perf_counter()
        if cached is not None:
            colour, alpha = cached
            try:
                os.link(cached_path, wr.path("mpi"))
            except OSError:
                shutil.copy2(cached_path, wr.path("mpi"))
            wr.decide("mpi", "reused", "the cached MPI's checkpoint and baking options are unchanged")
        else:
            model = trained.load_model(opts.device).eval()
            colour, alpha = bake_model_mpi(model, cams, 0, near, far, opts.planes, opts.samples_per_plane, opts.chunk)
            np.savez(
                wr.path("mpi"),
                colour=colour.numpy(),
                alpha=alpha.numpy(),
                key=np.array(key),
                depths=plane_depths(near, far, opts.planes).numpy(),
            )
            wr.decide("mpi", "baked", bake_reason(cached_path.is_file()))
            wr.timings["bake_s"] = round(time.perf_counter() - t0, 3)
        n = opts.planes
        if opts.focus_plane is not None:
            i_focus, why = float(opts.focus_plane), "--focus-plane"
        elif opts.focus_depth is not None:
            i_focus, why = focus_index(opts.focus_depth, near, far, n), f"--focus-depth {opts.focus_depth:g}"
        else:
            i_focus, why = default_focus(alpha), "median depth of the image centre"
        if not -0.5 <= i_focus <= n - 0.5:
            raise RawtoolError(
                f"focus plane {i_focus:.2f} lies outside the MPI's planes 0…{n - 1} (bounds {near:.3g}…{far:.3g})"
            )
        focus_z = float(1.0 / (1.0 / far + i_focus / (n - 1) * (1.0 / near - 1.0 / far)))
        wr.decide("focus", {"plane": round(i_focus, 3), "depth": focus_z}, why)

        def save(image: torch.Tensor, exr, png) -> np.ndarray:
            rgb = image.numpy()
            if exr is not None:
                write_exr(
                    exr,
                    rgb,
                    attributes={
                        "space": "camera_raw",
                        "raw_to_rgb": raw_to_rgb.tolist(),
                        "focus_plane": i_focus,
                        "aperture": opts.aperture,
                    },
                )
            display, _ = tonemap(torch.from_numpy(rgb @ raw_to_rgb.T), exposure=white, ev=opts.ev, bits=8)
            write_png(png, display)
            return display

        t1 = time.perf_counter()
        save(defocus(colour, alpha, i_focus, opts.aperture, opts.shift), wr.path("exr"), wr.path("png"))
        save(defocus(colour, alpha, i_focus, 0.0), None, wr.path("sharp"))
        frames = []
        if opts.focus_pull > 0:
            for k in progress_bar(range(opts.focus_pull), "focus pull", "frame", progress):
                i = (n - 1) * k / max(opts.focus_pull - 1, 1)
                name = f"frame_{k:03d}"
                frames.append(
                    save(
                        defocus(colour, alpha, i, opts.aperture, opts.shift),
                        wr.path("pull_exr", frame=name),
                        wr.path("pull_png", frame=name),
                    )
                )
        wr.timings["defocus_s"] = round(time.perf_counter() - t1, 3)
        encoder = video_encoder()
        if frames and encoder is not None:
            write_mp4(wr.path("video"), frames, opts.fps, encoder[1])
        wr.decide(
            "video",
            encoder[0] if frames and encoder else None,
            video_reason(bool(frames), encoder[0] if encoder else None, "no focus pull asked for"),
        )
        wr.decide("exposure", white, exposure_reason(True, opts.exposure is not None, views.names[trained.train[0]]))
        wr.figures.update(
            {
                "planes": n,
                "width": width,
                "height": height,
                "focus_plane": round(i_focus, 3),
                "focus_depth": focus_z,
                "aperture": opts.aperture,
                "max_blur_radius": opts.aperture * max(i_focus, n - 1 - i_focus),
                "pull_frames": len(frames),
            }
        )
        return wr.commit()


STAGE = Stage(
    "defocus",
    "synthetic defocus from a multiplane image (supplement §7)",
    DefocusOptions,
    run,
    inputs=manifests_input("train"),
    upstream=("train",),
)
