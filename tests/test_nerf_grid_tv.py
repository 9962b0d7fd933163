"""nerf.losses.grid_tv and the trainer's grid penalty: against numpy's forward differences,
on a random subset, and finite at the extremes (an empty and an opaque grid, no vertices)."""

import numpy as np
import torch

from nerf.config import TrainConfig
from nerf.fields import make_field
from nerf.losses import grid_tv
from nerf.trainer import grid_penalty


def numpy_tv(volume):
    """Σ over axes of squared forward differences, summed over channels, per vertex: (X, Y, Z)."""
    out = np.zeros(volume.shape[:3])
    for axis in range(3):
        d = np.diff(volume, axis=axis) ** 2
        pad = [(0, 0)] * 4
        pad[axis] = (0, 1)
        out += np.pad(d, pad).sum(-1)
    return out


def test_grid_tv_matches_numpy_forward_differences():
    rng = np.random.default_rng(0)
    res = (4, 3, 5)
    volume = rng.normal(size=(*res, 2))
    table = torch.tensor(volume.reshape(-1, 2), dtype=torch.float64)  # row (i·Y + j)·Z + k
    per_vertex = numpy_tv(volume).reshape(-1)
    assert torch.allclose(grid_tv(table, res), torch.tensor(per_vertex.mean()), rtol=1e-12)
    rows = torch.tensor([0, 7, 59, 59, 33])
    assert torch.allclose(grid_tv(table, res, rows), torch.tensor(per_vertex[rows.numpy()].mean()), rtol=1e-12)


def test_grid_tv_extremes_finite():
    res = (3, 3, 3)
    for value in (0.0, 1e4):  # empty (zero features) and opaque (huge constant): no variation
        table = torch.full((27, 1), value, requires_grad=True)
        tv = grid_tv(table, res)
        tv.backward()
        assert tv.item() == 0.0 and torch.isfinite(table.grad).all()
    table = torch.zeros(27, 3, requires_grad=True)
    empty = grid_tv(table, res, torch.empty(0, dtype=torch.long))
    empty.backward()
    assert empty.item() == 0.0 and torch.isfinite(table.grad).all()


def test_grid_penalty_weights():
    field = make_field((6, 5, 4), density="grid", colour="grid", colour_components=3, density_ratio=0.5)
    assert grid_penalty(TrainConfig(), field) == 0.0
    cfg = TrainConfig(tv_weight=2.0, tv_vertices=100000)
    g = torch.Generator().manual_seed(0)
    expected = 2.0 * grid_tv(field.colour_encoder.table, field.colour_encoder.resolution)
    assert torch.allclose(grid_penalty(cfg, field, g), expected, rtol=0.05)


def test_grid_tv_of_a_block_and_a_pyramids_penalty():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(4, 3, 5, 2)), rng.normal(size=(2, 2, 3, 2))
    table = torch.tensor(np.concatenate([a.reshape(-1, 2), b.reshape(-1, 2)]))
    rows = torch.tensor([0, 5, 11, 11])
    expected_block = torch.tensor(numpy_tv(b).reshape(-1)[rows].mean())
    assert torch.allclose(grid_tv(table, (2, 2, 3), rows, offset=60), expected_block)
    field = make_field((8, 6, 4), density="grid", colour="pyramid", colour_components=3, density_ratio=0.5)
    torch.nn.init.normal_(field.colour_encoder.table)
    cfg = TrainConfig(tv_weight=0.5, tv_vertices=100000)
    enc = field.colour_encoder
    expected = 0.5 * sum(
        numpy_tv(enc.table[o : o + s[0] * s[1] * s[2]].detach().numpy().reshape(*s, 3)).mean() for o, s in enc.volumes
    )
    got = grid_penalty(cfg, field, torch.Generator().manual_seed(0))
    assert abs(float(got.detach()) - expected) < 0.05 * expected
