"""`rawtool render`: a trained model's views as HDR EXR, depth, opacity, PNG, and MP4 for paths.

Frame sets: `test` (the held-out views of the training run), `train` (its training views),
`views` (views named with --view), and camera paths: `spiral` (LLFF's, forward-facing
scenes), `ellipse` (mip-NeRF 360's, 360° scenes), `auto` (the one the scene's layout calls
for). Every frame is rendered at the reference exposure (the longest shutter, ratio 1), in
chunks of rays (memory bounded at any size), and written as
  camera/NAME.exr   camera RGB as trained (attribute `raw_to_rgb`: `rawtool tonemap` applies it)
  linear/NAME.exr   colour-corrected linear sRGB (§4.3 step 6)
  depth/NAME.exr    depth in the ray space's units (NDC: reference z-depth; 360°: ray distance)
  opacity/NAME.exr  accumulated opacity
  png/NAME.png      tonemapped (§4.3 steps 7-9) with one exposure for all frames: by default a
                    training view's 97th percentile scaled to the reference exposure
and, for paths, SET.mp4 when an ffmpeg is available (else the PNG sequence only; the
manifest says which). An LDR-baseline model renders display sRGB: PNG, depth and opacity only.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from rawtool.declare import Options, Stage, option
from rawtool.errors import RawtoolError
from rawtool.scene import Scene, StageWriter, allocated_bytes, manifests_input

VIEW_SETS = ("test", "train", "views")
PATH_SETS = ("spiral", "ellipse", "auto")


@dataclass
class PictureOptions(Options):
    """The options `render` and `defocus` share: output size, display exposure, frame rate, device."""

    size: tuple[int, int] | None = option(None, "Output size in pixels (default: the frames').", min=1, metavar="W H")
    downscale: float = option(
        1.0, "Output size = the frames' size / this factor (ignored with --size).", min=0, min_open=True
    )
    exposure: float | None = option(
        None,
        "Linear value mapped to white in the PNGs [default: 97th percentile of a training view].",
        min=0,
        min_open=True,
    )
    ev: float = option(0.0, "Exposure compensation of the PNGs in stops.")
    fps: float = option(24.0, "Frame rate of the MP4s.", min=0, min_open=True)
    device: str = option("cpu", "Torch device.", choices=("cpu", "cuda"))


@dataclass
class RenderOptions(PictureOptions):
    """Options of `rawtool render` (after the shared picture options)."""

    paths: tuple[str, ...] | None = option(
        None,
        "Frame set, repeatable: held-out views, training views, --view views, or a camera path (auto: spiral "
        "for forward-facing scenes, ellipse for 360°) [default: test and auto; views when --view names some].",
        choices=VIEW_SETS + PATH_SETS,
        flags=("--path",),
    )
    views: tuple[str, ...] = option((), "Render this posed view (repeatable).", flags=("--view",))
    frames: int = option(60, "Frames of each camera path.", min=1)
    half: bool = option(False, "Half-float EXRs (lossless zip either way) instead of float.")
    chunk: int = option(8192, "Rays per chunk (bounds the memory).", min=1)

    def frame_paths(self) -> tuple[str, ...]:
        """The frame sets asked for: `paths`, else the named views, else test and auto."""
        if self.paths:
            return tuple(self.paths) + (("views",) if self.views and "views" not in self.paths else ())
        return ("views",) if self.views else ("test", "auto")


def output_size(width: int, height: int, size, downscale: float) -> tuple[int, int]:
    """(width, height) of the renders: `size` as given, else the frames' size / `downscale`."""
    if size is not None:
        w, h = int(size[0]), int(size[1])
    else:
        if downscale <= 0:
            raise RawtoolError(f"--downscale {downscale}: must be positive")
        w, h = int(round(width / downscale)), int(round(height / downscale))
    if w < 1 or h < 1:
        raise RawtoolError(f"render size {w}×{h}: must be at least 1×1")
    return w, h


def path_cameras(views, kind: str, frames: int, width: int, height: int):
    """(set name, pinhole cameras) of a generated camera path at `width`×`height` (`views`:
    the scene's `PosedViews`)."""
    from nerf.rays import make_cameras
    from nerf.views import resize_cameras
    from rawtool.geometry import ellipse_path, spiral_path

    if kind == "auto":
        kind = "spiral" if views.layout == "forward" else "ellipse"
    c2w = views.cameras.c2w.double().numpy()
    poses = spiral_path(c2w, views.near, views.far, frames) if kind == "spiral" else ellipse_path(c2w, frames)
    intrinsics = np.tile(views.cameras.intrinsics[0].numpy(), (len(poses), 1))
    cams = make_cameras(poses, intrinsics, views.cameras.width, views.cameras.height)
    return kind, resize_cameras(cams, width, height)


def frame_sets(views, run, opts: RenderOptions, width: int, height: int) -> list:
    """[(set, cameras, frame names, is_path)] in the order asked (`views`: `PosedViews`, `run`:
    `TrainedRun`)."""
    import torch

    from nerf.rays import Cameras
    from nerf.views import resize_cameras

    sets = []
    for kind in dict.fromkeys(opts.frame_paths()):
        if kind in PATH_SETS:
            if opts.frames < 1:
                raise RawtoolError(f"--frames {opts.frames}: a path needs at least one frame")
            name, cams = path_cameras(views, kind, opts.frames, width, height)
            sets.append((name, cams, [f"frame_{k:03d}" for k in range(len(cams))], True))
            continue
        if kind == "views":
            idx = [views.index(n) for n in opts.views]
            if not idx:
                raise RawtoolError("--path views: name the views with --view NAME")
        elif kind in VIEW_SETS:
            idx = run.test if kind == "test" else run.train
            if not idx:
                raise RawtoolError(f"--path {kind}: the training run has no {kind} views")
        else:
            raise RawtoolError(f"--path {kind}: unknown; choose from {', '.join(VIEW_SETS + PATH_SETS)}")
        sel = torch.tensor(idx)
        cams = Cameras(
            views.cameras.c2w[sel],
            views.cameras.intrinsics[sel],
            views.cameras.distortion[sel],
            views.cameras.width,
            views.cameras.height,
        )
        sets.append((kind, resize_cameras(cams, width, height), [views.names[i] for i in idx], False))
    return sets


def exposure_reason(hdr: bool, fixed: bool, view: str) -> str:
    if not hdr:
        return "LDR baseline: the model renders display sRGB; no exposure to choose"
    return "fixed by --exposure" if fixed else f"97th percentile of training view {view} at the reference exposure"


def outputs_reason(hdr: bool) -> str:
    if hdr:
        return "camera-RGB and linear-sRGB EXRs, depth, opacity, PNG"
    return "LDR baseline renders display sRGB: PNG, depth and opacity only (no HDR EXR)"


def video_reason(has_frames: bool, encoder: str | None, nothing: str = "no camera path asked for") -> str:
    """`encoder`: where the ffmpeg comes from, None without one; `nothing`: the reason when no
    sequence was asked for."""
    if not has_frames:
        return nothing
    if encoder:
        return f"MP4 (H.264) through ffmpeg from {encoder}"
    return "no ffmpeg found (pip install imageio-ffmpeg, or ffmpeg on PATH): PNG sequence only"


def run(scene: Scene, opts: RenderOptions | None = None, progress: bool = True) -> dict:
    """Render the trained model of SCENE: EXR (camera and linear RGB), depth, opacity, PNG, MP4."""
    import torch

    from nerf.views import render_image
    from rawtool.io.images import read_frame, video_encoder, write_exr, write_mp4, write_png
    from rawtool.progress import progress as progress_bar
    from rawtool.raw.tonemap import tonemap
    from rawtool.stages.views import check_device, load_trained

    opts = opts or RenderOptions()
    check_device(opts.device)
    views, trained = load_trained(scene)
    opts = replace(opts, paths=opts.frame_paths())
    width, height = output_size(views.cameras.width, views.cameras.height, opts.size, opts.downscale)
    sets = frame_sets(views, trained, opts, width, height)
    model = trained.load_model(opts.device)
    model.eval()
    hdr = trained.mode == "raw"
    white = None
    if hdr:
        white = opts.exposure if opts.exposure is not None else views.display_white(trained.train[0])
    raw_to_rgb = views.raw_to_rgb
    encoder = video_encoder()
    total, done = sum(len(names) for _, _, names, _ in sets), 0
    with StageWriter(scene, "render", opts.config()) as wr:
        wr.record_inputs(STAGE.inputs(scene))
        rays, seconds, written = 0, 0.0, {}
        for set_name, cams, names, is_path in sets:
            pngs = []  # paths: the MP4 reads the frames back from disk, one at a time
            for k, name in enumerate(progress_bar(names, f"render {set_name}", "frame", progress)):
                t0 = time.perf_counter()
                out = render_image(model, cams, k, chunk=opts.chunk)
                seconds += time.perf_counter() - t0
                rays += width * height
                attrs = {
                    "frame": name,
                    "set": set_name,
                    "c2w": cams.c2w[k].tolist(),
                    "intrinsics": cams.intrinsics[k].tolist(),
                    "exposure": "reference (ratio 1)",
                }
                path = lambda kind: wr.path(kind, set=set_name, frame=name)  # noqa: E731
                if hdr:
                    rgb = out["rgb"]
                    linear = rgb @ raw_to_rgb.T
                    write_exr(
                        path("camera"),
                        rgb,
                        opts.half,
                        {**attrs, "space": "camera_raw", "raw_to_rgb": raw_to_rgb.tolist()},
                    )
                    write_exr(path("linear"), linear, opts.half, {**attrs, "space": "linear_srgb"})
                    png, _ = tonemap(torch.from_numpy(linear), exposure=white, ev=opts.ev, bits=8)
                else:
                    png = np.round(np.clip(out["rgb"], 0, 1) * 255).astype(np.uint8)
                write_exr(path("depth"), out["depth"], opts.half, {**attrs, "space": model.space.to_dict()["kind"]})
                write_exr(path("opacity"), out["opacity"], opts.half, attrs)
                write_png(path("png"), png)
                pngs.append(path("png"))
                done += 1
                if done == 1 and total > 1:  # one frame on disk: the others' size is known
                    wr.require_space(allocated_bytes([wr.dir()]) * (total - 1), f"{total - 1} more frames")
            written[set_name] = len(names)
            if is_path and encoder is not None:
                write_mp4(wr.path("video", set=set_name), map(read_frame, pngs), opts.fps, encoder[1])
        wr.decide(
            "exposure",
            white if hdr else None,
            exposure_reason(hdr, opts.exposure is not None, views.names[trained.train[0]]),
        )
        wr.decide("outputs", "hdr" if hdr else "ldr", outputs_reason(hdr))
        has_path = any(p for *_, p in sets)
        wr.decide(
            "video",
            encoder[0] if encoder and has_path else None,
            video_reason(has_path, encoder[0] if encoder else None),
        )
        wr.timings["render_s"] = round(seconds, 3)
        wr.figures.update(
            {
                "frames": written,
                "width": width,
                "height": height,
                "rays_per_s": round(rays / max(seconds, 1e-9)),
                "exposure_white": white,
            }
        )
        return wr.commit()


STAGE = Stage(
    "render",
    "HDR renders (EXR), depth, opacity, tonemapped PNG, MP4 of camera paths",
    RenderOptions,
    run,
    inputs=manifests_input("train"),
    upstream=("train",),
)
