"""The detection model: what counts as a detection after a query's pose, and its calibrated rates.

The model itself (:class:`DetectionModel`, its bins and rates, the built-in calibration) lives in
``presist.persistence.detection_model``, below ``mapping`` (whose ``extend`` folds a walk's looks
with it); it is re-exported here, so ``from presist.reloc.evidence.model import DetectionModel``
and pickles naming this module keep working. :func:`resolve_model` (a model file or overrides on
the map's) is the query side's own.
"""
from __future__ import annotations

import os
from typing import TYPE_CHECKING

from presist.persistence.detection_model import (  # noqa: F401  (re-exported)
    DEFAULT_MODEL_PATH,
    DETECTORS,
    INLIER_P_FALSE,
    INLIER_P_MISS,
    RATE_HI,
    RATE_LO,
    SUPPORT_KEYS,
    DetectionModel,
    EvidenceError,
    _shipped,
    _shipped_doc,
    check_support,
)

if TYPE_CHECKING:
    from presist.mapping.persistent_map import PersistentMap

__all__ = ["DEFAULT_MODEL_PATH", "DETECTORS", "INLIER_P_FALSE", "INLIER_P_MISS", "RATE_HI", "RATE_LO", "SUPPORT_KEYS",
           "DetectionModel", "EvidenceError", "check_support", "resolve_model"]


def resolve_model(pmap: PersistentMap, path: str | os.PathLike | None = None, p_miss: float | None = None,
                  p_false: float | None = None) -> DetectionModel:
    """The map's model, replaced by a file, with constant overrides on top."""
    model = DetectionModel.load(path) if path else DetectionModel.of_map(pmap)
    d = model.to_dict()
    if (p_miss is not None or p_false is not None) and d["detector"] == "graded":
        # Constant rates replace the per-outcome likelihoods: the same search, one threshold.
        d.update(detector="guided", source=d["source"] + "; constant rates: detector graded -> guided")
    if p_miss is not None:
        d.update(p_miss=float(p_miss), source=d["source"] + f"; p_miss overridden = {p_miss:g}")
    if p_false is not None:
        d.update(p_false=float(p_false), source=d["source"] + f"; p_false overridden = {p_false:g}")
    return DetectionModel.from_dict(d)


