"""nerf.sampling: stratified intervals, packing, subdivision, the occupancy grid."""

import torch

from nerf.sampling import OccupancyGrid, cell_index, pack, stratified, subdivide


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
