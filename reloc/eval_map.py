"""``presist eval-map MAPDIR DATASET [--evidence LOG] --out DIR``: the map's beliefs vs ground truth.

For every query image (time order) the evaluated points are the map points on tracked objects
(``tracks.jsonl``; background points never leave and are left out) that the query sees: expected
visible (:mod:`mapping.visibility`) from the query's ground-truth pose, mapped into the map frame
through the map's Sim3. Truth: the point's object is still in the store at the query time
(its track's ``removed`` time, else ``first_seen_absent``). Beliefs: S(t_query) from the map's
filters (``prior``: map-time sightings only) and, with ``--evidence``, from the filters with the
log's records *before* t_query folded in (a query's own record is never used to judge it).

Metrics per group: ``mae`` = mean |S - truth|; ``bacc`` = balanced accuracy of ``S >= threshold``
(default 0.25, the pruning threshold) against truth, (TPR + TNR) / 2, null when a group has only
present or only departed points; ``brier`` = mean (S - truth)^2 (a proper score: lowest for the
true probabilities, unlike MAE); ``reliability`` = per decile of predicted S the pairs, mean S
and the share still present (a calibrated belief lies on the diagonal) and ``ece`` = the
pair-weighted mean gap |mean S - share present| over the deciles; ``n`` = point-query pairs.
``per_day`` groups queries by round(days since the map time). ``--out DIR`` also draws the
reliability diagram of the prior and the evidence beliefs, ``eval_map_reliability.png``.
"""
from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from presist.mapping.dataset import Dataset
    from presist.mapping.persistent_map import PersistentMap
    from presist.mapping.visibility import VisibilityConfig

DAY = 86400.0


N_BINS = 10  # reliability: deciles of the predicted S


def reliability(s: np.ndarray, y: np.ndarray, n_bins: int = N_BINS) -> list[dict[str, Any]]:
    """Per bin of predicted S ([0, 0.1), ..., [0.9, 1]): pairs, mean S, observed share present."""
    b = np.clip((np.asarray(s) * n_bins).astype(np.int64), 0, n_bins - 1)
    out = []
    for i in range(n_bins):
        m = b == i
        out.append({"lo": i / n_bins, "hi": (i + 1) / n_bins, "n": int(m.sum()),
                    "mean_s": float(s[m].mean()) if m.any() else None,
                    "present": float(y[m].mean()) if m.any() else None})
    return out


def _metrics(s: np.ndarray, y: np.ndarray, thr: float) -> dict[str, Any]:
    if s.size == 0:
        return {"mae": None, "bacc": None, "brier": None, "ece": None, "n": 0, "n_departed": 0}
    pos, neg = y, ~y
    pred = s >= thr
    bacc = None
    if pos.any() and neg.any():
        bacc = float(0.5 * (pred[pos].mean() + (~pred[neg]).mean()))
    rel = reliability(s, y)
    # expected calibration error: the pair-weighted gap between mean S and the share present per bin
    ece = sum(r["n"] * abs(r["mean_s"] - r["present"]) for r in rel if r["n"]) / s.size
    return {"mae": float(np.abs(s - y).mean()), "bacc": bacc, "brier": float(((s - y) ** 2).mean()),
            "ece": float(ece), "n": int(s.size), "n_departed": int(neg.sum()), "reliability": rel}


def evaluate_map(pmap: PersistentMap, ds: Dataset, log: str | Path | None = None, threshold: float = 0.25,
                 vis_conf: VisibilityConfig | dict[str, Any] | None = None) -> dict[str, Any]:
    from presist.mapping.visibility import map_views, visibility

    from .evidence import EvidenceError, check_header, folder_for, point_truth, read_log, refuse_baked
    from .localize import map_time, query_intrinsics, select_queries

    if pmap.sim3 is None:
        raise EvidenceError(f"{pmap.root}: the map has no Sim3 to the ground-truth frame (map.json alignment); "
                            "eval-map needs map images with ground-truth poses")
    truth = point_truth(pmap, ds)
    views = map_views(pmap.reconstruction, pmap.point_ids)
    map_from_gt = pmap.sim3.inverse()
    records: list[dict[str, Any]] = []
    bank = None
    if log is not None:
        contents = read_log(log)
        check_header(Path(log), contents.header, pmap)
        refuse_baked(Path(log), pmap)
        records = contents.records
        bank = pmap.bank.copy()
        folder = folder_for(bank, pmap, contents.header)
    t_map = map_time(pmap)
    groups: dict[str, dict[str, list[np.ndarray]]] = defaultdict(lambda: defaultdict(list))
    j = 0
    last = -np.inf
    per_query = []
    for im in select_queries(ds):
        if im.cam_from_world is None:
            continue
        while bank is not None and j < len(records) and float(records[j]["time"]) < im.time:
            rec = records[j]
            if float(rec["time"]) < last:
                raise EvidenceError(f"{log}:{rec['_line']}: record before the previous one; the log must be in time order")
            folder.apply(rec, f"{log}:{rec['_line']}")
            last = float(rec["time"])
            j += 1
        K, dist, size = query_intrinsics(pmap, ds, im)
        # cam_from_map up to the camera-frame scale, which projection and the ratio tests ignore.
        cam_from_map = map_from_gt.transform_pose(im.cam_from_world)
        vis = visibility(pmap.xyz, views, cam_from_map, K, dist, size, vis_conf)
        rows = np.flatnonzero(vis.expected & truth.on_track)
        y = truth.present(im.time)[rows]
        day = str(int(round((im.time - t_map) / DAY)))
        s_prior = pmap.bank.predict_clamped(im.time, rows)
        groups["all"]["prior"].append(s_prior)
        groups["all"]["y"].append(y)
        groups[day]["prior"].append(s_prior)
        groups[day]["y"].append(y)
        q = {"image": im.name, "time": im.time, "day": int(day), "n": int(rows.size), "n_departed": int((~y).sum())}
        if bank is not None:
            s_ev = bank.predict_clamped(im.time, rows)
            groups["all"]["evidence"].append(s_ev)
            groups[day]["evidence"].append(s_ev)
            q["mae_evidence"] = float(np.abs(s_ev - y).mean()) if rows.size else None
        q["mae_prior"] = float(np.abs(s_prior - y).mean()) if rows.size else None
        per_query.append(q)

    def summary(g: dict[str, list[np.ndarray]]) -> dict[str, Any]:
        y = np.concatenate(g["y"]) if g["y"] else np.zeros(0, bool)
        out = {"prior": _metrics(np.concatenate(g["prior"]) if g["prior"] else np.zeros(0), y, threshold)}
        if bank is not None:
            out["evidence"] = _metrics(np.concatenate(g["evidence"]) if g["evidence"] else np.zeros(0), y, threshold)
        return out

    doc: dict[str, Any] = {**summary(groups["all"]), "threshold": threshold,
                           "map": str(pmap.root), "dataset": str(ds.root), "evidence_log": str(log) if log else None,
                           "records_used": j}
    doc["per_day"] = [{"day": int(d), **summary(groups[d])} for d in sorted((k for k in groups if k != "all"), key=int)]
    doc["per_query"] = per_query
    return doc


def _f(v: Any, spec: str) -> str:
    return "—" if v is None else format(v, spec)


def markdown(doc: dict[str, Any]) -> str:
    ev = "evidence" in doc
    head = "| day | points×queries | departed | MAE prior |" + (" MAE evidence |" if ev else "") + \
           " bacc prior |" + (" bacc evidence |" if ev else "")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in [*doc["per_day"], {"day": "all", "prior": doc["prior"], **({"evidence": doc["evidence"]} if ev else {})}]:
        p = r["prior"]
        cells = [str(r["day"]), str(p["n"]), str(p["n_departed"]), _f(p["mae"], ".4f")]
        if ev:
            cells.append(_f(r["evidence"]["mae"], ".4f"))
        cells.append(_f(p["bacc"], ".4f"))
        if ev:
            cells.append(_f(r["evidence"]["bacc"], ".4f"))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def reliability_markdown(doc: dict[str, Any]) -> str:
    """The reliability table: per decile of predicted S, pairs and the share still present."""
    groups = [g for g in ("prior", "evidence") if g in doc and doc[g].get("reliability")]
    head = "| predicted S | " + " | ".join(f"{g}: pairs | {g}: mean S | {g}: present" for g in groups) + " |"
    lines = [head, "|---|" + "---|---|---|" * len(groups)]
    for i in range(N_BINS):
        cells = []
        for g in groups:
            r = doc[g]["reliability"][i]
            cells += [str(r["n"]), _f(r["mean_s"], ".3f"), _f(r["present"], ".3f")]
        lo, hi = doc[groups[0]]["reliability"][i]["lo"], doc[groups[0]]["reliability"][i]["hi"]
        lines.append(f"| {lo:.1f}–{hi:.1f} | " + " | ".join(cells) + " |")
    lines.append("| Brier / ECE | " + " | ".join(f"{_f(doc[g]['brier'], '.4f')} / {_f(doc[g]['ece'], '.4f')} | | "
                                                 for g in groups).rstrip(" |") + " |")
    return "\n".join(lines) + "\n"


def plot_reliability(doc: dict[str, Any], path: Path, title: str = "") -> None:
    """Reliability diagram (PNG): share still present vs mean predicted S per decile, prior and
    evidence, with the pairs per decile below."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from presist.persistence.atomic import atomic_write_bytes

    fig, (ax, axn) = plt.subplots(2, 1, figsize=(5.0, 6.0), sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--", label="calibrated")
    width = 0.4 / N_BINS
    for j, (g, c) in enumerate((("prior", "tab:blue"), ("evidence", "tab:orange"))):
        if g not in doc or not doc[g].get("reliability"):
            continue
        rel = [r for r in doc[g]["reliability"] if r["n"]]
        ax.plot([r["mean_s"] for r in rel], [r["present"] for r in rel], marker="o", color=c,
                label=f"{g} (Brier {doc[g]['brier']:.3f}, ECE {doc[g]['ece']:.3f})")
        centres = np.array([(r["lo"] + r["hi"]) / 2 for r in doc[g]["reliability"]])
        axn.bar(centres + (j - 0.5) * width, [r["n"] for r in doc[g]["reliability"]], width=width, color=c)
    ax.set_ylabel("share still present (ground truth)")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(True, alpha=0.3)
    if title:
        ax.set_title(title, fontsize=9)
    axn.set_xlabel("predicted S(t_query)")
    axn.set_ylabel("pairs")
    axn.set_yscale("log")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("map", metavar="MAPDIR", help="map directory from presist map / attach (its priors and filters)")
    parser.add_argument("dataset", metavar="DATASET", help="dataset with ground truth (tracks.jsonl, query poses)")
    parser.add_argument("--evidence", metavar="LOG", help="evidence log from presist localize --update")
    parser.add_argument("--out", required=True, metavar="DIR", help="writes eval_map.json and eval_map.md here")
    parser.add_argument("--threshold", type=float, default=0.25, help="S >= threshold counts as 'still there' (0.25)")


def run(args: argparse.Namespace) -> int:
    from presist.mapping import PersistentMap
    from presist.mapping.dataset import DatasetError, load
    from presist.persistence.atomic import atomic_write_text

    from .evidence import EvidenceError

    try:
        doc = evaluate_map(PersistentMap.load(args.map), load(args.dataset), args.evidence, args.threshold)
    except (DatasetError, EvidenceError, ValueError) as e:
        print(f"presist eval-map: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    atomic_write_text(out / "eval_map.json", json.dumps(doc, indent=2) + "\n")
    md = markdown(doc)
    atomic_write_text(out / "eval_map.md", md + "\nReliability (per decile of predicted S):\n\n" + reliability_markdown(doc))
    plot_reliability(doc, out / "eval_map_reliability.png", Path(args.map).name)
    print(md, end="")
    p, e = doc["prior"], doc.get("evidence")
    line = (f"eval-map: {p['n']} point-query pairs, MAE prior {_f(p['mae'], '.3f')}, bacc prior {_f(p['bacc'], '.3f')}, "
            f"Brier prior {_f(p['brier'], '.4f')}")
    if e:
        line += f"; with evidence MAE {_f(e['mae'], '.3f')}, bacc {_f(e['bacc'], '.3f')}, Brier {_f(e['brier'], '.4f')}"
    print(line + f" -> {out / 'eval_map.json'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    from presist.mapping.stage_cli import stage_main

    return stage_main(sys.modules[__name__], "eval-map", argv)


if __name__ == "__main__":
    raise SystemExit(main())
