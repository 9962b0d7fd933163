"""Colour transforms (eqs. 19-20, 23-24) against LibRaw's and against their definitions."""

import numpy as np
import pytest
import rawpy

from rawtool.io.dng import write_dng
from rawtool.raw.cfa import parse_cfa
from rawtool.raw.colour import (
    RGB_TO_XYZ,
    camera_to_rgb_matrix,
    neutral_for_d65,
    raw_to_rgb_matrix,
    rgb_to_raw_matrix,
    rownorm,
)
from rawtool.stages.synth import COLOR_MATRIX_A, COLOR_MATRIX_D65

# The two Canon 350D matrices and an arbitrary third XYZ→camera matrix.
MATRICES = [
    COLOR_MATRIX_D65,
    COLOR_MATRIX_A,
    np.array([[0.7034, -0.0804, -0.1014], [-0.4420, 1.2564, 0.2058], [-0.0851, 0.1994, 0.5758]]),
]


@pytest.mark.parametrize("cm", MATRICES)
def test_c_all_matches_libraw(tmp_path, cm):
    """LibRaw's `color_matrix` (cam → sRGB from the D65 ColorMatrix) equals our C_all."""
    p = tmp_path / "c.dng"
    neutral = neutral_for_d65(cm)
    write_dng(
        p,
        np.full((64, 64), 1000, np.uint16),
        cfa_pattern=parse_cfa("RGGB"),
        black_level=528,
        white_level=4095,
        as_shot_neutral=neutral,
        color_matrix1=COLOR_MATRIX_A,
        color_matrix2=cm,
        calibration_illuminants=(17, 21),
        exposure_time=0.01,
        iso=100,
    )
    with rawpy.imread(str(p)) as raw:
        libraw = np.asarray(raw.color_matrix)[:, :3]
        wb = np.asarray(raw.camera_whitebalance)[:3]
    # LibRaw uses 6-digit RGB→XYZ constants; ours are eq. 19's 7 digits.
    np.testing.assert_allclose(camera_to_rgb_matrix(cm), libraw, atol=2e-4)
    np.testing.assert_allclose(wb / wb[1], 1 / neutral, rtol=1e-5)


def test_rownorm_rows_sum_to_one_and_white_maps_to_white():
    for cm in MATRICES:
        assert np.allclose(rownorm(cm @ RGB_TO_XYZ).sum(1), 1)
        n = neutral_for_d65(cm)
        # A D65 grey seen by the camera is `neutral`; through white balance and C_all it is white.
        assert np.allclose(raw_to_rgb_matrix(cm, n) @ n, 1)
        assert np.allclose(rgb_to_raw_matrix(cm, n) @ raw_to_rgb_matrix(cm, n), np.eye(3))


def test_neutral_is_the_camera_response_to_d65():
    xyz_d65 = RGB_TO_XYZ @ np.ones(3)
    assert np.allclose(xyz_d65 / xyz_d65[1], [0.95047, 1.0, 1.08883], atol=1e-4)
    for cm in MATRICES:
        n = neutral_for_d65(cm)
        assert n[1] == 1 and np.allclose(np.cross(n, cm @ xyz_d65), 0, atol=1e-12)
