"""ExMaps' live model: a localized query's inliers become observations of their points.

ExMaps (:mod:`reloc.exmaps`) localizes against a "live" model: the images of every session
localized so far are registered into the base model, so each inlier of a registered image is one
more observation of its 3D point, and the exponential decay scores it as fresh. This is that
update as a hook of the query path (a ``reloc.localize.QueryHook``; ``presist localize --quality
exmaps --update --evidence LOG``): after each localized query, the unique map points of its final
pose's inliers are observations at the query time.

The log (append-only JSONL, one fsynced write per record) makes it resumable: line 1 is a header
naming the map (point count and id hash), then one record per query in the order processed::

    {"kind": "exmaps", "image", "time", "localized", "point3D_ids": [...]}

At start every record goes into the observations; the score at a query counts only updates
older than the query (``reloc.exmaps``), so a query redone after a kill sees what it saw the
first time, and a query already in the log is not added twice. A torn last line (a kill inside
the write) is cut off and that query redone.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .evidence.log import map_signature
from .exmaps import ExMapsError, exmaps_observations

if TYPE_CHECKING:
    from presist.mapping.dataset import Dataset
    from presist.mapping.persistent_map import PersistentMap

    from .localize import LocalizeConfig, QueryResult

LOG_FORMAT = "presist.exmaps-live"
LOG_VERSION = 1


def read_live_log(path: str | os.PathLike) -> tuple[dict[str, Any] | None, list[dict[str, Any]], int | None]:
    """(header, records, byte offset of a torn last line or None)."""
    from presist.persistence.jsonl import read_headed_log

    header, lines, torn = read_headed_log(
        path, ExMapsError, fmt=LOG_FORMAT, versions=(LOG_VERSION,), kind="exmaps", what="ExMaps live-model log",
        record="an ExMaps record", required=("image", "time", "point3D_ids"),
        hint="; give --evidence a new file for --quality exmaps --update")
    records = [doc for _, doc in lines]
    return header, records, torn


class ExMapsUpdater:
    """The live-model hook: replays LOG into the map's ExMaps observations, then adds each
    localized query's inliers (and appends its record) before the next query."""

    def __init__(self, pmap: PersistentMap, log: str | os.PathLike):
        self.pmap = pmap
        self.path = Path(log)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.obs = exmaps_observations(pmap)
        sig = map_signature(pmap)
        records: list[dict[str, Any]] = []
        if self.path.exists() and self.path.stat().st_size:
            header, records, torn = read_live_log(self.path)
            if torn is not None:
                with open(self.path, "r+b") as f:
                    f.truncate(torn)
                    os.fsync(f.fileno())
                print(f"{self.path}: dropped a torn last record (interrupted run); that query is redone", file=sys.stderr)
            if header is None:
                raise ExMapsError(f"{self.path}: not a presist ExMaps live-model log (no header)")
            got = header.get("map", {})
            if {k: got.get(k) for k in sig} != sig:
                raise ExMapsError(f"{self.path}: ExMaps log of another map (points {got.get('points')}, ids "
                                  f"{got.get('ids_sha1')}; this map: {sig['points']}, {sig['ids_sha1']}); "
                                  "use a new --evidence file for this map")
        else:
            self._write({"format": LOG_FORMAT, "version": LOG_VERSION, "map": sig,
                         "map_dir": str(getattr(pmap, "root", None) or "")})
        self.done: set[str] = set()
        for rec in records:
            self._apply(rec)
        self.n_new = 0

    def _apply(self, rec: dict[str, Any]) -> None:
        rows = self.pmap.rows_of(np.asarray(rec["point3D_ids"], dtype=np.int64))
        self.obs.add(rows, float(rec["time"]), str(rec["image"]))
        self.done.add(str(rec["image"]))

    def _write(self, doc: dict[str, Any]) -> None:
        line = (json.dumps(doc, separators=(",", ":")) + "\n").encode()
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, line)  # one write: a kill leaves the record whole or torn
            os.fsync(fd)
        finally:
            os.close(fd)

    def after_query(self, result: QueryResult, dataset: Dataset) -> dict[str, Any] | None:
        im = result.image
        if im.name in self.done:
            return None  # already in the log (a resumed run) and in the observations
        t0 = time.perf_counter()
        ids: list[int] = []
        if result.success:
            rows = np.unique(np.asarray(result.inlier_rows, dtype=np.int64))
            ids = np.asarray(self.pmap.point_ids, dtype=np.int64)[rows].tolist()
        rec = {"kind": "exmaps", "image": im.name, "time": float(im.time), "localized": bool(result.success),
               "point3D_ids": ids}
        self._apply(rec)
        self._write(rec)
        self.n_new += 1
        return {"time_evidence_s": time.perf_counter() - t0}


def exmaps_updater_from_args(args: argparse.Namespace,
                             conf: LocalizeConfig) -> Callable[[PersistentMap], ExMapsUpdater] | None:
    """``--update`` with ``--sampler prosac --quality exmaps``: ExMaps' live-model update instead of
    the persistence filters' evidence loop (None otherwise)."""
    if not (getattr(args, "update", False) and conf.quality == "exmaps" and conf.orders):
        return None
    if not getattr(args, "evidence", None):
        raise ExMapsError("--update needs --evidence LOG: ExMaps' live-model updates go to an append-only log")
    if conf.prune.enabled:
        raise ExMapsError("--quality exmaps --update updates ExMaps' scores, not the filters pruning reads: "
                          "add --no-prune (or drop --update)")
    if not args.name:
        conf.name = conf.method + "+update"
    log = args.evidence
    return lambda pmap: ExMapsUpdater(pmap, log)


__all__ = ["ExMapsUpdater", "LOG_FORMAT", "LOG_VERSION", "exmaps_updater_from_args", "read_live_log"]
