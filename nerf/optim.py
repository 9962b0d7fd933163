"""Adam for grid fields whose tables are far larger than what one step touches.

A step of 2048 rays looks up a few hundred thousand rows of tables of millions (a 512×384×64
colour grid holds 12.6 M); dense gradients would make every step zero, clip and update every
row. Instead each table gets a `RowGrad` sink: `interp.interpolate` adds its backward pass
into the sink's buffer and marks the rows it touched; `RowSparseAdam` updates only those rows
("lazy" Adam, as torch's SparseAdam: a row's moments decay only when it is touched), and
`FieldOptimizer` pairs it with torch's fused Adam for the small dense weights.
Measured on this project's 2-core Xeon under load (12.6 M × 3 table, 316 k rows touched):
dense zero + clip + fused Adam 1.2-1.3 s a step, the compiled update of the touched rows 0.1 s;
a whole training step at colour (512, 384, 64) took 0.63× dense Adam's (alternating steps).

Conventions: `gradients()` gathers every parameter's gradient for one step, the tables' as
(R, C) rows, clipped in place by the trainer, then `step()` applies them (or `discard()`).
"""

import torch

from nerf.compiled import CpuCompiled
from nerf.fields.interp import splat_into


class RowGrad:
    """A table's gradient buffer (M, C), kept zero between steps, and which rows are nonzero."""

    def __init__(self, table: torch.Tensor):
        self.buffer = torch.zeros_like(table, memory_format=torch.contiguous_format)
        self.touched = torch.zeros(table.shape[0], dtype=torch.bool, device=table.device)

    def add(self, grad, weight, index) -> None:
        """Add the transposed lookup Σ weight · grad (see `interp.splat_eager`)."""
        splat_into(self.buffer, grad, weight, index)
        self.touched[index.reshape(-1)] = True

    def take(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The touched rows (R,) and their gradients (R, C); the buffer is zero again after."""
        rows = self.touched.nonzero()[:, 0]
        grad = self.buffer.index_select(0, rows)
        self.buffer.index_fill_(0, rows, 0.0)
        self.touched.index_fill_(0, rows, False)
        return rows, grad


def _lazy_adam(
    param,
    exp_avg,
    exp_avg_sq,
    grad,
    rows,
    lr: float,
    beta1: float,
    beta2: float,
    eps: float,
    bias1: float,
    bias2: float,
):
    """Adam's update (Kingma & Ba 2015, Alg. 1) on `rows` of the parameter and its moments."""
    m = exp_avg.index_select(0, rows) * beta1 + grad * (1 - beta1)
    v = exp_avg_sq.index_select(0, rows) * beta2 + grad * grad * (1 - beta2)
    exp_avg.index_copy_(0, rows, m)
    exp_avg_sq.index_copy_(0, rows, v)
    param.index_copy_(0, rows, param.index_select(0, rows) - lr * (m / bias1) / ((v / bias2).sqrt() + eps))


lazy_adam = CpuCompiled(_lazy_adam)


class RowSparseAdam(torch.optim.Optimizer):
    """Adam on the touched rows of tables (each param (M, C)); installs a `RowGrad` sink on
    every param, which `interp.interpolate` then fills instead of `param.grad`."""

    def __init__(self, params, lr: float, betas=(0.9, 0.99), eps: float = 1e-15):
        super().__init__(params, {"lr": lr, "betas": betas, "eps": eps})
        for group in self.param_groups:
            for p in group["params"]:
                p.row_grad = RowGrad(p)
        self.pending = None
        # Compile the update now (once per process), not within the first timed step: without
        # grad mode, as `step` runs it, and with sizes that are neither 0 or 1 (specialised) nor
        # equal to each other (duck sizing), or a real table's update would compile again.
        tiny = torch.zeros(7, 5, device=self.param_groups[0]["params"][0].device)
        with torch.no_grad():
            lazy_adam(
                tiny,
                tiny.clone(),
                tiny.clone(),
                tiny[:3].clone(),
                torch.arange(3, device=tiny.device),
                0.0,
                0.9,
                0.99,
                1e-15,
                0.1,
                0.01,
            )

    def gradients(self) -> list[torch.Tensor]:
        """Take every table's touched rows (see `RowGrad.take`); the (R, C) gradients returned
        are the ones `step` applies, so clipping them in place clips the step."""
        self.pending = [(p, *p.row_grad.take()) for g in self.param_groups for p in g["params"]]
        return [grad for _, _, grad in self.pending]

    @torch.no_grad()
    def step(self, closure=None):
        """Apply the gradients taken by `gradients()` (taking them now if it was not called)."""
        if self.pending is None:
            self.gradients()
        grads = {id(p): (rows, grad) for p, rows, grad in self.pending}
        for group in self.param_groups:
            beta1, beta2 = group["betas"]
            for p in group["params"]:
                state = self.state[p]
                if not state:
                    state["step"] = torch.zeros((), dtype=torch.float32)
                    state["exp_avg"] = torch.zeros_like(p, memory_format=torch.contiguous_format)
                    state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.contiguous_format)
                state["step"] += 1
                rows, grad = grads[id(p)]
                if len(rows):
                    t = float(state["step"])
                    lazy_adam(
                        p.data,
                        state["exp_avg"],
                        state["exp_avg_sq"],
                        grad,
                        rows,
                        group["lr"],
                        beta1,
                        beta2,
                        group["eps"],
                        1 - beta1**t,
                        1 - beta2**t,
                    )
        self.pending = None

    def discard(self) -> None:
        """Drop this step's gradients (the NaN guard's skipped step)."""
        if self.pending is None:
            self.gradients()
        self.pending = None


class FieldOptimizer:
    """`RowSparseAdam` on the field's tables and torch's fused Adam on its dense weights, as one
    optimiser: `param_groups` (each with its `base_lr`, for the schedule), `zero_grad`,
    `gradients`, `step`, `discard`, `state_dict`/`load_state_dict`."""

    def __init__(self, table_groups: list[dict], dense_groups: list[dict], betas=(0.9, 0.99), eps: float = 1e-15):
        self.tables = RowSparseAdam(table_groups, lr=1.0, betas=betas, eps=eps) if table_groups else None
        self.dense = torch.optim.Adam(dense_groups, betas=betas, eps=eps, fused=True) if dense_groups else None
        self.parts = [o for o in (self.tables, self.dense) if o is not None]

    @property
    def param_groups(self) -> list[dict]:
        return [g for o in self.parts for g in o.param_groups]

    def zero_grad(self) -> None:
        if self.dense is not None:
            self.dense.zero_grad(set_to_none=True)

    def gradients(self) -> list[torch.Tensor]:
        """This step's gradients: the tables' touched rows and the dense weights' `.grad`."""
        table_grads = self.tables.gradients() if self.tables is not None else []
        dense = [p.grad for g in (self.dense.param_groups if self.dense else []) for p in g["params"]]
        return table_grads + [g for g in dense if g is not None]

    def step(self) -> None:
        for o in self.parts:
            o.step()

    def discard(self) -> None:
        if self.tables is not None:
            self.tables.discard()

    def state_dict(self) -> dict:
        """Both optimisers' states, each moment of a table stored by its nonzero rows (`pack_rows`)."""
        return {
            name: o and packed(o.state_dict(), pack_rows)
            for name, o in (("tables", self.tables), ("dense", self.dense))
        }

    def load_state_dict(self, state: dict) -> None:
        for name, o in (("tables", self.tables), ("dense", self.dense)):
            if o is not None:
                o.load_state_dict(packed(state[name], unpack_rows))


# Moments with at least this many rows are stored by their nonzero rows.
PACKED_ROWS = 1 << 16


def pack_rows(t: torch.Tensor):
    """A moment (M, C) as its nonzero rows, {"shape", "rows", "values"}: Adam leaves a row that
    no step has touched at exactly 0, so the zero rows are restored exactly (`unpack_rows`). A
    run sees a fraction of a large grid (15 % of the `360` preset's 256³ colour rows by step
    250), so the untouched rows were most of a checkpoint's bytes."""
    if t.dim() != 2 or t.shape[0] < PACKED_ROWS:
        return t
    rows = (t != 0).any(dim=1).nonzero().squeeze(1)
    return {"shape": list(t.shape), "rows": rows, "values": t.index_select(0, rows)}


def unpack_rows(t):
    if not (isinstance(t, dict) and set(t) == {"shape", "rows", "values"}):
        return t
    values = t["values"]
    return torch.zeros(t["shape"], dtype=values.dtype, device=values.device).index_copy_(0, t["rows"], values)


def packed(state: dict, convert) -> dict:
    """An optimiser's `state_dict` with `convert` applied to each moment of its per-param state."""
    per_param = {k: {name: convert(v) for name, v in entry.items()} for k, entry in state["state"].items()}
    return {**state, "state": per_param}
