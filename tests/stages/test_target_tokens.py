"""MAN's target tokens, encoded once before training: the tokens a batch would have encoded, and
the same training."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mmar.data.datamodule import window_starts
from mmar.stages.target_tokens import TargetTokens
from tests.stages.test_generator_stage import datamodule, make_stage, tokenizer_paths, trainer

__all__ = ["tokenizer_paths"]  # the module fixture, shared
pytestmark = pytest.mark.usefixtures("one_thread")


def test_window_starts_are_every_window_inside_each_sequence():
    offsets = np.array([0, 25, 25, 45, 70])  # lengths 25, 0, 20, 25
    starts = window_starts(offsets, np.array([0, 2, 3]), 20)
    assert starts.tolist() == [*range(0, 6), 25, *range(45, 51)]


def test_the_table_gives_the_tokens_each_batch_would_encode(store, data, tokenizer_paths):
    stage = make_stage(data, tokenizer_paths)
    windows = datamodule(store, windows_per_sequence=16).train_dataset()
    starts = windows.starts()
    stage.fill_tokens(windows.split.fields["targets"], starts)
    assert (stage._tokens.table[torch.from_numpy(starts)] >= 0).all()
    scales = stage.man.config.scales
    torch.manual_seed(0)
    for first in range(0, len(windows), 32):  # every window an epoch draws, in random batches
        batch = windows.__getitems__(list(range(first, min(first + 32, len(windows)))))
        looked_up = stage._tokens.lookup(batch["start"], scales)
        with torch.no_grad():
            encoded = stage._target_encoder().encode(batch["targets"].float())
        for a, b in zip(looked_up, encoded, strict=True):
            assert torch.equal(a, b)


def test_a_start_outside_the_table_is_an_error():
    tokens = TargetTokens()
    assert tokens.lookup(torch.tensor([0]), (1, 2)) is None  # no table: the batch is encoded
    targets = np.zeros((30, 22, 6), dtype=np.float32)
    tokens.fill(lambda x: [torch.zeros(len(x), 1, dtype=torch.long)] * 2, targets,
                np.array([0, 5]), window=20, codes=16)  # fmt: skip
    assert tokens.table.dtype == torch.int16 and tokens.table.shape == (30, 2)
    assert [t.tolist() for t in tokens.lookup(torch.tensor([5, 0]), (1, 1))] == [[[0], [0]]] * 2
    with pytest.raises(ValueError, match="no window"):
        tokens.lookup(torch.tensor([3]), (1, 1))


def test_training_from_the_table_trains_the_same_man(store, data, tokenizer_paths, monkeypatch):
    """The table is filled when fit starts and the batches are not encoded; the trained MAN is
    bitwise the one trained encoding every batch."""

    def fit(table: bool) -> tuple[dict[str, torch.Tensor], int]:
        torch.manual_seed(0)
        stage = make_stage(data, tokenizer_paths)
        encoded = []
        encode = type(stage.tokenizer).encode
        monkeypatch.setattr(type(stage.tokenizer), "encode",
                            lambda self, x: encoded.append(len(x)) or encode(self, x))  # fmt: skip
        if not table:
            monkeypatch.setattr(stage, "on_fit_start", lambda: None)
        torch.manual_seed(0)
        trainer(max_epochs=1, limit_val_batches=0).fit(stage, datamodule=datamodule(store))
        monkeypatch.undo()
        assert stage._tokens.table is None  # cleared when fit ends
        windows = sum(encoded)
        return {k: v.clone() for k, v in stage.man.state_dict().items()}, windows

    from_table, encoded_with_table = fit(table=True)
    per_batch, encoded_per_batch = fit(table=False)
    windows = datamodule(store).train_dataset()
    assert encoded_with_table == len(
        windows.starts()
    )  # once each, when fit started: no batch encoded
    assert encoded_per_batch == len(windows)  # an epoch's windows
    assert from_table.keys() == per_batch.keys()
    for name, value in per_batch.items():
        assert torch.equal(from_table[name], value), name
