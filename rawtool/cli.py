"""The `rawtool` command line: one thin command per stage (parse, call the stage, summarise)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from rawtool.errors import RawtoolError
from rawtool.scene import STAGES, Scene


class RawtoolGroup(click.Group):
    """Turns expected failures into one line on stderr and exit code 2; Ctrl-C into 130."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except RawtoolError as e:
            click.echo(f"rawtool: error: {e.message}", err=True)
            sys.exit(e.exit_code)
        except KeyboardInterrupt:
            click.echo("rawtool: interrupted; the previous state of the scene is intact "
                       "(rerun the command to resume training)", err=True)
            sys.exit(130)


scene_arg = click.argument("scene", type=click.Path(file_okay=False, path_type=Path))
quiet_opt = click.option("--quiet", "-q", is_flag=True, help="No progress bars.")


def print_result(manifest: dict, as_json: bool, where: str) -> None:
    """A stage's manifest as JSON (`--json`), or its summary and where its outputs are."""
    if as_json:
        click.echo(json.dumps(manifest, indent=2))
        return
    summarise(manifest)
    click.echo(where)


def summarise(manifest: dict) -> None:
    """Print a stage's decisions and key figures."""
    click.echo(f"{manifest['stage']}: done in {manifest['timings'].get('total_s', 0):.1f} s")
    for name, d in manifest["decisions"].items():
        click.echo(f"  {name}: {d['why']}")
    figures = ", ".join(f"{k}={_fmt(v)}" for k, v in manifest["figures"].items())
    if figures:
        click.echo(f"  {figures}")


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list):
        return "[" + ", ".join(map(_fmt, v)) + "]"
    return str(v)


@click.group(cls=RawtoolGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="rawtool")
def main():
    """rawtool: noisy camera raw bursts → HDR 3D scenes (RawNeRF).

    Each command runs one stage on a scene folder and writes its artifacts and a
    manifest.json into SCENE/<stage>/. `rawtool status SCENE` shows what is done.
    """


@main.command()
@scene_arg
@click.option("--preset", default="demo", show_default=True,
              help="demo (small, clean), dark (dark, noisy, two shutter speeds, emitters) or 360.")
@click.option("--views", type=int, help="Number of views.")
@click.option("--width", type=int, help="Image width in pixels.")
@click.option("--height", type=int, help="Image height in pixels.")
@click.option("--layout", type=click.Choice(["forward", "360"]), help="Forward-facing or 360° cameras.")
@click.option("--shutter", "shutters", type=float, multiple=True,
              help="Shutter time in seconds; repeat for a multi-exposure scene.")
@click.option("--iso", type=float, help="ISO (sets shot and read noise).")
@click.option("--brightness", type=float, help="Normalised raw value of a white surface at the longest shutter.")
@click.option("--emitters", type=int, help="Small emitters 100-1000× brighter than the diffuse surfaces.")
@click.option("--cfa", type=click.Choice(["RGGB", "BGGR", "GRBG", "GBRG"]), help="Bayer pattern.")
@click.option("--hot-pixels", type=int, help="Number of stuck-at-white pixels per frame.")
@click.option("--saturated-row/--no-saturated-row", default=None, help="Saturate the first row (as iPhone raws).")
@click.option("--miscalibration", type=float, nargs=3,
              help="Per-channel gain of the fast shutters (§4.4), e.g. 0.89 0.93 0.75.")
@click.option("--noise/--no-noise", default=None, help="Shot + read noise (default on); --no-noise: quantisation only.")
@click.option("--optics-blur", type=float,
              help="σ in pixels of the lens's Gaussian PSF (default 1.0; 0: a perfect lens, aliased).")
@click.option("--seed", type=int, help="Random seed (geometry, textures, cameras, noise).")
@click.option("--force", is_flag=True, help="Replace raw/ and images/ if the folder has them.")
@quiet_opt
def synth(scene, preset, views, width, height, layout, shutters, iso, brightness, emitters, cfa,
          hot_pixels, saturated_row, miscalibration, noise, optics_blur, seed, force, quiet):
    """Make a synthetic raw scene with ground truth in SCENE."""
    from rawtool.stages import synth as stage

    cfg = stage.config_for(
        preset, views=views, width=width, height=height, layout=layout,
        shutters=list(shutters) or None, iso=iso, brightness=brightness, emitters=emitters, cfa=cfa,
        hot_pixels=hot_pixels, saturated_row=saturated_row,
        miscalibration=list(miscalibration) if miscalibration else None, noise=noise,
        optics_blur=optics_blur, seed=seed,
    )
    summarise(stage.run(Scene(scene), cfg, force=force, progress=not quiet))


@main.command()
@scene_arg
@click.option("--bin", "bin2x2", is_flag=True, help="Downsample 2× by 2×2 Bayer-block binning.")
@click.option("--exposure-time", type=float,
              help="Shutter time in seconds for frames whose EXIF has none.")
@quiet_opt
def ingest(scene, bin2x2, exposure_time, quiet):
    """Read SCENE/raw/*.dng into normalised Bayer data + metadata."""
    from rawtool.stages import ingest as stage

    summarise(stage.run(Scene(scene), bin2x2=bin2x2, exposure_time=exposure_time, progress=not quiet))


@main.command()
@click.argument("source", type=click.Path(path_type=Path))
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path),
              help="Output PNG (for a DNG or EXR SOURCE).")
@click.option("--frames", help="Comma-separated frame names (for a scene SOURCE; default all).")
@click.option("--curve", type=click.Choice(["srgb", "reinhard", "log"]), default="srgb", show_default=True,
              help="srgb: §4.3 steps 7-9; reinhard / log: HDR curves on the step-6 output.")
@click.option("--percentile", type=float, default=97.0, show_default=True,
              help="Exposure: this percentile of the linear image maps to white (eq. 25).")
@click.option("--exposure", type=float, help="Exposure: this linear value maps to white (overrides --percentile).")
@click.option("--ev", type=float, default=0.0, show_default=True, help="Exposure compensation in stops.")
@click.option("--white", type=float, help="HDR curves: the exposure-normalised value mapped to white (default max).")
@click.option("--bits", type=click.Choice(["8", "16"]), default="8", show_default=True, help="PNG bit depth.")
@click.option("--linear-out", help="Also write the colour-corrected linear image (step 6) as EXR: "
              "a file path for a file SOURCE; any value for a scene (EXRs beside the PNGs).")
@quiet_opt
def tonemap(source, output, frames, curve, percentile, exposure, ev, white, bits, linear_out, quiet):
    """Postprocess a DNG file, a linear EXR, or an ingested SCENE to PNG."""
    from rawtool.stages import tonemap as stage

    opts = stage.TonemapOptions(curve, percentile, exposure, ev, white, int(bits))
    if source.is_dir():
        names = [f.strip() for f in frames.split(",")] if frames else None
        summarise(stage.run_scene(Scene(source), opts, names, linear_out=bool(linear_out), progress=not quiet))
        return
    if output is None:
        raise RawtoolError(f"{source}: a file needs an output; pass -o OUT.png")
    info = stage.run_file(source, output, opts, Path(linear_out) if linear_out else None)
    click.echo(f"{info['output']}: {info['kind']}, white at {info['exposure']:.4g}")


@main.command()
@scene_arg
@click.option("--json", "as_json", is_flag=True, help="Print every stage's state and manifest as JSON.")
def status(scene, as_json):
    """Show each stage of SCENE: done / stale / missing, with time and key figures."""
    sc = Scene(scene)
    if not sc.root.is_dir():
        raise RawtoolError(f"{scene}: no such scene folder")
    st = sc.status()
    if as_json:
        click.echo(json.dumps({"scene": str(sc.root), "stages": st}, indent=2))
        return
    for name, s in st.items():
        m = s["manifest"]
        line = f"{name:<8} {s['state']:<8}"
        if m:
            figures = ", ".join(f"{k}={_fmt(v)}" for k, v in list(m["figures"].items())[:5])
            line += f" {m['finished']}  {m['timings'].get('total_s', 0):7.1f} s  {figures}"
        else:
            line += f" run `{STAGES[name].command_for(scene)}`" if name != "synth" else ""
        click.echo(line.rstrip())
        for r in s["reasons"]:
            click.echo(f"{'':17}{r}")



@main.command()
@scene_arg
@click.option("--camera-model", default="SIMPLE_RADIAL", show_default=True,
              type=click.Choice(["SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"]),
              help="COLMAP camera model, one camera shared by all images.")
@click.option("--matcher", default="auto", show_default=True, type=click.Choice(["auto", "exhaustive", "sequential"]),
              help="Image pairs to match: auto = exhaustive up to 100 images, else sequential with loop closure.")
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed of attempt 1 (attempt k uses seed + k - 1).")
@click.option("--attempts", type=int, default=5, show_default=True, help="Mapping attempts before giving up.")
@click.option("--min-registered", type=float, default=1.0, show_default=True,
              help="Share of the images that must register (1 = all); below it, retry.")
@click.option("--max-image-size", type=int, default=1600, show_default=True,
              help="Longest side in pixels for SIFT (keypoints are scaled back); 0 = full size.")
@click.option("--option", "options", multiple=True, metavar="[ATTEMPT:]KEY=VALUE",
              help="A COLMAP option for one attempt (a number) or all (default), e.g. 1:init_min_num_inliers=50; "
                   "repeatable. Keys: init_min_num_inliers, init_min_tri_angle, abs_pose_min_num_inliers, "
                   "sift_peak_threshold, … (see README).")
@click.option("--force", is_flag=True, help="Run COLMAP even when the scene ships poses (sparse/0, poses_bounds.npy).")
@click.option("--json", "as_json", is_flag=True, help="Print the manifest as JSON instead of a summary.")
@quiet_opt
def poses(scene, camera_model, matcher, seed, attempts, min_registered, max_image_size, options, force, as_json, quiet):
    """Estimate camera poses of SCENE with COLMAP (or read the poses it ships)."""
    from rawtool.stages import poses as stage

    cfg = stage.PosesConfig(camera_model=camera_model, matcher=matcher, seed=seed, attempts=attempts,
                            min_registered=min_registered, max_image_size=max_image_size,
                            options=stage.parse_options(options))
    manifest = stage.run(Scene(scene), cfg, force=force, progress=not quiet)
    click.echo(json.dumps(manifest, indent=2)) if as_json else summarise(manifest)


@main.command()
@scene_arg
@click.option("--percentiles", type=float, nargs=2, metavar="LOW HIGH",
              help="Per-image near/far percentiles of the point depths [default: 0.1 99.9, as LLFF; 1 99 with --tighten].")
@click.option("--near", type=float, help="Override the scene's near bound (scene units of poses/cameras.json).")
@click.option("--far", type=float, help="Override the scene's far bound.")
@click.option("--tighten", is_flag=True, help="Tighter bounds: 1st/99th percentiles and no 0.9 near margin "
              "(COLMAP's bounds are often too wide, supplement).")
@click.option("--max-error", type=float, default=2.0, show_default=True,
              help="Keep points with reprojection error up to this many pixels (at the SIFT image size).")
@click.option("--min-track-length", type=int, default=3, show_default=True,
              help="Keep points seen in at least this many images.")
@click.option("--layout", default="auto", show_default=True, type=click.Choice(["auto", "forward", "360"]),
              help="Training normalisation: forward-facing (NDC) or 360° (contracted); auto detects it from the cameras.")
@click.option("--json", "as_json", is_flag=True, help="Print the manifest as JSON instead of a summary.")
def bounds(scene, percentiles, near, far, tighten, max_error, min_track_length, layout, as_json):
    """Near/far bounds per image and for SCENE, and its training normalisation."""
    from rawtool.stages import bounds as stage

    cfg = stage.BoundsConfig(percentiles=tuple(percentiles) if percentiles else None, near=near, far=far,
                             tighten=tighten, max_error=max_error, min_track_length=min_track_length, layout=layout)
    manifest = stage.run(Scene(scene), cfg)
    click.echo(json.dumps(manifest, indent=2)) if as_json else summarise(manifest)


@main.command()
@scene_arg
@click.option("--steps", type=int, default=3000, show_default=True, help="Training steps (the schedule's length).")
@click.option("--time-budget", type=float, default=150.0, show_default=True,
              help="Seconds of training; the schedule ends with the budget (0: steps only).")
@click.option("--device", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True, help="Torch device.")
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed (reproducible with --time-budget 0).")
@click.option("--mode", type=click.Choice(["raw", "ldr"]), default="raw", show_default=True,
              help="raw: RawNeRF on the raw data; ldr: the LDR-NeRF baseline on postprocessed sRGB images.")
@click.option("--regulariser", type=click.Choice(["weight_variance", "distortion", "none"]),
              default="weight_variance", show_default=True, help="Weight regulariser (supplement §3.2).")
@click.option("--regulariser-weight", type=float, default=1e-2, show_default=True,
              help="Its weight relative to the rendering loss (1e-2 … 1e-1).")
@click.option("--regulariser-anneal", type=float, default=0.0, show_default=True,
              help="Fraction of training over which the weight ramps 0 → 1 (0: constant).")
@click.option("--holdout-every", type=int, default=8, show_default=True, help="Hold out every N-th view.")
@click.option("--holdout", multiple=True, help="Hold out this view (repeatable; overrides --holdout-every).")
@click.option("--eval-every", "eval_every_s", type=float, default=30.0, show_default=True,
              help="Training seconds between held-out evaluations.")
@click.option("--checkpoint-every", "checkpoint_every_s", type=float, default=30.0, show_default=True,
              help="Training seconds between checkpoints (an interrupted run resumes from the last).")
@click.option("--batch-rays", type=int, default=2048, show_default=True, help="Rays per training step.")
@click.option("--epsilon", type=float, default=1e-3, show_default=True,
              help="ε of the reweighted loss's weight (sg(ŷ) + ε)^-p (eq. 18); 1e-2 suits very dark data.")
@click.option("--power", type=float, default=1.0, show_default=True, help="p of that weight (eq. 18).")
@quiet_opt
def train(scene, steps, time_budget, device, seed, mode, regulariser, regulariser_weight, regulariser_anneal,
          holdout_every, holdout, eval_every_s, checkpoint_every_s, batch_rays, epsilon, power, quiet):
    """Train RawNeRF on SCENE (resumes an interrupted run); metrics.csv and checkpoints in
    SCENE/train/ (SCENE/train_ldr/ with --mode ldr)."""
    from rawtool.stages import train as stage

    if device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise RawtoolError("--device cuda: torch sees no CUDA device here; use --device cpu")
    opts = stage.TrainOptions(steps=steps, time_budget=time_budget or None, device=device, seed=seed, mode=mode,
                              regulariser=regulariser, regulariser_weight=regulariser_weight,
                              regulariser_anneal=regulariser_anneal, holdout_every=holdout_every,
                              holdout=list(holdout), eval_every_s=eval_every_s,
                              checkpoint_every_s=checkpoint_every_s, batch_rays=batch_rays, epsilon=epsilon,
                              power=power)
    summarise(stage.run(Scene(scene), opts, progress=not quiet))


@main.command()
@scene_arg
@click.option("--mode", type=click.Choice(["raw", "ldr"]), default="raw", show_default=True,
              help="raw: the RawNeRF run (train/); ldr: the LDR baseline (train_ldr/).")
def report(scene, mode):
    """Plot error against run time of SCENE's training (train/report.png) and print a table."""
    from rawtool.stages import report as stage
    from rawtool.stages.train import stage_name

    png, text = stage.run(Scene(scene), stage_name(mode))
    click.echo(text)
    click.echo(f"plot: {png}")


def _view_files(values, option: str) -> dict:
    """{view: Path} from repeated VIEW=FILE values."""
    out = {}
    for v in values:
        view, sep, path = v.partition("=")
        if not sep or not view or not path:
            raise RawtoolError(f"{option} {v!r}: expected VIEW=FILE, e.g. view_000=clean.dng")
        out[view] = Path(path)
    return out


size_opt = click.option("--size", type=int, nargs=2, metavar="W H", help="Output size in pixels (default: the frames').")
downscale_opt = click.option("--downscale", type=float, default=1.0, show_default=True,
                             help="Output size = the frames' size / this factor (ignored with --size).")
exposure_opt = click.option("--exposure", type=float,
                            help="Linear value mapped to white in the PNGs [default: 97th percentile of a training view].")
ev_opt = click.option("--ev", type=float, default=0.0, show_default=True, help="Exposure compensation of the PNGs in stops.")
fps_opt = click.option("--fps", type=float, default=24.0, show_default=True, help="Frame rate of the MP4s.")
device_opt = click.option("--device", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True,
                          help="Torch device.")
json_opt = click.option("--json", "as_json", is_flag=True, help="Print the manifest as JSON instead of a summary.")


@main.command()
@scene_arg
@click.option("--path", "paths", multiple=True, type=click.Choice(["test", "train", "views", "spiral", "ellipse", "auto"]),
              help="Frame set, repeatable: held-out views, training views, --view views, or a camera path "
                   "(auto: spiral for forward-facing scenes, ellipse for 360°) [default: test and auto].")
@click.option("--view", "views", multiple=True, help="Render this posed view (repeatable; adds --path views).")
@click.option("--frames", type=int, default=60, show_default=True, help="Frames of each camera path.")
@size_opt
@downscale_opt
@exposure_opt
@ev_opt
@fps_opt
@click.option("--half", is_flag=True, help="Half-float EXRs (lossless zip either way) instead of float.")
@click.option("--chunk", type=int, default=8192, show_default=True, help="Rays per chunk (bounds the memory).")
@device_opt
@json_opt
@quiet_opt
def render(scene, paths, views, frames, size, downscale, exposure, ev, fps, half, chunk, device, as_json, quiet):
    """Render the trained model of SCENE: EXR (camera and linear RGB), depth, opacity, PNG, MP4."""
    from rawtool.stages import render as stage

    _check_device(device)
    opts = stage.RenderOptions(paths=tuple(paths) or ("test", "auto"), views=tuple(views), frames=frames,
                               size=tuple(size) if size else None, downscale=downscale, exposure=exposure, ev=ev,
                               fps=fps, half=half, chunk=chunk, device=device)
    manifest = stage.run(Scene(scene), opts, progress=not quiet)
    print_result(manifest, as_json, f"  outputs in {Path(scene) / 'render'}/")


@main.command(name="eval")
@scene_arg
@click.option("--view", "views", multiple=True, help="Evaluate this view (repeatable) [default: the held-out views].")
@click.option("--truth", multiple=True, metavar="VIEW=FILE",
              help="Clean ground truth of a view: a DNG or a camera-RGB EXR (repeatable) [default: synth's clean views].")
@click.option("--mask", multiple=True, metavar="VIEW=PNG",
              help="Foreground mask of a view (non-zero = foreground) for the masked metrics (repeatable).")
@click.option("--crop", type=int, default=16, show_default=True, help="Border pixels left out of the metrics.")
@click.option("--percentile", type=float, default=97.0, show_default=True,
              help="Display exposure: this percentile of the ground truth maps to white.")
@click.option("--error-max", type=float, default=0.2, show_default=True, help="Error map: this sRGB error is white.")
@click.option("--chunk", type=int, default=8192, show_default=True, help="Rays per chunk (bounds the memory).")
@device_opt
@json_opt
@quiet_opt
def evaluate(scene, views, truth, mask, crop, percentile, error_max, chunk, device, as_json, quiet):
    """Affine-aligned PSNR/SSIM of SCENE's held-out views; eval/eval.json and comparison panels."""
    from rawtool.stages import evaluate as stage

    _check_device(device)
    opts = stage.EvalOptions(views=list(views), truth=_view_files(truth, "--truth"), mask=_view_files(mask, "--mask"),
                             crop=crop, percentile=percentile, error_max=error_max, chunk=chunk, device=device)
    manifest = stage.run(Scene(scene), opts, progress=not quiet)
    out = Path(scene) / "eval"
    print_result(manifest, as_json, f"  panels in {out / 'panels'}/, metrics in {out / 'eval.json'}")


@main.command()
@scene_arg
@click.option("--planes", type=int, default=32, show_default=True, help="MPI planes, linear in disparity between the bounds.")
@click.option("--samples-per-plane", type=int, default=4, show_default=True,
              help="Density samples per plane's slab when baking the MPI.")
@click.option("--focus-plane", type=float, help="Focus on this plane index (0 = farthest; fractional allowed).")
@click.option("--focus-depth", type=float, help="Focus at this depth (scene units) [default: median depth of the image centre].")
@click.option("--aperture", type=float, default=0.5, show_default=True,
              help="Δr: blur radius in pixels per plane of distance from the focus plane (0: all in focus).")
@click.option("--shift", type=float, nargs=2, default=(0.0, 0.0), show_default=True, metavar="DX DY",
              help="Δd: lateral camera shift in pixels per plane index.")
@click.option("--focus-pull", type=int, default=0, show_default=True,
              help="Also render this many frames with the focus swept from far to near (+ MP4).")
@size_opt
@downscale_opt
@exposure_opt
@ev_opt
@fps_opt
@device_opt
@json_opt
@quiet_opt
def defocus(scene, planes, samples_per_plane, focus_plane, focus_depth, aperture, shift, focus_pull, size, downscale,
            exposure, ev, fps, device, as_json, quiet):
    """Synthetic defocus of SCENE (supplement §7): bake a multiplane image once, then Algorithm 1."""
    from rawtool.stages import defocus as stage

    _check_device(device)
    opts = stage.DefocusOptions(planes=planes, samples_per_plane=samples_per_plane, focus_plane=focus_plane,
                                focus_depth=focus_depth, aperture=aperture, shift=tuple(shift), focus_pull=focus_pull,
                                size=tuple(size) if size else None, downscale=downscale, exposure=exposure, ev=ev,
                                fps=fps, device=device)
    manifest = stage.run(Scene(scene), opts, progress=not quiet)
    print_result(manifest, as_json, f"  image: {Path(scene) / 'defocus' / 'defocus.png'}")


def _check_device(device: str) -> None:
    if device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise RawtoolError("--device cuda: torch sees no CUDA device here; use --device cpu")
