"""``presist sweep MAPDIR DATASET --thresholds 0.05,0.1,0.25,0.5,0.75 --out DIR``: the survival
threshold chosen by measurement.

Localizes the dataset's queries once per threshold (and once without pruning, the baseline),
each into ``DIR/results/<method>.jsonl`` (``presist localize``'s results files, resumed on a
rerun), with the query SIFT extracted once (``DIR/query_features``, or ``--feature-cache``); then
writes::

    DIR/sweep.json   per threshold: inlier %, RANSAC iterations (mean, median, geometric mean,
                     queries with more / fewer than without pruning), t and R errors (medians over
                     the localized queries), localized share, correspondences kept, query time
    DIR/sweep.md     the same as a table
    DIR/sweep.png    inlier %, iterations, pose errors and localized share against the threshold

The numbers are ``presist report``'s (``reloc.summary``), so a sweep row and a report row of the
same configuration agree.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from presist.persistence.atomic import atomic_write_bytes, atomic_write_text

KEYS = ("inlier_ratio", "iterations", "iterations_median", "iterations_gmean", "iterations_max", "iterations_more",
        "iterations_fewer", "t_err_m", "r_err_deg", "localized", "n_queries", "n_kept", "query_time_s")


class SweepError(ValueError):
    pass


def parse_thresholds(text: str) -> list[float]:
    try:
        vals = [float(v) for v in text.replace(" ", "").split(",") if v]
    except ValueError:
        raise SweepError(f"--thresholds: expected comma-separated numbers in [0, 1], got {text!r}") from None
    if not vals:
        raise SweepError("--thresholds: give at least one threshold, e.g. 0.05,0.1,0.25,0.5,0.75")
    bad = [v for v in vals if not 0.0 <= v <= 1.0]
    if bad:
        raise SweepError(f"--thresholds: survival thresholds are probabilities in [0, 1], got {bad}")
    return sorted(dict.fromkeys(vals))


def sweep(map_dir: str | os.PathLike, dataset: str | os.PathLike, thresholds: list[float], out: str | os.PathLike,
          baseline: bool = True, feature_cache: str | os.PathLike | None = None, seed: int = 0,
          departed: bool = False, workers: int = 1, progress: bool | None = None,
          command: str | None = None) -> dict[str, Any]:
    """Localize at every threshold (+ the unpruned baseline) into ``out``; returns sweep.json's dict."""
    from presist.mapping.dataset import load
    from presist.mapping.persistent_map import PersistentMap

    from .localize import LocalizeConfig
    from .pruning import PruneConfig
    from .ransac import RansacConfig
    from .results import localize_to_file
    from .summary import read_results, summarize

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pmap = PersistentMap.load(map_dir)
    ds = load(dataset)
    cache = Path(feature_cache) if feature_cache is not None else out / "query_features"
    plans: list[tuple[float | None, LocalizeConfig]] = []
    if baseline:
        plans.append((None, LocalizeConfig(name="none", seed=seed, prune=PruneConfig(enabled=False),
                                           ransac=RansacConfig(seed=seed), departed=departed)))
    for thr in thresholds:
        plans.append((thr, LocalizeConfig(name=f"prune@{thr:g}", seed=seed, prune=PruneConfig(threshold=thr),
                                          ransac=RansacConfig(seed=seed), departed=departed)))
    files = []
    for thr, conf in plans:
        path = out / "results" / f"{conf.method}.jsonl"
        localize_to_file(pmap, ds, path, conf, feature_cache=cache, progress=progress, workers=workers)
        files.append(path)
    methods = summarize(read_results(files))["methods"]
    rows = []
    for thr, conf in plans:
        m = methods[conf.method]
        rows.append({"threshold": thr, "method": conf.method, **{k: m.get(k) for k in KEYS}})
    doc = {"format": "presist-sweep", "version": 1, "command": command, "map": str(Path(map_dir)),
           "dataset": str(Path(dataset)), "thresholds": thresholds, "rows": rows,
           "results": [str(p) for p in files]}
    atomic_write_text(out / "sweep.json", json.dumps(doc, indent=2) + "\n")
    atomic_write_text(out / "sweep.md", markdown(doc) + "\n")
    if plot(doc, out / "sweep.png"):
        doc["plot"] = "sweep.png"
    return doc


def _f(v: Any, spec: str, scale: float = 1.0) -> str:
    return "—" if v is None else format(v * scale, spec)


def markdown(doc: dict[str, Any]) -> str:
    lines = ["| threshold | inliers % | iterations mean / median / gmean | more / fewer than none | t err | R err | "
             "localized | kept | query time |", "|---|---|---|---|---|---|---|---|---|"]
    for r in doc["rows"]:
        thr = "none (no pruning)" if r["threshold"] is None else f"{r['threshold']:g}"
        counts = "—" if r["threshold"] is None or r.get("iterations_more") is None else \
            f"{r['iterations_more']} / {r['iterations_fewer']}"
        lines.append(
            f"| {thr} | {_f(r['inlier_ratio'], '.2f', 100)} | {_f(r['iterations'], '.0f')} / "
            f"{_f(r['iterations_median'], '.0f')} / {_f(r['iterations_gmean'], '.1f')} | {counts} | "
            f"{_f(r['t_err_m'], '.1f', 100)} cm | {_f(r['r_err_deg'], '.2f')}° | {_f(r['localized'], '.0f', 100)} % | "
            f"{_f(r['n_kept'], '.0f')} | {_f(r['query_time_s'], '.0f', 1e3)} ms |")
    return "\n".join(lines)


def plot(doc: dict[str, Any], path: Path) -> bool:
    rows = [r for r in doc["rows"] if r["threshold"] is not None]
    if not rows:
        return False
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    base = next((r for r in doc["rows"] if r["threshold"] is None), None)
    x = [r["threshold"] for r in rows]
    panels = (("inlier_ratio", "inlier ratio (%)", 100.0), ("iterations", "RANSAC iterations (mean)", 1.0),
              ("iterations_gmean", "RANSAC iterations (geometric mean)", 1.0), ("t_err_m", "median t error (cm)", 100.0),
              ("r_err_deg", "median R error (°)", 1.0), ("localized", "localized (%)", 100.0))
    fig, axes = plt.subplots(2, 3, figsize=(11.0, 6.0), dpi=100)
    for ax, (key, label, scale) in zip(axes.ravel(), panels):
        y = [None if r[key] is None else r[key] * scale for r in rows]
        ax.plot(x, [float("nan") if v is None else v for v in y], marker="o", label="pruned at threshold")
        if base is not None and base[key] is not None:
            ax.axhline(base[key] * scale, color="grey", ls="--", label="no pruning")
        ax.set_xlabel("survival threshold")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(f"presist sweep: {Path(doc['map']).name} on {Path(doc['dataset']).name}", fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return True


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("map", metavar="MAPDIR", help="map directory from presist map")
    parser.add_argument("dataset", metavar="DATASET", help="dataset whose role 'query' images are localized")
    parser.add_argument("--thresholds", default="0.05,0.1,0.25,0.5,0.75",
                        help="comma-separated survival thresholds (default 0.05,0.1,0.25,0.5,0.75)")
    parser.add_argument("--out", required=True, help="sweep directory: results/, sweep.json, sweep.md, sweep.png")
    parser.add_argument("--no-baseline", action="store_true", help="skip the unpruned baseline run ('none')")
    parser.add_argument("--feature-cache", metavar="DIR", help="query SIFT cache (default OUT/query_features)")
    parser.add_argument("--seed", type=int, default=0, help="seed of RANSAC's samples (0), the same for every threshold")
    parser.add_argument("--workers", type=int, default=1, help="localize in N processes (results identical to serial)")
    parser.add_argument("--departed", action="store_true",
                        help="synthetic stores: add the ground-truth share of correspondences on departed objects")


def run(args: argparse.Namespace) -> int:
    from presist.mapping.dataset import DatasetError

    try:
        thresholds = parse_thresholds(args.thresholds)
        if args.workers < 1:
            raise SweepError(f"--workers: must be >= 1, got {args.workers}")
        doc = sweep(args.map, args.dataset, thresholds, args.out, baseline=not args.no_baseline,
                    feature_cache=args.feature_cache, seed=args.seed, departed=args.departed, workers=args.workers,
                    command=f"presist sweep {args.map} {args.dataset} --thresholds {args.thresholds} --out {args.out}")
    except (SweepError, DatasetError, ValueError) as e:
        if getattr(args, "verbose", False):
            raise
        print(f"presist sweep: {e}", file=sys.stderr)
        return 2
    print(markdown(doc))
    print(f"sweep: {len(doc['rows'])} runs -> {Path(args.out) / 'sweep.json'}, sweep.md, sweep.png")
    return 0


def main(argv: list[str] | None = None) -> int:
    from presist.mapping.stage_cli import stage_main

    return stage_main(sys.modules[__name__], "sweep", argv)


if __name__ == "__main__":
    raise SystemExit(main())
