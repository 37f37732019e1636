"""The evidence loop: what a localized query saw updates the map's persistence filters.

After a query is localized (pose = the final refined pose), the map points are classified
(:mod:`mapping.visibility`, whose limits are documented there) by the model's ``detector``:

* ``"graded"`` (the default): every inlier of the final pose and every **expected-visible**
  point (in the image with a margin, in front, a map view within 30 degrees / a factor 2 in
  distance, not behind nearer map points in a 12 px depth buffer) is searched for after the
  pose: the query keypoint within ``radius_px`` of its projection with the nearest descriptor
  (:func:`window_match`). The outcome (inlier / re-found at a descriptor distance in one of
  a few bins / only farther descriptors, each split by the keypoint's offset from the projection
  in pixels -- for an inlier its reprojection error -- / no keypoint in the window) has calibrated likelihoods
  P(outcome | present) and P(outcome | departed) per (angle, scale) bin, written as one
  detection or miss with its own P_M and P_F (:func:`_graded`). The search covers pruned
  points too (they had no chance to match, but they can be re-found).
* ``"guided"``: detection = inlier or re-found with descriptor distance <= ``max_distance``;
  miss = expected visible and not detected; one P_M table and one P_F.
* ``"inlier"`` (the old definition): detection = inlier of the final pose; miss = expected
  visible, not an inlier and not dropped by the query's pruning.
* everything else gives no observation.

The search skips points the view does not support (the model's ``support``: a map point within
24 px nearer than half the depth; :func:`supported`). The rates are calibrated on a synthetic
store's ground truth (``presist calibrate``) or, without it, by EM over a log of the map's own
localizations (``presist calibrate --self``), stored in ``map.json`` (``detection_model``) and
overridable (``--detection-model FILE``, ``--p-miss``, ``--p-false``). The built-in default is
``persistence/data/detection_model.json``.

**The evidence log** (append-only JSONL). Line 1 is a header naming the map (point count and
a hash of its point ids), the detection model and how records are folded (``fold``); then one
record per processed query in time order::

    {"kind": "query", "image", "session", "time", "localized", "detected": [point3D ids],
     "missed": [ids], "p_miss_detected": [..], "p_miss_missed": [..], "p_false": float,
     "p_false_detected": [..], "p_false_missed": [..], "outcome_detected": [..], "outcome_missed": [..],
     "bin_detected": [..], "bin_missed": [..], "unsupported": int, "row": {results.jsonl line}}

(log version 3: ``p_false_*`` / ``outcome_*`` only with the graded detector, ``row`` when the run
writes a results file; versions 1 and 2 are still read and replayed with independent looks.)

The map's filters with evidence are a deterministic replay of map + log (:func:`replay`, folding
with the header's fold, :mod:`.fold`). One writer at a time (an OS lock on ``LOG.lock``, naming
its holder). Each record is written with one ``write`` + fsync, carrying its query's results row:
one durable unit per query, so a run killed anywhere resumes to exactly what an uninterrupted run
gives (``EvidenceUpdater``); a record torn by a kill (the last line, without its newline or not
valid JSON) is dropped on the next open and that query is redone. Ordering rule: records must not
go back in time (an error naming the line), and a record before a point's last observation (e.g.
a query older than the map) is an error naming the point, never a silent reorder (the filter
needs monotone time).

Modules (one concern each): :mod:`.model` (the detection model, :func:`resolve_model`),
:mod:`.detect` (one query's search, support test and outcomes), :mod:`.fold` (records into
filters), :mod:`.log` (the log, :func:`replay`), :mod:`.selfcal` (``presist calibrate --self``),
:mod:`.updater` (the hook on the query path, ``presist localize --update``), :mod:`.truth`
(ground truth per point, the existence bank) and :mod:`.calibration` (``presist calibrate``).
They build on the query path (``reloc.localize``), which imports none of them.
"""
from __future__ import annotations

from .model import (
    DEFAULT_MODEL_PATH,
    DETECTORS,
    INLIER_P_FALSE,
    INLIER_P_MISS,
    RATE_HI,
    RATE_LO,
    DetectionModel,
    EvidenceError,
    resolve_model,
)
from .detect import QueryEvidence, inlier_offsets, query_evidence, search_rows, supported, window_match
from .fold import DEFAULT_FOLD, FOLDS, RecordFolder
from .log import (
    LOG_FORMAT,
    LOG_VERSION,
    READ_VERSIONS,
    EvidenceLog,
    LogContents,
    apply_record,
    check_header,
    folder_for,
    header_fold,
    log_id,
    make_record,
    map_signature,
    read_log,
    refuse_baked,
    replay,
    replay_folder,
)
from .truth import ExistenceBank, PointTruth, existence_map, point_truth
from .updater import EvidenceUpdater, add_localize_arguments, updater_from_args
from .calibration import calibrate, write_model_to_map

__all__ = [
    "DEFAULT_FOLD",
    "FOLDS",
    "RecordFolder",
    "folder_for",
    "header_fold",
    "replay_folder",
    "DEFAULT_MODEL_PATH",
    "DETECTORS",
    "DetectionModel",
    "EvidenceError",
    "EvidenceLog",
    "EvidenceUpdater",
    "ExistenceBank",
    "INLIER_P_FALSE",
    "INLIER_P_MISS",
    "LOG_FORMAT",
    "LOG_VERSION",
    "LogContents",
    "PointTruth",
    "QueryEvidence",
    "RATE_HI",
    "RATE_LO",
    "READ_VERSIONS",
    "add_localize_arguments",
    "apply_record",
    "calibrate",
    "check_header",
    "existence_map",
    "inlier_offsets",
    "log_id",
    "make_record",
    "map_signature",
    "point_truth",
    "query_evidence",
    "read_log",
    "refuse_baked",
    "replay",
    "resolve_model",
    "search_rows",
    "supported",
    "updater_from_args",
    "window_match",
    "write_model_to_map",
]
