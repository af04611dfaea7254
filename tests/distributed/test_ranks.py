"""How a DDP job's ranks share a batch and follow rank 0 (no process group needed)."""

from __future__ import annotations

import threading

import pytest
import torch

from mmar.distributed import RankAbort, Ranks, rank_share


@pytest.mark.parametrize("count", [1, 2, 7, 23, 64])
@pytest.mark.parametrize("world", [1, 2, 3, 8])
def test_shares_are_consecutive_and_weigh_to_the_global_mean(count, world):
    shares = [rank_share(count, Ranks(rank, world)) for rank in range(world)]
    kept = [(s, w) for s, w in shares if w > 0]
    assert [i for s, _ in kept for i in range(count)[s]] == list(range(count))  # once, in order
    assert all(s == slice(0, 1) for s, w in shares if w == 0)  # an idle rank: a weight-0 copy
    # DDP averages the ranks' gradients: the weighted per-rank means give the global mean
    values = torch.arange(count, dtype=torch.float64) ** 2
    averaged = sum(w * values[s].mean() for s, w in shares) / world
    assert averaged == pytest.approx(values.mean().item(), rel=1e-12)


def test_followers_read_rank_zeros_decision(tmp_path):
    main, other = Ranks(0, 2, tmp_path), Ranks(1, 2, tmp_path)
    got = {}
    follower = threading.Thread(target=lambda: got.update(other.follow("stage-x")))
    follower.start()
    main.publish("stage-x", {"train": True, "key": "abc"})
    follower.join(10)
    assert got == {"train": True, "key": "abc"}
    other.publish("stage-y", {"train": False})  # only rank 0 writes
    assert not (tmp_path / "stage-y.json").exists()


def test_a_follower_stops_when_rank_zero_fails(tmp_path):
    main, other = Ranks(0, 2, tmp_path), Ranks(1, 2, tmp_path)
    main.abort(ValueError("no data"))
    with pytest.raises(RankAbort, match="rank 0 stopped \\(ValueError: no data\\) before prepare"):
        other.follow("prepare")


def test_a_follower_stops_when_its_launching_rank_zero_is_gone(tmp_path):
    orphan = Ranks(1, 2, tmp_path, parent=-1)  # not its parent any more
    with pytest.raises(RankAbort, match="it ended"):
        orphan.follow("prepare")
