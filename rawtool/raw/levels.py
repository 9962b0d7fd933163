"""Black and white levels: raw digital numbers ↔ normalised values (supplement eq. 22).

Conventions: `dn` are integer raw values, H×W (CFA) or H×W×3 (linear DNGs); `black` is a
2×2 array of black levels per CFA position (or a length-3 vector per sample for linear
data); `white` is a scalar. Normalised values keep everything below zero.
"""

import numpy as np


def black_map(black, shape) -> np.ndarray:
    """The black level of every pixel: the 2×2 CFA tile repeated (or the per-sample vector)."""
    black = np.asarray(black, dtype=np.float32)
    if len(shape) == 3:
        return black.reshape(1, 1, -1)
    h, w = shape
    return np.tile(black.reshape(2, 2), ((h + 1) // 2, (w + 1) // 2))[:h, :w]


def normalise(dn: np.ndarray, black, white: float) -> np.ndarray:
    """Eq. 22 per CFA position: (z - b) / (w - b), float32, values below zero kept."""
    b = black_map(black, dn.shape)
    return ((np.asarray(dn, dtype=np.float32) - b) / (np.float32(white) - b)).astype(np.float32)


def saturated(dn: np.ndarray, white: float) -> np.ndarray:
    """Pixels at or above the white level."""
    return np.asarray(dn) >= white


def to_dn(z: np.ndarray, black, white: float) -> np.ndarray:
    """Inverse of eq. 22 with quantisation: round to integers, clip to [0, white], uint16."""
    b = black_map(black, z.shape)
    return np.clip(np.rint(b + z * (np.float32(white) - b)), 0, white).astype(np.uint16)
