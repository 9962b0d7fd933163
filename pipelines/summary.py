"""Print what a pipeline run produced: held-out PSNR of the noisy input against the render,
files written per stage, and the pictures to look at.

    python pipelines/summary.py SCENE
"""

import sys
from pathlib import Path

from rawtool.scene import Scene, stage_table
from rawtool.stages.evaluate import EvalOutput


def db(value) -> str:
    """A PSNR figure as eval writes it (a float, or "inf")."""
    return f"{value:.2f} dB" if isinstance(value, float) else f"{value} dB"


def main(root: str) -> int:
    scene = Scene(root)
    status = scene.status()
    ev = status.get("eval", {}).get("manifest")
    print(f"summary of {scene.root}")
    if ev:
        f = ev["figures"]
        truth = ", ".join(sorted(set(EvalOutput.read(scene).ground_truth.values())))
        print(
            f"  held-out PSNR (affine-aligned sRGB, vs {truth}, {f['views']} views): "
            f"noisy input {db(f.get('noisy_input_psnr'))} → RawNeRF render {db(f.get('rawnerf_psnr'))}"
            + (f", LDR baseline {db(f['ldr_baseline_psnr'])}" if "ldr_baseline_psnr" in f else "")
        )
    print("  files written:")
    for name in stage_table():
        m = status[name]["manifest"]
        if m:
            seconds = m["timings"].get("total_s", 0)
            print(f"    {name + '/':<11} {len(m['outputs']):4d} files  {seconds:7.1f} s  ({status[name]['state']})")
    pictures = [
        *sorted(scene.stage_dir("eval").glob("panels/*.png"))[:3],
        scene.artifact("defocus", "png"),
        *sorted(scene.stage_dir("render").glob("*.mp4")),
    ]
    for p in pictures:
        if Path(p).is_file():
            print(f"  look at: {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
