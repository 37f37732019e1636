"""The evidence log: an append-only JSONL of per-query detections and misses, and its replay."""
from __future__ import annotations

import hashlib
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from presist.mapping.visibility import VisibilityConfig

from .detect import QueryEvidence
from .fold import DEFAULT_FOLD, FOLDS, RecordFolder
from .model import DetectionModel, EvidenceError

if TYPE_CHECKING:
    from presist.mapping.dataset import ImageRecord
    from presist.mapping.persistent_map import PersistentMap
    from presist.persistence.filter import FilterBank

LOG_FORMAT = "presist.evidence"
# 2: a record may carry one P_F per observation (p_false_detected / p_false_missed), which a
# version-1 reader would ignore; version-1 logs (one p_false per record) are still read.
# 3: the header names how records are folded (``fold``: one effective observation per point per
# session, :mod:`.fold`); a record may carry its query's results row (``row``: the one durable
# unit per query that a resumed run restores from), each observation's outcome and (angle,
# scale) bin (``outcome_*``, ``bin_*``: what ``presist calibrate --self`` fits) and the count of
# misses the support test dropped (``unsupported``). Versions 1 and 2 are still read (folded
# independently, as they were written).
LOG_VERSION = 3
READ_VERSIONS = (1, 2, 3)
PAIRED = (("p_false_detected", "p_false_missed"), ("outcome_detected", "outcome_missed"), ("bin_detected", "bin_missed"))


def map_signature(pmap: PersistentMap) -> dict[str, Any]:
    ids = np.ascontiguousarray(np.asarray(pmap.point_ids, dtype=np.int64))
    return {"points": int(ids.size), "ids_sha1": hashlib.sha1(ids.tobytes()).hexdigest()[:16]}


@dataclass
class LogContents:
    header: dict[str, Any] | None
    records: list[dict[str, Any]]
    torn_at: int | None  # byte offset of a torn last line (None: the file ends cleanly)


def read_log(path: str | os.PathLike) -> LogContents:
    """Header and records of an evidence log; a torn last line is reported, not returned."""
    from presist.persistence.jsonl import read_headed_log

    p = Path(path)
    header, lines, torn_at = read_headed_log(
        p, EvidenceError, fmt=LOG_FORMAT, versions=READ_VERSIONS, kind="query", what="evidence log",
        record="a query record",
        required=("image", "time", "detected", "missed", "p_miss_detected", "p_miss_missed", "p_false"))
    records: list[dict[str, Any]] = []
    for lineno, doc in lines:
        i = lineno - 1
        if len(doc["p_miss_detected"]) != len(doc["detected"]) or len(doc["p_miss_missed"]) != len(doc["missed"]):
            raise EvidenceError(f"{p}:{i + 1}: p_miss_detected/p_miss_missed must match detected/missed in length")
        for a, b in PAIRED:
            if (a in doc) != (b in doc) or (a in doc and (len(doc[a]) != len(doc["detected"])
                                                          or len(doc[b]) != len(doc["missed"]))):
                raise EvidenceError(f"{p}:{i + 1}: {a}/{b} must both be there and match detected/missed in length")
        if "row" in doc and not (isinstance(doc["row"], dict) and doc["row"].get("image") == doc["image"]):
            raise EvidenceError(f"{p}:{i + 1}: the record's results row is not a row of its image {doc['image']!r}")
        doc["_line"] = i + 1
        records.append(doc)
    return LogContents(header, records, torn_at)


def check_header(path: Path, header: dict[str, Any] | None, pmap: PersistentMap) -> None:
    """A log recorded against another map (point count, id hash) is an error naming both."""
    if header is None:
        return
    want = map_signature(pmap)
    got = header.get("map", {})
    if {k: got.get(k) for k in want} != want:
        raise EvidenceError(
            f"{path}: evidence log of another map (points {got.get('points')}, ids {got.get('ids_sha1')}; "
            f"this map {(getattr(pmap, 'root', None) or '<in-memory map>')}: {want['points']}, {want['ids_sha1']}); "
            "use a new --evidence file for this map"
        )


def log_id(path: str | os.PathLike) -> str:
    """Identity of a log: the hash of its header line (written once, at creation)."""
    with open(path, "rb") as f:
        return hashlib.sha1(f.readline()).hexdigest()[:16]


def refuse_baked(path: Path, pmap: PersistentMap) -> None:
    """A map made by ``presist update`` from this log already holds its records."""
    if not path.exists() or not path.stat().st_size:
        return
    lid = log_id(path)
    if lid in [e.get("log_id") for e in getattr(pmap, "meta", {}).get("evidence", [])]:
        raise EvidenceError(f"{path}: this map ({getattr(pmap, 'root', None) or '<in-memory map>'}) already holds this log's evidence "
                            f"(baked by presist update, log id {lid}); replaying it would count it twice")


def apply_record(bank: FilterBank, pmap: PersistentMap, rec: dict[str, Any], where: str = "") -> None:
    """Fold one query record into ``bank`` (rows of ``pmap``), every observation independent;
    errors name the record. A log is replayed with its header's fold (:func:`folder_for`)."""
    RecordFolder(bank, pmap, "independent").apply(rec, where)


def header_fold(header: dict[str, Any] | None) -> str:
    """How a log's records are folded: its header's ``fold``; logs before version 3: independent."""
    if header is None:
        return DEFAULT_FOLD
    if int(header.get("version", 1)) < 3:
        return "independent"  # written before the fold: replayed as it was written
    fold = header.get("fold", "independent")
    if fold not in FOLDS:
        raise EvidenceError(f"evidence log header: fold must be one of {FOLDS}, got {fold!r}")
    return fold


def header_rho(header: dict[str, Any] | None) -> float:
    """The looks' correlation a session fold uses: the header model's ``session_rho`` (1: one
    observation per session, for models calibrated before it was measured)."""
    model = (header or {}).get("detection_model") or {}
    rho = model.get("session_rho")
    return 1.0 if rho is None else float(rho)


def folder_for(bank: FilterBank, pmap: PersistentMap, header: dict[str, Any] | None) -> RecordFolder:
    return RecordFolder(bank, pmap, header_fold(header), header_rho(header))


def replay(pmap: PersistentMap, log: str | os.PathLike, bank: FilterBank | None = None,
           until: float | None = None, contents: LogContents | None = None) -> FilterBank:
    """The map's bank (a copy unless ``bank`` is given) with every record of ``log`` folded in,
    in file order (optionally only records with time < ``until``), with the log's fold."""
    return replay_folder(pmap, log, bank, until, contents).bank


def replay_folder(pmap: PersistentMap, log: str | os.PathLike, bank: FilterBank | None = None,
                  until: float | None = None, contents: LogContents | None = None) -> RecordFolder:
    """:func:`replay`, returning the folder (its bank, and the session state a run goes on from)."""
    p = Path(log)
    contents = read_log(p) if contents is None else contents
    check_header(p, contents.header, pmap)
    refuse_baked(p, pmap)
    folder = folder_for(pmap.bank.copy() if bank is None else bank, pmap, contents.header)
    last = -np.inf
    for rec in contents.records:
        t = float(rec["time"])
        if until is not None and t >= until:
            break
        if t < last:
            raise EvidenceError(f"{p}:{rec['_line']}: record at t={t} is before the previous one (t={last}); "
                                "an evidence log must be in time order")
        folder.apply(rec, f"{p}:{rec['_line']}")
        last = t
    return folder


class EvidenceLog:
    """Append side of the log: one writer at a time (an OS lock on ``LOG.lock``, held until
    :meth:`close` or the process ends), header on creation, torn tail dropped, one fsynced write
    per record.

    ``fold``: how a new log's records are folded (:mod:`.fold`); an existing log keeps its
    header's, and asking for another is an error naming both."""

    def __init__(self, path: str | os.PathLike, pmap: PersistentMap, model: DetectionModel,
                 vis_conf: VisibilityConfig | None = None, fold: str | None = None):
        from presist.persistence.locking import LockHeld, hold_lock

        from presist.reloc import killpoint

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self.lock = hold_lock(self.path, "this evidence log")
        except LockHeld as e:
            raise EvidenceError(str(e)) from None
        killpoint.point("evidence:locked")
        if self.path.exists() and self.path.stat().st_size:
            contents = read_log(self.path)
            if contents.torn_at is not None:
                # The kill happened inside this record: cut it off, its query is redone.
                with open(self.path, "r+b") as f:
                    f.truncate(contents.torn_at)
                    os.fsync(f.fileno())
                print(f"{self.path}: dropped a torn last record (interrupted run); that query is redone",
                      file=sys.stderr)
                contents = read_log(self.path)
        if self.path.exists() and self.path.stat().st_size:  # (a torn header leaves an empty file: new log)
            if contents.header is None:
                raise EvidenceError(f"{self.path}: not a presist evidence log (no header)")
            check_header(self.path, contents.header, pmap)
            recorded = contents.header.get("detection_model")
            try:  # as this code reads it (fields added since are filled in as from_dict does)
                recorded = DetectionModel.from_dict(recorded).to_dict() if recorded is not None else None
            except EvidenceError as e:
                raise EvidenceError(f"{self.path}:1: detection_model: {e}") from None
            if recorded is not None and _model_key(recorded) != _model_key(model.to_dict()):
                raise EvidenceError(
                    f"{self.path}: recorded with another detection model ({str(recorded.get('source'))[:120]!r}; this run: "
                    f"{model.source[:120]!r}); its records' rates would mix with this model's. Use a new --evidence file, "
                    "or rerun with the log's model (--detection-model FILE)")
            have = header_fold(contents.header)
            if fold is not None and fold != have:
                raise EvidenceError(f"{self.path}: this log folds its records {have!r} (its header); asked for "
                                    f"{fold!r}. Use a new --evidence file for another fold")
            self.header, self.records = contents.header, contents.records
        else:
            self.header = {"format": LOG_FORMAT, "version": LOG_VERSION, "map": map_signature(pmap),
                           "map_dir": str(getattr(pmap, "root", None) or ""), "detection_model": model.to_dict(),
                           "visibility": (vis_conf or VisibilityConfig()).to_dict(), "fold": fold or DEFAULT_FOLD}
            self.records = []
            self._write(self.header)

    def close(self) -> None:
        """Free the lock (a later writer may open the log)."""
        self.lock.release()

    @property
    def fold(self) -> str:
        return header_fold(self.header)

    @property
    def done(self) -> set[str]:
        return {str(r["image"]) for r in self.records}

    @property
    def last_time(self) -> float:
        return float(self.records[-1]["time"]) if self.records else -np.inf

    def _write(self, doc: dict[str, Any]) -> None:
        from presist.reloc import killpoint

        line = (json.dumps(doc, separators=(",", ":")) + "\n").encode()
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            if doc.get("kind") == "query" and killpoint.should_kill("evidence:mid_record"):
                os.write(fd, line[: len(line) // 2])  # the test's torn record: half a line on disk
                os.fsync(fd)
                killpoint.kill()
            os.write(fd, line)  # one write: a kill leaves the record whole or torn, never interleaved
            os.fsync(fd)
        finally:
            os.close(fd)

    def check_order(self, rec: dict[str, Any]) -> None:
        t = float(rec["time"])
        if t < self.last_time:
            raise EvidenceError(
                f"{self.path}: query {rec['image']!r} at t={t} is before the log's last record (t={self.last_time}); "
                "queries must be processed in time order (use a new --evidence file for an earlier set)"
            )

    def append(self, rec: dict[str, Any]) -> None:
        self.check_order(rec)
        self._write(rec)
        self.records.append({**rec, "_line": len(self.records) + 2})


def _model_key(d: dict[str, Any]) -> str:
    """What makes two detection models the same for a log: everything but where they came from."""
    return json.dumps({k: v for k, v in d.items() if k not in ("source", "counts")}, sort_keys=True)


def make_record(pmap: PersistentMap, im: ImageRecord, ev: QueryEvidence | None) -> dict[str, Any]:
    rec: dict[str, Any] = {"kind": "query", "image": im.name, "session": getattr(im, "session", None),
                           "time": float(im.time), "localized": ev is not None}
    if ev is None:
        rec.update(detected=[], missed=[], p_miss_detected=[], p_miss_missed=[], p_false=0.05)
        return rec
    ids = np.asarray(pmap.point_ids, dtype=np.int64)[ev.rows]
    pm = np.round(ev.p_miss, 5)
    pf = np.asarray(ev.p_false, dtype=np.float64)
    rec.update(detected=ids[ev.detected].tolist(), missed=ids[~ev.detected].tolist(),
               p_miss_detected=pm[ev.detected].tolist(), p_miss_missed=pm[~ev.detected].tolist(),
               p_false=round(float(pf.mean()) if pf.size else 0.05, 5))
    if pf.ndim:  # one P_F per observation (detector "graded"); p_false above is then only their mean
        pf = np.round(pf, 5)
        rec.update(p_false_detected=pf[ev.detected].tolist(), p_false_missed=pf[~ev.detected].tolist())
    if ev.outcome is not None:  # what presist calibrate --self fits: the outcome and bin of each observation
        oc = np.asarray(ev.outcome, dtype=np.int64)
        rec.update(outcome_detected=oc[ev.detected].tolist(), outcome_missed=oc[~ev.detected].tolist())
    if ev.bin is not None:
        b = np.asarray(ev.bin, dtype=np.int64)
        rec.update(bin_detected=b[ev.detected].tolist(), bin_missed=b[~ev.detected].tolist())
    if ev.n_unsupported:
        rec["unsupported"] = int(ev.n_unsupported)
    return rec
