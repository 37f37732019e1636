"""How a log's query records are folded into the filters: the looks of one session at a point as
correlated observations (their effective number from the detector's measured correlation), or
each look independent.

The persistence filter multiplies in every observation as if the detector's outcomes were
independent given the point's state. Looks at one point within one session (one walk, minutes
apart, from nearby poses, under the same light, with the same shopper in front) are not: on the
calibration store the recorded kind (detection / miss) of two consecutive looks at a present
point within a session has a correlation of about a third (``DetectionModel.session_rho``,
measured by ``presist calibrate``), and a point hidden behind something the map does not know is
missed by nearly every look of the walk. ``fold = "session"`` (the default for new logs) treats
a session's n looks at a point as equicorrelated with correlation rho: they carry the evidence of
n_eff = n / (1 + (n - 1) rho) independent looks (the design effect), so the session's log
likelihoods log P(outcome | present) and log P(outcome | departed) are summed over its looks and
scaled by n_eff / n -- rho = 1 is one effective observation per session (the geometric means of
the looks' likelihoods), rho = 0 every look independent. The session's observation is applied
once, at its latest look; online, every new look at a point in its current session undoes the
session's observation (:meth:`FilterBank.set_state` back to the state before the session) and
applies the re-derived one, so the filters are always what the looks so far give, O(1) per
observation. Evidence between sessions (days apart) adds up as independent. ``fold =
"independent"``: every look multiplies in (logs of version 1 and 2, written before the fold, are
replayed this way). The folded observation is passed to the filter scaled so that its larger
likelihood is 0.5: the posterior depends only on the likelihood ratio, and the scaling keeps it
exact when the product of many looks is tiny (``log_lik`` of such a filter is that of the scaled
observation).
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from presist.persistence.filter import effective_observation

from .model import EvidenceError

if TYPE_CHECKING:
    from presist.mapping.persistent_map import PersistentMap
    from presist.persistence.filter import FilterBank

FOLDS = ("session", "independent")
DEFAULT_FOLD = "session"


def record_likelihoods(rec: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(ids, detected, p_miss, p_false, ...) of a record as flat arrays, detections first; the last
    item is log L1 - log L0 per observation (the evidence it carries for presence)."""
    ids = np.asarray(list(rec["detected"]) + list(rec["missed"]), dtype=np.int64)
    det = np.zeros(ids.size, dtype=bool)
    det[: len(rec["detected"])] = True
    pm = np.asarray(list(rec["p_miss_detected"]) + list(rec["p_miss_missed"]), dtype=np.float64)
    if "p_false_detected" in rec:
        pf = np.asarray(list(rec["p_false_detected"]) + list(rec["p_false_missed"]), dtype=np.float64)
    else:
        pf = np.full(ids.size, float(rec["p_false"]))
    l1 = np.where(det, 1.0 - pm, pm)
    l0 = np.where(det, pf, 1.0 - pf)
    return ids, det, pm, pf, np.log(l1) - np.log(l0)


class RecordFolder:
    """Folds query records into ``bank`` (rows of ``pmap``) in log order, with ``fold`` (see the
    module doc). The state of the current session per point lives here, so one folder must see a
    log's records from the first one (a replay) and nothing else in between."""

    def __init__(self, bank: FilterBank, pmap: PersistentMap, fold: str = DEFAULT_FOLD, rho: float = 1.0):
        if fold not in FOLDS:
            raise EvidenceError(f"evidence fold must be one of {FOLDS}, got {fold!r}")
        if not 0.0 <= float(rho) <= 1.0:
            raise EvidenceError(f"evidence fold: the looks' correlation rho must be in [0, 1], got {rho!r}")
        self.bank, self.pmap, self.fold, self.rho = bank, pmap, fold, float(rho)
        n = len(bank)
        self._codes: dict[str, int] = {}
        self._anon = 0
        self.session = np.full(n, -1, dtype=np.int64)  # session code of each point's current session
        self.count = np.zeros(n, dtype=np.int64)  # looks at the point in that session
        self.sum_l1 = np.zeros(n)  # sum of log L1 over those looks
        self.sum_l0 = np.zeros(n)
        self.pre: dict[str, np.ndarray] = {}  # the filter state before the current session, all rows
        self.n_folded = 0  # looks folded into an earlier look's effective observation

    def _code(self, rec: dict[str, Any]) -> int:
        s = rec.get("session")
        if s is None:  # no session: every record is its own
            self._anon += 1
            return -1 - self._anon
        return self._codes.setdefault(str(s), len(self._codes))

    def apply(self, rec: dict[str, Any], where: str = "") -> None:
        """Fold one record in; errors name ``where`` and change nothing."""
        from presist.mapping.persistent_map import MapError

        ids, det, pm, pf, _ = record_likelihoods(rec)
        if ids.size == 0:
            return
        try:
            rows = self.pmap.rows_of(ids)
        except MapError as e:
            raise EvidenceError(f"{where}: {e}") from None
        t = float(rec["time"])
        try:
            if self.fold == "independent":
                self.bank.update(rows, det, t, pm, pf)
                return
            self._apply_session(rows, det, t, pm, pf, self._code(rec))
        except ValueError as e:
            raise EvidenceError(
                f"{where}: record of {rec.get('image')!r} at t={rec['time']} cannot be applied: {e}. "
                "Evidence must come in time order per point (a query older than the map or than an earlier "
                "record); this record is not applied and the filters are unchanged"
            ) from None

    def _apply_session(self, rows: np.ndarray, det: np.ndarray, t: float, pm: np.ndarray, pf: np.ndarray,
                       code: int) -> None:
        if np.unique(rows).size != rows.size:
            raise ValueError("a record names a point twice")
        bank = self.bank
        # Time order is checked before anything changes (set_state below must not run on a bad record).
        last = np.asarray(bank.last_time)[rows]
        if not (np.isfinite(t) and (t >= last).all()):
            j = int(np.flatnonzero(~(t >= last))[0]) if np.isfinite(t) else 0
            raise ValueError(f"t={t!r} is before the last observation ({float(last[j])!r}) of point "
                             f"{int(np.asarray(self.pmap.point_ids)[rows[j]])}")
        if not self.pre:
            self.pre = bank.state(None)
        l1 = np.log(np.where(det, 1.0 - pm, pm))
        l0 = np.log(np.where(det, pf, 1.0 - pf))
        new = self.session[rows] != code
        cont = rows[~new]
        if cont.size:  # undo the session's effective observation so far
            bank.set_state(cont, {k: v[cont] for k, v in self.pre.items()})
            self.n_folded += int(cont.size)
        fresh = rows[new]
        if fresh.size:  # a new session: the state before it, and empty sums
            snap = bank.state(fresh)
            for k, v in snap.items():
                self.pre[k][fresh] = v
            self.session[fresh] = code
            self.count[fresh] = 0
            self.sum_l1[fresh] = 0.0
            self.sum_l0[fresh] = 0.0
        self.count[rows] += 1
        self.sum_l1[rows] += l1
        self.sum_l0[rows] += l0
        # The session's looks so far as one effective detection (persistence.filter.effective_observation).
        pm_eff, pf_eff = effective_observation(self.sum_l1[rows], self.sum_l0[rows], self.count[rows], self.rho)
        bank.update(rows, True, t, pm_eff, pf_eff)
