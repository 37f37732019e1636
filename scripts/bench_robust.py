"""What the robustness rules cost and buy: pruning rows of a demo with and without them, on its matches.

A pruning row of ``presist demo`` (``table``, ``oracle``, ``vis``: the prior's S(t) at 0.25;
``existence``: the ground-truth bound at 0.5) gives RANSAC the matches whose point survives. On a
hard query that can leave too few correspondences, or too few inliers among them (restocked
identical products are geometric inliers, and pruning removes them too). The rules
(``reloc.localize``):

* ``min_kept=N`` (``presist localize --prune-min-kept N``): fewer than N survivors -- prune nothing
  for that query and order all its matches with PROSAC instead (by S(t), or by S(t) times ExMaps'
  score);
* ``retry`` (``--retry-unpruned``): pruned RANSAC ran into its cap or found no pose -- RANSAC again
  on every match; the result with more inliers is kept, iterations and time are the sum.

Every query is matched once (no pruning, the demo's cached SIFT), then each row x rule runs our
EPnP RANSAC on the same correspondences with the demo's seeds, so ``plain`` reproduces the demo's
rows. Per row x rule: iterations (mean, geometric mean, max, queries with more / fewer than
``none``), inliers %, pose errors (median and max), RANSAC time, and how often the rule fired.

    python scripts/bench_robust.py DEMO_DIR [--min-kept 50,100,200] [--out docs/results/anchor/robust.json]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_prosac  # noqa: E402
import provenance  # noqa: E402

DAY = 86400.0
ROWS = {"table": ("table", 0.25), "oracle": ("oracle", 0.25), "vis": ("vis", 0.25), "existence": ("existence", 0.5)}


def banks(demo: Path) -> dict[str, Any]:
    """Each row's survival model over the same map points (the maps share their reconstruction)."""
    from presist.mapping import PersistentMap
    from presist.mapping.dataset import load
    from presist.reloc.evidence import existence_map

    out = {src: PersistentMap.load(demo / f"map_{src}").bank for src in ("table", "oracle", "vis")}
    out["existence"] = existence_map(PersistentMap.load(demo / "map_table"), load(demo / "dataset")).bank
    return out


def ransac(q: dict[str, Any], sel: np.ndarray, quality: np.ndarray | None) -> Any:
    from presist.reloc.ransac import RansacConfig, epnp_ransac

    conf = RansacConfig(seed=0, sampler="uniform" if quality is None else "prosac")
    return epnp_ransac(q["xn"][sel], q["X"][sel], conf, q["f"], seed=q["seed"],
                       quality=None if quality is None else quality[sel])


def run_rule(q: dict[str, Any], keep: np.ndarray, s: np.ndarray, rule: str, cap: int = 10000) -> dict[str, Any]:
    """One query, one row, one rule: the result as the localizer would report it."""
    all_ = np.ones(len(keep), dtype=bool)
    t0 = time.perf_counter()
    fired = False
    if rule.startswith("min_kept"):
        n_min, order = int(rule.split("=")[1].split("[")[0]), rule.split("[")[1].rstrip("]") if "[" in rule else "S"
        if keep.sum() < n_min:
            fired = True
            quality = {"S": s, "SxE": s * q["q_exmaps"], "uniform": None}[order]
            r = ransac(q, all_, quality)
        else:
            r = ransac(q, keep, None)
        kept = int(len(keep) if fired else keep.sum())
        it = r.iterations
    elif rule == "retry":
        r = ransac(q, keep, None)
        it, kept = r.iterations, int(keep.sum())
        if not r.success or (r.iterations or 0) >= cap:
            fired = True
            r2 = ransac(q, all_, None)
            it = (r.iterations or 0) + (r2.iterations or 0)
            if r2.n_inliers > r.n_inliers:
                r, kept = r2, len(keep)
    else:
        r = ransac(q, keep, None)
        it, kept = r.iterations, int(keep.sum())
    dt = time.perf_counter() - t0
    t_err, r_err = bench_prosac._errors(q, r.cam_from_world if r.success else None)
    return {"image": q["image"], "success": bool(r.success), "inliers": r.n_inliers, "n_kept": kept,
            "inlier_ratio": r.n_inliers / kept if kept else None, "iterations": it, "time_s": dt, "t_err": t_err,
            "r_err_deg": r_err, "fired": fired}


def summarize(rows: list[dict[str, Any]], base: list[dict[str, Any]]) -> dict[str, Any]:
    it = np.array([r["iterations"] for r in rows], dtype=np.float64)
    b = np.array([r["iterations"] for r in base], dtype=np.float64)
    te = [r["t_err"] for r in rows if r["t_err"] is not None]
    re_ = [r["r_err_deg"] for r in rows if r["r_err_deg"] is not None]
    return {
        "iterations": float(it.mean()), "iterations_gmean": float(np.exp(np.log(np.maximum(it, 1)).mean())),
        "iterations_median": float(np.median(it)), "iterations_max": float(it.max()),
        "more": int((it > b).sum()), "fewer": int((it < b).sum()),
        "inlier_ratio": float(np.mean([r["inlier_ratio"] for r in rows if r["inlier_ratio"] is not None])),
        "inliers": float(np.mean([r["inliers"] for r in rows])),
        "localized": float(np.mean([r["success"] for r in rows])),
        "t_err_m": float(np.median(te)) if te else None, "t_err_max": float(max(te)) if te else None,
        "r_err_deg": float(np.median(re_)) if re_ else None, "r_err_max": float(max(re_)) if re_ else None,
        "ransac_ms": 1e3 * float(np.mean([r["time_s"] for r in rows])),
        "fired": int(sum(r["fired"] for r in rows)),
    }


def markdown(doc: dict[str, Any]) -> str:
    def f(v: float | None, spec: str, scale: float = 1.0) -> str:
        return "—" if v is None else format(v * scale, spec)

    lines = ["| row | rule | fired | iterations mean / gmean / max | more / fewer than none | inliers % | "
             "t err median / max | R err max | RANSAC ms |", "|---|---|---|---|---|---|---|---|---|"]
    for key, s in doc["results"].items():
        row, rule = key.split(" | ")
        counts = "—" if row == "none" else f"{s['more']} / {s['fewer']}"
        lines.append(
            f"| {row} | {rule} | {s['fired']} | {f(s['iterations'], '.0f')} / {f(s['iterations_gmean'], '.1f')} / "
            f"{f(s['iterations_max'], '.0f')} | {counts} | {f(s['inlier_ratio'], '.2f', 100)} | "
            f"{f(s['t_err_m'], '.1f', 100)} / {f(s['t_err_max'], '.0f', 100)} cm | {f(s['r_err_max'], '.2f')}° | "
            f"{f(s['ransac_ms'], '.0f')} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("demo", type=Path, help="a presist demo directory (its dataset, maps and query_features)")
    ap.add_argument("--min-kept", default="50,100,200", help="survivor counts for the min_kept rule")
    ap.add_argument("--rows", default="table,oracle,vis,existence",
                    help="pruning rows, NAME or NAME@THRESHOLD (table, oracle, vis: 0.25; existence: 0.5)")
    ap.add_argument("--limit", type=int, default=None, help="only the first N queries (time order)")
    ap.add_argument("--matches-cache", type=Path, help="keep the matches in this file (reused when it exists)")
    ap.add_argument("--out", type=Path, help="write the numbers to this JSON file")
    a = ap.parse_args()
    run = provenance.run_info()
    queries = bench_prosac.prepare(a.demo, "vis", a.limit, a.matches_cache)
    bk = banks(a.demo)
    rules = ["plain"] + [f"min_kept={n}[{o}]" for n in a.min_kept.split(",") if n for o in ("S", "SxE")] + ["retry"]
    base = [run_rule(q, np.ones(len(q["X"]), dtype=bool), np.ones(len(q["X"])), "plain") for q in queries]
    results = {"none | —": summarize(base, base)}
    per_query: dict[str, list[dict[str, Any]]] = {"none | —": base}
    for row in a.rows.split(","):
        name, _, at = row.partition("@")
        src, thr = ROWS[name]
        thr = float(at) if at else thr
        for rule in rules:
            rows = []
            for q in queries:
                s = bk[src].predict_clamped(q["time"], q["rows"])
                rows.append(run_rule(q, s >= thr, s, rule))
            key = f"{row} | {rule}"
            results[key] = summarize(rows, base)
            per_query[key] = rows
            print(f"{key}: {results[key]['iterations']:.0f} it., fired {results[key]['fired']}", file=sys.stderr)
    doc = {"run": None, "demo": str(a.demo), "n_queries": len(queries), "rules": rules, "results": results,
           "per_query": per_query}
    doc["markdown"] = markdown(doc)
    doc["run"] = provenance.finish(run)
    print(doc["markdown"])
    if a.out:
        provenance.write_json(a.out, doc)
        print(f"-> {a.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
