"""`rawtool eval`: affine-aligned PSNR and SSIM of held-out views, and comparison panels.

Per view (the training run's held-out views, or those named): the RawNeRF render, the LDR
baseline's render (when `rawtool train --mode ldr` has written `train_ldr/`) and the noisy
input, each compared with the ground truth:
- ground truth: a clean frame the user names (`--truth VIEW=FILE`, a DNG or an EXR in camera
  RGB at any scale: the paper's tripod-merged frames), else the clean synthetic view of
  `synth`, else the noisy held-out frame itself (the manifest says which);
- alignment (supplement eqs. 29-30) in the truth's own domain: per RGGB plane for a mosaic
  truth, per colour channel for a camera-RGB truth; then the standard postprocessing (§4.3)
  with the truth's exposure (its 97th percentile). The LDR baseline renders sRGB: it is
  aligned per RGB plane against the tonemapped truth;
- metrics in sRGB after cropping `crop` pixels at each border: PSNR and SSIM (scikit-image),
  unmasked, and masked where a foreground mask exists (`--mask VIEW=PNG`, non-zero =
  foreground, or the truth EXR's alpha channel).
Renders are made at each view's own exposure, at full size.

`eval.json`: per view and method {"unmasked": {psnr, ssim, psnr_infinite}, "masked": … or
null}, and their means over views. JSON has no infinity: a PSNR is written as null with
`psnr_infinite: true` when the aligned image equals the truth exactly. Panels: `panels/VIEW.png`,
noisy input | LDR baseline | RawNeRF | ground truth | error map of RawNeRF.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from rawtool.declare import Options, Record, Stage, option
from rawtool.errors import RawtoolError
from rawtool.io.dng import read_metadata, read_pixels
from rawtool.io.images import read_exr, read_image
from rawtool.raw.align import align_raw, align_srgb, in_display_range, psnr, raw_to_display, ssim, truth_white
from rawtool.raw.levels import normalise
from rawtool.scene import MANIFEST, Scene, StageWriter, atomic_path, manifests_input, write_json_atomic

if TYPE_CHECKING:
    from rawtool.stages.views import PosedViews

METHODS = ("noisy_input", "ldr_baseline", "rawnerf")
LABELS = {"noisy_input": "noisy input", "ldr_baseline": "LDR baseline", "rawnerf": "RawNeRF"}


def view_files(values, flag: str) -> dict:
    """{view: file} from repeated VIEW=FILE values."""
    out = {}
    for v in values:
        view, sep, path = v.partition("=")
        if not sep or not view or not path:
            raise RawtoolError(f"{flag} {v!r}: expected VIEW=FILE, e.g. view_000=clean.dng")
        out[view] = Path(path)
    return out


@dataclass
class EvalOptions(Options):
    """Options of `rawtool eval`."""

    views: tuple[str, ...] = option(
        (), "Evaluate this view (repeatable) [default: the held-out views].", flags=("--view",)
    )
    truth: dict = option(
        {},
        "Clean ground truth of a view: a DNG or a camera-RGB EXR (repeatable) [default: synth's clean views].",
        metavar="VIEW=FILE",
        parse=lambda v: view_files(v, "--truth"),
    )
    mask: dict = option(
        {},
        "Foreground mask of a view (non-zero = foreground) for the masked metrics (repeatable).",
        metavar="VIEW=PNG",
        parse=lambda v: view_files(v, "--mask"),
    )
    crop: int = option(16, "Border pixels left out of the metrics.", min=0)
    percentile: float = option(
        97.0, "Display exposure: this percentile of the ground truth maps to white.", min=0, max=100, min_open=True
    )
    error_max: float = option(0.2, "Error map: this sRGB error is white.", min=0, min_open=True)
    chunk: int = option(8192, "Rays per chunk (bounds the memory).", min=1)
    device: str = option("cpu", "Torch device.", choices=("cpu", "cuda"))


@dataclass
class EvalOutput(Record):
    """What `eval` hands on: where each view's truth came from, and the mean metrics."""

    stage: ClassVar[str] = "eval"
    ground_truth: dict  # view → "synth" | "noisy held-out frame" | the user's file
    mean: dict  # method → {"unmasked", "masked"}


def read_truth(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """(raw truth, alpha or None) of a user's clean frame: a DNG (normalised by eq. 22: a
    mosaic, or H×W×3 for linear DNGs) or an EXR (camera RGB H×W×3, or a 1-channel mosaic;
    a 4th channel is a foreground mask)."""
    path = Path(path)
    if not path.is_file():
        raise RawtoolError(f"{path}: no such file (--truth)")
    if path.suffix.lower() == ".exr":
        pixels, _ = read_exr(path)
        if pixels.ndim == 3 and pixels.shape[2] == 1:
            return pixels[..., 0], None
        if pixels.ndim == 2:
            return pixels, None
        return pixels[..., :3], (pixels[..., 3] if pixels.shape[2] > 3 else None)
    sidecar = path.with_suffix(".json")
    meta = read_metadata(path, sidecar if sidecar.is_file() else None)
    return normalise(read_pixels(path, meta), meta.black_level, meta.white_level), None


def metrics(display: np.ndarray, truth: np.ndarray, mask: np.ndarray | None) -> dict:
    """{"unmasked": …, "masked": … or None}, each {psnr (None when infinite), psnr_infinite, ssim}."""

    def entry(m):
        p = psnr(display, truth, m)
        return {"psnr": None if math.isinf(p) else p, "psnr_infinite": math.isinf(p), "ssim": ssim(display, truth, m)}

    return {"unmasked": entry(None), "masked": entry(mask) if mask is not None and mask.any() else None}


def mean_metrics(per_view: list[dict]) -> dict | None:
    """Means over views of `metrics` entries (PSNR infinite when any view's is)."""
    out = {}
    for kind in ("unmasked", "masked"):
        entries = [m[kind] for m in per_view if m[kind] is not None]
        if not entries:
            out[kind] = None
            continue
        infinite = any(e["psnr_infinite"] for e in entries)
        out[kind] = {
            "psnr": None if infinite else float(np.mean([e["psnr"] for e in entries])),
            "psnr_infinite": infinite,
            "ssim": float(np.mean([e["ssim"] for e in entries])),
        }
    return out


def format_psnr(entry: dict | None) -> str:
    if entry is None:
        return "-"
    return "inf" if entry["psnr_infinite"] else f"{entry['psnr']:.2f}"


def crop_border(x: np.ndarray | None, c: int):
    if x is None or c <= 0:
        return x
    if 2 * c >= min(x.shape[:2]):
        raise RawtoolError(f"--crop {c}: leaves nothing of a {x.shape[1]}×{x.shape[0]} image")
    return x[c:-c, c:-c]


def write_panel(
    path: Path, title: str, tiles: dict, truth: np.ndarray, scores: dict, error_max: float, error_of: str | None
) -> None:
    """noisy input | LDR baseline | RawNeRF | ground truth | error map, with PSNR/SSIM captions."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = truth.shape[:2]
    zoom = max(1.0, 240.0 / w)
    dpi = 100
    fig, axes = plt.subplots(1, 5, figsize=(5 * w * zoom / dpi, h * zoom / dpi + 0.75), dpi=dpi)
    for ax, key in zip(axes[:3], METHODS):
        if tiles.get(key) is None:
            ax.imshow(np.full((h, w, 3), 0.5), vmin=0, vmax=1)
            missing = "no LDR baseline\n(rawtool train --mode ldr)" if key == "ldr_baseline" else "not available"
            ax.text(w / 2, h / 2, missing, ha="center", va="center", fontsize=7)
            ax.set_title(LABELS[key], fontsize=8)
        else:
            ax.imshow(tiles[key], interpolation="nearest")
            u = scores[key]["unmasked"]
            ax.set_title(f"{LABELS[key]}\n{format_psnr(u)} dB, SSIM {u['ssim']:.3f}", fontsize=8)
    axes[3].imshow(truth, interpolation="nearest")
    axes[3].set_title("ground truth", fontsize=8)
    if error_of is not None:
        err = np.abs(tiles[error_of] - truth).mean(-1)
        axes[4].imshow(err, cmap="inferno", vmin=0, vmax=error_max, interpolation="nearest")
        axes[4].set_title(f"|{LABELS[error_of]} − truth| (0–{error_max:g})", fontsize=8)
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(title, fontsize=9)
    fig.subplots_adjust(left=0.005, right=0.995, bottom=0.01, top=1 - 0.62 / (h * zoom / dpi + 0.75), wspace=0.02)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    plt.close(fig)


def _truth_for(scene: Scene, views: PosedViews, name: str, opts: EvalOptions):
    """(raw truth, alpha or None, where it came from) of a view."""
    if name in opts.truth:
        truth, alpha = read_truth(Path(opts.truth[name]))
        return truth, alpha, str(opts.truth[name])
    from rawtool.stages.views import ground_truth

    gt = ground_truth(scene, name)
    if gt is not None:
        return gt[..., :3], (gt[..., 3] if gt.shape[-1] > 3 else None), "synth"
    return views.noisy(views.index(name)), None, "noisy held-out frame"


def _models(scene: Scene, views: PosedViews, main) -> dict:
    """method → training run: the main run (RawNeRF, or the LDR baseline when trained in
    LDR mode) and `train_ldr` when present."""
    from rawtool.stages.views import trained_run

    runs = {("rawnerf" if main.mode == "raw" else "ldr_baseline"): main}
    if "ldr_baseline" not in runs and scene.read_manifest("train_ldr") is not None:
        runs["ldr_baseline"] = trained_run(scene, views, "train_ldr")
    return runs


def truth_reason(sources: dict) -> str:
    """Why each view's truth is what it is (`sources`: view → where its truth came from)."""
    kinds = set(sources.values())
    if kinds and not kinds & {"synth", "noisy held-out frame"}:
        return "user-named clean frames (--truth)"
    if kinds == {"synth"}:
        return "clean synthetic views (synth)"
    return "per view: " + ", ".join(f"{n}: {s}" for n, s in sources.items())


def ldr_reason(scene: Scene, present: bool) -> str:
    if present:
        return "from train_ldr/"
    return f"no {scene.stage_dir('train_ldr')}; run `rawtool train {scene.root} --mode ldr` for one"


def mask_reason(masked: bool) -> str:
    if masked:
        return "foreground masks from --mask or the truth's alpha"
    return "no foreground mask given (--mask VIEW=PNG or an alpha channel): unmasked only"


def run(scene: Scene, opts: EvalOptions | None = None, progress: bool = True) -> dict:
    """Affine-aligned PSNR/SSIM of SCENE's held-out views; eval/eval.json and comparison panels."""
    from nerf.views import render_image
    from rawtool.progress import progress as progress_bar
    from rawtool.stages.views import check_device, load_trained

    opts = opts or EvalOptions()
    check_device(opts.device)

    views, main = load_trained(scene)
    names = list(opts.views) or [views.names[i] for i in main.test]
    if not names:
        raise RawtoolError(f"{scene.stage_dir('train') / MANIFEST}: the run held out no views; name some with --view")
    for n in list(names) + list(opts.truth) + list(opts.mask):
        views.index(n)
    runs = _models(scene, views, main)
    models = {k: r.load_model(opts.device).eval() for k, r in runs.items()}
    with StageWriter(scene, "eval", opts.config()) as wr:
        wr.record_inputs(STAGE.inputs(scene))
        wr.record_inputs(
            [
                Path(p)
                for p in list(opts.truth.values()) + list(opts.mask.values())
                if Path(p).resolve().is_relative_to(scene.root.resolve())
            ]
        )
        per_view, sources = {}, {}
        for name in progress_bar(names, "eval", "view", progress):
            i = views.index(name)
            truth, alpha, source = _truth_for(scene, views, name, opts)
            if truth.shape[:2] != views.noisy(i).shape[:2]:
                raise RawtoolError(
                    f"{source}: {truth.shape[1]}×{truth.shape[0]} truth for a "
                    f"{views.cameras.width}×{views.cameras.height} view {name}"
                )
            mask = None
            if name in opts.mask:
                mask = read_image(opts.mask[name])[..., 0] > 0
            elif alpha is not None:
                mask = alpha > 0.5
            pattern = views.pattern if truth.ndim == 2 or views.noisy(i).ndim == 2 else None
            raw_to_rgb = np.asarray(views.frames[i]["raw_to_rgb"], np.float32)
            white = truth_white(truth, raw_to_rgb, pattern, opts.percentile)
            truth_srgb = raw_to_display(truth, raw_to_rgb, white, pattern)
            fit = in_display_range(truth, raw_to_rgb, white, pattern)
            ratio, shutter = views.exposure(i)
            tiles = {
                "noisy_input": raw_to_display(
                    align_raw(views.noisy(i), truth, pattern, fit), raw_to_rgb, white, pattern
                )
            }
            for key, model in models.items():
                r, s = (ratio, shutter) if runs[key].mode == "raw" else (None, None)
                pred = render_image(model, views.cameras, i, r, s, chunk=opts.chunk)["rgb"]
                tiles[key] = (
                    raw_to_display(align_raw(pred, truth, pattern, fit), raw_to_rgb, white, pattern)
                    if runs[key].mode == "raw"
                    else align_srgb(pred, truth_srgb)
                )
            c = opts.crop
            cropped_truth, cropped_mask = crop_border(truth_srgb, c), crop_border(mask, c)
            scores = {k: metrics(crop_border(t, c), cropped_truth, cropped_mask) for k, t in tiles.items()}
            per_view[name] = {
                "truth": source,
                "mask": None if mask is None else ("--mask" if name in opts.mask else "truth alpha"),
                "exposure_white": white,
                "metrics": scores,
            }
            sources[name] = source
            error_of = (
                "rawnerf" if "rawnerf" in tiles else next(k for k in METHODS if k in tiles and k != "noisy_input")
            )
            write_panel(
                wr.path("panel", view=name),
                f"{scene.root.name} / {name}  (truth: {source}, crop {c} px)",
                tiles,
                truth_srgb,
                scores,
                opts.error_max,
                error_of,
            )
        means = {
            k: mean_metrics([v["metrics"][k] for v in per_view.values()])
            for k in METHODS
            if all(k in v["metrics"] for v in per_view.values())
        }
        write_json_atomic(
            wr.path("json"),
            {
                "crop": opts.crop,
                "percentile": opts.percentile,
                "alignment": "eqs. 29-30: raw outputs per RGGB plane (mosaic truth) or per channel (camera-RGB "
                "truth), then §4.3 postprocessing at the truth's exposure; LDR per sRGB plane",
                "infinite_psnr": "psnr is null and psnr_infinite true where the aligned image equals the truth exactly",
                "views": per_view,
                "mean": means,
            },
        )
        wr.decide("ground_truth", sorted(set(sources.values())), truth_reason(sources))
        wr.decide("ldr_baseline", "ldr_baseline" in runs, ldr_reason(scene, "ldr_baseline" in runs))
        wr.decide(
            "alignment_fit",
            "display range",
            "eqs. 29-30 fitted over the pixels whose truth the display exposure does not clip, so that "
            "a few HDR highlights do not set the gain of the whole image",
        )
        masked = any(v["mask"] for v in per_view.values())
        wr.decide("masked_metrics", masked, mask_reason(masked))
        for k, m in means.items():
            u = m["unmasked"]
            wr.figures[f"{k}_psnr"] = u["psnr"] if not u["psnr_infinite"] else "inf"
            wr.figures[f"{k}_ssim"] = round(u["ssim"], 4)
        wr.figures["views"] = len(names)
        return wr.commit(EvalOutput(sources, means))


STAGE = Stage(
    "eval",
    "affine-aligned PSNR/SSIM of held-out views, comparison panels",
    EvalOptions,
    run,
    inputs=manifests_input("train", "train_ldr", "synth"),
    upstream=("train", "train_ldr"),
)
