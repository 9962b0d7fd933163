"""The running mean of a model's parameters over the end of a run (Polyak & Juditsky 1992;
SWA, Izmailov et al. 2018): Adam's last iterate jitters around the fit, each vertex pushed by
the noise of the few rays that saw it last; the mean of many iterates keeps the fit and
averages the jitter out. Measured on noisy data in the README (`rawtool train`'s section)."""

from contextlib import contextmanager

import torch

from nerf.optim import PACKED_ROWS


class IterateAverage:
    """The mean of every parameter of `model` over the `update` calls so far (one copy of them)."""

    def __init__(self, model: torch.nn.Module):
        self.params = list(model.parameters())
        self.mean: list[torch.Tensor] = []
        self.count = 0

    def update(self) -> None:
        """Add the current iterate: mean += (p − mean) / (count + 1)."""
        current = [p.detach() for p in self.params]
        if self.count == 0:
            self.mean = [p.clone() for p in current]
        else:
            torch._foreach_lerp_(self.mean, current, 1.0 / (self.count + 1))
        self.count += 1

    @contextmanager
    def applied(self):
        """The model holds the mean inside the block (the iterate again after); a no-op before
        the first `update`."""
        if self.count == 0:
            yield
            return
        with torch.no_grad():
            saved = [p.detach().clone() for p in self.params]
            torch._foreach_copy_([p.data for p in self.params], self.mean)
        try:
            yield
        finally:
            with torch.no_grad():
                torch._foreach_copy_([p.data for p in self.params], saved)

    def commit(self) -> None:
        """The model keeps the mean; the average starts again."""
        with torch.no_grad():
            torch._foreach_copy_([p.data for p in self.params], self.mean)
        self.mean, self.count = [], 0

    def state_dict(self) -> dict:
        """The count and the mean; a table's mean as the rows where it differs from the
        parameter, {"rows", "values"}: a row that no step has changed since the average began
        equals it exactly, and a run touches a fraction of a large grid."""
        return {"count": self.count, "mean": [_differing_rows(m, p.detach()) for m, p in zip(self.mean, self.params)]}

    def load_state_dict(self, state: dict) -> None:
        """Restore `state_dict`'s average onto the parameters it was saved beside."""
        self.count = int(state["count"])
        self.mean = []
        for saved, p in zip(state["mean"], self.params):
            if isinstance(saved, dict):
                saved = p.detach().clone().index_copy_(0, saved["rows"].to(p.device), saved["values"].to(p))
            self.mean.append(saved.to(p.device))


def _differing_rows(mean: torch.Tensor, param: torch.Tensor):
    if mean.dim() != 2 or mean.shape[0] < PACKED_ROWS:
        return mean
    rows = (mean != param).any(dim=1).nonzero().squeeze(1)
    return {"rows": rows, "values": mean.index_select(0, rows)}
