"""`rawtool tonemap`: the supplement's postprocessing (§4.3 steps 1-9) and HDR curves.

Inputs: a DNG file, a linear EXR (a render or a ground-truth view; camera-RGB EXRs carry
their `raw_to_rgb` matrix as an attribute), or an ingested scene (all or named frames).
Outputs: PNG (8 or 16 bit) and optionally the colour-corrected linear image of step 6 as EXR.

Images are numpy arrays throughout: with the C kernels, a DNG → PNG tonemap never imports
torch (the HDR curves and the fallback without a C compiler do).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rawtool.declare import Options, Stage, option, summarise
from rawtool.errors import RawtoolError
from rawtool.io.dng import read_metadata, read_pixels
from rawtool.io.images import read_exr, write_exr, write_png
from rawtool.raw import kernels
from rawtool.raw.colour import raw_to_rgb_matrix
from rawtool.raw.tonemap import linear_rgb_array, tonemap
from rawtool.scene import Scene, StageWriter, manifests_input


@dataclass
class TonemapOptions(Options):
    """Options of `rawtool tonemap`: the display options shared by every input kind, then where
    the outputs go."""

    curve: str = option(
        "srgb",
        "srgb: §4.3 steps 7-9; reinhard / log: HDR curves on the step-6 output.",
        choices=("srgb", "reinhard", "log"),
    )
    percentile: float = option(
        97.0, "Exposure: this percentile of the linear image maps to white (eq. 25).", min=0, max=100, min_open=True
    )
    exposure: float | None = option(
        None, "Exposure: this linear value maps to white (overrides --percentile).", min=0, min_open=True
    )
    ev: float = option(0.0, "Exposure compensation in stops.")
    white: float | None = option(
        None, "HDR curves: the exposure-normalised value mapped to white (default max).", min=0, min_open=True
    )
    bits: int = option(8, "PNG bit depth.", choices=(8, 16))
    output: Path | None = option(None, "Output PNG (for a DNG or EXR SOURCE).", flags=("-o", "--output"))
    frames: tuple[str, ...] | None = option(
        None, "Comma-separated frame names (for a scene SOURCE; default all).", parse=lambda v: _frame_names(v)
    )
    linear_out: str | None = option(
        None,
        "Also write the colour-corrected linear image (step 6) as EXR: a file "
        "path for a file SOURCE; any value for a scene (EXRs beside the PNGs).",
    )


def linear_from_file(path: Path) -> tuple[np.ndarray, str]:
    """Colour-corrected linear sRGB (step 6) of a DNG or EXR file, and what it was."""
    suffix = path.suffix.lower()
    if not path.is_file():
        raise RawtoolError(f"{path}: no such file")
    if suffix == ".exr":
        pixels, attrs = read_exr(path)
        if pixels.ndim != 3 or pixels.shape[2] < 3:
            raise RawtoolError(
                f"{path}: expected an RGB EXR, got {pixels.shape[-1] if pixels.ndim == 3 else 1} channel(s)"
            )
        rgb = np.ascontiguousarray(pixels[..., :3])
        if attrs.get("space") == "camera_raw":
            return linear_rgb_array(
                rgb, None, np.asarray(attrs["raw_to_rgb"])
            ), "camera-RGB EXR (raw_to_rgb attribute applied)"
        return rgb, "linear sRGB EXR"
    sidecar = path.with_suffix(".json")
    meta = read_metadata(path, sidecar if sidecar.is_file() else None)
    dn = read_pixels(path, meta)
    matrix = raw_to_rgb_matrix(meta.color_matrix, meta.as_shot_neutral)
    return linear_rgb_array(
        dn, meta.cfa_pattern, matrix, (meta.black_level, meta.white_level)
    ), f"{path.suffix[1:].upper()} ({meta.camera})"


def render_outputs(rgb: np.ndarray, opts: TonemapOptions, png: Path, exr: Path | None) -> float:
    """Tonemap `rgb` into `png` (and the linear image into `exr`); returns the exposure used."""
    try:
        pixels, white = tonemap(rgb, opts.curve, opts.percentile, opts.exposure, opts.ev, opts.white, opts.bits)
    except ValueError as e:
        raise RawtoolError(f"{png}: {e}; pass --exposure VALUE") from None
    write_png(png, pixels)
    if exr is not None:
        write_exr(exr, np.ascontiguousarray(rgb))
    return white


def run_file(path: Path, output: Path, opts: TonemapOptions, linear_out: Path | None = None) -> dict:
    """Tonemap one DNG or EXR file to `output` (no scene directory needed)."""
    rgb, kind = linear_from_file(Path(path))
    white = render_outputs(rgb, opts, Path(output), linear_out)
    return {
        "input": str(path),
        "kind": kind,
        "output": str(output),
        "exposure": white,
        "linear_out": str(linear_out) if linear_out else None,
    }


def exposure_reason(fixed: bool, percentile: float) -> str:
    return "fixed by --exposure" if fixed else f"each frame's {percentile:g}th percentile (eq. 25)"


def run_scene(
    scene: Scene, opts: TonemapOptions, frames: list[str] | None = None, linear_out: bool = False, progress: bool = True
) -> dict:
    """Tonemap ingested frames (all, or those named) into `SCENE/tonemap/`."""
    from rawtool.progress import progress as progress_bar  # tqdm: not needed for one file

    bayer, _, records, _ = scene.load_ingest()
    by_name = {r["name"]: r for r in records}
    names = frames or list(by_name)
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise RawtoolError(
            f"{scene.artifact('ingest', 'frames')}: no frame named {unknown[0]!r}; "
            f"frames are {', '.join(list(by_name)[:5])}…"
        )
    config = {**opts.config(), "frames": names, "linear_out": linear_out}
    with StageWriter(scene, "tonemap", config) as w:
        w.record_inputs(STAGE.inputs(scene))
        w.decide(
            "kernels",
            kernels.describe(),
            "what ran the per-pixel passes (demosaic, percentile, sRGB): C kernels, or torch where no C compiler works",
        )
        exposures = {}
        for name in progress_bar(names, "tonemap", "frame", progress):
            r = by_name[name]
            pattern = r["metadata"]["cfa_pattern"]
            rgb = linear_rgb_array(np.array(bayer[r["index"]]), pattern, np.asarray(r["raw_to_rgb"]))
            exr = w.path("exr", view=name) if linear_out else None
            exposures[name] = render_outputs(rgb, opts, w.path("png", view=name), exr)
        fixed = opts.exposure is not None
        w.decide(
            "exposure", opts.exposure if fixed else f"p{opts.percentile:g}", exposure_reason(fixed, opts.percentile)
        )
        w.figures.update(
            {"frames": len(names), "curve": opts.curve, "median_exposure": float(np.median(list(exposures.values())))}
        )
        return w.commit()


def _frame_names(values) -> tuple[str, ...] | None:
    """`--frames a,b --frames c` → ('a', 'b', 'c'); None when not given."""
    names = [n.strip() for v in values or () for n in v.split(",") if n.strip()]
    return tuple(names) or None


def run(source: Path, opts: TonemapOptions, progress: bool = True) -> dict:
    """Postprocess a DNG file, a linear EXR, or an ingested SCENE to PNG."""
    source = Path(source)
    if source.is_dir():
        return run_scene(
            Scene(source),
            opts,
            list(opts.frames) if opts.frames else None,
            linear_out=bool(opts.linear_out),
            progress=progress,
        )
    if opts.output is None:
        raise RawtoolError(f"{source}: a file needs an output; pass -o OUT.png")
    return run_file(source, opts.output, opts, Path(opts.linear_out) if opts.linear_out else None)


def describe(result: dict) -> None:
    """A file's one line, or a scene's stage summary."""
    if "stage" in result:
        summarise(result)
    else:
        print(f"{result['output']}: {result['kind']}, white at {result['exposure']:.4g}")


STAGE = Stage(
    "tonemap",
    "postprocessed sRGB previews (supplement §4.3)",
    TonemapOptions,
    run,
    inputs=manifests_input("ingest"),
    upstream=("ingest",),
    argument="source",
    describe=describe,
    writes=lambda source, opts: ("tonemap",) if Path(source).is_dir() else (),
)
