"""The query path: one query image against a persistence-aware map -> a :class:`QueryResult`.

Per query image (the dataset's role "query" images): SIFT with the map's settings -> 2D-3D
nearest-neighbour + ratio matching against the map's point descriptors -> survival pruning at the
query time (drop matched points with S(t) < threshold; or prune the map before matching) -> EPnP
RANSAC + refinement -> errors against ground truth through the map's Sim3::

    loc = Localizer(pmap, {"prune": {"threshold": 0.25}})
    res = loc.localize_one(dataset, image)      # QueryResult: pose, inliers, matches, timings
    res.cam_from_map, res.inlier_rows, res.row()

Nothing of a query is kept on the :class:`Localizer`: everything the evidence loop
(``reloc.evidence``), the drawings (``reloc.viz``) and the results file (``reloc.results``) read is
in the :class:`QueryResult`. Those modules build on this one; this one imports none of them. A
hook (:class:`QueryHook`) that must run between queries -- the evidence loop, which changes the
map's filters the next query prunes with -- is passed to :func:`localize`.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from presist.mapping.features import descriptors_to_float
from presist.persistence.config import DictConfig

from .evaluate import query_errors
from .exmaps import ExMapsConfig, exmaps_observations
from .matching import DescriptorMatcher, MapMatcher, MatchConfig
from .pruning import PruneConfig, prune, survival_at
from .ransac import ESTIMATORS, PoseResult, RansacConfig, estimate_pose

if TYPE_CHECKING:
    from presist.mapping.dataset import Dataset, ImageRecord
    from presist.mapping.persistent_map import PersistentMap

DAY = 86400.0
# What PROSAC (RansacConfig.sampler = "prosac") orders the correspondences by: the survival S(t) of
# each match's point (the map's filters at the query time), ExMaps' visibility score (reloc.exmaps),
# or both: their product, P(still there) times how often and how recently the map saw it.
QUALITIES = ("survival", "exmaps", "both")


class LocalizeError(ValueError):
    pass


@dataclass
class LocalizeConfig(DictConfig):
    _error = LocalizeError
    _what = "localize option"

    name: str | None = None  # method label in results/report; default "none" or "prune@<thr>"
    estimator: str = "ours"  # ours | pycolmap | opencv
    seed: int = 0
    prune: PruneConfig = field(default_factory=PruneConfig)
    match: MatchConfig = field(default_factory=MatchConfig)
    ransac: RansacConfig = field(default_factory=RansacConfig)
    sift: dict[str, Any] | None = None  # None: the map's SIFT options (meta), else these
    # Ground truth (synthetic stores, tracks.jsonl): the results file (reloc.results) adds each
    # query's share of correspondences on objects gone by the query time to its line
    # (reloc.departed). A measurement, not a method: the query path itself does not read it.
    departed: bool = False
    # PROSAC's per-correspondence quality (with ransac.sampler = "prosac"): QUALITIES
    quality: str = "survival"
    exmaps: ExMapsConfig = field(default_factory=ExMapsConfig)  # quality "exmaps": its half-life
    # When pruned RANSAC runs into ransac.max_iterations or finds no pose: RANSAC again on every
    # match (unpruned); the result with more inliers is kept, iterations and time are the sum.
    retry_unpruned: bool = False

    def __post_init__(self) -> None:
        if self.estimator not in ESTIMATORS:
            raise LocalizeError(f"estimator: expected one of {ESTIMATORS}, got {self.estimator!r}")
        if self.quality not in QUALITIES:
            raise LocalizeError(f"quality: expected one of {QUALITIES}, got {self.quality!r}")
        self.prune = PruneConfig.from_dict(self.prune)
        self.match = MatchConfig.from_dict(self.match)
        self.ransac = RansacConfig.from_dict(self.ransac)
        self.exmaps = ExMapsConfig.from_dict(self.exmaps)
        if (self.ransac.sampler != "uniform" or self.prune.min_kept) and self.estimator != "ours":
            raise LocalizeError(f"estimator {self.estimator!r}: PROSAC (sampler prosac, prune min_kept) runs in "
                                "our EPnP RANSAC only; use --estimator ours")

    @property
    def orders(self) -> bool:
        """Whether PROSAC orders this method's samples (on every query)."""
        return self.ransac.sampler == "prosac"

    @property
    def method(self) -> str:
        if self.name:
            return self.name
        base = f"prune@{self.prune.threshold:g}" if self.prune.enabled else "none"
        if self.orders:
            if self.quality == "exmaps":
                return "exmaps" if base == "none" else f"{base}+exmaps"
            return f"{base}+prosac" + ("[both]" if self.quality == "both" else "")
        return base

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["name"] = self.method
        # Options at their defaults are left out, so that runs without them keep the config_id
        # (resume) they had before the options existed.
        if not d["departed"]:
            del d["departed"]
        if not self.orders:
            for k in ("sampler", "prosac_beta", "prosac_min_n", "prosac_stop"):
                if d["ransac"][k] == getattr(RansacConfig, k):
                    del d["ransac"][k]
            if not self.prune.min_kept:
                del d["quality"], d["exmaps"]
        if self.quality == "survival" and "exmaps" in d:
            del d["exmaps"]
        if not d["retry_unpruned"]:
            del d["retry_unpruned"]
        # How many threads searched changes the time, not the matches (like --workers): a run resumed
        # with another count is the same configuration.
        del d["match"]["hnsw_threads"]
        if not d["prune"]["min_kept"]:
            del d["prune"]["min_kept"]
        return d


# ----------------------------------------------------------------------------- the result


@dataclass
class QueryResult:
    """One query's localization: the pose and the fate of every correspondence.

    Indices are rows of the query's ``keypoints`` (``query_idx``) and of the map's per-point arrays
    (``map_idx``; ``PersistentMap.xyz``, ``.bank``, ``.point_ids``). :meth:`row` is its line of
    results.jsonl."""

    image: ImageRecord  # the query (its ``time``: the one it was pruned at)
    method: str  # LocalizeConfig.method
    keypoints: np.ndarray  # (M, 2) the query's keypoints (or given points2D), OpenCV pixels
    descriptors: np.ndarray | None  # (M, D) their unit-L2 float32 descriptors; None: given correspondences
    # (query_idx, map_idx) of every ratio-test match before pruning the matches (with pruning before
    # matching: the matches among the surviving points; given correspondences: all of them)
    matched: tuple[np.ndarray, np.ndarray]
    kept: tuple[np.ndarray, np.ndarray]  # (query_idx, map_idx) given to RANSAC (after pruning)
    n_matches: int  # ratio-test matches (before pruning the matches; = n_kept when pruned before)
    ransac: PoseResult  # the estimator's result; its inlier_mask is over ``kept``
    ran: bool  # enough correspondences for a minimal sample (else no inlier ratio, no iterations)
    t_err: float | None  # translation / rotation error against the ground truth (None: no pose or no truth)
    r_err_deg: float | None
    time_match_s: float
    time_prune_s: float
    days_since_map: float
    st_time_s: float | None  # the map's survival aggregation time (map.json timings)
    estimator: str
    refine: str
    threshold: float | None  # survival threshold the query was pruned at (None: not pruned)
    prune_before_matching: bool
    given: bool = False  # correspondences given by another matcher (reloc.correspondences)
    # Position of the query in its run (0: the first one after the map was loaded; set by
    # iter_localize) and, on that first query only, what loading the map cost (Localizer.prepare).
    run_index: int | None = None
    map_load: dict[str, Any] | None = None
    time_features_s: float | None = None  # SIFT extraction (None: given correspondences or features)
    match_info: dict[str, Any] = field(default_factory=dict)  # candidates, retrieval, fallback, cache
    # PROSAC (sampler, quality, n*) and the robustness rules that fired (prune_fallback, retry);
    # empty for uniform RANSAC where no rule fired (the row then has no such field)
    ransac_info: dict[str, Any] = field(default_factory=dict)
    # Row fields added by the hook that ran after the query (reloc.evidence: time_evidence_s).
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def success(self) -> bool:
        return bool(self.ransac.success)

    @property
    def cam_from_map(self) -> np.ndarray | None:
        """The final (refined) pose, 3x4 map -> camera, OpenCV axes; None when none was found."""
        return self.ransac.cam_from_world

    @property
    def inlier_mask(self) -> np.ndarray:
        """(n_kept,) bool over ``kept``."""
        return np.asarray(self.ransac.inlier_mask, dtype=bool).reshape(-1)

    @property
    def n_kept(self) -> int:
        return int(len(self.kept[0]))

    @property
    def n_inliers(self) -> int:
        return int(self.ransac.n_inliers)

    @property
    def inlier_rows(self) -> np.ndarray:
        """Map rows of the inliers of the final pose (a row may repeat)."""
        return self.kept[1][self.inlier_mask]

    @property
    def inlier_keypoints(self) -> np.ndarray:
        """(n_inliers, 2) float64 pixels of the inliers' query keypoints, in ``inlier_rows`` order."""
        return np.asarray(self.keypoints, dtype=np.float64)[self.kept[0][self.inlier_mask], :2]

    @property
    def iterations(self) -> int | None:
        return self.ransac.iterations if self.ran else None

    @property
    def inlier_ratio(self) -> float | None:
        return (self.ransac.n_inliers / self.n_kept) if self.ran and self.n_kept else None

    @property
    def time_ransac_s(self) -> float:
        return self.ransac.time_s

    @property
    def time_s(self) -> float:
        """Matching + pruning + RANSAC (features and evidence not included)."""
        return self.time_match_s + self.time_prune_s + self.ransac.time_s

    def row(self, fields: dict[str, Any] | None = None) -> dict[str, Any]:
        """The results.jsonl line of this query: the query path's fields, then ``fields`` (the
        results file's: ``departed``, ``map``, ``map_alignment``), then ``extra``."""
        im = self.image
        pose = self.cam_from_map
        return {
            "image": im.name,
            "session": im.session,
            "time": float(im.time),
            "method": self.method,
            "n_features": int(len(self.keypoints)),
            "n_matches": int(self.n_matches),
            "n_kept": self.n_kept,
            "n_inliers": self.n_inliers,
            "inlier_ratio": self.inlier_ratio,
            "iterations": self.iterations,
            "success": self.success,
            "t_err": self.t_err,
            "r_err_deg": self.r_err_deg,
            "time_s": self.time_s,
            "time_match_s": self.time_match_s,
            "time_prune_s": self.time_prune_s,
            "time_ransac_s": self.time_ransac_s,
            "time_features_s": self.time_features_s,
            "days_since_map": self.days_since_map,
            "st_time_s": self.st_time_s,
            "estimator": self.estimator,
            "refine": self.refine,
            "threshold": self.threshold,
            "prune_before_matching": self.prune_before_matching,
            "match_info": {k: v for k, v in self.match_info.items() if k != "cache"},
            **({"ransac_info": self.ransac_info} if self.ransac_info else {}),
            "cam_from_map": None if pose is None else np.round(pose, 9).tolist(),
            "run_query": self.run_index,
            "map_load": self.map_load,
            **(fields or {}),
            **self.extra,
        }


class QueryHook(Protocol):
    """What runs after each query and before the next one is localized (queries then run one after
    another, in time order): the evidence loop (``reloc.evidence.EvidenceUpdater``) folds what the
    query saw into the map's filters, which the next query prunes with. Returns fields for the
    query's results row (e.g. its own cost), or None."""

    def after_query(self, result: QueryResult, dataset: Dataset) -> dict[str, Any] | None: ...


# ----------------------------------------------------------------------------- map helpers


def map_sift_conf(pmap: PersistentMap) -> dict[str, Any] | None:
    """The SIFT options the map was built with (map.json ``sift``), so queries get the same features."""
    conf = pmap.meta.get("sift")
    return dict(conf) if isinstance(conf, dict) else None


def map_st_time(pmap: PersistentMap) -> float | None:
    v = pmap.meta.get("timings", {}).get("S_T_s")
    return float(v) if isinstance(v, (int, float)) else None


def map_time(pmap: PersistentMap) -> float:
    """Reference time for ``days_since_map``: the map's recorded map time, else the earliest t0."""
    v = pmap.meta.get("map_time")
    if isinstance(v, (int, float)):
        return float(v)
    t0 = np.asarray(pmap.t0, dtype=np.float64)
    return float(t0.min()) if t0.size else 0.0


def query_intrinsics(pmap: PersistentMap, ds: Dataset, im: ImageRecord) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """(K, dist, (w, h)) of the query camera: the dataset's, else the map's refined camera."""
    cam = ds.cameras[im.camera]
    if cam.params is not None:
        return cam.K(), cam.dist_coeffs(), (cam.width, cam.height)
    got = pmap.opencv_intrinsics(im.camera)  # SfM's estimate of that camera
    if got is not None:
        return got[0], got[1], (cam.width, cam.height)
    raise LocalizeError(
        f"camera {im.camera!r} of query {im.name} has unknown intrinsics (params: null in cameras.json) "
        "and the map has no camera with that id; give its params in cameras.json"
    )


def no_descriptors_error(pmap: PersistentMap) -> LocalizeError:
    """What ``presist localize`` says about a map without (SIFT) descriptors."""
    kind = (getattr(pmap, "meta", {}).get("descriptors") or {}).get("kind", "none")
    root = getattr(pmap, "root", "")
    if kind == "none":
        why = "has no descriptors (attached without --database/--hloc-features)"
    else:
        why = f"has {kind} descriptors, and presist localize matches 128-D SIFT"
    return LocalizeError(
        f"map {root} {why}: give another matcher's 2D-3D matches with --correspondences FILE or "
        "--hloc FEATURES_H5 MATCHES_H5 PAIRS, or re-attach with --database database.db (the COLMAP "
        "database of the model) for SIFT matching"
    )


def non_sift_error(pmap: PersistentMap, kind: str) -> LocalizeError:
    """What ``presist localize`` says about a map whose 128-D descriptors are not (known to be) SIFT."""
    d = (getattr(pmap, "meta", {}).get("descriptors") or {})
    src = f" ({d['extractor_from']})" if d.get("extractor_from") else ""
    what = (f"descriptors of unknown extractor{src}" if kind == "unknown"
            else f"{kind} descriptors{src}")
    return LocalizeError(
        f"map {getattr(pmap, 'root', '')} has {what}, and plain presist localize matches SIFT: localize "
        "with your extractor's matches, `presist localize MAPDIR DATASET --hloc FEATURES_H5 MATCHES_H5 PAIRS` "
        "(or --correspondences FILE); if they are SIFT, re-attach with --descriptor-kind sift"
    )


def require_queries(ds: Dataset, images: Iterable[str] | None = None) -> list[ImageRecord]:
    """:func:`select_queries`, an error when there is nothing to localize (e.g. the dataset of an
    attach, which lists only map images)."""
    queries = select_queries(ds, images)
    if not queries:
        raise LocalizeError(
            f"{ds.root / 'images.jsonl'} lists no query images (role 'query'): nothing to localize. Give the "
            "dataset of the queries; from hloc's queries: `presist dataset from-hloc queries_with_intrinsics.txt "
            "--times TIMES --out DATASET`"
        )
    return queries


def query_seed(seed: int, image: str) -> int:
    """Per-query RANSAC seed from the run seed and the image name (order/resume independent)."""
    return (int(seed) * 1_000_003 + zlib.crc32(image.encode())) % (2**32)


# ----------------------------------------------------------------------------- localization


class Localizer:
    """Holds one map's matcher (the map's saved search index, opened once: :meth:`prepare`) and
    localizes queries one by one."""

    def __init__(
        self,
        pmap: PersistentMap,
        conf: LocalizeConfig | dict[str, Any] | None = None,
        feature_cache: str | os.PathLike | None = None,
    ):
        t_init = time.perf_counter()
        self.pmap = pmap
        # Query SIFT is the same for every method run on one dataset: cache it when asked (demo).
        self.feature_cache = Path(feature_cache) if feature_cache is not None else None
        self.conf = LocalizeConfig.from_dict(conf)
        self.xyz = np.asarray(pmap.xyz, dtype=np.float64)
        # An attached map may have no descriptors: it still localizes external correspondences.
        self.desc = pmap.unit_descriptors()
        if self.desc is not None and len(self.desc) != len(self.xyz):
            raise LocalizeError(f"map {getattr(pmap, 'root', '')}: {len(self.desc)} descriptors for {len(self.xyz)} points")
        self.sift = self.conf.sift if self.conf.sift is not None else map_sift_conf(pmap)
        self.t_map = map_time(pmap)
        self.st_time = map_st_time(pmap)
        self._map_matcher: MapMatcher | None = None
        self.load_info: dict[str, Any] | None = None  # set by prepare()
        self._init_s = time.perf_counter() - t_init  # unit descriptors (part of loading the map)

    @property
    def matcher(self) -> DescriptorMatcher:
        """The whole-map search: the map's rows, then a compacted map's retired points (the ratio
        test's references; ``map_matcher.match_whole`` drops matches to those)."""
        return self.map_matcher.full

    @property
    def map_matcher(self) -> MapMatcher:
        """The matching step (candidate rows, search, pruning before/after), built once per map."""
        if self._map_matcher is None:
            from .retrieval import map_visibility

            self.require_descriptors()
            graph = None
            if callable(getattr(self.pmap, "descriptor_index", None)):
                # The map's saved HNSW graph (memory-mapped; rebuilt once when missing or stale).
                def graph() -> Any:
                    return self._descriptor_index().index
            self._map_matcher = MapMatcher(self.desc, self.conf.match, visibility=lambda: map_visibility(self.pmap),
                                           hnsw_index=graph, references=self.pmap.archived_unit_descriptors())
        return self._map_matcher

    def prepare_quality(self, ds: Dataset) -> None:
        """ExMaps' score needs the map's observation times, which the dataset holds (once per map)."""
        if self.conf.quality in ("exmaps", "both") and (self.conf.orders or self.conf.prune.min_kept):
            exmaps_observations(self.pmap).ensure_map(self.pmap, ds)

    def quality(self, t: float, map_idx: np.ndarray) -> np.ndarray:
        """PROSAC's quality of the correspondences on map rows ``map_idx`` at query time ``t``."""
        if self.conf.quality == "survival":
            return survival_at(self.pmap.bank, t, map_idx)
        obs = exmaps_observations(self.pmap)
        if not obs.has_map:
            raise LocalizeError(f"quality {self.conf.quality}: the map's observation times are not known yet; localize "
                                "through localize_one(dataset, image), or call prepare_quality(dataset) first")
        score = obs.score(t, map_idx, self.conf.exmaps.t_half_days * DAY)
        return score if self.conf.quality == "exmaps" else score * survival_at(self.pmap.bank, t, map_idx)

    def _descriptor_index(self) -> Any:
        mc = self.conf.match
        return self.pmap.descriptor_index({"m": mc.hnsw_m, "ef_construction": mc.hnsw_ef_construction,
                                           "storage": mc.hnsw_storage})

    def prepare(self) -> dict[str, Any]:
        """Open or build everything a query needs (the map's search index, the retrieval index), so
        that no query pays for a build; returns (and keeps as ``load_info``) what loading cost:
        ``read_s`` (PersistentMap.load, None for a map made in memory), ``prepare_s`` (this call and
        the unit descriptors the constructor made),
        ``index`` (the HNSW graph: source file / rebuilt / built, its time, memory-mapped or not),
        ``retrieval_s``, ``total_s``."""
        t0 = time.perf_counter()
        parts: dict[str, float] = {}
        search, index_info = None, None
        if self.desc is not None and self.desc.shape[1] == 128:
            mm = self.map_matcher
            parts = mm.prepare(self.conf.prune.prunes_before(mm.search_method))
            search = mm._full.search_name if mm._full is not None else None
            if mm._full is not None and mm._full.method == "hnsw" and callable(getattr(self.pmap, "descriptor_index", None)):
                index_info = self._descriptor_index().info()  # held by the map: opened once
        prep = time.perf_counter() - t0 + self._init_s
        read = getattr(self.pmap, "load_s", None)
        self.load_info = {"read_s": read, "prepare_s": prep, "total_s": prep + (read or 0.0), "search": search,
                          "index": index_info, **parts}
        return self.load_info

    def require_descriptors(self) -> None:
        """SIFT matching needs the map's 128-D SIFT descriptors; say what to do when it has none or
        another extractor's (a 128-D HardNet / SOSNet map would otherwise match silently)."""
        from presist.mapping.features import SIFT_EXTRACTORS, descriptor_extractor

        if self.desc is None or self.desc.shape[1] != 128:
            raise no_descriptors_error(self.pmap)
        kind = descriptor_extractor(getattr(self.pmap, "meta", {}))
        if kind not in SIFT_EXTRACTORS:
            raise non_sift_error(self.pmap, kind)

    def features(self, ds: Dataset, name: str) -> tuple[np.ndarray, np.ndarray]:
        from presist.mapping.features import extract_sift, load_gray, resolve_conf

        if not ds.image_path(name).is_file():
            from presist.mapping.dataset import has_image_files

            why = ("has no image files (made without --images, for given correspondences)" if not has_image_files(ds)
                   else f"has no file images/{name}")
            raise LocalizeError(f"dataset {ds.root} {why}: SIFT matching reads the query images; localize with "
                                "--hloc FEATURES_H5 MATCHES_H5 PAIRS / --correspondences FILE, or give the images")
        cache = None
        if self.feature_cache is not None:
            st = ds.image_path(name).stat()
            key = json.dumps([resolve_conf(self.sift), name, st.st_size, st.st_mtime_ns], sort_keys=True, default=str)
            cache = self.feature_cache / f"{hashlib.sha1(key.encode()).hexdigest()[:20]}.npz"
            if cache.exists():
                with np.load(cache) as z:
                    return z["keypoints"], z["descriptors"]
        # COLMAP's decoder and grey weights: a query image gets exactly the features a map image would.
        kp, desc = extract_sift(load_gray(ds.image_path(name)), self.sift)
        if cache is not None:
            import io

            from presist.persistence.atomic import atomic_write_bytes

            buf = io.BytesIO()
            np.savez(buf, keypoints=kp, descriptors=desc)
            atomic_write_bytes(cache, buf.getvalue())
        return kp, desc

    def localize_one(self, ds: Dataset, im: ImageRecord) -> QueryResult:
        """Features (cached when asked) -> :meth:`localize_features` with the query's camera."""
        t0 = time.perf_counter()
        kp, qdesc = self.features(ds, im.name)
        t_feat = time.perf_counter() - t0
        self.prepare_quality(ds)
        K, dist, size = query_intrinsics(self.pmap, ds, im)
        res = self.localize_features(im, kp, qdesc, K, dist, size)
        res.time_features_s = t_feat
        return res

    def localize_features(
        self,
        im: ImageRecord,
        kp: np.ndarray,
        qdesc: np.ndarray | None,
        K: np.ndarray,
        dist: np.ndarray | None,
        size: tuple[int, int] | None = None,
        given_rows: np.ndarray | None = None,
    ) -> QueryResult:
        """Matching -> pruning -> RANSAC -> errors for one query's features (OpenCV pixels).

        ``given_rows``: another matcher's correspondences (``reloc.correspondences``), keypoint i
        <-> map row i; they replace descriptor matching (``qdesc`` is not read) and are pruned as
        they come."""
        conf = self.conf
        if given_rows is not None:
            q_idx, map_idx = np.arange(len(given_rows), dtype=np.int64), np.asarray(given_rows, dtype=np.int64)
            matched, n_matches, t_match, t_prune = (q_idx, map_idx), len(q_idx), 0.0, 0.0
            info: dict[str, Any] = {"given": True}
            if conf.prune.enabled:
                pr = prune(self.pmap.bank, im.time, map_idx, conf.prune)
                q_idx, map_idx, t_prune = q_idx[pr.keep], map_idx[pr.keep], pr.time_s
            qdesc = None
        else:
            qdesc = descriptors_to_float(qdesc)  # same unit-L2 float rows as the map's
            step = self.map_matcher.match(qdesc, im.time, self.pmap.bank, conf.prune)
            q_idx, map_idx, n_matches = step.query_idx, step.map_idx, step.n_matches
            t_match, t_prune, info, matched = step.time_match_s, step.time_prune_s, step.info, step.matched

        rconf = conf.ransac
        rinfo: dict[str, Any] = {}
        unpruned: tuple[np.ndarray, np.ndarray] | None = None
        pruned = conf.prune.enabled
        if pruned and conf.prune.min_kept and len(q_idx) < conf.prune.min_kept:
            # Too few survivors: remove nothing, order every match by its quality instead.
            unpruned, t_more = self._unpruned(im, qdesc, matched, given_rows is not None)
            t_match += t_more
            rinfo["prune_fallback"] = {"survivors": int(len(q_idx)), "n": int(len(unpruned[0]))}
            q_idx, map_idx = unpruned
            rconf = dataclasses.replace(rconf, sampler="prosac")
            pruned = False
        quality = self.quality(im.time, map_idx) if rconf.sampler == "prosac" else None
        seed = query_seed(conf.seed, im.name)
        res = estimate_pose(kp[q_idx], self.xyz[map_idx], K, dist, rconf, conf.estimator, size, seed=seed,
                            quality=quality)
        if rconf.sampler == "prosac":
            rinfo.update(sampler="prosac", quality=conf.quality, n_star=res.extra.get("n_star"))
        if (pruned and conf.retry_unpruned and conf.estimator == "ours"
                and (not res.success or (res.iterations or 0) >= rconf.max_iterations)):
            # Pruning may have left a hard query worse off: RANSAC again on every match.
            if unpruned is None:
                unpruned, t_more = self._unpruned(im, qdesc, matched, given_rows is not None)
                t_match += t_more
            q2, m2 = unpruned
            q2_quality = self.quality(im.time, m2) if rconf.sampler == "prosac" else None
            res2 = estimate_pose(kp[q2], self.xyz[m2], K, dist, rconf, conf.estimator, size, seed=seed,
                                 quality=q2_quality)
            took = res2.n_inliers > res.n_inliers
            rinfo["retry"] = {"iterations": [res.iterations, res2.iterations], "inliers": [res.n_inliers, res2.n_inliers],
                              "kept": "unpruned" if took else "pruned"}
            total_it = (res.iterations or 0) + (res2.iterations or 0)
            total_t = res.time_s + res2.time_s
            if took:
                res, q_idx, map_idx = res2, q2, m2
            res = dataclasses.replace(res, iterations=total_it, time_s=total_t)
        t_err, r_err = (None, None)
        if res.success:
            t_err, r_err = query_errors(res.cam_from_world, im.cam_from_world, getattr(self.pmap, "sim3", None))
        return QueryResult(
            image=im, method=conf.method, keypoints=kp, descriptors=qdesc, matched=matched, kept=(q_idx, map_idx),
            n_matches=int(n_matches), ransac=res,
            ran=len(q_idx) >= (rconf.sample_size if conf.estimator == "ours" else 4),
            t_err=t_err, r_err_deg=r_err, time_match_s=t_match, time_prune_s=t_prune,
            days_since_map=(float(im.time) - self.t_map) / DAY, st_time_s=self.st_time,
            estimator=conf.estimator, refine=rconf.refine,
            threshold=conf.prune.threshold if conf.prune.enabled else None,
            prune_before_matching=bool(given_rows is None and conf.prune.prunes_before(
                self.map_matcher.search_method if self._map_matcher is not None else conf.match.method)),
            given=given_rows is not None, match_info=info, ransac_info=rinfo,
        )

    def _unpruned(self, im: ImageRecord, qdesc: np.ndarray | None, matched: tuple[np.ndarray, np.ndarray],
                  given: bool) -> tuple[tuple[np.ndarray, np.ndarray], float]:
        """Every match of the query without pruning, and the extra matching time it took: the
        matches before pruning when pruning came after matching (or the correspondences were
        given), else a match over the whole map."""
        conf = self.conf
        if given or not conf.prune.prunes_before(self.map_matcher.search_method):
            return matched, 0.0
        step = self.map_matcher.match(qdesc, im.time, self.pmap.bank, PruneConfig(enabled=False))
        return (step.query_idx, step.map_idx), step.time_match_s


def select_queries(ds: Dataset, images: Iterable[str] | None = None) -> list[ImageRecord]:
    queries = ds.by_role("query")
    if images:
        wanted = list(images)
        by_name = {im.name: im for im in queries}
        missing = [n for n in wanted if n not in by_name]
        if missing:
            raise LocalizeError(
                f"--images: {missing[:5]} are not query images of {ds.root / 'images.jsonl'} (role must be 'query')"
            )
        queries = [by_name[n] for n in dict.fromkeys(wanted)]
    return sorted(queries, key=lambda im: (im.time, im.name))


def iter_localize(
    pmap: PersistentMap,
    dataset: Dataset,
    conf: LocalizeConfig | dict[str, Any] | None = None,
    images: Iterable[str] | None = None,
    skip: set[str] | None = None,
    progress: bool | None = None,
    feature_cache: str | os.PathLike | None = None,
    verbose: bool = False,
    hook: QueryHook | None = None,
    workers: int = 1,
) -> Iterator[QueryResult]:
    """The dataset's query images (or ``images``, minus ``skip``) localized in time order, one
    :class:`QueryResult` at a time: each is made after the previous one was handled.

    ``hook``: its ``after_query`` runs after each query, before the next (the evidence loop);
    the queries then run serially. ``workers`` > 1 (without a hook): that many processes
    (results identical to serial)."""
    from tqdm import tqdm

    from presist.mapping.sfm import quiet_colmap

    from .parallel import ordered_map

    quiet_colmap(verbose)  # COLMAP's SIFT logs at INFO
    loc = Localizer(pmap, conf, feature_cache)
    loc.require_descriptors()  # before any SIFT work
    queries = [im for im in select_queries(dataset, images) if not skip or im.name not in skip]
    disable = None if progress is None else not progress
    if hook is not None:
        workers = 1  # the map changes after each query: serial, in time order
    loc.prepare_quality(dataset)  # before forking, like the matcher
    # Once, before the first query (and before forking workers): no query pays for an index.
    load_info = loc.prepare() if queries else None
    # Lazy: each result is made after the previous one was handled (by the hook, when there is one).
    results = ordered_map(lambda i: loc.localize_one(dataset, queries[i]), len(queries), workers)
    for i, res in enumerate(tqdm(results, total=len(queries), desc=f"localize [{loc.conf.method}]", unit="img",
                                 disable=disable)):
        res.run_index = i
        if i == 0:
            res.map_load = load_info
        if hook is not None:
            res.extra.update(hook.after_query(res, dataset) or {})
        yield res


def localize(
    pmap: PersistentMap,
    dataset: Dataset,
    conf: LocalizeConfig | dict[str, Any] | None = None,
    images: Iterable[str] | None = None,
    skip: set[str] | None = None,
    on_result: Callable[[QueryResult], None] | None = None,
    progress: bool | None = None,
    feature_cache: str | os.PathLike | None = None,
    verbose: bool = False,
    hook: QueryHook | None = None,
    workers: int = 1,
) -> list[QueryResult]:
    """:func:`iter_localize` as a list (each result holds its query's keypoints and descriptors;
    ``reloc.results.localize_to_file`` streams rows to a file instead)."""
    out = []
    for res in iter_localize(pmap, dataset, conf, images, skip, progress, feature_cache, verbose, hook, workers):
        out.append(res)
        if on_result is not None:
            on_result(res)
    return out
