"""Benchmark: per-query cost of matching + pruning + RANSAC (query SIFT apart).

1. **Demo map** (``--demo-dir``, a ``presist demo`` output directory; its cached query SIFT is
   reused): every combination that matters of no pruning / pruning after matching / pruning
   before matching, full map (exact on numpy or torch, or HNSW at each ``--hnsw-ef``) /
   bag-of-words retrieval, on the same queries with ``Localizer.localize_features`` (the code
   ``presist localize`` runs). Inlier ratios are compared with exact full-map matching under the
   same pruning choice.
2. **Synthetic maps** of 1e4 .. 1e6 points (``--sizes``): a strip of map images along a corridor,
   each observing ``--per-image`` points, neighbours sharing a third; random unit descriptors; a
   query of 3400 features at one image's pose, 1000 of them noisy copies of that image's points
   (20 % of those on short-lived objects that have moved: wrong 2D positions, pruned at the query
   time), the rest random. Brute force (numpy, torch) up to ``--brute-max`` points, HNSW (the
   first ``--hnsw-ef``) up to ``--hnsw-max`` points, retrieval at every size; peak memory is the
   traced numpy allocation peak of building the matcher and running the queries
   (``tracemalloc``; faiss's own allocations are not traced), plus the process's peak RSS at the end.

Writes ``OUT/bench_query.json``, ``OUT/bench_query.md`` and ``OUT/cost_vs_map_size.png``
(log-log). The machine's load (``os.getloadavg``) is recorded with every table: timings on a
shared machine are noisy; compare rows of one run.

    python scripts/bench_query.py --demo-dir demo_out [--out /tmp/bench_query] [--queries 40]
    python scripts/bench_query.py --demo-dir demo_out --queries 0 --out docs/results/bench_query   # the docs' run
    python scripts/bench_query.py --demo-dir demo_out --goals --out /tmp/bq_goals   # the goals only (minutes)

``--goals`` runs only what the issue's two goals are judged on: the demo's cold start (the default
configuration as ``presist localize`` runs it), the default row and ``none`` with the same search,
the exact full-map rows they are compared with, each over all queries in turn (no interleaving),
and the 10^6-point synthetic map with retrieval on numpy.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
import tracemalloc
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from presist.persistence.filter import FilterBank  # noqa: E402
from presist.reloc.matching import MapMatcher  # noqa: E402
from presist.reloc.pruning import PruneConfig  # noqa: E402
from presist.reloc.ransac import RansacConfig, estimate_pose  # noqa: E402

if TYPE_CHECKING:
    from presist.mapping.dataset import Dataset, ImageRecord

DAY = 86400.0
F = 500.0
K = np.array([[F, 0, 320.0], [0, F, 240.0], [0, 0, 1.0]])
SIZE = (640, 480)


def _load() -> str:
    a, b, c = os.getloadavg()
    return f"{a:.2f} {b:.2f} {c:.2f}"


def _threads() -> str:
    """The thread pools a timing ran with: numpy's BLAS (its kernel set: ``OPENBLAS_CORETYPE`` pins
    it, e.g. to Haswell's AVX2 kernels on an AVX-512 machine) and faiss's OpenMP (the HNSW search)."""
    from threadpoolctl import threadpool_info

    import faiss

    parts = []
    for info in threadpool_info():
        if info.get("user_api") == "blas" and "numpy" in info.get("filepath", ""):
            parts.append(f"numpy BLAS {info.get('internal_api')} {info.get('architecture') or '?'} "
                         f"{info.get('num_threads')} threads")
    if os.environ.get("OPENBLAS_CORETYPE") is not None:
        parts.append(f"OPENBLAS_CORETYPE={os.environ['OPENBLAS_CORETYPE']}")
    parts.append(f"faiss {faiss.omp_get_max_threads()} OpenMP threads")
    return ", ".join(parts)


def _mean(v: list[float]) -> float | None:
    v = [x for x in v if x is not None]
    return float(np.mean(v)) if v else None


def _tails(seconds: list[float]) -> dict[str, float]:
    """median / p90 / p99 / max / mean in ms (presist report's statistics: reloc.summary.time_stats)."""
    from presist.reloc.summary import time_stats

    st = time_stats(list(seconds)) or {}
    return {k: 1e3 * st[k] for k in ("median", "p90", "p99", "max", "mean")} if st else \
        {k: float("nan") for k in ("median", "p90", "p99", "max", "mean")}


# ----------------------------------------------------------------------------- demo map


def cold_start(map_dir: Path, ds: Dataset, queries: list[ImageRecord],
               feats: dict[str, tuple[np.ndarray, np.ndarray]]) -> dict[str, Any]:
    """What a robot that has just loaded its map sees, with the default configuration: a fresh
    ``PersistentMap.load``, ``Localizer.prepare`` (the saved graph opened, memory-mapped), then
    every query in order, the first apart from the rest. ``lazy_build_s``: what the first query paid
    when the graph was built inside it (a one-thread build of the same graph, timed here)."""
    from presist.mapping import PersistentMap
    from presist.mapping.descriptor_index import build_hnsw
    from presist.reloc.localize import LocalizeConfig, Localizer, query_intrinsics

    t0 = time.perf_counter()
    pmap = PersistentMap.load(map_dir)
    read = time.perf_counter() - t0
    loc = Localizer(pmap, LocalizeConfig())
    info = loc.prepare()
    times, match = [], []
    for im in queries:
        kp, desc = feats[im.name]
        Kq, dist, size = query_intrinsics(pmap, ds, im)
        res = loc.localize_features(im, kp, desc, Kq, dist, size)
        times.append(res.time_s)
        match.append(res.time_match_s)
    t0 = time.perf_counter()
    build_hnsw(pmap.unit_descriptors())
    lazy = time.perf_counter() - t0
    return {"read_s": read, "prepare_s": info["prepare_s"], "load_s": read + info["prepare_s"],
            "index": info.get("index"), "search": info.get("search"),
            "first_ms": 1e3 * times[0], "first_match_ms": 1e3 * match[0],
            "rest": _tails(times[1:]), "rest_match": _tails(match[1:]), "lazy_build_s": lazy, "load": _load()}

EXACT = "exact numpy"  # the reference row of each pruning choice


def demo_configs(ks: list[int], efs: list[int]) -> list[tuple[str, dict[str, Any]]]:
    """(label, spec): pruning none / after / before matching x full map (exact, HNSW at each ef) /
    retrieval (each k; candidate sets are searched exactly) x backend."""
    out: list[tuple[str, dict[str, Any]]] = []
    prunes = {"none": {"enabled": False}, "after": {"before_matching": False}, "before": {"before_matching": True}}
    for name, pr in prunes.items():
        out.append((f"{name} / full / {EXACT}", {"prune": pr, "method": "brute"}))
        for ef in efs:
            out.append((f"{name} / full / hnsw ef={ef}", {"prune": pr, "method": "hnsw", "ef": ef}))
        for k in ks:
            out.append((f"{name} / retrieval k={k} / {EXACT}", {"prune": pr, "k": k, "method": "brute"}))
    # The graph's vector storage: float32 beside the default fp16, same walk settings.
    out.append((f"after / full / hnsw ef={efs[0]} flat", {"prune": prunes["after"], "method": "hnsw", "ef": efs[0],
                                                          "storage": "flat"}))
    out.append(("before / full / exact torch", {"prune": prunes["before"], "backend": "torch", "method": "brute"}))
    out.append((f"before / retrieval k={ks[0]} / exact torch",
                {"prune": prunes["before"], "k": ks[0], "backend": "torch", "method": "brute"}))
    return out


def bench_demo(demo_dir: Path, map_name: str, n_queries: int, ks: list[int], repeats: int,
               efs: list[int], only: list[str] | None = None, interleave: bool = True,
               labels: list[str] | None = None) -> dict[str, Any]:
    """``only``: the rows whose label contains one of these; ``labels``: exactly these rows (the
    exact full-map row of each pruning choice stays in both: the others are compared with it)."""
    from presist.mapping import PersistentMap
    from presist.mapping.dataset import load
    from presist.reloc.localize import LocalizeConfig, Localizer, query_intrinsics, select_queries

    ds = load(demo_dir / "dataset")
    pmap = PersistentMap.load(demo_dir / map_name)
    # The map's saved HNSW graph: a map written before it existed gets it now (once, with a message).
    first_open = pmap.descriptor_index().info()
    queries = select_queries(ds)
    if n_queries and n_queries < len(queries):
        # Evenly over the days, so every day since mapping is in.
        queries = [queries[i] for i in np.linspace(0, len(queries) - 1, n_queries).round().astype(int)]
    feats = {}
    probe = Localizer(pmap, LocalizeConfig(), feature_cache=demo_dir / "query_features")
    for im in queries:
        feats[im.name] = probe.features(ds, im.name)
    n_feat = float(np.mean([len(f[0]) for f in feats.values()]))
    out: dict[str, Any] = {"map": str(demo_dir / map_name), "points": len(pmap), "queries": len(queries),
                           "features_per_query": n_feat, "k": ks, "load_before": _load(),
                           "index_first_open": first_open, "interleave": interleave, "rows": {}}
    out["cold"] = cold_start(demo_dir / map_name, ds, queries, feats)
    configs = demo_configs(ks, efs)
    if only:
        # The exact full-map row of each pruning choice stays: the others are compared with it.
        configs = [(lb, sp) for lb, sp in configs if lb.endswith(f"/ full / {EXACT}") or any(o in lb for o in only)]
    if labels:
        configs = [(lb, sp) for lb, sp in configs if lb.endswith(f"/ full / {EXACT}") or lb in labels]
    built: list[tuple[str, dict[str, Any], Any, float]] = []
    for label, spec in configs:
        match: dict[str, Any] = {"backend": spec.get("backend", "numpy"), "method": spec["method"]}
        if "ef" in spec:
            match["hnsw_ef_search"] = spec["ef"]
        if "storage" in spec:
            match["hnsw_storage"] = spec["storage"]
        if spec.get("k"):
            match["retrieval"] = {"method": "bow", "k": spec["k"]}
        conf = LocalizeConfig(prune=spec["prune"], match=match)
        loc = Localizer(pmap, conf)
        t0 = time.perf_counter()
        loc.prepare()  # what presist localize does before its first query
        built.append((label, match, loc, time.perf_counter() - t0))
    # Interleaved: each query runs every configuration in turn, so a busy spell of the shared
    # machine slows all rows alike instead of whichever row happened to run then.
    # Interleaving leaves each configuration's index cold in the caches (the one before evicted
    # it); ``interleave=False`` runs each configuration over all queries, as ``presist localize`` does.
    per_row: dict[str, list[dict[str, Any]]] = {label: [] for label, *_ in built}
    first: dict[str, dict[str, Any]] = {}  # each configuration's first query after prepare()
    groups = [built] if interleave else [[b] for b in built]
    import faiss

    stats = faiss.cvar.hnsw_stats  # faiss's HNSW search counters (process-wide)
    passes = [(group, rep) for group in groups for rep in range(repeats)]
    for group, rep in passes:
        for im in queries:
            kp, desc = feats[im.name]
            Kq, dist, size = query_intrinsics(pmap, ds, im)
            for label, _, loc, _ in group:
                stats.reset()
                c0 = time.process_time()
                res = loc.localize_features(im, kp, desc, Kq, dist, size)
                cpu = time.process_time() - c0  # all threads of this process
                # The graph walk's distance computations: its cost, counted (load does not change it).
                r = {**res.row(), "cpu_s": cpu, "ndis": int(stats.ndis)}
                if label not in first:
                    first[label] = r
                elif rep == repeats - 1:
                    per_row[label].append(r)
    for label, match, loc, build in built:
        per = per_row[label] or [first[label]]
        mi = [r["match_info"] for r in per]
        tails = _tails([r["time_s"] for r in per])
        mtails = _tails([r["time_match_s"] for r in per])
        out["rows"][label] = {
            "match_conf": match,
            "search": mi[0].get("search"),
            "build_s": build,  # Localizer.prepare(): the map's graph opened, retrieval built
            "first_ms": 1e3 * first[label]["time_s"],
            **{f"{k}_ms": v for k, v in tails.items()},
            "match_median_ms": mtails["median"], "match_p99_ms": mtails["p99"],
            "time_ms": 1e3 * _mean([r["time_s"] for r in per]),
            "cpu_ms": 1e3 * _mean([r["cpu_s"] for r in per]),
            "match_ms": 1e3 * _mean([r["time_match_s"] for r in per]),
            "retrieval_ms": 1e3 * (_mean([m.get("time_retrieval_s", 0.0) for m in mi]) or 0.0),
            "prune_ms": 1e3 * _mean([r["time_prune_s"] for r in per]),
            "ransac_ms": 1e3 * _mean([r["time_ransac_s"] for r in per]),
            "searched": _mean([m["n_searched"] for m in mi]),
            "fallbacks": int(sum(bool(m.get("fallback")) for m in mi)),
            "kept": _mean([r["n_kept"] for r in per]),
            "inlier_pct": 100 * _mean([r["inlier_ratio"] for r in per]),
            "iterations": _mean([r["iterations"] for r in per]),
            "localized_pct": 100 * float(np.mean([r["success"] for r in per])),
            "t_err_m": float(np.median([r["t_err"] for r in per if r["t_err"] is not None] or [np.nan])),
            # HNSW rows: fp16 distance computations per query feature (searched with the graph)
            "ndis_per_feature": (float(np.sum([r["ndis"] for r in per]) / max(1, np.sum([r["n_features"] for r in per])))
                                 if mi[0].get("search") == "hnsw" else None),
        }
        print(f"  demo {label:40s} {out['rows'][label]['time_ms']:7.1f} ms  inl {out['rows'][label]['inlier_pct']:.2f} %"
              f"  searched {out['rows'][label]['searched']:.0f}", flush=True)
    out["load_after"] = _load()
    return out


# ----------------------------------------------------------------------------- synthetic maps


def synthetic_world(n_points: int, per_image: int, seed: int = 0) -> dict[str, Any]:
    """Images along a corridor (x axis, looking +z); image i's own points lie in its view."""
    rng = np.random.default_rng(seed)
    stride = per_image * 2 // 3
    n_images = max(2, int(np.ceil((n_points - per_image) / stride)) + 1)
    n = stride * (n_images - 1) + per_image
    home = np.minimum(np.arange(n) // stride, n_images - 1)
    cx = home * 0.5
    xyz = np.c_[cx + rng.uniform(-3, 3, n), rng.uniform(-2, 2, n), rng.uniform(4, 10, n)]
    desc = np.abs(rng.standard_normal((n, 128), dtype=np.float32))
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    image_rows = [np.arange(i * stride, i * stride + per_image) for i in range(n_images)]
    short = rng.random(n) < 0.2
    q25 = np.where(short, 0.3, 30.0) * DAY
    bank = FilterBank.from_quantiles(q25, 3 * q25, t0=np.zeros(n))
    return {"xyz": xyz, "desc": desc, "image_rows": image_rows, "home": home, "short": short, "bank": bank,
            "n_images": n_images}


def synthetic_query(w: dict[str, Any], image: int, rng: np.random.Generator, n_feat: int = 3400,
                    n_true: int = 1000) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(keypoints, descriptors, planted map rows) of a query at ``image``'s pose."""
    own = np.flatnonzero(w["home"] == image)
    pick = rng.choice(own, min(n_true, len(own)), replace=False)
    cx = image * 0.5
    Xc = w["xyz"][pick] - np.array([cx, 0.0, 0.0])
    kp = Xc[:, :2] / Xc[:, 2:] * F + K[:2, 2] + rng.normal(0, 0.7, (len(pick), 2))
    moved = w["short"][pick]  # these objects left: same look, elsewhere in the image
    kp[moved] = rng.uniform((0, 0), SIZE, (int(moved.sum()), 2))
    d = w["desc"][pick] + 0.02 * rng.standard_normal((len(pick), 128), dtype=np.float32)
    noise = np.abs(rng.standard_normal((n_feat - len(pick), 128), dtype=np.float32))
    desc = np.vstack([d, noise]).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    kp = np.vstack([kp, rng.uniform((0, 0), SIZE, (n_feat - len(pick), 2))])
    return kp, desc, pick


def bench_synthetic(n_points: int, per_image: int, n_queries: int, brute_max: int, k: int,
                    backends: list[str], hnsw_max: int, ef: int) -> dict[str, Any]:
    t0 = time.perf_counter()
    w = synthetic_world(n_points, per_image)
    gen = time.perf_counter() - t0
    n = len(w["desc"])
    rng = np.random.default_rng(1)
    images = rng.choice(w["n_images"], n_queries, replace=False)
    qs = [synthetic_query(w, int(i), rng) for i in images]
    t_q = 3 * DAY
    pc = PruneConfig(threshold=0.25, before_matching=True)
    res: dict[str, Any] = {"points": n, "images": w["n_images"], "per_image": per_image, "queries": n_queries,
                           "generate_s": gen, "load": _load(), "rows": {}}
    plans = [(f"retrieval / {b}", {"method": "brute", "backend": b, "retrieval": {"method": "bow", "k": k}})
             for b in backends]
    if n_points <= hnsw_max:  # the size asked for (the strip rounds it up)
        plans = [(f"hnsw ef={ef}", {"method": "hnsw", "hnsw_ef_search": ef})] + plans
    if n <= brute_max:
        plans = [(f"brute / {b}", {"method": "brute", "backend": b}) for b in backends] + plans
    for label, mconf in plans:
        tracemalloc.start()
        t0 = time.perf_counter()
        mm = MapMatcher(w["desc"], mconf, visibility=lambda: w["image_rows"])
        mm.prepare(True)
        build = time.perf_counter() - t0
        _, peak_build = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        times: dict[str, list[float]] = {"match": [], "retrieval": [], "prune": [], "ransac": []}
        inl, found, fallbacks = [], [], 0
        cpu = []
        for kp, desc, pick in qs:
            c0 = time.process_time()
            st = mm.match(desc, t_q, w["bank"], pc)
            r = estimate_pose(kp[st.query_idx], w["xyz"][st.map_idx], K, None, RansacConfig(), "ours", SIZE, seed=0)
            cpu.append(time.process_time() - c0)
            times["match"].append(st.time_match_s)
            times["retrieval"].append(st.info.get("time_retrieval_s", 0.0))
            times["prune"].append(st.time_prune_s)
            times["ransac"].append(r.time_s)
            inl.append(r.n_inliers / max(st.n_kept, 1))
            planted = dict(zip(range(len(pick)), pick.tolist()))
            found.append(np.mean([planted.get(int(q)) == int(m) for q, m in zip(st.query_idx, st.map_idx)]))
            fallbacks += int(bool(st.info.get("fallback")))
        _, peak_q = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        ms = {key: 1e3 * float(np.mean(v)) for key, v in times.items()}
        total = [a + b + c for a, b, c in zip(times["match"], times["prune"], times["ransac"])]
        res["rows"][label] = {
            **{f"{k}_ms": v for k, v in _tails(total).items() if k != "mean"},
            "build_s": build, "time_ms": ms["match"] + ms["prune"] + ms["ransac"], "cpu_ms": 1e3 * float(np.mean(cpu)), **{f"{k_}_ms": v for k_, v in ms.items()},
            "inlier_pct": 100 * float(np.mean(inl)), "correct_match_pct": 100 * float(np.mean(found)),
            "fallbacks": fallbacks, "peak_build_mb": peak_build / 2**20, "peak_query_mb": peak_q / 2**20,
        }
        del mm
        row = res["rows"][label]
        print(f"  {n:>8d} pts {label:20s} {row['time_ms']:8.1f} ms/query (build {build:.1f} s, "
              f"peak {row['peak_build_mb']:.0f} MB)", flush=True)
    res["map_mb"] = w["desc"].nbytes / 2**20
    return res


# ----------------------------------------------------------------------------- output


def _ms(v: float | None, spec: str = ".1f") -> str:
    return "—" if v is None or v != v else format(v, spec)


def pruning_table(d: dict[str, Any]) -> list[str]:
    """Pruning against ``none`` on the same map and queries, per full-map search: does it pay?"""
    rows = d["rows"]
    searches = [lb.split(" / ", 2)[2] for lb in rows if lb.startswith("none / full / ")]
    out = ["| search | pruning | query median ms | p99 ms | Δ median vs none | match median ms | RANSAC ms "
           "| iter. | inl. % | localized |", "|---|---|---|---|---|---|---|---|---|---|"]
    for search in searches:
        base = rows.get(f"none / full / {search}")
        for prune in ("none", "after", "before"):
            r = rows.get(f"{prune} / full / {search}")
            if r is None or "median_ms" not in r:
                continue
            delta = r["median_ms"] - base["median_ms"] if base and "median_ms" in base else None
            out.append(f"| {search} | {prune} | {_ms(r['median_ms'])} | {_ms(r['p99_ms'])} | "
                       f"{'—' if delta is None or prune == 'none' else format(delta, '+.1f')} | "
                       f"{_ms(r.get('match_median_ms'))} | {_ms(r['ransac_ms'])} | {r['iterations']:.0f} | "
                       f"{r['inlier_pct']:.2f} | {r['localized_pct']:.0f} % |")
    return out


GOALS = {"demo_median_ms": 30.0, "demo_p99_ms": 60.0, "retrieval_1e6_median_ms": 150.0}
DEFAULT_ROW = "after / full / hnsw ef=12"  # what `presist localize` runs with no options (CPU)


def goal_lines(doc: dict[str, Any]) -> list[str]:
    """The issue's goals against this run: met or missed, with the machine's load beside them."""
    out = []
    load = (doc.get("run") or {}).get("load_start") or doc.get("load_start")
    demo = doc.get("demo") or {}
    rows = demo.get("rows", {})

    def demo_goal(what: str, median: float, p99: float) -> str:
        ok = median <= GOALS["demo_median_ms"] and p99 <= GOALS["demo_p99_ms"]
        return (f"* {what}: median {median:.1f} ms, p99 {p99:.1f} ms against ≤ {GOALS['demo_median_ms']:g} / "
                f"≤ {GOALS['demo_p99_ms']:g} ms: **{'met' if ok else 'missed'}**")

    cold = demo.get("cold")
    if cold and cold["rest"]["median"] == cold["rest"]["median"]:
        out.append(demo_goal("pruned query on the demo map, the default configuration as `presist localize` runs it "
                             "(the cold start: a fresh map load, the queries after the first, in order)",
                             cold["rest"]["median"], cold["rest"]["p99"]))
    r = rows.get(DEFAULT_ROW)
    if r is not None and "median_ms" in r:
        how = {True: "rows interleaved", False: "each row over all queries in turn"}.get(demo.get("interleave"), "")
        out.append(demo_goal(f"the same in the row `{DEFAULT_ROW}`" + (f" ({how})" if how else ""),
                             r["median_ms"], r["p99_ms"]))
    big = [s_ for s_ in doc.get("synthetic") or [] if s_["points"] >= 1_000_000]
    for s_ in big:
        for label, rr in s_["rows"].items():
            if label.startswith("retrieval") and "median_ms" in rr:
                ok = rr["median_ms"] <= GOALS["retrieval_1e6_median_ms"]
                out.append(f"* {s_['points']:,}-point map, `{label}`: median {rr['median_ms']:.1f} ms against "
                           f"≤ {GOALS['retrieval_1e6_median_ms']:g} ms: **{'met' if ok else 'missed'}**")
    if out:
        if isinstance(load, (list, tuple)):
            load = " ".join(f"{x:g}" for x in load)
        out = ["Goals (" + (f"load average at the run's start {load}" if load else "load not recorded")
               + "; timings on a machine shared with other jobs are upper bounds):", "", *out, ""]
    return out


def markdown(doc: dict[str, Any]) -> str:
    """The tables of a bench_query.json (also rendered into the docs by scripts/docs_tables.py)."""
    lines = [f"machine: {doc['machine']}", "", *goal_lines(doc)]
    if doc.get("demo"):
        d = doc["demo"]
        lines += [f"Demo map {d['map']}: {d['points']} points, {d['queries']} queries, "
                  f"{d['features_per_query']:.0f} features/query; "
                  f"load {d['load_before']} -> {d['load_after']}", ""]
        c = d.get("cold")
        if c:
            idx = c.get("index") or {}
            lines += ["Cold start, default configuration (`presist localize` with no options): a fresh map load, "
                      "then the queries in order.", "",
                      "| map read | index open | load total | first query | rest: median | p90 | p99 | max "
                      "| first match / rest median | before: graph built in the first query |",
                      "|---|---|---|---|---|---|---|---|---|---|",
                      f"| {c['read_s']:.2f} s | {_ms(1e3 * idx['time_s'] if idx.get('time_s') is not None else None)} ms "
                      f"({idx.get('source', '—')}{', mmap' if idx.get('mmap') else ''}) | {c['load_s']:.2f} s | "
                      f"{c['first_ms']:.1f} ms | {_ms(c['rest']['median'])} ms | {_ms(c['rest']['p90'])} ms | "
                      f"{_ms(c['rest']['p99'])} ms | {_ms(c['rest']['max'])} ms | {c['first_match_ms']:.1f} / "
                      f"{_ms(c['rest_match']['median'])} ms | {c['lazy_build_s']:.1f} s |", ""]
        if any("median_ms" in r for r in d["rows"].values()):
            lines += ["Pruning against no pruning, same map and queries (full-map search):", "", *pruning_table(d), ""]
        lines += ["| pruning / candidates / backend | first ms | median | p90 | p99 | max | mean | CPU ms | match "
                  "med. / p99 | (retrieval) | prune | RANSAC | points searched | dist. / feature | fallbacks | inl. % "
                  "| Δ inl. vs full | iter. | localized | t err |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        rows = d["rows"]
        for label, r in rows.items():
            ref = rows.get(label.split(" / ")[0] + f" / full / {EXACT}", r)
            lines.append(f"| {label} | {_ms(r.get('first_ms'))} | {_ms(r.get('median_ms'))} | {_ms(r.get('p90_ms'))} | "
                         f"{_ms(r.get('p99_ms'))} | {_ms(r.get('max_ms'))} | {r['time_ms']:.1f} | {r['cpu_ms']:.1f} | "
                         f"{_ms(r.get('match_median_ms', r['match_ms']))} / {_ms(r.get('match_p99_ms'))} | "
                         f"{r['retrieval_ms']:.1f} | "
                         f"{r['prune_ms']:.2f} | {r['ransac_ms']:.1f} | {r['searched']:.0f} | "
                         f"{_ms(r.get('ndis_per_feature'), '.0f')} | {r['fallbacks']} | "
                         f"{r['inlier_pct']:.2f} | {r['inlier_pct'] - ref['inlier_pct']:+.2f} | {r['iterations']:.0f} | "
                         f"{r['localized_pct']:.0f} % | {r['t_err_m']:.3f} m |")
        lines.append("")
    if doc.get("synthetic"):
        lines += ["| map points | images | method | query median ms | p99 | max | mean | CPU ms | match | (retrieval) "
                  "| prune | RANSAC | correct matches % | inl. % | build s | peak MB (build / queries) | load |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for s in doc["synthetic"]:
            for label, r in s["rows"].items():
                lines.append(f"| {s['points']:,} | {s['images']} | {label} | {_ms(r.get('median_ms'))} | "
                             f"{_ms(r.get('p99_ms'))} | {_ms(r.get('max_ms'))} | {r['time_ms']:.1f} | {r['cpu_ms']:.1f} | "
                             f"{r['match_ms']:.1f} | "
                             f"{r['retrieval_ms']:.1f} | {r['prune_ms']:.2f} | {r['ransac_ms']:.1f} | "
                             f"{r['correct_match_pct']:.1f} | {r['inlier_pct']:.1f} | {r['build_s']:.1f} | "
                             f"{r['peak_build_mb']:.0f} / {r['peak_query_mb']:.0f} | {s['load']} |")
        lines.append("")
    lines.append(f"peak RSS of the benchmark process: {doc['peak_rss_mb']:.0f} MB")
    return "\n".join(lines) + "\n"


def write_outputs(out: Path, doc: dict[str, Any]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_query.json").write_text(json.dumps(doc, indent=2) + "\n")
    md = markdown(doc)
    (out / "bench_query.md").write_text(md)
    print(md, end="")
    if doc.get("synthetic"):
        plot(out / "cost_vs_map_size.png", doc)


def plot(path: Path, doc: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.6))
    series: dict[str, list[tuple[int, float]]] = {}
    for s in doc["synthetic"]:
        for label, r in s["rows"].items():
            series.setdefault(label, []).append((s["points"], r.get("median_ms", r["time_ms"])))
    for label, pts in series.items():
        x, y = zip(*sorted(pts))
        ax.plot(x, y, "o-", label=f"synthetic: {label}")
    if doc.get("demo"):
        d = doc["demo"]
        marks = [(f"none / full / {EXACT}", "s"), (f"before / full / {EXACT}", "^"),
                 (f"before / retrieval k={d['k'][0]} / {EXACT}", "*")]
        marks += [(f"{p} / full / hnsw ef={ef}", m) for ef in d.get("hnsw_ef", [])[:1]
                  for p, m in (("none", "D"), ("before", "v"))]
        for label, marker in marks:
            if label in d["rows"]:
                r = d["rows"][label]
                ax.plot([d["points"]], [r.get("median_ms", r["time_ms"])], marker, ms=10, label=f"demo map: {label}")
    ax.axhline(150, color="grey", ls=":", lw=1)
    ax.text(0.01, 150, "goal 1e6 points: 150 ms", fontsize=7, va="bottom", color="grey",
            transform=ax.get_yaxis_transform())
    ax.axhline(30, color="grey", ls=":", lw=1)
    ax.text(0.01, 30, "goal demo: 30 ms", fontsize=7, va="bottom", color="grey", transform=ax.get_yaxis_transform())
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("map points")
    ax.set_ylabel("matching + pruning + RANSAC per query, median (ms)")
    ax.set_title(f"query cost vs map size ({doc['machine']}; load {doc['load_start']})", fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--demo-dir", type=Path, help="a presist demo output directory (skipped when not given)")
    p.add_argument("--map", default="map_oracle", help="map inside --demo-dir (map_oracle)")
    p.add_argument("--queries", type=int, default=40, help="demo queries timed, spread over the days (40; 0: all)")
    p.add_argument("--only", nargs="+", metavar="TEXT",
                   help="demo: only the rows whose label contains one of these (and the exact full-map rows)")
    p.add_argument("--no-interleave", action="store_true",
                   help="demo: run each configuration over all queries in turn (warm caches, as presist localize)")
    p.add_argument("--repeats", type=int, default=1, help="passes over the demo queries; the last one is reported")
    p.add_argument("--k", type=int, nargs="+", default=[10, 20, 5], help="retrieved map images (demo: each; synthetic: the first)")
    p.add_argument("--sizes", type=float, nargs="*", default=None,
                   help="synthetic map sizes (1e4 1e5 1e6; with --goals: 1e6)")
    p.add_argument("--per-image", type=int, default=1500, help="synthetic: points each map image observes")
    p.add_argument("--synthetic-queries", type=int, default=10)
    p.add_argument("--brute-max", type=float, default=2e5, help="brute force only up to this many points")
    p.add_argument("--backends", nargs="+", default=["numpy", "torch"], choices=["numpy", "torch"])
    p.add_argument("--hnsw-ef", type=int, nargs="+", default=[12, 16],
                   help="HNSW search candidates (demo: each; synthetic: the first)")
    p.add_argument("--hnsw-max", type=float, default=1e5,
                   help="HNSW only up to this many points (its one-thread build takes minutes at 1e5 random points)")
    p.add_argument("--threads", type=int, default=0, help="BLAS / torch threads (0: the library defaults)")
    p.add_argument("--out", type=Path, default=Path("/tmp/bench_query"))
    p.add_argument("--replot", type=Path, metavar="JSON", help="only redraw tables and plot from a bench_query.json")
    p.add_argument("--goals", action="store_true",
                   help="only what the issue's goals are judged on, quickly: the demo's cold start, the default "
                        "row and `none` (same search) beside the exact rows, not interleaved, and the 10^6-point "
                        "map with retrieval on numpy (overrides --only --hnsw-ef --k --backends --no-interleave; "
                        "--sizes, when given, replaces 1e6)")
    args = p.parse_args(argv)
    labels: list[str] | None = None
    if args.goals:
        ef = int(DEFAULT_ROW.rsplit("=", 1)[1])
        args.hnsw_ef, args.k, args.backends, args.no_interleave = [ef], [10], ["numpy"], True
        args.only, labels = None, [DEFAULT_ROW, DEFAULT_ROW.replace("after /", "none /", 1)]
    if args.sizes is None:
        args.sizes = [1e6] if args.goals else [1e4, 1e5, 1e6]
    if args.replot is not None:
        write_outputs(args.out, json.loads(args.replot.read_text()))
        return 0
    import platform

    import torch

    if args.threads > 0:
        from threadpoolctl import threadpool_limits

        threadpool_limits(args.threads)
        torch.set_num_threads(args.threads)
        import faiss  # loaded after threadpool_limits saw the pools: its OpenMP threads set here

        faiss.omp_set_num_threads(args.threads)

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import provenance

    run_meta = provenance.run_info(None if argv is None else [sys.argv[0], *argv])
    dev = "cuda: " + torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    doc: dict[str, Any] = {"machine": f"{os.cpu_count()} CPU cores, torch {torch.get_num_threads()} threads, {dev}, "
                                      f"{platform.processor() or platform.machine()}; {_threads()}",
                           "load_start": _load(), "goals_only": bool(args.goals)}
    t0 = time.perf_counter()
    if args.demo_dir is not None:
        print(f"demo map ({args.demo_dir}) ...", flush=True)
        doc["demo"] = bench_demo(args.demo_dir, args.map, args.queries, args.k, args.repeats, args.hnsw_ef,
                                 args.only, not args.no_interleave, labels)
        doc["demo"]["hnsw_ef"] = args.hnsw_ef
    doc["synthetic"] = []
    for size in args.sizes:
        print(f"synthetic map, {int(size):,} points ...", flush=True)
        doc["synthetic"].append(bench_synthetic(int(size), args.per_image, args.synthetic_queries,
                                                int(args.brute_max), args.k[0], args.backends,
                                                int(args.hnsw_max), args.hnsw_ef[0]))
    doc["wall_s"] = time.perf_counter() - t0
    doc["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    doc["run"] = provenance.finish(run_meta)
    write_outputs(args.out, doc)
    print(f"bench_query: {doc['wall_s']:.0f} s -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
