"""``python -m mapping.<stage>`` entry points, without the ``presist`` dispatcher (which lives in
``reloc.cli``; mapping never imports reloc)."""
from __future__ import annotations

import argparse
import sys
from types import ModuleType


def stage_main(module: ModuleType, command: str, argv: list[str] | None = None) -> int:
    """Parse ``argv`` with the module's ``add_arguments`` and call its ``run``, as ``presist COMMAND``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    verbose = "--verbose" in argv
    if verbose:
        argv.remove("--verbose")
    doc = (module.__doc__ or "").strip().splitlines()
    parser = argparse.ArgumentParser(prog=f"presist {command}", description=doc[0] if doc else None)
    module.add_arguments(parser)
    args = parser.parse_args(argv)
    args.verbose = verbose
    return int(module.run(args) or 0)
