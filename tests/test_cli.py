"""The command line as users run it: exit codes, one-line errors, nothing half written."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import tifffile
from conftest import assert_one_line_error, shared_data
from conftest import run_cli as run

from rawtool.io.images import read_image


def assert_nothing_written(scene):
    assert not (scene / "ingest").exists()
    assert not [p for p in scene.iterdir() if p.name.startswith(".")]


def test_every_command_has_help():
    for cmd in ([], ["synth"], ["ingest"], ["tonemap"], ["status"]):
        r = run(*cmd, "--help")
        assert r.exit_code == 0 and "Usage" in r.output


def test_pipeline_and_status_json(tmp_path):
    s = tmp_path / "demo"
    assert run("synth", s, "--views", 3, "--width", 48, "--height", 32, "-q").exit_code == 0
    assert "ingest   missing  run `rawtool ingest" in run("status", s).output
    r = run("tonemap", s)
    assert_one_line_error(r, "run `rawtool ingest")
    assert run("ingest", s, "-q").exit_code == 0
    assert run("tonemap", s, "-q", "--frames", "view_001", "--linear-out", "yes").exit_code == 0
    assert (s / "tonemap" / "view_001.png").is_file() and (s / "tonemap" / "view_001.exr").is_file()
    st = json.loads(run("status", s, "--json").output)
    assert [st["stages"][k]["state"] for k in ("synth", "ingest", "tonemap")] == ["done"] * 3
    assert st["stages"]["ingest"]["manifest"]["figures"]["frames"] == 3
    kernels = st["stages"]["tonemap"]["manifest"]["decisions"]["kernels"]["value"]
    cc = os.environ.get("CC") or "cc"
    assert kernels == ("C kernels" if shutil.which(cc) else f"torch (no C compiler {cc!r} on PATH (set CC))")
    (s / "raw" / "view_000.dng").write_bytes((s / "raw" / "view_002.dng").read_bytes())
    st = json.loads(run("status", s, "--json").output)
    assert st["stages"]["ingest"]["state"] == "stale" and st["stages"]["tonemap"]["state"] == "stale"
    assert "changed" in run("status", s).output


def test_tonemap_single_file_without_scene(tmp_path, tiny_scene):
    dng = tiny_scene.raw_dir / "view_000.dng"
    out, exr = tmp_path / "x.png", tmp_path / "x.exr"
    r = run("tonemap", dng, "-o", out, "--percentile", 99, "--linear-out", exr, "--bits", 16)
    assert r.exit_code == 0, r.output
    img = read_image(out)
    assert img.shape == (48, 64, 3) and 0.2 < img.mean() < 0.9
    # The EXR re-tonemaps to the same picture.
    r = run("tonemap", exr, "-o", tmp_path / "y.png", "--percentile", 99, "--bits", 16)
    assert r.exit_code == 0
    np.testing.assert_allclose(read_image(tmp_path / "y.png"), img, atol=1 / 65535)
    for curve in ("reinhard", "log"):
        assert run("tonemap", exr, "-o", tmp_path / f"{curve}.png", "--curve", curve).exit_code == 0


def test_tonemap_ground_truth_exr_uses_its_colour_matrix(tmp_path, tiny_scene):
    gt = tiny_scene.artifact("synth", "linear", view="view_000")
    r = run("tonemap", gt, "-o", tmp_path / "gt.png")
    assert r.exit_code == 0 and "camera-RGB" in r.output
    preview = read_image(tiny_scene.artifact("synth", "preview", view="view_000"))
    np.testing.assert_allclose(read_image(tmp_path / "gt.png"), preview, atol=1.5 / 255)


@pytest.mark.parametrize("problem", ["empty", "missing", "not_dng", "truncated", "no_matrix", "white_le_black"])
def test_bad_input_exits_2_with_one_line(tmp_path, tiny_scene, problem):
    s = tmp_path / "bad"
    raw = s / "raw"
    raw.mkdir(parents=True)
    good = tiny_scene.raw_dir / "view_000.dng"
    if problem == "missing":
        shutil.rmtree(raw)
    elif problem == "not_dng":
        (raw / "a.dng").write_text("hello, I am not a DNG\n")
    elif problem == "truncated":
        (raw / "a.dng").write_bytes(good.read_bytes()[:3000])
    elif problem in ("no_matrix", "white_le_black"):
        white = 500 if problem == "white_le_black" else 4095
        tags = [
            (50706, 1, 4, bytes([1, 4, 0, 0]), True),
            (33421, 3, 2, (2, 2), True),
            (33422, 1, 4, bytes([0, 1, 1, 2]), True),
            (50714, 3, 1, (528,), True),
            (50717, 3, 1, (white,), True),
            (50728, 5, 3, (1, 2, 1, 1, 1, 2), True),
            (33434, 5, 1, (1, 100), True),
        ]
        if problem == "white_le_black":
            tags.append((50722, 10, 9, (1, 1, 0, 1, 0, 1, 0, 1, 1, 1, 0, 1, 0, 1, 0, 1, 1, 1), True))
            tags.append((50779, 3, 1, (21,), True))
        tifffile.imwrite(raw / "a.dng", np.full((8, 8), 1000, np.uint16), photometric=32803, extratags=tags)
    r = run("ingest", s)
    needle = {
        "empty": "no raw files",
        "missing": "missing",
        "not_dng": "a.dng",
        "truncated": "a.dng",
        "no_matrix": "ColorMatrix",
        "white_le_black": "WhiteLevel",
    }[problem]
    assert_one_line_error(r, needle)
    assert_nothing_written(s)


def test_console_script_exit_code_and_stderr(tmp_path):
    """The installed entry point, as shell pipelines call it."""
    exe = shutil.which("rawtool") or str(__import__("pathlib").Path(sys.executable).with_name("rawtool"))
    p = subprocess.run([exe, "ingest", str(tmp_path / "nowhere")], capture_output=True, text=True)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "raw" in p.stderr


def test_real_canon_550d_tonemaps_to_a_sensible_image(tmp_path):
    dng = shared_data("real-raw", "canon550d_colorchart.dng")
    out = tmp_path / "canon.png"
    r = run("tonemap", dng, "-o", out)
    assert r.exit_code == 0, r.output
    img = read_image(out)
    assert img.shape == (1156, 1734, 3)
    # A colour chart: well exposed, not clipped wholesale, and with real colour in it.
    assert 0.15 < img.mean() < 0.85 and (img >= 0.999).mean() < 0.1
    chroma = img.max(-1) - img.min(-1)
    assert np.percentile(chroma, 95) > 0.15


@pytest.mark.parametrize(
    "name,needle",
    [
        ("canon350d_metadata_only.dng", "all pixels are 0"),
        ("iphone12pro_metadata_only.dng", "pixel data"),
        ("gopro_hero6_vc5.gpr", "compression 9"),
        ("leica_m10_truncated.dng", "leica_m10_truncated.dng"),
    ],
)
def test_real_files_that_cannot_be_tonemapped_say_why(tmp_path, name, needle):
    src = shared_data("real-raw", name)
    out = tmp_path / "x.png"
    r = run("tonemap", src, "-o", out)
    assert_one_line_error(r, needle)
    assert not out.exists() and not list(tmp_path.iterdir())


def test_real_canon_550d_ingests_with_an_explicit_exposure_time(tmp_path):
    src = shared_data("real-raw", "canon550d_colorchart.dng")
    scene = tmp_path / "canon"
    (scene / "raw").mkdir(parents=True)
    shutil.copy(src, scene / "raw" / "chart.dng")
    assert_one_line_error(run("ingest", scene), "no ExposureTime", "--exposure-time")
    assert_nothing_written(scene)
    r = run("ingest", scene, "--exposure-time", "0.01", "-q")
    assert r.exit_code == 0, r.output
    m = json.loads((scene / "ingest" / "manifest.json").read_text())
    assert m["figures"]["width"] == 1734 and m["figures"]["height"] == 1156 and m["figures"]["cfa"] == "RGGB"
    assert m["decisions"]["color_matrix"]["value"] == ["ColorMatrix1 (no CalibrationIlluminant; assumed D65)"]
    assert any("ColorMatrix1" in w for w in m["warnings"])
    bayer = np.load(scene / "ingest" / "bayer.npy", mmap_mode="r")
    assert bayer.min() < 0.01 and 0.01 < float(np.median(bayer)) < 0.9  # black 2056, white 15000


def test_real_canon_s40_crw_files_ingest_and_tonemap_through_libraw(tmp_path):
    """Three real Canon PowerShot S40 CRW raws (not DNG): LibRaw's pixels, levels (black 32,
    white 1023), camera white balance and D65 colour matrix, its shutter times (1/4, 1/8 s) and
    an exiftool sidecar's ISO where one is given; the manifest says where each value came from,
    the normalised data match eq. 22 on LibRaw's own pixels, and the scene tonemaps to images
    that are LibRaw's own linear rendering of the shot (same white balance, matrix, bilinear
    demosaic) up to one exposure factor."""
    import rawpy

    src = shared_data("real-raw", "canon_s40_box")
    scene = tmp_path / "box"
    (scene / "raw").mkdir(parents=True)
    for f in sorted(src.glob("*.CRW")):
        shutil.copy(f, scene / "raw" / f.name)
    (scene / "raw" / "CRW_0118.json").write_text(json.dumps([{"SourceFile": "CRW_0118.CRW", "ISO": 100}]))
    r = run("ingest", scene, "-q", "--json")
    assert r.exit_code == 0, r.output
    m = json.loads(r.stdout)
    assert (m["figures"]["frames"], m["figures"]["width"], m["figures"]["height"]) == (3, 2312, 1720)
    assert m["figures"]["cfa"] == "RGGB" and m["output"]["exposure_scaling"]
    sources = m["decisions"]["metadata_sources"]["value"]
    assert "exposure_time: LibRaw other.shutter_speed" in sources and "pixels: LibRaw" in sources
    assert any(s.startswith("iso: exiftool sidecar") for s in sources)
    frames = json.loads((scene / "ingest" / "frames.json").read_text())["frames"]
    assert [f["exposure_time"] for f in frames] == [0.25, 0.125, frames[2]["exposure_time"]]
    meta = frames[1]["metadata"]
    assert meta["iso"] == 100 and meta["sources"]["iso"].startswith("exiftool sidecar")
    with rawpy.imread(str(scene / "raw" / "CRW_0117.CRW")) as raw:
        dn = raw.raw_image_visible.astype(np.float64)
        wb = np.asarray(raw.camera_whitebalance)
        xyz = np.asarray(raw.rgb_xyz_matrix)[:3]
    first = frames[0]["metadata"]
    assert first["black_level"] == [[32, 32], [32, 32]] and first["white_level"] == 1023
    from rawtool.io.dng import read_layout

    assert read_layout(scene / "raw" / "CRW_0117.CRW") == (2312, 1720, 1)  # the header alone, for `poses`
    np.testing.assert_allclose(first["as_shot_neutral"], wb[1] / wb[:3], rtol=1e-9)
    np.testing.assert_allclose(first["color_matrix"], xyz, atol=1e-6)
    bayer = np.load(scene / "ingest" / "bayer.npy", mmap_mode="r")
    np.testing.assert_allclose(bayer[0], (dn - 32) / (1023 - 32), atol=1e-6)
    t = run("tonemap", scene, "-q")
    assert t.exit_code == 0, t.output
    ours = read_image(scene / "tonemap" / "CRW_0117.png")
    assert ours.shape == (1720, 2312, 3) and 0.1 < ours.mean() < 0.9
    with rawpy.imread(str(scene / "raw" / "CRW_0117.CRW")) as raw:  # LibRaw: same balance, linear demosaic
        theirs = raw.postprocess(
            use_camera_wb=True,
            no_auto_bright=True,
            gamma=(1, 1),
            output_bps=16,
            demosaic_algorithm=rawpy.DemosaicAlgorithm.LINEAR,
        ).astype(np.float64)
    from rawtool.synth.unprocess import srgb_decode

    o, t = (img[200:-200, 200:-200].reshape(-1, 3) for img in (srgb_decode(ours).astype(np.float64), theirs))
    keep = o.max(1) < 0.99  # unclipped in ours
    gains = [(o[keep, k] @ t[keep, k]) / (t[keep, k] @ t[keep, k]) for k in range(3)]
    assert max(gains) / min(gains) < 1.005, gains  # one exposure apart: the same balance and matrix
    assert min(np.corrcoef(o[keep, k], t[keep, k])[0, 1] for k in range(3)) > 0.999
