"""A 12 MP capture end to end: synth → ingest → poses → bounds → train → render, per stage.

The capture is `rawtool synth --from-photos` of real 12 MP photos (default: the 23 iPhone 7
frames of ../shared/data/multiview/monstree, 4032×3024, `--orientation stored`: the sensor's
landscape pixels, as the phone's DNGs hold them), so that COLMAP has real geometry to match;
or, with `--preset P`, a procedural capture of `--views` frames (40 by default) at 4032×3024
(`synth --preset P --width 4032 --height 3024`), for a capture larger than the photos allow.
Every stage runs as `python -m rawtool STAGE` in its own process, as a user runs it; for each
the script prints wall seconds, peak resident memory (the process's own, from wait4), the bytes
the stage wrote (its folder), and for `train` the seconds from launch to its first training step
(launch → the first metrics row, less the training seconds that row reports) and for `render`
the rays per second (one held-out view at full size), and for `path` the camera path the
issue asks for (`render --path auto --downscale 2 --frames N`: a spiral forward-facing, an
ellipse around a 360° scene) with its seconds per frame, the MP4 encoder used (none without
one), and the time 60 frames take at that rate. It then checks the issue's goals: peak
RSS ≤ 6 GiB in every stage, a 12 MP view rendered in ≤ 3 minutes, train's first step within
30 s of launch.

    python benchmarks/full_size.py [--photos DIR | --preset 360] [--views N] [--budget 120] [--root DIR]
                                   [--max-image-size 1600] [--threads N] [--stages train,render]
                                   [--path-frames 60]

`--stages` runs only those stages on the scene `--root` already holds (e.g. `train,render` to
measure those two again after a change), and checks the goals of the stages it ran.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

GIB = 1 << 30
STAGES = ("synth", "ingest", "poses", "bounds", "train", "render", "path")
DEFAULT_PHOTOS = Path(__file__).resolve().parents[2] / "shared" / "data" / "multiview" / "monstree"


def folder_bytes(*paths: Path) -> int:
    return sum(p.stat().st_size for d in paths if d.exists() for p in d.rglob("*") if p.is_file())


def figures_of(scene: Path, stage: str) -> dict:
    """The `figures` of a stage's manifest ({} when the stage has not run)."""
    path = scene / stage / "manifest.json"
    return json.loads(path.read_text())["figures"] if path.is_file() else {}


def run_stage(args: list[str], env: dict, watch: Path | None = None) -> dict:
    """Run `python -m rawtool ARGS`; wall seconds, peak RSS (bytes) and, with `watch` (a
    metrics.csv being written), the seconds from launch to the first training step."""
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "rawtool", *args, "-q"], env=env, stdout=subprocess.DEVNULL)
    first_step = None
    while True:
        pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            break
        if watch is not None and first_step is None and watch.is_file():
            rows = list(csv.DictReader(watch.read_text().splitlines()))
            if rows:
                first_step = time.perf_counter() - t0 - float(rows[0]["wall_s"])
        time.sleep(0.2)
    wall = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"rawtool {' '.join(args)} failed (exit {os.waitstatus_to_exitcode(status)})")
    return {"wall_s": wall, "peak_rss": usage.ru_maxrss * 1024, "first_step_s": first_step}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--photos", type=Path, default=DEFAULT_PHOTOS, help="Folder of 12 MP photos.")
    ap.add_argument("--preset", default=None, help="A procedural capture of this synth preset instead of photos.")
    ap.add_argument("--views", type=int, default=None, help="Use N of the photos (spread evenly); --preset: 40.")
    ap.add_argument("--budget", type=float, default=120.0, help="train --time-budget seconds.")
    ap.add_argument("--max-image-size", type=int, default=1600, help="poses --max-image-size.")
    ap.add_argument("--threads", type=int, default=None, help="OMP/torch threads (default: all CPUs).")
    ap.add_argument("--root", type=Path, default=None, help="Keep the scene here (default: a temp folder).")
    ap.add_argument("--stages", default=",".join(STAGES), help="Run only these stages (of a --root scene).")
    ap.add_argument("--path-frames", type=int, default=60, help="Frames of the 2× downscaled camera path.")
    args = ap.parse_args()
    stages = args.stages.split(",")
    if set(stages) - set(STAGES):
        raise SystemExit(f"--stages: choose among {', '.join(STAGES)}")
    if stages != list(STAGES) and not args.root:
        raise SystemExit("--stages: needs --root, the scene whose other stages ran")
    if not args.preset and not args.photos.is_dir():
        raise SystemExit(f"{args.photos}: no such folder (../shared/data is beside the repository in dev sessions)")
    env = dict(os.environ)
    if args.threads:
        env["OMP_NUM_THREADS"] = env["RAWTOOL_THREADS"] = str(args.threads)
    tmp = None if args.root else tempfile.mkdtemp(prefix="full_size_")
    scene = args.root or Path(tmp) / "scene"
    s = str(scene)
    rows = []
    try:
        if args.preset:
            synth = ["synth", s, "--preset", args.preset, "--views", str(args.views or 40)]
            synth += ["--width", "4032", "--height", "3024", "--force"]
        else:
            synth = ["synth", s, "--from-photos", str(args.photos), "--orientation", "stored", "--iso", "1600"]
            synth += ["--force"] + (["--views", str(args.views)] if args.views else [])
        steps = [
            ("synth", synth, ("synth", "raw", "images")),
            ("ingest", ["ingest", s], ("ingest",)),
            ("poses", ["poses", s, "--force", "--max-image-size", str(args.max_image_size)], ("poses",)),
            ("bounds", ["bounds", s], ("bounds",)),
            ("train", ["train", s, "--time-budget", str(args.budget)], ("train",)),
        ]
        for name, argv, folders in steps:
            if name not in stages:
                continue
            watch = scene / ".train.partial" / "metrics.csv" if name == "train" else None
            r = run_stage(argv, env, watch)
            r.update(stage=name, bytes=folder_bytes(*(scene / f for f in folders)))
            rows.append(r)
            print(f"{name}: {r['wall_s']:.1f} s, peak RSS {r['peak_rss'] / GIB:.2f} GiB", file=sys.stderr, flush=True)
        if "render" in stages:
            held_out = json.loads((scene / "train" / "manifest.json").read_text())["output"]["holdout"][0]
            r = run_stage(["render", s, "--view", held_out], env)
            r.update(stage="render", bytes=folder_bytes(scene / "render"))
            render = json.loads((scene / "render" / "manifest.json").read_text())
            r["rays_per_s"] = render["figures"]["rays_per_s"]
            r["render_s"] = render["timings"]["render_s"]
            rows.append(r)
        if "path" in stages:
            r = run_stage(["render", s, "--path", "auto", "--downscale", "2", "--frames", str(args.path_frames)], env)
            r.update(stage="path", bytes=folder_bytes(scene / "render"))
            render = json.loads((scene / "render" / "manifest.json").read_text())
            r["rays_per_s"] = render["figures"]["rays_per_s"]
            r["render_s"] = render["timings"]["render_s"]
            r["size"] = (render["figures"]["width"], render["figures"]["height"])
            r["video"] = render["decisions"]["video"]["value"]
            rows.append(r)
        figures = {k: figures_of(scene, k) for k in ("ingest", "poses", "train")}
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)

    ingest, poses, train = figures["ingest"], figures["poses"], figures["train"]
    print(
        (f"\n{ingest['frames']} frames of {ingest['width']}×{ingest['height']}; " if ingest else "\n")
        + (f"COLMAP registered {poses['registered']}/{poses['images']}; " if poses else "")
        + (f"train: {train['steps']} steps in {train['train_seconds']} s; " if train else "")
        + f"load average {os.getloadavg()[0]:.1f}"
    )
    print(f"{'stage':8s} {'wall s':>8s} {'peak RSS GiB':>13s} {'written MiB':>12s}  notes")
    for r in rows:
        notes = ""
        if r["stage"] == "train" and r["first_step_s"] is not None:
            notes = f"first step {r['first_step_s']:.1f} s after launch"
        if r["stage"] == "render":
            notes = f"one {ingest['width']}×{ingest['height']} view: {r['render_s']:.1f} s, {r['rays_per_s']:,} rays/s"
        if r["stage"] == "path":
            per = r["render_s"] / args.path_frames
            notes = (
                f"{args.path_frames} frames of {r['size'][0]}×{r['size'][1]}: {per:.1f} s each, "
                f"{r['rays_per_s']:,} rays/s (60 frames: {60 * per / 60:.1f} min), video {r['video'] or 'none'}"
            )
        print(f"{r['stage']:8s} {r['wall_s']:8.1f} {r['peak_rss'] / GIB:13.2f} {r['bytes'] / (1 << 20):12.1f}  {notes}")
    peak = max(r["peak_rss"] for r in rows)
    rendered = next((r["render_s"] for r in rows if r["stage"] == "render"), None)
    first = next((r["first_step_s"] for r in rows if r["stage"] == "train"), None)
    print("\ngoals:")
    print(f"  peak RSS ≤ 6 GiB in every stage run: {peak / GIB:.2f} GiB, {'met' if peak <= 6 * GIB else 'NOT met'}")
    if rendered is not None:
        print(f"  12 MP view in ≤ 180 s: {rendered:.1f} s, {'met' if rendered <= 180 else 'NOT met'}")
    if first is not None:
        print(f"  train's first step ≤ 30 s after launch: {first:.1f} s, {'met' if first <= 30 else 'NOT met'}")


if __name__ == "__main__":
    main()
