"""HEIC/HEIF camera images (phones' default format, e.g. an iPhone's RAW+HEIC) through
pillow-heif (libheif): OpenImageIO's wheel has no HEIF reader, and COLMAP has none either.

libheif applies the file's rotation and mirror (its `irot`/`imir` boxes, which HEIF makes
binding) as it decodes, and phones write the same turn as the EXIF `Orientation` beside them;
pillow-heif takes that tag as the turn libheif applied (its Pillow plugin resets it to 1 after
decoding). So the pixels as stored are the decoded ones turned back by the tag, and a HEIC
reads as a JPEG does: its pixels as stored and their tag (`rawtool.orientation`).
"""

from __future__ import annotations

import numpy as np

from rawtool import orientation
from rawtool.errors import RawtoolError

EXIF_ORIENTATION = 0x0112


def unreadable_heic(path, problem: str) -> RawtoolError:
    """The one-line error of a HEIC/HEIF file that does not decode."""
    problem = (str(problem).strip().splitlines() or ["unknown format"])[0]
    return RawtoolError(
        f"{path}: unreadable HEIC/HEIF image ({problem}); copy it from the phone again, or export it as JPEG"
    )


def _open(path):
    """(pillow-heif's primary image of the file, its EXIF Orientation 1-8, 1 when absent)."""
    try:
        import pillow_heif
    except ImportError:
        raise RawtoolError(f"{path}: HEIC/HEIF needs pillow-heif (pip install 'pillow-heif>=0.16')") from None
    try:
        heif = pillow_heif.open_heif(path, convert_hdr_to_8bit=True)
    except (ValueError, EOFError, SyntaxError, RuntimeError, OSError) as e:
        raise unreadable_heic(path, e) from None
    return heif, _exif_orientation(heif.info.get("exif"))


def _exif_orientation(exif: bytes | None) -> int:
    """The Orientation code of an EXIF block (with or without its `Exif\\0\\0` lead), 1 when it
    has none or an unknown one."""
    if not exif:
        return 1
    from PIL import Image

    tags = Image.Exif()
    try:
        tags.load(exif)
    except (ValueError, OSError, SyntaxError, KeyError, TypeError):  # a damaged block: no tag
        return 1
    return orientation.parse(tags.get(EXIF_ORIENTATION, 1)) or 1


def heic_header(path) -> tuple[int, int, int]:
    """(width, height, EXIF orientation 1-8) of a HEIC as stored, without decoding its pixels."""
    heif, tag = _open(path)
    width, height = heif.size  # as decoded: turned by the tag
    return (*orientation.oriented_size(width, height, orientation.inverse(tag)), tag)


def read_heic(path) -> tuple[np.ndarray, int]:
    """(pixels as stored, H×W×3 uint8 (10/12-bit files decoded to 8 bits); grey as three equal channels, alpha
    left out; EXIF orientation 1-8). One-line errors for files that do not decode."""
    heif, tag = _open(path)
    try:
        pixels = np.asarray(heif)
    except (ValueError, EOFError, SyntaxError, RuntimeError, OSError) as e:
        raise unreadable_heic(path, e) from None
    pixels = pixels.reshape(pixels.shape[0], pixels.shape[1], -1)
    pixels = np.repeat(pixels[..., :1], 3, axis=2) if pixels.shape[2] in (1, 2) else pixels[..., :3]
    return orientation.exif_orient(pixels, orientation.inverse(tag)), tag
