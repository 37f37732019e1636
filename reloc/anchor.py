"""The demo's anchor rows: ExMaps and PROSAC ordering, on the same queries as every other row.

``presist demo`` runs them after the evidence rows, on the same maps and cached query features:

* ``exmaps``: ExMaps (``reloc.exmaps``), the system a user would pick instead: nothing pruned,
  PROSAC ordered by its visibility score (the map's observations, each ``0.5 ** (age / 1 day)``),
  with its live model (``reloc.exmaps_update``: every localized query's inliers become observations;
  log in ``OUT/evidence/exmaps.jsonl``);
* ``vis-prosac``: nothing pruned, PROSAC ordered by the survival S(t) of PreSIST-Vis' map (the best
  offline prior);
* ``vis+prosac``: pruned at 0.25 with PreSIST-Vis, the survivors ordered by S(t);
* ``vis+exmaps``: pruned at 0.25 with PreSIST-Vis, the survivors ordered by S(t) times ExMaps' score
  (map observations only: no live model).
"""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

ROWS: dict[str, tuple[str, dict[str, Any]]] = {  # row -> (which demo map, what differs from the defaults)
    "exmaps": ("table", {"prune": {"enabled": False}, "quality": "exmaps"}),
    "vis-prosac": ("vis", {"prune": {"enabled": False}, "quality": "survival"}),
    "vis+prosac": ("vis", {"prune": {"threshold": 0.25}, "quality": "survival"}),
    "vis+exmaps": ("vis", {"prune": {"threshold": 0.25}, "quality": "both"}),
}
ANCHOR_METHODS = tuple(ROWS)


def anchor_configs(seed: int) -> dict[str, tuple[str, dict[str, Any]]]:
    """Row name -> (which demo map, its LocalizeConfig as a dict)."""
    return {name: (src, {**c, "name": name, "seed": seed, "ransac": {"seed": seed, "sampler": "prosac"},
                         "departed": True}) for name, (src, c) in ROWS.items()}


def run_anchor_rows(out: Path, ds_dir: Path, maps: dict[str, Path], seed: int,
                    stage: Callable[[str, list[Path], Callable[[], None]], None]) -> dict[str, Path]:
    """Localize the demo's queries for the anchor rows (its maps, its query features)."""
    from .exmaps_update import ExMapsUpdater
    from .localize import LocalizeConfig
    from .results import localize_to_file

    results = {m: out / "results" / f"{m}.jsonl" for m in ANCHOR_METHODS}
    live_log = out / "evidence" / "exmaps.jsonl"
    for name, (src, c) in anchor_configs(seed).items():
        conf = LocalizeConfig.from_dict(c)
        hook = (lambda pmap: ExMapsUpdater(pmap, live_log)) if name == "exmaps" else None
        outputs = [results[name]] + ([live_log] if name == "exmaps" else [])

        def go(src: str = src, conf: LocalizeConfig = conf, name: str = name, hook=hook) -> None:
            results[name].parent.mkdir(parents=True, exist_ok=True)
            localize_to_file(maps[src], ds_dir, results[name], conf, feature_cache=out / "query_features",
                             evidence=hook)

        stage(f"localize_{name}", outputs, go)
    return results
