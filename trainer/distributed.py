"""Data-parallel `dpn train`: K processes, one model, DistributedDataParallel (gloo on CPU, nccl on GPU).

Two ways in, both ending in the same per-rank loop (`trainer.train.train_rank`):

    torchrun --nproc_per_node=K -m trainer.train --data D ...   # torchrun sets RANK/WORLD_SIZE/...
    dpn train --nproc K --data D ...                            # spawns K local processes itself

Every rank builds the model from the same seed (and DDP broadcasts rank 0's weights on wrapping, so
they start identical even if that ever changed); each samples segments with its own seed from its
own share of the training episodes. The share is by episode: the sorted training indices are dealt
round-robin (`train_idx[rank::world]`), so shares differ in size by at most one episode whatever the
shard layout (shards are episode ranges, and a dataset often has fewer shards than ranks).
`--batch-size` is per rank: one step averages the gradients of K x batch segments. Validation,
logging, the training state and the export happen on rank 0 only.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import sys
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor, nn

from trainer.methods import Batch, Method

LossFn = Callable[[Batch], tuple[Tensor, dict[str, float]]]


class Rank(NamedTuple):
    """Where this process sits in the job."""

    rank: int
    world_size: int
    local_rank: int
    local_world_size: int

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


SINGLE = Rank(0, 1, 0, 1)


def from_env() -> Rank:
    """The rank torchrun (or `spawn`) put in the environment; SINGLE outside a distributed launch."""
    if "WORLD_SIZE" not in os.environ:
        return SINGLE
    try:
        world = int(os.environ["WORLD_SIZE"])
        rank = int(os.environ.get("RANK", "0"))
        local = int(os.environ.get("LOCAL_RANK", str(rank)))
        local_world = int(os.environ.get("LOCAL_WORLD_SIZE", str(world)))
    except ValueError as exc:
        raise ValueError(f"RANK/WORLD_SIZE/LOCAL_RANK must be integers ({exc})") from exc
    if not 0 <= rank < world:
        raise ValueError(f"RANK must be in [0, WORLD_SIZE={world}), got {rank}")
    return Rank(rank, world, local, local_world)


def device_for(requested: str, rank: Rank) -> torch.device:
    """cuda:<local rank> when CUDA is wanted and present (one GPU per process), else cpu."""
    if requested == "cpu" or not torch.cuda.is_available():
        return torch.device("cpu")
    return torch.device("cuda", rank.local_rank % torch.cuda.device_count())


def init(rank: Rank, device: torch.device) -> None:
    """Join the process group (env:// rendezvous: MASTER_ADDR/MASTER_PORT from torchrun or `spawn`)."""
    if not rank.distributed or dist.is_initialized():
        return
    if device.type == "cuda":
        torch.cuda.set_device(device)
    dist.init_process_group(
        "nccl" if device.type == "cuda" else "gloo", rank=rank.rank, world_size=rank.world_size
    )


def shutdown() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def share(train_idx: np.ndarray, rank: Rank) -> np.ndarray:
    """This rank's training episodes: every world_size-th of the sorted indices (see the module doc)."""
    return np.asarray(train_idx)[rank.rank :: rank.world_size]


def sampling_seed(seed: int, rank: Rank, step: int = 0) -> int:
    """Rank 0 of a fresh run keeps `seed`, so a 1-process run samples exactly as before DDP existed."""
    if rank.rank == 0 and step == 0:
        return seed
    return int(np.random.SeedSequence((seed, rank.rank, step)).generate_state(1)[0])


def sampling_rng(
    seed: int, rank: Rank, step: int = 0, restored: np.random.Generator | None = None
) -> np.random.Generator:
    """This rank's segment-sampling RNG from `step` on; a rank but 0 also reseeds torch from it.

    Called once the weights are built (from the same seed on every rank), and again after a resume
    with the RNG `load_state` restored: only rank 0's RNGs are in the training state, so rank 0 keeps
    them and the others start fresh streams from the step reached."""
    if restored is not None and rank.is_main:
        return restored
    if not rank.is_main:
        torch.manual_seed(sampling_seed(seed, rank, step))
    return np.random.default_rng(sampling_seed(seed, rank, step))


class _LossModule(nn.Module):
    """DDP only hooks `forward`; the method's training entry point is `loss`."""

    def __init__(self, method: Method) -> None:
        super().__init__()
        self.method = method

    def forward(self, batch: Batch) -> tuple[Tensor, dict[str, float]]:
        return self.method.loss(batch)


def wrap(method: Method, device: torch.device, rank: Rank) -> LossFn:
    """The loss to call each step: the method's own, or DDP's (which averages gradients in backward).

    DPN's planner differentiates L_plan w.r.t. the latent actions inside the loss (explicitly, or
    with torch.autograd.grad in `plan_autograd`); neither asks for parameter gradients, so DDP's
    per-parameter hooks fire once, in the outer backward, and the second-order graph is untouched (tests/test_distributed.py checks the ranks
    end with identical weights).
    """
    if not rank.distributed:
        return method.loss
    ddp = nn.parallel.DistributedDataParallel(
        _LossModule(method), device_ids=[device.index] if device.type == "cuda" else None
    )
    return ddp


def state_sha256(module: nn.Module) -> str:
    """sha256 over a module's state dict (sorted names, raw bytes): equal iff the weights are equal."""
    digest = hashlib.sha256()
    for key, value in sorted(module.state_dict().items()):
        digest.update(key.encode())
        digest.update(value.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


def set_threads(threads: int, rank: Rank) -> None:
    """--threads, else cores / local processes: K processes each taking every core oversubscribe K times."""
    if threads > 0:
        torch.set_num_threads(threads)
    elif rank.distributed:
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // rank.local_world_size))


def silent(*_: object) -> None:
    """The log of ranks other than 0."""


def main_log(log: Callable[[str], None], rank: Rank) -> Callable[[str], None]:
    """`log` on rank 0; the others print nothing (every rank fails or succeeds alike)."""
    return log if rank.is_main else silent


def check_ranks_agree(method: Method, rank: Rank, path: Path) -> None:
    """Rank 0 writes every rank's checksums to `path` and refuses to go on (export) if they differ."""
    checksums = gather_checksums(method, rank)
    if not rank.is_main:
        return
    path.write_text(json.dumps({"world_size": rank.world_size, **checksums}, indent=1))
    if len(set(checksums["model_sha256"])) != 1:
        raise RuntimeError(f"ranks ended with different weights (see {path}); not exporting")


def gather_checksums(method: Method, rank: Rank) -> dict[str, list[str]]:
    """Every rank's weight checksums (model and encoder), in rank order; a collective call."""
    mine = [state_sha256(method), state_sha256(method.encoder)]
    if not rank.distributed:
        return {"model_sha256": [mine[0]], "encoder_sha256": [mine[1]]}
    gathered: list[list[str] | None] = [None] * rank.world_size
    dist.all_gather_object(gathered, mine)
    return {
        "model_sha256": [g[0] for g in gathered if g is not None],
        "encoder_sha256": [g[1] for g in gathered if g is not None],
    }


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _worker(local_rank: int, argv: list[str], nproc: int, port: int) -> None:
    os.environ.update(
        RANK=str(local_rank), LOCAL_RANK=str(local_rank), WORLD_SIZE=str(nproc),
        LOCAL_WORLD_SIZE=str(nproc), MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port),
    )  # fmt: skip
    from trainer.train import run_rank  # here, not at the top: trainer.train imports this module

    code = run_rank(argv, spawned=True)
    if code:
        raise SystemExit(code)


def spawn(argv: list[str], nproc: int) -> int:
    """Run `dpn train` on `nproc` local processes; returns the exit status of the job."""
    import torch.multiprocessing as mp

    try:
        mp.spawn(_worker, args=(argv, nproc, free_port()), nprocs=nproc, join=True)
    except mp.ProcessExitedException as exc:
        return exc.exit_code if exc.exit_code and exc.exit_code > 0 else 1
    except mp.ProcessRaisedException as exc:
        last = str(exc).strip().splitlines()[-1] if str(exc).strip() else "a rank failed"
        print(f"dpn train: error: rank {exc.error_index} failed: {last}", file=sys.stderr, flush=True)
        return 1
    return 0
