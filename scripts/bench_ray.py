"""Ray's costs on this machine: per-item cost and per-task overhead of vis priors and localization
(serial, 1 and 2 Ray workers), and the object-store cost of shipping a 1M-point map.

On a local cluster (``ray.init(num_cpus=2)``; workers are processes of this machine), for the tiny
synthetic store (built in ``--work`` once, reused). Each Ray run is timed whole (actors started,
model or map loaded, all items done), ``--repeat`` times; the per-item cost is the serial run's.
The 1M-point map is a folder with the tiny map's files scaled to 1M points (its bytes per point ×
1M, random bytes: the size is what the transfer costs) packed, put into the object store and read
back in a task. ``docs/ray.md`` renders the measured figures and a model on paper from them
(``scripts/docs_tables.py``, block ``bench-ray``)::

    python scripts/bench_ray.py [--work /tmp/bench_ray] [--repeat 2] --out docs/results/ray/bench.json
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


def _spread(xs: list[float]) -> dict[str, float]:
    return {"median": statistics.median(xs), "min": min(xs), "max": max(xs), "n": len(xs)}


def _store(work: Path) -> tuple[Path, Path]:
    from presist.mapping.build import build_map
    from presist.mapping.synth import generate
    from presist.reloc import cli

    ds, priors, mapdir = work / "store", work / "priors.jsonl", work / "map"
    if not (ds / "dataset.json").exists():
        generate(ds, preset="tiny", seed=0)
    if not priors.exists():
        assert cli.main(["priors", "oracle", str(ds), "--out", str(priors)]) == 0
    if not (mapdir / "map.json").exists():
        build_map(ds, mapdir, priors, {"sfm": {"seed": 0}}, log=lambda s: None)
    return ds, mapdir


def overheads(ray: Any, n: int = 200) -> dict[str, float]:
    @ray.remote
    def noop(x: int) -> int:
        return x

    @ray.remote
    class Echo:
        def call(self, x: int) -> int:
            return x

    ray.get([noop.remote(i) for i in range(20)])  # workers up
    t = time.perf_counter()
    ray.get([noop.remote(i) for i in range(n)])
    task = (time.perf_counter() - t) / n
    t = time.perf_counter()
    for i in range(n // 4):
        ray.get(noop.remote(i))
    task_rt = (time.perf_counter() - t) / (n // 4)
    a = Echo.remote()
    ray.get(a.call.remote(0))
    t = time.perf_counter()
    for i in range(n // 4):
        ray.get(a.call.remote(i))
    actor_rt = (time.perf_counter() - t) / (n // 4)
    t = time.perf_counter()
    b = Echo.remote()
    ray.get(b.call.remote(0))
    actor_start = time.perf_counter() - t
    ray.kill(a)
    ray.kill(b)
    return {"task_s_pipelined": task, "task_s_round_trip": task_rt, "actor_call_s_round_trip": actor_rt,
            "actor_start_s": actor_start}


def bench_vis(ds: Path, work: Path, repeat: int) -> dict[str, Any]:
    import torch

    from presist.mapping.priors_vis import predict_dataset, vis_priors_ray

    torch.set_num_threads(1)
    serial = []
    for r in range(repeat):
        out = work / f"vis_serial_{r}.jsonl"
        out.unlink(missing_ok=True)
        info = predict_dataset(ds, out, role="all", progress=False, log=lambda s: None)
        serial.append(info["model_s"] / info["predicted_images"])
    n = info["predicted_images"]
    rows = {}
    for w in (1, 2):
        walls = []
        for r in range(repeat):
            out = work / f"vis_ray{w}_{r}.jsonl"
            out.unlink(missing_ok=True)
            t = time.perf_counter()
            vis_priors_ray(ds, out, "local", role="all", threads=1, workers=w, batch_images=2, progress=False,
                           log=lambda s: None)
            walls.append(time.perf_counter() - t)
            assert out.read_bytes() == (work / "vis_serial_0.jsonl").read_bytes(), "Ray vis priors differ from serial"
        rows[str(w)] = _spread(walls)
    return {"images": n, "serial_s_per_image": _spread(serial), "ray_wall_s": rows}


def bench_localize(ds: Path, mapdir: Path, work: Path, repeat: int) -> dict[str, Any]:
    from presist.reloc.ray_localize import localize_to_file_ray
    from presist.reloc.results import localize_to_file

    cache = work / "features"
    serial, n = [], 0
    for r in range(repeat + 1):  # the first fills the feature cache for every run after it
        out = work / f"loc_serial_{r}.jsonl"
        out.unlink(missing_ok=True)
        t = time.perf_counter()
        rows = localize_to_file(mapdir, ds, out, progress=False, feature_cache=cache)
        if r:
            serial.append((time.perf_counter() - t) / len(rows))
        n = len(rows)
    res = {}
    for w in (1, 2):
        walls = []
        for r in range(repeat):
            out = work / f"loc_ray{w}_{r}.jsonl"
            out.unlink(missing_ok=True)
            t = time.perf_counter()
            localize_to_file_ray(mapdir, ds, out, "local", workers=w, feature_cache=cache)
            walls.append(time.perf_counter() - t)
        res[str(w)] = _spread(walls)
    from presist.mapping.persistent_map import PersistentMap

    return {"queries": n, "points": len(PersistentMap.load(mapdir)), "serial_s_per_query": _spread(serial),
            "ray_wall_s": res}


def bench_transfer(ray: Any, mapdir: Path, work: Path, points: int, repeat: int) -> dict[str, Any]:
    """``mapdir``'s files scaled to ``points`` (its bytes per point: the demo's map is a better
    template than the tiny one, whose 545 points carry its images' keypoints)."""
    from presist.mapping.persistent_map import PersistentMap
    from presist.mapping.ray_cluster import pack_dir, unpack_dir

    n0 = len(PersistentMap.load(mapdir))
    mapdir = Path(mapdir)
    big = work / "map_1m"
    shutil.rmtree(big, ignore_errors=True)
    total = 0
    for p in sorted(mapdir.rglob("*")):
        if p.is_file():
            size = p.stat().st_size
            # Per-point files scale with the points; small metadata files stay as they are.
            scaled = int(size * points / n0) if size > 4096 else size
            q = big / p.relative_to(mapdir)
            q.parent.mkdir(parents=True, exist_ok=True)
            with open(q, "wb") as f:
                left = scaled
                while left > 0:
                    k = min(left, 1 << 24)
                    f.write(os.urandom(k))
                    left -= k
            total += scaled

    @ray.remote
    def receive(blob: bytes) -> tuple[int, float]:
        t = time.perf_counter()
        root = unpack_dir(blob)
        dt = time.perf_counter() - t
        shutil.rmtree(root, ignore_errors=True)
        return len(blob), dt

    packs, puts, gets, unpacks = [], [], [], []
    for _ in range(repeat):
        t = time.perf_counter()
        blob = pack_dir(big)
        packs.append(time.perf_counter() - t)
        t = time.perf_counter()
        ref = ray.put(blob)
        puts.append(time.perf_counter() - t)
        t = time.perf_counter()
        n, dt = ray.get(receive.remote(ref))
        gets.append(time.perf_counter() - t - dt)
        unpacks.append(dt)
        assert n == len(blob)
        del ref, blob
    shutil.rmtree(big, ignore_errors=True)
    return {"points": points, "template": str(mapdir), "template_points": n0, "bytes": total, "pack_s": _spread(packs), "put_s": _spread(puts),
            "task_get_s": _spread(gets), "unpack_s": _spread(unpacks)}


def markdown(doc: dict[str, Any], transfer: dict[str, Any] | None = None) -> str:
    """The measured figures (the model on paper is rendered by scripts/docs_tables.py from them);
    ``transfer``: the map transfer of another run (``--parts transfer --template MAPDIR``)."""
    ov, vis, loc = doc["overheads"], doc["vis"], doc["localize"]
    tr = transfer or doc["transfer"]

    def s(x: dict[str, float], scale: float = 1.0, unit: str = "s", spec: str = ".2f") -> str:
        return (f"{scale * x['median']:{spec}} {unit} ({scale * x['min']:{spec}}–{scale * x['max']:{spec}}, "
                f"n={x['n']})")

    rows = [
        ["Ray task, pipelined (200 no-op tasks)", f"{1e3 * ov['task_s_pipelined']:.2f} ms per task"],
        ["Ray task, one at a time (round trip)", f"{1e3 * ov['task_s_round_trip']:.2f} ms"],
        ["actor method call (round trip)", f"{1e3 * ov['actor_call_s_round_trip']:.2f} ms"],
        ["actor start", f"{1e3 * ov['actor_start_s']:.0f} ms"],
        [f"vis priors, serial, per image ({vis['images']} images, 1 thread)", s(vis["serial_s_per_image"], 1e3, "ms", ".0f")],
        ["vis priors on Ray, 1 worker, whole run", s(vis["ray_wall_s"]["1"])],
        ["vis priors on Ray, 2 workers, whole run", s(vis["ray_wall_s"]["2"])],
        [f"localize, serial, per query ({loc['queries']} queries, {loc['points']} points)",
         s(loc["serial_s_per_query"], 1e3, "ms", ".0f")],
        ["localize on Ray, 1 worker, whole run", s(loc["ray_wall_s"]["1"])],
        ["localize on Ray, 2 workers, whole run", s(loc["ray_wall_s"]["2"])],
        [f"{tr['points']:,}-point map ({tr['bytes'] / 1e6:.0f} MB, {tr['bytes'] / tr['points']:.0f} B per point as "
         f"{Path(tr.get('template', 'the tiny map')).name}): pack (tar)", s(tr["pack_s"])],
        ["the map: ray.put", s(tr["put_s"])],
        ["the map: read in a task (same node)", s(tr["task_get_s"])],
        ["the map: unpacked in the task", s(tr["unpack_s"])],
    ]
    return "| what | measured |\n|---|---|\n" + "".join(f"| {a} | {b} |\n" for a, b in rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_ray"), help="store, map and outputs (reused)")
    ap.add_argument("--repeat", type=int, default=2, help="runs of each measurement (2)")
    ap.add_argument("--points", type=int, default=1_000_000, help="map size shipped through the object store")
    ap.add_argument("--template", type=Path, metavar="MAPDIR",
                    help="the map whose bytes per point the shipped map has (default: the tiny map; better: a "
                         "demo's map_table)")
    ap.add_argument("--parts", default="overheads,vis,localize,transfer",
                    help="what to measure (comma separated; default all)")
    ap.add_argument("--out", type=Path, metavar="FILE.json", help="write the figures (docs/results/ray/bench.json)")
    args = ap.parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    run = provenance.run_info(argv if argv is None else [sys.argv[0], *argv])
    import ray

    from presist.mapping.sfm import quiet_colmap

    quiet_colmap(False)
    args.work.mkdir(parents=True, exist_ok=True)
    ds, mapdir = _store(args.work)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="WARNING")
    doc: dict[str, Any] = {"cluster": "local, ray.init(num_cpus=2): workers are processes of this machine",
                           "ray": ray.__version__}
    parts = {x.strip() for x in args.parts.split(",") if x.strip()}
    if "overheads" in parts:
        doc["overheads"] = overheads(ray)
    if "vis" in parts:
        doc["vis"] = bench_vis(ds, args.work, args.repeat)
    if "localize" in parts:
        doc["localize"] = bench_localize(ds, mapdir, args.work, args.repeat)
    if "transfer" in parts:
        doc["transfer"] = bench_transfer(ray, args.template or mapdir, args.work, args.points, args.repeat)
    doc["run"] = provenance.finish(run)
    if {"overheads", "vis", "localize", "transfer"} <= parts:
        print(markdown(doc))
    else:
        print(doc)
    if args.out:
        provenance.write_json(args.out, doc)
        print(f"-> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
