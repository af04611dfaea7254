"""A stage's stored history: appended while it trains, read back once per step, robust to a kill."""

from __future__ import annotations

from mmar.loggers import StageHistory, read_history


def test_history_keeps_the_last_value_per_step_and_drops_a_torn_line(tmp_path):
    path = tmp_path / "entry" / "history.jsonl"
    history = StageHistory(path)
    history.log_metrics({"train/loss": 3.0, "lr-AdamW": 1e-3}, step=0)
    history.log_metrics({"train/loss": 2.0}, step=10)
    # A resumed stage logs step 10 again (after its last checkpoint), then a kill tears a line.
    history.log_metrics({"train/loss": 2.5, "val/mpjpe": 9.0}, step=10)
    with path.open("a") as file:
        file.write('{"step": 20, "metr')
    assert list(read_history(path)) == [
        (0, {"train/loss": 3.0, "lr-AdamW": 1e-3}),
        (10, {"train/loss": 2.5, "val/mpjpe": 9.0}),
    ]


def test_no_history_reads_as_none(tmp_path):
    assert list(read_history(tmp_path / "absent.jsonl")) == []
