"""synth → real DNG files → ingest: values, metadata and decisions against independent formulas."""

import json

import numpy as np
import pytest
import tifffile
from conftest import make_scene

from rawtool.io.images import read_exr
from rawtool.raw.cfa import mosaic, parse_cfa
from rawtool.raw.noise import noise_profile
from rawtool.stages import ingest


@pytest.fixture(scope="module")
def ingested(clean_bracketed_scene):
    ingest.run(clean_bracketed_scene, progress=False)
    return clean_bracketed_scene


def test_ingest_is_eq22_of_the_file_values(ingested):
    scene = ingested
    bayer, sat, frames, _ = scene.load_ingest()
    for fr in frames:
        dn = tifffile.imread(scene.root / fr["file"]).astype(np.float64)  # not through rawpy
        expected = (dn - 528.0) / (4095.0 - 528.0)
        np.testing.assert_allclose(bayer[fr["index"]], expected, rtol=0, atol=1e-7)
        assert bayer.dtype == np.float32
        assert np.array_equal(sat[fr["index"]], dn >= 4095)


def test_unprocessing_round_trip_recovers_ground_truth(ingested):
    """With noise ≈ 0 the normalised raw equals mosaic(gt · miscalibration) up to quantisation."""
    scene = ingested
    bayer, _, frames, _ = scene.load_ingest()
    cams = json.loads(scene.artifact("synth", "cameras").read_text())
    pattern = parse_cfa(cams["cfa"])
    quantum = 1 / (4095 - 528)
    for fr, view in zip(frames, cams["views"]):
        gt, attrs = read_exr(scene.artifact("synth", "linear", view=view["name"]))
        assert attrs["space"] == "camera_raw"
        expected = mosaic(gt * np.asarray(view["miscalibration"], np.float32), pattern)
        err = np.abs(bayer[fr["index"]] - expected)
        assert err.max() <= 0.5 * quantum + 1e-6


def test_metadata_is_exact(ingested):
    _, _, frames, manifest = ingested.load_ingest()
    shot, read = noise_profile(800)
    times = [1 / 30, 1 / 120, 1 / 30, 1 / 120]
    for fr, t in zip(frames, times):
        m = fr["metadata"]
        assert fr["exposure_time"] == pytest.approx(t, rel=1e-9)
        assert m["iso"] == 800
        assert np.array_equal(m["cfa_pattern"], parse_cfa("BGGR"))
        assert np.all(np.asarray(m["black_level"]) == 528) and m["white_level"] == 4095
        assert m["noise_profile"] == pytest.approx([shot, read] * 3, rel=1e-12)
        assert "ColorMatrix2" in m["color_matrix_source"]
        assert fr["exposure_ratio"] == pytest.approx(t / (1 / 30))
    assert manifest["decisions"]["exposure_scaling"]["value"] is True
    assert manifest["figures"]["shutter_speeds"] == pytest.approx([1 / 30, 1 / 120])


def test_one_shutter_speed_needs_no_exposure_scaling(tiny_scene):
    m = ingest.run(tiny_scene, progress=False)
    assert m["decisions"]["exposure_scaling"]["value"] is False
    assert "one shutter speed" in m["decisions"]["exposure_scaling"]["why"]
    assert m["decisions"]["bayer_mask"]["value"] is True
    assert tiny_scene.state("ingest") == ("done", [])


def test_binning_halves_the_size(tmp_path):
    scene = make_scene(tmp_path / "s", views=2, width=64, height=48)
    m = ingest.run(scene, ingest.IngestOptions(bin2x2=True), progress=False)
    bayer, _, _, _ = scene.load_ingest()
    assert bayer.shape == (2, 24, 32) and m["decisions"]["binning"]["value"] == 2


def test_linear_dng_needs_no_bayer_mask(tmp_path):
    from rawtool.scene import Scene

    scene = Scene(tmp_path / "lin")
    scene.raw_dir.mkdir(parents=True)
    rng = np.random.default_rng(0)
    rgb = rng.integers(100, 4000, (16, 20, 3), dtype=np.uint16)
    cm = [
        6018,
        10000,
        -617,
        10000,
        -965,
        10000,
        -8645,
        10000,
        15881,
        10000,
        2975,
        10000,
        -1530,
        10000,
        1719,
        10000,
        7642,
        10000,
    ]
    tags = [
        (50706, 1, 4, bytes([1, 4, 0, 0]), True),
        (50714, 3, 1, (64,), True),
        (50717, 3, 1, (4095,), True),
        (50721, 10, 9, tuple(cm), True),
        (50778, 3, 1, (21,), True),
        (50728, 5, 3, (1, 2, 1, 1, 1, 2), True),
        (33434, 5, 1, (1, 100), True),
        (34855, 3, 1, (200,), True),
    ]
    tifffile.imwrite(scene.raw_dir / "lin.dng", rgb, photometric=34892, extratags=tags)
    m = ingest.run(scene, progress=False)
    bayer, _, _, _ = scene.load_ingest()
    assert m["decisions"]["bayer_mask"]["value"] is False
    assert bayer.shape == (1, 16, 20, 3)
    np.testing.assert_allclose(bayer[0], (rgb - 64.0) / (4095 - 64), atol=1e-7)


def test_sensor_artefacts_reach_the_saturation_mask(tmp_path):
    scene = make_scene(
        tmp_path / "s", views=2, width=64, height=48, hot_pixels=7, saturated_row=True, emitters=0, brightness=0.2
    )
    ingest.run(scene, progress=False)
    bayer, sat, _, m = scene.load_ingest()
    assert sat[:, 0, :].all() and np.allclose(bayer[:, 0, :], 1.0)  # the saturated first row
    assert 1 <= sat[:, 1:, :].sum(axis=(1, 2)).min() <= 7  # hot pixels (may coincide or hit row 0)
    assert m["figures"]["saturated_fraction"] > 64 / (64 * 48)


def test_noise_matches_the_recorded_noise_profile(tmp_path):
    """Residuals of the noisy raw around the clean truth have variance shot·x + read (NoiseProfile)."""
    scene = make_scene(tmp_path / "n", views=2, width=96, height=64, iso=3200, brightness=0.3)
    ingest.run(scene, progress=False)
    bayer, _, frames, _ = scene.load_ingest()
    cams = json.loads(scene.artifact("synth", "cameras").read_text())
    shot, read = cams["noise_profile"]
    clean = np.stack(
        [
            mosaic(read_exr(scene.artifact("synth", "linear", view=v["name"]))[0], parse_cfa("RGGB"))
            for v in cams["views"]
        ]
    )
    resid = (bayer - clean).ravel()
    x = clean.ravel()
    for lo, hi in np.quantile(x, [[0.0, 0.3], [0.7, 1.0]]):  # the darkest and brightest 30 %
        sel = (x >= lo) & (x < hi)
        assert sel.sum() > 500
        expected = np.mean(shot * x[sel] + read)
        assert np.var(resid[sel]) == pytest.approx(expected, rel=0.15)


def test_interrupted_ingest_resumes_after_the_last_frame_written(tmp_path, monkeypatch):
    """Ctrl-C at frame 3 of 6 keeps frames 0-2; the rerun reads only frames 3-5 and its
    artifacts equal those of an uninterrupted ingest."""
    scene = make_scene(tmp_path / "s", views=6, width=48, height=32, shutters=[1 / 30, 1 / 120])
    ingest.run(scene, progress=False)
    straight = np.load(scene.artifact("ingest", "bayer"))
    frames = json.loads(scene.artifact("ingest", "frames").read_text())["frames"]
    read = []
    original = ingest.normalised_frame

    def interrupted(path, meta, bin2x2):
        if len(read) == 3:
            raise KeyboardInterrupt
        read.append(path.stem)
        return original(path, meta, bin2x2)

    monkeypatch.setattr(ingest, "normalised_frame", interrupted)
    with pytest.raises(KeyboardInterrupt):
        ingest.run(scene, progress=False)
    assert (scene.root / ".ingest.partial").is_dir()
    read.clear()
    monkeypatch.setattr(ingest, "normalised_frame", lambda p, m, b: (read.append(p.stem), original(p, m, b))[1])
    m = ingest.run(scene, progress=False)
    assert read == ["view_003", "view_004", "view_005"] and m["decisions"]["resumed"]["value"] == 3
    np.testing.assert_array_equal(np.load(scene.artifact("ingest", "bayer")), straight)
    assert json.loads(scene.artifact("ingest", "frames").read_text())["frames"] == frames
    assert not (scene.root / ".ingest.partial").exists() and not any(scene.stage_dir("ingest").glob("*.done.json"))
