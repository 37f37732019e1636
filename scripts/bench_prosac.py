"""Benchmark: PROSAC in our EPnP RANSAC against OpenCV's USAC PROSAC, on the demo's own matches.

Every query of a ``presist demo`` directory is matched once against one of its maps, without
pruning (the demo's cached query SIFT); then the same correspondences go to

* ``ours uniform``: our EPnP RANSAC as the demo runs it;
* ``ours PROSAC [S(t)]`` / ``[ExMaps]`` / ``[S(t) x ExMaps]`` / ``[random]``: PROSAC
  (``reloc.prosac``) ordered by the survival S(t) of each match's point (the map's filters at the
  query time), by ExMaps' visibility score (the map's observations, ``reloc.exmaps``), by their
  product, and by a random quality: the control that shows what the stopping rule alone does with
  an order that knows nothing; ``stop: all``: the same order with RANSAC's adaptive rule on all
  correspondences instead of PROSAC's subset rule;
* ``opencv USAC uniform`` / ``opencv USAC PROSAC [S(t)]`` / ``[random]``: ``cv2.solvePnPRansac``
  with ``cv2.UsacParams`` (``SAMPLING_UNIFORM`` / ``SAMPLING_PROSAC`` on the matches sorted best
  first, the same confidence 0.99, the same 8 px threshold, RANSAC score, inner LO, seeded).

Per variant: inliers of the final pose (counted by one rule for all: reprojection error under
8 px), iterations to termination (ours; OpenCV does not expose its count), iterations until the
final inlier set was found (ours: the last new best hypothesis; OpenCV: the smallest
``maxIterations`` whose run ends with the same inlier count, found by bisection -- a seeded USAC run
with a lower cap is a prefix of the full one), time, pose errors. Our PROSAC draws 4-point EPnP
samples, OpenCV's PnP draws 3-point P3P samples, so iteration counts to the same confidence differ
by design (``1/w^4`` vs ``1/w^3`` trials); the comparison is of what ordering does to each.

    python scripts/bench_prosac.py DEMO_DIR [--map vis] [--limit N] [--out docs/results/anchor/prosac.json]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import provenance  # noqa: E402

DAY = 86400.0
OURS = ("ours uniform", "ours PROSAC [S(t)]", "ours PROSAC [ExMaps]", "ours PROSAC [S(t) x ExMaps]",
        "ours PROSAC [random]", "ours PROSAC [S(t)], stop: all", "ours PROSAC [ExMaps], stop: all")
OPENCV = ("opencv USAC uniform", "opencv USAC PROSAC [S(t)]", "opencv USAC PROSAC [random]")


def prepare(demo: Path, map_name: str, limit: int | None, cache: Path | None = None) -> list[dict[str, Any]]:
    """Per query: the unpruned matches' 2D points (OpenCV pixels), 3D points, qualities, K, truth;
    ``cache``: a pickle of them, reused when it exists (matching is the slow part)."""
    import pickle

    if cache is not None and cache.exists():
        queries = pickle.loads(cache.read_bytes())
        return queries[:limit] if limit else queries
    from presist.mapping import PersistentMap
    from presist.mapping.dataset import load
    from presist.reloc.exmaps import exmaps_observations
    from presist.reloc.localize import LocalizeConfig, Localizer, query_intrinsics, query_seed, select_queries
    from presist.reloc.pruning import PruneConfig, survival_at
    from presist.reloc.ransac import normalize_points

    pmap = PersistentMap.load(demo / f"map_{map_name}")
    ds = load(demo / "dataset")
    loc = Localizer(pmap, LocalizeConfig(prune=PruneConfig(enabled=False)), feature_cache=demo / "query_features")
    obs = exmaps_observations(pmap)
    obs.ensure_map(pmap, ds)
    out = []
    queries = select_queries(ds)[:limit] if limit else select_queries(ds)
    for i, im in enumerate(queries):
        kp, desc = loc.features(ds, im.name)
        K, dist, size = query_intrinsics(pmap, ds, im)
        from presist.mapping.features import descriptors_to_float

        step = loc.map_matcher.match(descriptors_to_float(desc), im.time, pmap.bank, PruneConfig(enabled=False))
        rows = step.map_idx
        x = np.asarray(kp, dtype=np.float64)[step.query_idx, :2]
        out.append({
            "image": im.name, "time": float(im.time), "rows": rows, "x": x, "xn": normalize_points(x, K, dist),
            "X": np.asarray(pmap.xyz, dtype=np.float64)[rows], "K": K, "dist": dist, "size": size,
            "f": float(np.sqrt(K[0, 0] * K[1, 1])), "seed": query_seed(0, im.name),
            "q_survival": survival_at(pmap.bank, im.time, rows),
            "q_exmaps": obs.score(im.time, rows, DAY),
            "q_random": np.random.default_rng(query_seed(1, im.name)).random(len(rows)),
            "truth": im.cam_from_world, "sim3": pmap.sim3,
        })
        print(f"\rmatched {i + 1}/{len(queries)}", end="", file=sys.stderr)
    print(file=sys.stderr)
    if cache is not None and not limit:
        cache.write_bytes(pickle.dumps(out))
    return out


def _inliers(xn: np.ndarray, X: np.ndarray, R: np.ndarray, t: np.ndarray, thr: float) -> int:
    P = X @ R.T + t
    z = P[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        e = ((P[:, :2] / z[:, None] - xn) ** 2).sum(1)
    return int(((z > 0) & (e < thr * thr)).sum())


def run_ours(q: dict[str, Any], kind: str) -> dict[str, Any]:
    from presist.reloc.ransac import RansacConfig, epnp_ransac

    base = kind.split(", stop:")[0]
    quality = {"ours uniform": None, "ours PROSAC [S(t)]": q["q_survival"], "ours PROSAC [ExMaps]": q["q_exmaps"],
               "ours PROSAC [S(t) x ExMaps]": q["q_survival"] * q["q_exmaps"],
               "ours PROSAC [random]": q["q_random"]}[base]
    conf = RansacConfig(seed=0, sampler="uniform" if quality is None else "prosac",
                        prosac_stop="all" if kind.endswith("stop: all") else "subset")
    t0 = time.perf_counter()
    r = epnp_ransac(q["xn"], q["X"], conf, q["f"], seed=q["seed"], quality=quality)
    dt = time.perf_counter() - t0
    return {"pose": r.cam_from_world if r.success else None, "inliers": r.n_inliers, "iterations": r.iterations,
            "found_at": r.last_improvement, "time_s": dt, "n_star": r.extra.get("n_star")}


def _usac(q: dict[str, Any], order: np.ndarray, sampler: int, max_iters: int) -> tuple[np.ndarray | None, int, float]:
    import cv2

    from presist.reloc.refine import rodrigues_batch

    p = cv2.UsacParams()
    p.sampler = sampler
    p.confidence = 0.99
    p.threshold = 8.0 / q["f"]
    p.maxIterations = int(max_iters)
    p.randomGeneratorState = int(q["seed"] % (2**31))
    p.loMethod = cv2.LOCAL_OPTIM_INNER_LO
    p.score = cv2.SCORE_METHOD_RANSAC
    t0 = time.perf_counter()
    try:
        ok, _K, rvec, tvec, _inl = cv2.solvePnPRansac(np.ascontiguousarray(q["X"][order]),
                                                     np.ascontiguousarray(q["xn"][order]), np.eye(3), None, params=p)
    except cv2.error:
        ok = False
    dt = time.perf_counter() - t0
    if not ok or rvec is None:
        return None, 0, dt
    R = rodrigues_batch(np.asarray(rvec, dtype=np.float64).reshape(1, 3))[0]
    t = np.asarray(tvec, dtype=np.float64).reshape(3)
    return np.hstack([R, t[:, None]]), _inliers(q["xn"], q["X"], R, t, 8.0 / q["f"]), dt


def run_opencv(q: dict[str, Any], kind: str, max_iters: int = 10000) -> dict[str, Any]:
    import cv2

    n = len(q["X"])
    if kind == "opencv USAC uniform":
        order, sampler = np.arange(n), cv2.SAMPLING_UNIFORM
    else:
        key = q["q_survival"] if kind == "opencv USAC PROSAC [S(t)]" else q["q_random"]
        order = np.lexsort((np.random.default_rng(q["seed"]).random(n), -key))  # best first, ties random
        sampler = cv2.SAMPLING_PROSAC
    pose, inl, dt = _usac(q, order, sampler, max_iters)
    # Iterations until the final inlier count: the smallest cap that reaches it (runs are prefixes).
    lo, hi = 1, max_iters
    if pose is not None:
        while lo < hi:
            mid = (lo + hi) // 2
            if _usac(q, order, sampler, mid)[1] >= inl:
                hi = mid
            else:
                lo = mid + 1
    return {"pose": pose, "inliers": inl, "iterations": None, "found_at": lo if pose is not None else None,
            "time_s": dt, "n_star": None}


def _errors(q: dict[str, Any], pose: np.ndarray | None) -> tuple[float | None, float | None]:
    from presist.reloc.evaluate import query_errors

    if pose is None or q["truth"] is None:
        return None, None
    return query_errors(pose, q["truth"], q["sim3"])


def summarize(per: list[dict[str, Any]], n_corr: list[int]) -> dict[str, Any]:
    def stat(key: str) -> dict[str, float | None]:
        v = np.array([r[key] for r in per if r[key] is not None], dtype=np.float64)
        if not v.size:
            return {"mean": None, "median": None, "gmean": None}
        return {"mean": float(v.mean()), "median": float(np.median(v)),
                "gmean": float(np.exp(np.log(np.maximum(v, 1)).mean()))}

    ok = [r for r in per if r["success"]]
    te = [r["t_err"] for r in ok if r["t_err"] is not None]
    re_ = [r["r_err_deg"] for r in ok if r["r_err_deg"] is not None]
    return {
        "inlier_ratio": float(np.mean([r["inliers"] / n for r, n in zip(per, n_corr) if n])),
        "inliers": float(np.mean([r["inliers"] for r in per])),
        "iterations": stat("iterations"), "found_at": stat("found_at"),
        "time_ms": 1e3 * float(np.mean([r["time_s"] for r in per])),
        "localized": len(ok) / len(per), "t_err_m": float(np.median(te)) if te else None,
        "r_err_deg": float(np.median(re_)) if re_ else None,
    }


def markdown(doc: dict[str, Any]) -> str:
    def f(v: float | None, spec: str) -> str:
        return "—" if v is None else format(v, spec)

    lines = ["| sampler | inliers % | inliers | iterations mean / median / gmean | found at mean / median | "
             "time ms | t err | R err | localized |", "|---|---|---|---|---|---|---|---|---|"]
    for kind, s in doc["variants"].items():
        it, fa = s["iterations"], s["found_at"]
        terr = "—" if s["t_err_m"] is None else f"{100 * s['t_err_m']:.1f} cm"
        lines.append(
            f"| {kind} | {f(100 * s['inlier_ratio'], '.2f')} | {f(s['inliers'], '.1f')} | "
            f"{f(it['mean'], '.0f')} / {f(it['median'], '.0f')} / {f(it['gmean'], '.1f')} | "
            f"{f(fa['mean'], '.0f')} / {f(fa['median'], '.0f')} | {f(s['time_ms'], '.1f')} | {terr} | "
            f"{f(s['r_err_deg'], '.2f')}° | {100 * s['localized']:.0f} % |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("demo", type=Path, help="a presist demo directory (its dataset, maps and query_features)")
    ap.add_argument("--map", default="vis", help="which of its maps: map_<MAP> (vis: the best offline prior)")
    ap.add_argument("--limit", type=int, default=None, help="only the first N queries (time order)")
    ap.add_argument("--out", type=Path, help="write the numbers (and per-query rows) to this JSON file")
    ap.add_argument("--matches", type=Path, default=None,
                    help="a pickle of the matched queries: reused when it exists, written otherwise (matching is the slow part)")
    a = ap.parse_args()
    run = provenance.run_info()
    queries = prepare(a.demo, a.map, a.limit, a.matches)
    n_corr = [len(q["X"]) for q in queries]
    variants: dict[str, Any] = {}
    per_query: dict[str, list[dict[str, Any]]] = {}
    for kind in OURS + OPENCV:
        rows = []
        for q in queries:
            r = run_ours(q, kind) if kind in OURS else run_opencv(q, kind)
            t_err, r_err = _errors(q, r["pose"])
            rows.append({"image": q["image"], "success": r["pose"] is not None and r["inliers"] >= 12,
                         "inliers": r["inliers"], "iterations": r["iterations"], "found_at": r["found_at"],
                         "time_s": r["time_s"], "t_err": t_err, "r_err_deg": r_err, "n_star": r["n_star"]})
        variants[kind] = summarize(rows, n_corr)
        per_query[kind] = rows
        print(f"{kind}: {variants[kind]['inliers']:.1f} inliers, iterations {variants[kind]['iterations']}, "
              f"found at {variants[kind]['found_at']}", file=sys.stderr)
    doc = {"run": None, "demo": str(a.demo), "map": a.map, "n_queries": len(queries),
           "n_correspondences_mean": float(np.mean(n_corr)), "variants": variants, "per_query": per_query}
    doc["markdown"] = markdown(doc)
    doc["run"] = provenance.finish(run)
    print(doc["markdown"])
    if a.out:
        provenance.write_json(a.out, doc)
        print(f"-> {a.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
