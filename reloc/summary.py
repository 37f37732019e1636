"""Reading results.jsonl files and summarizing them per method: the numbers and tables every
report shows (``presist report``'s report.json / report.md / report.html, the demo's table).

Per method (the ``method`` field of each line, i.e. ``presist localize --name``):
``inlier_ratio`` and ``iterations`` are means over queries (queries without a value, e.g. no
correspondence at all or an estimator that does not count iterations, are left out of that mean),
``t_err_m`` and ``r_err_deg`` are medians over the queries that were localized and have ground
truth (``t_err_max`` / ``r_err_max`` their worst), ``localized`` is the fraction of queries with a pose, ``query_time_s`` the mean per-query
time (matching + pruning + RANSAC) and ``st_time_s`` the map's S_T aggregation time.
``iterations_median`` is the median beside the mean (a few hard queries set the mean);
``iterations_gmean`` the geometric mean and, per method against the ``none`` baseline on the same
queries, ``iterations_more`` / ``iterations_fewer`` the number of queries that needed more / fewer
iterations than without pruning (:func:`iteration_stats`, the "Hard queries" table).

``map`` is the quality of the map the method's queries were localized against (``map_quality``):
how it was posed (sfm / known) and its camera-centre and rotation errors against the ground
truth after the Sim3, from the results lines' ``map_alignment`` (written by ``presist
localize``) or else the ``map.json`` at their ``map`` path. A pose error can never be better
than the map's own, so a bent map shows in the table next to the pose errors.
"""
from __future__ import annotations

import json
import math
import os
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

REQUIRED = ("image", "method", "success")


class ResultsFileError(ValueError):
    pass


def read_results(paths: list[str | os.PathLike]) -> list[dict[str, Any]]:
    """Lines of every file; a later line for the same (method, image) replaces an earlier one."""
    rows: dict[tuple[str, str], dict[str, Any]] = {}
    for p in paths:
        p = Path(p)
        if not p.is_file():
            raise ResultsFileError(f"{p}: no such results file (expected the --out of presist localize)")
        for lineno, line in enumerate(p.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError as e:
                raise ResultsFileError(f"{p}:{lineno}: not valid JSON ({e.msg})") from None
            missing = [k for k in REQUIRED if k not in row] if isinstance(row, dict) else list(REQUIRED)
            if missing:
                raise ResultsFileError(f"{p}:{lineno}: missing field(s) {missing} (not a presist results line?)")
            rows[(str(row["method"]), str(row["image"]))] = row
    return list(rows.values())


def _num(v: Any) -> float | None:
    if v is None or isinstance(v, bool):
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _mean(vals: list[float | None]) -> float | None:
    v = [x for x in vals if x is not None]
    return float(np.mean(v)) if v else None


def _max(vals: list[float | None]) -> float | None:
    v = [x for x in vals if x is not None]
    return float(max(v)) if v else None


def _median(vals: list[float | None]) -> float | None:
    v = [x for x in vals if x is not None]
    return float(np.median(v)) if v else None


def map_quality(alignment: dict[str, Any] | None, poses: str | None = None,
                path: str | None = None) -> dict[str, Any] | None:
    """The few numbers of map.json's ``alignment`` a report shows (None without an alignment)."""
    if not isinstance(alignment, dict) or not alignment.get("aligned"):
        return None
    keys = ("num_images", "center_error_median", "center_error_max", "center_error_median_rel",
            "rotation_error_median_deg", "rotation_error_max_deg", "gt_extent")
    return {"path": path, "poses": poses, **{k: alignment.get(k) for k in keys}}


def _map_of(rs: list[dict[str, Any]]) -> dict[str, Any] | None:
    for r in rs:
        q = r.get("map_alignment")
        if isinstance(q, dict):
            return q
    for r in rs:
        p = r.get("map")
        if isinstance(p, str):
            try:
                meta = json.loads((Path(p) / "map.json").read_text())
            except (OSError, json.JSONDecodeError):
                continue
            return map_quality(meta.get("alignment"), meta.get("poses"), p)
    return None


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    by_method: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        by_method[str(r["method"])].append(r)
    methods: dict[str, Any] = {}
    for name, rs in by_method.items():
        ok = [r for r in rs if r.get("success")]
        methods[name] = {
            "st_time_s": _median([_num(r.get("st_time_s")) for r in rs]),
            "query_time_s": _mean([_num(r.get("time_s")) for r in rs]),
            "inlier_ratio": _mean([_num(r.get("inlier_ratio")) for r in rs]),
            "iterations": _mean([_num(r.get("iterations")) for r in rs]),
            "iterations_median": _median([_num(r.get("iterations")) for r in rs]),
            "t_err_m": _median([_num(r.get("t_err")) for r in ok]),
            "r_err_deg": _median([_num(r.get("r_err_deg")) for r in ok]),
            # The tail the medians hide: a PROSAC that stops on a wrong pose still counts as localized.
            "t_err_max": _max([_num(r.get("t_err")) for r in ok]),
            "r_err_max": _max([_num(r.get("r_err_deg")) for r in ok]),
            "localized": len(ok) / len(rs) if rs else 0.0,
            "n_queries": len(rs),
            "n_matches": _mean([_num(r.get("n_matches")) for r in rs]),
            "n_kept": _mean([_num(r.get("n_kept")) for r in rs]),
            "time_match_s": _mean([_num(r.get("time_match_s")) for r in rs]),
            "time_prune_s": _mean([_num(r.get("time_prune_s")) for r in rs]),
            "time_ransac_s": _mean([_num(r.get("time_ransac_s")) for r in rs]),
            "map": _map_of(rs),
            "latency": latency_stats(rs),
        }
    for name, st in iteration_stats(rows).items():
        methods[name].update(st)
    per_query = sorted(rows, key=lambda r: (str(r["method"]), _num(r.get("time")) or 0.0, str(r["image"])))
    return {"methods": methods, "per_query": per_query}


BASELINE = "none"


def _gmean(vals: list[float]) -> float | None:
    v = np.asarray([x for x in vals if x is not None], dtype=np.float64)
    return float(np.exp(np.log(np.maximum(v, 1.0)).mean())) if v.size else None


def iteration_stats(rows: list[dict[str, Any]], baseline: str = BASELINE) -> dict[str, dict[str, Any]]:
    """Per method: the geometric mean and maximum of RANSAC iterations, and -- on the queries the
    ``baseline`` method also ran -- how many needed more / fewer / as many iterations as there."""
    by_method: dict[str, dict[str, float]] = defaultdict(dict)
    for r in rows:
        it = _num(r.get("iterations"))
        if it is not None:
            by_method[str(r["method"])][str(r["image"])] = it
    base = by_method.get(baseline, {})
    out: dict[str, dict[str, Any]] = {}
    for name in {str(r["method"]) for r in rows}:
        its = by_method.get(name, {})
        both = [k for k in its if k in base]
        out[name] = {
            "iterations_gmean": _gmean(list(its.values())),
            "iterations_max": max(its.values()) if its else None,
            "iterations_more": sum(its[k] > base[k] for k in both) if base else None,
            "iterations_fewer": sum(its[k] < base[k] for k in both) if base else None,
            "iterations_paired": len(both) if base else None,
        }
    return out


ANCHOR = "exmaps"
# Rows that read ground truth (a prior from the true lifetimes, the existence bound): never "presist's best".
GROUND_TRUTH_PREFIXES = ("oracle", "existence")
ANCHOR_MEASURES = (  # (key, label, higher is better, format, scale, unit)
    ("inlier_ratio", "inliers %", True, ".2f", 100.0, ""),
    ("iterations", "RANSAC iterations, mean", False, ".0f", 1.0, ""),
    ("iterations_gmean", "RANSAC iterations, geometric mean", False, ".1f", 1.0, ""),
    ("iterations_median", "RANSAC iterations, median", False, ".0f", 1.0, ""),
    ("t_err_m", "t err, median", False, ".1f", 100.0, " cm"),
    ("t_err_max", "t err, worst", False, ".1f", 100.0, " cm"),
    ("r_err_deg", "R err, median", False, ".2f", 1.0, "°"),
    ("localized", "localized", True, ".0f", 100.0, " %"),
)


def anchor_comparison(methods: dict[str, Any], anchor: str = ANCHOR, baseline: str = BASELINE) -> dict[str, Any] | None:
    """presist's rows against the anchor (ExMaps) on each measure: the best presist row there (no
    ground-truth row, not the unpruned baseline) and whether it is ahead; and the rows ahead of the
    anchor on inlier ratio and mean iterations at equal or better median pose errors. None without
    an anchor row."""
    if anchor not in methods:
        return None
    ours = {n: m for n, m in methods.items()
            if n not in (anchor, baseline) and not n.startswith(GROUND_TRUTH_PREFIXES)}
    a = methods[anchor]
    measures = []
    for key, label, higher, spec, scale, _ in ANCHOR_MEASURES:
        vals = {n: m.get(key) for n, m in ours.items() if m.get(key) is not None}
        if a.get(key) is None or not vals:
            continue
        best = (max if higher else min)(vals, key=lambda n: vals[n])
        diff = vals[best] - a[key]
        # Equal at the precision shown is a tie (0.0191 vs 0.0193 m both read 1.9 cm).
        tie = format(vals[best] * scale, spec) == format(a[key] * scale, spec)
        measures.append({"key": key, "label": label, "anchor": a[key], "best": best, "value": vals[best],
                         "ahead": not tie and ((diff > 0) if higher else (diff < 0)), "tie": tie})

    def no_worse(m: dict[str, Any], key: str) -> bool:
        return m.get(key) is not None and a.get(key) is not None and m[key] <= a[key]

    ahead = [n for n, m in ours.items()
             if (m.get("inlier_ratio") or 0) > (a.get("inlier_ratio") or 0)
             and m.get("iterations") is not None and a.get("iterations") is not None and m["iterations"] < a["iterations"]
             and no_worse(m, "t_err_m") and no_worse(m, "r_err_deg")]
    return {"anchor": anchor, "measures": measures, "ahead_on_inliers_and_iterations": ahead}


def anchor_markdown(methods: dict[str, Any], anchor: str = ANCHOR) -> str:
    """The comparison above as text: where presist's best row is ahead of the anchor and where not."""
    cmp_ = anchor_comparison(methods, anchor)
    if cmp_ is None:
        return ""
    fmt = {k: (f, sc, u) for k, _, _, f, sc, u in ANCHOR_MEASURES}
    lines = [f"| measure | `{anchor}` | best presist row there | presist |", "|---|---|---|---|"]
    for m in cmp_["measures"]:
        f, sc, u = fmt[m["key"]]
        verdict = "tie" if m["tie"] else ("ahead" if m["ahead"] else f"**behind**: `{anchor}` wins")
        lines.append(f"| {m['label']} | {format(m['anchor'] * sc, f)}{u} | `{m['best']}` {format(m['value'] * sc, f)}{u} "
                     f"| {verdict} |")
    rows = cmp_["ahead_on_inliers_and_iterations"]
    lines += ["", ("Ahead of `" + anchor + "` on both inlier ratio and mean iterations at equal or better median "
                   "pose errors: " + ", ".join(f"`{n}`" for n in rows) + ".") if rows else
              (f"No presist row is ahead of `{anchor}` on both inlier ratio and mean RANSAC iterations at equal "
               "or better median pose errors (ground-truth rows left out)."),
              ""]
    return "\n".join(lines)


HARD_COLUMNS = ("Filtering", "Iter. mean", "Iter. gmean", "Iter. med.", "Iter. max", f"more than {BASELINE}",
                f"fewer than {BASELINE}")


def hard_queries_table(methods: dict[str, Any]) -> str:
    """Markdown: the iteration statistics that the mean hides (a few hard queries set it)."""
    lines = ["| " + " | ".join(HARD_COLUMNS) + " |", "|" + "---|" * len(HARD_COLUMNS)]
    for name, m in methods.items():
        paired = m.get("iterations_paired")

        def count(k: str) -> str:
            v = m.get(k)
            return "—" if v is None or not paired else f"{v} / {paired}"

        lines.append("| " + " | ".join([
            name, _fmt(m.get("iterations"), ".0f"), _fmt(m.get("iterations_gmean"), ".1f"),
            _fmt(m.get("iterations_median"), ".0f"), _fmt(m.get("iterations_max"), ".0f"),
            count("iterations_more"), count("iterations_fewer")]) + " |")
    return "\n".join(lines)


def time_stats(vals: list[float | None]) -> dict[str, Any] | None:
    """median, p90, p99, max, mean and n of per-query times (seconds); None without any."""
    v = np.array([x for x in vals if x is not None], dtype=np.float64)
    if not v.size:
        return None
    p50, p90, p99 = np.percentile(v, [50, 90, 99])
    return {"median": float(p50), "p90": float(p90), "p99": float(p99), "max": float(v.max()),
            "mean": float(v.mean()), "n": int(v.size)}


def latency_stats(rs: list[dict[str, Any]]) -> dict[str, Any]:
    """Query latency of one method: the first query of each run (``run_query`` 0: right after the map
    was loaded) apart from the rest, whose time (matching + pruning + RANSAC) and matching time get
    median / p90 / p99 / max; and the map load time (``map_load.total_s`` of each run's first line).
    Lines without ``run_query`` (older files): the method's earliest query is its first."""
    if any(r.get("run_query") is not None for r in rs):
        first = [r for r in rs if r.get("run_query") == 0]
    else:
        first = sorted(rs, key=lambda r: (_num(r.get("time")) or 0.0, str(r["image"])))[:1]
    ids = {id(r) for r in first}
    rest = [r for r in rs if id(r) not in ids]
    loads = [r["map_load"] for r in first if isinstance(r.get("map_load"), dict)]
    index = next((ld.get("index") for ld in reversed(loads) if isinstance(ld.get("index"), dict)), None)
    return {
        "query_s": time_stats([_num(r.get("time_s")) for r in rest]),
        "match_s": time_stats([_num(r.get("time_match_s")) for r in rest]),
        "first_query_s": _median([_num(r.get("time_s")) for r in first]),
        "first_match_s": _median([_num(r.get("time_match_s")) for r in first]),
        "runs": len(first),
        "map_load_s": _median([_num(ld.get("total_s")) for ld in loads]),
        "map_read_s": _median([_num(ld.get("read_s")) for ld in loads]),
        "index": None if index is None else {k: index.get(k) for k in ("source", "time_s", "build_s", "mmap", "note")},
        "search": next((ld.get("search") for ld in reversed(loads) if ld.get("search")), None),
    }


def _fmt(v: float | None, spec: str, scale: float = 1.0) -> str:
    return "—" if v is None else format(v * scale, spec)


COLUMNS = ("Filtering", "S_T time", "Query time", "Inl. %", "Iter.", "Iter. med.", "t", "R", "Localized", "Queries",
           "Map c. med / max", "Map R med / max")


def _map_cells(q: dict[str, Any] | None) -> list[str]:
    if not q or q.get("center_error_median") is None:
        return ["—", "—"]
    c = f"{q['center_error_median']:.3f} / {q['center_error_max']:.3f}"
    if q.get("center_error_median_rel") is not None:
        c += f" ({100 * q['center_error_median_rel']:.2f} %)"
    r = f"{q['rotation_error_median_deg']:.2f}° / {q['rotation_error_max_deg']:.2f}°"
    return [c, r]


def table_rows(methods: dict[str, Any]) -> list[list[str]]:
    out = []
    for name, m in methods.items():
        out.append(
            [
                name,
                _fmt(m["st_time_s"], ".2f") + (" s" if m["st_time_s"] is not None else ""),
                _fmt(m["query_time_s"], ".1f", 1e3) + (" ms" if m["query_time_s"] is not None else ""),
                _fmt(m["inlier_ratio"], ".2f", 100.0),
                _fmt(m["iterations"], ".0f"),
                _fmt(m.get("iterations_median"), ".0f"),
                _fmt(m["t_err_m"], ".3f"),
                _fmt(m["r_err_deg"], ".2f") + ("°" if m["r_err_deg"] is not None else ""),
                _fmt(m["localized"], ".0f", 100.0) + " %",
                str(m["n_queries"]),
                *_map_cells(m.get("map")),
            ]
        )
    return out


LATENCY_COLUMNS = ("Filtering", "Search", "Map load", "First query", "Median", "p90", "p99", "Max",
                   "Match med. / p99", "Queries")


def _ms(v: float | None) -> str:
    return "—" if v is None else f"{v * 1e3:.1f} ms"


def latency_rows(methods: dict[str, Any]) -> list[list[str]]:
    """One row per method: map load, first query, then median / p90 / p99 / max of the rest."""
    out = []
    for name, m in methods.items():
        lat = m.get("latency") or {}
        q = lat.get("query_s") or {}
        mt = lat.get("match_s") or {}
        load = lat.get("map_load_s")
        idx = lat.get("index") or {}
        load_s = "—" if load is None else f"{load:.2f} s"
        if idx.get("source") in ("rebuilt", "built"):
            load_s += f" (index {idx['source']})"
        out.append([name, str(lat.get("search") or "—"), load_s, _ms(lat.get("first_query_s")), _ms(q.get("median")),
                    _ms(q.get("p90")), _ms(q.get("p99")), _ms(q.get("max")),
                    f"{_ms(mt.get('median'))} / {_ms(mt.get('p99'))}" if mt else "—",
                    f"{q.get('n', 0)} + {lat.get('runs', 0)} first"])
    return out


LATENCY_NOTE = ("Query time is matching + pruning + RANSAC (query SIFT apart). First query: the first query "
                "of each run, right after the map was loaded (median over runs), apart from the rest; median, "
                "p90, p99 and max are over the rest. Map load: reading MAPDIR plus opening the search index "
                "(the saved HNSW graph, memory-mapped) and building the retrieval index, before any query.")


def latency_markdown_table(methods: dict[str, Any]) -> str:
    lines = ["| " + " | ".join(LATENCY_COLUMNS) + " |", "|" + "---|" * len(LATENCY_COLUMNS)]
    lines += ["| " + " | ".join(r) + " |" for r in latency_rows(methods)]
    return "\n".join(lines)


def markdown_table(methods: dict[str, Any]) -> str:
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(r) + " |" for r in table_rows(methods)]
    return "\n".join(lines)


def text_table(methods: dict[str, Any]) -> str:
    return _text(list(COLUMNS), table_rows(methods))


def latency_text_table(methods: dict[str, Any]) -> str:
    return _text(list(LATENCY_COLUMNS), latency_rows(methods))


def _text(columns: list[str], body: list[list[str]]) -> str:
    rows = [columns] + body
    widths = [max(len(r[i]) for r in rows) for i in range(len(columns))]

    def fmt(r: list[str]) -> str:
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))

    return "\n".join([fmt(rows[0]), "  ".join("-" * w for w in widths)] + [fmt(r) for r in rows[1:]])


def series_vs_days(rows: list[dict[str, Any]], key: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per method: x = mean days since mapping of each query session, y = mean of key there."""
    acc: dict[str, dict[str, list[tuple[float, float]]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        d, v = _num(r.get("days_since_map")), _num(r.get(key))
        if d is None or v is None:
            continue
        acc[str(r["method"])][str(r.get("session", ""))].append((d, v))
    out = {}
    for name, sessions in acc.items():
        pts = sorted((float(np.mean([a for a, _ in p])), float(np.mean([b for _, b in p]))) for p in sessions.values())
        out[name] = (np.array([a for a, _ in pts]), np.array([b for _, b in pts]))
    return out


