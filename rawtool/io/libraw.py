"""Camera raw files other than DNG (CR2, CR3, CRW, NEF, ARW, RAF, ORF, RW2, PEF, SRW) through
LibRaw (rawpy): the same `RawMetadata` and pixels as `rawtool.io.dng` gives for a DNG.

Where each value comes from (recorded per frame in `RawMetadata.sources`):
- pixels, size, CFA pattern, black and white levels: LibRaw (`raw_image_visible`,
  `raw_colors_visible`, `black_level_per_channel`, `white_level`);
- white balance: LibRaw's camera multipliers (`camera_whitebalance`, the shot's as-shot
  balance), AsShotNeutral = the green multiplier over each channel's; the daylight multipliers
  of LibRaw's tables (with a warning) when the file has none;
- colour matrix: LibRaw's `rgb_xyz_matrix`, XYZ → camera RGB for D65 (Adobe's ColorMatrix2 of
  the camera, from LibRaw's tables): the DNG ColorMatrix convention;
- ExposureTime and ISO: an `exiftool -json` sidecar where it has them (exact EXIF values), else
  LibRaw's `other.shutter_speed` and `other.iso_speed`; Make and Model from the sidecar only
  (rawpy does not expose LibRaw's);
- Orientation: LibRaw's `sizes.flip` (0, 3, 5, 6 → EXIF 1, 3, 8, 6), or the sidecar's.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rawpy

from rawtool.errors import RawtoolError
from rawtool.io.dng import RawMetadata, sidecar_tags
from rawtool.orientation import parse as parse_orientation

FLIP_TO_EXIF = {0: 1, 3: 3, 5: 8, 6: 6}
LIBRAW = "LibRaw"


def _open(path: str):
    try:
        return rawpy.imread(path)
    except FileNotFoundError:
        raise RawtoolError(f"{path}: no such file: check the path") from None
    except (rawpy.LibRawError, OSError) as error:
        raise RawtoolError(
            f"{path}: LibRaw cannot read it ({type(error).__name__}: {error}): the file is corrupt or a raw "
            "format this LibRaw does not know; convert it to DNG (Adobe DNG Converter)"
        ) from None


def read_metadata(path, sidecar=None) -> RawMetadata:
    """The `RawMetadata` of a non-DNG raw file (sources in the module docstring)."""
    path = str(path)
    tags = sidecar_tags(sidecar) if sidecar is not None else {}
    side = f"exiftool sidecar {sidecar}"
    warnings: list[str] = []
    with _open(path) as raw:
        try:
            raw.unpack()  # sizes and levels are final only once the raw data are read
        except rawpy.LibRawError as error:
            raise RawtoolError(f"{path}: LibRaw cannot decode the pixels ({error}): the file is corrupt") from None
        if raw.raw_type != rawpy.RawType.Flat or raw.raw_pattern is None or raw.raw_pattern.shape != (2, 2):
            shape = "none" if raw.raw_pattern is None else "×".join(map(str, raw.raw_pattern.shape))
            raise RawtoolError(
                f"{path}: unsupported sensor layout (LibRaw raw type {raw.raw_type.name}, CFA pattern {shape}; "
                "Fujifilm X-Trans is 6×6): only 2×2 Bayer patterns (RGGB, BGGR, GRBG, GBRG) work"
            )
        desc = raw.color_desc.decode()
        indices = np.asarray(raw.raw_colors_visible[:2, :2])
        if set(desc) - set("RGB") or len(desc) <= indices.max():
            raise RawtoolError(f"{path}: unsupported colour filters {desc!r}: only R, G, B Bayer patterns work")
        pattern = np.array([["RGB".index(desc[i]) for i in row] for row in indices], dtype=np.int64)
        if sorted(pattern.ravel().tolist()) != [0, 1, 1, 2]:
            raise RawtoolError(f"{path}: unsupported CFA pattern {pattern.tolist()}: only 2×2 Bayer patterns work")
        black = np.asarray(raw.black_level_per_channel, dtype=np.float64)[indices]
        white = float(raw.white_level)
        height, width = raw.raw_image_visible.shape
        multipliers = np.asarray(raw.camera_whitebalance, dtype=np.float64)
        wb_source = f"{LIBRAW} camera_whitebalance (as shot)"
        if not (multipliers[:3] > 0).all():
            multipliers = np.asarray(raw.daylight_whitebalance, dtype=np.float64)
            wb_source = f"{LIBRAW} daylight_whitebalance (the file has no as-shot balance)"
            warnings.append(f"{path}: no as-shot white balance: LibRaw's daylight multipliers used")
        if not (multipliers[:3] > 0).all():
            raise RawtoolError(
                f"{path}: no white balance (LibRaw has neither the shot's nor daylight multipliers): "
                "pass an exiftool -json sidecar with AsShotNeutral"
            )
        neutral = multipliers[1] / multipliers[:3]
        matrix = np.round(np.asarray(raw.rgb_xyz_matrix, dtype=np.float64)[:3, :3], 6)  # float32 in LibRaw
        shutter, iso = float(raw.other.shutter_speed or 0), float(raw.other.iso_speed or 0)
        flip = int(raw.sizes.flip)
    if "AsShotNeutral" in tags:
        neutral, wb_source = np.asarray(tags["AsShotNeutral"], dtype=np.float64), side
    if not np.abs(matrix).sum() > 0:
        raise RawtoolError(
            f"{path}: LibRaw has no colour matrix for this camera: convert the file to DNG (Adobe DNG Converter)"
        )
    sources = {"pixels": LIBRAW, "levels": LIBRAW, "white_balance": wb_source}
    sources["color_matrix"] = f"{LIBRAW} rgb_xyz_matrix (the camera's D65 XYZ→camera matrix, from its tables)"
    exposure_time, sources["exposure_time"] = _value(tags, "ExposureTime", shutter, side, "other.shutter_speed")
    iso, sources["iso"] = _value(tags, "ISOSpeedRatings", iso, side, "other.iso_speed")
    if exposure_time is None:
        warnings.append(f"{path}: no exposure time (LibRaw reads none, no sidecar): give it explicitly")
    if iso is None:
        warnings.append(f"{path}: no ISO (LibRaw reads none, no sidecar)")
    orientation = FLIP_TO_EXIF.get(flip, 1)
    sources["orientation"] = f"{LIBRAW} sizes.flip {flip}"
    if "Orientation" in tags and parse_orientation(tags["Orientation"]) is not None:
        orientation, sources["orientation"] = parse_orientation(tags["Orientation"]), side
    make, model = (str(tags.get(k, "")).strip() for k in ("Make", "Model"))
    return RawMetadata(
        path=path,
        width=int(width),
        height=int(height),
        linear=False,
        cfa_pattern=pattern,
        black_level=black,
        white_level=white,
        as_shot_neutral=neutral,
        color_matrix=matrix,
        color_matrix_source=sources["color_matrix"],
        exposure_time=exposure_time,
        iso=iso,
        baseline_exposure=0.0,
        noise_profile=None,
        camera=(model if model.startswith(make) else f"{make} {model}".strip())
        or f"{Path(path).suffix[1:].upper()} file",
        compression=0,
        tag_source=LIBRAW if sidecar is None else f"{LIBRAW}, {side}",
        orientation=orientation,
        sources=sources,
        warnings=warnings,
    )


def read_layout(path, sidecar=None) -> tuple[int, int, int]:
    """(width, height, EXIF orientation) of the visible area from LibRaw's header data alone
    (no decoding; the sidecar's Orientation where it has one)."""
    with _open(str(path)) as raw:
        width, height, flip = int(raw.sizes.width), int(raw.sizes.height), int(raw.sizes.flip)
    tags = sidecar_tags(sidecar) if sidecar is not None else {}
    shown = parse_orientation(tags["Orientation"]) if "Orientation" in tags else None
    return width, height, shown or FLIP_TO_EXIF.get(flip, 1)


def _value(tags: dict, name: str, libraw: float, side: str, attribute: str) -> tuple[float | None, str]:
    """(value, where from) of ExposureTime or ISO: the sidecar's when it has a positive one,
    else LibRaw's when positive, else None."""
    value = tags.get(name)
    if value is not None and not isinstance(value, str) and value.size and value[0] > 0:
        return float(value[0]), side
    if libraw > 0:
        return libraw, f"{LIBRAW} {attribute}"
    return None, "none"


def read_pixels(path, meta: RawMetadata) -> np.ndarray:
    """The visible pixels (H×W uint16) as LibRaw decodes them; one-line errors for a file that
    does not decode or whose pixels are all 0."""
    path = str(path)
    with _open(path) as raw:
        try:
            pixels = np.array(raw.raw_image_visible, dtype=np.uint16)
        except rawpy.LibRawError as error:
            raise RawtoolError(f"{path}: LibRaw cannot decode the pixels ({error}): the file is corrupt") from None
    if pixels.shape != (meta.height, meta.width):
        raise RawtoolError(f"{path}: decoded {pixels.shape} pixels, expected {(meta.height, meta.width)}")
    if not pixels.any():
        raise RawtoolError(f"{path}: all pixels are 0: pixel data missing; use the original raw file")
    return pixels
