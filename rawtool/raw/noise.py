"""Sensor noise: heteroscedastic Gaussian shot + read noise for unprocessing (synthetic
scenes), and its estimate from the noisy data alone (`estimate_noise`, for DNGs without a
NoiseProfile tag).

Conventions: values are normalised raw (eq. 22 units, white = 1). The model is the DNG
NoiseProfile's: variance = shot · x + read, for signal x ≥ 0 (Brooks et al. 2019, §3.1).
"""

import math

import numpy as np

# A 12-bit sensor with a 15 000 e- full well at base ISO 100 and 3 e- read noise; gain ∝ ISO.
FULL_WELL_ELECTRONS = 15000.0
READ_ELECTRONS = 3.0
BASE_ISO = 100.0
ADC_VARIANCE = (0.5 / 3567.0) ** 2  # half a digital number of a 12-bit range


def noise_profile(iso: float) -> tuple[float, float]:
    """(shot, read) variance coefficients at an ISO: shot = g / full well, read = (g·r / full well)² + ADC."""
    gain = iso / BASE_ISO
    shot = gain / FULL_WELL_ELECTRONS
    read = (gain * READ_ELECTRONS / FULL_WELL_ELECTRONS) ** 2 + ADC_VARIANCE
    return shot, read


def add_noise(clean: np.ndarray, shot: float, read: float, rng: np.random.Generator) -> np.ndarray:
    """Clean signal + N(0, shot · max(x, 0) + read), float32."""
    std = np.sqrt(shot * np.maximum(clean, 0) + read)
    return (clean + std * rng.standard_normal(clean.shape)).astype(np.float32)


def gaussian_blur(image: np.ndarray, sigma: float) -> np.ndarray:
    """Separable Gaussian blur of an H×W×C image with edge clamping (a phone app's light denoise)."""
    if sigma <= 0:
        return image
    radius = max(1, int(np.ceil(3 * sigma)))
    k = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    k /= k.sum()
    out = np.asarray(image, dtype=np.float32)
    for axis in (0, 1):
        padded = np.pad(out, [(radius, radius) if a == axis else (0, 0) for a in range(out.ndim)], mode="edge")
        out = sum(w * np.take(padded, np.arange(i, i + out.shape[axis]), axis=axis) for i, w in enumerate(k))
    return out.astype(np.float32)


# -- estimation from the data (a DNG without a NoiseProfile tag) ------------------------------
#
# Residual: on a lattice of same-colour pixels, the 9×9 separable 8th difference
#     r = Σ_k w_k z_k,   w = t⊗t / Σt²,   t = [1, -8, 28, -56, 70, -56, 28, -8, 1],   Σt² = C(16, 8) = 12870,
# removes any signal of degree ≤ 7 along each lattice axis, and Σ_k w_k² = 1 (the correction
# factor of the unnormalised t⊗t is exactly 1/(Σt²)² = 1/12870²). For independent noise of
# variance σ_k² = shot·x_k + read, then, E[r²] = Σ_k w_k² σ_k² = shot·x̃ + read, x̃ = Σ_k w_k² x_k
# the signal at the window's centre; texture the filter lets through adds to it, which the
# robust bin estimate below limits.
# Lattices: R and B use their CFA plane (pixels 2 apart, axes x and y); green uses both its
# planes as one quincunx lattice (pixels √2 apart, axes along the diagonals), whose highest
# frequencies are those the lens blurs most: on the synthetic scenes it lets through ~20× less
# texture than a green plane alone. The second green plane is first scaled to the first's
# mean, so that a green imbalance does not read as noise.
# Signal level: m = Σ_k w_k² z_k, an unbiased estimate of x̃ itself (a plain window mean would not do:
# binned by it, the centre's signal x̃ of dark bins is darker and of bright ones brighter than
# the mean, which steepens the fitted line by 10-20 % on textured scenes). m and r are all but
# uncorrelated (Σ_k w_k³ / √(Σ_k w_k² Σ_k w_k⁴) = 0.002); m's own noise (variance Σ_k w_k⁴ σ²) is
# corrected for in each bin's level by Tweedie's formula (`_bin_levels`).
# Windows touching a saturated pixel, or a clipped one (a value piled up at a plane's minimum
# or maximum), are left out, and so are those with m + 4σ(m) above the clip level.
# Fit: bin the windows by m (equal counts); a bin's variance is the mean of r² clipped at 2.5σ,
# divided by the clipped normal's variance 1 − 2kφ(k)/(2Φ(k) − 1) (k = 2.5: 0.9113), iterated;
# var = shot·x + read is fitted to the bins by weighted least squares (the supplement's §5.2
# affine fit; weights n_b / var_b², a bin's estimate having variance ∝ var_b² / n_b), repeated
# with the fitted variances, and clamped to shot, read ≥ 0. A scene's pair is the same fit
# through the bins of all its frames (`combine_estimates`). Values are normalised raw (eq. 22
# units), as the DNG NoiseProfile's.

HIGH_PASS = np.array([1, -8, 28, -56, 70, -56, 28, -8, 1], dtype=np.float64)  # the 8th difference
HIGH_PASS_NORM = float((HIGH_PASS**2).sum())  # C(16, 8) = 12870
WINDOW = len(HIGH_PASS)  # 9 lattice pixels a side
_LAG_CORRELATION = np.correlate(HIGH_PASS, HIGH_PASS, "full") / HIGH_PASS_NORM
# Overlapping windows share noise: n windows carry about n / DEPENDENCE independent r² (the
# 2-D sum of the squared autocorrelation of w, for the residual of white noise).
DEPENDENCE = float((_LAG_CORRELATION**2).sum() ** 2)
PLANE_STEPS = ((0, 1), (1, 0))  # a CFA plane's axes, once the plane is taken out of the mosaic
QUINCUNX_STEPS = ((1, 1), (1, -1))  # the green quincunx's
MARGIN = WINDOW - 1  # mosaic pixels a window reaches from its centre, on either lattice
CLIP_SIGMAS = 2.5
CLIP_FACTOR = 1 - 2 * CLIP_SIGMAS * math.exp(-0.5 * CLIP_SIGMAS**2) / math.sqrt(2 * math.pi) / math.erf(
    CLIP_SIGMAS / math.sqrt(2)
)  # the variance of N(0, 1) restricted to |x| < 2.5
TILE = 64  # R or B windows per tile side, when a frame is subsampled
MAX_WINDOWS = 2**17  # per R or B channel (green: twice as many): a 12 MP frame uses 4 % of its pixels
LEVEL_NOISE = float((HIGH_PASS**4).sum() / HIGH_PASS_NORM**2) ** 2  # Σ_k w_k⁴: m's noise variance / σ²
MIN_BIN = 500  # windows per bin (about 500 / DEPENDENCE independent ones)
MAX_BINS = 24
ITERATIONS = 4
CHANNEL_NAMES = "RGB"


def _lattice_correlate(a: np.ndarray, taps, step) -> np.ndarray:
    """Valid correlation of `a` (…×H×W) with `taps` along the lattice direction `step` =
    (dy ≥ 0, dx): out[y, x] = Σ_k taps[k] a[y + k·dy, x₀ + x + k·dx] (x₀ = (len − 1)·max(−dx, 0))."""
    dy, dx = step
    n = len(taps) - 1
    h, w = a.shape[-2] - n * dy, a.shape[-1] - n * abs(dx)
    x0 = n * max(-dx, 0)
    out = None
    for k, t in enumerate(taps):
        term = a[..., k * dy : k * dy + h, x0 + k * dx : x0 + k * dx + w] * np.float32(t)
        if out is None:
            out = term
        else:
            out += term
    return out


def _window_filter(a: np.ndarray, taps, steps) -> np.ndarray:
    """The separable window filter taps⊗taps on a lattice (two `_lattice_correlate`)."""
    return _lattice_correlate(_lattice_correlate(a, taps, steps[0]), taps, steps[1])


def _clipped(plane: np.ndarray) -> tuple[np.ndarray, float | None]:
    """(pixels at a value piled up at the plane's minimum or maximum, or not finite; that
    maximum when it is piled up, else None): a clip level in the data."""
    bad = ~np.isfinite(plane)
    finite = plane[~bad]
    top = None
    if finite.size:
        for level in (finite.min(), finite.max()):
            at = plane == level
            if at.sum() > max(16, 1e-3 * finite.size):
                bad |= at
                top = float(level) if level == finite.max() else top
    return bad, top


def _tile_origins(h: int, w: int, max_windows: int) -> list[tuple[int, int, int, int]]:
    """(top, left, bottom, right) of the mosaic regions to use (even origins, so the CFA phase
    is kept): the whole frame, or when its R plane has more than `max_windows` windows, tiles
    of TILE×TILE R windows spread evenly over it."""
    side, stride = 2 * TILE + 2 * MARGIN, 2 * TILE
    ny, nx = (h - 2 * MARGIN) // stride, (w - 2 * MARGIN) // stride
    if ((h - 2 * MARGIN) // 2) * ((w - 2 * MARGIN) // 2) <= max_windows or ny * nx <= 1:
        return [(0, 0, h, w)]
    count = min(ny * nx, max(1, max_windows // (TILE * TILE)))
    picks = np.unique(np.linspace(0, ny * nx - 1, count).round().astype(np.int64))
    return [
        (int(t // nx) * stride, int(t % nx) * stride, int(t // nx) * stride + side, int(t % nx) * stride + side)
        for t in picks
    ]


def window_statistics(mosaic: np.ndarray, pattern, saturated: np.ndarray | None = None, max_windows=MAX_WINDOWS):
    """{channel index: (m, r)} of the usable windows of a normalised H×W mosaic (see the
    comment above `HIGH_PASS`), float32 vectors, and the clip level (the lowest of the planes'
    maxima when they are piled up, else 1)."""
    z = np.asarray(mosaic, dtype=np.float32)
    pattern = np.asarray(pattern).reshape(2, 2)
    bad = np.zeros(z.shape, bool) if saturated is None else np.asarray(saturated, dtype=bool).copy()
    clip_level = 1.0
    for py in range(2):
        for px in range(2):
            plane_bad, top = _clipped(z[py::2, px::2])
            bad[py::2, px::2] |= plane_bad
            clip_level = min(clip_level, 1.0 if top is None else top)
    greens = [(py, px) for py in range(2) for px in range(2) if pattern[py, px] == 1]
    quincunx_green = len(greens) == 2 and greens[0][0] != greens[1][0] and greens[0][1] != greens[1][1]
    gain = np.float32(1)
    if quincunx_green:  # scale G2 to G1's mean (a green imbalance is not noise)
        (ay, ax), (by, bx) = greens
        h2, w2 = z.shape[0] // 2, z.shape[1] // 2
        both = ~(bad[ay::2, ax::2][:h2, :w2] | bad[by::2, bx::2][:h2, :w2])
        s1 = float(np.where(both, z[ay::2, ax::2][:h2, :w2], 0).sum(dtype=np.float64))
        s2 = float(np.where(both, z[by::2, bx::2][:h2, :w2], 0).sum(dtype=np.float64))
        gain = np.float32(s1 / s2) if s1 > 0 and s2 > 0 else gain
    ones, level = np.ones(WINDOW), HIGH_PASS**2 / HIGH_PASS_NORM
    out: dict[int, list] = {}
    for top, left, bottom, right in _tile_origins(*z.shape, max_windows):
        tile_bad = bad[top:bottom, left:right]
        tile = np.where(tile_bad, np.float32(0), z[top:bottom, left:right])  # a copy: bad pixels zeroed
        if quincunx_green:
            tile[by::2, bx::2] *= gain  # tiles start at even offsets: the CFA phase is the frame's
        tile_bad = tile_bad.astype(np.float32)
        if min(tile.shape) <= 2 * MARGIN:
            continue
        quincunx = None
        for py in range(2):
            for px in range(2):
                c = int(pattern[py, px])
                if c == 1 and quincunx_green:  # both green planes at once, on the quincunx
                    if quincunx is None:
                        stats = [
                            _window_filter(a, taps, QUINCUNX_STEPS)
                            for a, taps in ((tile, HIGH_PASS), (tile, level), (tile_bad, ones))
                        ]
                        quincunx = stats
                    r, m, touched = (a[py::2, px::2] for a in quincunx)  # centres at (y + 8, x + 8): same phase
                else:
                    plane, plane_bad = tile[py::2, px::2], tile_bad[py::2, px::2]
                    if min(plane.shape) < WINDOW:
                        continue
                    r, m, touched = (
                        _window_filter(a, taps, PLANE_STEPS)
                        for a, taps in ((plane, HIGH_PASS), (plane, level), (plane_bad, ones))
                    )
                keep = touched < 0.5
                out.setdefault(c, []).append((m[keep], r[keep] / np.float32(HIGH_PASS_NORM)))
    stats = {c: tuple(np.concatenate(parts) for parts in zip(*pieces)) for c, pieces in out.items()}
    return stats, clip_level


def _bin_variance(r: np.ndarray, guess: float | None = None) -> float:
    """A bin's noise variance: the mean of r² clipped at 2.5σ over the clipped normal's
    variance, iterated from the median (of χ²(1): 0.4549) or from `guess`."""
    r2 = np.square(r, dtype=np.float64)
    v = guess if guess is not None and guess > 0 else float(np.median(r2)) / 0.45493642
    for _ in range(5):
        inside = r2[r2 <= CLIP_SIGMAS**2 * v]
        if inside.size == 0 or v <= 0:
            break
        v = float(inside.mean()) / CLIP_FACTOR
    return v


def _bin_levels(m: np.ndarray, groups: list[slice], noise: np.ndarray) -> np.ndarray:
    """The clean signal level of each bin of sorted levels m: the bin's mean m plus Tweedie's
    correction for binning by a noisy level, E[x | m] = m + s²·(log p)'(m) (s² = `noise`, the
    variance of m's noise, per bin), averaged over the bin: s²·(p(top) − p(bottom)) / P(bin),
    with the density p at the bin edges from the neighbouring bins' counts and widths
    (extrapolated at the outer edges, and 0 where the density tails off). Without it the
    darkest bins read too dark and the brightest too bright, which flattens the fitted line."""
    mean = np.array([m[g].mean() for g in groups])
    if len(groups) < 2:
        return mean
    edges = np.array([m[0]] + [0.5 * (m[g.stop - 1] + m[g.stop]) for g in groups[:-1]] + [m[-1]], dtype=np.float64)
    counts = np.array([g.stop - g.start for g in groups], dtype=np.float64)
    fraction = counts / counts.sum()
    widths = np.maximum(np.diff(edges), 1e-30)
    density = fraction / widths  # the mean density in each bin
    inner = (fraction[:-1] + fraction[1:]) / (widths[:-1] + widths[1:])
    low, high = max(0.0, 2 * density[0] - inner[0]), max(0.0, 2 * density[-1] - inner[-1])
    at_edges = np.concatenate([[low], inner, [high]])
    return mean + noise * (at_edges[1:] - at_edges[:-1]) / fraction


def _wls(x: np.ndarray, v: np.ndarray, weights: np.ndarray, separable: bool) -> tuple[float, float]:
    """Weighted least squares of v = shot·x + read, clamped to shot, read ≥ 0 (a line through
    the origin when the intercept would be negative, a constant when the slope would)."""
    sw = weights.sum()
    xm, vm = float((weights * x).sum() / sw), float((weights * v).sum() / sw)
    if separable:
        sxx = float((weights * (x - xm) ** 2).sum())
        shot = float((weights * (x - xm) * (v - vm)).sum()) / sxx if sxx > 0 else 0.0
        read = vm - shot * xm
        if shot >= 0 and read >= 0:
            return shot, read
        if shot > 0:
            return float((weights * x * v).sum() / (weights * x * x).sum()), 0.0
    return 0.0, max(vm, 0.0)


def _bins(count: int) -> list[slice]:
    """Equal-count bins of `count` sorted windows: at least MIN_BIN each, at most MAX_BINS."""
    edges = np.linspace(0, count, int(np.clip(count // MIN_BIN, 1, MAX_BINS)) + 1).round().astype(int)
    return [slice(a, b) for a, b in zip(edges[:-1], edges[1:])]


def _line(x: np.ndarray, v: np.ndarray, n: np.ndarray, previous=None) -> tuple[float, float, bool]:
    """(shot, read, separable): one weighted least-squares line v = shot·x + read through bins
    of levels x, variances v and window counts n (weights n / var², var from the `previous`
    (shot, read), else the bins' own). Shot noise is told from read noise only where the
    levels span more than the noise σ (else read only, shot 0)."""
    xs = np.maximum(x, 0)
    floor = max(1e-3 * float(np.max(v)), 1e-30)
    model = v if previous is None else previous[0] * xs + previous[1]
    weights = n / np.maximum(model, floor) ** 2
    span = float(xs.max() - xs.min())
    separable = len(x) >= 3 and span > max(1e-4, math.sqrt(max(float(v.min()), 0.0)))
    return (*_wls(xs, v, weights, separable), separable)


def _summary(x, v, n, shot: float, read: float, separable: bool) -> dict:
    """The JSON-able record of a fit through bins (see `fit_noise`)."""
    fitted = shot * np.maximum(x, 0) + read
    rel = (v - fitted) / np.maximum(fitted, max(1e-3 * float(np.max(v)), 1e-30))
    return {
        "shot": shot,
        "read": read,
        "residual": float(np.sqrt((n * rel**2).sum() / n.sum())),
        "expected_residual": float(np.sqrt(2 * DEPENDENCE * len(n) / n.sum())),
        "bins": len(n),
        "signal": [float(x.min()), float(x.max())],
        "note": ""
        if separable
        else f"signal spans only {x.min():.4g}-{x.max():.4g}, less than the noise σ: read noise only (shot set to 0)",
    }


def fit_bins(x, v, n) -> dict:
    """The line through given bins (levels, variances, counts: several frames' at once, say),
    iterated with its own variances as weights; as `fit_noise` reports it, without `windows`."""
    x, v, n = (np.asarray(a, dtype=np.float64) for a in (x, v, n))
    shot, read, separable = _line(x, v, n)
    for _ in range(ITERATIONS - 1):
        shot, read, separable = _line(x, v, n, (shot, read))
    return _summary(x, v, n, shot, read, separable)


def _short(values) -> list[float]:
    """Floats to 6 significant digits (the bins kept in frames.json)."""
    return [float(f"{v:.6g}") for v in values]


def fit_noise(m: np.ndarray, r: np.ndarray, clip_level: float = 1.0) -> dict:
    """The shot/read fit of a set of windows (signal levels m, residuals r): a JSON-able dict
    with `shot`, `read` (None when too few windows were usable), `residual` (the bins'
    relative RMS deviation from the fitted line, weighted by their counts), `expected_residual`
    (what the bins' sampling noise alone gives), `bins`, `windows` (used), `signal` (the range
    of the bins' levels), `note` (why a fit is partial or missing; '' otherwise) and the bins
    themselves: `levels`, `variances`, `counts` (for a joint fit over frames, `fit_bins`)."""
    result = {"shot": None, "read": None, "residual": None, "expected_residual": None, "bins": 0, "windows": 0}
    result.update({"signal": None, "note": "", "levels": [], "variances": [], "counts": []})
    m, r = np.asarray(m, dtype=np.float64), np.asarray(r, dtype=np.float32)
    finite = np.isfinite(m) & np.isfinite(r)
    m, r = m[finite], r[finite]
    if m.size < MIN_BIN:
        result["note"] = f"{m.size} usable windows (< {MIN_BIN}: saturated, clipped or too small a frame): no estimate"
        return result
    order = np.argsort(m, kind="stable")
    m, r = m[order], r[order]  # sorted by level: every bin below is a slice
    sigma2 = np.empty(m.size)
    for g in _bins(m.size):
        sigma2[g] = _bin_variance(r[g])  # the first pass: the robust variance at each window's level
    fit = None
    for _ in range(ITERATIONS):
        if fit is not None:
            sigma2 = fit[0] * np.maximum(m, 0) + fit[1]
        keep = m + 4 * np.sqrt(np.maximum(sigma2, 0)) < clip_level
        if keep.sum() < MIN_BIN:
            result["note"] = f"{int(keep.sum())} windows below the clip level {clip_level:.4g}: no estimate"
            return result
        mk, rk, sk = m[keep], r[keep], sigma2[keep]
        groups = _bins(mk.size)
        v = np.array([_bin_variance(rk[g], float(np.median(sk[g]))) for g in groups])
        n = np.array([g.stop - g.start for g in groups], dtype=np.float64)
        model = v if fit is None else fit[0] * np.maximum([mk[g].mean() for g in groups], 0) + fit[1]
        x = _bin_levels(mk, groups, LEVEL_NOISE * model)
        fit = _line(x, v, n, None if fit is None else fit[:2])
    result.update(_summary(x, v, n, *fit))
    result.update(
        {"windows": int(keep.sum()), "levels": _short(x), "variances": _short(v), "counts": n.astype(int).tolist()}
    )
    return result


def estimate_noise(mosaic: np.ndarray, pattern, saturated: np.ndarray | None = None, max_windows=MAX_WINDOWS) -> dict:
    """Shot and read noise of a normalised H×W raw mosaic (eq. 22 units, negatives kept) whose
    2×2 CFA `pattern` holds channel indices (0 R, 1 G, 2 B), from the noisy data alone (the
    method: the comment above `HIGH_PASS`). `saturated` (H×W bool) marks pixels at or above
    the white level. Returns {"channels": {"R"|"G"|"B": fit}, "all": fit, "clip_level"}, each
    fit as `fit_noise` gives it; "all" pools the channels (the NoiseProfile's single pair)."""
    z = np.asarray(mosaic)
    if z.ndim != 2:
        raise ValueError(f"estimate_noise needs an H×W CFA mosaic, got shape {z.shape}")
    stats, clip_level = window_statistics(z, pattern, saturated, max_windows)
    fits = {CHANNEL_NAMES[c]: fit_noise(*stats[c], clip_level) for c in sorted(stats)}
    if stats:
        pooled = fit_noise(*(np.concatenate(parts) for parts in zip(*stats.values())), clip_level)
    else:
        pooled = fit_noise(np.zeros(0), np.zeros(0))
    return {"channels": fits, "all": pooled, "clip_level": clip_level}


def combine_estimates(estimates: list[dict]) -> dict:
    """The scene's noise from per-frame `estimate_noise` results: per channel and overall, the
    line fitted to the bins of every frame at once (`fit_bins`; [shot, read], or None where no
    frame has a fit), its `residual`, the number of frames with an overall fit, and, for
    comparison, the median over frames of each frame's shot and read (`frame_median`). The
    joint fit is the scene's answer: in a burst of two exposures the dark frames alone
    cannot tell shot from read noise, and a median of per-frame fits then reads the shot
    noise low (the R channel of the dark preset by 40 %)."""

    def joint(fits):
        ok = [f for f in fits if f.get("shot") is not None and f.get("counts")]
        if not ok:
            return None, None
        fit = fit_bins(*(np.concatenate([f[k] for f in ok]) for k in ("levels", "variances", "counts")))
        return [fit["shot"], fit["read"]], fit["residual"]

    def median_pair(fits):
        ok = [f for f in fits if f.get("shot") is not None]
        if not ok:
            return None
        return [float(np.median([f["shot"] for f in ok])), float(np.median([f["read"] for f in ok]))]

    names = sorted({c for e in estimates for c in e["channels"]}, key=CHANNEL_NAMES.index)
    groups = {c: [e["channels"][c] for e in estimates if c in e["channels"]] for c in names}
    groups["all"] = [e["all"] for e in estimates]
    fits = {c: joint(fits) for c, fits in groups.items()}
    return {
        "channels": {c: fits[c][0] for c in names},
        "all": fits["all"][0],
        "residual": {c: fit[1] for c, fit in fits.items()},
        "frames": sum(e["all"].get("shot") is not None for e in estimates),
        "frame_median": {c: median_pair(fits) for c, fits in groups.items()},
    }
