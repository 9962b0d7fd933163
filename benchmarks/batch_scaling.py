"""`rawtool batch` and data-parallel training on this machine: how they scale.

1. Batch: 4 demo-sized scenes (`synth --preset demo`: 24 views of 240×180, copied four times)
   through ingest → poses (COLMAP) → bounds → train (`--steps`, no time budget, held-out views
   scored at the end only: the same work everywhere) → render (the held-out views) → eval,
   each time from scratch, with `--jobs 1` (the baseline), `--jobs 2` and `--executor ray` (a
   local Ray, `--cpus 1` per task: 2 tasks at once on 2 cores); wall time (Ray's start-up
   included) and its ratio to the baseline, and each stage's median seconds over the scenes.
2. DDP: steps/s of the trainer on one of those scenes (its final field size from the first
   step), one process on all the CPUs against 2 gloo ranks on half of them each, the same
   total batch; the median over 10-step intervals after the first (TorchInductor compiles
   there), and the time of one all-reduce of all the gradients in the 2-rank group.

    python benchmarks/batch_scaling.py [--root DIR] [--steps 150] [--ddp-steps 60] [--skip-batch] [--skip-ddp]

The machine may be shared: the load average (`uptime`) is printed with the figures.
"""

import argparse
import csv
import os
import shutil
import socket
import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from rawtool.scene import Scene
from rawtool.stages import batch, render, synth, train

STAGES = ("ingest", "poses", "bounds", "train", "render", "eval")
SCENES = 4


def load_average() -> str:
    return "load average " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


def fresh_scenes(template: Path, root: Path) -> list[Path]:
    """SCENES copies of the template's inputs (raw/, images/) under `root`, nothing run yet."""
    shutil.rmtree(root, ignore_errors=True)
    for i in range(SCENES):
        for part in ("raw", "images"):
            shutil.copytree(template / part, root / f"scene{i}" / part)
    return sorted(root.iterdir())


def run_batch(template: Path, root: Path, steps: int, **how) -> tuple[float, dict]:
    """Wall seconds of one batch from scratch, and stage → median seconds over the scenes."""
    # No time budget nor time-based evaluations or checkpoints: the same work however slow the steps.
    fixed = train.TrainOptions(steps=steps, time_budget=0, eval_every_s=1e9, checkpoint_every_s=1e9)
    passed = {"train": fixed, "render": render.RenderOptions(paths=("test",))}
    opts = batch.BatchOptions(stages=STAGES, passed=passed, **how)
    scenes = fresh_scenes(template, root)
    t0 = time.perf_counter()
    result = batch.run(scenes, opts, progress=False)
    wall = time.perf_counter() - t0
    assert not result["failed"], result["failed"]
    per_stage = {s: statistics.median(row[s]["seconds"] for row in result["scenes"].values()) for s in STAGES}
    return wall, per_stage


def batch_scaling(work: Path, steps: int) -> Path:
    template = work / "template"
    if not (template / "raw").is_dir():
        synth.run(Scene(template), synth.SynthOptions(preset="demo"), progress=False)
    print(f"batch: {SCENES} demo scenes, stages {', '.join(STAGES)} (train {steps} steps); {load_average()}")
    print(f"{'how':<22} {'wall s':>8} {'ratio':>6}  " + "  ".join(f"{s:>7}" for s in STAGES))
    baseline = None
    for label, how in (
        ("--jobs 1", {"jobs": 1}),
        ("--jobs 2", {"jobs": 2}),
        ("--executor ray", {"executor": "ray", "cpus": 1}),
    ):
        wall, per_stage = run_batch(template, work / label.replace(" ", "").strip("-"), steps, **how)
        baseline = baseline or wall
        cells = "  ".join(f"{per_stage[s]:7.1f}" for s in STAGES)
        print(f"{label:<22} {wall:8.1f} {wall / baseline:6.2f}  {cells}   ({load_average()})", flush=True)
    return work / "jobs1" / "scene0"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def steps_per_second(metrics: Path) -> float:
    """The median steps/s over the 10-step intervals of metrics.csv after the first."""
    with open(metrics, newline="") as f:
        rows = [(int(r["step"]), float(r["wall_s"])) for r in csv.DictReader(f)]
    return statistics.median((b[0] - a[0]) / (b[1] - a[1]) for a, b in zip(rows[1:], rows[2:]))


def rank_main(rank: int, port: int, data, space, cfg, out: str, threads: int, reduce_ms: list):
    """One of 2 ranks: train, then time the all-reduce of the trained model's gradients."""
    import torch

    from nerf import distributed
    from nerf.trainer import train as train_loop

    os.environ.update(RANK=str(rank), WORLD_SIZE="2", LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1")
    os.environ["MASTER_PORT"] = str(port)
    torch.set_num_threads(threads)
    with distributed.joined("cpu"):
        result = train_loop(data, space, cfg, out)
        params = [p for p in result.model.parameters() if p.requires_grad]
        for p in params:
            p.grad = torch.ones_like(p)
        times = []
        for _ in range(10):
            t0 = time.perf_counter()
            distributed.average(params, [0.0])
            times.append(1000 * (time.perf_counter() - t0))
        if rank == 0:
            reduce_ms.append((statistics.median(times), sum(p.numel() for p in params)))


def ddp_scaling(scene_root: Path, work: Path, steps: int) -> None:
    import torch
    import torch.multiprocessing as mp

    from nerf.trainer import train as train_loop

    cpus = len(os.sched_getaffinity(0))
    p = train.prepare(Scene(scene_root), train.TrainOptions(eval_views=1))
    cfg = replace(p.config, steps=steps, growth=(), time_budget=None, eval_every_s=0, checkpoint_every_s=1e9)
    cfg = replace(cfg, log_every=10)
    torch.set_num_threads(cpus)
    train_loop(p.data, p.space, cfg, work / "one")
    one = steps_per_second(work / "one" / "metrics.csv")
    with mp.Manager() as manager:
        reduce_ms = manager.list()
        args = (free_port(), p.data, p.space, cfg, str(work / "two"), max(1, cpus // 2), reduce_ms)
        mp.spawn(rank_main, args=args, nprocs=2)
        ms, floats = reduce_ms[0]
    two = steps_per_second(work / "two" / "metrics.csv")
    print(
        f"DDP on {scene_root.name}: colour grid {cfg.resolution}, {cfg.batch_rays} rays per step; {load_average()}\n"
        f"  1 process, {cpus} threads: {one:.2f} steps/s ({1000 / one:.0f} ms/step)\n"
        f"  2 gloo ranks, {max(1, cpus // 2)} thread(s) each: {two:.2f} steps/s ({1000 / two:.0f} ms/step), "
        f"ratio {two / one:.2f}\n"
        f"  all-reduce of the gradients ({floats / 1e6:.1f} M floats, {4 * floats / 2**20:.0f} MiB): "
        f"{ms:.0f} ms, {ms / (1000 / two):.0%} of a 2-rank step"
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, help="work folder (default: a temporary one)")
    ap.add_argument("--steps", type=int, default=150, help="training steps of each scene in the batch")
    ap.add_argument("--ddp-steps", type=int, default=60, help="training steps of each DDP run")
    ap.add_argument("--skip-batch", action="store_true")
    ap.add_argument("--skip-ddp", action="store_true")
    args = ap.parse_args()
    work = args.root or Path(tempfile.mkdtemp(prefix="batch_scaling_"))
    scene = work / "jobs1" / "scene0"
    if not args.skip_batch:
        scene = batch_scaling(work, args.steps)
    if not args.skip_ddp:
        ddp_scaling(scene, work / "ddp", args.ddp_steps)


if __name__ == "__main__":
    main()
