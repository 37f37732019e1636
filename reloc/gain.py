"""The demo's evidence rows and the achievable-gain table.

Rows (``presist demo``): ``table+evidence`` / ``oracle+evidence`` = pruning at 0.25 with the
table / oracle prior while every localized query's detections and misses update the filters
(``localize --update``; logs in ``OUT/evidence/``); ``existence`` = the upper bound that prunes
exactly the points whose object has left by the query time (ground truth, labelled as such).

Gain table: per day (round(days since map)), each method's mean inlier ratio and RANSAC
iterations, and the share of the achievable gain it captures,
``share = (method - none) / (existence - none)`` (for iterations with the sign of a decrease);
undefined (—) when existence gains nothing on that day. With the ground-truth ``departed`` field
of the results lines (reloc.departed; the demo's synthetic store), also each method's mean share
of correspondences on objects gone by the query time: of those given to RANSAC (after pruning)
and of its inliers, with the mean count of such correspondences per query.
"""
from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from presist.persistence.atomic import atomic_write_text

EVIDENCE_METHODS = ("table+evidence", "oracle+evidence", "existence")


def run_evidence_rows(out: Path, ds_dir: Path, maps: dict[str, Path], seed: int,
                      stage: Callable[[str, list[Path], Callable[[], None]], None],
                      log: Callable[[str], None] = print) -> dict[str, Path]:
    """Localize the demo's queries for the three rows (reusing its query features and maps);
    then ``eval-map`` of both evidence logs into OUT/eval_map_{table,oracle}/."""
    from presist.mapping import PersistentMap
    from presist.mapping.dataset import load

    from .eval_map import evaluate_map, markdown, plot_reliability
    from .evidence import EvidenceUpdater, existence_map
    from .localize import LocalizeConfig
    from .pruning import PruneConfig
    from .ransac import RansacConfig
    from .results import localize_to_file

    results = {m: out / "results" / f"{m}.jsonl" for m in EVIDENCE_METHODS}
    logs = {src: out / "evidence" / f"{src}.jsonl" for src in ("table", "oracle")}
    cache = out / "query_features"
    for src in ("table", "oracle"):
        method = f"{src}+evidence"
        conf = LocalizeConfig(name=method, seed=seed, prune=PruneConfig(threshold=0.25), ransac=RansacConfig(seed=seed),
                              departed=True)

        def go(src: str = src, conf: LocalizeConfig = conf, method: str = method) -> None:
            results[method].parent.mkdir(parents=True, exist_ok=True)
            localize_to_file(maps[src], ds_dir, results[method], conf, feature_cache=cache,
                             evidence=lambda pmap, src=src: EvidenceUpdater(pmap, logs[src]))

        stage(f"localize_{method}", [results[method], logs[src]], go)

    def go_existence() -> None:
        ds = load(ds_dir)
        pmap = existence_map(PersistentMap.load(maps["table"]), ds)
        conf = LocalizeConfig(name="existence", seed=seed, prune=PruneConfig(threshold=0.5), ransac=RansacConfig(seed=seed),
                              departed=True)
        localize_to_file(pmap, ds, results["existence"], conf, feature_cache=cache)

    stage("localize_existence", [results["existence"]], go_existence)

    for src in ("table", "oracle"):
        d = out / f"eval_map_{src}"

        def go_eval(src: str = src, d: Path = d) -> None:
            doc = evaluate_map(PersistentMap.load(maps[src]), load(ds_dir), logs[src])
            atomic_write_text(d / "eval_map.json", json.dumps(doc, indent=2) + "\n")
            atomic_write_text(d / "eval_map.md", markdown(doc))
            plot_reliability(doc, d / "eval_map_reliability.png", f"demo, {src} prior")
            p, e = doc["prior"], doc["evidence"]
            log(f"  eval-map [{src}]: MAE {p['mae']:.3f} -> {e['mae']:.3f}, bacc "
                f"{p['bacc'] or float('nan'):.3f} -> {e['bacc'] or float('nan'):.3f} (prior -> with evidence)")

        stage(f"eval_map_{src}", [d / "eval_map.json"], go_eval)
    return results


def _share(v: float | None, none: float | None, best: float | None) -> float | None:
    if v is None or none is None or best is None or abs(best - none) < 1e-12:
        return None
    return (v - none) / (best - none) + 0.0  # + 0.0: no "-0 %" for the baseline itself


def gain_table(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per day and overall: mean inlier ratio / iterations per method and their gain shares, and the
    iteration statistics a mean hides (geometric mean, queries with more / fewer than ``none``)."""
    from .summary import iteration_stats

    groups: dict[str, dict[str, list[dict[str, Any]]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        day = r.get("days_since_map")
        key = str(int(round(day))) if isinstance(day, (int, float)) else "?"
        groups[key][str(r["method"])].append(r)
        groups["all"][str(r["method"])].append(r)

    def mean(rs: list[dict[str, Any]], k: str, sub: str | None = None) -> float | None:
        vals = [r.get(k) for r in rs] if sub is None else [(r.get(k) or {}).get(sub) for r in rs]
        v = [float(x) for x in vals if isinstance(x, (int, float))]
        return float(np.mean(v)) if v else None

    out: dict[str, Any] = {}
    for g, by_m in groups.items():
        stats = {m: {"inlier_ratio": mean(rs, "inlier_ratio"), "iterations": mean(rs, "iterations"),
                     "n": len(rs),
                     # Means over the queries with a defined share (a query without inliers has none).
                     "departed_kept": mean(rs, "departed", "kept"),
                     "departed_inliers": mean(rs, "departed", "inliers"),
                     "departed_n_kept": mean(rs, "departed", "n_kept")} for m, rs in by_m.items()}
        for m, st in iteration_stats([r for rs in by_m.values() for r in rs]).items():
            stats[m].update(st)
        none, best = stats.get("none"), stats.get("existence")
        for m, s in stats.items():
            s["share_inliers"] = _share(s["inlier_ratio"], none and none["inlier_ratio"], best and best["inlier_ratio"])
            s["share_iterations"] = _share(s["iterations"], none and none["iterations"], best and best["iterations"])
        out[g] = stats
    return out


def gain_markdown(table: dict[str, Any]) -> str:
    def f(v: float | None, spec: str, scale: float = 1.0) -> str:
        return "—" if v is None else format(v * scale, spec)

    methods: list[str] = []
    for stats in table.values():
        methods += [m for m in stats if m not in methods]
    head = "| day | " + " | ".join(methods) + " |"
    lines = ["Inlier ratio % (share of the achievable gain existence − none):", "", head, "|" + "---|" * (len(methods) + 1)]
    days = sorted((d for d in table if d not in ("all", "?")), key=int) + [d for d in ("?", "all") if d in table]
    for d in days:
        cells = [f"{f(table[d][m]['inlier_ratio'], '.1f', 100)} ({f(table[d][m]['share_inliers'], '.0%')})"
                 if m in table[d] else "" for m in methods]
        lines.append(f"| {d} | " + " | ".join(cells) + " |")
    lines += ["", "RANSAC iterations (share of the achievable decrease):", "", head, "|" + "---|" * (len(methods) + 1)]
    for d in days:
        cells = [f"{f(table[d][m]['iterations'], '.0f')} ({f(table[d][m]['share_iterations'], '.0%')})"
                 if m in table[d] else "" for m in methods]
        lines.append(f"| {d} | " + " | ".join(cells) + " |")
    if any(s.get("iterations_gmean") is not None for stats in table.values() for s in stats.values()):
        lines += _gmean_lines(table, methods, days, head)  # (absent from gain.json files written before it)
    if any(s.get("departed_kept") is not None for stats in table.values() for s in stats.values()):
        lines += ["", "Correspondences on objects gone by the query time (ground truth), % of those given to "
                  "RANSAC / % of its inliers (mean count per query):", "", head, "|" + "---|" * (len(methods) + 1)]
        for d in days:
            cells = [f"{f(table[d][m]['departed_kept'], '.1f', 100)} / {f(table[d][m]['departed_inliers'], '.1f', 100)} "
                     f"({f(table[d][m]['departed_n_kept'], '.0f')})" if m in table[d] else "" for m in methods]
            lines.append(f"| {d} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _gmean_lines(table: dict[str, Any], methods: list[str], days: list[str], head: str) -> list[str]:
    """The iteration statistics a mean hides: geometric mean (queries with more / fewer than none)."""
    def f(v: float | None, spec: str) -> str:
        return "—" if v is None else format(v, spec)

    lines: list[str] = []
    lines += ["", "RANSAC iterations, geometric mean (queries with more / fewer iterations than none on the same day):",
              "", head, "|" + "---|" * (len(methods) + 1)]
    for d in days:
        cells = []
        for m in methods:
            s = table[d].get(m)
            if s is None:
                cells.append("")
                continue
            counts = ("" if s.get("iterations_more") is None or m == "none"
                      else f" ({s['iterations_more']} / {s['iterations_fewer']})")
            cells.append(f"{f(s.get('iterations_gmean'), '.1f')}{counts}")
        lines.append(f"| {d} | " + " | ".join(cells) + " |")
    return lines


def write_gain(results: list[Path], out_dir: Path) -> dict[str, Any]:
    from .summary import read_results

    table = gain_table(read_results(results))
    atomic_write_text(out_dir / "gain.json", json.dumps(table, indent=2) + "\n")
    md = gain_markdown(table)
    atomic_write_text(out_dir / "gain.md", md)
    return {"table": table, "markdown": md}
