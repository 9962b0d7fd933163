"""The reasons recorded with the stages' decisions: small pure functions, each branch."""

from nerf.config import TrainConfig
from rawtool.stages import bounds, defocus, evaluate, poses, render, tonemap, train
from rawtool.stages.bounds import BoundsOptions


def test_train_reasons():
    from nerf.trainer import LR_360, SAMPLING_360

    assert train.exposure_reason("raw", False) == "one shutter speed: no exposure scaling"
    assert "per-shutter gains" in train.exposure_reason("raw", True)
    assert train.exposure_reason("ldr", True).startswith("LDR baseline")
    noisy = TrainConfig(noise=(1e-3, 1e-5))
    assert train.exposure_weighting_reason(noisy, False).startswith("one exposure")
    assert "0.0625 read-limited to 0.25 shot-limited" in train.exposure_weighting_reason(noisy, True, 0.25)
    assert "nll loss" in train.exposure_weighting_reason(TrainConfig(loss="nll", noise=(1e-3, 1e-5)), True)
    assert train.exposure_weighting_reason(TrainConfig(), True).startswith("no noise model")
    assert "--set exposure_weighting=False" in train.exposure_weighting_reason(
        TrainConfig(noise=(1e-3, 1e-5), exposure_weighting=False), True
    )
    assert "CFA channel" in train.bayer_mask_reason("raw", False) and "linear DNG" in train.bayer_mask_reason(
        "raw", True
    )
    assert train.saturation_reason(0).startswith("no saturated") and train.saturation_reason(7).startswith("7 ")
    assert train.field_reason(None, 12, {}).startswith("no NoiseProfile")
    noisy, clean = train.field_reason(3.2, 12, {}, "NoiseProfile tag", 0.1), train.field_reason(20.0, 12, {})
    assert "total variation 0.1" in noisy and "(noise: NoiseProfile tag)" in noisy and "≤ 256" in noisy
    assert "total variation" not in clean and "≤ 256" in clean
    assert train.field_reason(3.2, 12, {"resolution": (8, 8, 8)}) == "set by --set resolution=…"
    assert "256³" in train.field_reason(20.0, 12, {}, layout="360") and "disparity" not in train.field_reason(
        3.2, 12, {}, tv=0.1, layout="360"
    )
    assert train.sampling_reason("forward", {}).startswith("NDC")
    assert f"{SAMPLING_360['importance_samples']} more drawn" in train.sampling_reason("360", {})
    assert train.sampling_reason("360", {"importance_samples": 0}).endswith("importance_samples set by --set")
    assert train.learning_rate_reason("forward", {}).startswith("NDC: Adam at 0.1")
    assert f"Adam at {LR_360['lr_grid']:g} on the grids" in train.learning_rate_reason("360", {})
    assert train.learning_rate_reason("360", {"lr_grid": 0.1}).endswith("lr_grid set by --set")
    assert train.regulariser_reason(TrainConfig(mode="ldr"), train.TrainOptions()).startswith(
        "weight_variance, weight 0.01, the default for ldr mode's sRGB L2"
    )
    assert train.regulariser_reason(TrainConfig(), train.TrainOptions()).startswith("weight_variance, weight 0.1,")
    assert ", weight 0.01, the default for raw mode's srgb_l2" in train.regulariser_reason(
        TrainConfig(loss="srgb_l2"), train.TrainOptions()
    )
    assert "(--regulariser-weight)" in train.regulariser_reason(
        TrainConfig(), train.TrainOptions(regulariser_weight=0.3)
    )
    assert train.regulariser_reason(TrainConfig(regulariser="none"), train.TrainOptions()).startswith("no weight")
    assert train.averaging_reason(TrainConfig(), None, 12, {}) == "the last iterate"
    assert "SNR 20.0 ≥ 12" in train.averaging_reason(TrainConfig(), 20.0, 12, {})
    assert train.averaging_reason(TrainConfig(), 3.2, 12, {"average_from": None}) == (
        "the last iterate; average_from set by --set"
    )
    averaged = train.averaging_reason(TrainConfig(average_from=0.25), 3.2, 12, {})
    assert averaged.startswith("the mean of the iterates from 25 % of the run on")
    assert train.averaging_reason(TrainConfig(average_from=0.5), 20.0, 12, {"average_from": 0.5}).endswith(
        "average_from set by --set"
    )
    assert train.holdout_reason(train.TrainOptions(holdout=("a",))) == "named views"
    assert train.holdout_reason(train.TrainOptions(holdout_every=4)) == "every 4th view"


def test_bounds_reasons():
    default, tight = BoundsOptions(), BoundsOptions(tighten=True)
    assert bounds.percentiles_reason(0.1, 99.9, default).endswith("(LLFF's imgs2poses)")
    assert bounds.percentiles_reason(1, 99, tight).endswith("(--tighten)")
    assert bounds.percentiles_reason(5, 95, BoundsOptions(percentiles=(5, 95))).endswith("beyond it")
    assert "kept for 2 image(s)" in bounds.point_filter_reason(2.0, default, 2)
    assert "kept" not in bounds.point_filter_reason(2.0, default, 0)
    assert bounds.scene_bounds_reason(1, 1, True).endswith("no margin)")
    assert "LLFF's near margin" in bounds.scene_bounds_reason(0.9, 1.2, False)
    assert bounds.scene_bounds_reason(0.9, 1.0, False).endswith("largest image far")
    assert bounds.layout_reason("forward", 4.9).startswith("every camera looks within 4.9°")
    assert bounds.layout_reason("360", 80.0).startswith("viewing directions spread up to 80.0°")
    assert bounds.layout_reason("360", None).startswith("set by --layout") and "radius 1" in bounds.layout_reason(
        "360", None
    )


def test_poses_reasons():
    assert "COLMAP's default" in poses.camera_model_reason("SIMPLE_RADIAL") and "(" not in poses.camera_model_reason(
        "OPENCV"
    )
    assert poses.matcher_reason("exhaustive", True, 5) == "chosen by --matcher"
    assert poses.matcher_reason("exhaustive", False, 5).startswith("5 images ≤ 100: every pair")
    assert poses.matcher_reason("sequential", False, 300).startswith("300 images > 100: neighbours")
    assert poses.feature_size_reason(1600, 4032, 3024, True).startswith("SIFT on images downscaled to 1600 px")
    assert poses.feature_size_reason(640, 640, 480, False) == "SIFT at full size (640×480)"


def test_picture_reasons():
    assert render.exposure_reason(False, False, "v").startswith("LDR baseline")
    assert render.exposure_reason(True, True, "v") == "fixed by --exposure"
    assert "training view view_001" in render.exposure_reason(True, False, "view_001")
    assert render.outputs_reason(True).startswith("camera-RGB") and "PNG, depth" in render.outputs_reason(False)
    assert render.video_reason(False, "imageio-ffmpeg") == "no camera path asked for"
    assert render.video_reason(False, None, "no focus pull asked for") == "no focus pull asked for"
    assert render.video_reason(True, "PATH").endswith("from PATH") and "PNG sequence" in render.video_reason(True, None)
    assert defocus.bake_reason(False) == "no cached MPI" and "changed" in defocus.bake_reason(True)
    assert tonemap.exposure_reason(True, 97) == "fixed by --exposure" and "97th" in tonemap.exposure_reason(False, 97)


def test_eval_reasons(tmp_path):
    from rawtool.scene import Scene

    assert evaluate.truth_reason({"a": "synth", "b": "synth"}) == "clean synthetic views (synth)"
    assert evaluate.truth_reason({"a": "clean.dng"}) == "user-named clean frames (--truth)"
    assert evaluate.truth_reason({"a": "synth", "b": "noisy held-out frame"}).startswith("per view: a: synth")
    assert evaluate.ldr_reason(Scene(tmp_path), True) == "from train_ldr/"
    assert "--mode ldr" in evaluate.ldr_reason(Scene(tmp_path), False)
    assert evaluate.mask_reason(False).startswith("no foreground mask")


def test_heldout_views_are_scored_at_a_bounded_size():
    import numpy as np

    assert train.eval_factor(240, 180) == 1 and train.eval_factor(504, 378) == 2
    k = train.eval_factor(4032, 3024)
    assert (4032 // k) * (3024 // k) <= train.EVAL_PIXELS < (4032 // (k - 1)) * (3024 // (k - 1))
    image = np.arange(5 * 7 * 3, dtype=np.float32).reshape(5, 7, 3)
    means = train.block_mean(image, 2)
    assert means.shape == (2, 3, 3)
    np.testing.assert_allclose(means[1, 2], image[2:4, 4:6].reshape(-1, 3).mean(0))
    assert train.block_mean(image, 1) is image
    assert train.eval_size_reason((240, 180), 240, 180) == "held-out views scored at full size"
    assert "at 252×189" in train.eval_size_reason((252, 189), 504, 378)


def test_train_config_of_a_360_space():
    import torch

    from nerf.rays import ContractedSpace
    from nerf.trainer import LR_360, SAMPLING_360

    space = ContractedSpace(torch.zeros(3), 1.0, 0.05)
    cfg = train.TrainOptions().train_config(space, 240, 180, 20.0)
    assert cfg.resolution == (256, 256, 256) and cfg.tv_weight == 0.0
    assert {k: getattr(cfg, k) for k in SAMPLING_360} == SAMPLING_360
    assert {k: getattr(cfg, k) for k in LR_360} == LR_360 and LR_360["lr_grid"] != TrainConfig().lr_grid
    assert train.TrainOptions().train_config(space, 240, 180, 3.0).tv_weight > 0  # noisy: TV, as in NDC
    mine = train.TrainOptions(trainer={"importance_samples": 0}).train_config(space, 240, 180, 20.0)
    assert mine.importance_samples == 0 and mine.samples_per_ray == SAMPLING_360["samples_per_ray"]
