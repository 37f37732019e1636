"""The single `presist` command: one subcommand per stage.

Each stage module exposes ``add_arguments(parser)`` and ``run(args) -> int``; it is
imported only when its subcommand is used, so ``presist --help`` stays fast and a
missing optional dependency of one stage never breaks the others.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from presist import __version__
from presist.mapping.stage_cli import run_stage

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("presist.mapping.synth.cli", "generate the synthetic multi-day grocery store dataset"),
    "priors": ("presist.mapping.priors", "predict per-mask survival priors (q25, q75) -> priors.jsonl"),
    "vis": ("presist.reloc.vis_cli", "PreSIST-Vis: train the vision-only prior predictor, predict, adapt it to a map's evidence"),
    "map": ("presist.mapping.build", "build a persistence-aware COLMAP map from a dataset's map images"),
    "attach": ("presist.mapping.attach", "persistence for an existing COLMAP / hloc model (no SfM) -> MAPDIR"),
    "extend": ("presist.mapping.extend_cli", "register a later session's map images into a map -> NEWMAP (new points, evidence)"),
    "compact": ("presist.mapping.compact_cli", "archive the points whose survival fell below S -> NEWMAP (--restore undoes it)"),
    "dataset": ("presist.mapping.dataset_cli", "make a presist dataset from other tools' files (dataset from-hloc)"),
    "localize": ("presist.reloc.localize_cli", "localize query images with survival pruning + EPnP RANSAC"),
    "show": ("presist.reloc.show", "draw a map's survival S(t): heat-maps of map images, or a PLY point cloud"),
    "eval": ("presist.mapping.evaluate_priors", "score priors files against tracks.jsonl: MAE / balanced accuracy / Brier over horizons"),
    "calibrate": ("presist.reloc.evidence.calibration", "calibrate the evidence detection model (P_M, P_F) on ground truth"),
    "update": ("presist.reloc.update", "bake an evidence log from localize --update into a new map"),
    "eval-map": ("presist.reloc.eval_map", "map beliefs S(t) vs ground-truth existence, prior vs with evidence"),
    "sweep": ("presist.reloc.sweep", "localize at several survival thresholds -> sweep.json, sweep.md, sweep.png"),
    "report": ("presist.reloc.report", "summarize results.jsonl files into report.json/.md and plots"),
    "demo": ("presist.reloc.demo", "synth -> priors -> maps -> localize -> report, end to end"),
}


def _top_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="presist",
        description="Persistence-aware SfM relocalization: drop map points that have "
        "probably left before EPnP RANSAC.",
    )
    p.add_argument("--verbose", action="store_true", help="show COLMAP/library logs")
    p.add_argument("--version", action="version", version=f"presist {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_) in COMMANDS.items():
        sub.add_parser(name, help=help_, add_help=False)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    cmd = next((a for a in argv if not a.startswith("-")), None)
    if cmd not in COMMANDS:
        parser = _top_parser()
        if cmd is not None:
            parser.error(f"unknown command {cmd!r}; choose from {', '.join(COMMANDS)}")
        args = parser.parse_args(argv)
        parser.print_help()
        return 0 if ("-h" in argv or "--help" in argv) else 2
    argv.remove(cmd)
    module_name, help_ = COMMANDS[cmd]
    return run_stage(importlib.import_module(module_name), cmd, argv, help_)


if __name__ == "__main__":
    sys.exit(main())
