"""``--help`` is complete: every option and positional of every command has a help text."""
from __future__ import annotations

import argparse
import importlib

import pytest

from eval.__main__ import COMMANDS


class _Captured(Exception):
    pass


def _parser_of(main, argv) -> argparse.ArgumentParser:
    """The parser a command's ``main`` builds (captured when it parses)."""
    captured = {}
    original = argparse.ArgumentParser.parse_args

    def capture(self, args=None, namespace=None):
        captured.setdefault("parser", self)
        raise _Captured

    argparse.ArgumentParser.parse_args = capture
    try:
        main(argv)
    except _Captured:
        pass
    finally:
        argparse.ArgumentParser.parse_args = original
    assert "parser" in captured, "the command built no argparse parser"
    return captured["parser"]


def _missing_help(parser: argparse.ArgumentParser, prefix: str) -> list[str]:
    missing = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                missing += _missing_help(sub, f"{prefix} {name}")
        elif action.dest != "help" and not action.help:
            missing.append(f"{prefix} {'/'.join(action.option_strings) or action.dest}")
    return missing


COMMAND_MAINS = [("localize", "fusion.localize", []), ("python -m detector", "detector.__main__", ["detect"])] + [
    (f"python -m eval {name}", module, []) for name, (module, _) in COMMANDS.items()]


@pytest.mark.parametrize("prog, module, argv", COMMAND_MAINS, ids=[c[0] for c in COMMAND_MAINS])
def test_every_option_has_help(prog, module, argv):
    parser = _parser_of(importlib.import_module(module).main, argv)
    assert _missing_help(parser, prog) == []
