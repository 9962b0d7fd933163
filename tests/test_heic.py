"""HEIC/HEIF camera images (an iPhone's default beside its DNGs): real files written by
pillow-heif (libheif's x265 encoder), read as stored with their EXIF Orientation, matched to
raw frames by stem, and given to a real COLMAP run as JPEG copies in poses/images/."""

import json

import numpy as np
import pytest
from conftest import assert_one_line_error, copy_scene, run_cli
from test_poses import assert_nothing_written, set_dng_orientation

from rawtool import geometry as g
from rawtool.io.heic import EXIF_ORIENTATION
from rawtool.io.images import image_header, read_frame, read_photo, write_jpeg
from rawtool.orientation import exif_orient
from rawtool.stages import poses as stage
from rawtool.stages.train import camera_jpeg


def write_heic(path, stored: np.ndarray, tag: int = 1) -> None:
    """A HEIC as a phone writes one: `stored` pixels, the turn to show them as `irot`/`imir`
    boxes (pillow-heif makes them from the tag) and the EXIF Orientation `tag` beside them."""
    import pillow_heif
    from PIL import Image

    exif = Image.Exif()
    exif[EXIF_ORIENTATION] = tag
    pillow_heif.from_pillow(Image.fromarray(stored)).save(path, quality=95, exif=exif.tobytes())


def smooth_image(height: int, width: int, seed: int = 0) -> np.ndarray:
    """An asymmetric, smooth test image (lossy codecs keep it within a few codes)."""
    y, x = np.mgrid[0:height, 0:width] / np.array([height, width])[:, None, None]
    rng = np.random.default_rng(seed)
    phases = rng.uniform(0, 2 * np.pi, 3)
    rgb = np.stack([0.5 + 0.4 * np.sin(2 * np.pi * (x + 0.5 * y * c) + p) for c, p in zip((1, 2, 3), phases)], -1)
    rgb[: height // 3, : width // 4] = (0.9, 0.1, 0.1)  # a red corner: any turn or mirror moves it
    return np.round(255 * rgb).astype(np.uint8)


@pytest.mark.parametrize("tag", [1, 6, 8, 3])
def test_heic_reads_as_stored_with_its_orientation(tmp_path, tag):
    """The pixels as stored come back within JPEG-like error whatever the tag, with the tag; and
    turned by it they are what pillow-heif's own Pillow plugin shows (libheif's irot applied)."""
    import pillow_heif
    from PIL import Image

    stored = smooth_image(48, 64, seed=tag)
    path = tmp_path / f"IMG_{tag}.HEIC"
    write_heic(path, stored, tag)
    assert image_header(path) == (64, 48, tag)
    pixels = read_frame(path)
    assert pixels.dtype == np.uint8 and pixels.shape == (48, 64, 3)
    error = np.abs(pixels.astype(int) - stored)
    write_jpeg(tmp_path / "same.jpg", stored)  # the tolerance: what a JPEG at quality 95 keeps
    jpeg = np.abs(read_frame(tmp_path / "same.jpg").astype(int) - stored)  # 1.8-2.1 mean, 27-32 at p99 here
    assert error.mean() < 3 * jpeg.mean() and np.percentile(error, 99) < np.percentile(jpeg, 99) + 5, (
        error.mean(),
        jpeg.mean(),
    )  # the HEIC: 3.3-4.1, 20; a wrong turn or mirror: 60+
    assert np.abs(pixels[:16, :16].astype(int) - (230, 26, 26)).mean() < 12  # the red corner stayed put
    pillow_heif.register_heif_opener()
    shown = np.asarray(Image.open(path).convert("RGB"))
    assert np.array_equal(exif_orient(pixels, tag), shown)
    assert np.allclose(read_photo(path), pixels / 255, atol=1e-6)


def test_heic_matches_its_raw_frame_by_stem_case_aside(tiny_scene, tmp_path):
    """`IMG_1.DNG` beside `img_1.heic` is one view: the HEIC (the sensor's pixels, tagged 6 as the
    DNG is) needs no turn, and `--ldr-source jpeg` reads it as the JPEG it replaced."""
    scene = copy_scene(tiny_scene, tmp_path / "s")
    jpgs = sorted(scene.images_dir.glob("*.jpg"))
    for k, jpg in enumerate(jpgs):
        raw = scene.raw_dir / f"{jpg.stem}.dng"
        raw.rename(scene.raw_dir / f"{jpg.stem.upper()}.DNG")
        pixels = read_frame(jpg)
        jpg.unlink()
        if k == 0:
            set_dng_orientation(scene.raw_dir / f"{jpg.stem.upper()}.DNG", 6)
            write_heic(scene.images_dir / f"{jpg.stem}.heic", pixels, 6)
        else:
            write_heic(scene.images_dir / f"{jpg.stem}.HEIF", pixels)
        assert np.abs(camera_jpeg(scene, jpg.stem, 64, 48) - pixels / 255).mean() < 0.01
    files = scene.image_files()
    assert [f.name for f in files] == ["view_000.heic"] + [f"{j.stem}.HEIF" for j in jpgs[1:]]
    turns = stage.image_turns(scene, files)
    assert turns["view_000.heic"] == {"turn": 1, "tag": 6, "raw_tag": 6}
    assert all(t["raw_tag"] == 1 for n, t in turns.items() if n != "view_000.heic")
    assert stage.unmatched_warning(scene, files) is None


def test_heic_images_give_the_poses_of_their_jpegs(photos_scene, tmp_path):
    """A phone's RAW+HEIC capture: most JPEGs replaced by HEICs of the same pixels, some stored
    as the sensor's with tag 6 beside a DNG tagged 6, one turned upright without a tag (so turned
    back by 8). COLMAP gets every HEIC as a JPEG in poses/images/, the JPEGs linked there, and
    registers every view with the poses of the all-JPEG scene (two COLMAP runs on re-encoded
    JPEGs differ by ~2 %: tolerances as in test_poses' orientation test)."""
    plain = copy_scene(photos_scene, tmp_path / "plain")
    heic = copy_scene(photos_scene, tmp_path / "heic")
    expected_turns, expected_converted = {}, {}
    for k, jpg in enumerate(sorted(heic.images_dir.glob("*.jpg"))):
        if k in (4, 7):
            continue  # kept as JPEG
        stored = read_frame(jpg)
        jpg.unlink()
        name = f"{jpg.stem}.HEIC"
        expected_converted[name] = f"{jpg.stem}.jpg"
        if k % 3 == 1:  # upright pixels, no tag: turned back by 8
            set_dng_orientation(heic.raw_dir / f"{jpg.stem}.dng", 6)
            write_heic(heic.images_dir / name, exif_orient(stored, 6))
            expected_turns[name] = 8
        elif k % 3 == 2:  # the sensor's pixels with tag 6: as they are
            set_dng_orientation(heic.raw_dir / f"{jpg.stem}.dng", 6)
            write_heic(heic.images_dir / name, stored, 6)
        else:
            write_heic(heic.images_dir / name, stored)
    pinhole = stage.PosesOptions(camera_model="SIMPLE_PINHOLE")
    a = stage.run(plain, pinhole, progress=False)
    b = stage.run(heic, pinhole, progress=False)
    assert b["decisions"]["converted"]["value"] == expected_converted, b["decisions"]["converted"]
    assert "8 of 10 image(s) are HEIC/HEIF" in b["decisions"]["converted"]["why"]
    assert a["decisions"]["converted"]["value"] == {}
    assert b["decisions"]["orientation"]["value"] == expected_turns
    assert a["figures"]["registered"] == b["figures"]["registered"] == 10
    ca, cb = (stage.PosesOutput.cameras(s) for s in (plain, heic))
    assert (cb.width, cb.height) == (160, 120)
    assert abs(cb.fx / ca.fx - 1) < 0.04, (ca.fx, cb.fx)
    e = g.pose_errors(cb.select(ca.names).c2w, ca.c2w)
    assert e["rotation_error_deg"].max() < 1.0, e["rotation_error_deg"]
    assert e["position_error"].max() < 0.04 * e["spread"]
    views = json.loads(heic.artifact("poses", "cameras").read_text())["views"]
    assert [v["file"] for v in views] == [f"poses/images/view_{k:03d}.jpg" for k in range(10)]
    out = heic.stage_dir("poses") / "images"
    assert sorted(p.name for p in out.iterdir()) == [f"view_{k:03d}.jpg" for k in range(10)]
    assert (out / "view_004.jpg").stat().st_ino == (heic.images_dir / "view_004.jpg").stat().st_ino  # linked
    assert image_header(out / "view_001.jpg") == (160, 120, 1)
    turned_back = read_frame(out / "view_001.jpg").astype(int)
    assert np.abs(turned_back - read_frame(plain.images_dir / "view_001.jpg")).mean() < 3


def test_a_corrupt_heic_is_one_line(photos_scene, tmp_path):
    scene = copy_scene(photos_scene, tmp_path / "s")
    good = scene.images_dir / "view_003.HEIC"
    write_heic(good, read_frame(scene.images_dir / "view_003.jpg"))
    (scene.images_dir / "view_003.jpg").unlink()
    bad = scene.images_dir / "view_005.heic"
    (scene.images_dir / "view_005.jpg").unlink()
    for content in (b"\x00\x00\x00\x18ftypheic not really a heic", good.read_bytes()[: good.stat().st_size // 2]):
        bad.write_bytes(content)
        r = run_cli("poses", scene.root)
        assert_one_line_error(r, "view_005.heic: unreadable HEIC/HEIF image", "copy it from the phone again")
        assert_nothing_written(scene.root)


def test_synth_unprocesses_heic_photos_as_shown(tmp_path):
    """`synth --from-photos` on a phone's HEIC photos, one tagged Orientation 6: each view is
    the photo as shown (turned by its tag), its ground truth that photo unprocessed (eq. 21's
    inverse, then sRGB → camera RGB at the preset's brightness), computed here from pillow-heif's
    own Pillow plugin, which applies the turn itself."""
    import pillow_heif
    from PIL import Image

    from rawtool.io.images import read_exr
    from rawtool.orientation import inverse
    from rawtool.raw.colour import neutral_for_d65, rgb_to_raw_matrix
    from rawtool.scene import Scene
    from rawtool.stages import synth

    folder = tmp_path / "photos"
    folder.mkdir()
    for i, tag in enumerate((1, 6, 1)):
        write_heic(folder / f"IMG_{i}.HEIC", exif_orient(smooth_image(48, 64, seed=i), inverse(tag)), tag)
    scene = Scene(tmp_path / "s")
    synth.run(scene, synth.SynthOptions(from_photos=folder, noise=False), progress=False)
    m = scene.read_manifest("synth")
    assert [p["orientation"] for p in m["decisions"]["source_photos"]["value"]["photos"]] == [1, 6, 1]
    assert m["decisions"]["images"]["value"] == {"copied": 0, "re_encoded": 3}  # HEIC → images/NAME.jpg
    to_raw = rgb_to_raw_matrix(synth.COLOR_MATRIX_D65, neutral_for_d65(synth.COLOR_MATRIX_D65))
    pillow_heif.register_heif_opener()
    for view in json.loads(scene.artifact("synth", "cameras").read_text())["views"]:
        shown = np.asarray(Image.open(folder / view["photo"]).convert("RGB")) / 255.0
        linear = np.where(shown <= 0.04045, shown / 12.92, ((shown + 0.055) / 1.055) ** 2.4)
        gt, _ = read_exr(scene.artifact("synth", "linear", view=view["name"]))
        np.testing.assert_allclose(gt, linear @ to_raw.T * view["exposure_scale"], atol=2e-6)
        assert image_header(scene.images_dir / f"{view['name']}.jpg")[:2] == (64, 48)
