"""nerf.trainer: schedules, the NaN guard, checkpoints and resume, metrics.csv, and short
end-to-end training runs on small synthetic scenes (rawtool synth + ingest)."""

import csv
import math
import os
import signal
import time
from dataclasses import replace

import pytest
import torch
from conftest import BRACKETED, make_scene

from nerf import trainer as trainer_module
from nerf.trainer import (
    CHECKPOINT,
    METRIC_COLUMNS,
    PREVIOUS,
    CheckpointError,
    TrainConfig,
    TrainData,
    latest_checkpoint,
    learning_rate_factor,
    load_model,
    progress_fraction,
    regulariser_weight,
    resolution_at,
    state_digest,
    train,
)
from rawtool.stages import bounds, ingest, poses
from rawtool.stages import train as train_stage


def prepared(scene):
    """The training data of `rawtool train` on a synthetic scene with its true poses (the
    stage's own `prepare`: one data path for the stage, the benchmarks and these tests)."""
    ingest.run(scene, progress=False)
    poses.run(scene, progress=False)
    bounds.run(scene)
    return train_stage.prepare(scene, train_stage.TrainOptions(eval_views=1))


# A configuration small enough for tests: low resolution, few samples, small batches.
SMALL = TrainConfig(
    steps=40,
    batch_rays=256,
    samples_per_ray=16,
    initial_resolution=(16, 12, 8),
    resolution=(32, 24, 16),
    growth=(0.5,),
    occupancy_resolution=(16, 16, 16),
    occupancy_start=8,
    occupancy_every=8,
    log_every=10,
    warmup_steps=5,
    lr_grid=0.1,
    lr_net=0.01,
    checkpoint_every_s=1e9,
    field_options={"colour_components": 4},
)


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory):
    scene = make_scene(tmp_path_factory.mktemp("nerf"), views=9, width=64, height=48, true_poses=True)
    return prepared(scene)


def test_learning_rate_schedule():
    cfg = TrainConfig(warmup_steps=100, lr_final_ratio=0.01)
    assert math.isclose(learning_rate_factor(cfg, 0, 0.0), 0.01)
    assert math.isclose(learning_rate_factor(cfg, 100, 0.0), 1.0)
    assert math.isclose(learning_rate_factor(cfg, 10**6, 0.5), 0.1)
    assert math.isclose(learning_rate_factor(cfg, 10**6, 1.0), 0.01)


def test_regulariser_weight_defaults_by_loss_scale():
    assert regulariser_weight(TrainConfig(), 0.5) == 0.1  # RawNeRF's reweighted L2
    assert regulariser_weight(TrainConfig(mode="ldr"), 0.5) == 0.01  # the LDR baseline's sRGB L2
    assert regulariser_weight(TrainConfig(loss="srgb_l2"), 0.5) == 0.01  # raw mode, same scale
    annealed = TrainConfig(loss="srgb_l2", regulariser_weight=0.2, regulariser_anneal=0.5)
    assert math.isclose(regulariser_weight(annealed, 0.25), 0.1)  # an explicit weight, half ramped


def test_growth_schedule():
    cfg = TrainConfig(initial_resolution=(64, 48, 32), resolution=(256, 192, 128), growth=(0.1, 0.2))
    assert resolution_at(cfg, 0.0) == (64, 48, 32)
    assert resolution_at(cfg, 0.1) == (128, 96, 64)
    assert resolution_at(cfg, 0.25) == (256, 192, 128)
    assert resolution_at(replace(cfg, growth=()), 0.0) == (256, 192, 128)
    # A time budget's progress: half the budget spent after 10 of 10⁹ steps is past both.
    timed = replace(cfg, steps=10**9, time_budget=60.0)
    assert resolution_at(timed, progress_fraction(timed, 10, 30.0)) == (256, 192, 128)


def read_metrics(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(params=["dense", "row-sparse"])
def optimiser(request, monkeypatch):
    """Both kinds of table updates: dense Adam, and row-sparse Adam (`nerf.optim`) on every table."""
    if request.param == "row-sparse":
        monkeypatch.setattr(trainer_module, "SPARSE_TABLE_ROWS", 0)
    return request.param


def test_resume_after_ctrl_c_equals_an_uninterrupted_run(small_scene, tmp_path, optimiser):
    straight = train(small_scene.data, small_scene.space, SMALL, tmp_path / "straight")

    def interrupt(row):
        if int(row["step"]) == 20:
            signal.raise_signal(signal.SIGINT)

    with pytest.raises(KeyboardInterrupt):
        train(small_scene.data, small_scene.space, SMALL, tmp_path / "resumed", progress=interrupt)
    assert torch.load(tmp_path / "resumed" / "checkpoint.pt", weights_only=True)["step"] == 20
    resumed = train(small_scene.data, small_scene.space, SMALL, tmp_path / "resumed")
    assert resumed.step == straight.step == 40
    a, b = straight.model.state_dict(), resumed.model.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5, msg=k)
    rows = read_metrics(tmp_path / "resumed" / "metrics.csv")
    assert [int(r["step"]) for r in rows] == [10, 20, 30, 40]
    assert tuple(rows[0]) == METRIC_COLUMNS


def test_an_averaged_run_resumes_to_the_same_mean_and_ends_on_it(small_scene, tmp_path, optimiser):
    """`average_from` 0.6: the running mean starts at step 24 (after the growth at 20), is in the
    checkpoint of step 30, and the resumed run ends on the same mean as an uninterrupted one;
    the final model is that mean, not the last iterate (an unaveraged run differs)."""
    cfg = replace(SMALL, average_from=0.6)
    straight = train(small_scene.data, small_scene.space, cfg, tmp_path / "straight")
    with pytest.raises(KeyboardInterrupt):
        train(small_scene.data, small_scene.space, cfg, tmp_path / "resumed", progress=interrupt_at(30))
    middle = torch.load(tmp_path / "resumed" / CHECKPOINT, weights_only=True)
    assert middle["step"] == 30 and middle["average"]["count"] == 6
    resumed = train(small_scene.data, small_scene.space, cfg, tmp_path / "resumed")
    plain = train(small_scene.data, small_scene.space, SMALL, tmp_path / "plain")
    assert "average" not in torch.load(resumed.checkpoint, weights_only=True)
    a, b, c = (r.model.state_dict() for r in (straight, resumed, plain))
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5, msg=k)
    table = "field.colour_encoder.table"
    assert table in a and not torch.allclose(a[table], c[table], rtol=1e-3, atol=1e-4)


def test_noisy_data_are_averaged_and_clean_data_are_not(small_scene):
    """`for_data` (the stage's configuration) averages below LOW_SNR only; `--set` wins."""
    from nerf.trainer import AVERAGE_FROM, LOW_SNR, for_data

    space = small_scene.space
    noisy = for_data(TrainConfig(), space, 64, 48, LOW_SNR / 4)
    assert noisy.average_from == AVERAGE_FROM and noisy.tv_weight > 0
    assert for_data(TrainConfig(), space, 64, 48, LOW_SNR * 2).average_from is None
    assert for_data(TrainConfig(), space, 64, 48, None).average_from is None  # no noise model
    by_hand = train_stage.TrainOptions(trainer={"average_from": None})
    assert by_hand.train_config(space, 64, 48, LOW_SNR / 4).average_from is None


def interrupt_at(step):
    """A `progress` callback that presses Ctrl-C once the trainer logs `step`."""

    def interrupt(row):
        if int(row["step"]) == step:
            signal.raise_signal(signal.SIGINT)

    return interrupt


@pytest.mark.parametrize("damage", ["flip", "truncate"])
def test_a_damaged_checkpoint_resumes_from_the_previous_one(small_scene, tmp_path, damage):
    """Checkpoints every step: interrupted at step 20, `checkpoint.pt` holds step 20 and
    `checkpoint.prev.pt` step 19. The first damaged (a flipped byte, which torch itself loads,
    or a truncation), training resumes from the second, named in one line, and ends with the
    model of an uninterrupted run."""
    cfg = replace(SMALL, checkpoint_every_s=0.0, checkpoint_overhead=0.0)
    straight = train(small_scene.data, small_scene.space, cfg, tmp_path / "straight")
    out = tmp_path / "resumed"
    with pytest.raises(KeyboardInterrupt):
        train(small_scene.data, small_scene.space, cfg, out, progress=interrupt_at(20))
    latest = out / CHECKPOINT
    data = bytearray(latest.read_bytes())
    if damage == "flip":
        data[len(data) // 2] ^= 0x01
    latest.write_bytes(bytes(data if damage == "flip" else data[: len(data) // 3]))
    state, path, problems = latest_checkpoint(out)
    assert path == out / PREVIOUS and state["step"] == 19
    reason = "corrupt (its content does not match its digest)" if damage == "flip" else "truncated or corrupt ("
    assert len(problems) == 1 and problems[0].startswith(f"{latest}: {reason}")
    assert problems[0].endswith("; resuming from checkpoint.prev.pt")
    resumed = train(small_scene.data, small_scene.space, cfg, out)
    assert resumed.step == 40 and not (out / PREVIOUS).exists()
    a, b = straight.model.state_dict(), resumed.model.state_dict()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5, msg=k)


def test_the_final_checkpoint_leaves_out_adams_moments_and_resumes_to_the_end(small_scene, tmp_path):
    """A checkpoint mid-run holds the optimizer's state, the finished run's does not; training
    "resumed" from the finished checkpoint takes no step and returns the same model."""
    cfg = replace(SMALL, checkpoint_every_s=0.0, checkpoint_overhead=0.0)
    with pytest.raises(KeyboardInterrupt):
        train(small_scene.data, small_scene.space, cfg, tmp_path, progress=interrupt_at(20))
    middle = torch.load(tmp_path / CHECKPOINT, weights_only=True)
    done = train(small_scene.data, small_scene.space, cfg, tmp_path)
    final = torch.load(done.checkpoint, weights_only=True)
    assert "optimizer" in middle and middle["step"] == 20 and "optimizer" not in final
    again = train(small_scene.data, small_scene.space, cfg, tmp_path)
    assert again.step == done.step == 40 and again.overhead["evaluations"] == 0
    for k, v in done.model.state_dict().items():
        assert torch.equal(v, again.model.state_dict()[k]), k


def test_slow_evaluations_are_spaced_to_their_share_of_training(small_scene, tmp_path):
    """Evaluations taking 50 ms each, with `eval_overhead` 0.5 and `eval_every_s` ~0, come at
    most once per 0.1 training seconds (and at the end), each counted in the overhead figures."""
    at = []

    def slow_evaluate(model):
        time.sleep(0.05)
        return 20.0

    def log(row):
        if row["heldout_psnr"]:
            at.append(float(row["wall_s"]))

    cfg = replace(SMALL, steps=60, eval_every_s=1e-9, eval_overhead=0.5)
    result = train(small_scene.data, small_scene.space, cfg, tmp_path, evaluate=slow_evaluate, progress=log)
    gaps = [b - a for a, b in zip(at[:-2], at[1:-1])]  # the last one is the end's
    assert 2 <= len(at) < result.step / 2 and at[-1] == pytest.approx(result.wall_s, abs=1e-3)
    assert all(gap >= 0.1 for gap in gaps)
    assert result.overhead["evaluations"] == len(at) and result.overhead["evaluation_s"] >= 0.05 * len(at)


def test_slow_checkpoints_are_spaced_to_their_share_of_training(small_scene, tmp_path, monkeypatch):
    """A checkpoint that takes 50 ms of wall time, with `checkpoint_overhead` 0.5, comes at
    most once per 0.1 training seconds (and at the end), not after every step as
    `checkpoint_every_s=0` alone would have it."""
    written = []
    save = trainer_module.save_checkpoint

    def slow_save(path, state):
        time.sleep(0.05)
        written.append(state["seconds"])
        save(path, state)

    monkeypatch.setattr(trainer_module, "save_checkpoint", slow_save)
    cfg = replace(SMALL, steps=60, checkpoint_every_s=0.0, checkpoint_overhead=0.5)
    result = train(small_scene.data, small_scene.space, cfg, tmp_path)
    gaps = [b - a for a, b in zip(written[:-2], written[1:-1])]  # the last one is the end's
    assert len(written) < result.step / 2 and written[-1] == result.wall_s
    assert all(gap >= 0.1 for gap in gaps)


def test_checkpoints_hold_only_plain_data_and_refuse_code(small_scene, tmp_path):
    result = train(small_scene.data, small_scene.space, replace(SMALL, steps=5), tmp_path)
    state = torch.load(result.checkpoint, weights_only=True)  # tensors, numbers, strings, tuples, dicts
    assert state["digest"] == state_digest(state)
    marker = tmp_path / "ran"
    state["space"] = Payload(marker)
    torch.save(state, result.checkpoint)
    with pytest.raises(CheckpointError, match=r"^refused: it carries pickled code \(posix.system\)"):
        load_model(result.checkpoint)
    assert latest_checkpoint(tmp_path)[0] is None and not marker.exists()


class Payload:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch '{self.marker}'",))


def test_nan_targets_are_skipped_and_counted(small_scene, tmp_path, optimiser):
    targets = small_scene.data.targets.clone()
    rows = small_scene.data.rows
    targets[0 if rows is None else int(rows[0])] = float("nan")  # camera 0's image: every batch draws from it
    data = replace(small_scene.data, targets=targets)
    result = train(data, small_scene.space, replace(SMALL, steps=10), tmp_path)
    assert result.skipped_steps == 10
    assert all(bool(torch.isfinite(p).all()) for p in result.model.parameters())
    assert read_metrics(tmp_path / "metrics.csv")[-1]["skipped_steps"] == "10"


def test_checkpoint_loads_for_rendering(small_scene, tmp_path):
    result = train(small_scene.data, small_scene.space, replace(SMALL, steps=12), tmp_path)
    model = load_model(result.checkpoint)
    c2w = small_scene.data.cameras.c2w[0]
    origins = c2w[:3, 3].expand(5, 3)
    dirs = (
        c2w[:3, :3]
        @ torch.tensor([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0], [0.0, 0.1, 1.0], [-0.1, 0.0, 1.0], [0.0, -0.1, 1.0]]).T
    ).T
    torch.testing.assert_close(
        model.render_chunks(origins, dirs)["rgb"], result.model.render_chunks(origins, dirs)["rgb"]
    )


def test_short_training_reaches_a_psnr_floor(small_scene, tmp_path):
    """Seconds of training on 7 noisy 64×48 views, held-out views 0 and 8 against the clean
    truth (affine-aligned sRGB PSNR). Measured: 5.2 dB untrained, 12.6 dB after 300 steps
    (the bilinearly demosaiced noisy input scores 15.0 dB on this tiny, aliased scene; the
    benchmark measures the full-size scenes)."""
    cfg = replace(SMALL, steps=300, growth=(1 / 3,), batch_rays=512, eval_every_s=1e9)
    result = train(small_scene.data, small_scene.space, cfg, tmp_path, evaluate=small_scene.evaluate)
    assert result.heldout_psnr > 11.0, result.heldout_psnr
    assert result.skipped_steps == 0
    rows = read_metrics(tmp_path / "metrics.csv")
    assert float(rows[-1]["train_psnr"]) > float(rows[0]["train_psnr"]) and rows[-1]["heldout_psnr"]


def test_exposure_correction_recovers_a_miscalibration(tmp_path):
    """Clean views at two shutter speeds, the fast one miscalibrated by (0.89, 0.93, 0.75)."""
    scene = make_scene(tmp_path / "scene", views=6, width=48, height=36, true_poses=True, **BRACKETED)
    bench = prepared(scene)
    assert bench.data.n_shutters == 2
    cfg = replace(SMALL, steps=300, growth=(1 / 3,), batch_rays=512)
    result = train(bench.data, bench.space, cfg, tmp_path / "train")
    gains = result.model.exposure.gains().detach()
    fast = 1 - bench.data.reference_shutter
    torch.testing.assert_close(gains[bench.data.reference_shutter], torch.ones(3))
    torch.testing.assert_close(gains[fast], torch.tensor([0.89, 0.93, 0.75]), rtol=0.02, atol=0)


def test_exposure_weighting_needs_a_noise_model_and_a_loss_without_one():
    noisy = TrainConfig(noise=(1e-3, 1e-5))
    assert trainer_module.exposure_weighting(noisy)
    assert trainer_module.exposure_weighting(replace(noisy, loss="reweighted_l1"))
    assert not trainer_module.exposure_weighting(TrainConfig())  # no noise model
    assert not trainer_module.exposure_weighting(replace(noisy, loss="nll"))  # weighs by it already
    assert not trainer_module.exposure_weighting(replace(noisy, mode="ldr"))
    assert not trainer_module.exposure_weighting(replace(noisy, exposure_weighting=False))


def test_train_data_reference_shutter():
    data = TrainData(
        cameras=None,
        targets=torch.zeros(3, 2, 2),
        ratio=torch.tensor([0.25, 1.0, 0.25]),
        shutter=torch.tensor([1, 0, 1]),
    )
    assert data.n_shutters == 2 and data.reference_shutter == 0


def test_sample_batch_draws_only_trainable_pixels():
    from nerf.rays import make_cameras
    from nerf.trainer import TrainData, sample_batch

    n, h, w = 3, 12, 16
    cams = make_cameras(torch.eye(4).repeat(n, 1, 1), [[20.0, 20.0, w / 2, h / 2]] * n, w, h)
    targets = torch.arange(n * h * w, dtype=torch.float32).reshape(n, h, w)  # each pixel's flat index
    shared = torch.zeros(h, w, dtype=torch.bool)
    shared[2:5, 3:9] = True  # one mask for every image
    own = torch.zeros(n, h, w, dtype=torch.bool)
    own[1, 7, 2] = own[2, 0, 15] = True  # one mask per image
    for mask in (shared, own):
        data = TrainData(cams, targets, mask, pattern=((0, 1), (1, 2)))
        _, _, target, *_ = sample_batch(data, 500, torch.Generator().manual_seed(0), "cpu")
        flat = target.sum(-1).long()  # the Bayer one-hot keeps one channel: the index itself
        assert len(flat) == 500 and bool(mask.expand(n, h, w).reshape(-1)[flat].all())
