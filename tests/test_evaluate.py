"""`rawtool eval`: affine-aligned metrics, infinite PSNR in eval.json, masks, panels, the LDR column."""

import json
import shutil

import numpy as np
import pytest
from conftest import assert_one_line_error, run_cli, train_small

from rawtool.io.images import read_image, write_exr, write_png
from rawtool.scene import Scene
from rawtool.stages import evaluate
from rawtool.stages.views import load_trained


def strict_json(path):
    """eval.json parsed as strict JSON (no NaN / Infinity)."""

    def refuse(token):
        raise ValueError(f"non-standard JSON constant {token}")

    return json.loads(path.read_text(), parse_constant=refuse)


@pytest.fixture(scope="module")
def evaluated(trained_scene):
    return trained_scene, evaluate.run(trained_scene, evaluate.EvalOptions(crop=4), progress=False)


def test_eval_against_the_synthetic_truth(evaluated):
    scene, m = evaluated
    report = strict_json(scene.artifact("eval", "json"))
    v = report["views"]["view_000"]
    assert v["truth"] == "synth" and v["mask"] is None
    for method in ("noisy_input", "rawnerf"):
        u = v["metrics"][method]["unmasked"]
        assert 10 < u["psnr"] < 60 and 0 < u["ssim"] <= 1 and u["psnr_infinite"] is False
        assert v["metrics"][method]["masked"] is None
    assert "ldr_baseline" not in v["metrics"] and m["decisions"]["ldr_baseline"]["value"] is False
    assert m["figures"]["rawnerf_psnr"] == pytest.approx(report["mean"]["rawnerf"]["unmasked"]["psnr"])
    # the same alignment and postprocessing as train's held-out figure (same view, no crop there)
    uncropped = evaluate.run(scene, evaluate.EvalOptions(crop=0), progress=False)
    train_m = scene.read_manifest("train")
    assert uncropped["figures"]["rawnerf_psnr"] == pytest.approx(train_m["figures"]["heldout_psnr"], abs=1e-3)
    assert uncropped["figures"]["noisy_input_psnr"] == pytest.approx(train_m["figures"]["noisy_input_psnr"], abs=1e-3)


def test_panel_has_five_columns(evaluated):
    scene, _ = evaluated
    panel = read_image(scene.artifact("eval", "panel", view="view_000"))
    h, w = panel.shape[:2]
    assert w >= 5 * 240 and h >= 180 and w > 4 * h


def test_a_perfect_image_scores_infinite_psnr_as_null_and_a_flag(evaluated, tmp_path):
    """The noisy frame given as its own ground truth: alignment is exact, PSNR infinite."""
    scene, _ = evaluated
    views, _ = load_trained(scene)
    truth = tmp_path / "noisy_as_truth.exr"
    write_exr(truth, views.noisy(0)[..., None])
    r = run_cli("eval", scene.root, "--truth", f"view_000={truth}", "--crop", 2, "-q")
    assert r.exit_code == 0, r.output
    report = strict_json(scene.artifact("eval", "json"))
    noisy = report["views"]["view_000"]["metrics"]["noisy_input"]["unmasked"]
    assert noisy["psnr"] is None and noisy["psnr_infinite"] is True and noisy["ssim"] == pytest.approx(1.0)
    assert report["mean"]["noisy_input"]["unmasked"]["psnr_infinite"] is True
    rawnerf = report["views"]["view_000"]["metrics"]["rawnerf"]["unmasked"]
    assert rawnerf["psnr"] is not None and np.isfinite(rawnerf["psnr"])
    assert scene.read_manifest("eval")["figures"]["noisy_input_psnr"] == "inf"
    assert "noisy_input_psnr=inf" in r.output


def test_masked_metrics_follow_the_mask(evaluated, tmp_path):
    scene, _ = evaluated
    mask = np.zeros((48, 64, 3), np.uint8)
    mask[10:40, 8:40] = 255
    write_png(tmp_path / "mask.png", mask)
    m = evaluate.run(scene, evaluate.EvalOptions(crop=4, mask={"view_000": tmp_path / "mask.png"}), progress=False)
    v = strict_json(scene.artifact("eval", "json"))["views"]["view_000"]
    assert v["mask"] == "--mask" and m["decisions"]["masked_metrics"]["value"] is True
    masked, unmasked = v["metrics"]["rawnerf"]["masked"], v["metrics"]["rawnerf"]["unmasked"]
    assert masked is not None and masked["psnr"] != pytest.approx(unmasked["psnr"])


def test_ldr_baseline_joins_the_comparison(trained_scene, tmp_path):
    scene = Scene(tmp_path / "s")
    shutil.copytree(trained_scene.root, scene.root)
    train_small(scene, steps=40, mode="ldr")  # `rawtool train --mode ldr` writes train_ldr/
    assert scene.read_manifest("train_ldr")["config"]["mode"] == "ldr"
    m = evaluate.run(scene, evaluate.EvalOptions(crop=4), progress=False)
    assert m["decisions"]["ldr_baseline"]["value"] is True
    ldr = strict_json(scene.artifact("eval", "json"))["views"]["view_000"]["metrics"]["ldr_baseline"]["unmasked"]
    assert 5 < ldr["psnr"] < 60
    assert any(p.endswith("manifest.json") and "train_ldr" in p for p in m["inputs"])


def test_bad_truth_options_fail_in_one_line(trained_scene, tmp_path):
    assert_one_line_error(run_cli("eval", trained_scene.root, "--truth", "view_000", "-q"), "expected VIEW=FILE")
    assert_one_line_error(
        run_cli("eval", trained_scene.root, "--truth", f"view_000={tmp_path / 'x.dng'}", "-q"), "no such file"
    )
    assert_one_line_error(run_cli("eval", trained_scene.root, "--view", "view_999", "-q"), "view_999")
