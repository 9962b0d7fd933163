"""Whole-process cost of `rawtool tonemap X.dng -o out.png` against rawpy + imageio.

Writes one synthetic 12 MP (4032×3024) RGGB DNG, then times fresh processes, alternating:

- rawtool: `rawtool tonemap X.dng -o out.png` (8-bit sRGB PNG by default: its C kernels, the
  exact 97th percentile as exposure, PNG at zlib level 1);
- rawpy: `rawpy.imread(X).postprocess(...)` with the closest settings (as
  benchmarks/tonemap_speed.py: linear demosaic, camera white balance, no auto-brightening,
  the sRGB curve, same bit depth) and the image written with `imageio.v3.imwrite` (its
  defaults: Pillow, zlib level 6; `--imageio-level 1` passes `compress_level=1`, rawtool's
  zlib level, for a comparison that leaves the PNG compression out).

Each run's wall seconds, both medians and the ratio rawtool / rawpy, with the load average
(the machine may be busy), and the rawpy process's own split (decode + postprocess, PNG).
Then whether the rawtool process imported torch, and (`--importtime`) the slowest top-level
imports of that process (`python -X importtime`).

    python benchmarks/startup.py [--runs 5] [--bits 8] [--imageio-level N] [--importtime] [--keep DIR]
"""

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

RAWPY = """
import sys, time
import imageio.v3 as iio
import rawpy
bits, level = int(sys.argv[3]), int(sys.argv[4])
t0 = time.perf_counter()
with rawpy.imread(sys.argv[1]) as raw:
    rgb = raw.postprocess(demosaic_algorithm=rawpy.DemosaicAlgorithm.LINEAR, no_auto_bright=True,
                          output_bps=bits, use_camera_wb=True, gamma=(2.4, 12.92), user_flip=0)
t1 = time.perf_counter()
iio.imwrite(sys.argv[2], rgb, **({} if level < 0 else {"compress_level": level}))
print(t1 - t0, time.perf_counter() - t1)
"""

# The rawtool process's own imports, reported by a wrapper that runs the console script.
PROBE = """
import runpy, sys
sys.argv = sys.argv[1:]
try:
    runpy.run_path(sys.argv[0], run_name="__main__")
finally:
    print("torch imported:", "torch" in sys.modules, file=sys.stderr)
"""


def write_frame(path: Path) -> None:
    """A smooth scene plus noise (the frame of tonemap_speed.py), as a DNG."""
    from rawtool.io.dng import write_dng
    from rawtool.raw.cfa import parse_cfa
    from rawtool.raw.colour import neutral_for_d65
    from rawtool.stages.synth import COLOR_MATRIX_A, COLOR_MATRIX_D65

    h, w = 3024, 4032
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:h, 0:w]
    scene = 0.3 + 0.25 * np.sin(xx / 180.0) * np.cos(yy / 240.0)
    dn = np.clip(528 + (scene + 0.02 * rng.standard_normal((h, w))) * (4095 - 528), 0, 4095).astype(np.uint16)
    write_dng(
        path,
        dn,
        cfa_pattern=parse_cfa("RGGB"),
        black_level=np.full((2, 2), 528.0),
        white_level=4095,
        as_shot_neutral=neutral_for_d65(COLOR_MATRIX_D65),
        color_matrix1=COLOR_MATRIX_A,
        color_matrix2=COLOR_MATRIX_D65,
        exposure_time=1 / 60,
        iso=100,
    )


def timed(cmd) -> tuple[float, str]:
    """(wall seconds, stdout) of a fresh process running `cmd`."""
    t0 = time.perf_counter()
    out = subprocess.run(cmd, check=True, stdout=subprocess.PIPE, text=True).stdout
    return time.perf_counter() - t0, out


def top_imports(cmd, n: int = 12) -> list[tuple[float, str]]:
    """The `n` slowest imports directly under the top level (cumulative seconds) of `cmd`."""
    err = subprocess.run([sys.executable, "-X", "importtime", *cmd], capture_output=True, text=True, check=True).stderr
    rows = []
    for line in err.splitlines():
        fields = line.split("|")
        if not line.startswith("import time:") or len(fields) != 3 or not fields[1].strip().isdigit():
            continue
        if len(fields[2]) - len(fields[2].lstrip()) == 1:  # one space: imported at the top level
            rows.append((int(fields[1]) / 1e6, fields[2].strip()))
    return sorted(rows, reverse=True)[:n]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--bits", type=int, choices=(8, 16), default=8)
    ap.add_argument(
        "--imageio-level", type=int, default=-1, help="zlib level of imageio's PNG (default: imageio's own, 6)"
    )
    ap.add_argument("--importtime", action="store_true", help="Also list the rawtool process's slowest imports.")
    ap.add_argument("--keep", type=Path, help="Write the DNG and PNGs here (kept) instead of a temp folder.")
    args = ap.parse_args()
    rawtool = str(Path(sys.executable).with_name("rawtool"))
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.keep or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        dng = folder / "frame.dng"
        if not dng.is_file():
            write_frame(dng)
        ours = [rawtool, "tonemap", str(dng), "-o", str(folder / "rawtool.png"), "--bits", str(args.bits)]
        theirs = [
            sys.executable,
            "-c",
            RAWPY,
            str(dng),
            str(folder / "rawpy.png"),
            str(args.bits),
            str(args.imageio_level),
        ]
        timed(ours), timed(theirs)  # warm the page cache and the kernels' build cache
        load_before = os.getloadavg()
        times, split = {"rawtool": [], "rawpy": []}, []
        for i in range(args.runs):
            times["rawtool"].append(timed(ours)[0])
            wall, out = timed(theirs)
            times["rawpy"].append(wall)
            split.append([float(v) for v in out.split()])
            print(
                f"run {i + 1}: rawtool {times['rawtool'][-1]:.3f} s   rawpy+imageio {wall:.3f} s "
                f"(decode + postprocess {split[-1][0]:.3f} s, PNG {split[-1][1]:.3f} s)",
                flush=True,
            )
        load_after = os.getloadavg()
        ours_s, theirs_s = statistics.median(times["rawtool"]), statistics.median(times["rawpy"])
        sizes = {k: (folder / f"{k}.png").stat().st_size / 2**20 for k in times}
        print(
            f"12 MP DNG → {args.bits}-bit PNG, fresh processes, alternating, median of {args.runs}, "
            f"{os.cpu_count()} CPUs"
        )
        print(f"  rawtool tonemap:            {ours_s:.3f} s   (PNG {sizes['rawtool']:.1f} MiB)")
        level = "imageio's default" if args.imageio_level < 0 else f"compress_level={args.imageio_level}"
        print(
            f"  rawpy postprocess + imageio: {theirs_s:.3f} s   (PNG {sizes['rawpy']:.1f} MiB, {level}; in the "
            f"process: decode + postprocess {statistics.median(s[0] for s in split):.3f} s, "
            f"PNG {statistics.median(s[1] for s in split):.3f} s)"
        )
        print(f"  ratio rawtool / rawpy:      {ours_s / theirs_s:.2f}")
        print(
            f"  load average (1, 5, 15 min) before {tuple(round(v, 2) for v in load_before)}, "
            f"after {tuple(round(v, 2) for v in load_after)}"
        )
        probe = subprocess.run([sys.executable, "-c", PROBE, *ours], capture_output=True, text=True, check=True)
        print(f"  rawtool process: {probe.stderr.strip().splitlines()[-1]}")
        if args.importtime:
            print("  slowest top-level imports of the rawtool process (cumulative s):")
            for seconds, name in top_imports(ours):
                print(f"    {seconds:6.3f}  {name}")


if __name__ == "__main__":
    main()
