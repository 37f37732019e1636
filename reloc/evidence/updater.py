"""The evidence loop's hook on the query path: after each localized query, its record goes to the
log and into the map's filters before the next query (``presist localize --update``)."""
from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from presist.mapping.visibility import MapViews, VisibilityConfig, map_views

from presist.reloc import killpoint

from .detect import query_evidence
from .fold import FOLDS
from .log import EvidenceLog, LogContents, make_record, replay_folder
from .model import DetectionModel, EvidenceError, resolve_model

if TYPE_CHECKING:
    from presist.mapping.dataset import Dataset
    from presist.mapping.persistent_map import PersistentMap
    from presist.reloc.localize import LocalizeConfig, QueryResult


class EvidenceUpdater:
    """The localize loop's hook (a ``reloc.localize.QueryHook``): takes the log's lock and replays
    LOG into ``pmap.bank`` at start (the resume state), then after each query folds its record
    into the bank before the next query and appends it to the log.

    ``map_desc``: the map's unit-L2 descriptors the search after the pose compares with (default:
    ``pmap.unit_descriptors()``, the rows the localizer matched against). ``fold``: how records
    are folded into the filters (:mod:`.fold`; a new log's header records it, an existing log keeps
    its own).

    **One durable unit per query.** Used by the results file (``reloc.results.localize_to_file``
    calls :meth:`bind_results`), a query's record is written only once its results row is known,
    and carries it (``row``): :meth:`after_query` folds the evidence into the bank, :meth:`commit`
    writes record + row with one fsynced write, and only then the row goes to results.jsonl. After
    a kill at any point, the log holds exactly the queries whose evidence is in any bank, each with
    its row; a rerun restores those rows (:meth:`logged_rows`), skips those queries and localizes
    the rest against the bank replayed from the records before them -- the same bank an
    uninterrupted run had. Without :meth:`bind_results` the record is written at once, without row."""

    def __init__(self, pmap: PersistentMap, log: str | os.PathLike, model: DetectionModel | None = None,
                 vis_conf: VisibilityConfig | dict[str, Any] | None = None, views: MapViews | None = None,
                 map_desc: np.ndarray | None = None, fold: str | None = None):
        self.pmap = pmap
        self.model = model if model is not None else DetectionModel.of_map(pmap)
        self.vis_conf = VisibilityConfig.from_dict(vis_conf)
        self.log = EvidenceLog(log, pmap, self.model, self.vis_conf, fold=fold)
        self.views = views if views is not None else map_views(pmap.reconstruction, pmap.point_ids)
        self.map_desc = map_desc
        # In place: the localizer prunes with pmap.bank, so it sees every earlier query's evidence.
        self.folder = replay_folder(pmap, self.log.path, bank=pmap.bank,
                                    contents=LogContents(self.log.header, self.log.records, None))
        self.n_new = 0
        self.config_id: str | None = None
        self._pending: dict[str, Any] | None = None

    @property
    def done(self) -> set[str]:
        """Queries the log holds (their evidence is in the bank)."""
        return self.log.done

    def bind_results(self, config_id: str) -> list[dict[str, Any]]:
        """Switch to one durable unit per query (record + results row, :meth:`commit`) for a run of
        the localize configuration ``config_id``; returns the rows the log holds, to restore.

        A log whose records carry rows of another configuration is refused: its evidence came from
        queries pruned with other settings, and the two runs' filters would mix."""
        other = {r["row"].get("config_id") for r in self.log.records if "row" in r} - {config_id}
        if other:
            raise EvidenceError(
                f"{self.log.path}: recorded by a localize run with other options (config id {sorted(other)[0]}, this "
                f"run {config_id}); its evidence came from queries pruned with those settings. Rerun with the same "
                "options and map to resume it, or use a new --evidence file")
        self.config_id = config_id
        return [r["row"] for r in self.log.records if "row" in r]

    def close(self) -> None:
        """Free the log's lock."""
        self.log.close()

    def after_query(self, result: QueryResult, dataset: Dataset) -> dict[str, Any] | None:
        """Fold ``result``'s detections and misses into the bank (and, unless bound to a results
        file, write its record); returns the row's ``time_evidence_s`` (None for a query the log
        already holds)."""
        from presist.reloc.localize import query_intrinsics

        im = result.image
        if im.name in self.log.done:
            return None  # its record is in the log (a resumed run): counted once, already in the bank
        if self._pending is not None:
            raise EvidenceError(f"{self.log.path}: the record of {self._pending['image']!r} was never committed "
                                "(EvidenceUpdater.commit after each query's row)")
        t_start = time.perf_counter()
        ev = None
        if result.success and result.cam_from_map is not None:
            K, dist, size = query_intrinsics(self.pmap, dataset, im)
            testable = None
            if result.threshold is not None and self.model.detector == "inlier":
                # The bank is still the one this query was pruned with.
                testable = self.pmap.bank.predict_clamped(float(im.time)) >= result.threshold
            map_desc = self.map_desc if self.map_desc is not None else self.pmap.unit_descriptors()
            ev = query_evidence(self.pmap, self.views, np.asarray(result.cam_from_map), K, dist, size,
                                result.inlier_rows, self.model, self.vis_conf, testable,
                                kp=result.keypoints, qdesc=result.descriptors, map_desc=map_desc,
                                inlier_kp=result.inlier_keypoints)
        rec = make_record(self.pmap, im, ev)
        self.log.check_order(rec)
        # Bank first (it validates everything before changing anything), then the log: a record
        # that cannot be applied never reaches the log, and a kill in between loses only memory.
        self.folder.apply(rec, f"{self.log.path} (query {im.name})")
        self.n_new += 1
        extra = {"time_evidence_s": time.perf_counter() - t_start}
        if self.config_id is None:
            killpoint.point("evidence:before_record")
            self.log.append(rec)
        else:
            self._pending = rec
        # The evidence step's own cost (visibility, re-detection, filter update, fsynced log line);
        # not part of the row's time_s (it runs after the pose).
        return extra

    def commit(self, row: dict[str, Any]) -> None:
        """Write the pending record of ``row``'s query with the row in it (one fsynced write):
        from here on a rerun restores the row instead of localizing the query again."""
        rec = self._pending
        if rec is None:
            if row.get("image") in self.log.done:
                return  # a query the log already held (nothing new to write)
            raise EvidenceError(f"{self.log.path}: commit of {row.get('image')!r} without its evidence step")
        if row.get("image") != rec["image"]:
            raise EvidenceError(f"{self.log.path}: row of {row.get('image')!r} for the record of {rec['image']!r}")
        killpoint.point("evidence:before_record")
        self.log.append({**rec, "row": {**row, "config_id": self.config_id}})
        self._pending = None
        killpoint.point("evidence:after_record")


# ----------------------------------------------------------------------------- presist localize --update


def add_localize_arguments(parser: argparse.ArgumentParser) -> None:
    """The evidence options of ``presist localize``."""
    g = parser.add_argument_group("evidence loop")
    g.add_argument("--update", action="store_true",
                   help="fold each query's detections/misses into the filters before the next query (needs --evidence)")
    g.add_argument("--evidence", metavar="LOG", help="append-only evidence log (resumed; the map on disk is not changed)")
    g.add_argument("--detection-model", metavar="JSON", help="P_M/P_F model (default: the map's, from presist calibrate)")
    g.add_argument("--evidence-p-miss", type=float, metavar="P", help="constant P_M for every observation")
    g.add_argument("--evidence-p-false", type=float, metavar="P", help="constant P_F")
    g.add_argument("--evidence-fold", choices=FOLDS, default=None,
                   help="session (a new log's default): a session's looks at a point count as one effective "
                        "observation; independent: every look multiplies in (an existing log keeps its own)")


def updater_from_args(args: argparse.Namespace,
                      conf: LocalizeConfig) -> Callable[[PersistentMap], EvidenceUpdater] | None:
    """The factory localize_to_file calls with the loaded map (None without --update); names the
    method '<method>+evidence' unless --name is given."""
    if not getattr(args, "update", False):
        if getattr(args, "evidence", None):
            raise EvidenceError("--evidence needs --update (the log is written only by the evidence loop)")
        return None
    if not args.evidence:
        raise EvidenceError("--update needs --evidence LOG: the evidence goes to an append-only log, not the map")
    if not args.name:
        conf.name = conf.method + "+evidence"

    def factory(pmap: PersistentMap) -> EvidenceUpdater:
        model = resolve_model(pmap, args.detection_model, args.evidence_p_miss, args.evidence_p_false)
        return EvidenceUpdater(pmap, args.evidence, model, fold=getattr(args, "evidence_fold", None))

    return factory
