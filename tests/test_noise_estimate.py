"""Noise estimated from the data (`rawtool.raw.noise.estimate_noise`): on real DNGs written by
`rawtool synth --no-noise-profile` and read back by `rawtool ingest`, against the shot and
read noise synth used; the ingest records with and without the tag; extreme frames; and
`rawtool train` sizing its field from the estimate.

What a frame can tell: shot and read are separable only over the signal levels the frame
holds. So per channel the tests check the fitted variance at both ends of the levels seen,
shot noise where it makes most of the variance at the bright end, and read noise where it
makes most of it at the dark end (elsewhere the data cannot pin it: ISO 400 at brightness
0.5 has no level where read noise is a fifth of the variance).
"""

import json
import math
import shutil

import numpy as np
import pytest
from conftest import make_scene

from rawtool.errors import RawtoolError
from rawtool.raw.noise import (
    HIGH_PASS,
    HIGH_PASS_NORM,
    add_noise,
    combine_estimates,
    estimate_noise,
    fit_bins,
    noise_profile,
)
from rawtool.scene import Scene
from rawtool.stages import bounds, ingest, poses, train

QUANTUM = 1 / (4095 - 528)  # one digital number of synth's levels, normalised
RGGB = np.array([[0, 1], [1, 2]])
CASES = [(400, 0.5), (400, 0.1), (3200, 0.5), (3200, 0.05)]  # (ISO, brightness)
TOLERANCE = 0.15


def true_noise(iso: float) -> tuple[float, float]:
    """synth's (shot, read) at an ISO; read with the 1/12 DN² of quantisation."""
    shot, read = noise_profile(iso)
    return shot, read + QUANTUM**2 / 12


@pytest.fixture(scope="module")
def untagged(tmp_path_factory):
    """Ingested synth scenes without the NoiseProfile tag (8 views of 240×180), made on demand."""
    scenes = {}

    def get(iso: float, brightness: float) -> Scene:
        if (iso, brightness) not in scenes:
            root = tmp_path_factory.mktemp(f"iso{iso:g}_b{brightness:g}")
            scene = make_scene(root, views=8, iso=iso, brightness=brightness, noise_profile=False)
            ingest.run(scene, progress=False)
            scenes[iso, brightness] = scene
        return scenes[iso, brightness]

    return get


def frames_json(scene: Scene) -> dict:
    return json.loads(scene.artifact("ingest", "frames").read_text())


@pytest.mark.parametrize("iso, brightness", CASES)
def test_the_estimate_recovers_the_noise_synth_used(untagged, iso, brightness):
    doc = frames_json(untagged(iso, brightness))
    shot, read = true_noise(iso)
    estimate = doc["noise"]["estimate"]
    assert estimate["frames"] == 8
    for c in "RGB":
        s, r = estimate["channels"][c]
        fits = [f["noise_estimate"]["channels"][c] for f in doc["frames"]]
        lo = max(float(np.median([f["signal"][0] for f in fits])), 0.0)
        hi = float(np.median([f["signal"][1] for f in fits]))
        for x in (lo, hi):  # the variance over the levels the frames hold
            assert s * x + r == pytest.approx(shot * x + read, rel=TOLERANCE), (c, x)
        if shot * hi >= 3 * read:  # shot noise ≥ 75 % of the variance at the bright end
            assert s == pytest.approx(shot, rel=TOLERANCE), c
        if read >= shot * lo:  # read noise ≥ 50 % at the dark end
            assert r == pytest.approx(read, rel=TOLERANCE), c
    assert estimate["all"][0] == pytest.approx(shot, rel=TOLERANCE)


def test_hot_pixels_emitters_and_a_saturated_row_leave_the_estimate_intact(tmp_path):
    """The dark preset's extras (20 hot pixels a frame, the first row saturated, emitters)
    and its two exposures, at ISO 1600."""
    scene = make_scene(tmp_path / "s", preset="dark", views=8, iso=1600, noise_profile=False)
    ingest.run(scene, progress=False)
    shot, read = true_noise(1600)
    s, r = frames_json(scene)["noise"]["estimate"]["all"]
    assert s == pytest.approx(shot, rel=TOLERANCE) and r == pytest.approx(read, rel=TOLERANCE)


def test_the_residual_filter_and_its_correction_factor():
    """Σt² = C(16, 8) = 12870 (so w = t⊗t / Σt² has Σw² = 1); t kills polynomials of degree ≤ 7."""
    assert HIGH_PASS_NORM == math.comb(16, 8) == 12870
    i = np.arange(-4, 5, dtype=np.float64)
    for degree in range(8):
        assert abs(float(HIGH_PASS @ i**degree)) < 1e-6 * float(np.abs(HIGH_PASS) @ np.abs(i) ** degree + 1)
    assert abs(float(HIGH_PASS @ i**8)) > 1e3


def test_a_smooth_frame_with_known_noise_is_fitted_within_a_few_percent():
    """Pure numpy: a 1024×1024 mosaic of smooth signal (0.02-0.6) with ISO 1600 noise, in float32."""
    yy, xx = np.mgrid[0:1024, 0:1024].astype(np.float32)
    signal = (0.02 + 0.58 * (xx / 1024) * (0.6 + 0.4 * np.cos(yy / 97))).astype(np.float32)
    shot, read = noise_profile(1600)
    mosaic = add_noise(signal, shot, read, np.random.default_rng(3))
    assert mosaic.dtype == np.float32
    e = estimate_noise(mosaic, RGGB)
    for fit in [*e["channels"].values(), e["all"]]:
        assert fit["shot"] == pytest.approx(shot, rel=0.05) and fit["note"] == ""
        assert fit["shot"] * 0.05 + fit["read"] == pytest.approx(shot * 0.05 + read, rel=0.05)
    assert e["all"]["read"] == pytest.approx(read, rel=0.25)
    assert e["all"]["residual"] < 3 * e["all"]["expected_residual"]


def test_a_clean_scene_has_next_to_no_shot_noise(tmp_path):
    scene = make_scene(tmp_path / "s", views=4, noise=False, noise_profile=False)
    ingest.run(scene, progress=False)
    estimate = frames_json(scene)["noise"]["estimate"]
    shot400 = noise_profile(400)[0]
    assert 0 <= estimate["all"][0] < 0.05 * shot400  # what remains is texture the filter lets through
    assert all(0 <= p[0] < 0.15 * shot400 for p in estimate["channels"].values())


def test_ingest_records_the_tag_and_the_estimate(tiny_scene, untagged):
    """With the tag: the tag's pair is the one handed on, the estimate sits beside it; without
    it: the estimate is handed on (the scene's fit through all frames' bins, per channel and
    overall; the median of the per-frame fits beside it)."""
    m = ingest.run(tiny_scene, progress=False)
    record = ingest.IngestOutput.read(tiny_scene)
    assert m["decisions"]["noise_model"]["value"] == record.noise_model == ingest.NOISE_TAG
    assert record.noise_profile == pytest.approx(list(noise_profile(400)), rel=1e-12)
    assert m["figures"]["noise_profile"] == record.noise_profile
    doc = frames_json(tiny_scene)
    assert doc["noise"]["tag"] == record.noise_profile and all("noise_estimate" in f for f in doc["frames"])

    scene = untagged(3200, 0.5)
    m, record, doc = scene.read_manifest("ingest"), ingest.IngestOutput.read(scene), frames_json(scene)
    assert m["decisions"]["noise_model"]["value"] == record.noise_model == ingest.NOISE_ESTIMATED
    assert "8 of 8 frames have no NoiseProfile tag" in m["decisions"]["noise_model"]["why"]
    assert all(f["metadata"]["noise_profile"] is None for f in doc["frames"])
    assert record.noise_profile == doc["noise"]["estimate"]["all"] == m["figures"]["noise_profile"]
    assert m["figures"]["noise_estimate"]["all"] == pytest.approx(record.noise_profile, rel=1e-3)
    per_frame = [f["noise_estimate"] for f in doc["frames"]]
    assert doc["noise"]["estimate"] == combine_estimates(per_frame)
    bins = [np.concatenate([e["all"][k] for e in per_frame]) for k in ("levels", "variances", "counts")]
    joint = fit_bins(*bins)  # the scene's pair: one line through every frame's bins
    assert record.noise_profile == [joint["shot"], joint["read"]]
    median = float(np.median([e["all"]["shot"] for e in per_frame]))
    assert doc["noise"]["estimate"]["frame_median"]["all"][0] == pytest.approx(median)
    assert m["timings"]["noise_estimate_s"] > 0


def test_binning_quarters_the_tag(tmp_path):
    scene = make_scene(tmp_path / "s", views=2, width=128, height=96, iso=800)
    ingest.run(scene, ingest.IngestOptions(bin2x2=True), progress=False)
    record = ingest.IngestOutput.read(scene)
    assert record.noise_profile == pytest.approx([p / 4 for p in noise_profile(800)], rel=1e-12)


def no_nan(value) -> bool:
    json.dumps(value, allow_nan=False)  # raises on NaN or infinity
    return True


@pytest.mark.parametrize(
    "frame",
    ["black", "saturated", "nan", "tiny", "flat"],
)
def test_frames_without_usable_pixels_give_no_estimate_and_say_why(frame):
    rng = np.random.default_rng(0)
    mosaic = {
        "black": np.zeros((180, 240), np.float32),
        "saturated": np.ones((180, 240), np.float32),
        "nan": np.full((180, 240), np.nan, np.float32),
        "tiny": rng.random((12, 14)).astype(np.float32),
        "flat": np.full((180, 240), 0.3, np.float32),
    }[frame]
    e = estimate_noise(mosaic, RGGB, mosaic >= 1)
    assert no_nan(e)
    assert e["all"]["shot"] is None and "no estimate" in e["all"]["note"]
    assert combine_estimates([e])["all"] is None


def test_a_dark_frame_gives_read_noise_only():
    mosaic = add_noise(np.zeros((180, 240), np.float32), 0.0, 1e-5, np.random.default_rng(1))
    e = estimate_noise(mosaic, RGGB)
    assert no_nan(e)
    for fit in [*e["channels"].values(), e["all"]]:
        assert fit["shot"] == 0 and "read noise only" in fit["note"]
        assert fit["read"] == pytest.approx(1e-5, rel=0.15)


def test_an_all_but_saturated_scene_without_the_tag_has_no_noise_model(tmp_path):
    scene = make_scene(tmp_path / "s", views=2, width=64, height=48, brightness=40.0, noise_profile=False)
    m = ingest.run(scene, progress=False)
    assert m["figures"]["saturated_fraction"] > 0.95
    record = ingest.IngestOutput.read(scene)
    assert record.noise_profile is None and record.noise_model == ingest.NOISE_NONE
    assert "take the data as noise-free" in m["decisions"]["noise_model"]["why"]
    assert no_nan(m)


def test_an_ingest_record_without_the_noise_fields_asks_for_a_rerun(tmp_path, tiny_scene):
    ingest.run(tiny_scene, progress=False)
    scene = Scene(tmp_path / "s")
    shutil.copytree(tiny_scene.root / "ingest", scene.root / "ingest")
    path = scene.stage_dir("ingest") / "manifest.json"
    m = json.loads(path.read_text())
    del m["output"]["noise_profile"]
    path.write_text(json.dumps(m))
    with pytest.raises(RawtoolError, match="older rawtool; rerun `rawtool ingest"):
        ingest.IngestOutput.read(scene)


def test_train_sizes_the_field_from_the_estimate_as_from_the_tag(tmp_path):
    """The same ISO 3200 pixels with and without the tag: the SNR within 5 %, the colour grid
    within a cell or 5 %, and the field_resolution reason names the noise model."""
    prepared = {}
    for tag in (True, False):
        scene = make_scene(
            tmp_path / str(tag), views=8, width=160, height=120, iso=3200, noise_profile=tag, true_poses=True
        )
        ingest.run(scene, progress=False)
        poses.run(scene, progress=False)
        bounds.run(scene)
        prepared[tag] = train.prepare(scene, train.TrainOptions(eval_views=1))
    tagged, estimated = prepared[True], prepared[False]
    assert (tagged.noise_model, estimated.noise_model) == (ingest.NOISE_TAG, ingest.NOISE_ESTIMATED)
    assert estimated.snr == pytest.approx(tagged.snr, rel=0.05) and tagged.snr < 12
    for a, b in zip(estimated.config.resolution, tagged.config.resolution):  # the sizing follows the SNR smoothly
        assert abs(a - b) <= max(1, 0.05 * b)
    reason = train.field_reason(estimated.snr, 12.0, {}, estimated.noise_model)
    assert "noise: estimated from the data" in reason and "coarser" in reason
    assert train.field_reason(None, 12.0, {}).startswith("no NoiseProfile tag and no noise estimated")


def test_binned_noise_variance_is_the_model_over_f_squared(tmp_path):
    """`ingest --downscale 3`: the binned frames' noise (noisy minus the same binning of the clean
    truth, E[raw] = mosaic(gt)) has the variance (shot·x + read) / 9 the record hands on, x the
    binned clean signal, per signal level; and later stages get intrinsics scaled by 1/3."""
    from rawtool.io.images import read_exr
    from rawtool.raw.cfa import bin_bayer, mosaic
    from rawtool.stages import bounds, poses
    from rawtool.stages.views import load_views

    scene = make_scene(tmp_path / "s", views=3, width=192, height=144, iso=3200, true_poses=True)
    m = ingest.run(scene, ingest.IngestOptions(downscale=3), progress=False)
    record = ingest.IngestOutput.read(scene)
    assert (record.width, record.height) == (64, 48) and m["decisions"]["binning"]["value"] == 3
    shot, read = record.noise_profile
    assert [shot, read] == pytest.approx([p / 9 for p in noise_profile(3200)], rel=1e-12)
    bayer, _, frames, _ = scene.load_ingest()
    pattern = np.asarray(frames[0]["metadata"]["cfa_pattern"])
    residuals, levels = [], []
    for i, f in enumerate(frames):
        clean = mosaic(read_exr(scene.artifact("synth", "linear", view=f["name"]))[0][..., :3], pattern)
        binned, _ = bin_bayer(clean, 3)
        residuals.append(np.asarray(bayer[i]) - binned)
        levels.append(binned)
    r, x = np.concatenate([a.ravel() for a in residuals]), np.concatenate([a.ravel() for a in levels])
    edges = np.quantile(x, np.linspace(0, 1, 6))
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (x >= lo) & (x < hi)
        predicted = np.mean(shot * x[sel] + read)
        assert np.var(r[sel]) == pytest.approx(predicted, rel=0.08), (lo, hi)
    poses.run(scene, poses.PosesOptions(), progress=False)
    bounds.run(scene)
    cams = load_views(scene).cameras
    truth = json.loads(scene.artifact("synth", "cameras").read_text())["views"][0]["camera"]
    assert (cams.width, cams.height) == (64, 48)
    assert float(cams.intrinsics[0, 0]) == pytest.approx(truth["fx"] / 3, rel=1e-6)
