"""Tests for rawtool.io.dng: DNG round trips, exiftool sidecars, error cases and real raw files.

Fixtures are DNGs written by `write_dng` (LibRaw, through rawpy, is the independent reader) and
the real files in ../shared/data/real-raw, whose tests skip when that folder is absent.
"""

import json
import os
import re
import struct
from pathlib import Path

import numpy as np
import pytest
import rawpy
import tifffile

from rawtool.errors import RawtoolError
from rawtool.io.dng import read_metadata, read_pixels, write_dng
from rawtool.raw.cfa import CFA_PATTERNS, parse_cfa

REAL_RAW = Path(__file__).resolve().parents[2] / "shared" / "data" / "real-raw"

BLACK = ((512, 514), (516, 518))
MATRIX1 = ((0.6461, -0.1164, -0.0857), (-0.3825, 1.1597, 0.2534), (-0.0416, 0.154, 0.6039))
MATRIX2 = ((0.6018, -0.0617, -0.0965), (-0.8645, 1.5881, 0.2975), (-0.153, 0.1719, 0.7642))
TAGS = dict(
    cfa_pattern="RGGB",
    black_level=BLACK,
    white_level=16383,
    as_shot_neutral=(0.5, 1.0, 0.625),
    color_matrix1=MATRIX1,
    color_matrix2=MATRIX2,
    exposure_time=0.01,
    iso=800,
    noise_profile=(1.5e-5, 2.25e-7),
    baseline_exposure=0.5,
)
NO_TAGS = dict(
    black_level=None,
    white_level=None,
    as_shot_neutral=None,
    color_matrix1=None,
    color_matrix2=None,
    calibration_illuminants=(None, None),
    exposure_time=None,
    iso=None,
    noise_profile=None,
    baseline_exposure=None,
    make="other",
    model="camera",
)

SIDECAR = {  # what exiftool prints for a file written with TAGS and cfa_pattern="GRBG"
    "SourceFile": "a.dng",
    "Make": "rawtool",
    "Model": "synthetic",
    "UniqueCameraModel": "rawtool synthetic",
    "ImageWidth": 8,
    "ImageHeight": 8,
    "CFARepeatPatternDim": "2 2",
    "CFAPattern2": "1 0 2 1",
    "BlackLevelRepeatDim": "2 2",
    "BlackLevel": "512 514 516 518",
    "WhiteLevel": 16383,
    "AsShotNeutral": "0.5 1 0.625",
    "ColorMatrix1": " ".join(map(str, np.ravel(MATRIX1))),
    "ColorMatrix2": " ".join(map(str, np.ravel(MATRIX2))),
    "BaselineExposure": 0.5,
    "NoiseProfile": "1.5e-05 2.25e-07",
    "ISO": 800,
}
SIDECAR_STYLES = {
    "exiftool -json": {
        "ExposureTime": "1/100",
        "CalibrationIlluminant1": "Standard Light A",
        "CalibrationIlluminant2": "D65",
        "Compression": "Uncompressed",
        "PhotometricInterpretation": "Color Filter Array",
    },
    "exiftool -json -n": {
        "ExposureTime": 0.01,
        "CalibrationIlluminant1": 17,
        "CalibrationIlluminant2": 21,
        "Compression": 1,
        "PhotometricInterpretation": 32803,
    },
}


def _mosaic(shape=(40, 60), seed=0):
    """Random uint16 values between the black and white levels of TAGS."""
    return np.random.default_rng(seed).integers(518, 16384, shape, dtype=np.uint16)


def _write(path, mosaic=None, **changes):
    """write_dng with TAGS updated by `changes`; returns the mosaic written."""
    mosaic = _mosaic() if mosaic is None else mosaic
    write_dng(path, mosaic, **(TAGS | changes))
    return mosaic


def _libraw_colours(indices):
    """rawpy's channel indices (3 = second green) as ours."""
    return np.where(indices == 3, 1, indices)


def _raises(path, match):
    """pytest.raises for a RawtoolError whose one-line message starts with `path`."""
    return pytest.raises(RawtoolError, match=rf"^{re.escape(str(path))}: [^\n]*{match}")


@pytest.mark.parametrize("name", list(CFA_PATTERNS))
def test_write_read_round_trip_is_exact(tmp_path, name):
    path = tmp_path / "a.dng"
    mosaic = _write(path, cfa_pattern=name)
    meta = read_metadata(path)
    assert (meta.width, meta.height, meta.linear, meta.compression) == (60, 40, False, 1)
    assert meta.cfa_pattern.tolist() == parse_cfa(name).tolist()
    assert meta.black_level.tolist() == [[512, 514], [516, 518]]
    assert meta.white_level == 16383
    assert meta.as_shot_neutral.tolist() == [0.5, 1.0, 0.625]
    assert meta.color_matrix.tolist() == [list(row) for row in MATRIX2]
    assert meta.color_matrix_source == "ColorMatrix2 (CalibrationIlluminant2=21, D65)"
    assert (meta.exposure_time, meta.iso, meta.baseline_exposure) == (0.01, 800, 0.5)
    assert meta.noise_profile == [1.5e-5, 2.25e-7]
    assert (meta.camera, meta.tag_source, meta.warnings) == ("rawtool synthetic", "tifffile", [])
    pixels = read_pixels(path, meta)
    assert pixels.dtype == np.uint16
    np.testing.assert_array_equal(pixels, mosaic)
    with rawpy.imread(str(path)) as raw:  # LibRaw agrees on the pattern and per-channel black
        assert _libraw_colours(raw.raw_pattern).tolist() == meta.cfa_pattern.tolist()
        black = np.array(raw.black_level_per_channel)[raw.raw_pattern]
    assert black.tolist() == meta.black_level.tolist()
    assert json.loads(json.dumps(meta.to_json())) == meta.to_json()


def test_scalar_black_level_and_arbitrary_rationals_round_trip(tmp_path):
    path = tmp_path / "a.dng"
    matrix = np.random.default_rng(1).normal(size=(3, 3))
    _write(path, black_level=600.25, color_matrix2=matrix, exposure_time=1 / 3, baseline_exposure=-0.3022167682647705)
    meta = read_metadata(path)
    assert meta.black_level.tolist() == [[600.25, 600.25], [600.25, 600.25]]
    np.testing.assert_allclose(meta.color_matrix, matrix, rtol=1e-12, atol=1e-15)
    assert meta.exposure_time == pytest.approx(1 / 3, rel=1e-15)
    assert meta.baseline_exposure == pytest.approx(-0.3022167682647705, rel=1e-15)


@pytest.mark.parametrize("area", [(1, 0, 40, 60), (0, 3, 39, 57), (3, 5, 37, 59), (2, 4, 40, 60)])
def test_active_area_crop_and_pattern_are_relative_to_the_visible_origin(tmp_path, area):
    path = tmp_path / "a.dng"
    top, left, bottom, right = area
    # Each pixel holds 4000 × its colour index; GRBG is anchored at the ActiveArea origin.
    rows, cols = np.indices((40, 60))
    colours = parse_cfa("GRBG")[(rows - top) % 2, (cols - left) % 2]
    mosaic = _write(path, _mosaic() % 1000 + (4000 * colours).astype(np.uint16), cfa_pattern="GRBG", active_area=area)
    meta = read_metadata(path)
    pixels = read_pixels(path, meta)
    first_row, first_col = top + top % 2, left + left % 2  # LibRaw starts CFA images on even
    assert (meta.height, meta.width) == (bottom - first_row, right - first_col)
    np.testing.assert_array_equal(pixels, mosaic[first_row:bottom, first_col:right])
    visible_rows, visible_cols = np.indices(pixels.shape)
    np.testing.assert_array_equal(pixels // 4000, meta.cfa_pattern[visible_rows % 2, visible_cols % 2])
    # DNG anchors the BlackLevel pattern at the ActiveArea origin, like CFAPattern.
    black = np.array(BLACK)[(first_row - top + np.arange(2)[:, None]) % 2, (first_col - left + np.arange(2)) % 2]
    assert meta.black_level.tolist() == black.tolist()
    with rawpy.imread(str(path)) as raw:
        assert _libraw_colours(raw.raw_pattern).tolist() == meta.cfa_pattern.tolist()
        np.testing.assert_array_equal(_libraw_colours(raw.raw_colors_visible), pixels // 4000)


def _write_with_tifffile(path, image, photometric, extratags):
    """A DNG of `image` written by tifffile directly (for layouts write_dng does not make), with
    Make, DNGVersion, a D65 identity ColorMatrix1 and AsShotNeutral (0.5, 1, 0.75)."""
    tifffile.imwrite(
        path,
        image,
        photometric=photometric,
        metadata=None,
        extratags=[
            (271, "s", 0, "rawtool", True),
            (50706, "B", 4, (1, 4, 0, 0), True),
            (50721, "2i", 9, (1, 1, 0, 1, 0, 1, 0, 1, 1, 1, 0, 1, 0, 1, 0, 1, 1, 1), True),
            (50778, "H", 1, 21, True),
            (50728, "2I", 3, (1, 2, 1, 1, 3, 4), True),
            *extratags,
        ],
    )


def test_linear_raw_reads_three_linearised_samples_inside_the_active_area(tmp_path):
    path = tmp_path / "linear.dng"
    image = _mosaic((30, 40, 3))
    table = np.arange(16384, dtype=np.uint16) // 2
    _write_with_tifffile(
        path,
        image,
        34892,
        [
            (50714, "H", 3, (64, 65, 66), True),
            (50717, "H", 3, (16383,) * 3, True),
            (50829, "I", 4, (1, 1, 29, 39), True),
            (50712, "H", table.size, table, True),
        ],
    )
    meta = read_metadata(path)
    assert meta.linear and meta.cfa_pattern is None
    assert (meta.height, meta.width) == (28, 38)
    assert meta.black_level.tolist() == [64, 65, 66]
    assert (meta.white_level, meta.as_shot_neutral.tolist()) == (16383, [0.5, 1, 0.75])
    assert meta.color_matrix.tolist() == np.eye(3).tolist()
    np.testing.assert_array_equal(read_pixels(path, meta), image[1:29, 1:39] // 2)


@pytest.mark.parametrize("style", [*SIDECAR_STYLES, "exiftool -json -n -G"])
def test_sidecar_gives_the_same_metadata_as_the_tags(tmp_path, style):
    tagged, bare = tmp_path / "tagged.dng", tmp_path / "bare.dng"
    mosaic = _write(tagged, cfa_pattern="GRBG")
    _write(bare, mosaic, cfa_pattern="GRBG", **NO_TAGS)  # same layout, no metadata tags
    record = SIDECAR | SIDECAR_STYLES[style.removesuffix(" -G")]
    if style.endswith("-G"):
        record = {f"EXIF:{key}": value for key, value in record.items()}
    sidecar = tmp_path / "bare.json"
    sidecar.write_text(json.dumps([record]))
    from_tags = read_metadata(tagged).to_json()
    from_sidecar = read_metadata(bare, sidecar).to_json()
    assert from_sidecar.pop("tag_source") == f"exiftool sidecar {sidecar}"
    assert from_sidecar.pop("path") == str(bare)
    del from_tags["tag_source"], from_tags["path"]
    assert from_sidecar == from_tags


@pytest.mark.parametrize(
    "text, match",
    [
        ("not json", "cannot read the exiftool sidecar"),
        ('{"WhiteLevel": 4095}', "not an exiftool -json sidecar"),
        ('[{"WhiteLevel": "lots", "AsShotNeutral": "1 1 1"}]', "tag WhiteLevel is 'lots'"),
    ],
)
def test_bad_sidecars_raise(tmp_path, text, match):
    path, sidecar = tmp_path / "a.dng", tmp_path / "a.json"
    _write(path)
    sidecar.write_text(text)
    with pytest.raises(RawtoolError, match=match):
        read_metadata(path, sidecar)


@pytest.mark.parametrize(
    "matrices, lights, chosen, source, warns",
    [
        ((MATRIX1, MATRIX2), (17, 21), MATRIX2, "ColorMatrix2 (CalibrationIlluminant2=21, D65)", False),
        ((MATRIX1, MATRIX2), (21, 21), MATRIX2, "ColorMatrix2 (CalibrationIlluminant2=21, D65)", False),
        ((MATRIX1, MATRIX2), (21, 17), MATRIX1, "ColorMatrix1 (CalibrationIlluminant1=21, D65)", False),
        ((MATRIX1, MATRIX2), (23, 17), MATRIX1, "ColorMatrix1 (CalibrationIlluminant1=23, D50; closest to D65)", False),
        (
            (MATRIX1, MATRIX2),
            (17, 24),
            MATRIX2,
            "ColorMatrix2 (CalibrationIlluminant2=24, ISO Studio Tungsten; closest to D65)",
            False,
        ),
        ((None, MATRIX2), (None, 21), MATRIX2, "ColorMatrix2 (CalibrationIlluminant2=21, D65)", False),
        ((MATRIX1, None), (None, None), MATRIX1, "ColorMatrix1 (no CalibrationIlluminant; assumed D65)", True),
        (
            (MATRIX1, None),
            (17, None),
            MATRIX1,
            "ColorMatrix1 (CalibrationIlluminant1=17, Standard Light A; the only matrix, used for D65)",
            True,
        ),
    ],
)
def test_colour_matrix_choice(tmp_path, matrices, lights, chosen, source, warns):
    path = tmp_path / "a.dng"
    _write(path, color_matrix1=matrices[0], color_matrix2=matrices[1], calibration_illuminants=lights)
    meta = read_metadata(path)
    assert meta.color_matrix.tolist() == [list(row) for row in chosen]
    assert meta.color_matrix_source == source
    assert any("colour matrix" in line for line in meta.warnings) == warns


@pytest.mark.parametrize(
    "changes, match",
    [
        (dict(as_shot_neutral=None), "missing AsShotNeutral tag"),
        (dict(color_matrix1=None, color_matrix2=None), "missing ColorMatrix1/ColorMatrix2 tag"),
        (dict(white_level=515), "WhiteLevel 515 is not above BlackLevel 518"),
        (dict(black_level=4095, white_level=4095), "WhiteLevel 4095 is not above BlackLevel 4095"),
        (dict(cfa_pattern=np.tile([[0, 1], [1, 2]], (3, 3))), "unsupported CFA: a 6×6 pattern"),
        (dict(cfa_pattern=((0, 1), (2, 1))), "unsupported CFA pattern"),
    ],
)
def test_bad_tags_raise_naming_the_problem(tmp_path, changes, match):
    path = tmp_path / "a.dng"
    _write(path, **changes)
    with _raises(path, match):
        read_metadata(path)


def test_missing_levels_and_exposure_default_with_warnings(tmp_path):
    path = tmp_path / "a.dng"
    _write(path, black_level=None, white_level=None, exposure_time=None, iso=None)
    meta = read_metadata(path)
    assert meta.black_level.tolist() == [[0, 0], [0, 0]]
    assert meta.white_level == 65535
    assert (meta.exposure_time, meta.iso) == (None, None)
    assert [line.split(": ")[1].split()[:2] for line in meta.warnings] == [
        ["no", "BlackLevel"],
        ["no", "WhiteLevel"],
        ["no", "exposure"],
        ["no", "ISO"],
    ]
    eight_bit = tmp_path / "eight_bit.dng"  # the WhiteLevel default follows BitsPerSample
    _write_with_tifffile(
        eight_bit,
        np.ones((30, 40), np.uint8),
        32803,
        [(33421, "H", 2, (2, 2), True), (33422, "B", 4, (0, 1, 1, 2), True)],
    )
    assert read_metadata(eight_bit).white_level == 255


def test_unreadable_files_raise(tmp_path):
    text, empty, rgb = tmp_path / "notes.dng", tmp_path / "empty.dng", tmp_path / "rgb.tif"
    text.write_text("not a raw file\n")
    empty.write_bytes(b"")
    tifffile.imwrite(rgb, np.zeros((8, 8, 3), np.uint8), photometric="rgb")
    for path, match in [
        (text, "not a TIFF/DNG file"),
        (empty, "not a TIFF/DNG file"),
        (tmp_path / "absent.dng", "no such file"),
        (rgb, "no full-resolution CFA or LinearRaw image"),
    ]:
        with _raises(path, match):
            read_metadata(path)


def test_all_zero_and_truncated_pixels_raise(tmp_path):
    zero, cut = tmp_path / "zero.dng", tmp_path / "cut.dng"
    _write(zero, np.zeros((40, 60), np.uint16))
    with _raises(zero, "all pixels are 0: pixel data missing or stripped"):
        read_pixels(zero, read_metadata(zero))
    _write(cut)
    cut.write_bytes(cut.read_bytes()[:-1000])
    with _raises(cut, "file is truncated"):
        read_pixels(cut, read_metadata(cut))


def test_damaged_files_raise_only_rawtool_errors(tmp_path):
    source, path = tmp_path / "a.dng", tmp_path / "damaged.dng"
    _write(source)
    data = source.read_bytes()
    rng = np.random.default_rng(2)
    damaged = [data[:size] for size in range(0, 600, 25)]
    damaged += [
        bytes(
            np.where(
                rng.random(len(data)) < 0.01, rng.integers(0, 256, len(data)), np.frombuffer(data, np.uint8)
            ).astype(np.uint8)
        )
        for _ in range(5)
    ]
    for content in damaged:
        path.write_bytes(content)
        try:
            read_pixels(path, read_metadata(path))
        except RawtoolError as error:
            assert "\n" not in str(error) and str(error).startswith(str(path))


def test_write_is_atomic(tmp_path):
    path = tmp_path / "a.dng"
    _write(path)
    before = path.read_bytes()
    with pytest.raises(struct.error):  # a negative RATIONAL cannot be written
        _write(path, as_shot_neutral=(-1.0, 1.0, 1.0))
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["a.dng"]


def _real(name):
    """The path of a real raw file, skipping the test when ../shared/data is absent."""
    path = REAL_RAW / name
    if not path.exists():
        pytest.skip(f"{path} absent (a user's clone has no ../shared)")
    return path


def test_canon550d_active_area_levels_and_matrix_fallback():
    path = _real("canon550d_colorchart.dng")
    meta = read_metadata(path)
    assert (meta.width, meta.height, meta.linear) == (1734, 1156, False)
    assert meta.cfa_pattern.tolist() == parse_cfa("RGGB").tolist()
    assert meta.black_level.tolist() == [[2056, 2056], [2056, 2056]]
    assert meta.white_level == 15000
    assert meta.as_shot_neutral.tolist() == [1.0, 2.477, 1.462]
    assert meta.color_matrix_source == "ColorMatrix1 (no CalibrationIlluminant; assumed D65)"
    assert meta.color_matrix[0, 0] == 0.6461
    assert (meta.exposure_time, meta.iso) == (None, None)
    assert any("no exposure time" in line for line in meta.warnings)
    assert meta.camera == "Canon EOS Kiss X4"
    pixels = read_pixels(path, meta)
    assert pixels.shape == (1156, 1734) and pixels.any()
    assert 2056 < pixels.mean() and pixels.max() <= 15000


def test_canon350d_exif_sub_ifd_and_d65_matrix_then_all_zero_pixels():
    path = _real("canon350d_metadata_only.dng")
    meta = read_metadata(path)
    assert (meta.exposure_time, meta.iso) == (1 / 15, 400)
    assert meta.color_matrix_source == "ColorMatrix2 (CalibrationIlluminant2=21, D65)"
    assert meta.color_matrix[0].tolist() == [0.6018, -0.0617, -0.0965]
    assert (meta.width, meta.height, meta.compression) == (3474, 2314, 7)  # the raw sub-IFD's
    assert (meta.white_level, meta.baseline_exposure) == (4095, 0.25)
    assert meta.as_shot_neutral.tolist() == [0.592408, 1.0, 0.501692]
    with _raises(path, "all pixels are 0: pixel data missing or stripped"):
        read_pixels(path, meta)


def test_iphone12pro_linear_raw_then_missing_pixel_data():
    path = _real("iphone12pro_metadata_only.dng")
    meta = read_metadata(path)
    assert meta.linear and meta.cfa_pattern is None
    assert (meta.width, meta.height) == (4032, 3024)
    assert (meta.exposure_time, meta.iso) == (1 / 5556, 32)
    assert meta.black_level.tolist() == [0, 0, 0] and meta.white_level == 65535
    assert meta.color_matrix_source == "ColorMatrix2 (CalibrationIlluminant2=21, D65)"
    assert meta.noise_profile == [3e-05, 3e-08]
    with _raises(path, "missing pixel data"):
        read_pixels(path, meta)


def test_gopro_vc5_tags_then_unsupported_compression():
    path = _real("gopro_hero6_vc5.gpr")
    meta = read_metadata(path)
    assert (meta.exposure_time, meta.iso, meta.compression) == (1 / 455, 100, 9)
    assert meta.noise_profile == pytest.approx([1.562010002e-4, 4.880019944e-8])
    assert (meta.white_level, meta.black_level.tolist()) == (16383, [[0, 0], [0, 0]])
    assert meta.color_matrix_source == ("ColorMatrix2 (CalibrationIlluminant2=23, D50; closest to D65)")
    with _raises(path, r"unsupported compression 9 \(GoPro VC-5\)"):
        read_pixels(path, meta)


def test_leica_truncated_file_raises_one_clear_error():
    path = _real("leica_m10_truncated.dng")
    with _raises(path, "file is truncated"):
        read_pixels(path, read_metadata(path))


@pytest.mark.parametrize("sidecar_value", [6, "Rotate 90 CW", None])
def test_orientation_from_the_tag_or_an_exiftool_sidecar(tmp_path, sidecar_value):
    """The DNG Orientation tag (IFD0) as a code 1-8, or exiftool's value for it (its name without
    -n, the code with -n); a value that is neither is a warning and 1."""
    from rawtool.io.dng import read_layout

    path = tmp_path / "a.dng"
    _write(path, orientation=8)
    assert read_metadata(path).orientation == 8 and read_layout(path) == (60, 40, 8)
    if sidecar_value is None:
        _write(path, orientation=None)
        assert read_metadata(path).orientation == 1
        return
    sidecar = tmp_path / "a.json"
    sidecar.write_text(json.dumps([SIDECAR | SIDECAR_STYLES["exiftool -json"] | {"Orientation": sidecar_value}]))
    assert read_metadata(path, sidecar).orientation == 6 and read_layout(path, sidecar)[2] == 6
    sidecar.write_text(json.dumps([SIDECAR | SIDECAR_STYLES["exiftool -json"] | {"Orientation": "Sideways"}]))
    meta = read_metadata(path, sidecar)
    assert meta.orientation == 1 and any("Orientation 'Sideways'" in w for w in meta.warnings)


def test_a_sidecar_with_shutter_speed_alone_gives_the_exposure_time(tmp_path):
    """The official code reads only exiftool's ShutterSpeed ("1/30"): a sidecar that has it and
    no ExposureTime still gives the exposure time."""
    path = tmp_path / "a.dng"
    _write(path)
    record = SIDECAR | SIDECAR_STYLES["exiftool -json"]
    record = {k: v for k, v in record.items() if k != "ExposureTime"} | {"ShutterSpeed": "1/30"}
    (tmp_path / "a.json").write_text(json.dumps([record]))
    assert read_metadata(path, tmp_path / "a.json").exposure_time == pytest.approx(1 / 30)
