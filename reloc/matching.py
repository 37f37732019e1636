"""2D-3D matching: query SIFT descriptors against the map's per-point descriptors.

Nearest neighbour + Lowe's ratio test. Exact search is one matrix product per block of queries
against an augmented map matrix ``[-2 m | |m|^2]`` (so ``|m|^2 - 2 q.m`` comes out of the product,
no extra pass over the distance block; ``|q|^2`` is added after the selection), blocked so the
distance block stays under ~16 MB. It runs on numpy (BLAS threads) or on torch (CPU threads, CUDA
when present): same arithmetic, same selection, same ratio test. Above ``flann_above`` searched
points an approximate FLANN kd-tree forest is used instead. FLANN is not exact: it sometimes misses
the true second neighbour, which lets more ambiguous matches through the ratio test, and its
kd-trees are randomized, so results are not bit-reproducible. ``method: hnsw`` (the default) is
an approximate search that keeps the exact search's accuracy at a fraction of its cost: a faiss
HNSW graph (Malkov & Yashunin 2018) over the map's rows, built on one thread (the same graph every
build, so results are reproducible) when the map is written and opened with it
(``mapping.descriptor_index``; the localizer hands it over), searched for the two nearest rows with
``hnsw_ef_search`` candidates; the ratio test on them is the exact matcher's. Masks (pruned rows)
are a faiss ID bitmap: masked rows are walked through but never returned, so the two neighbours
are the nearest unmasked rows the walk finds, with no gather and no rebuild per kept set.

:class:`MapMatcher` is the localizer's matching step: it chooses the map rows a query is matched
against (all of them, or the points seen by the ``k`` map images most similar to the query, see
:mod:`reloc.retrieval`) and prunes either the matches (ratio test against the whole candidate set,
then drop matched points with low survival) or the candidates before matching (ratio test among the
surviving points only). Pruning before matching over the whole map keeps one cached sub-matrix of
the kept rows and masks (distance +inf) the rows that dropped out since it was gathered, so nothing
is rebuilt per query; the mask is exact, so results equal a fresh search over the kept rows
(a FLANN index skips the masked rows among its ``FLANN_MASK_KNN`` nearest: approximate, like FLANN).
With HNSW the whole-map graph is searched under the kept mask (no sub-index); candidate sets
from retrieval (a few thousand rows, new every query) are searched exactly.

``backend: auto`` (the default) runs every search exactly on torch CUDA when torch sees a GPU
(:func:`resolve_search`), and numpy with ``method`` elsewhere.
"""
from __future__ import annotations

import functools
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from presist.mapping.descriptor_index import STORAGES, IndexConfig, build_hnsw, faiss_module
from presist.persistence.config import DictConfig

from .retrieval import RetrievalConfig

if TYPE_CHECKING:
    from .pruning import PruneConfig, SurvivalModel
    from .retrieval import BowIndex

METHODS = ("auto", "brute", "flann", "hnsw")
FLANN_MASK_KNN = 8  # neighbours a masked FLANN search takes before dropping the masked ones
BACKENDS = ("auto", "numpy", "torch")
DEVICES = ("auto", "cpu", "cuda")


class MatchConfigError(ValueError):
    pass


@dataclass
class MatchConfig(DictConfig):
    _error = MatchConfigError
    _what = "matching option"

    ratio: float = 0.8  # accept when d1 < ratio * d2 (distances, not squared)
    method: str = "hnsw"  # hnsw | brute | flann | auto (brute up to flann_above points, else flann)
    flann_above: int = 50000  # auto: FLANN (approximate, not bit-reproducible) above this many searched points
    flann_trees: int = 4
    flann_checks: int = 256
    # HNSW graph degree (faiss M) and build quality: the map's saved graph is built with the defaults
    # (mapping.descriptor_index.IndexConfig); other values build this run's own graph at load time
    hnsw_m: int = IndexConfig.m
    hnsw_ef_construction: int = IndexConfig.ef_construction
    hnsw_storage: str = IndexConfig.storage  # fp16 | flat (float32): how the graph stores the map's rows
    hnsw_ef_search: int = 12  # candidates kept while searching (recall vs time); at least 2 are used
    # OpenMP threads of one HNSW search (faiss spreads a query's features over them); 0: faiss's
    # own setting (every core). 1 where the cores are busy with other work: a two-thread search
    # there waits on its slower thread (docs/speed.md, "Threads"). The matches do not depend on it.
    hnsw_threads: int = 0
    block_entries: int = 4_000_000  # max query x map entries per distance block (16 MB of float32)
    unique_map_points: bool = False  # keep only the closest query feature per map point
    # auto: torch on CUDA when torch sees a GPU -- every search is then exact there (one matrix product
    # over the map costs less on a GPU than the CPU graph walk), in place of hnsw / brute -- else
    # numpy with ``method``; numpy | torch: exact search (brute, retrieval candidates) on that backend
    backend: str = "auto"
    device: str = "auto"  # torch device: auto (cuda when present, else cpu) | cpu | cuda
    recache_fraction: float = 0.1  # prune before matching: re-gather the cached kept rows when more than
    # this fraction of them is masked (pruned since they were gathered) or a pruned row came back
    retrieval: RetrievalConfig = field(default_factory=RetrievalConfig)

    def __post_init__(self) -> None:
        if not 0.0 < self.ratio <= 1.0:
            raise MatchConfigError(f"ratio: must be in (0, 1], got {self.ratio}")
        if self.method not in METHODS:
            raise MatchConfigError(f"method: expected one of {METHODS}, got {self.method!r}")
        if self.backend not in BACKENDS:
            raise MatchConfigError(f"backend: expected one of {BACKENDS}, got {self.backend!r}")
        if self.device not in DEVICES:
            raise MatchConfigError(f"device: expected one of {DEVICES}, got {self.device!r}")
        for name in ("hnsw_m", "hnsw_ef_construction", "hnsw_ef_search"):
            if getattr(self, name) < 2:
                raise MatchConfigError(f"{name}: must be >= 2, got {getattr(self, name)}")
        if self.hnsw_storage not in STORAGES:
            raise MatchConfigError(f"hnsw_storage: expected one of {STORAGES}, got {self.hnsw_storage!r}")
        if self.hnsw_threads < 0:
            raise MatchConfigError(f"hnsw_threads: a number of threads >= 1, or 0 for faiss's own, got {self.hnsw_threads}")
        if self.block_entries < 1:
            raise MatchConfigError(f"block_entries: must be >= 1, got {self.block_entries}")
        if not 0.0 <= self.recache_fraction <= 1.0:
            raise MatchConfigError(f"recache_fraction: must be in [0, 1], got {self.recache_fraction}")
        self.retrieval = RetrievalConfig.from_dict(self.retrieval)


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


@functools.lru_cache(maxsize=1)
def cuda_available() -> bool:
    """Whether torch sees a CUDA (or ROCm) GPU. Without an NVIDIA / AMD device node torch is not
    imported to ask (its import costs seconds on a loaded CPU machine); with one, or with torch
    already imported, ``torch.cuda.is_available()`` answers."""
    import glob
    import sys

    if "torch" not in sys.modules and not (glob.glob("/dev/nvidia[0-9]*") or os.path.exists("/dev/kfd")):
        return False
    try:
        import torch
    except ImportError:
        return False
    return bool(torch.cuda.is_available())


def resolve_search(conf: MatchConfig) -> tuple[str, str, str]:
    """(method, backend, device) that ``conf`` runs: ``backend: auto`` is torch on CUDA when a GPU is
    there (method hnsw / brute / auto then exact on it; flann stays flann), else numpy."""
    method, backend, device = conf.method, conf.backend, conf.device
    if backend == "auto":
        if device == "cuda" or (device == "auto" and method != "flann" and cuda_available()):
            torch_device("cuda")  # device 'cuda' without a GPU: the error that says so
            return ("flann" if method == "flann" else "brute"), "torch", "cuda"
        backend = "numpy"
    if backend == "torch":
        device = torch_device(device)
    else:
        device = "cpu"
    return method, backend, device


def torch_device(name: str = "auto") -> str:
    """``auto``: CUDA when torch sees a GPU, else CPU; ``cuda`` without a GPU is an error."""
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise MatchConfigError("device: 'cuda' asked for, but torch sees no CUDA device (use auto or cpu)")
    return name


class ExactIndex:
    """Exact 2-NN over fixed reference rows: the augmented matrix ``[-2 r | |r|^2]`` built once.

    ``search(q, keep)`` masks rows (``keep`` False: distance +inf) by rewriting the norm column,
    O(N) per call, instead of gathering a new matrix.
    """

    def __init__(self, ref: np.ndarray, backend: str = "numpy", device: str = "auto",
                 block_entries: int = 4_000_000, sqnorm: np.ndarray | None = None):
        ref = _as_f32(ref, "map descriptors")
        self.n, self.dim = ref.shape
        if backend == "auto":
            backend = "torch" if device != "cpu" and cuda_available() else "numpy"
        self.backend = backend
        self.block_entries = int(block_entries)
        self.sqnorm = (ref * ref).sum(1) if sqnorm is None else np.asarray(sqnorm, np.float32)
        aug = np.empty((self.n, self.dim + 1), np.float32)
        np.multiply(ref, -2.0, out=aug[:, : self.dim])
        aug[:, self.dim] = self.sqnorm
        self._masked = False
        if backend == "torch":
            import torch

            self.device = torch_device(device)
            self._t = torch.from_numpy(aug).to(self.device)
            self._tnorm = torch.from_numpy(self.sqnorm).to(self.device)
            self.aug = None
        else:
            self.device = "cpu"
            self.aug = aug

    def __len__(self) -> int:
        return self.n

    def _set_mask(self, keep: np.ndarray | None) -> None:
        if keep is None:
            if not self._masked:
                return
            col = self.sqnorm
        else:
            col = np.where(keep, self.sqnorm, np.float32(np.inf)).astype(np.float32)
        if self.backend == "torch":
            import torch

            self._t[:, self.dim] = torch.from_numpy(col).to(self.device)
        else:
            self.aug[:, self.dim] = col
        self._masked = keep is not None

    def search(self, query: np.ndarray, keep: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Indices (M, 2) and squared distances (M, 2) of the two nearest unmasked rows (inf when
        fewer than two are left)."""
        q = _as_f32(query, "query descriptors")
        if q.shape[1] != self.dim:
            raise ValueError(f"query descriptors have {q.shape[1]} dimensions, the map's have {self.dim}")
        M = len(q)
        self._set_mask(keep)
        if M == 0 or self.n == 0:
            return np.zeros((M, 2), np.int64), np.full((M, 2), np.inf, np.float32)
        if self.backend == "torch":
            return self._search_torch(q)
        qa = np.empty((M, self.dim + 1), np.float32)
        qa[:, : self.dim] = q
        qa[:, self.dim] = 1.0
        qn = (q * q).sum(1)
        idx = np.zeros((M, 2), np.int64)
        d2 = np.full((M, 2), np.inf, np.float32)
        step = max(1, self.block_entries // self.n)
        for a in range(0, M, step):
            D = qa[a : a + step] @ self.aug.T  # |r|^2 - 2 q.r
            rows = np.arange(len(D))
            # Two argmin passes are ~50x faster than argpartition on wide rows.
            i1 = D.argmin(axis=1)
            idx[a : a + step, 0] = i1
            d2[a : a + step, 0] = D[rows, i1]
            if self.n >= 2:
                D[rows, i1] = np.inf
                i2 = D.argmin(axis=1)
                idx[a : a + step, 1] = i2
                d2[a : a + step, 1] = D[rows, i2]
        d2 += qn[:, None]
        np.maximum(d2, 0.0, out=d2)
        return idx, d2

    def _search_torch(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import torch

        M = len(q)
        qt = torch.from_numpy(q).to(self.device)
        qa = torch.cat([qt, torch.ones((M, 1), dtype=qt.dtype, device=self.device)], 1)
        qn = (qt * qt).sum(1)
        idx = torch.zeros((M, 2), dtype=torch.int64, device=self.device)
        d2 = torch.full((M, 2), float("inf"), dtype=torch.float32, device=self.device)
        step = max(1, self.block_entries // self.n)
        with torch.no_grad():
            for a in range(0, M, step):
                D = qa[a : a + step] @ self._t.T
                rows = torch.arange(len(D), device=self.device)
                # Same selection as numpy: first minimum, then the minimum of the rest.
                v1, i1 = D.min(dim=1)
                idx[a : a + step, 0] = i1
                d2[a : a + step, 0] = v1
                if self.n >= 2:
                    D[rows, i1] = float("inf")
                    v2, i2 = D.min(dim=1)
                    idx[a : a + step, 1] = i2
                    d2[a : a + step, 1] = v2
            d2 += qn[:, None]
            d2.clamp_(min=0.0)
        return idx.cpu().numpy(), d2.cpu().numpy()

    def take(self, rows: np.ndarray) -> "ExactIndex":
        """A new index over ``rows`` of this one (a gather, no recomputation of norms)."""
        sub = ExactIndex.__new__(ExactIndex)
        sub.n, sub.dim, sub.backend, sub.block_entries = len(rows), self.dim, self.backend, self.block_entries
        sub.sqnorm = self.sqnorm[rows]
        sub._masked = False
        sub.device = self.device
        if self.backend == "torch":
            import torch

            r = torch.from_numpy(np.asarray(rows, np.int64)).to(self.device)
            sub._t = self._t.index_select(0, r)
            sub._t[:, self.dim] = torch.from_numpy(sub.sqnorm).to(self.device)
            sub._tnorm = self._tnorm.index_select(0, r)
            sub.aug = None
        else:
            sub.aug = self.aug[rows]
            sub.aug[:, self.dim] = sub.sqnorm  # this index may have had a mask on
        return sub


def _faiss() -> Any:
    try:
        return faiss_module()
    except ValueError as e:  # pragma: no cover - faiss-cpu is a dependency
        raise MatchConfigError(f"method: 'hnsw': {e}") from e


class HnswIndex:
    """Approximate 2-NN over fixed rows: a faiss HNSW graph (``IndexHNSWSQ`` fp16 by default, L2) built once.

    faiss inserts points in parallel (OpenMP, per-node locks), which makes the graph depend on
    thread timing; the build runs on one thread so that every build, and so every search, gives
    the same neighbours. ``search(q, keep)`` masks rows with an ID bitmap (no rebuild): the walk
    goes through masked rows but returns only kept ones.
    """

    def __init__(self, ref: np.ndarray | None, m: int = IndexConfig.m, ef_construction: int = IndexConfig.ef_construction,
                 ef_search: int = 12, index: Any = None, storage: str = IndexConfig.storage, threads: int = 0):
        """``index``: an already built graph over ``ref``'s rows (``mapping.descriptor_index``: the
        map's saved one); else one is built here (the same build). ``threads``: OpenMP threads of a
        search (0: faiss's process-wide setting), set for the search and restored after it."""
        self.built = index is None  # True: built here, in this process (no saved graph handed over)
        if index is None:
            if ref is None:
                raise ValueError("HnswIndex: give the rows (ref) or a built faiss index")
            index = build_hnsw(_as_f32(ref, "map descriptors"),
                               IndexConfig(m=int(m), ef_construction=int(ef_construction), storage=storage))
        self.index = index
        self.n, self.dim = int(index.ntotal), int(index.d)
        self.ef_search = max(int(ef_search), 2)
        self.threads = int(threads)
        self._params = self._search_params()  # the unmasked search's, made once

    def __len__(self) -> int:
        return self.n

    def _search_params(self) -> Any:
        params = _faiss().SearchParametersHNSW()
        params.efSearch = self.ef_search
        return params

    def search(self, query: np.ndarray, keep: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Indices (M, 2) and squared distances (M, 2) of the two nearest kept rows found (index 0,
        distance inf where the walk found fewer than two)."""
        faiss = _faiss()
        q = _as_f32(query, "query descriptors")
        if q.shape[1] != self.dim:
            raise ValueError(f"query descriptors have {q.shape[1]} dimensions, the map's have {self.dim}")
        if len(q) == 0 or self.n == 0:
            return np.zeros((len(q), 2), np.int64), np.full((len(q), 2), np.inf, np.float32)
        params = self._params
        if keep is not None:
            keep = np.asarray(keep, bool)
            if keep.shape != (self.n,):
                raise ValueError(f"keep mask: expected shape ({self.n},), got {keep.shape}")
            bits = np.packbits(keep, bitorder="little")  # faiss's IDSelectorBitmap bit order
            sel = faiss.IDSelectorBitmap(self.n, faiss.swig_ptr(bits))
            params = self._search_params()
            params.sel = sel  # `bits` and `sel` stay referenced until the search returns
        if self.threads > 0:
            before = faiss.omp_get_max_threads()
            faiss.omp_set_num_threads(self.threads)
            try:
                d2, idx = self.index.search(q, 2, params=params)
            finally:
                faiss.omp_set_num_threads(before)
        else:
            d2, idx = self.index.search(q, 2, params=params)
        missing = idx < 0
        idx = np.where(missing, 0, idx).astype(np.int64)
        d2 = np.where(missing, np.inf, np.maximum(d2, 0.0)).astype(np.float32)
        return idx, d2


def two_nearest_brute(
    query: np.ndarray, ref: np.ndarray, ref_sqnorm: np.ndarray | None = None, block_entries: int = 4_000_000
) -> tuple[np.ndarray, np.ndarray]:
    """Exact 2 nearest neighbours: indices (M, 2) and squared distances (M, 2); inf when ref has 1 row."""
    return ExactIndex(ref, "numpy", block_entries=block_entries, sqnorm=ref_sqnorm).search(query)


def ratio_matches(idx: np.ndarray, d2: np.ndarray, ratio: float, unique_map_points: bool = False) -> Matches:
    """Lowe's ratio test on 2-NN results (d1 < ratio * d2 on distances, compared squared)."""
    r2 = np.float32(ratio**2)
    keep = d2[:, 0] < r2 * d2[:, 1]
    qi = np.flatnonzero(keep)
    mi = idx[keep, 0]
    dist = np.sqrt(d2[keep, 0])
    if unique_map_points and len(qi):
        order = np.lexsort((dist, mi))
        first = np.ones(len(order), dtype=bool)
        first[1:] = mi[order][1:] != mi[order][:-1]
        sel = np.sort(order[first])
        qi, mi, dist = qi[sel], mi[sel], dist[sel]
    return Matches(qi.astype(np.int64), mi.astype(np.int64), dist.astype(np.float32))


class DescriptorMatcher:
    """Matches query descriptors against one fixed set of map descriptors (index built once)."""

    def __init__(self, map_descriptors: np.ndarray, conf: MatchConfig | dict[str, Any] | None = None,
                 hnsw_index: Any = None):
        """``hnsw_index``: the map's built faiss graph over these rows (``PersistentMap.descriptor_index``),
        used when the search is HNSW; without it the graph is built here."""
        self.conf = MatchConfig.from_dict(conf)
        self.ref = _as_f32(map_descriptors, "map descriptors")
        method, backend, device = resolve_search(self.conf)
        if method == "auto":
            method = "flann" if len(self.ref) > self.conf.flann_above else "brute"
        self.method = method
        self.backend, self.device = backend, device
        self._flann = None
        self._exact: ExactIndex | None = None
        self._hnsw: HnswIndex | None = None
        if method == "hnsw":
            c = self.conf
            if hnsw_index is not None and (hnsw_index.ntotal, hnsw_index.d) != self.ref.shape:
                raise ValueError(f"hnsw_index: {hnsw_index.ntotal} x {hnsw_index.d} rows, the descriptors "
                                 f"{self.ref.shape[0]} x {self.ref.shape[1]}")
            self._hnsw = HnswIndex(self.ref, c.hnsw_m, c.hnsw_ef_construction, c.hnsw_ef_search, index=hnsw_index,
                                   storage=c.hnsw_storage, threads=c.hnsw_threads)
        elif method == "flann" and len(self.ref) >= 2:
            import cv2

            # FLANN_INDEX_KDTREE = 1
            self._flann = cv2.flann_Index(self.ref, {"algorithm": 1, "trees": self.conf.flann_trees})
        else:
            self._exact = ExactIndex(self.ref, backend, device, self.conf.block_entries)

    @property
    def search_name(self) -> str:
        """What searched: ``hnsw``, ``flann``, ``exact numpy``, ``exact torch cpu`` / ``cuda``."""
        if self.method in ("hnsw", "flann"):
            return self.method
        return f"exact {self.backend}" + (f" {self.device}" if self.backend == "torch" else "")

    def __len__(self) -> int:
        return len(self.ref)

    def knn2(self, query: np.ndarray, keep: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """2-NN of each query row; ``keep`` masks map rows out (exact for brute force)."""
        q = _as_f32(query, "query descriptors")
        if q.shape[1] != self.ref.shape[1]:
            raise ValueError(
                f"query descriptors have {q.shape[1]} dimensions, the map's have {self.ref.shape[1]}"
            )
        if self._hnsw is not None:
            return self._hnsw.search(q, keep)
        if self._flann is not None:
            if not len(q):
                return np.zeros((0, 2), np.int64), np.zeros((0, 2), np.float32)
            if keep is None:
                idx, d2 = self._flann.knnSearch(q, 2, params={"checks": self.conf.flann_checks})
                return idx.astype(np.int64), d2.astype(np.float32)
            # A kd-forest cannot mask rows: take FLANN_MASK_KNN neighbours and keep the first two
            # unmasked ones (inf where fewer are left; approximate, like FLANN itself).
            kk = min(FLANN_MASK_KNN, len(self.ref))
            idx, d2 = self._flann.knnSearch(q, kk, params={"checks": self.conf.flann_checks})
            idx = idx.astype(np.int64)
            d2 = np.where(keep[idx.clip(0, len(keep) - 1)] & (idx >= 0), d2, np.inf).astype(np.float32)
            order = np.argsort(d2, axis=1, kind="stable")[:, :2]
            out_i = np.take_along_axis(idx, order, 1)
            out_d = np.take_along_axis(d2, order, 1)
            if out_i.shape[1] < 2:
                out_i = np.c_[out_i, np.zeros((len(q), 1), np.int64)]
                out_d = np.c_[out_d, np.full((len(q), 1), np.inf, np.float32)]
            return out_i, out_d
        assert self._exact is not None
        return self._exact.search(q, keep)

    def match(self, query: np.ndarray, keep: np.ndarray | None = None) -> Matches:
        idx, d2 = self.knn2(query, keep)
        return ratio_matches(idx, d2, self.conf.ratio, self.conf.unique_map_points)


def match_descriptors(
    query: np.ndarray, map_descriptors: np.ndarray, conf: MatchConfig | dict[str, Any] | None = None
) -> Matches:
    """One-shot NN + ratio test (builds the index each call; use DescriptorMatcher for many queries)."""
    return DescriptorMatcher(map_descriptors, conf).match(query)


# ----------------------------------------------------------------------------- the matching step


@dataclass
class MatchStep:
    """One query's correspondences after matching and pruning, with what it cost."""

    query_idx: np.ndarray  # (K,) rows of the query keypoints
    map_idx: np.ndarray  # (K,) rows of the map
    n_matches: int  # ratio-test matches (before pruning the matches; = n_kept when pruned before)
    time_match_s: float  # retrieval + search + ratio test
    time_prune_s: float
    info: dict[str, Any] = field(default_factory=dict)  # candidates, retrieval, fallback, cache
    # (query_idx, map_idx) of every ratio-test match before pruning the matches (with pruning
    # before matching: the matches among the survivors); None: the kept ones (query_idx, map_idx)
    matched: tuple[np.ndarray, np.ndarray] | None = None

    def __post_init__(self) -> None:
        if self.matched is None:
            self.matched = (self.query_idx, self.map_idx)

    @property
    def n_kept(self) -> int:
        return int(len(self.query_idx))


class MapMatcher:
    """Chooses the map rows a query is matched against, matches, and prunes (before or after).

    ``visibility`` returns, per map image, the rows of the points it observes (for retrieval);
    it is called once, when retrieval is first needed.
    """

    def __init__(self, desc: np.ndarray, conf: MatchConfig | dict[str, Any] | None = None,
                 visibility: Callable[[], list[np.ndarray]] | None = None,
                 hnsw_index: Callable[[], Any] | None = None, references: np.ndarray | None = None):
        """``hnsw_index``: returns the map's built graph over ``desc`` and then ``references``
        (``PersistentMap.descriptor_index``, saved with the map), called once, when the whole-map
        search is HNSW; without it, or when it holds other rows, the graph is built here.

        ``references``: descriptors that take part in the whole-map ratio test but are never
        matched (a compacted map's retired points, ``PersistentMap.archive``): a retired point is
        out of the map like a pruned one, and like a pruned one its descriptor still says that
        this appearance is not distinctive in this place. Pruning after matching runs the ratio
        test over every map point, pruned or not; without the retired ones a compaction would
        let through the ambiguous matches they used to stop (on the long store the inlier ratio of
        the day-0 map pruned after matching is 0.80, before matching 0.69). A match whose nearest
        neighbour is a reference is dropped, as a pruned match is; pruning before matching (the
        ratio test among the survivors) leaves them out, as it leaves out every pruned point; the
        retrieval candidates are rows of map images, which hold no retired point."""
        self.conf = MatchConfig.from_dict(conf)
        self.desc = _as_f32(desc, "map descriptors")
        refs = None if references is None or len(references) == 0 else _as_f32(references, "reference descriptors")
        if refs is not None and refs.shape[1] != self.desc.shape[1]:
            raise ValueError(f"reference descriptors have {refs.shape[1]} dimensions, the map's have {self.desc.shape[1]}")
        self.n_references = 0 if refs is None else len(refs)
        self._search = self.desc if refs is None else np.concatenate([self.desc, refs])
        self._visibility = visibility
        self._hnsw_index = hnsw_index
        self._resolved = resolve_search(self.conf)
        self._full: DescriptorMatcher | None = None
        self._retrieval: BowIndex | None = None
        self._retrieval_ready = False
        # prune before matching over the whole map: (rows gathered, index over them, rows as a mask)
        self._pcache: tuple[np.ndarray, DescriptorMatcher, np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self.desc)

    @property
    def search_method(self) -> str:
        """The whole-map search ``conf`` resolves to here (``hnsw``, ``brute``, ``flann``, ``auto``):
        ``backend: auto`` on a GPU searches exactly (``brute``)."""
        return self._resolved[0]

    @property
    def full(self) -> DescriptorMatcher:
        """The whole-map search: the map's rows, then the references' (:meth:`match_whole` drops
        matches to those)."""
        if self._full is None:
            graph = None
            if self._hnsw_index is not None and self.search_method == "hnsw":
                # The map's saved graph: over its rows, then its archive's (PersistentMap.search_rows),
                # the rows searched here. One over other rows (a caller's graph of the map's rows
                # only, with references given) is not this search's: built here instead.
                graph = self._hnsw_index()
                if graph is not None and (int(graph.ntotal), int(graph.d)) != self._search.shape:
                    graph = None
            self._full = DescriptorMatcher(self._search, self.conf, hnsw_index=graph)
        return self._full

    def _drop_references(self, m: Matches) -> Matches:
        return m if not self.n_references else m.subset(m.map_idx < len(self.desc))

    def match_whole(self, query: np.ndarray) -> Matches:
        """Ratio-test matches of ``query`` over the whole map (and the references), no pruning."""
        return self._drop_references(self.full.match(_as_f32(query, "query descriptors")))

    @property
    def retrieval(self) -> BowIndex | None:
        """The bag-of-words index (None when retrieval is off or the map has no images)."""
        if not self._retrieval_ready:
            self._retrieval_ready = True
            rc = self.conf.retrieval
            if rc.method != "none" and self._visibility is not None:
                from .retrieval import BowIndex

                image_rows = self._visibility()
                if len(image_rows):
                    self._retrieval = BowIndex(self.desc, image_rows, rc)
        return self._retrieval

    def prepare(self, prune_before: bool = False) -> dict[str, float]:
        """Build or open what every query needs, now (at map load, before the first query; before
        forking worker processes). Returns the seconds each part took (``retrieval_s``: the
        bag-of-words index; ``search_s``: the whole-map search index, the saved HNSW graph opened)."""
        out: dict[str, float] = {}
        if self.conf.retrieval.method != "none" and not self._retrieval_ready:
            t0 = time.perf_counter()
            _ = self.retrieval
            out["retrieval_s"] = time.perf_counter() - t0
        if (self.retrieval is None or self.conf.retrieval.min_matches > 0) and self._full is None:
            t0 = time.perf_counter()
            _ = self.full
            out["search_s"] = time.perf_counter() - t0
        return out

    def _sub_matcher(self, rows: np.ndarray) -> DescriptorMatcher:
        conf = self.conf
        # HNSW: a candidate set (retrieval) is new every query and small, so building a graph over
        # it would cost more than the exact search it replaces: those rows are searched exactly.
        if conf.method in ("brute", "hnsw") or (conf.method == "auto" and len(rows) <= conf.flann_above):
            # A gather of the full index's augmented rows (norms not recomputed) when it is exact.
            m = DescriptorMatcher.__new__(DescriptorMatcher)
            m.conf, m.ref, m.method, m._flann, m._hnsw = conf, self._search[rows], "brute", None, None
            full = self._full
            if full is not None and full._exact is not None:
                m._exact = full._exact.take(rows)
            else:
                _, backend, device = resolve_search(conf)
                m._exact = ExactIndex(m.ref, backend, device, conf.block_entries)
            m.backend, m.device = m._exact.backend, m._exact.device
            return m
        return DescriptorMatcher(self._search[rows], conf)

    def _pruned_full(self, keep: np.ndarray, info: dict[str, Any]) -> tuple[np.ndarray | None, DescriptorMatcher, np.ndarray | None]:
        """(rows searched or None for all, matcher, mask over those rows or None) for the kept set."""
        if keep.all():
            info["cache"] = "full"
            return None, self.full, None
        if self.full.method == "hnsw":
            # The whole-map graph under the kept mask: nothing gathered, nothing rebuilt.
            info["cache"] = "mask"
            return None, self.full, keep
        c = self._pcache
        n_keep = int(keep.sum())
        if c is not None:
            rows, matcher, in_rows = c
            if not np.any(keep & ~in_rows) and len(rows) - n_keep <= self.conf.recache_fraction * len(rows):
                sub_keep = keep[rows]
                info["cache"] = "hit"
                return rows, matcher, (None if sub_keep.all() else sub_keep)
        rows = np.flatnonzero(keep)
        matcher = self._sub_matcher(rows)
        self._pcache = (rows, matcher, keep.copy())
        info["cache"] = "gathered"
        return rows, matcher, None

    def _match_rows(self, q: np.ndarray, rows: np.ndarray | None, t: float, bank: SurvivalModel | None,
                    prune_conf: PruneConfig | None, info: dict[str, Any]) -> MatchStep:
        from .pruning import prune

        t_prune = 0.0
        t0 = time.perf_counter()
        before = bool(prune_conf is not None and prune_conf.prunes_before(self.search_method))
        if before:
            pr = prune(bank, t, rows if rows is not None else None, prune_conf)
            t_prune = pr.time_s
            t1 = time.perf_counter()
            if rows is None:
                keep = pr.keep if not self.n_references else np.r_[pr.keep, np.zeros(self.n_references, bool)]
                searched, matcher, mask = self._pruned_full(keep, info)
            else:
                searched = rows[pr.keep]
                matcher, mask = (self._sub_matcher(searched) if len(searched) else None), None
            info["n_searched"] = int(pr.n_kept)
            if matcher is None:
                q_idx, map_idx = np.zeros(0, np.int64), np.zeros(0, np.int64)
            else:
                info["search"] = matcher.search_name
                m = matcher.match(q, mask)
                q_idx = m.query_idx
                map_idx = m.map_idx if searched is None else searched[m.map_idx]
            t_match = (t1 - t0 - pr.time_s) + (time.perf_counter() - t1)
            return MatchStep(q_idx, map_idx, len(q_idx), t_match, t_prune, info)
        if rows is None:
            info["search"] = self.full.search_name
            m = self._drop_references(self.full.match(q))
            q_idx, map_idx = m.query_idx, m.map_idx
            info["n_searched"] = len(self.desc)
            if self.n_references:
                info["n_references"] = self.n_references
        elif len(rows):
            sub = self._sub_matcher(rows)
            info["search"] = sub.search_name
            m = sub.match(q)
            q_idx, map_idx = m.query_idx, rows[m.map_idx]
            info["n_searched"] = int(len(rows))
        else:
            q_idx, map_idx = np.zeros(0, np.int64), np.zeros(0, np.int64)
            info["n_searched"] = 0
        t_match = time.perf_counter() - t0
        n_matches = len(q_idx)
        matched = (q_idx, map_idx)  # every ratio-test match before pruning (reloc.viz draws the pruned ones)
        if prune_conf is not None and prune_conf.enabled:
            pr = prune(bank, t, map_idx, prune_conf)
            t_prune = pr.time_s
            q_idx, map_idx = q_idx[pr.keep], map_idx[pr.keep]
        return MatchStep(q_idx, map_idx, n_matches, t_match, t_prune, info, matched)

    def match(self, query: np.ndarray, t: float = 0.0, bank: SurvivalModel | None = None,
              prune_conf: PruneConfig | None = None) -> MatchStep:
        """Match one query's float descriptors; ``prune_conf`` (a PruneConfig or None) at time ``t``
        against ``bank`` (the map's FilterBank)."""
        q = _as_f32(query, "query descriptors")
        if q.shape[1] != self.desc.shape[1]:
            raise ValueError(f"query descriptors have {q.shape[1]} dimensions, the map's have {self.desc.shape[1]}")
        info: dict[str, Any] = {}
        rc = self.conf.retrieval
        t0 = time.perf_counter()
        index = self.retrieval if rc.method != "none" else None
        if index is None:
            return self._match_rows(q, None, t, bank, prune_conf, info)
        images, _ = index.query(q)
        rows = index.candidates(images)
        t_ret = time.perf_counter() - t0
        info.update(retrieved=[int(i) for i in images], n_candidates=int(len(rows)), time_retrieval_s=t_ret)
        step = self._match_rows(q, rows, t, bank, prune_conf, info)
        step.time_match_s += t_ret
        info["fallback"] = False
        if len(step.query_idx) < rc.min_matches:
            # Too few correspondences from the retrieved images: the exact full-map search instead.
            info["fallback"] = True
            full = self._match_rows(q, None, t, bank, prune_conf, info)
            full.time_match_s += step.time_match_s
            full.time_prune_s += step.time_prune_s
            return full
        return step
