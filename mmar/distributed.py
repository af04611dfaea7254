"""One job on several processes (Lightning DDP): who does what.

Every process ("rank") of a job runs the whole pipeline, but only rank 0 decides and writes: it
prepares the data, takes each stage's lock, decides whether to train or reuse the stage, saves it,
evaluates and writes the record. The other ranks follow its decisions and only train: for each step
rank 0 publishes what it decided as a small file in the job's rendezvous folder
(``<cache>/jobs/<token>/``), and the others poll for it. They never wait on a collective outside
``Trainer.fit``: a rank 0 that waits hours on another job's stage lock does not time the process
group out (its timeout is 30 minutes), and a job launched by SLURM (one task per GPU) behaves like
one Lightning launched (``devices=N`` on one machine). The cache must therefore be on a file
system every node of a multi-node job sees, as it must for the stage cache anyway.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
import uuid
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from mmar.utils import write_json

log = logging.getLogger(__name__)
POLL_SECONDS = 0.2
ABORT = "abort"  # the step rank 0 publishes when it fails
EXTERNAL = ("SLURM_PROCID", "RANK", "LOCAL_RANK")  # set when a launcher created the processes


@dataclass(frozen=True)
class Ranks:
    """This process's place in its job: ``rank`` of ``world``; ``folder`` is the job's rendezvous
    folder (None on one process)."""

    rank: int = 0
    world: int = 1
    folder: Path | None = None
    parent: int = field(default_factory=os.getppid)  # a launched rank's parent is rank 0

    @property
    def main(self) -> bool:
        return self.rank == 0

    def publish(self, step: str, decision: Mapping[str, Any]) -> None:
        """Rank 0: tell the other ranks what it decided for ``step``."""
        if self.folder is not None and self.main and self.folder.is_dir():
            write_json(self.folder / f"{step}.json", dict(decision))

    def follow(self, step: str) -> dict[str, Any]:
        """Another rank: wait for rank 0's decision for ``step`` (logged every minute it waits)."""
        path, started, said = self.folder / f"{step}.json", time.monotonic(), 0
        while True:
            try:
                return json.loads(path.read_text())
            except FileNotFoundError:
                pass
            abort = self.folder / f"{ABORT}.json"
            if abort.is_file() or os.getppid() != self.parent:
                reason = json.loads(abort.read_text())["error"] if abort.is_file() else "it ended"
                raise RankAbort(f"rank {self.rank}: rank 0 stopped ({reason}) before {step}")
            waited = int((time.monotonic() - started) // 60)
            if waited > said:
                said = waited
                log.info("rank %d: waiting %d min for rank 0 (%s)", self.rank, waited, step)
            time.sleep(POLL_SECONDS)

    def abort(self, error: BaseException) -> None:
        """Rank 0 failed: the ranks waiting for it stop too (:class:`RankAbort`)."""
        self.publish(ABORT, {"error": f"{type(error).__name__}: {error}"})

    def close(self) -> None:
        """Every rank, once its stages are done: the process group ends (rank 0 evaluates
        alone: its metrics must not wait for the others) and rank 0 removes the rendezvous
        folder once all have read their last decision."""
        if self.folder is None:
            return
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()
        if self.main:
            shutil.rmtree(self.folder, ignore_errors=True)


class RankAbort(RuntimeError):
    """Rank 0 stopped while another rank waited for it."""


def launch(trainer: Mapping[str, Any], cache: Path) -> Ranks:
    """Start the job's processes for ``trainer`` (conf/trainer) and join them.

    With one process nothing happens. With more, Lightning's launcher starts the other ranks
    (``devices=N``: it reruns this command in N - 1 new processes) unless a cluster launcher
    (SLURM, torchrun) already did; the process group is set up here, before any work, with the
    same cluster detection the Trainer uses, and the Trainer's fits find it ready.
    """
    from lightning.fabric import Fabric

    fabric = Fabric(
        accelerator=trainer.get("accelerator", "cpu"), devices=trainer.get("devices", 1),
        strategy=trainer.get("strategy", "auto"), num_nodes=trainer.get("num_nodes", 1),
    )  # fmt: skip
    if fabric.world_size == 1:
        return Ranks()
    fabric.launch()
    token = [uuid.uuid4().hex if fabric.global_rank == 0 else None]
    torch.distributed.broadcast_object_list(token, src=0)
    folder = Path(cache) / "jobs" / token[0]
    if fabric.global_rank == 0:
        folder.mkdir(parents=True, exist_ok=True)
    log.info("rank %d of %d (rendezvous %s)", fabric.global_rank, fabric.world_size, folder)
    return Ranks(fabric.global_rank, fabric.world_size, folder)


def launched_externally() -> bool:
    """A cluster launcher (SLURM, torchrun) or Lightning created this job's processes."""
    return any(name in os.environ for name in EXTERNAL)


def rank_share(count: int, ranks: Ranks) -> tuple[slice, float]:
    """This rank's part of a global batch of ``count`` items, and the weight of its loss.

    Rank r takes the r-th run of ``ceil(count / world)`` consecutive items. DDP averages the
    ranks' gradients with equal weights, so a rank whose loss is the mean over ``n_r`` items
    scales it by ``world * n_r / count``: the average is then the gradient of the mean over the
    global batch, as on one process, even for an epoch's short last batch. A rank left without
    items (a batch smaller than the world) gets the first one with weight 0.
    """
    per = -(-count // ranks.world)
    start, stop = min(ranks.rank * per, count), min((ranks.rank + 1) * per, count)
    if start == stop:
        return slice(0, 1), 0.0
    return slice(start, stop), ranks.world * (stop - start) / count


def in_process_group() -> bool:
    """This process trains with others (inside a DDP job's process group)."""
    dist = torch.distributed
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def sum_over_ranks(x: torch.Tensor) -> torch.Tensor:
    """``x`` summed over the ranks in place (itself on one process)."""
    if in_process_group():
        torch.distributed.all_reduce(x)
    return x


def rows_of_all_ranks(x: torch.Tensor) -> torch.Tensor:
    """Every rank's rows of ``x [n_r, ...]``, concatenated in rank order: with each rank holding
    a consecutive share of the global batch (:func:`rank_share`), the one process's rows."""
    if not in_process_group():
        return x
    dist = torch.distributed
    sizes = [
        torch.zeros((), dtype=torch.long, device=x.device) for _ in range(dist.get_world_size())
    ]
    dist.all_gather(sizes, torch.tensor(len(x), device=x.device))
    padded = x.new_zeros(int(max(sizes)), *x.shape[1:])
    padded[: len(x)] = x
    parts = [torch.empty_like(padded) for _ in sizes]
    dist.all_gather(parts, padded)
    return torch.cat([part[: int(n)] for part, n in zip(parts, sizes, strict=True)])
