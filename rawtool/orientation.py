"""EXIF/TIFF `Orientation` (codes 1-8): how an image as stored is turned to be shown.

The eight codes are the symmetries of the rectangle (1: as stored; 6: rotate 90° clockwise, as
phones tag portrait shots held upright; 8: 90° anticlockwise). A DNG carries the tag in IFD0 and
a JPEG in its EXIF block; a camera's raw pixels are always stored in the sensor's orientation,
and COLMAP reads a JPEG's pixels as stored (it ignores the tag: checked on pycolmap 4.2), so
`rawtool poses` turns a camera JPEG by `to_raw(jpeg_tag, raw_tag)` before COLMAP sees it, and
a shipped transforms.json camera by `turn_camera`. Pure numpy.
"""

from __future__ import annotations

import numpy as np

_STEPS = {
    1: lambda a: a,
    2: lambda a: a[:, ::-1],  # mirror left-right
    3: lambda a: a[::-1, ::-1],  # rotate 180°
    4: lambda a: a[::-1],  # mirror top-bottom
    5: lambda a: a.swapaxes(0, 1),  # transpose (mirror on the main diagonal)
    6: lambda a: np.rot90(a, -1),  # rotate 90° clockwise
    7: lambda a: np.rot90(a, 2).swapaxes(0, 1),  # transverse (mirror on the anti-diagonal)
    8: lambda a: np.rot90(a, 1),  # rotate 90° anticlockwise
}
# exiftool's names of the codes (its -json output without -n).
NAMES = {
    1: "Horizontal (normal)",
    2: "Mirror horizontal",
    3: "Rotate 180",
    4: "Mirror vertical",
    5: "Mirror horizontal and rotate 270 CW",
    6: "Rotate 90 CW",
    7: "Mirror horizontal and rotate 90 CW",
    8: "Rotate 270 CW",
}


def exif_orient(pixels: np.ndarray, orientation: int) -> np.ndarray:
    """An image as stored → as displayed, by its EXIF `Orientation` (1-8). H×W×C → H×W×C or
    W×H×C (5-8 swap the axes)."""
    if orientation not in _STEPS:
        raise ValueError(f"EXIF orientation {orientation} is not one of 1-8")
    return np.ascontiguousarray(_STEPS[orientation](np.asarray(pixels)))


def oriented_size(width: int, height: int, orientation: int) -> tuple[int, int]:
    """(width, height) of a stored W×H image once shown in its EXIF orientation."""
    return (height, width) if orientation in (5, 6, 7, 8) else (width, height)


def _code_of(turn) -> int:
    """The code whose turn equals `turn` (a function on arrays), found on a 2×3 probe."""
    probe = np.arange(6).reshape(2, 3)
    out = turn(probe)
    return next(c for c, step in _STEPS.items() if step(probe).shape == out.shape and (step(probe) == out).all())


_INVERSE = {6: 8, 8: 6}  # the other codes undo themselves


def inverse(orientation: int) -> int:
    """The code that undoes `orientation`."""
    return _INVERSE.get(orientation, orientation)


def to_raw(image_tag: int, raw_tag: int) -> int:
    """The code that turns an image stored with EXIF tag `image_tag` into the pixel orientation
    of a raw frame tagged `raw_tag`, when both show the same view: shown = orient(image,
    image_tag) = orient(raw, raw_tag), so raw = orient⁻¹(orient(image, image_tag), raw_tag)."""
    return compose(image_tag, inverse(raw_tag))


def compose(first: int, then: int) -> int:
    """The code of turning by `first`, then by `then`."""
    return _code_of(lambda a: _STEPS[then](_STEPS[first](a)))


def box_means(grey: np.ndarray, height: int, width: int) -> np.ndarray:
    """A 2D image shrunk to height×width by the means over a grid of boxes (integral image)."""
    total = np.pad(np.asarray(grey, np.float64).cumsum(0).cumsum(1), ((1, 0), (1, 0)))
    ys = np.linspace(0, grey.shape[0], height + 1).round().astype(int)
    xs = np.linspace(0, grey.shape[1], width + 1).round().astype(int)
    sums = total[ys[1:, None], xs[None, 1:]] - total[ys[:-1, None], xs[None, 1:]]
    sums = sums - total[ys[1:, None], xs[None, :-1]] + total[ys[:-1, None], xs[None, :-1]]
    return sums / np.maximum(np.diff(ys)[:, None] * np.diff(xs)[None, :], 1)


def _ranks(x: np.ndarray) -> np.ndarray:
    r = np.empty(x.size)
    r[np.argsort(x.ravel(), kind="stable")] = np.arange(x.size)
    return r


def rank_correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's correlation of two same-shape arrays (ties broken by order): unchanged by any
    increasing tone curve, gain or offset of either."""
    ra, rb = _ranks(a) - (a.size - 1) / 2, _ranks(b) - (b.size - 1) / 2
    return float((ra * rb).sum() / max(np.sqrt((ra * ra).sum() * (rb * rb).sum()), 1e-12))


def best_turn(image: np.ndarray, reference: np.ndarray, candidates, size: int = 32) -> tuple[int, list[float]]:
    """Of the codes `candidates`, the one that turns the grey `image` (as stored) into the view of
    the grey `reference` (a raw frame's pixels), and each candidate's rank correlation of their
    box means (`size` along the longer side; the tone curve, white balance and exposure of a
    camera JPEG against linear raw data do not move it)."""
    h, w = reference.shape
    gh, gw = (size, max(2, round(size * w / h))) if h >= w else (max(2, round(size * h / w)), size)
    ref = box_means(reference, gh, gw)
    scores = []
    for code in candidates:
        turned = exif_orient(image, code)
        fits = abs(turned.shape[0] / turned.shape[1] - h / w) <= 0.01 * h / w
        scores.append(rank_correlation(box_means(turned, gh, gw), ref) if fits else -1.0)
    return candidates[int(np.argmax(scores))], scores


def parse(value) -> int | None:
    """An Orientation tag's value (a code, or exiftool's name of one) as a code 1-8; None when
    it is neither."""
    if isinstance(value, str):
        by_name = {name.lower(): code for code, name in NAMES.items()}
        return by_name.get(value.strip().lower())
    try:
        code = int(np.asarray(value, dtype=np.float64).ravel()[0])
    except (TypeError, ValueError, IndexError):
        return None
    return code if code in _STEPS else None


QUARTER_TURNS = {1: 0, 6: 1, 3: 2, 8: 3}  # the rotations among the codes: clockwise quarter turns
_AXES_TURN = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # x' = −y, y' = x


def turn_camera(terms: dict, c2w: np.ndarray, code: int) -> tuple[dict, np.ndarray]:
    """A camera of a w×h image (`terms`: w, h, fx, fy, cx, cy, optionally k1, k2, p1, p2, in
    pixels with edges at 0 and w, h; `c2w` 4×4 in OpenCV axes) → the same camera for the image
    turned by `code`, a rotation (1, 3, 6, 8; mirrors make a left-handed camera: ValueError).
    One clockwise quarter turn (code 6, `np.rot90(a, -1)`) takes pixel (u, v) to (h − v, u), so
    the camera's axes turn about the optical axis, x' = −y, y' = x: w' = h, h' = w, fx' = fy,
    fy' = fx, cx' = h − cy, cy' = cx; radial k1, k2 are unchanged (they see r² only), OpenCV's
    tangential terms become p1' = p2, p2' = −p1; and c2w' = c2w · diag(Rᵀ, 1), R the turn of
    the axes. 180° and 90° anticlockwise are two and three such turns."""
    if code not in QUARTER_TURNS:
        raise ValueError(f"EXIF orientation {code} is a mirror image, not a rotation")
    t, m = dict(terms), np.array(c2w, dtype=np.float64)
    for _ in range(QUARTER_TURNS[code]):
        t |= {"w": t["h"], "h": t["w"], "fx": t["fy"], "fy": t["fx"], "cx": t["h"] - t["cy"], "cy": t["cx"]}
        if "p1" in t:
            t["p1"], t["p2"] = t["p2"], -t["p1"]
        m[:3, :3] = m[:3, :3] @ _AXES_TURN.T
    return t, m
