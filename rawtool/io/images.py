"""Image files through OpenImageIO: EXR (lossless float/half, with metadata), PNG, JPEG.

Every writer is atomic (temp file beside the target, then rename). Arrays are H×W or H×W×C.
"""

import json
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

from rawtool.errors import RawtoolError
from rawtool.scene import atomic_path

ATTRIBUTE_PREFIX = "rawtool:"


def _write(path: Path, pixels: np.ndarray, fmt: str, attributes: dict | None = None, **spec_attrs) -> None:
    pixels = np.ascontiguousarray(pixels)
    h, w = pixels.shape[:2]
    channels = 1 if pixels.ndim == 2 else pixels.shape[2]
    with atomic_path(Path(path)) as tmp:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None:
            raise RawtoolError(f"{path}: cannot write this format ({oiio.geterror()})")
        spec = oiio.ImageSpec(w, h, channels, fmt)
        if channels == 1:
            spec.channelnames = ("Y",)
        for k, v in spec_attrs.items():
            spec.attribute(k, v)
        for k, v in (attributes or {}).items():
            spec.attribute(ATTRIBUTE_PREFIX + k, json.dumps(v))
        if not out.open(str(tmp), spec) or not out.write_image(pixels) or not out.close():
            raise RawtoolError(f"{path}: write failed ({out.geterror()})")


def write_exr(path, pixels: np.ndarray, half: bool = False, attributes: dict | None = None) -> None:
    """Write float data to EXR, zip-compressed (lossless); `attributes` stored as JSON strings."""
    _write(path, np.asarray(pixels, dtype=np.float32), "half" if half else "float", attributes,
           compression="zip")


def read_exr(path) -> tuple[np.ndarray, dict]:
    """Read an EXR (or any float image): (H×W×C float32 pixels, rawtool attributes)."""
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise RawtoolError(f"{path}: cannot read image ({oiio.geterror()})")
    try:
        spec = inp.spec()
        pixels = inp.read_image(format="float")
        attributes = {}
        for attr in spec.extra_attribs:
            if attr.name.startswith(ATTRIBUTE_PREFIX):
                attributes[attr.name[len(ATTRIBUTE_PREFIX):]] = json.loads(attr.value)
    finally:
        inp.close()
    if pixels is None:
        raise RawtoolError(f"{path}: unreadable pixel data")
    return np.asarray(pixels, dtype=np.float32), attributes


def write_png(path, pixels: np.ndarray) -> None:
    """Write uint8 or uint16 pixels as PNG."""
    fmt = {np.dtype(np.uint8): "uint8", np.dtype(np.uint16): "uint16"}[np.asarray(pixels).dtype]
    _write(path, pixels, fmt)


def write_jpeg(path, pixels: np.ndarray, quality: int = 95) -> None:
    """Write uint8 pixels as JPEG."""
    _write(path, np.asarray(pixels, dtype=np.uint8), "uint8", None, **{"Compression": f"jpeg:{quality}"})


def read_image(path) -> np.ndarray:
    """Read any 8/16-bit image as H×W×C float32 in [0, 1]."""
    pixels, _ = read_exr(path)
    return pixels
