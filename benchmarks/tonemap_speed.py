"""Tonemap one 12 MP (4032×3024) Bayer frame: rawtool's §4.3 pipeline against LibRaw.

Both start from decoded raw values in memory and produce a 16-bit sRGB image with linear
(bilinear) demosaicing, camera white balance and no auto-brightening; LibRaw through
`rawpy.postprocess`. Prints per-run medians and the ratio, measured in the same process,
one process per thread count. rawtool runs its C kernels (built once per machine; the first
call, which loads them, is reported apart); its torch path (no C compiler) is timed too.

    python benchmarks/tonemap_speed.py [--runs 5] [--threads 1,2]
"""

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import rawpy
import torch

import rawtool  # noqa: F401  (first: it sets OpenMP's wait policy before torch loads)
from rawtool.io.dng import write_dng
from rawtool.raw.cfa import parse_cfa
from rawtool.raw.colour import neutral_for_d65, raw_to_rgb_matrix
from rawtool.raw.kernels import native_kernels
from rawtool.raw.tonemap import linear_rgb, tonemap
from rawtool.stages.synth import COLOR_MATRIX_A, COLOR_MATRIX_D65


def median_times(fns, runs):
    """Median seconds per call of each function, their runs interleaved (fair under drifting load)."""
    times = [[] for _ in fns]
    for _ in range(runs):
        for fn, ts in zip(fns, times):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
    return [statistics.median(ts) for ts in times]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--threads", default="1,2", help="comma-separated thread counts, one process each")
    args = ap.parse_args()
    counts = [int(t) for t in args.threads.split(",")]
    if len(counts) > 1:
        for t in counts:
            subprocess.run([sys.executable, __file__, "--runs", str(args.runs), "--threads", str(t)], check=True)
        return
    args.threads = counts[0]
    torch.set_num_threads(args.threads)
    h, w = 3024, 4032
    rng = np.random.default_rng(0)
    # A smooth scene plus noise, so that the percentile and the curve see realistic values.
    yy, xx = np.mgrid[0:h, 0:w]
    scene = 0.3 + 0.25 * np.sin(xx / 180.0) * np.cos(yy / 240.0)
    dn = np.clip(528 + (scene + 0.02 * rng.standard_normal((h, w))) * (4095 - 528), 0, 4095).astype(np.uint16)
    neutral = neutral_for_d65(COLOR_MATRIX_D65)
    pattern = parse_cfa("RGGB")
    black = np.full((2, 2), 528.0)
    matrix = raw_to_rgb_matrix(COLOR_MATRIX_D65, neutral)

    def ours():
        return tonemap(linear_rgb(dn, pattern, matrix, (black, 4095)), bits=16)[0]

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "frame.dng"
        write_dng(
            path,
            dn,
            cfa_pattern=pattern,
            black_level=black,
            white_level=4095,
            as_shot_neutral=neutral,
            color_matrix1=COLOR_MATRIX_A,
            color_matrix2=COLOR_MATRIX_D65,
            exposure_time=1 / 60,
            iso=100,
        )
        raw = rawpy.imread(str(path))

        def libraw():
            return raw.postprocess(
                demosaic_algorithm=rawpy.DemosaicAlgorithm.LINEAR,
                no_auto_bright=True,
                output_bps=16,
                use_camera_wb=True,
                gamma=(2.4, 12.92),
                user_flip=0,
            )

        t0 = time.perf_counter()
        fast = ours()
        t_first = time.perf_counter() - t0
        libraw()  # warm-up
        t_ours, t_libraw = median_times([ours, libraw], args.runs)
        torch_runs = max(1, args.runs // 2)
        with native_kernels(False):
            (t_torch,) = median_times([ours], torch_runs)
            code_diff = int(np.abs(fast.astype(np.int32) - ours().astype(np.int32)).max())
    print(f"12 MP ({w}×{h}) Bayer frame → 16-bit sRGB, {args.threads} threads, median of {args.runs} runs")
    print(
        f"  rawtool (§4.3 steps 3-9): {t_ours:.3f} s   C kernels; the first call, which loads them, "
        f"took {t_first:.3f} s"
    )
    print(f"  LibRaw postprocess:       {t_libraw:.3f} s")
    print(f"  ratio LibRaw / rawtool:   {t_libraw / t_ours:.2f}×")
    print(
        f"  rawtool torch path (no C compiler): {t_torch:.3f} s, median of {torch_runs}; "
        f"largest difference from the C kernels' image: {code_diff} code value(s)"
    )


if __name__ == "__main__":
    main()
