import threading
import time

import torch

from mmar.models.refiner import MotionRefiner, RefinerConfig
from mmar.stage_cache import locked, stage_entry
from mmar.utils import file_digest


def test_key_depends_on_config_data_and_upstream(tmp_path):
    base = stage_entry(tmp_path, "generator", {"lr": 1e-3}, "data-a", {"tokenizer": "k1"})
    assert stage_entry(tmp_path, "generator", {"lr": 1e-3}, "data-a", {"tokenizer": "k1"}) == base
    others = [
        stage_entry(tmp_path, "generator", {"lr": 2e-3}, "data-a", {"tokenizer": "k1"}),
        stage_entry(tmp_path, "generator", {"lr": 1e-3}, "data-b", {"tokenizer": "k1"}),
        stage_entry(tmp_path, "generator", {"lr": 1e-3}, "data-a", {"tokenizer": "k2"}),
        stage_entry(tmp_path, "refiner", {"lr": 1e-3}, "data-a", {"tokenizer": "k1"}),
    ]
    assert len({e.key for e in others} | {base.key}) == 5
    assert base.path == tmp_path / "stages" / "generator" / base.key
    assert (base.path / "spec.json").is_file()


def test_save_marks_done_and_keeps_info(tmp_path):
    entry = stage_entry(tmp_path, "refiner", {}, "d", {})
    assert not entry.done and entry.info == {}
    network = MotionRefiner(RefinerConfig(hidden=8, layers=1))
    entry.save(network, {"parameters": 2})
    digest = {
        "model_sha256": file_digest(entry.model_file),
        "model_bytes": entry.model_file.stat().st_size,
    }
    assert entry.done and entry.info == {"parameters": 2, **digest}
    loaded = entry.load()
    assert not loaded.training and not any(p.requires_grad for p in loaded.parameters())
    for (name, theirs), ours in zip(
        network.state_dict().items(), loaded.state_dict().values(), strict=True
    ):
        assert torch.equal(theirs, ours), name


def test_second_job_waits_for_the_first(tmp_path):
    entry = stage_entry(tmp_path, "tokenizer", {}, "d", {})
    events = []

    def job(name: str, hold: float):
        with locked(entry):
            events.append(f"{name} in")
            time.sleep(hold)
            events.append(f"{name} out")

    first = threading.Thread(target=job, args=("a", 0.3))
    first.start()
    time.sleep(0.05)
    second = threading.Thread(target=job, args=("b", 0.0))
    second.start()
    first.join()
    second.join()
    assert events == ["a in", "a out", "b in", "b out"]
