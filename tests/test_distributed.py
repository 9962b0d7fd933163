"""Data-parallel training (nerf.distributed): 2 gloo ranks on CPU, real processes, against one
process on the same seed and total batch; and `rawtool train --nproc 2` through torchrun's
launcher."""

import csv
import os
import signal
import socket
from dataclasses import replace

import pytest
import torch
import torch.multiprocessing as mp
from conftest import make_scene
from test_nerf_trainer import SMALL, prepared

from nerf import distributed, losses
from nerf.trainer import build_model, sample_batch, train
from rawtool.errors import RawtoolError
from rawtool.stages import train as train_stage

CFG = replace(SMALL, steps=40, batch_rays=256)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def batch_gradient(data, space, shard):
    """The loss and gradients of one batch (midpoint samples: no jitter) on a fresh model, for
    the rank's share of it."""
    model = build_model(CFG, space, 1, 0, generator=torch.Generator().manual_seed(0))
    origins, dirs, target, mask, *_ = sample_batch(data, CFG.batch_rays, torch.Generator().manual_seed(1), "cpu", shard)
    loss = losses.reweighted_l2(model.render_rays(origins, dirs).rgb, target, mask)
    loss.backward()
    params = [p for p in model.parameters() if p.requires_grad]
    return params, float(loss.detach())


def rank_main(rank, port, data, space, out):
    """One of 2 ranks, as torchrun would start it: the averaged gradient of a batch, a straight
    run (into a folder of its own), and a run interrupted at step 20 (Ctrl-C on rank 0) then
    resumed (one shared folder)."""
    os.environ.update(RANK=str(rank), WORLD_SIZE="2", LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1")
    os.environ["MASTER_PORT"] = str(port)
    torch.set_num_threads(1)
    with distributed.joined("cpu"):
        params, loss = batch_gradient(data, space, (rank, 2))
        (mean_loss,) = distributed.average(params, [loss])
        torch.save({"grads": [p.grad for p in params], "loss": mean_loss}, f"{out}/gradient{rank}.pt")
        straight = train(data, space, CFG, f"{out}/straight{rank}")
        torch.save(straight.model.state_dict(), f"{out}/straight{rank}.pt")

        def interrupt(row):
            if rank == 0 and int(row["step"]) == 20:
                signal.raise_signal(signal.SIGINT)

        try:
            train(data, space, CFG, f"{out}/resumed", progress=interrupt)
        except KeyboardInterrupt:
            torch.distributed.barrier()  # rank 0's checkpoint is on disk
        resumed = train(data, space, CFG, f"{out}/resumed")
        torch.save(resumed.model.state_dict(), f"{out}/resumed{rank}.pt")


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return prepared(make_scene(tmp_path_factory.mktemp("ddp"), views=9, width=64, height=48, true_poses=True))


@pytest.fixture(scope="module")
def two_ranks(scene, tmp_path_factory):
    """The 2 ranks' files, and one process's straight run on the same seed and batch."""
    out = tmp_path_factory.mktemp("ranks")
    with pytest.MonkeyPatch.context() as env:  # for these runs only, not the tests after them
        env.setenv("NERF_COMPILE", os.environ.get("NERF_COMPILE", "0"))  # TorchInductor's seconds per process
        env.setenv("GLOO_SOCKET_IFNAME", os.environ.get("GLOO_SOCKET_IFNAME", "lo"))
        mp.spawn(rank_main, args=(free_port(), scene.data, scene.space, str(out)), nprocs=2)
        train(scene.data, scene.space, CFG, out / "one")
    return out


def read_curve(path):
    with open(path, newline="") as f:
        return [(int(r["step"]), float(r["loss"]), float(r["train_psnr"])) for r in csv.DictReader(f)]


def test_the_ranks_shares_of_a_batch_are_the_batch(scene):
    whole = sample_batch(scene.data, 300, torch.Generator().manual_seed(3), "cpu")
    shares = [sample_batch(scene.data, 300, torch.Generator().manual_seed(3), "cpu", (r, 3)) for r in range(3)]
    assert [len(s[0]) for s in shares] == [100, 100, 100]
    for j, part in enumerate(whole[:4]):
        torch.testing.assert_close(torch.cat([s[j] for s in shares]), part, rtol=0, atol=0)


def test_the_averaged_gradient_is_the_whole_batchs(two_ranks, scene):
    params, loss = batch_gradient(scene.data, scene.space, (0, 1))
    for rank in (0, 1):
        got = torch.load(two_ranks / f"gradient{rank}.pt")
        assert got["loss"] == pytest.approx(loss, rel=1e-5)
        for p, g in zip(params, got["grads"]):
            torch.testing.assert_close(g, p.grad, rtol=1e-4, atol=1e-7)


def test_both_ranks_end_with_the_same_model_and_only_rank_0_writes(two_ranks):
    a, b = torch.load(two_ranks / "straight0.pt"), torch.load(two_ranks / "straight1.pt")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert {p.name for p in (two_ranks / "straight0").iterdir()} == {"checkpoint.pt", "metrics.csv"}
    assert not any((two_ranks / "straight1").iterdir())


def test_two_ranks_follow_the_loss_curve_of_one_process(two_ranks):
    """Same seed, same total batch (2 × 128 rays): the batches are the same draws, only the
    samples' jitter along the rays differs. Measured: 10-step mean losses within 13 % and train
    PSNR within 0.6 dB of one process; one process on another seed differs by up to 53 % and
    3.2 dB."""
    one, two = read_curve(two_ranks / "one" / "metrics.csv"), read_curve(two_ranks / "straight0" / "metrics.csv")
    assert [s for s, *_ in two] == [s for s, *_ in one] == [10, 20, 30, 40]
    for (_, loss1, psnr1), (_, loss2, psnr2) in zip(one, two):
        assert loss2 == pytest.approx(loss1, rel=0.25)
        assert psnr2 == pytest.approx(psnr1, abs=1.2)


def test_two_ranks_resume_after_ctrl_c_as_an_uninterrupted_run(two_ranks):
    assert torch.load(two_ranks / "resumed" / "checkpoint.pt", weights_only=False)["step"] == 40
    a, b = torch.load(two_ranks / "straight0.pt"), torch.load(two_ranks / "resumed0.pt")
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5, msg=k)
    assert [s for s, *_ in read_curve(two_ranks / "resumed" / "metrics.csv")] == [10, 20, 30, 40]


def test_train_nproc_2_trains_on_two_ranks_and_writes_one_stage(tmp_path, monkeypatch):
    monkeypatch.setenv("NERF_COMPILE", "0")
    monkeypatch.setenv("GLOO_SOCKET_IFNAME", "lo")
    scene = make_scene(tmp_path / "s", views=4, width=64, height=48, true_poses=True)
    from rawtool.stages import bounds, ingest, poses

    ingest.run(scene, progress=False)
    poses.run(scene, progress=False)
    bounds.run(scene)
    settings = {"resolution": (16, 12, 8), "initial_resolution": (8, 6, 4), "samples_per_ray": 16}
    opts = train_stage.TrainOptions(steps=10, time_budget=0, batch_rays=256, nproc=2, eval_views=1, trainer=settings)
    manifest = train_stage.STAGE.call(scene.root, opts)  # as the command line: the ranks work under its lock
    assert manifest["decisions"]["ranks"]["value"] == 2
    assert manifest["figures"]["steps"] == 10 and manifest["config"]["nproc"] == 2
    assert (scene.root / "train" / "checkpoint.pt").is_file()
    assert not [p.name for p in scene.root.iterdir() if p.name.startswith(".")]
    with pytest.raises(RawtoolError, match="--batch-rays 255: not a multiple of the 2 ranks"):
        train_stage.run(scene, replace(opts, batch_rays=255), progress=False)
