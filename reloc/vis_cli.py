"""``presist vis``: ``train`` and ``predict`` (``mapping.priors_vis``), ``adapt`` (``reloc.vis_adapt``).

The adapt action reads a map's evidence log (``reloc.evidence``), which ``mapping`` may not import,
so the command is put together here.
"""
from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from presist.mapping import priors_vis
    from presist.reloc import vis_adapt

    vis_adapt.add_parser(priors_vis.add_arguments(parser))


def run(args: argparse.Namespace) -> int:
    if getattr(args, "vis_command", None) == "adapt":
        from presist.reloc import vis_adapt

        return vis_adapt.run(args)
    from presist.mapping import priors_vis

    return priors_vis.run(args)


def main(argv: list[str] | None = None) -> int:
    from presist.mapping.stage_cli import stage_main

    return stage_main(sys.modules[__name__], "vis", argv)


if __name__ == "__main__":
    sys.exit(main())
