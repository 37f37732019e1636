"""Long-term map maintenance on a long store: four strategies, day by day.

    python scripts/bench_maintenance.py DATASET --out DIR [--days N] [--prior vis|table|oracle]
        [--compact-every 7] [--json docs/results/maintenance/maintenance.json]

DATASET is a ``presist synth --preset long`` store (a mapping walk ``day{d}_map`` every day, query
sessions through each day). Per day d, the day's queries are localized against

* ``static``: the day-0 map (``presist map --session day0_map``), no pruning;
* ``static+prune``: the same map, pruning at S(t) < 0.25 with the offline prior (``--prior``, default
  PreSIST-Vis, the best offline one in the demo), the evidence loop on (one log over all days);
* ``maintained``: day 0's map, then every day the previous day's map with its evidence baked in
  (``presist update``), extended with the day's walk (``presist extend``, keyframes: every
  ``--extend-every``-th image, default 2) and compacted every ``--compact-every`` days
  (``presist compact``, survival < 0.05); pruning and evidence as above;
* ``remapped``: a fresh map of the day's walk alone (``presist map --session day{d}_map``), the
  reference a team would otherwise pay for; pruning and evidence (within the day) as above;
* ``existence``: the day-0 map pruned by ground truth (the points whose object has left): the upper
  bound of pruning a static map, labelled as ground truth;
* ``maintained+readjust`` (only when ``--strategies`` names it): ``maintained`` with extend's
  ``readjust`` after every ``--readjust-every``-th day's extension (the whole model bundle-adjusted
  with each image's odometry pose as a prior, every point id kept, the Sim3 re-fitted); its goals
  are in ``goals_optional``.

``DIR/maintenance.json``: ``{"days": [{"day", "strategy", "inlier_ratio", "iterations_mean",
"localized_share" (t < 5 cm and R < 1 deg), "t_median", "n_points", "map_cost_s",
"localized_share_refit" / "r_err_median_refit" (the same queries with the map's Sim3 re-fitted to
every image of its model, ``refit_figures``), ...}], "goals", "run"}`` and ``DIR/maintenance.png`` (each figure against days). ``map_cost_s`` is the CPU seconds
(all threads of this process; the machine is shared, so wall time would count others' load) of
making that day's map: a fresh SfM for remapped, bake + extend (+ compact) for maintained, day 0's
SfM for both on day 0; ``prior_cost_s`` the CPU seconds of that day's walk's priors (the same for
maintained and remapped). ``map_wall_s`` beside it.

Resumable: each (strategy, day) finished is recorded in ``DIR/state.json`` with its row, and every
stage under it resumes on its own (maps are written atomically, results and evidence logs resume),
so a kill loses at most the unit in flight. ``--json FILE`` also writes a copy of maintenance.json
(the docs render theirs from docs/results/maintenance/).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from presist.mapping.dataset import Dataset

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
import provenance  # noqa: E402

STRATEGIES = ("static", "static+prune", "maintained", "remapped", "existence")
# Not run by default (--strategies names it): maintained with the whole model re-adjusted every
# --readjust-every days (presist extend's readjust: every image and point, odometry pose priors).
OPTIONAL = ("maintained+readjust",)
THRESHOLD = 0.25
LOCALIZED_T_M, LOCALIZED_R_DEG = 0.05, 1.0


class Clock:
    """CPU seconds (process, all threads) and wall seconds of a block."""

    def __enter__(self) -> Clock:
        self.c, self.w = time.process_time(), time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        self.cpu, self.wall = time.process_time() - self.c, time.perf_counter() - self.w


class State:
    def __init__(self, path: Path, key: dict[str, Any]):
        self.path = path
        self.doc: dict[str, Any] = {"key": key, "units": {}, "costs": {}}
        if path.exists():
            old = json.loads(path.read_text())
            if old.get("key") != key:
                raise SystemExit(f"{path}: holds a run with {old.get('key')}; use another --out for {key}")
            self.doc = old

    def save(self) -> None:
        provenance.write_json(self.path, self.doc)

    def unit(self, strategy: str, day: int) -> dict[str, Any] | None:
        return self.doc["units"].get(f"{strategy}/{day}")

    def set_unit(self, strategy: str, day: int, row: dict[str, Any]) -> None:
        self.doc["units"][f"{strategy}/{day}"] = row
        self.save()

    def cost(self, name: str) -> dict[str, Any] | None:
        return self.doc["costs"].get(name)

    def set_cost(self, name: str, value: dict[str, Any]) -> None:
        self.doc["costs"][name] = value
        self.save()


def day_rows(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The day's figures of one strategy from its results lines."""
    ratios = [r["inlier_ratio"] for r in rows if r.get("inlier_ratio") is not None]
    iters = [r["iterations"] for r in rows if r.get("iterations") is not None]
    t = [r["t_err"] if (r.get("success") and r.get("t_err") is not None) else math.inf for r in rows]
    ok = [bool(r.get("success")) and r.get("t_err") is not None and r["t_err"] < LOCALIZED_T_M
          and r.get("r_err_deg") is not None and r["r_err_deg"] < LOCALIZED_R_DEG for r in rows]
    return {"queries": len(rows), "inlier_ratio": float(np.mean(ratios)) if ratios else None,
            "iterations_mean": float(np.mean(iters)) if iters else None,
            "localized_share": float(np.mean(ok)) if rows else None,
            "t_median": float(np.median(t)) if t and np.isfinite(np.median(t)) else None}


def refit_figures(ds: Dataset, results: Path, mapdir: Path) -> dict[str, Any]:
    """The day's localized share and median query rotation error with the map's Sim3 re-fitted to
    every image of its model (``mapping.sim3.align_to_ground_truth``, the rule ``presist map`` fits
    a map's Sim3 by), from the results' ``cam_from_map``. A maintained map carries day 0's Sim3,
    fitted to day 0's 20 images; this separates a better measurement frame from better geometry.
    Ground truth only measures here, as it does for the Sim3 itself."""
    from presist.mapping import PersistentMap
    from presist.mapping.sim3 import align_to_ground_truth
    from presist.reloc.evaluate import query_errors

    sim3, al = align_to_ground_truth(PersistentMap.load(mapdir).reconstruction, ds)
    ok, rerr = [], []
    for line in results.read_text().splitlines():
        r = json.loads(line)
        P = r.get("cam_from_map")
        t, R = (None, None) if not r.get("success") or P is None else query_errors(
            np.asarray(P, dtype=np.float64), ds.image(r["image"]).cam_from_world, sim3)
        ok.append(t is not None and R is not None and t < LOCALIZED_T_M and R < LOCALIZED_R_DEG)
        if R is not None:
            rerr.append(R)
    return {"localized_share_refit": float(np.mean(ok)) if ok else None,
            "r_err_median_refit": float(np.median(rerr)) if rerr else None,
            "map_rotation_error_all_deg": al.get("rotation_error_median_deg"), "map_images": al.get("num_images")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path, help="a presist synth --preset long store")
    ap.add_argument("--out", type=Path, required=True, help="work and output folder (a rerun resumes)")
    ap.add_argument("--days", type=int, default=None, help="only the first N days (default: every day of the store)")
    ap.add_argument("--prior", choices=("vis", "table", "oracle"), default="vis",
                    help="the offline prior of the pruned strategies (default vis: PreSIST-Vis, shipped checkpoint)")
    ap.add_argument("--compact-every", type=int, default=7, help="maintained: compact every N days (7)")
    ap.add_argument("--extend-every", type=int, default=2,
                    help="maintained: extend with every N-th image of the day's walk (keyframes; 2)")
    ap.add_argument("--below", type=float, default=0.05, help="maintained: compact below this survival (0.05)")
    ap.add_argument("--strategies", nargs="+", choices=STRATEGIES + OPTIONAL, default=list(STRATEGIES),
                    help=f"default: {' '.join(STRATEGIES)}; also {' '.join(OPTIONAL)}")
    ap.add_argument("--readjust-every", type=int, default=1, metavar="N",
                    help="maintained+readjust: re-adjust the whole model (bundle adjustment of every image and point "
                         "with odometry pose priors, extend's readjust) after every N-th day's extension (1)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, metavar="FILE", help="also write maintenance.json here")
    a = ap.parse_args(argv)
    run_meta = provenance.run_info(None if argv is None else [sys.argv[0], *argv])

    from presist.mapping import PersistentMap
    from presist.mapping.build import build_map
    from presist.mapping.dataset import load
    from presist.mapping.sfm import quiet_colmap
    from presist.reloc.evidence import EvidenceUpdater, existence_map, replay
    from presist.reloc.evidence.log import log_id, read_log
    from presist.reloc.localize import LocalizeConfig
    from presist.reloc.pruning import PruneConfig
    from presist.reloc.ransac import RansacConfig
    from presist.reloc.results import localize_to_file

    quiet_colmap(False)
    ds = load(a.dataset)
    walks = sorted({im.session for im in ds.by_role("map")}, key=lambda s: int(s.split("_")[0][3:]))
    days = len(walks) if a.days is None else min(a.days, len(walks))
    if days < 1 or not walks[0].startswith("day0"):
        raise SystemExit(f"{a.dataset}: expected daily walks day0_map, day1_map, ... (presist synth --preset long)")
    out = a.out
    out.mkdir(parents=True, exist_ok=True)
    state = State(out / "state.json", {"dataset": str(a.dataset.resolve()), "prior": a.prior, "seed": a.seed,
                                       "compact_every": a.compact_every, "below": a.below,
                                       "extend_every": a.extend_every})
    cache = out / "query_features"
    map_conf = {"sfm": {"seed": a.seed, "poses": "sfm"}}  # no ground-truth poses into any map

    # ------------------------------------------------------------ priors of every walk (once)
    priors = out / f"priors_{a.prior}.jsonl"
    if state.cost("priors") is None or not priors.exists():
        from presist.reloc import cli

        argv_p = ["priors", a.prior, str(a.dataset), "--out", str(priors)]
        if a.prior == "vis":
            argv_p += ["--threads", "1"]
        with Clock() as c:
            if cli.main(argv_p) != 0:
                raise SystemExit(f"presist {' '.join(argv_p)} failed")
        state.set_cost("priors", {"cpu_s": c.cpu, "wall_s": c.wall, "images": len(ds.by_role("map"))})
    prior_cpu_per_image = state.cost("priors")["cpu_s"] / max(1, state.cost("priors")["images"])

    def walk_images(d: int) -> int:
        return sum(im.session == walks[d] for im in ds.by_role("map"))

    def fresh_map(d: int, mapdir: Path) -> dict[str, Any]:
        name = f"map_{walks[d]}"
        if state.cost(name) is None or not (mapdir / "map.json").exists():
            with Clock() as c:
                build_map(ds, mapdir, priors, map_conf, work=mapdir.parent / f"{mapdir.name}.work",
                          log=lambda s: None, sessions=[walks[d]])
            state.set_cost(name, {"cpu_s": c.cpu, "wall_s": c.wall})
        return state.cost(name)

    def localize(strategy: str, d: int, mapdir: Path | PersistentMap, prune: bool, log: Path | None,
                 bank_from: PersistentMap | None = None) -> dict[str, Any]:
        res = out / strategy / "results" / f"day{d}.jsonl"
        res.parent.mkdir(parents=True, exist_ok=True)
        queries = [im.name for im in ds.by_role("query") if im.session.startswith(f"day{d}_")]
        conf = LocalizeConfig(name=strategy, seed=a.seed, prune=PruneConfig(enabled=prune, threshold=THRESHOLD),
                              ransac=RansacConfig(seed=a.seed))
        ev = None
        if log is not None:
            log.parent.mkdir(parents=True, exist_ok=True)
            ev = lambda pmap: EvidenceUpdater(pmap, log)  # noqa: E731
        rows = localize_to_file(mapdir, ds, res, conf, images=queries, feature_cache=cache, evidence=ev)
        return day_rows(rows)

    day0 = out / "static" / "map"
    existence = None
    for d in range(days):
        log_line = [f"day {d}:"]
        # ---------------------------------------------------------------- day 0's map
        c0 = fresh_map(0, day0)
        n0 = len(PersistentMap.load(day0).point_ids)
        for strategy in a.strategies:
            done = state.unit(strategy, d)
            if done is not None and strategy in OPTIONAL and done.get("readjust_every") != a.readjust_every:
                raise SystemExit(f"{out}: {strategy} day {d} was run with --readjust-every "
                                 f"{done.get('readjust_every')}; use another --out for {a.readjust_every}")
            if done is not None:
                continue
            cost = {"map_cost_s": 0.0, "map_wall_s": 0.0, "prior_cost_s": 0.0}
            if strategy == "static":
                if d == 0:
                    cost = {"map_cost_s": c0["cpu_s"], "map_wall_s": c0["wall_s"],
                            "prior_cost_s": prior_cpu_per_image * walk_images(0)}
                row = localize(strategy, d, day0, False, None)
                n_pts = n0
            elif strategy == "static+prune":
                row = localize(strategy, d, day0, True, out / strategy / "evidence.jsonl")
                n_pts = n0
            elif strategy == "existence":
                if existence is None:
                    existence = existence_map(PersistentMap.load(day0), ds)
                res = out / strategy / "results" / f"day{d}.jsonl"
                res.parent.mkdir(parents=True, exist_ok=True)
                queries = [im.name for im in ds.by_role("query") if im.session.startswith(f"day{d}_")]
                conf = LocalizeConfig(name=strategy, seed=a.seed, prune=PruneConfig(threshold=0.5),
                                      ransac=RansacConfig(seed=a.seed))
                row = day_rows(localize_to_file(existence, ds, res, conf, images=queries, feature_cache=cache))
                n_pts = n0
            elif strategy == "remapped":
                mapdir = day0 if d == 0 else out / strategy / f"map_day{d}"
                c = fresh_map(d, mapdir)
                cost = {"map_cost_s": c["cpu_s"], "map_wall_s": c["wall_s"],
                        "prior_cost_s": prior_cpu_per_image * walk_images(d)}
                row = localize(strategy, d, mapdir, True, out / strategy / "evidence" / f"day{d}.jsonl")
                n_pts = len(PersistentMap.load(mapdir).point_ids)
            else:  # maintained, maintained+readjust
                readjust = strategy == "maintained+readjust" and d > 0 and d % max(1, a.readjust_every) == 0
                mapdir = day0 if d == 0 else out / strategy / f"map_day{d}"
                if d == 0:
                    cost = {"map_cost_s": c0["cpu_s"], "map_wall_s": c0["wall_s"],
                            "prior_cost_s": prior_cpu_per_image * walk_images(0)}
                else:
                    name = f"maintained_day{d}" if strategy == "maintained" else f"{strategy}{a.readjust_every}_day{d}"
                    if state.cost(name) is None or not (mapdir / "map.json").exists():
                        prev = day0 if d == 1 else out / strategy / f"map_day{d - 1}"
                        prev_log = out / strategy / "evidence" / f"day{d - 1}.jsonl"
                        with Clock() as c:
                            pmap = PersistentMap.load(prev)
                            if prev_log.exists():  # presist update, in memory: the day's evidence baked in
                                pmap.bank = replay(pmap, prev_log)
                                pmap.k, pmap.lam, pmap.t0 = pmap.bank.k, pmap.bank.lam, pmap.bank.t0
                                pmap.meta["evidence"] = [*pmap.meta.get("evidence", []), {
                                    "log": str(prev_log.resolve()), "log_id": log_id(prev_log),
                                    "records": len(read_log(prev_log).records)}]
                            compact = a.compact_every > 0 and d % a.compact_every == 0
                            target = mapdir.parent / f"{mapdir.name}.extended" if compact else mapdir
                            new = pmap.extend(ds, walks[d], target, priors=priors,
                                              config={"seed": a.seed, "every": a.extend_every, "readjust": readjust},
                                              work=mapdir.parent / f"{mapdir.name}.work", log=lambda s: None)
                            if compact:
                                new.compact(mapdir, below=a.below, log=lambda s: None)
                        state.set_cost(name, {"cpu_s": c.cpu, "wall_s": c.wall, "compacted": compact,
                                              "readjusted": readjust})
                    c = state.cost(name)
                    cost = {"map_cost_s": c["cpu_s"], "map_wall_s": c["wall_s"],
                            "prior_cost_s": prior_cpu_per_image * walk_images(d)}
                row = localize(strategy, d, mapdir, True, out / strategy / "evidence" / f"day{d}.jsonl")
                n_pts = len(PersistentMap.load(mapdir).point_ids)
            if strategy in OPTIONAL:
                row["readjust_every"] = a.readjust_every
            row = {"day": d, "strategy": strategy, **row, "n_points": n_pts, **cost,
                   "map_rotation_error_deg": map_rotation_error(day0 if strategy in ("static", "static+prune", "existence")
                                                                else mapdir)}
            state.set_unit(strategy, d, row)
            log_line.append(f"{strategy} ratio {row['inlier_ratio'] or float('nan'):.3f} "
                            f"loc {row['localized_share'] or 0:.2f} pts {n_pts}")
        print(" | ".join(log_line), flush=True)

    for d in range(days):  # the Sim3 re-fitted to the whole model (a post-pass: cheap, and added to older units)
        for s_ in a.strategies:
            u = state.unit(s_, d)
            if u is None or "localized_share_refit" in u or s_ == "existence":
                continue
            mapdir = day0 if d == 0 or s_ in ("static", "static+prune") else out / s_ / f"map_day{d}"
            state.set_unit(s_, d, {**u, **refit_figures(ds, out / s_ / "results" / f"day{d}.jsonl", mapdir)})
    rows = [state.unit(s, d) for d in range(days) for s in a.strategies if state.unit(s, d) is not None]
    for s in a.strategies:  # cumulative cost per strategy
        acc = 0.0
        for r in (r for r in rows if r["strategy"] == s):
            acc += r["map_cost_s"]
            r["map_cost_cumulative_s"] = acc
    doc = {"run": provenance.finish(run_meta), "dataset": ds.name, "days_in_store": len(walks),
           "prior": a.prior, "threshold": THRESHOLD, "compact_every": a.compact_every, "below": a.below,
           "extend_every": a.extend_every,
           "localized": {"t_m": LOCALIZED_T_M, "r_deg": LOCALIZED_R_DEG},
           "costs": state.doc["costs"], "events": store_events(ds), "days": rows, "goals": goals(rows)}
    opt = [s for s in OPTIONAL if s in a.strategies]
    if opt:
        doc["readjust_every"] = a.readjust_every
        doc["goals_optional"] = {s: goals(rows, s) for s in opt}
    provenance.write_json(out / "maintenance.json", doc)
    if a.json is not None:
        provenance.write_json(a.json, doc)
    plot(rows, out / "maintenance.png")
    g = doc["goals"]
    print(json.dumps(g, indent=1))
    return 0


def map_rotation_error(mapdir: Path) -> float | None:
    """Median rotation error of the map's (or, extended, its day-0 images' and sessions') cameras
    against the dataset's poses after its Sim3: the floor under the localized share (R < 1 deg)."""
    meta = json.loads((mapdir / "map.json").read_text())
    al = meta.get("alignment") or {}
    last = meta.get("extensions", [])[-1:]
    # A re-adjusted model (extend's readjust): its cameras against the re-fitted Sim3.
    ext = [((x.get("readjust") or {}).get("alignment_after") or x.get("alignment") or {}) for x in last]
    vals = [al.get("rotation_error_median_deg")] + [x.get("rotation_error_median_deg") for x in ext]
    vals = [v for v in vals if v is not None]
    return float(vals[-1]) if vals else None


def goals(rows: list[dict[str, Any]], strategy: str = "maintained") -> dict[str, Any]:
    """The issue's goals, checked on the rows: maintained (or ``strategy``) within 95 % of remapped on
    inlier ratio and localized share every day after the first week, at <= 25 % of its cumulative
    mapping cost, with at most 2x the day-0 map's points on the last day."""
    by = {(r["strategy"] if r["strategy"] != strategy else "maintained", r["day"]): r
          for r in rows if r["strategy"] != "maintained" or strategy == "maintained"}
    days = sorted({r["day"] for r in rows})
    late = [d for d in days if d >= 7 and ("maintained", d) in by and ("remapped", d) in by]
    out: dict[str, Any] = {"days_checked": late}
    for key in ("inlier_ratio", "localized_share"):
        ratios, below = [], []
        for d in late:
            m, r = by[("maintained", d)][key], by[("remapped", d)][key]
            ratios.append(None if m is None or not r else m / r)  # remapped at 0: no ratio, but met
            if m is None or (r is not None and m < 0.95 * r):
                below.append(d)
        vals = [v for v in ratios if v is not None]
        out[f"{key}_ratio_min"] = min(vals) if vals else None
        out[f"{key}_days_below_95pct"] = below
        out[f"{key}_met"] = bool(late) and not out[f"{key}_days_below_95pct"]
    last = max((d for d in days if ("maintained", d) in by and ("remapped", d) in by), default=None)
    if last is not None:
        cm = sum(by[("maintained", d)]["map_cost_s"] for d in days if d <= last and ("maintained", d) in by)
        cr = sum(by[("remapped", d)]["map_cost_s"] for d in days if d <= last and ("remapped", d) in by)
        pm = sum(by[("maintained", d)]["prior_cost_s"] for d in days if d <= last and ("maintained", d) in by)
        pr = sum(by[("remapped", d)]["prior_cost_s"] for d in days if d <= last and ("remapped", d) in by)
        out["cost_ratio"] = cm / cr if cr else None
        out["cost_ratio_with_priors"] = (cm + pm) / (cr + pr) if cr + pr else None
        out["cost_met"] = out["cost_ratio"] is not None and out["cost_ratio"] <= 0.25
        n0 = by[("maintained", days[0])]["n_points"]
        out["points_ratio_last_day"] = by[("maintained", last)]["n_points"] / n0 if n0 else None
        out["points_met"] = out["points_ratio_last_day"] is not None and out["points_ratio_last_day"] <= 2.0
        out["last_day"] = last
    return out


def store_events(ds: Dataset) -> dict[str, Any]:
    """What the long store's month held (from tracks.jsonl, ground truth): category resets (a night on
    which most of a shelf face was re-placed), relocated fixtures, displays, nightly restocks."""
    from collections import Counter

    shelf = [t for t in ds.tracks.values() if t.context == "shelf_stock" and (t.extra.get("placed") or -1) > 0]
    per = Counter((round(t.extra["placed"] / 86400.0, 3), str(t.extra.get("slot", "")).split(".")[0]) for t in shelf)
    slots = Counter(str(t.extra.get("slot", "")).split(".")[0] for t in ds.tracks.values() if t.context == "shelf_stock")
    faces = {f: len({t.extra.get("slot") for t in ds.tracks.values()
                     if t.context == "shelf_stock" and str(t.extra.get("slot", "")).startswith(f + ".")}) for f in slots}
    resets = sorted(night for (night, f), n in per.items() if n >= 0.5 * faces.get(f, 1e9))
    moves = sorted(round(t.extra["placed"] / 86400.0, 2) for t in ds.tracks.values()
                   if t.context == "fixture" and t.extra.get("moved_from"))
    displays = sum(t.context == "display" for t in ds.tracks.values())
    return {"category_resets_days": resets, "fixture_moves_days": moves, "displays": displays,
            "shelf_restocks": len(shelf)}


def markdown(doc: dict[str, Any]) -> str:
    """The docs' tables of a maintenance.json: the figures per day and strategy, the goals."""
    rows = doc["days"]
    strategies = list(dict.fromkeys(r["strategy"] for r in rows))
    by = {(r["strategy"], r["day"]): r for r in rows}
    days = sorted({r["day"] for r in rows})

    def f(v: float | None, spec: str) -> str:
        return "—" if v is None else format(v, spec)

    out = ["Inlier ratio / localized share (t < 5 cm and R < 1°) / mean RANSAC iterations of each day's queries "
           "(the last column: the median rotation error of the remapped map's own cameras against the truth, "
           "the floor under its localized share; the day-0 map's is day 0's):", "",
           "| day | " + " | ".join(strategies) + " | remapped map's R err |", "|---|" + "---|" * (len(strategies) + 1)]
    for d in days:
        cells = []
        for s in strategies:
            r = by.get((s, d))
            cells.append("" if r is None else f"{f(r['inlier_ratio'], '.3f')} / {f(r['localized_share'], '.2f')} / "
                                              f"{f(r['iterations_mean'], '.0f')}")
        rm = by.get(("remapped", d)) or {}
        cells.append(f(rm.get("map_rotation_error_deg"), ".2f") + ("°" if rm.get("map_rotation_error_deg") else ""))
        out.append(f"| {d} | " + " | ".join(cells) + " |")
    out += ["", "Map points and mapping CPU seconds per day (cumulative in brackets); the day's walk's priors "
            "(the same for both) are not in them:", "",
            "| day | maintained points | remapped points | maintained CPU s | remapped CPU s |", "|---|---|---|---|---|"]
    for d in days:
        m, r = by.get(("maintained", d)), by.get(("remapped", d))
        if m is None or r is None:
            continue
        out.append(f"| {d} | {m['n_points']} | {r['n_points']} | {m['map_cost_s']:.1f} ({m['map_cost_cumulative_s']:.0f}) "
                   f"| {r['map_cost_s']:.1f} ({r['map_cost_cumulative_s']:.0f}) |")
    g = doc.get("goals") or {}

    def met(key: str) -> str:
        return "met" if g.get(key) else "**missed**"

    if g.get("days_checked"):
        out += ["", "Goals (maintained against remapped, days 7 and later):", "",
                f"* inlier ratio within 95 %: {met('inlier_ratio_met')} (worst day {f(g.get('inlier_ratio_ratio_min'), '.1%')}"
                f" of remapped; days below: {g.get('inlier_ratio_days_below_95pct') or 'none'})",
                f"* localized share within 95 %: {met('localized_share_met')} (worst day "
                f"{f(g.get('localized_share_ratio_min'), '.1%')}; days below: {g.get('localized_share_days_below_95pct') or 'none'})",
                f"* cumulative mapping cost ≤ 25 % of remapped: {met('cost_met')} ({f(g.get('cost_ratio'), '.1%')}; "
                f"{f(g.get('cost_ratio_with_priors'), '.1%')} with the walks' priors)",
                f"* points ≤ 2× the day-0 map on day {g.get('last_day')}: {met('points_met')} "
                f"({f(g.get('points_ratio_last_day'), '.2f')}×)"]
    walls = {s_: sum(r.get("map_wall_s") or 0.0 for r in rows if r["strategy"] == s_) for s_ in ("maintained", "remapped")}
    if any(walls.values()):
        run = doc.get("run") or {}
        out += ["", f"Mapping wall time over the {len(days)} days (the shared machine, load "
                f"{(run.get('load_start') or ['?'])[0]} at the last start): maintained {walls['maintained'] / 3600:.2f} h, "
                f"remapped {walls['remapped'] / 3600:.2f} h (day 0 in both)."]
    ev = doc.get("events")
    if ev:
        out += ["", f"The store's month (ground truth): category resets on days {ev['category_resets_days'] or 'none'}, "
                f"signs moved on days {ev['fixture_moves_days'] or 'none'}, {ev['displays']} displays, "
                f"{ev['shelf_restocks']} shelf restocks."]
    return "\n".join(out) + "\n"


def readjust_markdown(doc: dict[str, Any]) -> str:
    """The table of a run with ``maintained+readjust``: per day the localized share of maintained
    (its own Sim3, day 0's / re-fitted to its whole model), maintained+readjust and remapped, the
    map cameras' and the queries' median rotation errors, and each variant's goals."""
    rows = doc["days"]
    by = {(r["strategy"], r["day"]): r for r in rows}
    days = sorted({r["day"] for r in rows if ("maintained+readjust", r["day"]) in by})

    def f(v: float | None, spec: str, unit: str = "") -> str:
        return "—" if v is None else format(v, spec) + unit

    out = [f"Localized share (t < 5 cm and R < 1°) per day, 12 queries a day; `maintained+readjust` re-adjusts "
           f"after every {doc.get('readjust_every')}. day's extension; the map's camera rotation error is the median "
           "over every image of its model against a Sim3 fitted to all of them; the queries' is their median:", "",
           "| day | maintained (day-0 Sim3 / re-fitted) | maintained+readjust | remapped | map cameras' R err: "
           "maintained / +readjust / remapped | queries' R err: maintained re-fitted / +readjust / remapped |",
           "|---|---|---|---|---|---|"]
    for d in days:
        m, a, r = by.get(("maintained", d)) or {}, by[("maintained+readjust", d)], by.get(("remapped", d)) or {}
        out.append(f"| {d} | {f(m.get('localized_share'), '.2f')} / {f(m.get('localized_share_refit'), '.2f')} | "
                   f"{f(a.get('localized_share'), '.2f')} | {f(r.get('localized_share'), '.2f')} | "
                   f"{f(m.get('map_rotation_error_all_deg'), '.2f', '°')} / {f(a.get('map_rotation_error_all_deg'), '.2f', '°')}"
                   f" / {f(r.get('map_rotation_error_all_deg'), '.2f', '°')} | {f(m.get('r_err_median_refit'), '.2f', '°')} / "
                   f"{f(a.get('r_err_median_refit'), '.2f', '°')} / {f(r.get('r_err_median_refit'), '.2f', '°')} |")
    out += ["", "| against remapped, days ≥ 7 | inlier ratio, worst day | localized share, worst day (days below 95 %) "
            "| cumulative mapping CPU | points on the last day / day 0 |", "|---|---|---|---|---|"]
    for name, g in (("maintained", doc.get("goals") or {}),
                    ("maintained+readjust", (doc.get("goals_optional") or {}).get("maintained+readjust") or {})):
        out.append(f"| {name} | {f(g.get('inlier_ratio_ratio_min'), '.1%')} | {f(g.get('localized_share_ratio_min'), '.1%')}"
                   f" ({g.get('localized_share_days_below_95pct') or 'none'}) | {f(g.get('cost_ratio'), '.1%')} | "
                   f"{f(g.get('points_ratio_last_day'), '.2f', '×')} |")
    return "\n".join(out) + "\n"


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = [("inlier_ratio", "inlier ratio"), ("iterations_mean", "RANSAC iterations (mean)"),
            ("localized_share", "localized (t < 5 cm, R < 1°)"), ("t_median", "median t error (m)"),
            ("n_points", "map points"), ("map_cost_cumulative_s", "cumulative mapping CPU s")]
    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    for ax, (key, title) in zip(axes.ravel(), figs):
        for s in dict.fromkeys(r["strategy"] for r in rows):
            pts = [(r["day"], r.get(key)) for r in rows if r["strategy"] == s and r.get(key) is not None]
            if pts:
                x, y = zip(*pts)
                ax.plot(x, y, marker="o", ms=3, label=s)
        ax.set_title(title)
        ax.set_xlabel("day")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
