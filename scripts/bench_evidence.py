"""The evidence step's cost per query (``reloc.evidence.query_evidence``) for each detector.

Localizes a dataset's queries once (no pruning, cached SIFT), then times the evidence step of
every localized query for each detector: ``inlier`` (visibility only), ``guided`` / ``graded``
(visibility + the guided search near each expected-visible point's projection). CPU seconds
(``time.process_time``, so a loaded machine inflates them less than wall time) and wall ms;
min / median / max over queries of the best of --repeat runs. The fsynced log line and the
filter update are not included (the same for every detector).

    python scripts/bench_evidence.py MAPDIR DATASET [--feature-cache DIR] [--graded MODEL_JSON] [--queries 20]
        [--out docs/results/bench/evidence.json]

``--out FILE.json`` also saves the numbers with the command, date and machine (the docs' table is
rendered from that file).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))
import provenance  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    import numpy as np

    from presist.mapping import PersistentMap
    from presist.mapping.dataset import load
    from presist.mapping.visibility import map_views
    from presist.reloc.evidence import DetectionModel, query_evidence
    from presist.reloc.localize import LocalizeConfig, Localizer, query_intrinsics, select_queries
    from presist.reloc.pruning import PruneConfig

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("map")
    ap.add_argument("dataset")
    ap.add_argument("--feature-cache")
    ap.add_argument("--graded", metavar="MODEL_JSON", help="a graded model (default: the built-in default if graded)")
    ap.add_argument("--queries", type=int, default=20)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", type=Path, metavar="FILE.json",
                    help="also write the numbers, command, date and machine to this JSON file")
    a = ap.parse_args(argv)
    run_meta = provenance.run_info(None if argv is None else [sys.argv[0], *argv])
    pmap, ds = PersistentMap.load(a.map), load(a.dataset)
    loc = Localizer(pmap, LocalizeConfig(prune=PruneConfig(enabled=False)), a.feature_cache)
    t = time.process_time()
    views = map_views(pmap.reconstruction, pmap.point_ids)
    print(f"map_views: {time.process_time() - t:.2f} s CPU once per run ({len(pmap.xyz)} points, "
          f"{len(views.point_idx)} track elements)")
    models = {"inlier": DetectionModel.inlier_default(), "guided": DetectionModel(detector="guided")}
    graded = DetectionModel.load(a.graded) if a.graded else DetectionModel()
    if graded.detector == "graded":
        models["graded"] = graded
        if graded.support:  # what the support test (a min filter over the image) costs
            models["graded, no support test"] = DetectionModel.from_dict({**graded.to_dict(), "support": None})
    queries = select_queries(ds)[: a.queries]
    res: dict[str, list[tuple[float, float]]] = {k: [] for k in models}
    for im in queries:
        got = loc.localize_one(ds, im)
        if not got.success:
            continue
        K, dist, size = query_intrinsics(pmap, ds, im)
        args = (pmap, views, np.asarray(got.cam_from_map), K, dist, size, got.inlier_rows)
        kw = {"kp": got.keypoints, "qdesc": got.descriptors, "map_desc": loc.desc, "inlier_kp": got.inlier_keypoints}
        for name, m in models.items():
            best = (np.inf, np.inf)
            for _ in range(a.repeat):
                c, w = time.process_time(), time.perf_counter()
                query_evidence(*args, m, **kw)
                best = min(best, (time.process_time() - c, time.perf_counter() - w))
            res[name].append(best)
    for name, v in res.items():
        cpu, wall = (np.array(x) * 1e3 for x in zip(*v))
        print(f"{name:24s} {len(v)} queries: CPU ms min {cpu.min():.1f} median {np.median(cpu):.1f} max {cpu.max():.1f}; "
              f"wall ms median {np.median(wall):.1f}")
    if a.out is not None:
        rows = []
        for name, v in res.items():
            cpu, wall = (np.array(x) * 1e3 for x in zip(*v))
            rows.append({"detector": name, "queries": len(v), "cpu_ms_min": float(cpu.min()),
                         "cpu_ms_median": float(np.median(cpu)), "cpu_ms_max": float(cpu.max()),
                         "wall_ms_median": float(np.median(wall))})
        provenance.write_json(a.out, {"run": provenance.finish(run_meta), "points": len(pmap.xyz),
                                      "repeat": a.repeat, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
