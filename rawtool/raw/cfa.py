"""Colour filter arrays: patterns, Bayer masks, bilinear demosaicing, 2×2 Bayer-block binning.

Conventions: a Bayer mosaic is an H×W float32 array; a CFA pattern is a 2×2 int array of
channel indices (0 = R, 1 = G, 2 = B) giving the colour of pixel (y, x) as
`pattern[y % 2, x % 2]`, relative to the first visible pixel. Images are H×W×3.

Everything here but `demosaic_bilinear` (which returns a torch tensor) needs numpy only;
`demosaic_bilinear_array` is the same demosaic in numpy, and imports torch only where the C
kernels are unavailable (their fallback is the torch implementation).
"""

import numpy as np

from rawtool.raw import kernels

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


def bilinear_weights(pattern, matrix=None) -> np.ndarray:
    """The C kernel's table: for each border case and CFA position, the 3×9 matrix taking a
    pixel's 3×3 neighbourhood (row-major) to `matrix` @ its bilinear camera RGB.

    Index [edge, py, px]: `edge` has bit 0 set on the first row, 1 the last, 2 the first
    column, 3 the last; a channel's taps outside the image are dropped and the others
    reweighted (the border rule of `demosaic_bilinear`).
    """
    pattern = np.asarray(pattern)
    m = np.eye(3) if matrix is None else np.asarray(matrix, dtype=np.float64)
    table = np.zeros((16, 2, 2, 3, 9))
    for edge in range(16):
        outside = {(-1, None): edge & 1, (1, None): edge & 2, (None, -1): edge & 4, (None, 1): edge & 8}
        for py in range(2):
            for px in range(2):
                taps = np.zeros((3, 9))
                for c in range(3):
                    offsets = [(0, 0)] if pattern[py, px] == c else _neighbours(pattern, py, px, c)
                    inside = [
                        (dy, dx) for dy, dx in offsets if not (outside.get((dy, None)) or outside.get((None, dx)))
                    ]
                    for dy, dx in inside:
                        taps[c, 3 * (dy + 1) + dx + 1] = 1 / len(inside)
                table[edge, py, px] = m @ taps
    return table.astype(np.float32)


def _demosaic_native(x: np.ndarray, pattern, matrix, levels) -> np.ndarray | None:
    """`demosaic_bilinear` of a 2-D array by the C kernel (H×W×3 float32, contiguous); None
    where it is unavailable."""
    lib = kernels.library()
    if lib is None:
        return None
    if x.dtype not in (np.uint16, np.float32):
        x = x.astype(np.float32)
    if x.strides[1] != x.itemsize or x.strides[0] % x.itemsize:
        x = np.ascontiguousarray(x)
    h, w = x.shape
    black64 = np.zeros((2, 2)) if levels is None else np.asarray(levels[0], dtype=np.float64).reshape(2, 2)
    black = black64.astype(np.float32)
    scale = (np.ones((2, 2)) if levels is None else 1.0 / (float(levels[1]) - black64)).astype(np.float32)
    weights = bilinear_weights(pattern, matrix)
    out = np.empty((h, w, 3), np.float32)
    kind = 0 if x.dtype == np.uint16 else 1
    ptr = kernels.pointer

    def band(y0, y1):
        scratch = np.empty(6 * ((w + 1) // 2 + 2), np.float32)
        lib.demosaic_rows(
            ptr(x),
            kind,
            x.strides[0] // x.itemsize,
            h,
            w,
            ptr(black),
            ptr(scale),
            ptr(weights),
            int(y0),
            int(y1),
            ptr(out),
            ptr(scratch),
        )

    kernels.in_bands(band, 0, h)
    return out


def demosaic_bilinear_array(mosaic, pattern, matrix=None, levels=None) -> np.ndarray:
    """`demosaic_bilinear` as a numpy H×W×3 float32 array: the C kernel's (contiguous) where it
    is available, without torch; else the torch implementation's (torch imported then).
    A torch tensor `mosaic` goes through `demosaic_bilinear` (any device; the result on CPU)."""
    if kernels.is_tensor(mosaic):
        return demosaic_bilinear(mosaic, pattern, matrix, levels).cpu().numpy()
    x = np.asarray(mosaic)
    if x.ndim == 2:
        out = _demosaic_native(x, pattern, matrix, levels)
        if out is not None:
            return out
    return _demosaic_torch(x, pattern, matrix, levels).numpy()


def demosaic_bilinear(mosaic, pattern, matrix=None, levels=None):
    """Bilinear demosaic (supplement §4.3 step 4) of an H×W mosaic for any 2×2 pattern.

    Measured values are kept; a missing value is the mean of the in-bounds neighbours of
    that colour, so border pixels average only the neighbours that exist (no wrap-around,
    unlike the official code). `matrix` (3×3), when given, is applied to every demosaiced
    pixel on the fly (`rgb = matrix @ camera_rgb`: steps 5-6 fused, saving a pass).
    `levels` = (black, white), when given, normalises raw digital numbers on the fly (eq. 22
    per CFA position, `black` a 2×2 array), saving another.
    Returns an H×W×3 float32 torch tensor (`demosaic_bilinear_array`: numpy, without torch).
    On CPU one pass of the C kernel (`kernels.c`), or, where it is unavailable, the torch
    polyphase implementation `_demosaic_torch` (a view of planar storage).
    """
    import torch

    tensor = kernels.is_tensor(mosaic)
    x = mosaic if tensor else np.asarray(mosaic)
    if x.ndim == 2 and (not tensor or x.device.type == "cpu"):
        out = _demosaic_native(x.numpy() if tensor else x, pattern, matrix, levels)
        if out is not None:
            return torch.from_numpy(out)
    return _demosaic_torch(x, pattern, matrix, levels)


def _demosaic_torch(mosaic, pattern, matrix=None, levels=None):
    """`demosaic_bilinear` in torch (the fallback without the C kernels; any device of a
    tensor `mosaic`): polyphase planes, a view of planar storage."""
    import torch

    x = torch.as_tensor(mosaic)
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


def bin_bayer(bayer: np.ndarray, factor: int, saturated: np.ndarray | None = None):
    """Raw-domain downsampling by `factor` by Bayer-block binning.

    Each 2F×2F block (F×F CFA tiles, F = `factor`) becomes one CFA tile: every output pixel is
    the mean of the F² same-colour pixels of its block, so the pattern is kept and independent
    noise of variance shot·x + read becomes (shot·x + read) / F² (x the binned signal): the
    noise model stays the heteroscedastic line, both terms divided by F². Trailing rows and
    columns (less than a block) are dropped. A binned pixel is saturated if any input was.
    Returns (binned, saturated-or-None).
    """
    f = int(factor)
    h, w = (bayer.shape[0] // (2 * f)) * 2 * f, (bayer.shape[1] // (2 * f)) * 2 * f

    def blocks(a):
        return a[:h, :w].reshape(h // (2 * f), f, 2, w // (2 * f), f, 2)

    binned = blocks(bayer).mean(axis=(1, 4), dtype=np.float32).reshape(h // f, w // f)
    if saturated is None:
        return binned, None
    return binned, blocks(saturated).any(axis=(1, 4)).reshape(h // f, w // f)
