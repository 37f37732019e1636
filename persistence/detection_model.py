"""The detection model: what counts as a detection of a map point by a look (a query after its pose,
or a later walk's image in ``presist extend``), and its calibrated rates.

The query side's evidence (``reloc.evidence``: the detector, the log, ``presist calibrate``) and
``mapping.extend``'s walk evidence read the same model: ``map.json`` ``detection_model`` over the
built-in calibration (``persistence/data/detection_model.json``), P_M looked up by angle and scale
bin. It lives here, below both (it depends on nothing but this package), and
``reloc.evidence.model`` re-exports it (imports and pickles of ``presist.reloc.evidence.model``
names keep working).
"""
from __future__ import annotations

import copy
import functools
import json
import os
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, ClassVar, Protocol

import numpy as np

from presist.persistence.config import DictConfig


class HasMeta(Protocol):
    """What :meth:`DetectionModel.of_map` reads of a map (``mapping.PersistentMap``: its ``map.json``
    as ``meta``, and its folder for the error message)."""

    meta: dict[str, Any]
    root: Any


RATE_LO, RATE_HI = 1e-3, 0.999  # every rate written to the log or a model is clipped to these


class EvidenceError(ValueError):
    """A bad detection model or evidence input (``reloc.evidence`` raises it too)."""


DETECTORS = ("graded", "guided", "inlier")

# The shipped calibration (package data of presist.persistence: found installed and editable alike).
DEFAULT_MODEL_PATH = resources.files("presist.persistence") / "data" / "detection_model.json"


@functools.lru_cache(maxsize=1)
def _shipped_doc() -> dict[str, Any]:
    try:
        return json.loads(DEFAULT_MODEL_PATH.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise EvidenceError(f"{DEFAULT_MODEL_PATH}: the built-in detection model is unreadable ({e}); "
                            "reinstall presist or write one with presist calibrate") from None


def _shipped(key: str) -> Any:
    doc = _shipped_doc()
    if key == "offset_edges" and key not in doc:
        return []  # a built-in model from before the offset bins
    if key in ("support", "session_rho") and key not in doc:
        return None  # a built-in model from before the support test / the measured correlation
    return copy.deepcopy(doc[key])  # a fresh copy: a model's tables are its own


# The calibration of the inlier detector (detection = inlier of the final pose only): `presist
# calibrate --detector inlier` on the default synthetic store, seed 1 (a store the demo, seed 0,
# does not use), known-pose map with the table prior, 80 queries: 70k / 38k present / departed
# expected-visible point-query pairs. Rows: 0-10, 10-20, 20-30 deg; columns: ratio 1-1.25-1.6-2.
INLIER_P_MISS = [[0.6243, 0.7882, 0.7342], [0.8689, 0.9454, 0.9757], [0.928, 0.9876, 0.9959]]
INLIER_P_FALSE = 0.0743


SUPPORT_KEYS = ("radius_px", "depth_tol")


def check_support(sup: Any) -> dict[str, Any]:
    """A valid support-test config (see DetectionModel.support) or an EvidenceError naming the field."""
    if not isinstance(sup, dict) or set(sup) != set(SUPPORT_KEYS):
        raise EvidenceError(f"detection model: support must be null or {{{', '.join(map(repr, SUPPORT_KEYS))}}}, "
                            f"got {sup!r}")
    out = {"radius_px": float(sup["radius_px"]), "depth_tol": float(sup["depth_tol"])}
    if not (out["radius_px"] > 0 and 0 <= out["depth_tol"] < 1):
        raise EvidenceError(f"detection model: support needs radius_px > 0 and depth_tol in [0, 1), got {sup!r}")
    return out


@dataclass
class DetectionModel(DictConfig):
    """The detector (what counts as a detection) and its rates: P_M per (angle, distance-ratio)
    bin of the nearest map view, one P_F.

    ``detector``: ``"guided"`` = an inlier of the final pose, or **re-found** after the pose: the
    query keypoint within ``radius_px`` of the point's projection whose descriptor is nearest to
    the point's, if that L2 distance (unit descriptors) is <= ``max_distance``; ``"inlier"`` = an
    inlier only (the old definition: SIFT's global ratio test and the pruning decide, so a present
    point was missed 62-99 % of the time). The rates are only valid for the detector (and
    thresholds) they were calibrated with, so all of it is one model.

    Bins: ``angle_edges`` in degrees and ``scale_edges`` over max(r, 1/r) of the distance
    ratio; values beyond the last edge use the last bin. ``p_miss`` is a scalar or a
    len(angle_edges)-1 x len(scale_edges)-1 table.
    """

    _error: ClassVar[type[Exception]] = EvidenceError
    _what: ClassVar[str] = "detection model field"

    # Defaults: the shipped calibration, DEFAULT_MODEL_PATH (`presist calibrate --detector graded`
    # on the default synthetic store, seed 1, a store the demo (seed 0) does not use; see docs/evidence.md
    # "The evidence loop"). Bins: 0-10-20-30 deg x distance ratio 1-1.25-1.6-2.
    angle_edges: list[float] = field(default_factory=lambda: _shipped("angle_edges"))
    scale_edges: list[float] = field(default_factory=lambda: _shipped("scale_edges"))
    p_miss: Any = field(default_factory=lambda: _shipped("p_miss"))
    p_false: float = field(default_factory=lambda: _shipped("p_false"))
    source: str = field(default_factory=lambda: "built-in: " + _shipped("source"))
    counts: dict[str, Any] | None = None  # calibration sample sizes (the shipped file has them)
    detector: str = field(default_factory=lambda: _shipped("detector"))
    # The search window around the projection; the inlier threshold (RansacConfig.max_error_px,
    # 8 px) is its upper end, the shipped 3 px separates present from departed points best on the
    # calibration store (an identical item restocked ~2 cm off is farther away).
    radius_px: float = field(default_factory=lambda: _shipped("radius_px"))
    max_distance: float = field(default_factory=lambda: _shipped("max_distance"))  # "guided" only
    # detector "graded": the outcome of the guided search is one of inlier / re-found at a
    # descriptor distance in [0, e0), [e0, e1), ... / nearest beyond the last edge / no keypoint
    # in the window, and each outcome has its own calibrated likelihoods
    # P(outcome | present) and P(outcome | departed) per (angle, scale) bin: ``p_outcome`` =
    # {"present": [outcome][angle][scale], "departed": [...]}.
    distance_edges: list[float] = field(default_factory=lambda: _shipped("distance_edges"))
    # detector "graded": every outcome with a keypoint (inlier, the re-found distance bins, only
    # farther descriptors) is split further by the **offset** in pixels between the point's
    # projection under the query's pose and that keypoint (for an inlier: its matched keypoint,
    # i.e. its reprojection error), bins [0, o0), [o0, o1), ..., beyond the last edge. A present
    # point re-projects within pose error + SIFT noise (median 0.5 px for inliers on the
    # calibration store), an identical item restocked 1-3 cm off lands a few px away (median
    # 2.0 px), which the descriptor cannot tell. [] = no offset bins (models written before the
    # offset, read from map.json / log headers / files without this field).
    offset_edges: list[float] = field(default_factory=lambda: _shipped("offset_edges"))
    p_outcome: dict[str, Any] | None = field(default_factory=lambda: _shipped("p_outcome"))
    # The support test of the search after the pose (``detect.supported``): {"radius_px",
    # "depth_tol"}; an expected-visible point (not an inlier) is searched for -- and can be
    # missed -- only when no map point projecting within radius_px of it is nearer than
    # (1 - depth_tol) x its depth. None: every expected-visible point (models calibrated before
    # the test). The rates are calibrated with the test in place.
    support: dict[str, Any] | None = field(default_factory=lambda: _shipped("support"))
    # The correlation of the recorded kind (detection / miss) of consecutive looks at a present
    # point within one session (``presist calibrate``); the log's session fold counts a session's n
    # looks as n / (1 + (n - 1) rho) independent ones (``fold``). None: 1, one effective
    # observation per session (models calibrated before it was measured).
    session_rho: float | None = field(default_factory=lambda: _shipped("session_rho"))

    @classmethod
    def from_dict(cls, d: Any) -> DetectionModel:
        # A stored model from before the guided detector (no "detector" field: map.json,
        # --detection-model files, log headers) was calibrated for inliers only.
        if isinstance(d, dict) and "detector" not in d and "p_miss" in d:
            d = {**d, "detector": "inlier"}
        # A stored model from before the offset bins: its outcome tables have none.
        if isinstance(d, dict) and "offset_edges" not in d:
            d = {**d, "offset_edges": []}
        # ... from before the support test: calibrated over every miss; before the correlation.
        if isinstance(d, dict) and "support" not in d:
            d = {**d, "support": None}
        if isinstance(d, dict) and "session_rho" not in d:
            d = {**d, "session_rho": None}
        return super().from_dict(d)

    @classmethod
    def inlier_default(cls) -> DetectionModel:
        """The built-in calibration of the inlier detector (detection = inlier only)."""
        return cls(p_miss=[list(r) for r in INLIER_P_MISS], p_false=INLIER_P_FALSE, detector="inlier", p_outcome=None,
                   offset_edges=[], support=None, session_rho=None,
                   source="built-in: presist calibrate --detector inlier on the default synthetic store, seed 1")

    def __post_init__(self) -> None:
        if self.support is not None:
            self.support = check_support(self.support)
        if self.session_rho is not None and not 0.0 <= float(self.session_rho) <= 1.0:
            raise EvidenceError(f"detection model: session_rho must be in [0, 1] (a correlation), got {self.session_rho!r}")
        if self.detector not in DETECTORS:
            raise EvidenceError(f"detection model: detector must be one of {DETECTORS}, got {self.detector!r}")
        if not self.radius_px > 0:
            raise EvidenceError(f"detection model: radius_px must be > 0 pixels, got {self.radius_px}")
        if not 0 < self.max_distance <= 2:
            raise EvidenceError(f"detection model: max_distance must be in (0, 2] (L2 between unit descriptors), "
                                f"got {self.max_distance}")
        e = np.asarray(self.distance_edges, dtype=np.float64)
        if e.ndim != 1 or e.size < 1 or np.any(np.diff(e) <= 0) or e[0] <= 0:
            raise EvidenceError(f"detection model: distance_edges must be increasing positive numbers, got {self.distance_edges!r}")
        o = np.asarray(self.offset_edges, dtype=np.float64)
        if o.ndim != 1 or np.any(np.diff(o) <= 0) or np.any(o <= 0):
            raise EvidenceError(f"detection model: offset_edges must be increasing positive pixel offsets (or []), "
                                f"got {self.offset_edges!r}")
        if self.detector == "graded":
            want = (self.n_outcomes, len(self.angle_edges) - 1, len(self.scale_edges) - 1)
            po = self.p_outcome
            if not isinstance(po, dict) or set(po) != {"present", "departed"}:
                raise EvidenceError("detection model: detector 'graded' needs p_outcome = {\"present\": ..., "
                                    "\"departed\": ...} (write one with presist calibrate --detector graded)")
            for k, v in po.items():
                a = np.asarray(v, dtype=np.float64)
                if a.shape != want or not np.all((a > 0) & (a < 1)):
                    raise EvidenceError(f"detection model: p_outcome[{k!r}] must be a {want} table of rates in (0, 1) "
                                        f"(outcome x angle bin x scale bin), got shape {a.shape}")

        for name in ("angle_edges", "scale_edges"):
            e = np.asarray(getattr(self, name), dtype=np.float64)
            if e.ndim != 1 or e.size < 2 or np.any(np.diff(e) <= 0):
                raise EvidenceError(f"detection model: {name} must be >= 2 increasing numbers, got {getattr(self, name)!r}")
        shape = (len(self.angle_edges) - 1, len(self.scale_edges) - 1)
        pm = np.asarray(self.p_miss, dtype=np.float64)
        if pm.ndim != 0 and pm.shape != shape:
            raise EvidenceError(f"detection model: p_miss must be a number or a {shape[0]}x{shape[1]} table "
                                f"(angle bins x scale bins), got shape {pm.shape}")
        for name, v in (("p_miss", pm), ("p_false", np.asarray(self.p_false, dtype=np.float64))):
            if not np.all((v > 0) & (v < 1)):
                raise EvidenceError(f"detection model: {name} must be in (0, 1), got {v.tolist()!r}")

    @property
    def n_offsets(self) -> int:
        return len(self.offset_edges) + 1

    @property
    def uses_offset(self) -> bool:
        return self.detector == "graded" and self.n_offsets > 1

    @property
    def n_outcomes(self) -> int:
        # (inlier, the distance bins, beyond the last edge) x offset bins, and no keypoint
        return (len(self.distance_edges) + 2) * self.n_offsets + 1

    def outcomes(self, inlier: np.ndarray, distance: np.ndarray, offset: np.ndarray | None = None) -> np.ndarray:
        """Outcome index: kind 0 inlier, 1.. re-found with distance below each edge, then beyond
        the last edge, each times ``n_offsets`` plus the offset bin (``offset``: pixels between
        the projection and the keypoint; needed when the model has offset bins); the last index:
        no keypoint in the window (distance inf)."""
        d = np.asarray(distance, dtype=np.float64)
        kind = 1 + np.searchsorted(np.asarray(self.distance_edges, np.float64), d, side="right")
        kind[np.asarray(inlier, bool)] = 0
        out = kind * self.n_offsets
        if self.n_offsets > 1:
            if offset is None:
                raise EvidenceError("this detection model has offset bins (offset_edges): the outcome needs each "
                                    "keypoint's offset from the projection")
            # nan (no projection) falls in the last bin: as far as can be
            ob = np.searchsorted(np.asarray(self.offset_edges, np.float64), np.asarray(offset, np.float64), side="right")
            out = out + ob
        out[~np.isfinite(d) & ~np.asarray(inlier, bool)] = self.n_outcomes - 1
        return out

    def p_miss_at(self, angle_deg: np.ndarray, scale: np.ndarray) -> np.ndarray:
        pm = np.asarray(self.p_miss, dtype=np.float64)
        angle_deg = np.asarray(angle_deg, dtype=np.float64)
        if pm.ndim == 0:
            return np.full(angle_deg.shape, float(pm))
        ai, si = self.bins(angle_deg, scale)
        return pm[ai, si]

    def bins(self, angle_deg: np.ndarray, scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(angle bin, scale bin) of each look. Beyond the last edge (inf: no map view) is the last
        bin, and so is an unknown value (nan): the largest angle / scale change, where a present
        point is missed most often, so an unknown look weighs least either way (a miss there is
        the weakest evidence of departure, a detection the weakest of presence)."""
        a = np.nan_to_num(np.asarray(angle_deg, dtype=np.float64), nan=1e9, posinf=1e9)
        s = np.asarray(scale, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.nan_to_num(np.maximum(s, 1.0 / s), nan=1e9, posinf=1e9)  # farther or nearer alike
        ai = np.clip(np.searchsorted(self.angle_edges, a, side="right") - 1, 0, len(self.angle_edges) - 2)
        si = np.clip(np.searchsorted(self.scale_edges, s, side="right") - 1, 0, len(self.scale_edges) - 2)
        return ai, si

    @classmethod
    def of_map(cls, pmap: HasMeta) -> DetectionModel:
        """The model stored in the map's map.json (``detection_model``), else the default."""
        doc = getattr(pmap, "meta", {}).get("detection_model")
        if doc is None:
            return cls()
        try:
            return cls.from_dict(doc)
        except EvidenceError as e:
            raise EvidenceError(f"{Path(getattr(pmap, 'root', None) or '.') / 'map.json'}: detection_model: {e}") from None

    @classmethod
    def load(cls, path: str | os.PathLike) -> DetectionModel:
        p = Path(path)
        try:
            doc = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise EvidenceError(f"{p}: not a readable detection model JSON ({e}); write one with `presist calibrate`") from None
        try:
            return cls.from_dict(doc)
        except EvidenceError as e:
            raise EvidenceError(f"{p}: {e}") from None


