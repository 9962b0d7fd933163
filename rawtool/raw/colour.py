"""Colour transforms of the supplement's pipeline (§4.3, eqs. 19-20, 23-24).

Conventions: matrices are 3×3 float64 numpy arrays acting on column vectors
(`rgb = M @ camera_rgb`); `color_matrix` is a DNG ColorMatrix (XYZ → camera RGB, D65);
`neutral` is the DNG AsShotNeutral (camera RGB of a neutral grey, green ≈ 1).
"""

import numpy as np

# Eq. 19: linear sRGB → XYZ (D65), the 7-digit values of the supplement.
RGB_TO_XYZ = np.array(
    [
        [0.4124564, 0.3575761, 0.1804375],
        [0.2126729, 0.7151522, 0.0721750],
        [0.0193339, 0.1191920, 0.9503041],
    ]
)


def rownorm(m: np.ndarray) -> np.ndarray:
    """Scale each row of `m` to sum to 1."""
    m = np.asarray(m, dtype=np.float64)
    return m / m.sum(axis=1, keepdims=True)


def rgb_to_camera_matrix(color_matrix) -> np.ndarray:
    """White-balanced camera RGB from linear sRGB: `rownorm(ColorMatrix @ RGB_TO_XYZ)`.

    The working convention (LibRaw's and the official code's): rownorm is applied to
    XYZ→camera composed after RGB→XYZ, *before* the inverse, so that sRGB white maps to
    camera (1, 1, 1) after white balance. Eq. 20 as printed puts rownorm after the inverse;
    we follow the working convention, which is what LibRaw's `color_matrix` computes.
    """
    return rownorm(np.asarray(color_matrix, dtype=np.float64) @ RGB_TO_XYZ)


def camera_to_rgb_matrix(color_matrix) -> np.ndarray:
    """`C_all` of eq. 20: white-balanced camera RGB → linear sRGB (inverse of the above)."""
    return np.linalg.inv(rgb_to_camera_matrix(color_matrix))


def raw_to_rgb_matrix(color_matrix, neutral) -> np.ndarray:
    """Steps 5-6 of §4.3 in one matrix: white balance `z / neutral` (eq. 23), then `C_all` (eq. 24)."""
    return camera_to_rgb_matrix(color_matrix) @ np.diag(1.0 / np.asarray(neutral, dtype=np.float64))


def rgb_to_raw_matrix(color_matrix, neutral) -> np.ndarray:
    """Inverse of `raw_to_rgb_matrix`: linear sRGB → camera raw RGB (for unprocessing)."""
    return np.diag(np.asarray(neutral, dtype=np.float64)) @ rgb_to_camera_matrix(color_matrix)


def neutral_for_d65(color_matrix) -> np.ndarray:
    """AsShotNeutral of a D65-lit grey for a camera: `ColorMatrix @ XYZ(D65)`, green = 1."""
    n = np.asarray(color_matrix, dtype=np.float64) @ RGB_TO_XYZ.sum(axis=1)
    return n / n[1]
