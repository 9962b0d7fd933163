"""nerf.averaging: the running mean of the iterates, swapped in and out, saved by its rows."""

import torch

from nerf import averaging
from nerf.averaging import IterateAverage


def iterates(model, steps, generator):
    """Move every parameter `steps` times, the table's first rows only (as a step touches a
    few rows of a grid); returns each parameter's iterates, stacked."""
    seen = [[] for _ in model.parameters()]
    average = IterateAverage(model)
    for _ in range(steps):
        with torch.no_grad():
            for p in model.parameters():
                rows = slice(0, 3) if p.dim() == 2 else slice(None)
                p[rows] += torch.randn(p[rows].shape, generator=generator)
        average.update()
        for k, p in enumerate(model.parameters()):
            seen[k].append(p.detach().clone())
    return average, [torch.stack(s) for s in seen]


def small_model():
    model = torch.nn.Module()
    model.table = torch.nn.Parameter(torch.randn(10, 2))
    model.gain = torch.nn.Parameter(torch.ones(3))
    return model


def test_the_average_is_the_mean_of_the_iterates_and_is_swapped_in_and_out():
    generator = torch.Generator().manual_seed(0)
    model = small_model()
    average, seen = iterates(model, 7, generator)
    last = [p.detach().clone() for p in model.parameters()]
    with average.applied():
        for p, s in zip(model.parameters(), seen):
            torch.testing.assert_close(p.detach(), s.mean(0))
    for p, q in zip(model.parameters(), last):
        assert torch.equal(p.detach(), q)  # the iterate again, to the bit
    average.commit()
    for p, s in zip(model.parameters(), seen):
        torch.testing.assert_close(p.detach(), s.mean(0))
    assert average.count == 0
    with average.applied():  # nothing averaged: the block leaves the model alone
        for p, s in zip(model.parameters(), seen):
            torch.testing.assert_close(p.detach(), s.mean(0))


def test_a_tables_mean_is_saved_by_the_rows_that_moved_and_restored_exactly(monkeypatch):
    monkeypatch.setattr(averaging, "PACKED_ROWS", 4)
    generator = torch.Generator().manual_seed(1)
    model = small_model()
    average, _ = iterates(model, 5, generator)
    state = average.state_dict()
    table, gain = state["mean"]
    assert table["rows"].tolist() == [0, 1, 2]  # rows 3-9 never moved: equal to the table
    assert isinstance(gain, torch.Tensor)  # below PACKED_ROWS rows: whole
    restored = IterateAverage(model)
    restored.load_state_dict(state)
    assert restored.count == 5
    for a, b in zip(restored.mean, average.mean):
        assert torch.equal(a, b)
