/* Per-pixel passes of the raw pipeline (supplement §4.3 steps 3-9), called through ctypes.
 *
 * Each function works on a range of rows (or of elements), so that Python threads can share
 * an image (ctypes releases the GIL). Plain C99, no OpenMP: rawtool/raw/kernels.py builds it
 * once per machine with the system's C compiler and falls back to torch where there is none.
 */
#include <stddef.h>
#include <stdint.h>
#include <string.h>

enum { U16 = 0, F32 = 1 };

/* Row y of the mosaic normalised per CFA position (eq. 22: (z - black) * scale) and split by
 * column parity: even[j] = z(y, 2j), odd[j] = z(y, 2j + 1). Index -1, indices past the row and
 * rows outside the image are 0. Both arrays have (w + 1) / 2 + 2 floats from index -1. */
static void load_row(const void *src, int dtype, ptrdiff_t stride, int h, int w, int y,
                     const float *black, const float *scale, float *even, float *odd)
{
    const size_t bytes = (size_t)((w + 1) / 2 + 2) * sizeof(float);
    memset(even - 1, 0, bytes);
    memset(odd - 1, 0, bytes);
    if (y < 0 || y >= h)
        return;
    const float b0 = black[2 * (y & 1)], b1 = black[2 * (y & 1) + 1];
    const float s0 = scale[2 * (y & 1)], s1 = scale[2 * (y & 1) + 1];
    if (dtype == U16) {
        const uint16_t *p = (const uint16_t *)src + (ptrdiff_t)y * stride;
        for (int x = 0; x < w; x += 2)
            even[x / 2] = ((float)p[x] - b0) * s0;
        for (int x = 1; x < w; x += 2)
            odd[x / 2] = ((float)p[x] - b1) * s1;
    } else {
        const float *p = (const float *)src + (ptrdiff_t)y * stride;
        for (int x = 0; x < w; x += 2)
            even[x / 2] = (p[x] - b0) * s0;
        for (int x = 1; x < w; x += 2)
            odd[x / 2] = (p[x] - b1) * s1;
    }
}

/* out[i] = k[i] · n for the three rows of a 3 × 9 weight matrix k. */
#define APPLY(k, out, n0, n1, n2, n3, n4, n5, n6, n7, n8)                                          \
    for (int i = 0; i < 3; i++)                                                                    \
        (out)[i] = (k)[9 * i] * (n0) + (k)[9 * i + 1] * (n1) + (k)[9 * i + 2] * (n2)                \
                 + (k)[9 * i + 3] * (n3) + (k)[9 * i + 4] * (n4) + (k)[9 * i + 5] * (n5)           \
                 + (k)[9 * i + 6] * (n6) + (k)[9 * i + 7] * (n7) + (k)[9 * i + 8] * (n8)

/* The value at column x (-1 .. w) of a split row. */
static float at(const float *even, const float *odd, int x)
{
    return x < 0 ? 0.f : (x & 1) ? odd[x / 2] : even[x / 2];
}

/* Bilinear demosaic and colour matrix of rows [y0, y1) into out (h × w × 3, row-major).
 *
 * weights[edge][py][px] is the 3 × 9 matrix taking a pixel's 3 × 3 neighbourhood (row-major)
 * to its output RGB: the colour matrix times each channel's bilinear taps divided by their
 * in-bounds count. `edge` has bit 0 for the first row, 1 the last, 2 the first column, 3 the
 * last: border pixels average only the neighbours inside the image. Even and odd columns go
 * in separate loops, so that each has fixed weights and unit-stride inputs (vectorised).
 * `scratch` holds 6 · ((w + 1) / 2 + 2) floats.
 */
void demosaic_rows(const void *src, int dtype, ptrdiff_t stride, int h, int w,
                   const float *black, const float *scale, const float *weights,
                   int y0, int y1, float *out, float *scratch)
{
    const int half = (w + 1) / 2, n_odd = w / 2;
    float *e[3], *o[3];
    for (int r = 0; r < 3; r++) {
        e[r] = scratch + (2 * r) * (half + 2) + 1;
        o[r] = scratch + (2 * r + 1) * (half + 2) + 1;
    }
    load_row(src, dtype, stride, h, w, y0 - 1, black, scale, e[0], o[0]);
    load_row(src, dtype, stride, h, w, y0, black, scale, e[1], o[1]);
    for (int y = y0; y < y1; y++) {
        load_row(src, dtype, stride, h, w, y + 1, black, scale, e[2], o[2]);
        const float *e0 = e[0], *e1 = e[1], *e2 = e[2], *o0 = o[0], *o1 = o[1], *o2 = o[2];
        const int row_edge = (y == 0) | (y == h - 1) << 1, py = y & 1;
        const float *k_even = weights + ((row_edge * 2 + py) * 2) * 27, *k_odd = k_even + 27;
        float *row = out + (ptrdiff_t)y * w * 3;
        for (int j = 0; j < half; j++) /* x = 2j: neighbours odd[j - 1], even[j], odd[j] */
            APPLY(k_even, row + 6 * j, o0[j - 1], e0[j], o0[j], o1[j - 1], e1[j], o1[j], o2[j - 1], e2[j], o2[j]);
        for (int j = 0; j < n_odd; j++) /* x = 2j + 1: neighbours even[j], odd[j], even[j + 1] */
            APPLY(k_odd, row + 6 * j + 3, e0[j], o0[j], e0[j + 1], e1[j], o1[j], e1[j + 1], e2[j], o2[j], e2[j + 1]);
        for (int x = 0; x < w; x += (w > 1 ? w - 1 : 1)) { /* the first and last columns */
            const int edge = row_edge | (x == 0) << 2 | (x == w - 1) << 3;
            const float *k = weights + ((edge * 2 + py) * 2 + (x & 1)) * 27;
            APPLY(k, row + 3 * x, at(e0, o0, x - 1), at(e0, o0, x), at(e0, o0, x + 1), at(e1, o1, x - 1),
                  at(e1, o1, x), at(e1, o1, x + 1), at(e2, o2, x - 1), at(e2, o2, x), at(e2, o2, x + 1));
        }
        float *te = e[0], *to = o[0];
        e[0] = e[1], o[0] = o[1];
        e[1] = e[2], o[1] = o[2];
        e[2] = te, o[2] = to;
    }
}

/* Display codes of z[start .. stop), clip(gain z, 0, 1) mapped through table (n + 2 values:
 * table[i] = top · srgb(i / n), eq. 21, and a copy of the last) by linear interpolation, then
 * rounded, into out as uint8 (bytes = 1) or uint16 (bytes = 2). NaN maps to 0. */
void display_codes(const float *z, ptrdiff_t start, ptrdiff_t stop, float gain,
                   const float *table, int n, void *out, int bytes)
{
    const float fn = (float)n;
    for (ptrdiff_t j = start; j < stop; j++) {
        float v = z[j] * gain;
        v = v > 0.f ? v : 0.f; /* NaN fails the test: 0 */
        v = v < 1.f ? v : 1.f;
        const float f = v * fn;
        const int i = (int)f;
        const float code = table[i] + (f - (float)i) * (table[i + 1] - table[i]) + 0.5f;
        if (bytes == 1)
            ((uint8_t *)out)[j] = (uint8_t)code;
        else
            ((uint16_t *)out)[j] = (uint16_t)code;
    }
}

/* One pass of an exact percentile's selection over z[start .. stop): counts[0] = values below
 * lo, counts[1] = NaNs; copies those in [lo, hi] to inside (at most cap of them). Returns how
 * many were inside, or -1 past cap (the caller then sorts everything). Counting runs on
 * 16-value blocks (vectorised); only blocks with a value inside are copied from. */
ptrdiff_t bracket(const float *z, ptrdiff_t start, ptrdiff_t stop, float lo, float hi,
                  ptrdiff_t *counts, float *inside, ptrdiff_t cap)
{
    ptrdiff_t nb = 0, nn = 0, ni = 0;
    for (ptrdiff_t a = start; a < stop; a += 16) {
        const int len = stop - a < 16 ? (int)(stop - a) : 16;
        const float *v = z + a;
        int below = 0, nan = 0, in = 0;
        for (int j = 0; j < len; j++) {
            below += v[j] < lo;
            nan += v[j] != v[j];
            in += (v[j] >= lo) & (v[j] <= hi);
        }
        nb += below;
        nn += nan;
        if (in == 0)
            continue;
        if (ni + in > cap)
            return -1;
        for (int j = 0; j < len; j++)
            if (v[j] >= lo && v[j] <= hi)
                inside[ni++] = v[j];
    }
    counts[0] = nb;
    counts[1] = nn;
    return ni;
}
