"""``mmar <command> --help`` works for every command and names it."""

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
