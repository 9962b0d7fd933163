"""Row-sparse gradients and Adam (nerf/optim.py) against torch's dense Adam and clipping."""

import torch

from nerf import losses
from nerf.fields.interp import interpolate, splat_eager, volume_lookup
from nerf.optim import FieldOptimizer, RowSparseAdam
from nerf.trainer import clip_gradients


def rows_of(table, rows):
    """table[rows] through `interpolate` (the lookup that feeds a row-sparse gradient sink)."""
    return interpolate(table, rows[:, None], torch.ones(len(rows), 1, dtype=table.dtype))


def test_sink_receives_the_dense_gradient_on_touched_rows():
    g = torch.Generator().manual_seed(0)
    table = torch.nn.Parameter(torch.randn(6 * 5 * 4, 3, generator=g))
    opt = RowSparseAdam([table], lr=0.1)
    index, weight = volume_lookup(torch.rand(50, 3, generator=g) * 2 - 1, (6, 5, 4))
    upstream = torch.randn(50, 3, generator=g)
    (interpolate(table, index, weight) * upstream).sum().backward()
    assert table.grad is None
    (grad,) = opt.gradients()
    rows = opt.pending[0][1]
    dense = splat_eager(upstream, weight, index, table.shape[0])
    assert torch.equal(rows, torch.unique(index))
    torch.testing.assert_close(grad, dense[rows])
    assert not table.row_grad.touched.any() and not table.row_grad.buffer.any()


def test_rows_touched_every_step_follow_dense_adam():
    g = torch.Generator().manual_seed(1)
    init = torch.randn(40, 2, generator=g)
    sparse, dense = torch.nn.Parameter(init.clone()), torch.nn.Parameter(init.clone())
    opt_s = RowSparseAdam([sparse], lr=0.05, betas=(0.9, 0.99), eps=1e-15)
    opt_d = torch.optim.Adam([dense], lr=0.05, betas=(0.9, 0.99), eps=1e-15)
    rows = torch.arange(40)
    for _ in range(20):
        target = torch.randn(40, 2, generator=g)
        for p in (sparse, dense):
            ((rows_of(p, rows) - target) ** 2).sum().backward()
        opt_s.step()
        opt_d.step()
        opt_d.zero_grad()
    torch.testing.assert_close(sparse.detach(), dense.detach(), rtol=1e-5, atol=1e-6)


def test_untouched_rows_and_their_moments_stay():
    table = torch.nn.Parameter(torch.zeros(10, 1))
    opt = RowSparseAdam([table], lr=0.1)
    (rows_of(table, torch.tensor([2, 5])).sum()).backward()
    opt.step()
    (rows_of(table, torch.tensor([5])).sum()).backward()
    opt.step()
    moved = (table.detach()[:, 0] != 0).nonzero()[:, 0].tolist()
    assert moved == [2, 5]
    state = opt.state[table]
    assert state["exp_avg"][[0, 1, 3]].abs().sum() == 0
    # Row 2 was touched once: its moment decayed only then.
    torch.testing.assert_close(state["exp_avg"][2, 0], torch.tensor(0.1))


def test_clip_gradients_matches_torch():
    g = torch.Generator().manual_seed(2)
    grads = [torch.randn(30, 3, generator=g) * 0.2, torch.randn(7, generator=g)]
    params = [torch.nn.Parameter(torch.zeros_like(x)) for x in grads]
    for p, x in zip(params, grads):
        p.grad = x.clone()
    torch.nn.utils.clip_grad_value_(params, 0.1)
    torch.nn.utils.clip_grad_norm_(params, 0.1)
    ours = [x.clone() for x in grads]
    assert clip_gradients(ours, 0.1, 0.1)
    for p, x in zip(params, ours):
        torch.testing.assert_close(x, p.grad)
    for value in (float("nan"), float("inf"), -float("inf")):
        bad = [torch.tensor([1.0, 2.0]), torch.tensor([1.0, value])]
        assert not clip_gradients(bad, 0.1, 0.1)
        assert bad[0].tolist() == [1.0, 2.0] and bad[1][0] == 1.0  # untouched


def test_grid_tv_gradient_is_the_same_sparse_or_dense():
    g = torch.Generator().manual_seed(3)
    init = torch.randn(5 * 4 * 3, 2, generator=g)
    vertices = torch.randint(0, 60, (25,), generator=g)
    dense = torch.nn.Parameter(init.clone())
    losses.grid_tv(dense, (5, 4, 3), vertices).backward()
    sparse = torch.nn.Parameter(init.clone())
    opt = RowSparseAdam([sparse], lr=0.1)
    losses.grid_tv(sparse, (5, 4, 3), vertices).backward()
    (grad,) = opt.gradients()
    rows = opt.pending[0][1]
    torch.testing.assert_close(grad, dense.grad[rows])
    assert dense.grad.abs().sum(-1).nonzero()[:, 0].tolist() == [r for r in rows.tolist() if dense.grad[r].any()]


def test_field_optimizer_round_trips_its_state():
    table = torch.nn.Parameter(torch.randn(8, 1))
    weight = torch.nn.Parameter(torch.randn(3))
    opt = FieldOptimizer([{"params": [table], "lr": 0.1, "base_lr": 0.1}], [{"params": [weight], "lr": 0.01}])
    (rows_of(table, torch.tensor([1, 3])).sum() + weight.sum()).backward()
    opt.gradients()
    opt.step()
    again = FieldOptimizer([{"params": [table], "lr": 0.1, "base_lr": 0.1}], [{"params": [weight], "lr": 0.01}])
    again.load_state_dict(opt.state_dict())
    torch.testing.assert_close(again.tables.state[table]["exp_avg"], opt.tables.state[table]["exp_avg"])
    assert [g["base_lr"] for g in opt.param_groups if "base_lr" in g] == [0.1]


def test_large_moments_are_stored_by_their_nonzero_rows_and_restored_exactly():
    """A table of 2^17 rows, three steps touching 1000 rows: the state dict holds 1000 rows of
    each moment, not 2^17, and loads back to the same moments bit for bit."""
    g = torch.Generator().manual_seed(2)
    table = torch.nn.Parameter(torch.randn(1 << 17, 3, generator=g))
    rows = torch.randperm(1 << 17, generator=g)[:1000]

    def optimiser():
        return FieldOptimizer([{"params": [table], "lr": 0.1, "base_lr": 0.1}], [])

    opt = optimiser()
    for _ in range(3):
        (rows_of(table, rows) * torch.randn(1000, 3, generator=g)).sum().backward()
        opt.gradients()
        opt.step()
    state = opt.state_dict()["tables"]["state"][0]
    assert state["exp_avg"]["values"].shape == (1000, 3) and torch.equal(state["exp_avg"]["rows"], rows.sort().values)
    again = optimiser()
    again.load_state_dict(opt.state_dict())
    for key in ("exp_avg", "exp_avg_sq"):
        assert torch.equal(again.tables.state[table][key], opt.tables.state[table][key]), key
    assert float(again.tables.state[table]["step"]) == 3
