"""ExMaps' half-life, swept once: the ``exmaps`` row for several ``t_half`` on a demo's own matches.

Every query of a ``presist demo`` directory is matched once against its table map without pruning
(as ``bench_prosac.py`` does); then, in time order, PROSAC ordered by ExMaps' score
(``reloc.exmaps``) with each half-life, with the live model (each localized query's inliers become
observations before the next query, ``reloc.exmaps_update``'s rule) and without it (the map's own
observations only: one mapping session, so the decay is nearly one factor for all points and the
order barely depends on ``t_half``; the map-only rows show that). ``uniform`` is plain RANSAC on the same
matches.

    python scripts/bench_exmaps.py DEMO_DIR [--t-half 0.25,0.5,1,2,4] [--out docs/results/anchor/exmaps_t_half.json]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_prosac  # noqa: E402
import provenance  # noqa: E402

DAY = 86400.0


def run_variant(queries: list[dict[str, Any]], n_points: int, map_obs: tuple[np.ndarray, np.ndarray],
                t_half_days: float | None, live: bool) -> list[dict[str, Any]]:
    """One pass over the queries in time order; ``t_half_days`` None: uniform RANSAC."""
    from presist.reloc.exmaps import ExMapsObservations
    from presist.reloc.ransac import RansacConfig, epnp_ransac

    obs = ExMapsObservations(n_points)
    obs.set_map(*map_obs)
    rows = []
    for q in queries:
        if t_half_days is None:
            r = epnp_ransac(q["xn"], q["X"], RansacConfig(seed=0), q["f"], seed=q["seed"])
        else:
            quality = obs.score(q["time"], q["rows"], t_half_days * DAY)
            r = epnp_ransac(q["xn"], q["X"], RansacConfig(seed=0, sampler="prosac"), q["f"], seed=q["seed"],
                            quality=quality)
        ok = r.success
        if live and ok:
            obs.add(q["rows"][r.inlier_mask], q["time"], q["image"])
        t_err, r_err = bench_prosac._errors(q, r.cam_from_world if ok else None)
        rows.append({"image": q["image"], "success": ok, "inliers": r.n_inliers, "iterations": r.iterations,
                     "found_at": r.last_improvement, "time_s": r.time_s, "t_err": t_err, "r_err_deg": r_err})
    return rows


def markdown(doc: dict[str, Any]) -> str:
    def f(v: float | None, spec: str, scale: float = 1.0) -> str:
        return "—" if v is None else format(v * scale, spec)

    lines = ["| ordering | t_half (days) | live model | inliers % | iterations mean / median / gmean | t err | "
             "R err | localized |", "|---|---|---|---|---|---|---|---|"]
    for v in doc["variants"]:
        s, it = v["summary"], v["summary"]["iterations"]
        lines.append(
            f"| {v['ordering']} | {f(v['t_half_days'], 'g')} | {'yes' if v['live'] else 'no'} | "
            f"{f(s['inlier_ratio'], '.2f', 100)} | {f(it['mean'], '.0f')} / {f(it['median'], '.0f')} / "
            f"{f(it['gmean'], '.1f')} | {f(s['t_err_m'], '.1f', 100)} cm | {f(s['r_err_deg'], '.2f')}° | "
            f"{100 * s['localized']:.0f} % |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("demo", type=Path, help="a presist demo directory")
    ap.add_argument("--map", default="table", help="which of its maps (the exmaps row's: table; the points are the same)")
    ap.add_argument("--t-half", default="0.25,0.5,1,2,4", help="half-lives in days, comma-separated")
    ap.add_argument("--limit", type=int, default=None, help="only the first N queries (time order)")
    ap.add_argument("--out", type=Path, help="write the numbers to this JSON file")
    a = ap.parse_args()
    run = provenance.run_info()
    from presist.mapping import PersistentMap
    from presist.mapping.dataset import load
    from presist.reloc.exmaps import exmaps_observations

    t_halves = [float(v) for v in a.t_half.split(",") if v]
    queries = bench_prosac.prepare(a.demo, a.map, a.limit)
    pmap = PersistentMap.load(a.demo / f"map_{a.map}")
    obs = exmaps_observations(pmap)
    obs.ensure_map(pmap, load(a.demo / "dataset"))
    assert obs.map_rows is not None and obs.map_times is not None
    map_obs = (obs.map_rows, obs.map_times)
    n_corr = [len(q["X"]) for q in queries]
    variants = [{"ordering": "uniform (no order)", "t_half_days": None, "live": False,
                 "rows": run_variant(queries, len(pmap), map_obs, None, False)}]
    for live in (False, True):
        for th in t_halves:
            variants.append({"ordering": "PROSAC by ExMaps' score", "t_half_days": th, "live": live,
                             "rows": run_variant(queries, len(pmap), map_obs, th, live)})
            print(f"t_half {th:g} live {live}: done", file=sys.stderr)
    for v in variants:
        v["summary"] = bench_prosac.summarize(v["rows"], n_corr)
    doc = {"run": None, "demo": str(a.demo), "map": a.map, "n_queries": len(queries), "t_half_days": t_halves,
           "variants": variants}
    doc["markdown"] = markdown(doc)
    doc["run"] = provenance.finish(run)
    print(doc["markdown"])
    if a.out:
        provenance.write_json(a.out, doc)
        print(f"-> {a.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
