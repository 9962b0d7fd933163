"""Peak memory and speed of `rawtool ingest` against the number of 12 MP frames.

Writes N synthetic 12 MP (4032×3024) DNGs, ingests them in a fresh process, and prints the
peak resident memory and seconds per frame. Streaming to memory-mapped arrays means the
peak should not grow with N.

    python benchmarks/ingest_memory.py [--frames 4 16] [--bin]
"""

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from rawtool.io.dng import write_dng
from rawtool.raw.cfa import parse_cfa
from rawtool.raw.colour import neutral_for_d65
from rawtool.stages.synth import COLOR_MATRIX_A, COLOR_MATRIX_D65

CHILD = """
import resource, sys, time
from rawtool.scene import Scene
from rawtool.stages import ingest
t0 = time.perf_counter()
ingest.run(Scene(sys.argv[1]), ingest.IngestOptions(bin2x2=sys.argv[2] == "1"), progress=False)
print(time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
"""


def write_frames(raw_dir: Path, n: int) -> None:
    raw_dir.mkdir(parents=True)
    rng = np.random.default_rng(0)
    dn = rng.integers(528, 4095, (3024, 4032), dtype=np.uint16)
    for i in range(n):
        write_dng(
            raw_dir / f"f{i:03d}.dng",
            dn,
            cfa_pattern=parse_cfa("RGGB"),
            black_level=528,
            white_level=4095,
            as_shot_neutral=neutral_for_d65(COLOR_MATRIX_D65),
            color_matrix1=COLOR_MATRIX_A,
            color_matrix2=COLOR_MATRIX_D65,
            exposure_time=1 / 60 if i % 2 else 1 / 240,
            iso=800,
        )


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, nargs="+", default=[4, 16])
    ap.add_argument("--bin", action="store_true", help="Also bin 2×2.")
    args = ap.parse_args()
    print("frames  seconds  s/frame  peak RSS (MiB)")
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.frames:
            scene = Path(tmp) / f"s{n}"
            write_frames(scene / "raw", n)
            out = subprocess.run(
                [sys.executable, "-c", CHILD, str(scene), "1" if args.bin else "0"],
                capture_output=True,
                text=True,
                check=True,
            ).stdout.split()
            seconds, rss = float(out[0]), float(out[1])
            print(f"{n:6d}  {seconds:7.2f}  {seconds / n:7.3f}  {rss:10.0f}")


if __name__ == "__main__":
    main()
