"""Data-parallel training over processes (ranks), as torchrun starts them.

Conventions: `world` ranks train one model. Every rank draws the same random batch from a
generator they share (same seed, same draws) and renders its `1/world` share of the rays
(`trainer.sample_batch`'s `shard`); after backward, `average` sums the gradients and the
step's figures over the ranks in one flat buffer and divides by `world`: with equal shares,
the mean of the ranks' losses is the whole batch's loss, so every rank takes the Adam step one
process would take on the whole batch. Each rank jitters its samples along the rays with a
generator of its own (`rank_seed`). Rank 0 alone writes checkpoints and metrics. The process
group comes from torchrun's environment (RANK, WORLD_SIZE, MASTER_ADDR, …): NCCL on GPUs,
gloo on CPUs.
"""

import contextlib
import os

import torch
import torch.distributed as dist


def launched() -> bool:
    """True in a process that torchrun (or `torch.distributed.launcher`) started as a rank."""
    return "RANK" in os.environ and "WORLD_SIZE" in os.environ


def world_size(nproc: int) -> int:
    """The number of ranks a run will have: torchrun's WORLD_SIZE in a rank, else `nproc` (the
    processes to launch)."""
    return int(os.environ["WORLD_SIZE"]) if launched() else nproc


def rank_and_world() -> tuple[int, int]:
    """(this process's rank, the number of ranks); (0, 1) outside a process group."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


@contextlib.contextmanager
def joined(device: str):
    """Join torchrun's process group for the block, NCCL for `cuda` (one GPU per local rank),
    gloo for `cpu`; yields (rank, world), (0, 1) in a process torchrun did not start."""
    if not launched() or dist.is_initialized():
        yield rank_and_world()
        return
    if device == "cuda":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
    dist.init_process_group("nccl" if device == "cuda" else "gloo")
    try:
        yield rank_and_world()
        dist.barrier()  # on a normal exit, no rank tears the group down while another still uses it
    finally:
        dist.destroy_process_group()


def _device() -> str:
    """Where the process group's tensors live (NCCL reduces CUDA tensors only)."""
    return "cuda" if dist.get_backend() == "nccl" else "cpu"


def average(params, figures) -> list[float]:
    """Average the gradients of `params` over the ranks, in place (a missing gradient counts as
    zeros), and the numbers `figures`; returns the averaged figures. One all-reduce of one flat
    buffer: a collective per tensor would cost a round trip each."""
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
    extra = torch.tensor(list(figures), dtype=grads[0].dtype, device=grads[0].device)
    flat = torch.cat([g.reshape(-1) for g in grads] + [extra])
    dist.all_reduce(flat)
    flat /= dist.get_world_size()
    offset = 0
    for p, g in zip(params, grads):
        p.grad = flat[offset : offset + g.numel()].view_as(g)
        offset += g.numel()
    return flat[offset:].tolist()


def from_rank0(value: float) -> float:
    """Rank 0's `value` on every rank (the training clock, so that the ranks' time-based
    decisions agree)."""
    box = torch.tensor([value], dtype=torch.float64, device=_device())
    dist.broadcast(box, src=0)
    return float(box)


def share(obj):
    """Rank 0's `obj` (picklable) on every rank."""
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def rank_seed(seed: int, step: int) -> int:
    """The seed of this rank's sample jitter at `step`: its own stream per rank and step,
    reproducible on resume without any saved state."""
    rank, world = rank_and_world()
    return (seed * 2**40 + step * world + rank) % 2**63
