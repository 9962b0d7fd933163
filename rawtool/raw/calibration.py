"""Shutter-speed miscalibration measured from raw data (supplement §4.4, eq. 28, Fig. 3).

Conventions: `dn` are raw digital numbers of one CFA frame (H×W); `pattern` is the 2×2 array
of channel indices (0 = R, 1 = G, 2 = B) as in `cfa`; the four Bayer positions are reported in
raster order of the 2×2 tile, named by `position_names` (e.g. R, G1, G2, B for RGGB).
"""

import numpy as np

CHANNEL_LETTERS = "RGB"


def position_names(pattern) -> list[str]:
    """Names of the 2×2 tile's positions in raster order, the two greens G1, G2 (R, G1, G2, B for RGGB)."""
    names, greens = [], 0
    for c in np.asarray(pattern).reshape(-1):
        if c == 1:
            greens += 1
            names.append(f"G{greens}")
        else:
            names.append(CHANNEL_LETTERS[int(c)])
    return names


def bayer_means(dn: np.ndarray, black: float) -> np.ndarray:
    """(4,) mean of dn − black over each position of the 2×2 tile, raster order, float64
    (the average colour value y^c of one frame over the whole sensor)."""
    z = np.asarray(dn, np.float64) - float(black)
    return np.array([z[i::2, j::2].mean() for i in (0, 1) for j in (0, 1)])


def brightness_ratio(means: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Eq. 28: (y^c_{t_i} / t_i) · (t_max / y^c_{t_max}) for frames' per-channel means (N, C)
    at shutter times (N,); frames at t_max are averaged for the denominator. (N, C); 1
    everywhere for a perfectly calibrated sensor."""
    means, times = np.asarray(means, np.float64), np.asarray(times, np.float64)
    longest = np.isclose(times, times.max())
    reference = means[longest].mean(0) / times.max()
    return means / times[:, None] / reference
