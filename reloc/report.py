"""``presist report``: summarize results.jsonl files into report.json, report.md and plots.

Per method (the ``method`` field of each line, i.e. ``presist localize --name``):
``inlier_ratio`` and ``iterations`` are means over queries (queries without a value, e.g. no
correspondence at all or an estimator that does not count iterations, are left out of that mean),
``t_err_m`` and ``r_err_deg`` are medians over the queries that were localized and have ground
truth, ``localized`` is the fraction of queries with a pose, ``query_time_s`` the mean per-query
time (matching + pruning + RANSAC) and ``st_time_s`` the map's S_T aggregation time.
``iterations_median`` is the median beside the mean (a few hard queries set the mean).

``map`` is the quality of the map the method's queries were localized against (``map_quality``):
how it was posed (sfm / known) and its camera-centre and rotation errors against the ground
truth after the Sim3, from the results lines' ``map_alignment`` (written by ``presist
localize``) or else the ``map.json`` at their ``map`` path. A pose error can never be better
than the map's own, so a bent map shows in the table next to the pose errors.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from presist.persistence.atomic import atomic_write_bytes, atomic_write_text

from .summary import (  # re-exported: presist.reloc.report keeps its public names
    COLUMNS,
    LATENCY_NOTE,
    ResultsFileError,
    anchor_markdown,
    hard_queries_table,
    latency_markdown_table,
    latency_text_table,
    map_quality,
    markdown_table,
    read_results,
    series_vs_days,
    summarize,
    table_rows,
    text_table,
)

__all__ = ["COLUMNS", "ResultsFileError", "anchor_markdown", "hard_queries_table", "map_quality", "markdown_table", "plot_vs_days", "read_results",
           "summarize", "table_rows", "text_table", "write_report"]

def plot_vs_days(rows: list[dict[str, Any]], key: str, ylabel: str, path: Path, scale: float = 1.0) -> bool:
    """One line per method; returns False (and writes nothing) when no query has the value."""
    series = series_vs_days(rows, key)
    if not series:
        return False
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.0, 4.0), dpi=110)
    for name, (x, y) in sorted(series.items()):
        ax.plot(x, y * scale, marker="o", label=name)
    ax.set_xlabel("days since mapping")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    ax.legend(title="filtering")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return True


def priors_notes(rows: list[dict[str, Any]]) -> dict[str, list[str]]:
    """method -> what its map's learned priors were supervised on (map.json priors.supervision,
    written from PreSIST-Vis priors lines), for the methods whose map records it."""
    out: dict[str, list[str]] = {}
    seen: dict[str, list[str] | None] = {}
    for r in rows:
        m = r.get("map")
        if not isinstance(m, str):
            continue
        if m not in seen:
            try:
                seen[m] = (json.loads((Path(m) / "map.json").read_text()).get("priors") or {}).get("supervision")
            except (OSError, ValueError):
                seen[m] = None
        if seen[m]:
            out.setdefault(str(r.get("method")), sorted(set(seen[m])))
    return out


def write_report(results: list[str | os.PathLike], out_dir: str | os.PathLike,
                 maps: list[str | os.PathLike] | None = None, heatmaps: int = 2) -> dict[str, Any]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = read_results(results)
    if not rows:
        raise ResultsFileError(f"no results lines in {', '.join(map(str, results))}")
    rep = summarize(rows)
    notes = priors_notes(rows)
    if notes:
        rep["priors_supervision"] = notes
    plots = {}
    for key, label, scale, fname in (
        ("inlier_ratio", "inlier ratio (%)", 100.0, "inlier_ratio_vs_days.png"),
        ("iterations", "RANSAC iterations", 1.0, "iterations_vs_days.png"),
    ):
        if plot_vs_days(rows, key, label, out / fname, scale):
            plots[key] = fname
    rep["plots"] = plots
    rep["sources"] = [str(p) for p in results]
    atomic_write_text(out / "report.json", json.dumps(rep, indent=2) + "\n")
    md = [
        "# Relocalization report",
        "",
        markdown_table(rep["methods"]),
        "",
        "Inl. % and Iter. are means over queries, Iter. med. the median; t (ground-truth units) and R are "
        "medians over the localized queries; query time is matching + pruning + RANSAC per query; S_T time "
        "is the map's survival aggregation time. Map c. and Map R: the map's own camera-centre (ground-truth "
        "units, and % of the extent of the map cameras) and rotation errors against the ground truth after "
        "the Sim3, median / max: the floor under t and R.",
        "",
        "## Hard queries",
        "",
        "A few hard queries set the mean number of RANSAC iterations: the geometric mean, the maximum and, "
        "against no pruning on the same queries, the count of queries that needed more / fewer iterations.",
        "",
        hard_queries_table(rep["methods"]),
        "",
    ]
    if notes:
        md += ["What the learned priors were supervised on (the maps' priors files): "
               + "; ".join(f"`{m}`: {', '.join(v)}" for m, v in notes.items())
               + " — a model supervised on the generator's truth is not zero-shot.", ""]
    md += ["## Query latency", "", latency_markdown_table(rep["methods"]), "", LATENCY_NOTE, ""]
    anchor = anchor_markdown(rep["methods"])
    if anchor:  # an ExMaps row in the run: where presist's best row is ahead of it and where not
        md += ["## Against the anchor (ExMaps)", "", anchor]
    md += [f"![{k}]({v})" for k, v in plots.items()]
    atomic_write_text(out / "report.md", "\n".join(md) + "\n")
    # report.html: everything above plus map quality, heat-maps (maps) and --viz drawings, self-contained.
    from .html_report import write_html
    from .viz import viz_dir_for

    write_html(out, rep, rows, maps, [viz_dir_for(p) for p in results], heatmaps)
    return rep


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("results", nargs="+", help="results.jsonl files from presist localize")
    parser.add_argument("--out", required=True, help="report directory (report.json, report.md, report.html, PNG plots)")
    parser.add_argument("--map", nargs="+", default=[], metavar="MAPDIR",
                        help="maps to show in report.html: map quality and survival heat-maps")
    parser.add_argument("--heatmaps", type=int, default=2, metavar="N", help="heat-maps of N map images per --map (2)")


def run(args: argparse.Namespace) -> int:
    try:
        rep = write_report(args.results, args.out, args.map, args.heatmaps)
    except (ResultsFileError, ValueError) as e:  # MapError / ShowError too: a bad --map
        print(f"presist report: {e}", file=sys.stderr)
        return 2
    print(text_table(rep["methods"]))
    print(latency_text_table(rep["methods"]))
    print(f"report: {Path(args.out) / 'report.html'}, report.md ({len(rep['per_query'])} query lines, "
          f"{len(rep['methods'])} method(s), plots: {', '.join(rep['plots'].values()) or 'none'})")
    return 0


def main(argv: list[str] | None = None) -> int:
    from presist.mapping.stage_cli import stage_main

    return stage_main(sys.modules[__name__], "report", argv)


if __name__ == "__main__":
    raise SystemExit(main())
