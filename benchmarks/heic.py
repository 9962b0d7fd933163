"""HEIC camera images: decode time of a 12 MP HEIC, and COLMAP poses from HEICs against the
poses from the JPEGs they replace.

Decode: a smooth 4032×3024 image written as a HEIC tagged 6 (pillow-heif), its header and
pixels read as `rawtool poses` reads them (median of `--repeats`), beside the JPEG of the same
pixels. Poses: a 10-view 160×120 synth scene and a copy whose JPEGs are HEICs (a third upright
without a tag beside DNGs tagged 6, a third the sensor's pixels tagged 6), both posed with one
SIMPLE_PINHOLE camera per seed; rotation and camera-centre differences after a similarity
alignment, focal-length ratio, seconds.

    python benchmarks/heic.py [--seeds 0 1] [--repeats 3]
"""

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import pillow_heif
import tifffile
from PIL import Image

from rawtool import geometry
from rawtool.io.heic import EXIF_ORIENTATION
from rawtool.io.images import image_header, read_frame, write_jpeg
from rawtool.orientation import exif_orient
from rawtool.scene import Scene
from rawtool.stages import poses, synth


def write_heic(path: Path, stored: np.ndarray, tag: int = 1) -> None:
    """A HEIC as a phone writes one: pixels as stored, `irot`/`imir` and EXIF Orientation `tag`."""
    exif = Image.Exif()
    exif[EXIF_ORIENTATION] = tag
    pillow_heif.from_pillow(Image.fromarray(stored)).save(path, quality=95, exif=exif.tobytes())


def median_seconds(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def decode(root: Path, repeats: int) -> None:
    y, x = np.mgrid[0:3024, 0:4032] / np.array([3024.0, 4032.0])[:, None, None]
    pixels = np.round(255 * np.stack([0.5 + 0.4 * np.sin(2 * np.pi * (x + c * y)) for c in (1, 2, 3)], -1))
    pixels = pixels.astype(np.uint8)
    heic, jpg = root / "big.heic", root / "big.jpg"
    write_heic(heic, pixels, 6)
    write_jpeg(jpg, pixels)
    header = median_seconds(lambda: image_header(heic), repeats)
    heic_s = median_seconds(lambda: read_frame(heic), repeats)
    jpeg_s = median_seconds(lambda: read_frame(jpg), repeats)
    print(
        f"12 MP: HEIC header {1e3 * header:.1f} ms, HEIC pixels {heic_s:.2f} s, JPEG pixels {jpeg_s:.2f} s "
        f"(HEIC {heic_s / jpeg_s:.1f}× the JPEG), median of {repeats}"
    )


def heic_copy(base: Scene, root: Path) -> Scene:
    shutil.copytree(base.root, root)
    scene = Scene(root)
    for k, jpg in enumerate(sorted(scene.images_dir.glob("*.jpg"))):
        stored = read_frame(jpg)
        jpg.unlink()
        if k % 3:  # a portrait shot: the DNG's sensor pixels tagged 6
            with tifffile.TiffFile(scene.raw_dir / f"{jpg.stem}.dng", mode="r+b") as tif:
                tif.pages.first.tags["Orientation"].overwrite(6)
        if k % 3 == 1:  # upright, no tag
            write_heic(scene.images_dir / f"{jpg.stem}.HEIC", exif_orient(stored, 6))
        else:  # as stored, tagged as its DNG
            write_heic(scene.images_dir / f"{jpg.stem}.HEIC", stored, 6 if k % 3 else 1)
    return scene


def pose_agreement(root: Path, seeds: list[int]) -> None:
    base = Scene(root / "jpeg")
    synth.run(base, synth.SynthOptions(views=10, width=160, height=120), progress=False)
    heic = heic_copy(base, root / "heic")
    print("seed  registered  rot° max  pos % spread max  focal ratio − 1  JPEG s  HEIC s")
    for seed in seeds:
        cfg = poses.PosesOptions(camera_model="SIMPLE_PINHOLE", seed=seed)
        t0 = time.perf_counter()
        a = poses.run(base, cfg, progress=False)
        t1 = time.perf_counter()
        b = poses.run(heic, cfg, progress=False)
        t2 = time.perf_counter()
        ca, cb = poses.PosesOutput.cameras(base), poses.PosesOutput.cameras(heic)
        e = geometry.pose_errors(cb.select(ca.names).c2w, ca.c2w)
        print(
            f"{seed:>4}  {a['figures']['registered']:>4}/{b['figures']['registered']:<5}  "
            f"{e['rotation_error_deg'].max():8.3f}  {100 * e['position_error'].max() / e['spread']:16.2f}  "
            f"{cb.fx / ca.fx - 1:+15.4f}  {t1 - t0:6.2f}  {t2 - t1:6.2f}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        decode(Path(tmp), args.repeats)
        pose_agreement(Path(tmp), args.seeds)


if __name__ == "__main__":
    main()
