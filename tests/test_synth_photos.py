"""`rawtool synth --from-photos`: ordinary photos unprocessed into raw scenes (Brooks et al. 2019).

The numerics against closed forms and an independent implementation (Pillow's EXIF turns);
the scene against its own definitions: the ground truth is E[raw] = mosaic(gt · miscalibration),
the DNGs tonemapped back by §4.3 give the photos again, the noise is the NoiseProfile's; bad
input is one line and nothing written. A tiny PNG set the tests write themselves always runs;
the real photo sets (../shared/data/multiview) when present.
"""

import json

import numpy as np
import pytest
import tifffile
from conftest import assert_one_line_error, run_cli, shared_data

from rawtool.errors import RawtoolError
from rawtool.io.images import read_exr, read_image, write_jpeg, write_png
from rawtool.orientation import exif_orient, oriented_size
from rawtool.raw.align import psnr
from rawtool.raw.cfa import mosaic, parse_cfa
from rawtool.raw.colour import neutral_for_d65, rgb_to_raw_matrix
from rawtool.raw.noise import noise_profile
from rawtool.raw.tonemap import linear_rgb_array, srgb_encode
from rawtool.scene import Scene
from rawtool.stages import bounds, ingest, poses, synth
from rawtool.synth.unprocess import (
    lanczos,
    resample_matrix,
    resize,
    srgb_decode,
)

QUANTUM = 1 / (4095 - 528)  # one digital number in normalised raw units


# -- the numerics -------------------------------------------------------------------------------------


def test_srgb_decode_inverts_eq21():
    # srgb_encode evaluates eq. 21 branch-free, assuming the curve continuous at its knee; it is
    # continuous to 2.9e-8 only (1.055 t^(1/2.4) - 0.055 vs 12.92 t), hence the tolerance.
    d = np.linspace(0, 1, 100001)
    np.testing.assert_allclose(srgb_encode(srgb_decode(d)), d, rtol=0, atol=3e-8)
    x = np.linspace(0, 1, 100001)
    np.testing.assert_allclose(srgb_decode(srgb_encode(x)), x, rtol=0, atol=3e-9)
    bright = d[d > 0.05]
    np.testing.assert_allclose(srgb_encode(srgb_decode(bright)), bright, rtol=0, atol=1e-12)
    knee = 12.92 * 0.0031308
    assert srgb_decode(np.array([knee]))[0] == pytest.approx(0.0031308, rel=1e-12)  # continuous at the knee
    assert srgb_decode(np.array([0.5]))[0] == pytest.approx(((0.5 + 0.055) / 1.055) ** 2.4, rel=1e-12)
    assert srgb_decode(np.zeros(3, np.float32)).dtype == np.float32


@pytest.mark.parametrize("orientation", range(1, 9))
def test_exif_orient_turns_as_pillow_does(orientation):
    image_ops = pytest.importorskip("PIL.ImageOps")
    from PIL import Image

    stored = np.random.default_rng(orientation).integers(0, 255, (5, 7, 3), dtype=np.uint8)
    img = Image.fromarray(stored)
    exif = img.getexif()
    exif[0x0112] = orientation
    img.info["exif"] = exif.tobytes()
    img.getexif()[0x0112] = orientation
    expected = np.asarray(image_ops.exif_transpose(img))
    shown = exif_orient(stored, orientation)
    np.testing.assert_array_equal(shown, expected)
    assert (shown.shape[1], shown.shape[0]) == oriented_size(7, 5, orientation)


def test_exif_orient_refuses_unknown_codes():
    with pytest.raises(ValueError, match="orientation 9"):
        exif_orient(np.zeros((2, 2, 3)), 9)


def test_lanczos_window():
    assert lanczos(np.array([0.0]))[0] == 1.0
    np.testing.assert_allclose(lanczos(np.array([1.0, 2.0, -1.0, 3.0, 4.5])), 0, atol=1e-16)  # zeros at integers
    x = 0.4
    assert lanczos(np.array([x]))[0] == pytest.approx(np.sinc(x) * np.sinc(x / 3))


@pytest.mark.parametrize("n_in,n_out", [(100, 50), (99, 40), (378, 189), (64, 64), (20, 31)])
def test_resample_matrix_preserves_constants_and_stays_local(n_in, n_out):
    m = resample_matrix(n_in, n_out)
    assert m.shape == (n_out, n_in)
    np.testing.assert_allclose(m.sum(axis=1), 1, atol=1e-6)
    s = max(n_in / n_out, 1)
    centres = (np.arange(n_out) + 0.5) * n_in / n_out - 0.5
    far = np.abs(np.arange(n_in)[None, :] - centres[:, None]) >= 3 * s
    assert not m[far].any()  # support: 3 lobes, widened by the shrink factor


def test_resize_is_its_two_matrices_and_antialiases():
    rng = np.random.default_rng(0)
    x = rng.random((40, 60, 3)).astype(np.float32)
    expected = np.einsum("yi,xj,ijc->yxc", resample_matrix(40, 20), resample_matrix(60, 30), x)
    np.testing.assert_allclose(resize(x, 30, 20), expected, atol=1e-5)
    assert resize(x, 60, 40) is not None and np.array_equal(resize(x, 60, 40), x)
    checker = np.indices((64, 64)).sum(0) % 2  # the highest frequency: must not alias into the result
    small = resize(np.repeat(checker[..., None], 3, 2).astype(np.float32), 32, 32)
    assert np.ptp(small[4:-4, 4:-4]) < 0.02 and small.mean() == pytest.approx(0.5, abs=0.01)
    ramp = np.tile(np.linspace(0, 1, 64, dtype=np.float32)[None, :, None], (8, 1, 3))
    half = resize(ramp, 32, 8)
    np.testing.assert_allclose(half[:, 3:-3, 0], (ramp[:, 0::2, 0] + ramp[:, 1::2, 0])[:, 3:-3] / 2, atol=1e-3)


# -- a photo set written here ---------------------------------------------------------------------


def smooth_photo(width: int, height: int, seed: int) -> np.ndarray:
    """An 8-bit photo of smooth colour gradients and blobs (well inside the sRGB range), so that the
    bilinear demosaic of §4.3 is nearly exact on it."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width] / max(width, height)
    channels = []
    for _ in range(3):
        f = rng.uniform(0.5, 2.0, 2)
        phase = rng.uniform(0, 2 * np.pi, 2)
        channels.append(0.5 + 0.2 * np.sin(2 * np.pi * f[0] * x + phase[0]) * np.cos(2 * np.pi * f[1] * y + phase[1]))
    image = np.stack(channels, -1) + 0.15 * (x - 0.5)[..., None]
    return np.clip(np.rint(np.clip(image, 0.05, 0.95) * 255), 0, 255).astype(np.uint8)


@pytest.fixture
def photos(tmp_path):
    """Four 64×48 PNG photos."""
    folder = tmp_path / "photos"
    folder.mkdir()
    for i in range(4):
        write_png(folder / f"shot {i}.png", smooth_photo(64, 48, i))  # a space: view names replace it
    return folder


def synth_photos(root, folder, **options) -> Scene:
    scene = Scene(root)
    synth.run(scene, synth.SynthOptions(from_photos=folder, **options), progress=False)
    return scene


def cameras_json(scene: Scene) -> dict:
    return json.loads(scene.artifact("synth", "cameras").read_text())


def tonemapped_back(scene: Scene) -> dict:
    """Each view's DNG through ingest and §4.3 (demosaic, white balance, C_all, sRGB curve) at the
    truth's exposure (a white photo pixel → 1): name → sRGB H×W×3."""
    ingest.run(scene, progress=False)
    bayer, _, frames, _ = scene.load_ingest()
    views = {v["name"]: v for v in cameras_json(scene)["views"]}
    out = {}
    for f in frames:
        rgb = linear_rgb_array(np.array(bayer[f["index"]]), f["metadata"]["cfa_pattern"], np.asarray(f["raw_to_rgb"]))
        out[f["name"]] = srgb_encode(np.clip(rgb / views[f["name"]]["exposure_scale"], 0, 1))
    return out


def test_photos_round_trip_through_the_dngs(photos, tmp_path):
    """--no-noise (quantisation only): the DNGs ingested and tonemapped back are the photos again,
    within the bilinear demosaic's and the quantisation's error (measured 49.6-52.1 dB)."""
    scene = synth_photos(tmp_path / "s", photos, noise=False, iso=800)
    back = tonemapped_back(scene)
    assert sorted(back) == ["shot_0", "shot_1", "shot_2", "shot_3"]
    for i in range(4):
        photo = read_image(photos / f"shot {i}.png")
        assert back[f"shot_{i}"].shape == photo.shape
        assert psnr(back[f"shot_{i}"], photo) > 48
    m = scene.read_manifest("synth")
    assert m["decisions"]["resize"]["value"] is None
    assert m["decisions"]["images"]["value"] == {"copied": 0, "re_encoded": 4}  # PNGs → JPEG
    assert m["decisions"]["noise"]["value"] is None
    for i in range(4):  # the camera JPEGs: the photos re-encoded at the DNG's size (measured 44.9-47.4 dB)
        assert psnr(read_image(scene.images_dir / f"shot_{i}.jpg"), read_image(photos / f"shot {i}.png")) > 43


def test_ground_truth_is_the_expected_raw(photos, tmp_path):
    """gt/linear/NAME.exr = rgb_to_raw · srgb_decode(photo) · exposure scale (independently), and the
    DNG holds mosaic(gt · miscalibration) to half a digital number, fast-shutter views included."""
    scene = synth_photos(
        tmp_path / "s", photos, noise=False, shutters=(1 / 30, 1 / 120), miscalibration=(0.89, 0.93, 0.75), cfa="GRBG"
    )
    cams = cameras_json(scene)
    assert cams["true_cameras"] is False and cams["source"] == "photos"
    assert scene.synth_truth() is None  # poses and bounds score against no true geometry
    cm = synth.COLOR_MATRIX_D65
    to_raw = rgb_to_raw_matrix(cm, neutral_for_d65(cm))
    for i, view in enumerate(cams["views"]):
        assert view["photo"] == f"shot {i}.png" and "camera" not in view and "depth_range" not in view
        gt, attrs = read_exr(scene.artifact("synth", "linear", view=view["name"]))
        assert attrs["space"] == "camera_raw"
        photo = read_image(photos / view["photo"]).astype(np.float64)
        linear = np.where(photo <= 0.04045, photo / 12.92, ((photo + 0.055) / 1.055) ** 2.4)
        scale = 0.5 * (1 if i % 2 == 0 else 0.25)  # the demo brightness; 1/120 s is 1/4 of 1/30 s
        assert view["exposure_scale"] == pytest.approx(scale)
        np.testing.assert_allclose(gt, linear @ to_raw.T * scale, atol=2e-6)
        dn = tifffile.imread(scene.raw_dir / f"{view['name']}.dng").astype(np.float64)
        expected = mosaic(gt * np.asarray(view["miscalibration"], np.float32), parse_cfa("GRBG"))
        assert np.abs((dn - 528) * QUANTUM - expected).max() <= 0.5 * QUANTUM + 1e-6
    assert [v["miscalibration"] for v in cams["views"][:2]] == [[1, 1, 1], pytest.approx([0.89, 0.93, 0.75])]
    assert not (scene.stage_dir("synth") / "gt" / "depth").exists()


def test_noise_matches_the_noise_profile_at_the_chosen_iso(tmp_path):
    """Residuals of the ingested raw around E[raw] have variance shot · x + read of ISO 6400,
    the NoiseProfile the DNGs carry."""
    folder = tmp_path / "photos"
    folder.mkdir()
    for i in range(2):
        write_png(folder / f"p{i}.png", smooth_photo(128, 96, i))
    scene = synth_photos(tmp_path / "s", folder, iso=6400, brightness=0.6)
    ingest.run(scene, progress=False)
    bayer, _, frames, _ = scene.load_ingest()
    shot, read = noise_profile(6400)
    assert frames[0]["metadata"]["noise_profile"] == pytest.approx([shot, read] * 3, rel=1e-12)
    clean = np.stack(
        [mosaic(read_exr(scene.artifact("synth", "linear", view=f["name"]))[0], parse_cfa("RGGB")) for f in frames]
    )
    resid, x = (bayer - clean).ravel(), clean.ravel()
    for lo, hi in np.quantile(x, [[0.0, 0.3], [0.7, 1.0]]):
        sel = (x >= lo) & (x < hi)
        assert np.var(resid[sel]) == pytest.approx(np.mean(shot * x[sel] + read), rel=0.1)
    assert scene.read_manifest("synth")["decisions"]["noise"]["value"] == {"iso": 6400, "shot": shot, "read": read}


def test_exif_orientation_is_honoured_or_kept_as_stored(tmp_path):
    folder = tmp_path / "photos"
    folder.mkdir()
    stored = smooth_photo(64, 48, 7)
    write_jpeg(folder / "portrait.jpg", stored)
    import OpenImageIO as oiio  # tag the JPEG as a phone does a portrait shot: Orientation 6

    buf = oiio.ImageBuf(str(folder / "portrait.jpg"))
    buf.specmod().attribute("Orientation", 6)
    buf.write(str(folder / "tagged.jpg"))
    (folder / "portrait.jpg").unlink()
    scene = synth_photos(tmp_path / "exif", folder, noise=False)
    assert tifffile.imread(scene.raw_dir / "tagged.dng").shape == (64, 48)  # shown portrait
    jpeg = read_image(scene.images_dir / "tagged.jpg")
    assert jpeg.shape == (64, 48, 3)  # re-encoded turned, not copied with its tag
    assert psnr(jpeg, exif_orient(read_image(folder / "tagged.jpg"), 6)) > 35
    m = scene.read_manifest("synth")
    assert m["decisions"]["images"]["value"] == {"copied": 0, "re_encoded": 1}
    assert m["decisions"]["source_photos"]["value"]["photos"][0]["orientation"] == 6
    assert "turned as its EXIF Orientation" in m["decisions"]["orientation"]["why"]
    kept = synth_photos(tmp_path / "stored", folder, noise=False, orientation="stored")
    assert tifffile.imread(kept.raw_dir / "tagged.dng").shape == (48, 64)
    assert "EXIF tags ignored" in kept.read_manifest("synth")["decisions"]["orientation"]["why"]


def test_an_untagged_jpeg_at_its_size_is_copied(tmp_path):
    folder = tmp_path / "photos"
    folder.mkdir()
    write_jpeg(folder / "a.jpg", smooth_photo(64, 48, 1))
    scene = synth_photos(tmp_path / "s", folder)
    assert (scene.images_dir / "a.jpg").read_bytes() == (folder / "a.jpg").read_bytes()
    assert scene.read_manifest("synth")["decisions"]["images"]["value"] == {"copied": 1, "re_encoded": 0}


@pytest.mark.parametrize(
    "options,size", [({"width": 32}, (32, 24)), ({"height": 30}, (40, 30)), ({"downscale": 2.0}, (32, 24))]
)
def test_resize_keeps_the_aspect(photos, tmp_path, options, size):
    scene = synth_photos(tmp_path / "s", photos, views=2, **options)
    w, h = size
    assert tifffile.imread(scene.raw_dir / "shot_0.dng").shape == (h, w)
    assert read_image(scene.images_dir / "shot_0.jpg").shape == (h, w, 3)
    assert read_exr(scene.artifact("synth", "linear", view="shot_0"))[0].shape == (h, w, 3)
    m = scene.read_manifest("synth")
    assert m["decisions"]["resize"]["value"] == {"from": [64, 48], "to": [w, h], "filter": "lanczos3"}
    assert m["config"]["resolved"]["width"] == w and m["figures"]["source_width"] == 64


def test_views_spread_evenly_over_the_photos(photos, tmp_path):
    scene = synth_photos(tmp_path / "s", photos, views=3)
    assert [p.stem for p in scene.raw_files()] == ["shot_0", "shot_2", "shot_3"]  # round(linspace(0, 3, 3))
    assert "3 of the 4 photos" in scene.read_manifest("synth")["decisions"]["source_photos"]["why"]


# -- bad input: one line, exit 2, nothing written ------------------------------------------------------


def assert_nothing_written(root):
    assert not (root / "synth").exists() and not (root / "raw").exists()
    assert not [p for p in root.iterdir() if p.name.startswith(".")] if root.exists() else True


def test_bad_photo_folders(tmp_path, photos):
    s = tmp_path / "s"
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("no photos here")
    assert_one_line_error(run_cli("synth", s, "--from-photos", empty), "empty", "no JPEG, PNG or HEIC photos")
    assert_one_line_error(run_cli("synth", s, "--from-photos", tmp_path / "nowhere"), "nowhere", "not a folder")
    assert_one_line_error(run_cli("synth", s, "--from-photos", photos, "--views", 9), "--views 9", "at most 4")
    assert_nothing_written(s)


def test_a_corrupt_or_truncated_photo_writes_nothing(tmp_path, photos):
    s = tmp_path / "s"
    assert run_cli("synth", s, "-q", "--views", 2, "--width", 32, "--height", 24).exit_code == 0
    before = sorted(p.name for p in (s / "raw").iterdir())
    (photos / "shot 1.png").write_bytes(b"\x89PNG not really a PNG")
    r = run_cli("synth", s, "--from-photos", photos, "--force")
    assert_one_line_error(r, "shot 1.png", "unreadable image")
    good = tmp_path / "good.jpg"
    write_jpeg(good, smooth_photo(64, 48, 9))
    (photos / "shot 1.png").unlink()
    (photos / "shot 5.jpg").write_bytes(good.read_bytes()[: good.stat().st_size // 2])  # header fine, pixels cut
    r = run_cli("synth", s, "--from-photos", photos, "--force")
    assert_one_line_error(r, "shot 5.jpg", "unreadable image", "Premature end")
    assert sorted(p.name for p in (s / "raw").iterdir()) == before  # the earlier scene is intact
    assert not [p for p in s.iterdir() if p.name.startswith(".")]


def test_mixed_sizes_name_the_photo_and_the_fix(tmp_path, photos):
    write_png(photos / "wide.png", smooth_photo(80, 48, 3))
    assert_one_line_error(
        run_cli("synth", tmp_path / "s", "--from-photos", photos), "wide.png", "80×48", "one shared camera"
    )
    assert_nothing_written(tmp_path / "s")


def test_view_names_must_stay_distinct(tmp_path, photos):
    write_png(photos / "shot_0.png", smooth_photo(64, 48, 5))  # 'shot 0.png' also becomes shot_0
    assert_one_line_error(run_cli("synth", tmp_path / "s", "--from-photos", photos), "shot_0", "rename one")


@pytest.mark.parametrize(
    "args,needles",
    [
        (["--true-poses"], ["--true-poses", "no true cameras"]),
        (["--emitters", "2"], ["--emitters"]),
        (["--layout", "360"], ["--layout"]),
        (["--downscale", "2", "--width", "32"], ["--downscale", "one way"]),
        (["--width", "128"], ["--width 128", "larger than the photos"]),
        (["--width", "40", "--height", "40"], ["aspect", "give one of them"]),
        (["--downscale", "7"], ["--downscale 7", "smaller than 8"]),
    ],
)
def test_refused_options(tmp_path, photos, args, needles):
    assert_one_line_error(run_cli("synth", tmp_path / "s", "--from-photos", photos, *args), *needles)
    assert_nothing_written(tmp_path / "s")


def test_photo_only_options_need_photos_and_the_api_refuses_the_same():
    for args, flag in ((["--downscale", "2"], "--downscale"), (["--orientation", "stored"], "--orientation")):
        assert_one_line_error(run_cli("synth", "/nonexistent/s", *args), flag, "only with --from-photos")
    with pytest.raises(RawtoolError, match="--true-poses"):
        synth.SynthOptions(from_photos="x", true_poses=True)
    with pytest.raises(RawtoolError, match="--downscale: only with --from-photos"):
        synth.SynthOptions(downscale=2)


# -- real photos (../shared/data/multiview) -------------------------------------------------------------


def test_fern_round_trip_and_geometry_against_llff(tmp_path):
    """LLFF fern at 504×378, 8 views, --no-noise: (1) DNG → §4.3 equals the same pipeline on the
    ground truth's E[raw] (quantisation only, measured 61.0-61.8 dB), and the photo within the bilinear
    demosaic's error on fern's fine leaves (measured 21.3-23.5 dB, all of it the demosaic's); (2) `rawtool poses` on the
    scene registers every view, camera centres within 2 % of the spread of LLFF's own poses."""
    from rawtool import geometry as g
    from rawtool.io import colmap

    src = shared_data("multiview", "llff_fern")
    scene = synth_photos(tmp_path / "fern", src / "images_8", views=8, noise=False)
    back = tonemapped_back(scene)
    views = cameras_json(scene)["views"]
    raw_to_rgb = np.asarray(cameras_json(scene)["raw_to_rgb"])
    for v in views:
        gt = read_exr(scene.artifact("synth", "linear", view=v["name"]))[0]
        truth = linear_rgb_array(np.ascontiguousarray(mosaic(gt, parse_cfa("RGGB"))), parse_cfa("RGGB"), raw_to_rgb)
        truth = srgb_encode(np.clip(truth / v["exposure_scale"], 0, 1))
        assert psnr(back[v["name"]], truth) > 58
        assert psnr(back[v["name"]], read_image(src / "images_8" / v["photo"])) > 20.5
    m = poses.run(scene, progress=False)
    assert m["figures"]["registered"] == 8
    assert m["decisions"]["ground_truth"]["value"] is None
    ref, _ = colmap.read_poses_bounds(src / "poses_bounds.npy")
    indices = [int(v["name"][-3:]) for v in views]
    est = np.stack([np.asarray(c["c2w"]) for c in json.loads(scene.artifact("poses", "cameras").read_text())["views"]])
    e = g.pose_errors(est, ref.c2w[indices])
    assert e["position_error"].max() / e["spread"] < 0.02 and e["rotation_error_deg"].max() < 1.0
    b = bounds.run(scene)
    assert "true_near" not in b["figures"]  # no true depths to compare with


def test_sceaux_castle_from_photos_registers_in_colmap(tmp_path):
    """11 photos of 2832×2128, 8 of them unprocessed at 504 px wide (ISO 1600): all register."""
    src = shared_data("multiview", "sceaux_castle", "images")
    scene = synth_photos(tmp_path / "castle", src, views=8, width=504, iso=1600)
    assert tifffile.imread(scene.raw_files()[0]).shape == (379, 504)
    m = poses.run(scene, progress=False)
    assert m["figures"]["registered"] == m["figures"]["images"] == 8
    cams = json.loads(scene.artifact("poses", "cameras").read_text())
    assert (cams["camera"]["width"], cams["camera"]["height"]) == (504, 379)  # the DNGs' size


def test_monstree_mixed_orientations(tmp_path):
    """iPhone shots, 19 tagged Orientation 6 and 4 tagged 1: as shown they are of two sizes (one
    line, suggesting --orientation stored); stored, they share the sensor's landscape size."""
    src = shared_data("multiview", "monstree")
    r = run_cli("synth", tmp_path / "s", "--from-photos", src)
    assert_one_line_error(r, "4032×3024", "3024×4032", "--orientation stored")
    assert_nothing_written(tmp_path / "s")
    scene = synth_photos(tmp_path / "t", src, views=2, width=252, orientation="stored")
    assert tifffile.imread(scene.raw_files()[0]).shape == (189, 252)
    assert "EXIF tags ignored" in scene.read_manifest("synth")["decisions"]["orientation"]["why"]
