"""`rawtool ingest`: DNG + EXIF → normalised float32 Bayer data, saturation masks, metadata.

Streams one frame at a time into memory-mappable `.npy` arrays (N×H×W for CFA data, N×H×W×3
for linear DNGs), so 100 frames of 12 MP need the memory of one. Records per frame the
levels, CFA pattern, colour transforms and exposure, and for the scene the decisions later
stages follow: whether exposure scaling is needed (more than one shutter speed), whether a
Bayer mask applies (CFA data), any binning, and the noise model later stages use: the DNG
NoiseProfile, or, without one, shot and read noise estimated from the data
(`rawtool.raw.noise.estimate_noise`, recorded per frame and for the scene in frames.json).
An interrupted ingest (Ctrl-C, a kill) keeps its temp folder; rerun on the same files and
options, it continues after the last frame it wrote.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from rawtool.declare import Options, Record, Stage, option
from rawtool.errors import RawtoolError
from rawtool.io.arrays import NpyStackWriter
from rawtool.io.dng import read_metadata, read_pixels
from rawtool.progress import progress as progress_bar
from rawtool.raw.cfa import bin_bayer, cfa_name
from rawtool.raw.colour import camera_to_rgb_matrix, raw_to_rgb_matrix
from rawtool.raw.levels import normalise, saturated
from rawtool.raw.noise import combine_estimates, estimate_noise
from rawtool.scene import Scene, StageWriter, one_per_view, raw_inputs, write_json_atomic

SHUTTER_TOLERANCE = 0.01  # shutter times within 1 % are one speed
NOISE_TAG, NOISE_ESTIMATED, NOISE_NONE = "NoiseProfile tag", "estimated from the data", "none"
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


def tag_pair(profile, factor: int) -> list[float] | None:
    """The (shot, read) pair of a DNG NoiseProfile (one pair, or one per colour plane: their
    mean), divided by F² for binning by F (the mean of F² pixels has 1/F² of the variance)."""
    if not profile or len(profile) < 2:
        return None
    pairs = np.asarray(profile[: len(profile) // 2 * 2], dtype=np.float64).reshape(-1, 2)
    shot, read = pairs.mean(axis=0) / float(factor) ** 2
    return [float(shot), float(read)]


def scene_noise(frames: list, factor: int) -> dict:
    """The scene's noise model: the NoiseProfile tag when every frame has one (the median over
    frames), else the estimate from the data (`rawtool.raw.noise.combine_estimates`: one fit
    through every frame's bins), else none. Returns {model, noise_profile, tag, untagged
    (frames without one), estimate}."""
    tags = [tag_pair(fr["metadata"].get("noise_profile"), factor) for fr in frames]
    tag = [float(np.median([t[k] for t in tags])) for k in (0, 1)] if all(tags) else None
    estimates = [fr["noise_estimate"] for fr in frames if fr.get("noise_estimate")]
    estimate = combine_estimates(estimates) if estimates else {"channels": {}, "all": None, "frames": 0}
    if tag is not None:
        model, pair = NOISE_TAG, tag
    elif estimate["all"] is not None:
        model, pair = NOISE_ESTIMATED, estimate["all"]
    else:
        model, pair = NOISE_NONE, None
    untagged = sum(t is None for t in tags)
    return {"model": model, "noise_profile": pair, "tag": tag, "untagged": untagged, "estimate": estimate}


def noise_reason(noise: dict, n_frames: int, factor: int) -> str:
    """The `noise_model` decision's why: the source, its (shot, read), and the estimate."""
    estimate, tag = noise["estimate"], noise["tag"]

    def pair(p) -> str:
        return f"shot {p[0]:.3g}, read {p[1]:.3g}"

    fitted = (
        f"fitted to the data (variance = shot·x + read, one line through the bins of {estimate['frames']} of "
        f"{n_frames} frames): {pair(estimate['all'])}"
        if estimate["all"]
        else "nothing could be fitted to the data (a linear DNG, or no usable pixels)"
    )
    if noise["model"] == NOISE_TAG:
        binned = f" (÷{factor**2} for binning by {factor})" if factor > 1 else ""
        return f"every DNG has a NoiseProfile: {pair(tag)}{binned}; {fitted}"
    untagged = f"{noise['untagged']} of {n_frames} frames have no NoiseProfile tag"
    if noise["model"] == NOISE_ESTIMATED:
        return f"{untagged}: {fitted}"
    return f"{untagged} and {fitted}: later stages take the data as noise-free"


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

    bin2x2: bool = option(False, "Downsample 2× by Bayer-block binning (--downscale 2).", flags=("--bin",))
    downscale: int = option(
        1,
        "Downsample F× by Bayer-block binning: each pixel the mean of F×F same-colour pixels (noise ÷ F²).",
        min=1,
    )
    exposure_time: float | None = option(
        None, "Shutter time in seconds for frames whose EXIF has none.", min=0, min_open=True
    )

    def __post_init__(self):
        super().__post_init__()
        if self.bin2x2 and self.downscale not in (1, 2):
            raise RawtoolError(f"--bin is --downscale 2; it contradicts --downscale {self.downscale}: give one")

    def factor(self) -> int:
        """The binning factor: --downscale, or 2 for --bin."""
        return 2 if self.bin2x2 else self.downscale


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
    noise_profile: list | None  # [shot, read] of the data as ingested (variance = shot·x + read), or None
    noise_model: str  # where it comes from: NOISE_TAG, NOISE_ESTIMATED or NOISE_NONE


def run(scene: Scene, opts: IngestOptions | None = None, progress: bool = True) -> dict:
    """Read SCENE/raw/* (DNG, or CR2, NEF, ARW, CRW, RAF, … through LibRaw) into normalised Bayer
    data + metadata; returns the manifest."""
    opts = opts or IngestOptions()
    factor, exposure_time = opts.factor(), opts.exposure_time
    files = scene.raw_files()
    if not scene.raw_dir.is_dir():
        raise RawtoolError(
            f"{scene.raw_dir}: missing; put the raw files there (DNG, CR2, NEF, ARW, …), "
            f"or run `rawtool synth {scene.root}`"
        )
    if not files:
        raise RawtoolError(f"{scene.raw_dir}: no raw files (.dng, .cr2, .nef, .arw, .crw, .raf, …); put them there")
    one_per_view(files)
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
    if factor > 1 and linear:
        raise RawtoolError(f"{files[0]}: --bin / --downscale apply to CFA data; this is a linear DNG")
    h, w = metas[0].height, metas[0].width
    if factor > 1:
        h, w = h // (2 * factor) * 2, w // (2 * factor) * 2
    shape = (len(files), h, w, 3) if linear else (len(files), h, w)
    config = opts.config()
    inputs = raw_inputs(scene)
    run_key = json.dumps(
        {"config": config, "inputs": [[str(p), p.stat().st_size, p.stat().st_mtime_ns] for p in inputs]}
    )
    with StageWriter(scene, "ingest", config, resume_key=run_key, progress_files=(DONE,)) as wr:
        wr.record_inputs(inputs)
        done_path = wr.dir() / DONE
        frames = json.loads(done_path.read_text()) if wr.resumed and done_path.is_file() else []
        if frames:
            wr.decide("resumed", len(frames), f"frames 1-{len(frames)} kept from an interrupted run")
        todo = list(zip(files, metas, times))[len(frames) :]
        frame_bytes = int(np.prod(shape[1:])) * (np.dtype(np.float32).itemsize + np.dtype(bool).itemsize)
        wr.require_space(len(todo) * frame_bytes, f"the arrays of {len(todo)} frame(s)")
        noise_s = 0.0
        with (
            NpyStackWriter(wr.path("bayer"), shape, np.float32, resume=bool(frames)) as bayer,
            NpyStackWriter(wr.path("saturated"), shape, bool, resume=bool(frames)) as sat,
        ):
            for i, (f, m, t) in enumerate(progress_bar(todo, "ingest", "frame", progress), start=len(frames)):
                z, s = normalised_frame(f, m, factor)
                bayer.write(i, z)
                sat.write(i, s)
                t_noise = time.perf_counter()
                estimate = None if linear else estimate_noise(z, m.cfa_pattern, s)
                noise_s += time.perf_counter() - t_noise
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
                        "noise_estimate": estimate,
                        "metadata": m.to_json(),
                    }
                )
                write_json_atomic(done_path, frames)  # frame i is on disk: an interrupted run resumes after it
        done_path.unlink()
        for m in metas:  # once every frame has been read: a file that fails says so in its one line alone
            for warning in m.warnings:
                wr.warn(warning)
        noise = scene_noise(frames, factor)
        write_json_atomic(wr.path("frames"), {"frames": frames, "noise": noise})
        wr.decide("noise_model", noise["model"], noise_reason(noise, len(frames), factor))
        wr.timings["noise_estimate_s"] = round(noise_s, 3)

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
        wr.decide("binning", factor, binning_reason(factor))
        sources = sorted({m.color_matrix_source for m in metas})
        wr.decide("color_matrix", sources, "the D65 colour matrix of each frame (eq. 20)")
        wr.decide(
            "metadata_sources",
            sorted({f"{key}: {where}" for m in metas for key, where in (m.sources or {"tags": m.tag_source}).items()}),
            "where the frames' values came from (DNG tags by tifffile or an exiftool sidecar; other raw formats: "
            "LibRaw's decoder and tables, EXIF values from a sidecar where one is given)",
        )
        wr.figures.update(
            {
                "frames": len(files),
                "width": w,
                "height": h,
                "cfa": None if linear else cfa_name(metas[0].cfa_pattern),
                "shutter_speeds": distinct,
                "saturated_fraction": float(np.mean([fr["saturated_fraction"] for fr in frames])),
                "below_zero_fraction": float(np.mean([fr["below_zero_fraction"] for fr in frames])),
                "noise_profile": noise["noise_profile"],
                "noise_estimate": {  # [shot, read] per channel and pooled, 4 significant digits
                    c: None if p is None else [float(f"{v:.4g}") for v in p]
                    for c, p in {**noise["estimate"]["channels"], "all": noise["estimate"]["all"]}.items()
                },
            }
        )
        return wr.commit(
            IngestOutput(len(files), w, h, linear, len(distinct) > 1, distinct, noise["noise_profile"], noise["model"])
        )


def normalised_frame(path, meta, factor: int):
    """(eq. 22 normalised float32 frame, saturation mask) of one raw file, binned by `factor`."""
    dn = read_pixels(path, meta)
    z, s = normalise(dn, meta.black_level, meta.white_level), saturated(dn, meta.white_level)
    return bin_bayer(z, factor, s) if factor > 1 else (z, s)


def binning_reason(factor: int) -> str:
    if factor == 1:
        return "full resolution"
    return (
        f"{factor}× Bayer-block binning: each pixel the mean of {factor}×{factor} same-colour pixels, the pattern "
        f"kept, noise variance ÷ {factor**2}; later stages scale the intrinsics to the binned size"
    )


STAGE = Stage(
    "ingest", "DNG + EXIF → normalised Bayer data + metadata", IngestOptions, run, inputs=raw_inputs, reads=("synth",)
)
