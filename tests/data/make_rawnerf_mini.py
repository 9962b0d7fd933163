"""Writes tests/data/rawnerf_mini/: a miniature of the RawNeRF dataset as shipped (multinerf's
raw scenes), made by `rawtool synth` so that its clean frame is known exactly.

    raw/IMG_NNNN.dng    noisy DNGs, 4:3 like a 12 MP phone frame but 128×96 (ISO 3200, 1/30 s)
    raw/IMG_NNNN.json   `exiftool -json IMG_NNNN.dng` sidecars as exiftool writes them: text
                        values ("1/30" for ExposureTime and ShutterSpeed, "528 528 528 528",
                        "Standard Light A", the rationals of AsShotNeutral as decimals)
    poses_bounds.npy    LLFF poses and per-image near/far (the true cameras)
    hdrplus_test/merged.dng   the clean frame of the held-out view IMG_1000 (our stand-in for the
                        dataset's merged tripod burst): the same view rendered without noise

Run from the repository root: `python tests/data/make_rawnerf_mini.py` (deterministic: seeded).
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import tifffile

from rawtool.io.dng import read_metadata
from rawtool.io.images import read_exr
from rawtool.orientation import NAMES as ORIENTATION_NAMES
from rawtool.scene import Scene
from rawtool.stages import synth

OUT = Path(__file__).resolve().parent / "rawnerf_mini"
VIEWS, WIDTH, HEIGHT = 8, 128, 96
SENSOR = dict(preset="demo", views=VIEWS, width=WIDTH, height=HEIGHT, iso=3200, brightness=0.3, shutters=(1 / 30,))
LIGHTS = {17: "Standard Light A", 21: "D65"}


def name(i: int) -> str:
    return f"IMG_{1000 + i:04d}"


def numbers(values) -> str:
    """A list of numbers as exiftool prints them: space-separated, shortest form."""
    return " ".join(f"{float(v):.10g}" for v in np.ravel(values))


def exiftool_record(dng: Path, source: str) -> dict:
    """What `exiftool -json DNG` prints for the tags a raw pipeline reads (text as exiftool
    writes it, without -n)."""
    m = read_metadata(dng)
    exposure = f"1/{round(1 / m.exposure_time)}"
    with tifffile.TiffFile(dng) as tif:
        tags = {t.name: t.value for t in tif.pages.first.tags.values()}
    return {
        "SourceFile": source,
        "ExifToolVersion": 12.76,
        "FileName": Path(source).name,
        "FileType": "DNG",
        "MIMEType": "image/x-adobe-dng",
        "Make": "rawtool",
        "Model": "synthetic",
        "Orientation": ORIENTATION_NAMES[m.orientation],
        "ExposureTime": exposure,
        "ShutterSpeed": exposure,
        "ISO": int(m.iso),
        "DNGVersion": "1.4.0.0",
        "UniqueCameraModel": "rawtool synthetic",
        "ColorMatrix1": numbers(_rationals(tags["ColorMatrix1"])),
        "ColorMatrix2": numbers(_rationals(tags["ColorMatrix2"])),
        "CalibrationIlluminant1": LIGHTS[int(tags["CalibrationIlluminant1"])],
        "CalibrationIlluminant2": LIGHTS[int(tags["CalibrationIlluminant2"])],
        "AsShotNeutral": numbers(m.as_shot_neutral),
        "BaselineExposure": 0,
        "NoiseProfile": numbers(m.noise_profile),
        "CFAPattern2": "0 1 1 2",
        "CFARepeatPatternDim": "2 2",
        "BlackLevelRepeatDim": "2 2",
        "BlackLevel": numbers(m.black_level),
        "WhiteLevel": int(m.white_level),
        "ImageWidth": WIDTH,
        "ImageHeight": HEIGHT,
        "BitsPerSample": 16,
        "ImageSize": f"{WIDTH}x{HEIGHT}",
        "Megapixels": round(WIDTH * HEIGHT / 1e6, 3),
    }


def _rationals(value) -> np.ndarray:
    pairs = np.asarray(value, dtype=np.float64).reshape(-1, 2)
    return pairs[:, 0] / pairs[:, 1]


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        noisy, clean = Scene(Path(tmp) / "noisy"), Scene(Path(tmp) / "clean")
        synth.run(noisy, synth.SynthOptions(**SENSOR, true_poses=True), progress=False)
        synth.run(clean, synth.SynthOptions(**SENSOR, noise=False), progress=False)
        same = [
            np.array_equal(read_exr(a)[0], read_exr(b)[0])
            for a, b in zip(*(sorted((s.stage_dir("synth") / "gt" / "linear").glob("*.exr")) for s in (noisy, clean)))
        ]
        assert all(same), "the clean scene must be the noisy one's views without noise"
        if OUT.exists():
            shutil.rmtree(OUT)
        (OUT / "raw").mkdir(parents=True)
        (OUT / "hdrplus_test").mkdir()
        for i, dng in enumerate(noisy.raw_files()):
            target = OUT / "raw" / f"{name(i)}.dng"
            shutil.copy(dng, target)
            record = exiftool_record(target, f"{name(i)}.dng")
            (OUT / "raw" / f"{name(i)}.json").write_text(json.dumps([record], indent=2) + "\n")
        shutil.copy(noisy.poses_bounds, OUT / "poses_bounds.npy")
        shutil.copy(clean.raw_files()[0], OUT / "hdrplus_test" / "merged.dng")
    total = sum(p.stat().st_size for p in OUT.rglob("*") if p.is_file())
    print(f"{OUT}: {len(list(OUT.rglob('*.*')))} files, {total / 1024:.0f} KiB", file=sys.stderr)


if __name__ == "__main__":
    main()
