"""``mmar <command> --help`` works for every command and names it; config errors exit 2."""

from __future__ import annotations

import pytest

from mmar.cli import COMMANDS, main


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_command_has_help(name, capsys):
    with pytest.raises(SystemExit) as done:
        main([name, "--help"])
    assert done.value.code == 0
    assert f"usage: mmar {name}" in capsys.readouterr().out


def test_an_unknown_command_lists_the_known_ones(capsys):
    assert main(["train"]) == 2
    assert "unknown command 'train'" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, says",
    [(["evaluate", "tokenizer.loss.velocityy=1"], "Key 'velocityy' not in 'TokenizerLoss'"),
     (["prepare", "data=amass_s4"], "Could not find 'data/amass_s4'")],
)  # fmt: skip
def test_a_config_that_does_not_compose_exits_2_in_one_message(argv, says, capsys, monkeypatch):
    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"mmar {argv[0]}: config error:") and says in err
    assert "Traceback" not in err


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_the_commands_that_run_models_keep_freed_memory(name, monkeypatch):
    calls = []
    monkeypatch.setattr("mmar.allocator.retain_freed_memory", lambda: calls.append(name))
    with pytest.raises(SystemExit):
        main([name, "--help"])
    assert calls == ([name] if name in ("evaluate", "reconstruct", "bench") else [])
