"""DistributedDataParallel: 2 CPU processes (gloo) against one process with the same global batch.

What "the same" means, honestly: with DDP each process normalises its own half of the batch, so
batch norm sees per-process statistics (PyTorch's SyncBatchNorm, which would share them, runs only
on CUDA). A one-process run with the whole batch normalises it at once and ends with different
weights (after 3 Adam steps at lr 1e-3 they differ by ~1e-3, i.e. by whole Adam steps). The
faithful one-process reference is ``optim.micro_batches = 2``: the batch is split into the same
two halves (chunk c holds items c, c + 2, ..., exactly DDP rank c's items), each normalised on its
own, and their gradients averaged as DDP's all-reduce does. Against that reference the trained
parameters agree to float round-off (tolerance 1e-5, measured ~1e-7 or exactly 0). Batch-norm
running statistics are not compared: DDP keeps rank 0's (broadcast each step), the reference has
updated them with both halves.
"""
from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from vdepth import train

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_train import FakeSnippets, tiny_config  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
STEPS, GLOBAL_BATCH, TOLERANCE = 3, 4, 1e-5


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _config(out_dir, **extra):
    return tiny_config(out_dir, **{"optim.batch_size": GLOBAL_BATCH, "optim.max_steps": STEPS, "optim.epochs": 2,
                                   **extra})


def _worker(rank: int, world: int, port: int, out_dir: str) -> None:
    os.environ.setdefault("GLOO_SOCKET_IFNAME", "lo")
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    try:
        with pytest.raises(train.ConfigError, match="SyncBatchNorm needs CUDA"):
            train.fit(_config(out_dir, **{"runtime.sync_batchnorm": "true"}), train_dataset=FakeSnippets(8))
        result = train.fit(_config(out_dir), train_dataset=FakeSnippets(8), val_dataset=FakeSnippets(2, seed=1))
        assert result["world_size"] == world and result["step"] == STEPS
    finally:
        dist.destroy_process_group()


def _parameters(path) -> dict[str, torch.Tensor]:
    ckpt = torch.load(path, weights_only=True)
    out = {}
    for net in ("depth_net", "pose_net"):
        for k, v in ckpt[net].items():
            if v.is_floating_point() and "running_" not in k:
                out[f"{net}.{k}"] = v
    return out


def _max_diff(a, b) -> float:
    assert a.keys() == b.keys()
    return max((a[k] - b[k]).abs().max().item() for k in a)


def test_two_gloo_processes_match_one_process_with_the_same_global_batch(tmp_path):
    mp.spawn(_worker, args=(2, _free_port(), str(tmp_path / "ddp")), nprocs=2, join=True)
    ddp = _parameters(tmp_path / "ddp" / "last.pt")
    assert not (tmp_path / "ddp" / "train_log.jsonl").read_text().count("\n") == 0

    single = train.fit(_config(tmp_path / "micro", **{"optim.micro_batches": 2}), train_dataset=FakeSnippets(8))
    plain = train.fit(_config(tmp_path / "plain"), train_dataset=FakeSnippets(8))
    d_micro = _max_diff(ddp, _parameters(single["checkpoints"]["last"]))
    d_plain = _max_diff(ddp, _parameters(plain["checkpoints"]["last"]))
    print(f"max |DDP - 1 process, micro_batches=2| = {d_micro:.3g}; max |DDP - 1 process, whole batch| = {d_plain:.3g}")
    assert d_micro < TOLERANCE
    assert d_plain > 100 * TOLERANCE  # the per-process batch-norm statistics do matter
    ckpt = torch.load(tmp_path / "ddp" / "last.pt", weights_only=True)
    assert ckpt["rng"]["sampler"]["world"] == 2 and ckpt["rng"]["sampler"]["local_batch"] == GLOBAL_BATCH // 2
