"""``presist localize ... --update --evidence LOG --ray ADDRESS``: the evidence loop on a Ray cluster,
in time windows.

The serial loop folds each query's evidence into the filters before the next query, so its queries
cannot run at once. The rule here (deterministic, whatever the number of workers, the shard size
or where a run was killed):

* the queries (in time order) fall into windows of ``--ray-window`` seconds counted from the first
  query's time: window k holds the queries with ``t0 + k W <= t < t0 + (k + 1) W``;
* every query of window k is localized, and its detections and misses are found, against the map
  **as of the window's start**: the map's filters with exactly the log's records earlier than
  ``t0 + k W`` (``reloc.evidence.replay(..., until=...)``), shipped once per window through the
  object store;
* when the whole window is back, its records are merged into the log **in time order** (then by
  image name), each validated against the filters before it is appended, and only then are the
  window's results lines written.

So a record is counted once (a query already in the log is not recorded again); a run killed at any
point resumes to the same log and lines (a query whose record was logged but whose line was not is
localized again against the same window-start filters, which gives the same line). What it costs
against the serial loop: a query does not see the evidence of the queries before it in its own
window (with ``W`` below the time between two queries it is the serial loop exactly).
``docs/ray.md`` has the measured inlier-ratio difference on the demo's store.

What this uses of the evidence log (``reloc.evidence.log``): ``EvidenceLog(path, pmap, model,
vis_conf)`` takes the log's OS lock (a second writer, serial or Ray, is refused naming this run) and
opens or creates it (dropping a torn tail), ``.done`` holds the logged images,
``.check_order(rec)`` / ``.append(rec)`` append one record; ``make_record(pmap, image, evidence)``
makes a query's record and ``apply_record(bank, pmap, rec)`` folds one in; ``replay(pmap, path,
until=t)`` gives the filters with the records before ``t``, folded as the log's header says (one
effective observation per point per session by default). Records carry no results row (the
serial loop's durable unit): a query logged without its line is localized again against the same
window-start filters, which gives the same line. The evidence of a query is
``reloc.evidence.detect.query_evidence`` as ``EvidenceUpdater.after_query`` calls it.
"""
from __future__ import annotations

import argparse
import hashlib
import math
import os
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .localize import LocalizeConfig, query_intrinsics, require_queries, select_queries
from .ray_localize import LocalizeActor, map_blob
from .results import ResultsWriter, config_id, map_fields

if TYPE_CHECKING:
    from presist.mapping.dataset import Dataset
    from presist.mapping.persistent_map import PersistentMap
    from presist.persistence.filter import FilterBank

    from .evidence.model import DetectionModel

__all__ = ["UpdateActor", "localize_update_ray", "localize_update_to_file_ray", "windows"]

DEFAULT_WINDOW_S = 3600.0


class UpdateActor(LocalizeActor):
    """A localizer actor that also finds each query's detections and misses (not folding them in)."""

    def __init__(self, blob: bytes, dataset: str, conf: dict[str, Any], feature_cache: str | None, threads: int,
                 model: dict[str, Any]):
        from presist.mapping.visibility import VisibilityConfig, map_views

        from .evidence.model import DetectionModel

        super().__init__(blob, dataset, conf, feature_cache, threads)
        self.model = DetectionModel.from_dict(model)
        self.vis_conf = VisibilityConfig()
        self.views = map_views(self.pmap.reconstruction, self.pmap.point_ids)
        self.map_desc = self.pmap.unit_descriptors()

    def localize_window(self, shard: list[tuple[int, str]], bank: FilterBank) -> list[tuple[dict[str, Any], dict[str, Any]]]:
        """(results line, evidence record) of each query, against ``bank`` (the window's start)."""
        import numpy as np

        from presist.mapping.sfm import quiet_colmap

        from .evidence.detect import query_evidence
        from .evidence.log import make_record

        quiet_colmap(False)
        self.pmap.bank = bank  # this actor's copy of the map: pruning and evidence see the window's start
        out = []
        for i, name in shard:
            im = self.by_name[name]
            res = self.loc.localize_one(self.ds, im)
            res.run_index = i
            t0 = time.perf_counter()
            ev = None
            if res.success and res.cam_from_map is not None:
                K, dist, size = query_intrinsics(self.pmap, self.ds, im)
                testable = None
                if res.threshold is not None and self.model.detector == "inlier":
                    testable = bank.predict_clamped(float(im.time)) >= res.threshold
                ev = query_evidence(self.pmap, self.views, np.asarray(res.cam_from_map), K, dist, size,
                                    res.inlier_rows, self.model, self.vis_conf, testable, kp=res.keypoints,
                                    qdesc=res.descriptors, map_desc=self.map_desc, inlier_kp=res.inlier_keypoints)
            rec = make_record(self.pmap, im, ev)
            res.extra["time_evidence_s"] = time.perf_counter() - t0
            out.append((self.rows(res), rec))
        return out


def windows(times: list[float], window_s: float) -> list[int]:
    """Window index of each time (sorted), counted from the first: floor((t - t0) / W)."""
    if not times:
        return []
    t0 = times[0]
    return [int(math.floor((t - t0) / window_s)) for t in times]


def localize_update_to_file_ray(
    map_dir: str | os.PathLike[str] | PersistentMap,
    dataset: str | os.PathLike[str] | Dataset,
    out: str | os.PathLike[str],
    log_path: str | os.PathLike[str],
    address: str,
    conf: LocalizeConfig | dict[str, Any] | None = None,
    model: DetectionModel | None = None,
    window_s: float = DEFAULT_WINDOW_S,
    images: Iterable[str] | None = None,
    workers: int | None = None,
    shard_size: int | None = None,
    feature_cache: str | os.PathLike[str] | None = None,
    threads: int = 1,
    log: Callable[[str], None] | None = None,
) -> list[dict[str, Any]]:
    """Localize with evidence in time windows (the module's rule) into ``out`` and ``log_path``;
    returns the lines of this configuration in query order."""
    import ray

    from presist.mapping.dataset import as_dataset
    from presist.mapping.persistent_map import as_map
    from presist.mapping.ray_cluster import RETRIES, connect
    from presist.mapping.visibility import VisibilityConfig

    from .evidence.log import EvidenceLog, apply_record, replay
    from .evidence.model import DetectionModel, EvidenceError

    if not window_s > 0:
        raise EvidenceError(f"--ray-window: must be > 0 seconds, got {window_s}")
    conf = LocalizeConfig.from_dict(conf)
    pmap = as_map(map_dir)
    ds = as_dataset(dataset)
    require_queries(ds, images)
    model = model if model is not None else DetectionModel.of_map(pmap)
    # Not the serial run's configuration: its lines are never mixed with these on a resume.
    cid = hashlib.sha1(f"{config_id(pmap, ds, conf)}|ray-window={window_s!r}".encode()).hexdigest()[:16]
    writer = ResultsWriter(Path(out), cid, conf.method)
    elog = EvidenceLog(log_path, pmap, model, VisibilityConfig())
    queries = select_queries(ds, images)
    win = windows([float(q.time) for q in queries], window_s)
    t_first = float(queries[0].time) if queries else 0.0
    need = [(q, k) for q, k in zip(queries, win) if q.name not in writer.done or q.name not in elog.done]
    if not need:
        writer.flush()
        elog.close()
        return [r for r in writer.mine if r["image"] in {q.name for q in queries}]
    info = connect(address, log=log)
    ref = ray.put(map_blob(pmap, conf))
    n = max(1, min(workers or max(1, int(info.cpus) // max(threads, 1)), len(need)))
    Actor = ray.remote(max_restarts=RETRIES, max_task_retries=RETRIES)(UpdateActor)
    actors = [Actor.options(num_cpus=threads).remote(ref, str(Path(ds.root).resolve()), conf.to_dict(),
                                                     None if feature_cache is None else str(feature_cache), threads,
                                                     model.to_dict()) for _ in range(n)]
    fields = map_fields(pmap)
    index = {q.name: i for i, (q, _) in enumerate(need)}
    try:
        for k in sorted({k for _, k in need}):
            todo = [q for q, kk in need if kk == k]
            start = t_first + k * window_s
            bank = replay(pmap, elog.path, until=start)  # the map as of the window's start
            bank_ref = ray.put(bank)
            size = shard_size or max(1, min(16, math.ceil(len(todo) / (2 * n))))
            shards = [[(index[q.name], q.name) for q in todo[j:j + size]] for j in range(0, len(todo), size)]
            refs = [actors[j % n].localize_window.remote(s, bank_ref) for j, s in enumerate(shards)]
            got = [pair for r in refs for pair in ray.get(r)]
            got.sort(key=lambda p: (float(p[1]["time"]), str(p[1]["image"])))
            for row, rec in got:  # the window's evidence into the log, in time order
                name = rec["image"]
                if name in elog.done:
                    row.pop("time_evidence_s", None)  # counted once already
                    continue
                elog.check_order(rec)
                apply_record(bank, pmap, rec, f"{elog.path} (query {name})")  # validates before the log
                elog.append(rec)
            for row, rec in got:  # then the window's lines
                if row["image"] not in writer.done:
                    writer.add({**row, **fields})
            writer.flush()
            del bank_ref
    finally:
        writer.flush()
        elog.close()  # the log's OS lock: a later writer may open it
        for a in actors:
            ray.kill(a)
        del ref
    wanted = [q.name for q in queries]
    by_name = {r["image"]: r for r in writer.mine}
    return [by_name[nm] for nm in wanted if nm in by_name]


def localize_update_ray(args: argparse.Namespace, conf: LocalizeConfig) -> list[dict[str, Any]]:
    """``presist localize --update --evidence LOG --ray ADDRESS [--ray-window S]``."""
    from presist.mapping.persistent_map import as_map

    from .evidence.model import resolve_model

    window = float(getattr(args, "ray_window", None) or DEFAULT_WINDOW_S)
    if not args.name:
        conf.name = f"{conf.method}@window{window:g}s"  # updater_from_args made it '<method>+evidence'
    pmap = as_map(args.map)
    model = resolve_model(pmap, args.detection_model, args.evidence_p_miss, args.evidence_p_false)
    return localize_update_to_file_ray(pmap, args.dataset, args.out, args.evidence, args.ray, conf, model, window,
                                       args.images, args.ray_workers, args.ray_shard, args.feature_cache, log=print)
