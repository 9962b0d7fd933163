"""Linear interpolation in grids as a sparse linear operator, with a fast CPU backward.

Conventions: a `table` is (M, C) float32, one row of C channels per grid vertex, channels last;
a lookup is `index` (N, K) int64 rows into the table and `weight` (N, K) interpolation
weights, so `interpolate(table, index, weight)[n] = Σ_k weight[n, k] · table[index[n, k]]`.
Coordinates are in [-1, 1] with vertices at the ends (`align_corners=True`): along an axis of
`n ≥ 2` vertices, x = -1 is vertex 0 and x = 1 is vertex n - 1; points outside are clamped.
Planes are stored row-major: vertex (i_a, i_b) of an (n_a, n_b) plane is row i_b·n_a + i_a;
volumes: vertex (i, j, k) of (n_x, n_y, n_z) is row (i·n_y + j)·n_z + k.

Gradients flow to the table only (not to the coordinates): a NeRF field's inputs are
sample positions, which are not optimised.

On CPU, the forward pass is one CSR sparse × dense product (MKL) and the backward pass the
transposed product as a multiply-scatter loop compiled by TorchInductor (`splat`); lookups
without grad mode (rendering; training's no-gradient passes) in volumes go through `trilinear`,
the eight gathers and weights fused into one compiled loop. Measured
on this project's 2-core Xeon (torch 2.13, one thread): 600k lookups of 4 × 16 channels
scatter in 33 ms compiled against 427 ms eager (`index_add_` of the weighted gradient); the
CSR forward takes 14 ms for 300k × 4 × 8 where `index_select` and a weighted sum take 107 ms
for 131k × 4 × 48, and `grid_sample` (forward + backward, 6 lookups of 48 channels) ran at
36k points/s; 786k lookups without gradients in a (128, 128, 128) 1-channel volume take
20 ms in `trilinear` against 257 ms for `volume_lookup` and the CSR product (107 against 249 ms
in a (256, 256, 256) 3-channel one, where the gathers miss the cache), the same values to the
bit. On CUDA, a gather and `index_add_`.
"""

import warnings

import torch

from nerf.compiled import CpuCompiled


def splat_eager(grad, weight, index, rows: int):
    """The transposed interpolation: Σ over lookups of weight · grad into (rows, C)."""
    c = grad.shape[1]
    values = (grad[:, None, :] * weight[..., None]).reshape(-1, c)
    return torch.zeros(rows, c, dtype=grad.dtype, device=grad.device).index_add_(0, index.reshape(-1), values)


def splat_into_eager(buffer, grad, weight, index) -> None:
    """`splat_eager` added into an existing (rows, C) `buffer` in place (no zero-filled table)."""
    values = (grad[:, None, :] * weight[..., None]).reshape(-1, grad.shape[1])
    buffer.index_add_(0, index.reshape(-1), values)


splat = CpuCompiled(splat_eager)
splat_into = CpuCompiled(splat_into_eager)


class _Interpolate(torch.autograd.Function):
    """The lookup. A table carrying a `row_grad` sink (`nerf.optim.RowGrad`, installed by
    `RowSparseAdam`) gets its gradient added into the sink, only on the rows the lookup
    touched, and none through autograd: the step then costs the rows touched, not the table."""

    @staticmethod
    def forward(ctx, table, index, weight):
        ctx.save_for_backward(index, weight)
        ctx.rows = table.shape[0]
        ctx.sink = getattr(table, "row_grad", None)
        n, k = index.shape
        if table.device.type == "cpu" and n:
            crow = torch.arange(0, n * k + 1, k, device=table.device)
            with warnings.catch_warnings():  # CSR tensors are "beta"; this one product is stable
                warnings.simplefilter("ignore", UserWarning)
                matrix = torch.sparse_csr_tensor(
                    crow, index.reshape(-1), weight.reshape(-1), (n, table.shape[0]), check_invariants=False
                )
            return matrix @ table
        return (table[index] * weight[..., None]).sum(1)

    @staticmethod
    def backward(ctx, grad):
        index, weight = ctx.saved_tensors
        if ctx.sink is not None:
            ctx.sink.add(grad.contiguous(), weight, index)
            return None, None, None
        return splat(grad.contiguous(), weight, index, ctx.rows), None, None


def interpolate(table, index, weight):
    """Σ_k weight[:, k] · table[index[:, k]]: (M, C), (N, K), (N, K) → (N, C)."""
    return _Interpolate.apply(table, index, weight)


def axis_weights(x, n):
    """Lower vertex (int64) and fraction of coordinates x ∈ [-1, 1] on an axis of n vertices;
    `n` an int or a tensor broadcasting against x (one count per column). An int stays an int
    (a tensor made of it would specialise a compiled loop to its value)."""
    pos = (x.clamp(-1, 1) + 1) * (0.5 * (n - 1))
    lower = torch.minimum(pos.floor(), n - 2) if isinstance(n, torch.Tensor) else pos.floor().clamp(max=n - 2)
    return lower.long(), pos - lower


def line_lookup(x, n):
    """Index and weight (…, 2) of linear interpolation on lines of n vertices."""
    i, f = axis_weights(x, n)
    return torch.stack([i, i + 1], -1), torch.stack([1 - f, f], -1)


def plane_lookup(xa, xb, na, nb):
    """Index and weight (…, 4) of bilinear interpolation on (na, nb) planes."""
    ia, fa = axis_weights(xa, na)
    ib, fb = axis_weights(xb, nb)
    base = ib * torch.as_tensor(na, device=xa.device) + ia
    na = torch.as_tensor(na, device=xa.device)
    index = torch.stack([base, base + 1, base + na, base + na + 1], -1)
    ga, gb = 1 - fa, 1 - fb
    weight = torch.stack([ga * gb, fa * gb, ga * fb, fa * fb], -1)
    return index, weight


def volume_lookup_eager(points, resolution):
    """Index and weight (N, 8) of trilinear interpolation in a volume of `resolution` vertices."""
    (i, fi), (j, fj), (k, fk) = (axis_weights(points[:, a], resolution[a]) for a in range(3))
    ny, nz = resolution[1], resolution[2]
    index, weight = [], []
    for di, wi in ((0, 1 - fi), (1, fi)):
        for dj, wj in ((0, 1 - fj), (1, fj)):
            for dk, wk in ((0, 1 - fk), (1, fk)):
                index.append(((i + di) * ny + (j + dj)) * nz + (k + dk))
                weight.append(wi * wj * wk)
    return torch.stack(index, -1), torch.stack(weight, -1)


# Training's lookups in one compiled loop: eagerly, the 8 corners' index and weight arithmetic
# is ~25 passes over the samples (300k points: 16 ms compiled, several hundred eager).
volume_lookup = CpuCompiled(volume_lookup_eager)


def trilinear_eager(table, points, nx: int, ny: int, nz: int):
    """`interpolate(table, *volume_lookup(points, (nx, ny, nz)))` without the (N, 8) index and
    weight tensors: the same sum, vertex by vertex (no gradient to the table)."""
    (i, fi), (j, fj), (k, fk) = (axis_weights(points[:, a], n) for a, n in enumerate((nx, ny, nz)))
    out = torch.zeros(len(points), table.shape[1], dtype=table.dtype, device=table.device)
    for di, wi in ((0, 1 - fi), (1, fi)):
        for dj, wj in ((0, 1 - fj), (1, fj)):
            for dk, wk in ((0, 1 - fk), (1, fk)):
                out = out + table[((i + di) * ny + (j + dj)) * nz + (k + dk)] * (wi * wj * wk)[:, None]
    return out


trilinear = CpuCompiled(trilinear_eager)


def resample_plane(table, shape, new_shape):
    """A plane table (na·nb, C) of vertex shape (na, nb) resampled bilinearly to `new_shape`."""
    (na, nb), c = shape, table.shape[1]
    image = table.T.reshape(1, c, nb, na)
    image = torch.nn.functional.interpolate(
        image, size=(new_shape[1], new_shape[0]), mode="bilinear", align_corners=True
    )
    return row_major(image.reshape(c, -1).T)


def resample_volume(table, shape, new_shape):
    """A volume table (nx·ny·nz, C) resampled trilinearly to `new_shape`."""
    c = table.shape[1]
    volume = table.T.reshape(1, c, *shape)
    volume = torch.nn.functional.interpolate(volume, size=tuple(new_shape), mode="trilinear", align_corners=True)
    return row_major(volume.reshape(c, -1).T)


def row_major(table):
    """A copy of `table` (M, C) with row-major strides (C, 1). `.contiguous()` keeps a
    transpose's strides (1, M) when C = 1, and MKL's sparse product (`interpolate`) then copies
    the whole table on every lookup: 8 ms per lookup of a 786k-row density grid."""
    return table.clone(memory_format=torch.contiguous_format)
