"""``presist localize``'s options for PROSAC, ExMaps' score and the robustness rules.

``--sampler prosac --quality survival|exmaps`` orders RANSAC's samples (``reloc.prosac``;
``reloc.exmaps``); ``--t-half DAYS`` is ExMaps' half-life; ``--prune-min-kept N`` and
``--retry-unpruned`` are the two rules for queries that pruning leaves worse off
(``reloc.localize``). With ``--quality exmaps --update --evidence LOG``, the update is ExMaps'
live model (``reloc.exmaps_update``) instead of the filters' evidence loop.
"""
from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING

from .localize import QUALITIES
from .ransac import SAMPLERS

if TYPE_CHECKING:
    from presist.mapping.persistent_map import PersistentMap

    from .localize import LocalizeConfig, QueryHook


def add_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("PROSAC, ExMaps (the anchor) and robustness")
    g.add_argument("--sampler", choices=SAMPLERS, default="uniform",
                   help="prosac: RANSAC's samples drawn in order of --quality (PROSAC, Chum & Matas 2005, with its "
                        "non-randomness + maximality stopping rule); uniform: plain RANSAC (default)")
    g.add_argument("--quality", choices=QUALITIES, default="survival",
                   help="PROSAC's order: the survival S(t) of each match's point (the map's filters), ExMaps' "
                        "visibility score (its observations, each 0.5^(age / --t-half)), or both (their product); "
                        "with --update, exmaps adds each localized query's inliers as observations (ExMaps' live "
                        "model, logged to --evidence)")
    g.add_argument("--prosac-stop", choices=("subset", "all"), default="subset",
                   help="PROSAC's stopping rule: subset (its own: non-randomness + maximality on the top n*, as "
                        "ExMaps and OpenCV run it) or all (RANSAC's adaptive rule on every correspondence: the order "
                        "only decides which samples come first)")
    g.add_argument("--t-half", type=float, default=1.0, metavar="DAYS",
                   help="ExMaps' half-life in days (1: the paper's one session)")
    g.add_argument("--prune-min-kept", type=int, default=0, metavar="N",
                   help="fewer than N matches survive pruning: prune nothing for that query and order all of them "
                        "by --quality with PROSAC instead (default 0: always prune)")
    g.add_argument("--retry-unpruned", action="store_true",
                   help="when pruned RANSAC hits --max-iterations or finds no pose, run it again on every match "
                        "(the result with more inliers is kept; iterations and time are the sum)")


def apply(args: argparse.Namespace, conf: LocalizeConfig) -> LocalizeConfig:
    """These options into ``conf`` (validated as every config is)."""
    from .exmaps import ExMapsConfig

    return dataclasses.replace(
        conf,
        ransac=dataclasses.replace(conf.ransac, sampler=getattr(args, "sampler", "uniform"),
                                   prosac_stop=getattr(args, "prosac_stop", "subset")),
        prune=dataclasses.replace(conf.prune, min_kept=int(getattr(args, "prune_min_kept", 0))),
        quality=getattr(args, "quality", "survival"),
        exmaps=ExMapsConfig(t_half_days=float(getattr(args, "t_half", 1.0))),
        retry_unpruned=bool(getattr(args, "retry_unpruned", False)),
    )


def updater(args: argparse.Namespace, conf: LocalizeConfig) -> Callable[[PersistentMap], QueryHook] | None:
    """``--update`` with ``--sampler prosac --quality exmaps``: ExMaps' live-model hook (None otherwise,
    and the filters' evidence loop takes ``--update``)."""
    from .exmaps_update import exmaps_updater_from_args

    return exmaps_updater_from_args(args, conf)
