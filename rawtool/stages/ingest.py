"""`rawtool ingest`: DNG + EXIF → normalised float32 Bayer data, saturation masks, metadata.

Streams one frame at a time into memory-mappable `.npy` arrays (N×H×W for CFA data, N×H×W×3
for linear DNGs), so 100 frames of 12 MP need the memory of one. Records per frame the
levels, CFA pattern, colour transforms and exposure, and for the scene the decisions later
stages follow: whether exposure scaling is needed (more than one shutter speed), whether a
Bayer mask applies (CFA data) and any binning. An interrupted ingest (Ctrl-C, a kill) keeps
its temp folder; rerun on the same files and options, it continues after the last frame it
wrote.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from rawtool.declare import Options, Record, Stage, option
from rawtool.errors import RawtoolError
from rawtool.io.arrays import NpyStackWriter
from rawtool.io.dng import read_metadata, read_pixels
from rawtool.progress import progress as progress_bar
from rawtool.raw.cfa import bin_bayer_2x2, cfa_name
from rawtool.raw.colour import camera_to_rgb_matrix, raw_to_rgb_matrix
from rawtool.raw.levels import normalise, saturated
from rawtool.scene import Scene, StageWriter, raw_inputs, write_json_atomic

SHUTTER_TOLERANCE = 0.01  # shutter times within 1 % are one speed
DONE = "frames.done.json"  # in the temp folder: the records of the frames already written


def shutter_groups(times: list[float]) -> list[float]:
    """Distinct shutter times (longest first), merging those within SHUTTER_TOLERANCE."""
    distinct: list[float] = []
    for t in sorted(times, reverse=True):
        if not distinct or abs(t - distinct[-1]) > SHUTTER_TOLERANCE * distinct[-1]:
            distinct.append(t)
    return distinct


def shutter_label(t: float) -> str:
    return f"1/{1 / t:.0f} s" if t < 1 else f"{t:g} s"


def _check_consistent(metas) -> None:
    first = metas[0]
    for m in metas[1:]:
        if (m.width, m.height) != (first.width, first.height):
            raise RawtoolError(
                f"{m.path}: size {m.width}×{m.height} differs from {first.path} "
                f"({first.width}×{first.height}); a scene needs one camera"
            )
        if m.linear != first.linear or (not m.linear and not np.array_equal(m.cfa_pattern, first.cfa_pattern)):
            raise RawtoolError(f"{m.path}: CFA layout differs from {first.path}; a scene needs one camera")


@dataclass
class IngestOptions(Options):
    """Options of `rawtool ingest`."""

    bin2x2: bool = option(False, "Downsample 2× by 2×2 Bayer-block binning.", flags=("--bin",))
    exposure_time: float | None = option(
        None, "Shutter time in seconds for frames whose EXIF has none.", min=0, min_open=True
    )


@dataclass
class IngestOutput(Record):
    """What `ingest` hands on to later stages."""

    stage: ClassVar[str] = "ingest"
    frames: int
    width: int
    height: int
    linear: bool  # a linear (demosaiced) DNG: no Bayer mask
    exposure_scaling: bool  # more than one shutter speed
    shutter_speeds: list


def run(scene: Scene, opts: IngestOptions | None = None, progress: bool = True) -> dict:
    """Read SCENE/raw/*.dng into normalised Bayer data + metadata; returns the manifest."""
    opts = opts or IngestOptions()
    bin2x2, exposure_time = opts.bin2x2, opts.exposure_time
    files = scene.raw_files()
    if not scene.raw_dir.is_dir():
        raise RawtoolError(f"{scene.raw_dir}: missing; put the DNG files there (or run `rawtool synth {scene.root}`)")
    if not files:
        raise RawtoolError(f"{scene.raw_dir}: no .dng files; put the DNG files there")
    metas = [read_metadata(f, scene.sidecar(f)) for f in files]
    _check_consistent(metas)
    times = []
    for m in metas:
        if m.exposure_time is None and exposure_time is None:
            raise RawtoolError(f"{m.path}: no ExposureTime recorded; pass --exposure-time SECONDS")
        times.append(exposure_time if m.exposure_time is None else m.exposure_time)
    distinct = shutter_groups(times)
    t_ref = distinct[0]
    linear = metas[0].linear
    if bin2x2 and linear:
        raise RawtoolError(f"{files[0]}: --bin applies to CFA data; this is a linear DNG")
    h, w = metas[0].height, metas[0].width
    if bin2x2:
        h, w = h // 4 * 2, w // 4 * 2
    shape = (len(files), h, w, 3) if linear else (len(files), h, w)
    config = opts.config()
    inputs = raw_inputs(scene)
    run_key = json.dumps(
        {"config": config, "inputs": [[str(p), p.stat().st_size, p.stat().st_mtime_ns] for p in inputs]}
    )
    with StageWriter(scene, "ingest", config, resume_key=run_key) as wr:
        wr.record_inputs(inputs)
        done_path = wr.dir() / DONE
        frames = json.loads(done_path.read_text()) if wr.resumed and done_path.is_file() else []
        if frames:
            wr.decide("resumed", len(frames), f"frames 1-{len(frames)} kept from an interrupted run")
        for m in metas:
            for warning in m.warnings:
                wr.warn(warning)
        todo = list(zip(files, metas, times))[len(frames) :]
        with (
            NpyStackWriter(wr.path("bayer"), shape, np.float32, resume=bool(frames)) as bayer,
            NpyStackWriter(wr.path("saturated"), shape, bool, resume=bool(frames)) as sat,
        ):
            for i, (f, m, t) in enumerate(progress_bar(todo, "ingest", "frame", progress), start=len(frames)):
                z, s = normalised_frame(f, m, bin2x2)
                bayer.write(i, z)
                sat.write(i, s)
                frames.append(
                    {
                        "index": i,
                        "name": f.stem,
                        "file": scene.rel(f),
                        "exposure_time": t,
                        "exposure_ratio": t / t_ref,
                        "shutter_index": min(range(len(distinct)), key=lambda g: abs(distinct[g] - t)),
                        "camera_to_rgb": camera_to_rgb_matrix(m.color_matrix).tolist(),
                        "raw_to_rgb": raw_to_rgb_matrix(m.color_matrix, m.as_shot_neutral).tolist(),
                        "saturated_fraction": float(s.mean()),
                        "below_zero_fraction": float((z < 0).mean()),
                        "mean": float(z.mean()),
                        "metadata": m.to_json(),
                    }
                )
                write_json_atomic(done_path, frames)  # frame i is on disk: an interrupted run resumes after it
        done_path.unlink()
        write_json_atomic(wr.path("frames"), {"frames": frames})

        if len(distinct) == 1:
            wr.decide(
                "exposure_scaling",
                False,
                f"all {len(files)} frames share one shutter speed ({shutter_label(t_ref)}): no exposure scaling needed",
            )
        else:
            wr.decide(
                "exposure_scaling",
                True,
                f"{len(distinct)} shutter speeds "
                f"({', '.join(map(shutter_label, distinct))}); reference {shutter_label(t_ref)} (the longest)",
            )
        if linear:
            wr.decide("bayer_mask", False, "linear DNG (already demosaiced): no Bayer mask, no demosaic")
        else:
            wr.decide("bayer_mask", True, f"CFA data, pattern {cfa_name(metas[0].cfa_pattern)}")
        wr.decide("binning", bin2x2, "2×2 Bayer-block binning (--bin)" if bin2x2 else "full resolution")
        sources = sorted({m.color_matrix_source for m in metas})
        wr.decide("color_matrix", sources, "the D65 colour matrix of each frame (eq. 20)")
        wr.figures.update(
            {
                "frames": len(files),
                "width": w,
                "height": h,
                "cfa": None if linear else cfa_name(metas[0].cfa_pattern),
                "shutter_speeds": distinct,
                "saturated_fraction": float(np.mean([fr["saturated_fraction"] for fr in frames])),
                "below_zero_fraction": float(np.mean([fr["below_zero_fraction"] for fr in frames])),
            }
        )
        return wr.commit(IngestOutput(len(files), w, h, linear, len(distinct) > 1, distinct))


STAGE = Stage("ingest", "DNG + EXIF → normalised Bayer data + metadata", IngestOptions, run, inputs=raw_inputs)


def normalised_frame(path, meta, bin2x2: bool):
    """(eq. 22 normalised float32 frame, saturation mask) of one raw file, binned if asked."""
    dn = read_pixels(path, meta)
    z, s = normalise(dn, meta.black_level, meta.white_level), saturated(dn, meta.white_level)
    return bin_bayer_2x2(z, s) if bin2x2 else (z, s)
