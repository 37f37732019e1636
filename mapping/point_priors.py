"""Per-point priors and filters from observations, shared by ``presist map``, ``presist attach`` and
``presist extend``: the background prior and filter initialisation (:class:`PriorConfig`), the
priors file read against a dataset's masks, and the filter bank of a model's own observations.
Nothing here knows the map format (mapping.persistent_map), so every map-making stage can use it."""
from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from presist.mapping.association import BACKGROUND_Q25, BACKGROUND_Q75
from presist.persistence.config import DictConfig

if TYPE_CHECKING:
    from presist.mapping.dataset import Dataset
    from presist.persistence.filter import FilterBank

# A later session's image that should have seen a point and did not: a weak miss (P_M 0.8), for a
# non-match there is often a matching gap (viewpoint, blur, a shopper in front), not a departure.
P_MISS_UNSEEN = 0.8


class PriorError(ValueError):
    pass


@dataclass
class PriorConfig(DictConfig):
    """The background prior and the filter initialisation, shared by ``presist map`` and
    ``presist attach`` (the same model gets the same filters either way)."""

    _error: ClassVar[type[Exception]] = PriorError
    background_q25: float = BACKGROUND_Q25
    background_q75: float = BACKGROUND_Q75
    p_miss: float = 0.2  # filter init: one detection per distinct map observation time
    p_false: float = 0.05

    def __post_init__(self) -> None:
        if not 0 < self.background_q25 < self.background_q75:
            raise self._error(
                f"background prior: need 0 < q25 < q75 seconds, got {self.background_q25}, {self.background_q75}"
            )
        self._check_rates("p_miss", "p_false")

    def _check_rates(self, *names: str) -> None:
        for name in names:
            v = getattr(self, name)
            if not 0 < v < 1:
                raise self._error(f"{name}: must be in (0, 1), got {v}")


def read_prior_map(path: str | os.PathLike, ds: Dataset) -> tuple[dict[tuple[str, int], tuple[float, float, float | None]], dict[str, Any]]:
    """(image, mask_id) -> (q25, q75, confidence) from a priors file, validated against the dataset's masks."""
    from presist.persistence.priors_file import read_priors

    # Every mask of the dataset is "known": a file written with --role all is fine here,
    # its query lines are simply not used by the map.
    records = read_priors(path, known=set(ds.mask_keys(None)))
    table = {(r.image, int(r.mask_id)): (float(r.q25), float(r.q75), r.confidence) for r in records}
    info = {
        "path": str(Path(path).resolve()),
        "lines": len(records),
        "sources": dict(Counter(r.source for r in records)),
    }
    return table, info


def first_observation_times(point_idx: np.ndarray, obs_time: np.ndarray, n: int) -> np.ndarray:
    t0 = np.full(n, np.inf)
    np.minimum.at(t0, point_idx, obs_time)
    return t0


def init_filter_bank(
    k: np.ndarray, lam: np.ndarray, point_idx: np.ndarray, obs_time: np.ndarray, p_miss: float, p_false: float
) -> FilterBank:
    """Bank with t0 = first observation; one detection per distinct (point, time), in time order."""
    from presist.persistence.filter import FilterBank

    n = len(k)
    t0 = first_observation_times(point_idx, obs_time, n)
    # Points that lost every observation (cannot happen for a COLMAP track) start now.
    t0[~np.isfinite(t0)] = 0.0
    bank = FilterBank(k, lam, t0)
    if len(point_idx):
        pairs = np.unique(np.stack([obs_time, point_idx.astype(np.float64)], axis=1), axis=0)
        # np.unique sorts rows by time first: every filter sees its times in order.
        bank.update(pairs[:, 1].astype(np.int64), True, pairs[:, 0], p_miss, p_false)
    return bank
