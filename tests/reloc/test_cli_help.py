"""Every option and argument of every `presist` command says what it is in `--help`."""
from __future__ import annotations

import argparse
import importlib

from presist.reloc.cli import COMMANDS


def _undocumented(parser: argparse.ArgumentParser, name: str) -> list[str]:
    out = []
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for sub_name, sub in a.choices.items():
                out += _undocumented(sub, f"{name} {sub_name}")
        elif a.dest != "help" and not (a.help or "").strip():
            out.append(f"{name} {'/'.join(a.option_strings) or a.dest}")
    return out


def test_every_option_of_every_command_has_help():
    missing = []
    for cmd, (module, _) in COMMANDS.items():
        parser = argparse.ArgumentParser(prog=f"presist {cmd}")
        importlib.import_module(module).add_arguments(parser)
        missing += _undocumented(parser, f"presist {cmd}")
    assert not missing, "options without help text: " + ", ".join(missing)
