"""nerf.sampling: stratified intervals, packing, subdivision, the occupancy grid."""

import torch

from nerf.sampling import (
    OccupancyGrid,
    cell_index,
    importance_cuts,
    pack,
    split_at,
    split_at_eager,
    stratified,
    subdivide,
)


def test_stratified_intervals_cover_the_ray_and_hold_their_points():
    g = torch.Generator().manual_seed(0)
    for randomized in (True, False):
        u0, u1, up = stratified(5, 16, randomized, g)
        torch.testing.assert_close((u1 - u0).sum(-1), torch.ones(5))
        torch.testing.assert_close(u0[:, 1:], u1[:, :-1])
        assert bool(((up >= u0) & (up <= u1)).all())
    _, _, mid = stratified(2, 4, False)
    torch.testing.assert_close(mid, torch.tensor([0.125, 0.375, 0.625, 0.875]).expand(2, 4))


def test_pack_keeps_order_and_counts():
    keep = torch.tensor(
        [[False, True, False, True, True], [False, False, False, False, False], [True, True, True, True, True]]
    )
    order, valid = pack(keep)
    assert order.shape == (3, 5)
    assert valid.sum(-1).tolist() == [3, 0, 5]
    assert order[0, :3].tolist() == [1, 3, 4] and order[2].tolist() == [0, 1, 2, 3, 4]
    order, valid = pack(torch.zeros(2, 4, dtype=torch.bool))
    assert order.shape == (2, 0) and valid.shape == (2, 0)


def test_subdivide_splits_kept_coarse_intervals():
    order = torch.tensor([[1, 3]])
    valid = torch.tensor([[True, False]])
    start, end, fine_valid = subdivide(order, valid, 4, 2)
    torch.testing.assert_close(start, torch.tensor([[0.25, 0.375, 0.75, 0.875]]))
    torch.testing.assert_close(end - start, torch.full((1, 4), 0.125))
    assert fine_valid.tolist() == [[True, True, False, False]]


def test_cell_index_layout_and_outside_points():
    res = (4, 3, 2)
    pts = torch.tensor([[-0.99, -0.99, -0.99], [0.99, 0.99, 0.99], [0.0, 0.0, 0.0], [1.5, 0.0, 0.0]])
    index, inside = cell_index(pts, res)
    assert index[:3].tolist() == [0, 4 * 3 * 2 - 1, (2 * 3 + 1) * 2 + 1]
    assert inside.tolist() == [True, True, True, False]


def test_occupancy_update_marks_dense_cells_only():
    grid = OccupancyGrid((8, 8, 8), alpha=1e-2)
    assert bool(grid.is_occupied(torch.zeros(1, 3)).all())  # all occupied before the first update
    blob = lambda p: 100.0 * ((p - 0.5).norm(dim=-1) < 0.3).float()  # noqa: E731
    fraction = grid.update(blob, step=0.01, generator=torch.Generator().manual_seed(0))
    assert 0 < fraction < 0.2
    assert bool(grid.is_occupied(torch.tensor([[0.5, 0.5, 0.5]])).all())
    assert not bool(grid.is_occupied(torch.tensor([[-0.5, -0.5, -0.5], [2.0, 0.5, 0.5]])).any())
    # decayed running maximum: an emptied blob falls below the alpha threshold, though cells
    # above the (now tiny) mean stay marked, as with Instant-NGP's min(threshold, mean) rule
    before = grid.occupied.clone()
    for _ in range(12):
        grid.update(lambda p: torch.zeros(len(p)), step=0.01)
    assert float(grid.density.max()) < 100 * 0.5**11 and not bool((grid.occupied & ~before).any())


def kept_intervals(keep):
    """The coarse intervals of a (B, n) keep mask, packed, one fine interval each."""
    order, valid = pack(torch.as_tensor(keep, dtype=torch.bool))
    return subdivide(order, valid, len(keep[0]), 1)


def test_importance_cuts_follow_the_weights():
    u0, u1, valid = kept_intervals([[1, 1, 0, 1, 0, 0, 1, 1], [0, 0, 0, 0, 0, 0, 0, 0], [1] * 8])
    w = torch.zeros(u0.shape)
    w[0, 2], w[2, 1], w[2, 5] = 0.8, 0.3, 0.1  # row 0: the third kept interval, [0.375, 0.5]
    n, padding = 400, 0.01
    cuts = importance_cuts(u0, u1, valid, w, n, randomized=False, padding=padding)
    assert bool((cuts[:, 1:] >= cuts[:, :-1]).all())
    for r in (0, 2):
        length = (u1[r] - u0[r]) * valid[r]
        mass = w[r] * valid[r] + padding * length / length.sum()
        expected = n * mass / mass.sum()  # the independent count: n × each interval's probability
        counts = torch.tensor([((cuts[r] >= a) & (cuts[r] < b)).sum() for a, b in zip(u0[r], u1[r])])
        assert bool(((counts - expected).abs() <= 1.0).all()), (counts, expected)
    # No weight at all: uniform over the kept length (stratified midpoints of the CDF).
    cuts = importance_cuts(u0[2:], u1[2:], valid[2:], torch.zeros(1, 8), 4, randomized=False)
    torch.testing.assert_close(cuts, torch.tensor([[0.125, 0.375, 0.625, 0.875]]))


def test_split_at_tiles_the_kept_intervals_exactly():
    g = torch.Generator().manual_seed(1)
    keep = torch.rand(6, 16, generator=g) > 0.5
    keep[0] = False
    u0, u1, valid = kept_intervals(keep)
    w = torch.rand(u0.shape, generator=g) * valid
    cuts = importance_cuts(u0, u1, valid, w, 12, randomized=True, generator=g)
    a, b, kept, owner, whole = split_at(u0, u1, valid, cuts)
    assert a.shape[1] <= u0.shape[1] + 12
    # A whole piece is its interval, and the intervals no cut falls strictly inside are the whole pieces.
    assert torch.equal(whole, kept & (a == u0.gather(1, owner)) & (b == u1.gather(1, owner)))
    cut_inside = ((cuts[:, None, :] > u0[..., None]) & (cuts[:, None, :] < u1[..., None])).any(-1)
    assert int(whole.sum()) == int((valid & ~cut_inside).sum()) > 0
    torch.testing.assert_close(((b - a) * kept).sum(-1), ((u1 - u0) * valid).sum(-1))
    assert bool(torch.isfinite(a).all() & torch.isfinite(b).all())  # padding too: 0 · padding must stay 0
    assert bool(((u0.gather(1, owner) <= a) & (b <= u1.gather(1, owner)) | ~kept).all())  # each piece's interval
    for r in range(6):
        pieces = [(x, y) for x, y, k in zip(a[r].tolist(), b[r].tolist(), kept[r].tolist()) if k]
        assert all(y > x for x, y in pieces)
        assert all(p[1] <= q[0] for p, q in zip(pieces, pieces[1:]))  # sorted, not overlapping
        coarse = (torch.tensor([0.5 * (x + y) for x, y in pieces]) * 16).floor().long()
        assert bool(keep[r][coarse].all())  # every piece lies in a kept coarse interval
        assert int(keep[r].sum()) <= len(pieces) <= int(keep[r].sum()) + 12 * bool(keep[r].any())


def test_split_at_compiled_equals_eager_and_a_sort_of_the_edges():
    """The compiled merge equals the eager one, and its kept pieces are those of the plain
    definition: sort every start, end and cut, keep the non-empty pieces inside a kept interval."""
    g = torch.Generator().manual_seed(2)
    u0, u1, valid = kept_intervals(torch.rand(40, 16, generator=g) > 0.3)  # ends exact: k/16
    cuts = importance_cuts(u0, u1, valid, torch.rand(u0.shape, generator=g) * valid, 9, generator=g)
    cuts[0, :3] = u0[0, 0]  # cuts on an interval's start and on each other: zero-length pieces
    fast, eager = split_at(u0, u1, valid, cuts), split_at_eager(u0, u1, valid, cuts)
    for a, b in zip(fast, eager):
        assert torch.equal(a, b)
    a, b, kept, _, _ = fast
    for r in range(len(u0)):
        edges = sorted(set(u0[r][valid[r]].tolist() + u1[r][valid[r]].tolist() + cuts[r].tolist()))
        inside = lambda m: any(x <= m < y for x, y in zip(u0[r][valid[r]].tolist(), u1[r][valid[r]].tolist()))  # noqa: E731
        expected = [(x, y) for x, y in zip(edges, edges[1:]) if inside(0.5 * (x + y))]
        assert list(zip(a[r][kept[r]].tolist(), b[r][kept[r]].tolist())) == expected


class LineSpace:
    """A test ray space: field coordinates o + u·d, intervals of length Δu·|d|, depth u."""

    def prepare(self, origins, dirs):
        return origins, dirs

    def points(self, rays, u):
        return rays[0][:, None, :] + u[..., None] * rays[1][:, None, :]

    def lengths(self, rays, u_start, u_end):
        return (u_end - u_start) * rays[1].norm(dim=-1, keepdim=True)

    def nominal_length(self, n_samples):
        return 2.0 / n_samples


class HalfSpace(torch.nn.Module):
    """Opaque (σ = 10⁴) beyond the plane z = z_s of the cube, empty before it; grey."""

    def __init__(self, z_s):
        super().__init__()
        self.z_s = z_s

    def density(self, points):
        return torch.where(points[:, 2] >= self.z_s, 1e4, 0.0)

    def colour(self, points, dirs):
        return torch.full((len(points), 3), 0.5)


def test_importance_samples_find_a_surface_inside_a_coarse_interval():
    from nerf.model import RadianceModel

    n_coarse = 16
    u_s = (5 + 0.25) / n_coarse  # a quarter into coarse interval 5: its midpoint is inside the surface
    origins = torch.tensor([[0.0, 0.0, -1.0]]).expand(4, 3)
    dirs = torch.tensor([[0.0, 0.0, 2.0]]).expand(4, 3)
    errors = {}
    for n in (0, 32):
        model = RadianceModel(LineSpace(), HalfSpace(-1 + 2 * u_s), OccupancyGrid((16, 16, 16)), None, 16, n)
        out = model.render_rays(origins, dirs)
        assert bool(torch.isfinite(out.depth).all() & torch.isfinite(out.w).all())
        torch.testing.assert_close(out.opacity, torch.ones(4))
        errors[n] = float((out.depth - u_s).abs().max())
        with torch.no_grad():  # rendering (every sample's density) agrees with training (reached ones only)
            torch.testing.assert_close(model.render_rays(origins, dirs).depth, out.depth)
    assert abs(errors[0] - 0.25 / n_coarse) < 1e-6  # the coarse interval's midpoint
    assert errors[32] < 0.05 / n_coarse  # within the fine piece, ~1/32 of the coarse interval
