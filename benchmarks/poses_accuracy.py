"""Pose and bounds error against run time on synthetic scenes: `demo` and the dark, noisy preset.

For each preset: `synth` (ground-truth cameras and depth maps), then `rawtool poses` and
`rawtool bounds` as a user runs them. Prints one row per COLMAP attempt (seed, options,
registered images, reprojection error, rotation error and camera-position error after a
similarity alignment, seconds for extraction / matching / mapping) and the bounds against the
true depth range of the visible geometry.

`--dark-min-registered` lowers the share of the dark preset's views that must register (for
darker variants whose fast-shutter JPEGs defeat SIFT); a run that fails still prints its rows.

    python benchmarks/poses_accuracy.py [--presets demo dark] [--views N] [--keep DIR]
"""

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from rawtool.scene import Scene
from rawtool.stages import bounds, poses, synth


def attempt_rows(preset: str, n: int, attempts: list) -> list[str]:
    rows = []
    for a in attempts:
        opts = ", ".join(f"{k}={v:g}" for k, v in a["options"].items()) or "COLMAP defaults"
        err = (
            f"{a['rotation_error_deg']:6.3f} {a['rotation_error_max_deg']:6.3f} "
            f"{100 * a['position_error_spread']:6.2f} {100 * a['position_error_max_spread']:6.2f}"
            if "rotation_error_deg" in a
            else f"{'—':>6} {'—':>6} {'—':>6} {'—':>6}"
        )
        reproj = f"{a['mean_reprojection_error_px']:5.2f}" if a["mean_reprojection_error_px"] is not None else "   — "
        rows.append(
            f"{preset:<5} {a['attempt']:>2} {a['seed']:>4} {a['registered']:>3}/{n:<3} {reproj} {err} "
            f"{a['extract_s']:6.1f} {a['match_s']:6.1f} {a['map_s']:6.1f} {a['seconds']:6.1f}  {opts}"
        )
    return rows


def run_preset(root: Path, preset: str, views: int | None, min_registered: float) -> None:
    scene = Scene(root / preset)
    t0 = time.perf_counter()
    synth.run(scene, synth.SynthOptions(preset=preset, views=views), progress=False)
    print(f"\n{preset}: synth {time.perf_counter() - t0:.1f} s")
    header = (
        f"{'scene':<5} {'#':>2} {'seed':>4} {'reg':>7} {'px':>5} {'rot°':>6} {'max':>6} {'pos%':>6} {'max':>6} "
        f"{'extr s':>6} {'match':>6} {'map':>6} {'total':>6}  options"
    )
    print(header)
    try:
        m = poses.run(scene, poses.PosesOptions(min_registered=min_registered), progress=False)
    except poses.PosesFailed as e:
        n = len(scene.image_files())
        print("\n".join(attempt_rows(preset, n, e.attempts)))
        print(f"  poses failed: {e.message}")
        return
    n = m["figures"]["images"]
    print("\n".join(attempt_rows(preset, n, m["decisions"]["attempts"]["value"])))
    print(
        f"  rot° / pos%: mean and max over registered views after a similarity alignment on the camera "
        f"centres and axes; pos% of the true camera spread ({m['figures'].get('position_error_extent', 0) * 100:.3f} % "
        f"of the scene extent); poses total {m['timings']['total_s']:.1f} s"
    )
    b = bounds.run(scene)["figures"]
    print(
        f"  bounds (true units): near {b['near_true_units']:.3f} vs true {b['true_near']:.3f}, far "
        f"{b['far_true_units']:.3f} vs true {b['true_far']:.3f}; encloses truth: {b['encloses_truth']}, "
        f"width {b['width_ratio']:.2f}× the true range; "
        f"per-view |near/true - 1| {100 * b['view_near_rel_error']:.1f} %, "
        f"|far/true - 1| {100 * b['view_far_rel_error']:.1f} %; layout {b['layout']}"
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="+", default=["demo", "dark"], choices=sorted(synth.PRESETS))
    ap.add_argument("--views", type=int, help="override the presets' number of views")
    ap.add_argument(
        "--dark-min-registered",
        type=float,
        default=1.0,
        help="share of the dark preset's views that must register (default 1: all)",
    )
    ap.add_argument("--keep", type=Path, help="write the scenes here (default: a temp folder, removed)")
    args = ap.parse_args()
    root = args.keep or Path(tempfile.mkdtemp(prefix="rawtool-poses-bench-"))
    try:
        for preset in args.presets:
            run_preset(root, preset, args.views, args.dark_min_registered if preset == "dark" else 1.0)
    finally:
        if args.keep is None:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
