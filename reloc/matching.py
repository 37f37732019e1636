"""2D-3D matching: query SIFT descriptors against the map's per-point descriptors.

Nearest neighbour + Lowe's ratio test. Exact search is one matrix product per block of queries
(``|q|^2 + |m|^2 - 2 q.m``), blocked so the distance matrix stays under ~64 MB; above
``flann_above`` map points an approximate FLANN kd-tree forest (built once per map and reused for
every query) is used instead. FLANN is not exact: it sometimes misses the true second neighbour,
which lets more ambiguous matches through the ratio test, and its kd-trees are randomized, so
results are not bit-reproducible. Exact search is the default for maps up to 50k points.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from persistence.config import DictConfig

METHODS = ("auto", "brute", "flann")


class MatchConfigError(ValueError):
    pass


@dataclass
class MatchConfig(DictConfig):
    _error = MatchConfigError
    _what = "matching option"

    ratio: float = 0.8  # accept when d1 < ratio * d2 (distances, not squared)
    method: str = "auto"  # auto | brute | flann
    flann_above: int = 50000  # auto: FLANN (approximate, not bit-reproducible) above this many points
    flann_trees: int = 4
    flann_checks: int = 256
    block_entries: int = 16_000_000  # max query x map entries per distance block
    unique_map_points: bool = False  # keep only the closest query feature per map point

    def __post_init__(self) -> None:
        if not 0.0 < self.ratio <= 1.0:
            raise MatchConfigError(f"ratio: must be in (0, 1], got {self.ratio}")
        if self.method not in METHODS:
            raise MatchConfigError(f"method: expected one of {METHODS}, got {self.method!r}")


@dataclass
class Matches:
    query_idx: np.ndarray  # (K,) int64 rows of the query keypoints
    map_idx: np.ndarray  # (K,) int64 rows of the map points (indices into the descriptor array given)
    distance: np.ndarray  # (K,) float32 L2 distance to the nearest neighbour

    def __len__(self) -> int:
        return len(self.query_idx)

    def subset(self, keep: np.ndarray) -> "Matches":
        return Matches(self.query_idx[keep], self.map_idx[keep], self.distance[keep])


def _as_f32(d: np.ndarray, what: str) -> np.ndarray:
    d = np.asarray(d)
    if d.ndim != 2:
        raise ValueError(f"{what}: expected a 2-D (N, D) descriptor array, got shape {d.shape}")
    return np.ascontiguousarray(d, dtype=np.float32)


def two_nearest_brute(
    query: np.ndarray, ref: np.ndarray, ref_sqnorm: np.ndarray | None = None, block_entries: int = 16_000_000
) -> tuple[np.ndarray, np.ndarray]:
    """Exact 2 nearest neighbours: indices (M, 2) and squared distances (M, 2); inf when ref has 1 row."""
    M, N = len(query), len(ref)
    idx = np.zeros((M, 2), dtype=np.int64)
    d2 = np.full((M, 2), np.inf, dtype=np.float32)
    if M == 0 or N == 0:
        return idx, d2
    rn = (ref * ref).sum(1) if ref_sqnorm is None else ref_sqnorm
    step = max(1, block_entries // N)
    for a in range(0, M, step):
        q = query[a : a + step]
        D = q @ ref.T
        D *= -2.0
        D += rn[None, :]  # |q|^2 is added after the selection
        qn = (q * q).sum(1)
        rows = np.arange(len(q))
        # Two argmin passes are ~50x faster than argpartition on wide rows.
        i1 = D.argmin(axis=1)
        idx[a : a + step, 0] = i1
        d2[a : a + step, 0] = D[rows, i1] + qn
        if N >= 2:
            D[rows, i1] = np.inf
            i2 = D.argmin(axis=1)
            idx[a : a + step, 1] = i2
            d2[a : a + step, 1] = D[rows, i2] + qn
    np.maximum(d2, 0.0, out=d2)
    return idx, d2


class DescriptorMatcher:
    """Matches query descriptors against one fixed set of map descriptors (index built once)."""

    def __init__(self, map_descriptors: np.ndarray, conf: MatchConfig | dict[str, Any] | None = None):
        self.conf = MatchConfig.from_dict(conf)
        self.ref = _as_f32(map_descriptors, "map descriptors")
        self.ref_sqnorm = (self.ref * self.ref).sum(1)
        method = self.conf.method
        if method == "auto":
            method = "flann" if len(self.ref) > self.conf.flann_above else "brute"
        self.method = method
        self._flann = None
        if method == "flann" and len(self.ref) >= 2:
            import cv2

            # FLANN_INDEX_KDTREE = 1
            self._flann = cv2.flann_Index(self.ref, {"algorithm": 1, "trees": self.conf.flann_trees})

    def __len__(self) -> int:
        return len(self.ref)

    def knn2(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q = _as_f32(query, "query descriptors")
        if q.shape[1] != self.ref.shape[1]:
            raise ValueError(
                f"query descriptors have {q.shape[1]} dimensions, the map's have {self.ref.shape[1]}"
            )
        if self._flann is not None and len(q):
            idx, d2 = self._flann.knnSearch(q, 2, params={"checks": self.conf.flann_checks})
            return idx.astype(np.int64), d2.astype(np.float32)
        return two_nearest_brute(q, self.ref, self.ref_sqnorm, self.conf.block_entries)

    def match(self, query: np.ndarray) -> Matches:
        idx, d2 = self.knn2(query)
        r2 = np.float32(self.conf.ratio**2)
        keep = d2[:, 0] < r2 * d2[:, 1]
        qi = np.flatnonzero(keep)
        mi = idx[keep, 0]
        dist = np.sqrt(d2[keep, 0])
        if self.conf.unique_map_points and len(qi):
            order = np.lexsort((dist, mi))
            first = np.ones(len(order), dtype=bool)
            first[1:] = mi[order][1:] != mi[order][:-1]
            sel = np.sort(order[first])
            qi, mi, dist = qi[sel], mi[sel], dist[sel]
        return Matches(qi.astype(np.int64), mi.astype(np.int64), dist.astype(np.float32))


def match_descriptors(
    query: np.ndarray, map_descriptors: np.ndarray, conf: MatchConfig | dict[str, Any] | None = None
) -> Matches:
    """One-shot NN + ratio test (builds the index each call; use DescriptorMatcher for many queries)."""
    return DescriptorMatcher(map_descriptors, conf).match(query)
