"""Running one stage module as a command: the one home of the per-stage CLI logic.

Each stage module exposes ``add_arguments(parser)`` and ``run(args) -> int``. ``presist``
(``reloc.cli``) dispatches to :func:`run_stage`; ``python -m <stage module>`` calls
:func:`stage_main`. It lives in ``mapping`` (not ``reloc``) because mapping's stages need it
and mapping never imports reloc.
"""
from __future__ import annotations

import argparse
import os
import sys
from types import ModuleType


def run_stage(module: ModuleType, command: str, argv: list[str], description: str | None = None) -> int:
    """Parse ``argv`` with the module's ``add_arguments`` and call its ``run``, as ``presist COMMAND``.

    ``--verbose`` anywhere shows COLMAP's logs; Ctrl-C exits 130 saying that finished work is kept.
    """
    argv = list(argv)
    verbose = "--verbose" in argv
    if verbose:
        argv.remove("--verbose")
    else:
        # COLMAP logs every image at INFO; keep the console for progress bars.
        os.environ.setdefault("GLOG_minloglevel", "2")
    if description is None:
        doc = (module.__doc__ or "").strip().splitlines()
        description = doc[0] if doc else None
    parser = argparse.ArgumentParser(prog=f"presist {command}", description=description)
    module.add_arguments(parser)
    args = parser.parse_args(argv)
    args.verbose = verbose
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted; finished work is kept and a rerun resumes", file=sys.stderr)
        return 130


def stage_main(module: ModuleType, command: str, argv: list[str] | None = None) -> int:
    """``python -m <stage module> ARGS`` runs as ``presist COMMAND ARGS``."""
    return run_stage(module, command, sys.argv[1:] if argv is None else argv)
