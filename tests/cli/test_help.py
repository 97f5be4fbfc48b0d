"""Every `mohe` command and subcommand prints its help (argparse formats each usage line)."""

from __future__ import annotations

import argparse

import pytest

from app.cli import build_parser, main


def _commands() -> list[list[str]]:
    found: list[list[str]] = []

    def walk(parser: argparse.ArgumentParser, path: list[str]) -> None:
        found.append(path)
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, child in action.choices.items():
                    walk(child, [*path, name])

    walk(build_parser(), [])
    return found


COMMANDS = _commands()


def test_every_documented_command_exists() -> None:
    top = {tuple(c) for c in COMMANDS if len(c) == 1}
    assert top >= {("serve",), ("estimate",), ("calibrate",), ("eval",), ("models",),
                   ("bench",)}


@pytest.mark.parametrize("command", COMMANDS, ids=lambda c: " ".join(c) or "mohe")
def test_help(command: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main([*command, "--help"])
    assert info.value.code == 0
    assert "usage: mohe" in capsys.readouterr().out
