"""Image files through OpenImageIO: EXR (lossless float/half, with metadata), PNG, JPEG;
camera images in HEIC/HEIF through pillow-heif (`rawtool.io.heic`: OpenImageIO's wheel reads
none); MP4 through an ffmpeg executable when one is available.

Every writer is atomic (temp file beside the target, then rename). Arrays are H×W or H×W×C.
"""

import json
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

from rawtool.errors import RawtoolError
from rawtool.scene import HEIF_SUFFIXES, atomic_path

ATTRIBUTE_PREFIX = "rawtool:"


def _write(path: Path, pixels: np.ndarray, fmt: str, attributes: dict | None = None, **spec_attrs) -> None:
    pixels = np.asarray(pixels)
    if pixels.ndim == 2:  # OpenImageIO misreads 2-D arrays (garbage pixels): give it H×W×1
        pixels = pixels[..., None]
    pixels = np.ascontiguousarray(pixels)
    h, w, channels = pixels.shape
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
    _write(path, np.asarray(pixels, dtype=np.float32), "half" if half else "float", attributes, compression="zip")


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
                attributes[attr.name[len(ATTRIBUTE_PREFIX) :]] = json.loads(attr.value)
    finally:
        inp.close()
    if pixels is None:
        raise RawtoolError(f"{path}: unreadable pixel data")
    return np.asarray(pixels, dtype=np.float32), attributes


# zlib level 1 and libpng's "sub" filter only (0x10): a 12 MP 8-bit frame writes in 0.7 s
# instead of 3.5-4.5 s at the defaults (level 6, adaptive filter), for files 7-14 % larger.
PNG_ATTRIBUTES = {"png:compressionLevel": 1, "png:filter": 0x10}


def write_png(path, pixels: np.ndarray) -> None:
    """Write uint8 or uint16 pixels as PNG (lossless, compressed for speed: `PNG_ATTRIBUTES`)."""
    fmt = {np.dtype(np.uint8): "uint8", np.dtype(np.uint16): "uint16"}[np.asarray(pixels).dtype]
    _write(path, pixels, fmt, None, **PNG_ATTRIBUTES)


def write_jpeg(path, pixels: np.ndarray, quality: int = 95) -> None:
    """Write uint8 pixels as JPEG."""
    _write(path, np.asarray(pixels, dtype=np.uint8), "uint8", None, **{"Compression": f"jpeg:{quality}"})


def read_image(path) -> np.ndarray:
    """Read any 8/16-bit image as H×W×C float32 in [0, 1]."""
    pixels, _ = read_exr(path)
    return pixels


def unreadable_image(path, problem: str) -> RawtoolError:
    """The one-line error of an image file that does not decode: the decoder's first message,
    without the path it quotes."""
    problem = (problem.strip().splitlines() or ["unknown format"])[0]
    problem = problem.replace(f' ("{path}")', "").replace(f'"{path}" ', "").strip()
    return RawtoolError(f"{path}: unreadable image ({problem}); remove it or replace it with a valid JPEG/PNG")


def open_image(path):
    """An OpenImageIO `ImageInput` on the file, or the one-line error of `unreadable_image`."""
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise unreadable_image(path, oiio.geterror())
    return inp


def decode_pixels(inp, path, fmt: str = "float") -> np.ndarray:
    """All pixels of an open image (H×W×C in `fmt`), or a one-line error. Decoders fill a
    truncated JPEG with grey and only flag it, so that flag is checked too."""
    pixels = inp.read_image(format=fmt)
    problem = inp.geterror() if inp.has_error else ("no pixel data" if pixels is None else "")
    if problem:
        raise unreadable_image(path, problem)
    return np.asarray(pixels)


def is_heif(path) -> bool:
    """Whether a camera image is HEIC/HEIF (read through pillow-heif, and not by COLMAP)."""
    return Path(path).suffix.lower() in HEIF_SUFFIXES


def image_header(path) -> tuple[int, int, int]:
    """(width, height, EXIF orientation 1-8) of an image as stored, from its header alone
    (orientation 1 when the file has none)."""
    if is_heif(path):
        from rawtool.io.heic import heic_header

        return heic_header(path)
    inp = open_image(path)
    try:
        spec = inp.spec()
        orientation = spec.get_int_attribute("Orientation", 1)
    finally:
        inp.close()
    return int(spec.width), int(spec.height), orientation if 1 <= orientation <= 8 else 1


def read_frame(path) -> np.ndarray:
    """An 8-bit RGB image as written (H×W×3 uint8), e.g. a rendered PNG read back for a video, or
    a camera image as stored (HEIC/HEIF too)."""
    if is_heif(path):
        from rawtool.io.heic import read_heic

        return read_heic(path)[0]
    inp = open_image(path)
    try:
        pixels = decode_pixels(inp, path, "uint8")
    finally:
        inp.close()
    return pixels.reshape(pixels.shape[0], pixels.shape[1], -1)[..., :3]


def read_photo(path) -> np.ndarray:
    """A photo (JPEG, PNG, HEIC, any 8/16-bit image) as stored, not reoriented: H×W×3 float32
    codes in [0, 1] (display-encoded, as the file holds them). Grey images become three equal
    channels; an alpha channel is left out. One-line errors for files that do not decode
    fully (`decode_pixels`)."""
    if is_heif(path):
        return read_frame(path).astype(np.float32) / np.float32(255)
    inp = open_image(path)
    try:
        pixels = decode_pixels(inp, path, "float")
    finally:
        inp.close()
    pixels = pixels.reshape(pixels.shape[0], pixels.shape[1], -1)
    channels = pixels.shape[2]
    if channels in (1, 2):  # grey, grey + alpha
        return np.ascontiguousarray(np.repeat(pixels[..., :1], 3, axis=2), dtype=np.float32)
    if channels in (3, 4):  # RGB, RGBA
        return np.ascontiguousarray(pixels[..., :3], dtype=np.float32)
    raise unreadable_image(path, f"{channels} channels, expected grey or RGB")


def video_encoder() -> tuple[str, str] | None:
    """(source, path) of an ffmpeg executable: the one bundled by the optional `imageio-ffmpeg`
    package, else `ffmpeg` on PATH; None when there is neither (OpenImageIO writes no MP4)."""
    try:
        import imageio_ffmpeg

        return "imageio-ffmpeg", imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError):
        pass
    exe = shutil.which("ffmpeg")
    return ("PATH", exe) if exe else None


def write_mp4(path, frames, fps: float = 24.0, encoder: str | None = None) -> None:
    """Write uint8 H×W×3 frames (any iterable: they are streamed into ffmpeg one at a time, so
    a long sequence of large frames needs the memory of one) as an H.264 MP4 (yuv420p, quality
    crf 18), padding odd sizes by one edge pixel (yuv420p needs even ones). `encoder` is the
    ffmpeg path (default: `video_encoder()`)."""
    frames = iter(frames)
    first = next(frames, None)
    if first is None:
        raise ValueError(f"{path}: no frames")
    if encoder is None:
        found = video_encoder()
        if found is None:
            raise RawtoolError(f"{path}: no ffmpeg to write MP4 (pip install imageio-ffmpeg, or put ffmpeg on PATH)")
        encoder = found[1]
    h, w = np.asarray(first).shape[:2]
    ph, pw = h + h % 2, w + w % 2
    cmd = [
        encoder,
        "-y",
        "-loglevel",
        "error",
        "-f",
        "rawvideo",
        "-pix_fmt",
        "rgb24",
        "-s",
        f"{pw}x{ph}",
        "-r",
        f"{fps:g}",
        "-i",
        "-",
        "-an",
        "-c:v",
        "libx264",
        "-pix_fmt",
        "yuv420p",
        "-crf",
        "18",
        "-movflags",
        "+faststart",
    ]
    with atomic_path(Path(path)) as tmp, tempfile.TemporaryFile() as log:
        proc = subprocess.Popen(cmd + ["-f", "mp4", str(tmp)], stdin=subprocess.PIPE, stderr=log)

        def put(frame) -> None:
            frame = np.asarray(frame, dtype=np.uint8)
            if frame.shape[:2] != (h, w):
                raise ValueError(f"{path}: frame of {frame.shape[1]}×{frame.shape[0]} in a {w}×{h} sequence")
            proc.stdin.write(np.pad(frame, ((0, ph - h), (0, pw - w), (0, 0)), mode="edge").tobytes())

        try:
            put(first)
            del first  # held no longer than the others
            for frame in frames:
                put(frame)
            proc.stdin.close()
        except BrokenPipeError:
            pass  # ffmpeg stopped: its exit status and message say why
        except BaseException:
            proc.kill()
            proc.wait()
            raise
        if proc.wait() != 0:
            log.seek(0)
            raise RawtoolError(f"{path}: ffmpeg failed ({log.read().decode(errors='replace').strip()[-200:]})")
