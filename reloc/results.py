"""results.jsonl: one line per query (failures included), written as the queries are localized.

The line of a :class:`~reloc.localize.QueryResult` is its :meth:`~reloc.localize.QueryResult.row`
plus what the query path does not know: the share of its correspondences on departed objects
(ground truth, ``LocalizeConfig.departed``; ``reloc.departed``) and the map it came from with the
map's alignment errors (``map``, ``map_alignment``, for ``presist report``).

Lines carry a ``config_id`` (map, dataset, every option except the image list); a rerun skips
images already done with the same config, so an interrupted run resumes. The file is rewritten
atomically every few queries and at the end, so finished lines are never lost.
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .localize import LocalizeConfig, QueryHook, QueryResult, iter_localize, require_queries, select_queries

if TYPE_CHECKING:
    from presist.mapping.dataset import Dataset
    from presist.mapping.persistent_map import PersistentMap

    from .correspondences import QueryCorrespondences
    from .evidence.truth import PointTruth


def map_fields(pmap: PersistentMap) -> dict[str, Any]:
    """The map a result came from and its alignment errors, so presist report can show them."""
    from .summary import map_quality

    root = getattr(pmap, "root", None)
    meta = getattr(pmap, "meta", None) or {}
    path = str(Path(root).resolve()) if root is not None else None
    return {"map": path, "map_alignment": map_quality(meta.get("alignment"), meta.get("poses"), path)}


class ResultRows:
    """The results.jsonl line of each result of one run (map, dataset, configuration).

    With ``conf.departed`` the ground truth per map point is read once, here (a dataset without
    tracks.jsonl is an error before any query runs). ``with_map``: add ``map`` and
    ``map_alignment`` (the lines of given correspondences have never had them)."""

    def __init__(self, pmap: PersistentMap, dataset: Dataset, conf: LocalizeConfig | dict[str, Any] | None = None,
                 with_map: bool = True):
        self.pmap = pmap
        self.with_map = with_map
        self.truth: PointTruth | None = None
        if LocalizeConfig.from_dict(conf).departed:
            from .evidence.truth import point_truth

            self.truth = point_truth(pmap, dataset)

    def __call__(self, res: QueryResult) -> dict[str, Any]:
        fields: dict[str, Any] = {}
        if self.truth is not None:
            from .departed import departed_fields

            fields["departed"] = departed_fields(self.truth, res.image.time, res.matched[1], res.kept[1],
                                                 res.inlier_rows)
        if self.with_map:
            fields.update(map_fields(self.pmap))
        return res.row(fields)


def localize_rows(
    pmap: PersistentMap,
    dataset: Dataset,
    conf: LocalizeConfig | dict[str, Any] | None = None,
    images: Iterable[str] | None = None,
    skip: set[str] | None = None,
    on_row: Callable[[dict[str, Any]], None] | None = None,
    progress: bool | None = None,
    feature_cache: str | os.PathLike | None = None,
    verbose: bool = False,
    hook: QueryHook | None = None,
    workers: int = 1,
) -> list[dict[str, Any]]:
    """``reloc.localize.iter_localize``'s results as results.jsonl lines (one dict per query).

    ``hook`` (e.g. a ``reloc.evidence.EvidenceUpdater``): each query's detections/misses are folded
    into the map's filters before the next query (queries run serially, in time order).
    ``workers`` > 1: that many processes (rows identical to serial; not with a hook)."""
    conf = LocalizeConfig.from_dict(conf)
    make_row = ResultRows(pmap, dataset, conf)
    out = []
    for res in iter_localize(pmap, dataset, conf, images, skip, progress, feature_cache, verbose, hook, workers):
        row = make_row(res)  # the result (its keypoints and descriptors) is dropped after its row
        out.append(row)
        if on_row is not None:
            on_row(row)
    return out


# ----------------------------------------------------------------------------- results file


def _fingerprint(pmap: PersistentMap) -> str:
    root = getattr(pmap, "root", None)
    if root is None:
        return f"mem:{id(pmap)}"
    root = Path(root).resolve()
    stamp = ""
    mj = root / "map.json"
    if mj.exists():
        st = mj.stat()
        stamp = f"{st.st_size}:{st.st_mtime_ns}"
    return f"{root}|{stamp}"


def config_id(pmap: PersistentMap, dataset: Dataset, conf: LocalizeConfig) -> str:
    doc = {"map": _fingerprint(pmap), "dataset": str(Path(dataset.root).resolve()), "conf": conf.to_dict()}
    return hashlib.sha1(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:16]


class ResultsWriter:
    """results.jsonl kept in memory and rewritten atomically (every few lines and at close)."""

    def __init__(self, path: Path, cid: str, method: str, every_n: int = 10, every_s: float = 5.0):
        from presist.persistence.atomic import atomic_write_text

        self._write = atomic_write_text
        self.path = Path(path)
        self.cid, self.method = cid, method
        self.every_n, self.every_s = every_n, every_s
        self.other: list[str] = []  # lines of other methods: kept as they are
        self.mine: list[dict[str, Any]] = []
        stale: list[str] = []
        if self.path.exists():
            for line in self.path.read_text().splitlines():
                if not line.strip():
                    continue
                try:
                    row = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a torn last line from a killed writer: that query is simply redone
                if not isinstance(row, dict):
                    continue
                if row.get("config_id") == cid:
                    self.mine.append(row)
                elif row.get("method") == method:
                    stale.append(line)
                else:
                    self.other.append(line)
        if stale:
            bak = self.path.with_name(self.path.name + ".stale")
            kept = bak.read_text() if bak.exists() else ""  # earlier stale lines stay too
            self._write(bak, kept + "".join(s + "\n" for s in stale))
            print(f"{self.path}: {len(stale)} line(s) of method {method!r} from another configuration "
                  f"moved to {bak}", file=sys.stderr)
        self.done = {r["image"] for r in self.mine}
        self._pending = 0
        self._last = time.monotonic()

    def add(self, row: dict[str, Any]) -> None:
        row = {**row, "config_id": self.cid}
        self.mine.append(row)
        self.done.add(row["image"])
        self._pending += 1
        if self._pending >= self.every_n or time.monotonic() - self._last > self.every_s:
            self.flush()

    def flush(self) -> None:
        from . import killpoint

        text = "".join(line + "\n" for line in self.other) + "".join(json.dumps(r) + "\n" for r in self.mine)
        self._write(self.path, text)
        self._pending = 0
        self._last = time.monotonic()
        killpoint.point("results:after_flush")

    def restore(self, logged_rows: list[dict[str, Any]], logged: set[str]) -> tuple[int, int]:
        """Make this run's rows those of an evidence log (the durable unit per query): the log's
        rows replace this file's, a query the log holds without a row (a log written before
        rows were stored) keeps this file's row, and a row of a query the log does not hold is
        dropped (its evidence is not in the filters: it is localized again). Returns (rows
        restored from the log that the file lacked, rows dropped)."""
        have = {r["image"]: r for r in self.mine}
        restored = sum(1 for r in logged_rows if r["image"] not in have)
        by_image = {n: r for n, r in have.items() if n in logged}
        for r in logged_rows:
            by_image[r["image"]] = {**r, "config_id": self.cid}
        dropped = len(have) - sum(1 for n in have if n in logged)
        self.mine = sorted(by_image.values(), key=lambda r: (float(r.get("time", 0.0)), str(r["image"])))
        self.done = set(by_image)
        if restored or dropped:
            self.flush()
        return restored, dropped


def localize_to_file(
    map_dir: str | os.PathLike | PersistentMap,
    dataset: str | os.PathLike | Dataset,
    out: str | os.PathLike,
    conf: LocalizeConfig | dict[str, Any] | None = None,
    images: Iterable[str] | None = None,
    progress: bool | None = None,
    feature_cache: str | os.PathLike | None = None,
    verbose: bool = False,
    evidence: Callable[[PersistentMap], QueryHook] | None = None,
    workers: int = 1,
) -> list[dict[str, Any]]:
    """Localize into ``out`` (resuming); returns the lines of this configuration, in query order.

    ``evidence``: called with the loaded map, returns the hook of :func:`localize_rows`
    (``reloc.evidence.updater_from_args``)."""
    from presist.mapping.dataset import as_dataset
    from presist.mapping.persistent_map import as_map

    conf = LocalizeConfig.from_dict(conf)
    pmap = as_map(map_dir)
    ds = as_dataset(dataset)
    require_queries(ds, images)  # a dataset without queries (e.g. an attach's) is an error, not "0/0"
    cid = config_id(pmap, ds, conf)
    # The hook first: an evidence log takes its lock and is replayed before results.jsonl is read.
    hook = evidence(pmap) if evidence is not None else None
    writer: ResultsWriter | None = None
    try:
        writer = ResultsWriter(Path(out), cid, conf.method)
        skip, on_row = writer.done, writer.add
        bind = getattr(hook, "bind_results", None)
        if bind is not None:
            # One durable unit per query: the evidence record carries its row (EvidenceUpdater).
            logged = set(hook.done)  # type: ignore[union-attr]
            restored, dropped = writer.restore(bind(cid), logged)
            skip = logged
            if logged:
                print(f"{out}: resuming from the evidence log: {len(logged)} queries already in it"
                      + (f", {restored} of their rows restored from it" if restored else "")
                      + (f"; {dropped} rows of queries it does not hold are redone" if dropped else ""),
                      file=sys.stderr)

            def on_row(row: dict[str, Any], w: ResultsWriter = writer) -> None:
                hook.commit(row)  # type: ignore[union-attr]  # durable: record + row, fsynced
                w.add(row)

        localize_rows(pmap, ds, conf, images, skip=skip, on_row=on_row, progress=progress,
                      feature_cache=feature_cache, verbose=verbose, hook=hook, workers=workers)
    finally:
        if writer is not None:
            writer.flush()
        close = getattr(hook, "close", None)
        if close is not None:
            close()
    wanted = [im.name for im in select_queries(ds, images)]
    by_name = {r["image"]: r for r in writer.mine}
    return [by_name[n] for n in wanted if n in by_name]


# ----------------------------------------------------------------------------- given correspondences


def _file_stamp(paths: Iterable[str | os.PathLike]) -> str:
    parts = []
    for p in paths:
        st = Path(p).stat()
        parts.append(f"{Path(p).resolve()}:{st.st_size}:{st.st_mtime_ns}")
    return "|".join(parts)


def localize_correspondences_to_file(
    map_dir: str | os.PathLike | PersistentMap,
    dataset: str | os.PathLike | Dataset,
    out: str | os.PathLike,
    correspondences: str | os.PathLike | None = None,
    hloc: tuple[str, str, str] | None = None,
    conf: LocalizeConfig | dict[str, Any] | None = None,
    images: Iterable[str] | None = None,
    progress: bool | None = None,
) -> list[dict[str, Any]]:
    """``presist localize MAPDIR DATASET --correspondences FILE``: results.jsonl, resumed like the SIFT path."""
    from presist.mapping.dataset import as_dataset
    from presist.mapping.persistent_map import as_map

    from .correspondences import correspondence_method, load_input, localize_correspondences

    conf = correspondence_method(LocalizeConfig.from_dict(conf))
    pmap = as_map(map_dir)
    ds = as_dataset(dataset)
    corr: dict[str, QueryCorrespondences] = load_input(pmap, ds, correspondences, hloc, images)
    if not corr:
        from .correspondences import CorrespondenceError

        raise CorrespondenceError(f"{correspondences}: no queries in it: nothing to localize")
    src = [correspondences] if correspondences is not None else list(hloc or ())
    cid = hashlib.sha1(f"{config_id(pmap, ds, conf)}|{_file_stamp(src)}".encode()).hexdigest()[:16]
    writer = ResultsWriter(Path(out), cid, conf.method)
    make_row = ResultRows(pmap, ds, conf, with_map=False)
    try:
        localize_correspondences(pmap, ds, corr, conf, images, skip=writer.done,
                                 on_result=lambda res: writer.add(make_row(res)), progress=progress)
    finally:
        writer.flush()
    wanted = set(corr) if images is None else {im.name for im in select_queries(ds, images)}
    return sorted((r for r in writer.mine if r["image"] in wanted), key=lambda r: (r["time"], r["image"]))
