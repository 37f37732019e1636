"""Survival pruning: drop map points whose probability of still being there at the query time is low.

The survival of point i at time t comes from the map's persistence filter bank,
``bank.predict(t, index)`` (posterior P(point still exists at t | its observations, its prior)).
A point is kept when its survival is >= the threshold (the method's 0.25 by default), so
``threshold = 0`` keeps everything.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from presist.persistence.config import DictConfig


class SurvivalModel(Protocol):
    """What pruning reads from a map's ``bank``: survival per point at a time. The persistence
    filters (``persistence.filter.FilterBank``) are one; the ground-truth existence of the
    ``existence`` upper-bound row (``reloc.evidence.truth.ExistenceBank``) is another."""

    def __len__(self) -> int: ...

    def predict_clamped(self, t: float, index: Any = None) -> np.ndarray: ...


class PruneConfigError(ValueError):
    pass


@dataclass
class PruneConfig(DictConfig):
    _error = PruneConfigError
    _what = "pruning option"

    enabled: bool = True
    threshold: float = 0.25
    # True: prune the candidate map points before matching (ratio test among the survivors);
    # False: prune the matches (ratio test over all points, the paper's order). None (default):
    # before for exact search, where it shrinks the search; after for the HNSW graph, where a
    # kept-mask makes the walk longer (slower than no pruning) and the ratio test over all points
    # keeps ~2 points more inliers (docs/speed.md, "Query speed and scale").
    before_matching: bool | None = None
    # Fewer survivors than this: remove nothing for that query, order all its matches by S(t)
    # instead (PROSAC, reloc.prosac), so that pruning never leaves a query with a handful of
    # correspondences. 0 (default): always remove.
    min_kept: int = 0

    def prunes_before(self, match_method: str) -> bool:
        """Whether points are pruned before matching with the matcher ``match_method``."""
        if not self.enabled:
            return False
        return match_method != "hnsw" if self.before_matching is None else bool(self.before_matching)

    def __post_init__(self) -> None:
        if not 0.0 <= self.threshold <= 1.0:
            raise PruneConfigError(f"threshold: a survival probability in [0, 1], got {self.threshold}")
        if int(self.min_kept) < 0:
            raise PruneConfigError(f"min_kept: a number of correspondences >= 0, got {self.min_kept}")


@dataclass
class PruneResult:
    keep: np.ndarray  # (K,) bool over the points given
    survival: np.ndarray  # (K,) float survival probabilities (NaN when pruning is off)
    time_s: float

    @property
    def n_kept(self) -> int:
        return int(self.keep.sum())


def survival_at(bank: SurvivalModel, t: float, index: np.ndarray | None = None) -> np.ndarray:
    """Survival probability of the bank's points (all, or rows ``index``) at time ``t``; a point the
    map saw after ``t`` is evaluated at that sighting (it existed then)."""
    return bank.predict_clamped(t, None if index is None else np.asarray(index, dtype=np.int64))


def prune(
    bank: SurvivalModel, t: float, map_idx: np.ndarray | None, conf: PruneConfig | dict[str, Any] | None = None
) -> PruneResult:
    """Keep-mask over ``map_idx`` (rows of the map; None: every point) at query time ``t``."""
    conf = PruneConfig.from_dict(conf)
    t0 = time.perf_counter()
    if not conf.enabled:
        n = len(map_idx) if map_idx is not None else len(bank)
        return PruneResult(np.ones(n, dtype=bool), np.full(n, np.nan), time.perf_counter() - t0)
    s = survival_at(bank, t, map_idx)
    keep = s >= conf.threshold
    return PruneResult(keep, s, time.perf_counter() - t0)
