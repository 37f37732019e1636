"""ExMaps' visibility score: the anchor presist is measured against.

ExMaps (A. Rotsidis et al., "ExMaps: Long-Term Localization in Dynamic Scenes using Exponential
Decay", WACV 2021; code: github.com/alexs7/ExMaps-Long-Term-Localization-in-Dynamic-Scenes-using-
Exponential-Decay-Code) scores every map point by how
recently and how often it was seen: each observation adds ``N0 * 0.5 ** (dt / t_half)``, ``dt``
its age, ``N0 = 1``, and the score orders PROSAC's samples (best first) instead of removing
points. The paper's per-session decay (``get_visibility_matrix.py``) counts ``dt`` in sessions
with ``t_half = 1`` session; on a dataset's clock (seconds) we take one session = one day, so
``t_half_days = 1.0`` is the default (``scripts/bench_exmaps.py`` sweeps it).

Here, at query time ``t``::

    score_p(t) = sum over observations o of p with t_o < t of 0.5 ** ((t - t_o) / t_half)

over the map's own observations (its images' track elements, timed by the dataset's
``images.jsonl``) plus, with ``presist localize --update``, what earlier queries added
(ExMaps' "live model": a localized query registered into the model observes its inliers;
:mod:`reloc.exmaps_update`, built on the query path, adds them). Only an update older than the
query counts, so a query redone after a kill sees exactly what it saw the first time. The score
uses what the map knows (observation times), never ground truth. With a single mapping
session, the decay is one factor for every point at a given query time: the order is then the
observation count (ExMaps' plain visibility score), and ``t_half`` matters only with updates.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from presist.persistence.config import DictConfig

if TYPE_CHECKING:
    from presist.mapping.dataset import Dataset
    from presist.mapping.persistent_map import PersistentMap

DAY = 86400.0


class ExMapsError(ValueError):
    pass


@dataclass
class ExMapsConfig(DictConfig):
    _error: ClassVar[type[Exception]] = ExMapsError
    _what: ClassVar[str] = "ExMaps option"

    # ExMaps' half-life: one session (the paper's t_1/2 = 1); one session = one day on our clock.
    t_half_days: float = 1.0

    def __post_init__(self) -> None:
        if not self.t_half_days > 0:
            raise ExMapsError(f"t_half_days: the half-life must be > 0 days, got {self.t_half_days}")


class ExMapsObservations:
    """The observations ExMaps' score sums over: the map's (set once, from its tracks and the
    dataset's image times) and the live-model updates (added after each localized query)."""

    def __init__(self, n_points: int):
        self.n_points = int(n_points)
        self.map_rows: np.ndarray | None = None  # (M,) map row per track element
        self.map_times: np.ndarray | None = None  # (M,) time of its image
        self._upd_rows: list[np.ndarray] = []
        self._upd_times: list[np.ndarray] = []
        self._seen: set[str] = set()  # images whose update is in (an update counts once)

    @property
    def has_map(self) -> bool:
        return self.map_rows is not None

    def set_map(self, rows: np.ndarray, times: np.ndarray) -> None:
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        times = np.asarray(times, dtype=np.float64).reshape(-1)
        if len(rows) != len(times):
            raise ExMapsError(f"{len(rows)} observation rows but {len(times)} times")
        if rows.size and (rows.min() < 0 or rows.max() >= self.n_points):
            raise ExMapsError(f"observation rows outside the map's {self.n_points} points")
        self.map_rows, self.map_times = rows, times

    def ensure_map(self, pmap: PersistentMap, dataset: Dataset) -> None:
        """The map's own observations (once): every track element of every point, at the time of
        its image in ``dataset`` (the store the map was built from)."""
        if self.has_map:
            return
        from presist.mapping.visibility import map_views

        views = map_views(pmap.reconstruction, pmap.point_ids)
        times = {im.name: float(im.time) for im in dataset.images}
        missing = [name for name in views.image_names if name not in times]
        if missing:
            raise ExMapsError(
                f"ExMaps' score needs the time of every map image: {len(missing)} of the map's images are not in "
                f"{dataset.root / 'images.jsonl'} (e.g. {missing[:3]}); localize with the dataset the map was built from"
            )
        img_t = np.array([times[name] for name in views.image_names], dtype=np.float64)
        self.set_map(views.point_idx, img_t[views.image_idx] if len(img_t) else np.zeros(0))

    def add(self, rows: np.ndarray, t: float, image: str | None = None) -> bool:
        """Observations of map ``rows`` at time ``t`` (a localized query's inliers); an image already
        added is not added again (returns False)."""
        if image is not None:
            if image in self._seen:
                return False
            self._seen.add(image)
        rows = np.unique(np.asarray(rows, dtype=np.int64).reshape(-1))
        if rows.size and (rows.min() < 0 or rows.max() >= self.n_points):
            raise ExMapsError(f"update rows outside the map's {self.n_points} points")
        self._upd_rows.append(rows)
        self._upd_times.append(np.full(rows.size, float(t)))
        return True

    @property
    def n_updates(self) -> int:
        return len(self._upd_rows)

    def score(self, t: float, rows: np.ndarray | None = None, t_half_s: float = DAY) -> np.ndarray:
        """ExMaps' score of map ``rows`` (None: every point) at time ``t``: map observations and the
        updates older than ``t``, each ``0.5 ** ((t - t_o) / t_half)``."""
        if not self.has_map:
            raise ExMapsError("ExMaps' score needs the map's observations first (ensure_map(pmap, dataset))")
        assert self.map_rows is not None and self.map_times is not None
        r, tt = [self.map_rows], [self.map_times]
        if self._upd_rows:
            ur, ut = np.concatenate(self._upd_rows), np.concatenate(self._upd_times)
            older = ut < t
            r.append(ur[older])
            tt.append(ut[older])
        rr, times = np.concatenate(r), np.concatenate(tt)
        # An observation after t (a map image later than the query) counts as fresh, never as > 1.
        w = np.power(0.5, np.maximum(t - times, 0.0) / float(t_half_s))
        s = np.bincount(rr, weights=w, minlength=self.n_points)
        return s if rows is None else s[np.asarray(rows, dtype=np.int64)]


def exmaps_observations(pmap: PersistentMap) -> ExMapsObservations:
    """The map's ExMaps observations, one object per loaded map (the localizer reads it, the
    live-model update of ``reloc.exmaps_update`` adds to it)."""
    cached = getattr(pmap, "_exmaps_cache", None)
    if cached is None or cached.n_points != len(pmap.point_ids):
        cached = ExMapsObservations(len(pmap.point_ids))
        object.__setattr__(pmap, "_exmaps_cache", cached)
    return cached


__all__ = ["ExMapsConfig", "ExMapsError", "ExMapsObservations", "exmaps_observations"]
