"""Colour filter arrays: patterns, Bayer masks, bilinear demosaicing, 2×2 Bayer-block binning.

Conventions: a Bayer mosaic is an H×W float32 array; a CFA pattern is a 2×2 int array of
channel indices (0 = R, 1 = G, 2 = B) giving the colour of pixel (y, x) as
`pattern[y % 2, x % 2]`, relative to the first visible pixel. Images are H×W×3.
"""

import numpy as np
import torch
import torch.nn.functional as F

from rawtool.raw.kernels import CompiledKernel, empty_hugepages

CFA_PATTERNS = {
    "RGGB": ((0, 1), (1, 2)),
    "BGGR": ((2, 1), (1, 0)),
    "GRBG": ((1, 0), (2, 1)),
    "GBRG": ((1, 2), (0, 1)),
}


def parse_cfa(name: str) -> np.ndarray:
    """The 2×2 channel-index array of a pattern name such as 'RGGB'."""
    key = name.upper()
    if key not in CFA_PATTERNS:
        raise ValueError(f"unknown CFA pattern {name!r}; expected one of {', '.join(CFA_PATTERNS)}")
    return np.array(CFA_PATTERNS[key], dtype=np.int64)


def cfa_name(pattern) -> str:
    """The name ('RGGB', …) of a 2×2 channel-index array."""
    flat = tuple(int(c) for c in np.asarray(pattern).ravel())
    return "".join("RGB"[c] for c in flat)


def bayer_mask(pattern, height: int, width: int) -> np.ndarray:
    """One-hot H×W×3 bool mask of the channel each pixel measured (the Bayer mask of §6.2)."""
    pattern = np.asarray(pattern)
    chan = np.tile(pattern, ((height + 1) // 2, (width + 1) // 2))[:height, :width]
    return chan[..., None] == np.arange(3)


def _neighbours(pattern, py: int, px: int, c: int) -> list[tuple[int, int]]:
    """Offsets of the neighbours of CFA position (py, px) that measured channel c.

    Bilinear demosaicing averages the 4-connected neighbours of that colour when there are
    any (green at red/blue sites, red/blue at green sites) and the diagonal ones otherwise.
    """
    cross = [(-1, 0), (1, 0), (0, -1), (0, 1)]
    diag = [(-1, -1), (-1, 1), (1, -1), (1, 1)]
    for ring in (cross, diag):
        hits = [(dy, dx) for dy, dx in ring if pattern[(py + dy) % 2][(px + dx) % 2] == c]
        if hits:
            return hits
    raise ValueError(f"pattern {cfa_name(pattern)} has no channel {c} near ({py}, {px})")


# Bilinear estimators of a missing value, by the neighbours that measured its colour: in a 2×2
# pattern these come as the vertical pair, the horizontal pair, both (a cross) or the diagonals.
MEASURED, VERTICAL, HORIZONTAL, CROSS, DIAGONAL = range(5)


def bilinear_estimators(pattern) -> tuple:
    """For each channel c and CFA position (py, px), which estimator gives c there (see above)."""
    pattern = np.asarray(pattern)
    kinds = {frozenset([(-1, 0), (1, 0)]): VERTICAL, frozenset([(0, -1), (0, 1)]): HORIZONTAL,
             frozenset([(-1, 0), (1, 0), (0, -1), (0, 1)]): CROSS,
             frozenset([(-1, -1), (-1, 1), (1, -1), (1, 1)]): DIAGONAL}
    return tuple(tuple(tuple(MEASURED if pattern[py, px] == c else kinds[frozenset(_neighbours(pattern, py, px, c))]
                             for px in range(2)) for py in range(2)) for c in range(3))


def _by_position(even_y, even_x, values):
    """Per pixel, the entry of a 2×2 table (`values[py][px]`, tensors) for its CFA position."""
    return torch.where(even_y, torch.where(even_x, values[0][0], values[0][1]),
                       torch.where(even_x, values[1][0], values[1][1]))


def _normalise_padded(x, black, scale, even_y, even_x):
    """Eq. 22 per CFA position, `(x - black) * scale`, zero-padded by one pixel all round."""
    z = (x.to(torch.float32) - _by_position(even_y, even_x, black)) * _by_position(even_y, even_x, scale)
    return F.pad(z, (1, 1, 1, 1))


def _demosaic_padded(planes, zp, even_y, even_x, count_y, count_x, matrix, estimators):
    """Bilinear demosaic and `matrix` of a zero-padded mosaic `zp`, into the three H×W `planes`.

    `count_y` (H×1) and `count_x` (1×W) are the numbers of in-bounds vertical and horizontal
    neighbours (2 inside, 1 on the border): the border rule divides by in-bounds counts only.
    """
    vertical = zp[:-2, 1:-1] + zp[2:, 1:-1]
    horizontal = zp[1:-1, :-2] + zp[1:-1, 2:]
    diagonal = (zp[:-2, :-2] + zp[:-2, 2:]) + (zp[2:, :-2] + zp[2:, 2:])
    estimate = {MEASURED: zp[1:-1, 1:-1], VERTICAL: vertical / count_y.clamp_min(1),
                HORIZONTAL: horizontal / count_x.clamp_min(1),
                CROSS: (vertical + horizontal) / (count_y + count_x).clamp_min(1),
                DIAGONAL: diagonal / (count_y * count_x).clamp_min(1)}
    cam = [_by_position(even_y, even_x, [[estimate[k] for k in row] for row in kinds]) for kinds in estimators]
    for i, plane in enumerate(planes):  # separate outputs: inductor writes them in place, in one loop
        plane.copy_(matrix[i, 0] * cam[0] + matrix[i, 1] * cam[1] + matrix[i, 2] * cam[2])
    return True


_normalise_padded_kernel = CompiledKernel(_normalise_padded)
_demosaic_padded_kernel = CompiledKernel(_demosaic_padded)


def _demosaic_compiled(x, pattern, matrix, levels):
    """`demosaic_bilinear` by the two compiled kernels above; None where they are unavailable."""
    h, w = x.shape
    even_y = (torch.arange(h) % 2 == 0).view(h, 1)
    even_x = (torch.arange(w) % 2 == 0).view(1, w)
    if levels is None:
        black, scale = torch.zeros(2, 2), torch.ones(2, 2)
    else:
        black64 = np.asarray(levels[0], dtype=np.float64).reshape(2, 2)
        black = torch.tensor(black64, dtype=torch.float32)
        scale = torch.tensor(1.0 / (float(levels[1]) - black64), dtype=torch.float32)
    if not x.dtype.is_floating_point:  # compiled loads of uint16 do not vectorise; of int32 they do
        x = empty_hugepages(x.shape, torch.int32).copy_(x)
    zp = _normalise_padded_kernel(x, black, scale, even_y, even_x)
    if zp is None:
        return None
    counts = [(torch.arange(n) > 0).float() + (torch.arange(n) < n - 1).float() for n in (h, w)]
    m = torch.eye(3) if matrix is None else torch.as_tensor(np.asarray(matrix), dtype=torch.float32)
    out = empty_hugepages((3, h, w))
    done = _demosaic_padded_kernel(tuple(out), zp, even_y, even_x, counts[0].view(h, 1), counts[1].view(1, w), m,
                                  bilinear_estimators(pattern))
    return None if done is None else out.permute(1, 2, 0)


def demosaic_bilinear(mosaic, pattern, matrix=None, levels=None) -> torch.Tensor:
    """Bilinear demosaic (supplement §4.3 step 4) of an H×W mosaic for any 2×2 pattern.

    Measured values are kept; a missing value is the mean of the in-bounds neighbours of
    that colour, so border pixels average only the neighbours that exist (no wrap-around,
    unlike the official code). `matrix` (3×3), when given, is applied to every demosaiced
    pixel on the fly (`rgb = matrix @ camera_rgb`: steps 5-6 fused, saving a pass).
    `levels` = (black, white), when given, normalises raw digital numbers on the fly (eq. 22
    per CFA position, `black` a 2×2 array), saving another.
    Returns an H×W×3 float32 tensor (a view of channel-planar storage). On CPU, inside
    `compiled_kernels`, two compiled kernels do it in two passes; otherwise the eager
    polyphase implementation below.
    """
    x = torch.as_tensor(mosaic)
    if x.device.type == "cpu" and x.ndim == 2:
        out = _demosaic_compiled(x, pattern, matrix, levels)
        if out is not None:
            return out
    h, w = x.shape
    ny, nx = (h + 1) // 2, (w + 1) // 2
    pattern = np.asarray(pattern)
    m = None if matrix is None else torch.as_tensor(np.asarray(matrix), dtype=torch.float32)
    # Polyphase planes of the mosaic zero-padded by one pixel: sub[a][b][i, j] = x[2i+a-1, 2j+b-1].
    sub = [[torch.empty((ny + 1, nx + 1), dtype=torch.float32) for b in range(2)] for a in range(2)]
    for a in range(2):
        for b in range(2):
            part = x[1 - a :: 2, 1 - b :: 2]
            r, c = 1 - a + part.shape[0], 1 - b + part.shape[1]
            dst = sub[a][b][1 - a : r, 1 - b : c]
            dst.copy_(part)
            if levels is not None:
                black = float(np.asarray(levels[0], dtype=np.float64).reshape(2, 2)[1 - a, 1 - b])
                dst.sub_(black).mul_(1.0 / (float(levels[1]) - black))
            for pad in (sub[a][b][: 1 - a], sub[a][b][r:], sub[a][b][:, : 1 - b], sub[a][b][:, c:]):
                pad.zero_()
    valid_y = torch.zeros(2 * ny + 2)
    valid_y[1 : h + 1] = 1
    valid_x = torch.zeros(2 * nx + 2)
    valid_x[1 : w + 1] = 1
    poly = torch.empty((3, ny, 2, nx, 2), dtype=torch.float32)
    for py in range(2):
        for px in range(2):

            def shifted(dy, dx):
                a, b = 1 + py + dy, 1 + px + dx
                return sub[a % 2][b % 2][a // 2 : a // 2 + ny, b // 2 : b // 2 + nx]

            planes = torch.empty((3, ny, nx), dtype=torch.float32)
            for c in range(3):
                total = planes[c]
                if pattern[py, px] == c:
                    total.copy_(shifted(0, 0))
                    continue
                offsets = _neighbours(pattern, py, px, c)
                torch.add(shifted(*offsets[0]), shifted(*offsets[1]), out=total)
                for dy, dx in offsets[2:]:
                    total.add_(shifted(dy, dx))
                total.mul_(1.0 / len(offsets))
                # Border lines see fewer neighbours: rescale them by len(offsets) / count.
                inner = slice(1, max(1, ny - 1))
                for rows, cols in [(slice(i, i + 1), slice(None)) for i in sorted({0, ny - 1})] + [
                    (inner, slice(j, j + 1)) for j in sorted({0, nx - 1})
                ]:
                    count = sum(
                        valid_y[1 + py + dy :: 2][:ny][rows, None] * valid_x[1 + px + dx :: 2][:nx][None, cols]
                        for dy, dx in offsets
                    )
                    total[rows, cols] *= len(offsets) / count.clamp_min(1)
            if m is not None:
                planes = (m @ planes.view(3, -1)).view(3, ny, nx)
            poly[:, :, py, :, px] = planes
    return poly.view(3, 2 * ny, 2 * nx)[:, :h, :w].permute(1, 2, 0)


def mosaic(rgb: np.ndarray, pattern) -> np.ndarray:
    """Sample an H×W×3 image through the CFA: the H×W mosaic of measured channels."""
    rgb = np.asarray(rgb)
    h, w = rgb.shape[:2]
    return np.take_along_axis(rgb, np.argmax(bayer_mask(pattern, h, w), -1)[..., None], -1)[..., 0]


def bin_bayer_2x2(bayer: np.ndarray, saturated: np.ndarray | None = None):
    """Raw-domain 2× downsampling by 2×2 Bayer-block binning.

    Each 4×4 block (2×2 CFA tiles) becomes one CFA tile: every output pixel is the mean of
    the four same-colour pixels of its block, so the pattern is kept. Odd trailing rows and
    columns (less than a block) are dropped. A binned pixel is saturated if any input was.
    Returns (binned, saturated-or-None).
    """
    h, w = (bayer.shape[0] // 4) * 4, (bayer.shape[1] // 4) * 4

    def blocks(a):
        return a[:h, :w].reshape(h // 4, 2, 2, w // 4, 2, 2)

    binned = blocks(bayer).mean(axis=(1, 4), dtype=np.float32).reshape(h // 2, w // 2)
    if saturated is None:
        return binned, None
    return binned, blocks(saturated).any(axis=(1, 4)).reshape(h // 2, w // 2)
