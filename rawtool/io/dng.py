"""DNG and EXIF metadata reading, raw pixel reading, and DNG writing.

Conventions (shared with `rawtool.raw.cfa`):
- The *visible area* is what rawpy returns as `raw_image_visible`: the DNG ActiveArea, except
  that for CFA images LibRaw starts it at the ActiveArea origin rounded up to an even row and
  column (measured on LibRaw 0.22). `width`, `height` and the pixel arrays refer to it.
- A CFA pattern is a 2×2 int array of channel indices (0 = R, 1 = G, 2 = B): visible pixel
  (y, x) has colour `pattern[y % 2, x % 2]`. `black_level` is a (2, 2) float64 array indexed
  the same way, or (3,) per sample for LinearRaw. Both CFAPattern and the BlackLevel repeat
  pattern are anchored at the ActiveArea origin (DNG spec, BlackLevel; LibRaw and RawSpeed read
  CFAPattern so) and shifted here to the visible origin. (LibRaw 0.22 indexes a 2×2 BlackLevel
  from its even visible origin instead, so after an odd ActiveArea offset its per-channel black
  levels differ from these.)
- Tags are gathered into a dict `{TIFF tag name: value}`: numbers as 1-D float64 arrays
  (rationals divided out), text as `str`, whether read by tifffile or from an `exiftool -json`
  sidecar. The pixel layout (size, CFA, ActiveArea, compression) always comes from the file.
- `color_matrix` is a DNG ColorMatrix: XYZ (D65) → camera RGB, row-major 3×3.
"""

import dataclasses
import json
import logging
import os
from contextlib import contextmanager
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import numpy as np
import rawpy
import tifffile

from rawtool.errors import RawtoolError
from rawtool.orientation import parse as parse_orientation
from rawtool.raw.cfa import CFA_PATTERNS, cfa_name, parse_cfa
from rawtool.scene import LIBRAW_SUFFIXES, atomic_path

CFA, LINEAR_RAW = 32803, 34892
D65 = 21
# EXIF LightSource codes: exiftool's name and the temperature (K) the DNG SDK gives them
# (dng_camera_profile.cpp, IlluminantToTemperature); 0 K = no temperature.
ILLUMINANTS = {
    0: ("Unknown", 0),
    1: ("Daylight", 5500),
    2: ("Fluorescent", 4150),
    3: ("Tungsten (Incandescent)", 2850),
    4: ("Flash", 5500),
    9: ("Fine Weather", 5500),
    10: ("Cloudy", 6500),
    11: ("Shade", 7500),
    12: ("Daylight Fluorescent", 6400),
    13: ("Day White Fluorescent", 5050),
    14: ("Cool White Fluorescent", 4150),
    15: ("White Fluorescent", 3525),
    16: ("Warm White Fluorescent", 2925),
    17: ("Standard Light A", 2850),
    18: ("Standard Light B", 5500),
    19: ("Standard Light C", 6500),
    20: ("D55", 5500),
    21: ("D65", 6500),
    22: ("D75", 7500),
    23: ("D50", 5000),
    24: ("ISO Studio Tungsten", 3200),
    255: ("Other", 0),
}
DECODABLE_COMPRESSIONS = {1, 7}  # uncompressed, lossless JPEG: what LibRaw decodes for integer DNGs
COMPRESSION_NAMES = {8: "Deflate", 9: "GoPro VC-5", 34892: "lossy JPEG", 52546: "JPEG XL"}

LAYOUT_TAGS = (
    "ImageWidth",
    "ImageLength",
    "BitsPerSample",
    "Compression",
    "PhotometricInterpretation",
    "CFARepeatPatternDim",
    "CFAPattern",
    "CFAPlaneColor",
    "ActiveArea",
)
METADATA_TAGS = (
    "BlackLevel",
    "BlackLevelRepeatDim",
    "BlackLevelDeltaH",
    "BlackLevelDeltaV",
    "WhiteLevel",
    "AsShotNeutral",
    "ColorMatrix1",
    "ColorMatrix2",
    "CalibrationIlluminant1",
    "CalibrationIlluminant2",
    "ExposureTime",
    "ISOSpeedRatings",
    "BaselineExposure",
    "NoiseProfile",
    "Make",
    "Model",
    "UniqueCameraModel",
    "Orientation",
)
TEXT_TAGS = {"Make", "Model", "UniqueCameraModel"}
EXIFTOOL_NAMES = {"ISO": "ISOSpeedRatings", "PhotographicSensitivity": "ISOSpeedRatings"}
METADATA_FIX = "re-export the raw with its metadata or pass an exiftool -json sidecar that has it"


@dataclass
class RawMetadata:
    """What the pipeline needs from one raw file (conventions in the module docstring)."""

    path: str
    width: int
    height: int
    linear: bool
    cfa_pattern: np.ndarray | None
    black_level: np.ndarray
    white_level: float
    as_shot_neutral: np.ndarray
    color_matrix: np.ndarray
    color_matrix_source: str
    exposure_time: float | None
    iso: float | None
    baseline_exposure: float
    noise_profile: list[float] | None
    camera: str
    compression: int
    tag_source: str
    orientation: int = 1  # the DNG Orientation tag (IFD0; 1 when absent): how the stored pixels are shown
    sources: dict = field(default_factory=dict)  # value → where from (non-DNG raws, `rawtool.io.libraw`)
    warnings: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        """The fields as plain JSON types (arrays become nested lists)."""
        return {
            name: value.tolist() if isinstance(value, np.ndarray) else value
            for name, value in dataclasses.asdict(self).items()
        }


def read_metadata(path, sidecar=None) -> RawMetadata:
    """The metadata of the DNG at `path`, its tags read by tifffile or from `sidecar`.

    Tags come from IFD0, its EXIF IFD and the full-resolution raw IFD (IFD0 or a SubIFD with
    NewSubfileType 0), or, given `sidecar` (an `exiftool -json` or `-json -n` file), from that.
    The colour matrix is ColorMatrix2 if CalibrationIlluminant2 is D65, else ColorMatrix1 if
    its illuminant is D65, else the one whose illuminant is closest to D65 in mired, else the
    only one present (with a warning). Missing WhiteLevel (→ 2^bits − 1) and BlackLevel (→ 0)
    are warnings; a missing colour matrix or AsShotNeutral, WhiteLevel ≤ BlackLevel and a
    non-Bayer CFA raise RawtoolError. Other raw formats (`LIBRAW_SUFFIXES`: CR2, NEF, ARW, …)
    are read by `rawtool.io.libraw`.
    """
    if Path(path).suffix.lower() in LIBRAW_SUFFIXES:
        from rawtool.io import libraw

        return libraw.read_metadata(path, sidecar)
    path = str(path)
    with _open_tiff(path) as (tiff, log):
        tags = _file_tags(tiff, path)
    warnings = [f"{path}: tifffile: {message}" for message in log]
    source = "tifffile"
    if sidecar is not None:
        layout = {name: tags[name] for name in LAYOUT_TAGS if name in tags}
        tags = {**sidecar_tags(sidecar), **layout}
        source = f"exiftool sidecar {sidecar}"
    return _parse_metadata(tags, path, source, warnings)


def read_pixels(path, meta: RawMetadata) -> np.ndarray:
    """The visible pixels as uint16, H×W for CFA or H×W×3 for LinearRaw, linearised.

    LibRaw decodes them, except uncompressed LinearRaw, which tifffile reads (LibRaw refuses
    LinearRaw images under 22 pixels or without Make). RawtoolError for a file that is no
    TIFF, is truncated or corrupt, uses a compression LibRaw cannot decode, lacks pixel data,
    or whose pixels are all 0.
    """
    if Path(path).suffix.lower() in LIBRAW_SUFFIXES:
        from rawtool.io import libraw

        return libraw.read_pixels(path, meta)
    path = str(path)
    with _open_tiff(path) as (tiff, _):
        raw = _raw_ifd(tiff.pages.first, path)
        _check_pixel_data(raw, path)
        pixels = (
            _tifffile_linear_pixels(raw, _file_tags(tiff, path), path) if meta.linear and raw.compression == 1 else None
        )
    if pixels is None:
        pixels = _libraw_pixels(path, meta.linear)
    expected = (meta.height, meta.width, 3) if meta.linear else (meta.height, meta.width)
    if pixels.shape != expected:
        raise RawtoolError(
            f"{path}: decoded {pixels.shape} pixels but the tags give "
            f"{expected}: the size or ActiveArea tags are inconsistent"
        )
    if not pixels.any():
        raise RawtoolError(
            f"{path}: all pixels are 0: pixel data missing or stripped "
            "(a metadata-only file?); use the original raw file"
        )
    return pixels


def write_dng(
    path,
    mosaic,
    *,
    cfa_pattern,
    black_level,
    white_level,
    as_shot_neutral,
    color_matrix1,
    color_matrix2,
    calibration_illuminants=(17, 21),
    exposure_time,
    iso,
    noise_profile=None,
    baseline_exposure=0.0,
    make="rawtool",
    model="synthetic",
    active_area=None,
    orientation=1,
) -> None:
    """Write the uint16 H×W `mosaic` (the whole sensor) as a CFA DNG 1.4, atomically.

    `cfa_pattern` (a name such as 'RGGB' or a channel-index array) and `black_level` (scalar or
    2×2) are relative to the ActiveArea origin, as DNG stores them; `active_area` is
    (top, left, bottom, right), default the whole mosaic; `orientation` the Orientation tag
    (1-8, how the stored pixels are shown). ExposureTime and ISOSpeedRatings go
    in IFD0. A tag argument given as None (an illuminant too) is left out, for fixtures of
    incomplete files. rawpy reads the pixels back bit-exact.
    """
    mosaic = np.asarray(mosaic)
    if mosaic.ndim != 2 or mosaic.dtype != np.uint16:
        raise ValueError(f"mosaic must be a 2-D uint16 array, got {mosaic.dtype} {mosaic.shape}")
    pattern = parse_cfa(cfa_pattern) if isinstance(cfa_pattern, str) else np.asarray(cfa_pattern)
    black = None if black_level is None else np.asarray(black_level, dtype=np.float64)
    light1, light2 = calibration_illuminants

    def one(value):
        return None if value is None else [value]

    entries = [  # (code, tifffile type, values); None values are left out
        (254, "I", [0]),  # NewSubfileType: the main image
        (274, "H", one(orientation)),  # Orientation
        (50706, "B", [1, 4, 0, 0]),  # DNGVersion
        (50707, "B", [1, 1, 0, 0]),  # DNGBackwardVersion
        (50708, "s", f"{make} {model}"),  # UniqueCameraModel
        (271, "s", make),  # Make
        (272, "s", model),  # Model
        (33421, "H", pattern.shape),  # CFARepeatPatternDim
        (33422, "B", pattern),  # CFAPattern
        (50710, "B", [0, 1, 2]),  # CFAPlaneColor: R, G, B
        (50711, "H", [1]),  # CFALayout: rectangular
        (50829, "I", active_area),  # ActiveArea
        (50713, "H", None if black is None else black.shape or (1, 1)),  # BlackLevelRepeatDim
        (50714, "2I", black),  # BlackLevel
        (50717, "I", one(None if white_level is None else round(white_level))),  # WhiteLevel
        (50721, "2i", color_matrix1),  # ColorMatrix1
        (50722, "2i", color_matrix2),  # ColorMatrix2
        (50778, "H", one(light1)),  # CalibrationIlluminant1
        (50779, "H", one(light2)),  # CalibrationIlluminant2
        (50728, "2I", as_shot_neutral),  # AsShotNeutral
        (50730, "2i", one(baseline_exposure)),  # BaselineExposure
        (51041, "d", noise_profile),  # NoiseProfile
        (33434, "2I", one(exposure_time)),  # ExposureTime
        (34855, "H", one(None if iso is None else round(iso))),  # ISOSpeedRatings
    ]
    extratags = [_extratag(*entry) for entry in entries if entry[2] is not None]
    with atomic_path(Path(path)) as temporary:
        tifffile.imwrite(temporary, mosaic, photometric=CFA, extratags=extratags, metadata=None, software="rawtool")


class _LogMessages(logging.Handler):
    """Collects log messages (tifffile logs the tags it cannot read instead of raising)."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.messages = []

    def emit(self, record):
        self.messages.append(record.getMessage())


@contextmanager
def _open_tiff(path):
    """Yield (TiffFile, list of tifffile's log messages); RawtoolError for a file that is
    absent, no TIFF, or too corrupt to parse (while the body reads it, too)."""
    logger, handler = logging.getLogger("tifffile"), _LogMessages()
    logger.addHandler(handler)
    propagate, logger.propagate = logger.propagate, False
    try:
        with tifffile.TiffFile(path) as tiff:
            yield tiff, handler.messages
    except FileNotFoundError:
        raise RawtoolError(f"{path}: no such file: check the path") from None
    except RawtoolError:
        raise
    except Exception as error:  # tifffile raises errors of many types on corrupt files
        reason = " ".join(f"{type(error).__name__}: {error}".split())
        raise RawtoolError(
            f"{path}: not a TIFF/DNG file, or a corrupt one ({reason}): give an "
            "intact DNG raw file (Adobe DNG Converter converts others)"
        ) from None
    finally:
        logger.removeHandler(handler)
        logger.propagate = propagate


def _raw_ifd(ifd0, path):
    """The full-resolution raw IFD: IFD0 or a SubIFD with NewSubfileType 0, CFA or LinearRaw."""
    for page in (ifd0, *(ifd0.pages or ())):
        if page.subfiletype == 0 and page.photometric in (CFA, LINEAR_RAW):
            return page
    raise RawtoolError(
        f"{path}: no full-resolution CFA or LinearRaw image in the file: "
        "not a camera raw DNG; give the camera's raw file"
    )


def _file_tags(tiff, path) -> dict:
    """The tags of the EXIF IFD, then IFD0, then the raw IFD (later ones win; layout: raw only)."""
    ifd0 = tiff.pages.first
    raw = _raw_ifd(ifd0, path)
    exif = ifd0.tags.valueof("ExifTag", {})
    tags = {
        name: _numbers(exif[name], rational=name == "ExposureTime")
        for name in ("ExposureTime", "ISOSpeedRatings")
        if name in exif
    }
    shown = _ifd_tags(ifd0, ("Orientation",))  # IFD0's alone (DNG spec): a raw SubIFD's would not count
    return tags | _ifd_tags(ifd0, METADATA_TAGS) | _ifd_tags(raw, LAYOUT_TAGS + METADATA_TAGS) | shown


def _ifd_tags(page, names) -> dict:
    """The tags `names` present in the IFD `page`."""
    tags = {}
    for name in names:
        tag = page.tags.get(name)
        if tag is not None:
            tags[name] = str(tag.value) if name in TEXT_TAGS else _numbers(tag.value, rational=tag.dtype in (5, 10))
    return tags


def _numbers(value, rational=False) -> np.ndarray:
    """A tag value as a 1-D float64 array; `rational` values are (numerator, denominator)
    pairs, and x/0 reads as 0."""
    numbers = np.asarray(list(value) if isinstance(value, bytes) else value, np.float64).ravel()
    if rational:
        numerators, denominators = numbers[0::2], numbers[1::2]
        numbers = np.divide(numerators, denominators, out=np.zeros_like(numerators), where=denominators != 0)
    return numbers


def sidecar_tags(sidecar) -> dict:
    """The metadata tags of an `exiftool -json` (or `-json -n`, or `-G`) file, by TIFF name."""
    try:
        records = json.loads(Path(sidecar).read_text())
    except (OSError, ValueError) as error:
        raise RawtoolError(
            f"{sidecar}: cannot read the exiftool sidecar ({error}): write it with `exiftool -json RAW > SIDECAR`"
        ) from None
    if not (isinstance(records, list) and len(records) == 1 and isinstance(records[0], dict)):
        raise RawtoolError(
            f"{sidecar}: not an exiftool -json sidecar (a JSON list holding one "
            "object): write it with `exiftool -json RAW > SIDECAR`"
        )
    tags, shutter = {}, None
    for key, value in records[0].items():
        name = key.rpartition(":")[2]  # drop a `-G` group prefix such as "EXIF:"
        name = EXIFTOOL_NAMES.get(name, name)
        if name in METADATA_TAGS:
            tags[name] = str(value) if name in TEXT_TAGS else _exiftool_value(value)
        elif name == "ShutterSpeed":  # exiftool's composite of ExposureTime, all the official code reads
            shutter = _exiftool_value(value)
    if "ExposureTime" not in tags and shutter is not None:
        tags["ExposureTime"] = shutter
    return tags


def _exiftool_value(value):
    """An exiftool value as numbers (0.01, "1/100", "528 528 528 528") or else text ("D65")."""
    tokens = str(value).split()
    try:
        numbers = [float(Fraction(token)) for token in tokens]
    except (ValueError, ZeroDivisionError):
        return str(value)
    return np.array(numbers) if numbers else str(value)


def _parse_metadata(tags, path, source, warnings) -> RawMetadata:
    """RawMetadata from a tag dict (see the module docstring)."""
    linear = bool(tags["PhotometricInterpretation"][0] == LINEAR_RAW)
    top, left, bottom, right, shift = _visible_area(tags, path, linear)
    black = _black_level(tags, path, linear, shift, warnings)
    white = _white_level(tags, path, warnings)
    if white <= black.max():
        raise RawtoolError(
            f"{path}: WhiteLevel {white:g} is not above BlackLevel "
            f"{black.max():g}: the levels are inconsistent; fix the tags"
        )
    matrix, matrix_source = _color_matrix(tags, path, warnings)
    exposure_time = _positive(tags, "ExposureTime", path)
    if exposure_time is None:
        warnings.append(
            f"{path}: no exposure time (ExposureTime missing or 0): give it explicitly for exposure normalisation"
        )
    iso = _positive(tags, "ISOSpeedRatings", path)
    if iso is None:
        warnings.append(f"{path}: no ISO (ISOSpeedRatings missing or 0)")
    noise = _values(tags, "NoiseProfile", path)
    orientation = _orientation(tags, path, warnings)
    baseline = _values(tags, "BaselineExposure", path, (1,))
    return RawMetadata(
        path=path,
        width=right - left,
        height=bottom - top,
        linear=linear,
        cfa_pattern=None if linear else _cfa_pattern(tags, path, shift),
        black_level=black,
        white_level=white,
        as_shot_neutral=_as_shot_neutral(tags, path),
        color_matrix=matrix,
        color_matrix_source=matrix_source,
        exposure_time=exposure_time,
        iso=iso,
        baseline_exposure=0.0 if baseline is None else float(baseline[0]),
        noise_profile=None if noise is None else noise.tolist(),
        camera=_camera(tags),
        compression=int(tags.get("Compression", [1])[0]),
        tag_source=source,
        orientation=orientation,
        warnings=warnings,
    )


def _orientation(tags, path, warnings) -> int:
    """The Orientation tag as a code 1-8 (1 when absent; a warning and 1 when it is none)."""
    if "Orientation" not in tags:
        return 1
    code = parse_orientation(tags["Orientation"])
    if code is None:
        warnings.append(f"{path}: Orientation {tags['Orientation']!r} is not a code 1-8: taken as 1 (as stored)")
    return code or 1


def read_layout(path, sidecar=None) -> tuple[int, int, int]:
    """(width, height, Orientation) of a raw file's visible area, from its header (the
    orientation from `sidecar` when it has one): what `rawtool poses` needs to turn camera JPEGs
    into the raw frames' pixel orientation, without the rest of the metadata."""
    if Path(path).suffix.lower() in LIBRAW_SUFFIXES:
        from rawtool.io import libraw

        return libraw.read_layout(path, sidecar)
    path = str(path)
    with _open_tiff(path) as (tiff, _):
        tags = _file_tags(tiff, path)
    if sidecar is not None:
        tags |= {k: v for k, v in sidecar_tags(sidecar).items() if k == "Orientation"}
    linear = bool(tags["PhotometricInterpretation"][0] == LINEAR_RAW)
    top, left, bottom, right, _ = _visible_area(tags, path, linear)
    return right - left, bottom - top, _orientation(tags, path, [])


def _values(tags, name, path, counts=(), required=None) -> np.ndarray | None:
    """Tag `name` as numbers, None when absent; RawtoolError when it is text, its count is not
    in `counts` (if given), or it is absent and `required` (what it is, for the message)."""
    value = tags.get(name)
    if value is None and required:
        raise RawtoolError(f"{path}: missing {name} tag ({required}): {METADATA_FIX}")
    if value is not None and (isinstance(value, str) or counts and value.size not in counts):
        shown = value if isinstance(value, str) else " ".join(f"{v:g}" for v in value)
        expected = " or ".join(map(str, counts)) if counts else "some"
        raise RawtoolError(f"{path}: tag {name} is {shown!r}, expected {expected} number(s): fix or remove the tag")
    return value


def _as_shot_neutral(tags, path) -> np.ndarray:
    """AsShotNeutral: 3 positive values (the camera-RGB of a neutral under the shot's light)."""
    neutral = _values(tags, "AsShotNeutral", path, (3,), "the white balance")
    if (neutral <= 0).any():
        raise RawtoolError(f"{path}: AsShotNeutral {neutral.tolist()} has a value ≤ 0: fix the tag")
    return neutral


def _positive(tags, name, path) -> float | None:
    """The first value of tag `name`, None when absent or not positive."""
    value = _values(tags, name, path)
    return float(value[0]) if value is not None and value[0] > 0 else None


def _visible_area(tags, path, linear):
    """(top, left, bottom, right) of the visible area and its (rows, cols) offset from the
    ActiveArea origin (LibRaw rounds a CFA image's origin up to even; module docstring)."""
    height, width = (
        int(_values(tags, name, path, (1,), "the image size")[0]) for name in ("ImageLength", "ImageWidth")
    )
    area = _values(tags, "ActiveArea", path, (4,))
    top, left, bottom, right = (0, 0, height, width) if area is None else (int(v) for v in area)
    if not (0 <= top < bottom <= height and 0 <= left < right <= width):
        raise RawtoolError(
            f"{path}: ActiveArea ({top}, {left}, {bottom}, {right}) does not fit "
            f"the {height}×{width} image: the file is corrupt"
        )
    shift = (0, 0) if linear else (top % 2, left % 2)
    return top + shift[0], left + shift[1], bottom, right, shift


def _cfa_pattern(tags, path, shift) -> np.ndarray:
    """The Bayer pattern relative to the visible origin; RawtoolError for any other CFA."""
    pattern = _values(tags, "CFAPattern", path, required="the colour filter layout")
    dims = _values(tags, "CFARepeatPatternDim", path, (2,))
    rows, cols = (2, 2) if dims is None else (int(d) for d in dims)
    if (rows, cols) != (2, 2) or pattern.size != 4:
        raise RawtoolError(
            f"{path}: unsupported CFA: a {rows}×{cols} pattern (Fujifilm X-Trans "
            "is 6×6); only 2×2 Bayer patterns (RGGB, BGGR, GRBG, GBRG) work"
        )
    planes = _values(tags, "CFAPlaneColor", path)
    planes = np.arange(3.0) if planes is None else planes
    indices = pattern.astype(int)
    colours = planes[indices] if indices.max() < planes.size else np.full(4, -1.0)
    if not set(colours) <= {0, 1, 2} or cfa_name(colours.astype(int)) not in CFA_PATTERNS:
        raise RawtoolError(
            f"{path}: unsupported CFA pattern (plane colours {colours.tolist()}): "
            "only 2×2 Bayer patterns (RGGB, BGGR, GRBG, GBRG) work"
        )
    return np.roll(colours.reshape(2, 2).astype(np.int64), (-shift[0], -shift[1]), axis=(0, 1))


def _black_level(tags, path, linear, shift, warnings) -> np.ndarray:
    """BlackLevel per visible CFA position (2, 2), or per sample (3,) for LinearRaw."""
    values = _values(tags, "BlackLevel", path)
    if values is None:
        warnings.append(f"{path}: no BlackLevel tag: assuming 0 (the DNG default)")
        values = np.zeros(1)
    if "BlackLevelDeltaH" in tags or "BlackLevelDeltaV" in tags:
        warnings.append(f"{path}: BlackLevelDeltaH/V ignored: per-row/column black offsets remain")
    dims = _values(tags, "BlackLevelRepeatDim", path, (2,))
    rows, cols = ((2, 2) if values.size == 4 and not linear else (1, 1)) if dims is None else (int(d) for d in dims)
    if linear and (rows, cols) == (1, 1) and values.size in (1, 3):
        return np.broadcast_to(values, (3,)).copy()
    if not linear and rows in (1, 2) and cols in (1, 2) and values.size == rows * cols:
        block = np.tile(values.reshape(rows, cols), (2 // rows, 2 // cols))
        return np.roll(block, (-shift[0], -shift[1]), axis=(0, 1))
    raise RawtoolError(
        f"{path}: unsupported BlackLevel: {values.size} values repeating "
        f"{rows}×{cols}; expected 1 or 4 (2×2) values, or 1 or 3 for LinearRaw"
    )


def _white_level(tags, path, warnings) -> float:
    """WhiteLevel (the smallest if per sample), default 2^BitsPerSample − 1."""
    values = _values(tags, "WhiteLevel", path)
    if values is None:
        white = 2.0 ** int(tags.get("BitsPerSample", [16])[0]) - 1
        warnings.append(f"{path}: no WhiteLevel tag: assuming {white:g} (2^bits − 1, the DNG default)")
        return white
    if np.ptp(values) > 0:
        warnings.append(f"{path}: WhiteLevel differs per sample ({values.tolist()}): using the smallest")
    return float(values.min())


def _illuminant(tags, name, path) -> int | None:
    """CalibrationIlluminant tag `name` as an EXIF LightSource code (None when absent)."""
    value = tags.get(name)
    if not isinstance(value, str):
        return None if value is None else int(value[0])
    codes = {label.lower(): code for code, (label, _) in ILLUMINANTS.items()}
    if value.lower() not in codes:
        raise RawtoolError(f"{path}: {name} {value!r} is not an EXIF light source: use its code (e.g. 21 for D65)")
    return codes[value.lower()]


def _illuminant_note(number, code) -> str:
    """'CalibrationIlluminant2=21, D65' for the notes in color_matrix_source."""
    return f"CalibrationIlluminant{number}={code}, {ILLUMINANTS.get(code, ('unlisted', 0))[0]}"


def _mired_from_d65(code) -> float:
    """Distance of an illuminant from D65 in mired (inf when it has no temperature)."""
    kelvin = ILLUMINANTS.get(code, ("", 0))[1]
    return abs(1e6 / kelvin - 1e6 / ILLUMINANTS[D65][1]) if kelvin else float("inf")


def _color_matrix(tags, path, warnings):
    """The XYZ→camera matrix to use for D65 and a note of its source (rule in read_metadata)."""
    candidates = {}
    for number in (1, 2):
        matrix = _values(tags, f"ColorMatrix{number}", path, (9,))
        if matrix is not None:
            light = _illuminant(tags, f"CalibrationIlluminant{number}", path)
            candidates[number] = matrix.reshape(3, 3), light
    if not candidates:
        raise RawtoolError(f"{path}: missing ColorMatrix1/ColorMatrix2 tag (the XYZ→camera matrix): {METADATA_FIX}")
    for number in (2, 1):
        if number in candidates and candidates[number][1] == D65:
            return candidates[number][0], f"ColorMatrix{number} ({_illuminant_note(number, D65)})"
    if len(candidates) == 1:
        [(number, (matrix, light))] = candidates.items()
        note = (
            "no CalibrationIlluminant; assumed D65"
            if light is None
            else f"{_illuminant_note(number, light)}; the only matrix, used for D65"
        )
        source = f"ColorMatrix{number} ({note})"
        warnings.append(f"{path}: colour matrix {source}: colours may be off")
        return matrix, source
    number = min(candidates, key=lambda n: (_mired_from_d65(candidates[n][1]), -n))
    matrix, light = candidates[number]
    if _mired_from_d65(light) == float("inf"):
        warnings.append(
            f"{path}: neither CalibrationIlluminant has a known temperature: using "
            f"ColorMatrix{number} for D65; colours may be off"
        )
    return matrix, f"ColorMatrix{number} ({_illuminant_note(number, light)}; closest to D65)"


def _camera(tags) -> str:
    """'Make Model' (Model alone when it starts with Make), else UniqueCameraModel."""
    make, model = tags.get("Make", "").strip(), tags.get("Model", "").strip()
    if model:
        return model if model.startswith(make) else f"{make} {model}".strip()
    return tags.get("UniqueCameraModel", "").strip()


def _check_pixel_data(raw, path):
    """RawtoolError unless the raw IFD `raw` has a decodable compression and all its
    strips/tiles, inside the file."""
    compression, offsets, counts = int(raw.compression), raw.dataoffsets, raw.databytecounts
    if compression not in DECODABLE_COMPRESSIONS:
        name = COMPRESSION_NAMES.get(compression)
        raise RawtoolError(
            f"{path}: unsupported compression {compression}"
            f"{f' ({name})' if name else ''}: LibRaw cannot decode it; re-save "
            "it as an uncompressed or lossless-JPEG DNG (GoPro's gpr_tools "
            "decodes VC-5)"
        )
    chunks = int(np.prod(raw.chunked))
    listed = sum(1 for offset, count in zip(offsets, counts) if offset and count)
    kind = "tiles" if raw.is_tiled else "strips"
    if listed == 0:
        raise RawtoolError(
            f"{path}: missing pixel data: the raw image lists none of its "
            f"{chunks} {kind} (a metadata-only file?); use the original raw file"
        )
    if listed < chunks:  # LibRaw would decode the rest as 0 or as whatever memory held
        raise RawtoolError(
            f"{path}: all pixels are 0: pixel data missing or stripped (the raw "
            f"image lists {listed} of its {chunks} {kind}); use the original raw "
            "file"
        )
    end, size = max(o + c for o, c in zip(offsets, counts)), os.path.getsize(path)
    if end > size:
        raise RawtoolError(
            f"{path}: file is truncated: the pixel data end at byte {end} but the "
            f"file has {size} bytes; copy the file again"
        )


def _tifffile_linear_pixels(raw, tags, path) -> np.ndarray:
    """The visible area of the uncompressed LinearRaw IFD `raw`, through its LinearizationTable."""
    top, left, bottom, right, _ = _visible_area(tags, path, linear=True)
    pixels = raw.asarray()[top:bottom, left:right]
    table = raw.tags.valueof("LinearizationTable")
    if table is not None:
        pixels = np.asarray(table)[np.minimum(pixels, len(table) - 1)]
    return pixels.astype(np.uint16)


def _libraw_pixels(path, linear) -> np.ndarray:
    """rawpy's raw_image_visible, copied (LinearRaw: its first 3 of 4 stacked channels)."""
    try:
        with rawpy.imread(path) as raw:
            pixels = np.array(raw.raw_image_visible, dtype=np.uint16)
    except rawpy.LibRawError as error:
        raise RawtoolError(
            f"{path}: LibRaw cannot decode the pixels ({_libraw_message(error)}): "
            "the file is corrupt or an unsupported raw variant"
        ) from None
    return pixels[..., :3] if linear else pixels


def _libraw_message(error) -> str:
    """LibRaw's message of a rawpy error (rawpy passes it as bytes)."""
    message = error.args[0] if error.args else error
    return message.decode(errors="replace") if isinstance(message, bytes) else str(message)


def _extratag(code, dtype, values):
    """A tifffile extratag (code, dtype, count, value, writeonce) holding `values`."""
    if dtype == "s":
        return code, dtype, 0, values, True
    flat = np.asarray(values, dtype=np.float64).ravel()
    if dtype in ("2I", "2i"):
        return code, dtype, flat.size, _rational_pairs(flat, signed=dtype == "2i"), True
    cast = float if dtype == "d" else int
    return code, dtype, flat.size, tuple(cast(v) for v in flat), True


def _rational_pairs(values, signed) -> tuple[int, ...]:
    """Flat (numerator, denominator) pairs: the closest fractions whose terms fit 32 bits."""
    limit = 2**31 - 1 if signed else 2**32 - 1
    pairs = []
    for value in values:
        fraction = Fraction(float(value)).limit_denominator(limit // (int(abs(value)) + 2))
        pairs += [fraction.numerator, fraction.denominator]
    return tuple(pairs)
