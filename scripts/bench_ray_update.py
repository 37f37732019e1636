"""What the Ray evidence rule costs against the serial loop, on the demo's store: the ``table+evidence``
row (table prior, prune at 0.25, ``--update``) serial and with ``--ray`` time windows.

Reads a finished ``presist demo --out DIR`` folder (its dataset, ``map_table`` and query features;
the map is copied into ``--work`` first, nothing in DIR is written), localizes the queries with the
serial evidence loop, then with each ``--windows`` length on a local Ray cluster, and without
evidence (the ``table`` row), and writes per run: localized queries, mean inlier ratio, mean RANSAC
iterations, median position error, records logged and wall time. The windowed rule is deterministic,
so its accuracy figures have no spread over reruns (only the times do)::

    python scripts/bench_ray_update.py /tmp/demo_out --windows 600,3600,86400 --out docs/results/ray/update.json
"""
from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import provenance  # noqa: E402


def _summary(rows: list[dict[str, Any]], wall: float, records: int | None) -> dict[str, Any]:
    ratios = [r["inlier_ratio"] for r in rows if r["inlier_ratio"] is not None]
    iters = [r["iterations"] for r in rows if r["iterations"] is not None]
    terr = [r["t_err"] for r in rows if r["t_err"] is not None]
    return {"queries": len(rows), "localized": sum(bool(r["success"]) for r in rows),
            "inlier_ratio": statistics.mean(ratios) if ratios else None,
            "iterations": statistics.mean(iters) if iters else None,
            "t_err_median": statistics.median(terr) if terr else None, "records": records, "wall_s": wall}


def _records(path: Path) -> int:
    return max(0, sum(1 for line in path.read_text().splitlines() if line.strip()) - 1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("demo", type=Path, help="a finished `presist demo --out DIR` folder")
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_ray_update"))
    ap.add_argument("--windows", default="600,3600,86400", help="window lengths in seconds (comma separated)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0, help="the demo's seed (0)")
    ap.add_argument("--out", type=Path, metavar="FILE.json")
    args = ap.parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    run = provenance.run_info(argv if argv is None else [sys.argv[0], *argv])
    import ray

    from presist.mapping.sfm import quiet_colmap
    from presist.reloc.evidence import EvidenceUpdater
    from presist.reloc.localize import LocalizeConfig
    from presist.reloc.pruning import PruneConfig
    from presist.reloc.ransac import RansacConfig
    from presist.reloc.ray_update import localize_update_to_file_ray
    from presist.reloc.results import localize_to_file

    quiet_colmap(False)
    ds, cache = args.demo / "dataset", args.demo / "query_features"
    if not (args.demo / "map_table" / "map.json").is_file():
        print(f"{args.demo}: no map_table/ (run presist demo --out {args.demo} first)", file=sys.stderr)
        return 2
    shutil.rmtree(args.work, ignore_errors=True)
    args.work.mkdir(parents=True)
    mapdir = args.work / "map_table"
    shutil.copytree(args.demo / "map_table", mapdir)
    # The demo's own row configurations (reloc.demo, reloc.gain).
    def conf(name: str) -> LocalizeConfig:
        return LocalizeConfig(name=name, seed=args.seed, prune=PruneConfig(threshold=0.25),
                              ransac=RansacConfig(seed=args.seed), departed=True)

    doc: dict[str, Any] = {"demo": str(args.demo), "workers": args.workers, "rows": []}
    t = time.perf_counter()
    rows = localize_to_file(mapdir, ds, args.work / "table.jsonl", conf("table"), feature_cache=cache, progress=False)
    doc["rows"].append({"run": "table (no evidence)", "window_s": None, **_summary(rows, time.perf_counter() - t, None)})
    log = args.work / "serial.evidence.jsonl"
    t = time.perf_counter()
    rows = localize_to_file(mapdir, ds, args.work / "serial.jsonl", conf("table+evidence"), feature_cache=cache,
                            progress=False, evidence=lambda pmap: EvidenceUpdater(pmap, log))
    doc["rows"].append({"run": "table+evidence, serial loop", "window_s": 0.0,
                        **_summary(rows, time.perf_counter() - t, _records(log))})
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="WARNING")
    for w in (float(x) for x in args.windows.split(",") if x.strip()):
        log = args.work / f"w{w:g}.evidence.jsonl"
        t = time.perf_counter()
        rows = localize_update_to_file_ray(mapdir, ds, args.work / f"w{w:g}.jsonl", log, "local",
                                           conf("table+evidence"), window_s=w, workers=args.workers,
                                           feature_cache=cache)
        doc["rows"].append({"run": f"table+evidence, Ray, {w:g} s windows", "window_s": w,
                            **_summary(rows, time.perf_counter() - t, _records(log))})
        print(doc["rows"][-1], flush=True)
    serial = doc["rows"][1]["inlier_ratio"]
    for r in doc["rows"]:
        r["inlier_ratio_vs_serial"] = None if r["inlier_ratio"] is None or serial is None else r["inlier_ratio"] - serial
    from presist.mapping.dataset import load

    times = sorted(float(im.time) for im in load(ds).by_role("query"))
    gaps = [b - a for a, b in zip(times, times[1:])]
    doc["query_gap_s"] = {"median": statistics.median(gaps), "min": min(gaps), "max": max(gaps)} if gaps else None
    doc["run"] = provenance.finish(run)
    for r in doc["rows"]:
        print(r)
    if args.out:
        provenance.write_json(args.out, doc)
        print(f"-> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
