"""Persistence pruning inside hloc's localization (optional: hloc is not on PyPI).

Two ways in:

* :func:`localize_sfm`: hloc's ``localize_sfm.main()`` with a persistence map and the queries'
  times added (``hloc.localize_sfm.main`` itself takes no localizer). Same inputs (reference
  model, ``queries_with_intrinsics.txt``, retrieval pairs, features.h5, matches.h5), same outputs
  (the results file of poses, ``<results>_logs.pkl``), run with hloc's own ``pose_from_cluster``
  and clustering when hloc is importable and with :mod:`reloc.hloc_port` (the same steps) when not.
* ``PersistenceQueryLocalizer``, a subclass of ``hloc.localize_sfm.QueryLocalizer`` for your own
  loop: its ``localize`` keeps the correspondences whose 3D point survives at the query time
  (``survival >= threshold``), calls hloc's ``localize`` on those, and scatters ``inlier_mask`` back
  to the full length, so hloc's logs (``keypoints_query``, ``points3D_ids``) still line up. The
  query time reaches it through ``pose_from_cluster``'s keyword arguments
  (``pose_from_cluster(loc, qname, camera, db_ids, features, matches, query_time=t)``). It always
  returns a dict: ``cam_from_world`` is None (and ``inlier_mask`` all False, ``num_inliers`` 0) when
  every correspondence was pruned or hloc found no pose; ``ret["persistence"]`` holds what was kept.

``query_time`` and the times file take what ``presist attach --times`` takes (:mod:`mapping.times`):
seconds or ISO 8601 (no zone: UTC), on the map's clock.
:func:`make_persistence_localizer` builds the subclass on any base class with hloc's interface.
"""
from __future__ import annotations

import functools
import logging
import os
import pickle
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .correspondences import filter_correspondences

if TYPE_CHECKING:
    import pycolmap

    from presist.mapping.persistent_map import PersistentMap

logger = logging.getLogger("presist.hloc")


@functools.cache
def make_persistence_localizer(base: type) -> type:
    """The persistence-pruning subclass of ``base`` (hloc's ``QueryLocalizer`` or a class with its interface:
    ``__init__(self, reconstruction, config=None)``, ``localize(self, points2D_all, points2D_idxs,
    points3D_id, query_camera)``)."""

    class PersistenceQueryLocalizer(base):  # type: ignore[misc, valid-type]
        """hloc QueryLocalizer that drops correspondences to points that have probably left."""

        def __init__(self, reconstruction: pycolmap.Reconstruction, config: dict[str, Any] | None = None, *,
                     persistent_map: PersistentMap | str | os.PathLike, threshold: float = 0.25):
            from presist.mapping.persistent_map import as_map

            super().__init__(reconstruction, config)
            self.pmap = as_map(persistent_map)
            self.threshold = float(threshold)

        def localize(self, points2D_all: np.ndarray, points2D_idxs: Any, points3D_id: Any, query_camera: Any,
                     query_time: Any = None, **kwargs: Any) -> dict[str, Any]:
            from presist.mapping.times import parse_time

            if query_time is None:
                raise TypeError("PersistenceQueryLocalizer.localize: pass the query's time, e.g. "
                                "pose_from_cluster(localizer, qname, camera, db_ids, features, matches, query_time=t)")
            t = parse_time(query_time, "query_time")
            idxs = np.asarray(points2D_idxs, dtype=np.int64).reshape(-1)
            ids = np.asarray(points3D_id, dtype=np.int64).reshape(-1)
            pts = np.asarray(points2D_all)[idxs] if len(idxs) else np.zeros((0, 2))
            # What was kept goes back in the returned dict ("persistence"), not onto the localizer.
            filt = filter_correspondences(self.pmap, pts, ids, t, self.threshold)
            kept = np.flatnonzero(filt.keep)
            persistence = {"keep": filt.keep, "survival": filt.survival, "threshold": self.threshold,
                           "query_time": t, "n_kept": int(len(kept))}
            ret = (super().localize(points2D_all, idxs[kept].tolist(), ids[kept].tolist(), query_camera, **kwargs)
                   if len(kept) else None)
            full = np.zeros(len(idxs), dtype=bool)
            if ret is None:  # all pruned, or no pose: still a dict, so ret["persistence"] always reads
                return {"cam_from_world": None, "num_inliers": 0, "inlier_mask": full, "persistence": persistence}
            if ret.get("inlier_mask") is not None:
                full[kept] = np.asarray(ret["inlier_mask"], dtype=bool).reshape(-1)
                ret["inlier_mask"] = full
            ret["persistence"] = persistence
            return ret

    return PersistenceQueryLocalizer


try:  # hloc is optional: installed from its repository, not PyPI
    from hloc.localize_sfm import QueryLocalizer as _HlocQueryLocalizer
except ImportError:  # noqa: PERF203
    _HlocQueryLocalizer = None

HLOC_AVAILABLE = _HlocQueryLocalizer is not None

if _HlocQueryLocalizer is not None:
    PersistenceQueryLocalizer = make_persistence_localizer(_HlocQueryLocalizer)
else:

    class PersistenceQueryLocalizer:  # type: ignore[no-redef]
        """Placeholder: hloc is not installed."""

        def __init__(self, *args: Any, **kwargs: Any):
            raise ImportError("presist.reloc.hloc.PersistenceQueryLocalizer needs hloc (pip install "
                              "git+https://github.com/cvg/Hierarchical-Localization); without it use "
                              "presist.reloc.hloc.localize_sfm (it runs without hloc), "
                              "make_persistence_localizer(YourBase), reloc.correspondences.filter_correspondences, "
                              "or `presist localize --hloc FEATURES_H5 MATCHES_H5 PAIRS`")


# ----------------------------------------------------------------------------- hloc's main(), with persistence


@dataclass
class HlocBackend:
    """Whose localization steps :func:`localize_sfm` runs: hloc's own or :mod:`reloc.hloc_port`'s."""

    name: str  # "hloc 1.5" or "presist.reloc.hloc_port (hloc 1.5's steps)"
    query_localizer: type
    pose_from_cluster: Callable[..., tuple[dict[str, Any] | None, dict[str, Any]]]
    covisibility_clusters: Callable[..., list[list[int]]]


def hloc_backend(which: str = "auto") -> HlocBackend:
    """``hloc``: the installed hloc (ImportError without it); ``port``: presist's port; ``auto``: hloc when importable."""
    if which not in ("auto", "hloc", "port"):
        raise ValueError(f"backend: 'auto', 'hloc' or 'port', got {which!r}")
    if which in ("auto", "hloc"):
        try:
            import hloc
            from hloc import localize_sfm as L
        except ImportError:
            if which == "hloc":
                raise ImportError("backend='hloc' needs hloc installed (pip install "
                                  "git+https://github.com/cvg/Hierarchical-Localization); backend='port' runs without") from None
        else:
            return HlocBackend(f"hloc {getattr(hloc, '__version__', '?')}", L.QueryLocalizer, L.pose_from_cluster,
                               L.do_covisibility_clustering)
    from . import hloc_port as P

    return HlocBackend("presist.reloc.hloc_port (hloc 1.5's steps)", P.QueryLocalizer, P.pose_from_cluster,
                       P.covisibility_clusters)


@dataclass
class HlocLocalization:
    """What :func:`localize_sfm` wrote and found."""

    # Every query written to the results file; as hloc, one without a pose of its own gets its first
    # retrieved image's pose (without covisibility clustering) or is left out (with it).
    poses: dict[str, pycolmap.Rigid3d]
    localized: list[str]  # the queries with a pose of their own
    n_queries: int
    results: Path
    logs_path: Path
    backend: str
    logs: dict[str, Any] = field(repr=False)


def _cam_from_world(image: pycolmap.Image) -> pycolmap.Rigid3d:
    v = image.cam_from_world  # a method in pycolmap >= 3.13, a property before
    return v() if callable(v) else v


def _query_times(times: str | os.PathLike | Mapping[str, Any], names: list[str]) -> dict[str, float]:
    from presist.mapping.times import TimesError, parse_time, read_times

    if isinstance(times, Mapping):
        given = {str(k): parse_time(v, f"times[{k!r}]") for k, v in times.items()}
        where = "times"
    else:
        given, where = read_times(times), str(times)
    missing = [n for n in names if n not in given]
    if missing:
        raise TimesError(f"{where}: {len(missing)} of the {len(names)} queries have no time, e.g. {missing[:5]} "
                         "(name,time per query: seconds or ISO 8601, on the map's clock)")
    return {n: given[n] for n in names}


def check_same_model(pmap: PersistentMap, reconstruction: pycolmap.Reconstruction) -> None:
    """The map must be attached to this model: every 3D point id of the model is a map point."""
    from presist.mapping.persistent_map import MapError

    ids = np.fromiter(reconstruction.points3D.keys(), dtype=np.int64, count=reconstruction.num_points3D())
    absent = ids[~np.isin(ids, np.asarray(pmap.point_ids, dtype=np.int64))]
    if len(absent):
        raise MapError(f"map {pmap.root}: {len(absent)} of the reference model's {len(ids)} 3D points are not in it "
                       f"(e.g. id {int(absent[0])}): attach the map to this model (`presist attach SFM_DIR "
                       "--hloc-features FEATURES_H5 ...`)")


def localize_sfm(
    reference_sfm: str | os.PathLike | pycolmap.Reconstruction,
    queries: str | os.PathLike,
    retrieval: str | os.PathLike,
    features: str | os.PathLike,
    matches: str | os.PathLike,
    results: str | os.PathLike,
    ransac_thresh: float = 12,
    covisibility_clustering: bool = False,
    prepend_camera_name: bool = False,
    config: dict[str, Any] | None = None,
    *,
    persistent_map: PersistentMap | str | os.PathLike,
    times: str | os.PathLike | Mapping[str, Any],
    threshold: float = 0.25,
    backend: str = "auto",
    log: Callable[[str], None] = print,
) -> HlocLocalization:
    """hloc's ``localize_sfm.main()`` with persistence pruning: the same arguments, then the map
    (``presist attach`` of ``reference_sfm``), the queries' ``times`` (a CSV ``name,time`` / JSONL
    file or a dict; seconds or ISO 8601) and the survival ``threshold``. Writes hloc's results file
    and ``<results>_logs.pkl`` (each query's log as hloc's, ``PnP_ret["persistence"]`` and
    ``query_time`` added). ``threshold=0`` prunes nothing: hloc's own poses and inliers.
    ``backend``: ``auto`` (hloc's functions when importable), ``hloc``, ``port`` (:mod:`reloc.hloc_port`)."""
    import pycolmap
    from tqdm import tqdm

    from presist.mapping.hloc_io import HlocFormatError, read_queries_with_intrinsics, read_retrieval, write_poses
    from presist.mapping.persistent_map import as_map

    be = hloc_backend(backend)
    for what, p in (("retrieval", retrieval), ("features", features), ("matches", matches)):
        if not Path(p).is_file():
            raise HlocFormatError(f"{what}: {p}: no such file")
    qlist = read_queries_with_intrinsics(queries)
    retrieval_dict = read_retrieval(retrieval)
    query_times = _query_times(times, [q.name for q in qlist])
    if not isinstance(reference_sfm, pycolmap.Reconstruction):
        from presist.mapping.attach import read_model

        reference_sfm = read_model(reference_sfm)
    pmap = as_map(persistent_map)
    check_same_model(pmap, reference_sfm)
    db_name_to_id = {img.name: i for i, img in reference_sfm.images.items()}

    config = {"estimation": {"ransac": {"max_error": ransac_thresh}}, **(config or {})}
    localizer = make_persistence_localizer(be.query_localizer)(reference_sfm, config, persistent_map=pmap,
                                                                threshold=threshold)
    poses: dict[str, pycolmap.Rigid3d] = {}
    localized: list[str] = []
    logs: dict[str, Any] = {"features": features, "matches": matches, "retrieval": retrieval, "loc": {},
                            "persistence": {"map": str(pmap.root), "threshold": float(threshold),
                                            "times": None if isinstance(times, Mapping) else str(times),
                                            "backend": be.name}}
    for q in tqdm(qlist, desc="localize_sfm", unit="img", disable=None):
        qname, qcam, t = q.name, q.camera(), query_times[q.name]
        if qname not in retrieval_dict:
            logger.warning(f"No images retrieved for query image {qname}. Skipping...")
            continue
        db_ids = []
        for n in retrieval_dict[qname]:
            if n not in db_name_to_id:
                logger.warning(f"Image {n} was retrieved but not in database")
                continue
            db_ids.append(db_name_to_id[n])
        if not db_ids:
            logger.warning(f"None of the images retrieved for {qname} is in the model. Skipping...")
            continue
        if covisibility_clustering:
            clusters = be.covisibility_clusters(db_ids, reference_sfm)
            best_inliers, best_cluster, logs_clusters = 0, None, []
            for i, cluster_ids in enumerate(clusters):
                ret, qlog = be.pose_from_cluster(localizer, qname, qcam, cluster_ids, features, matches, query_time=t)
                if ret["cam_from_world"] is not None and ret["num_inliers"] > best_inliers:
                    best_cluster, best_inliers = i, ret["num_inliers"]
                logs_clusters.append(qlog)
            if best_cluster is not None:
                poses[qname] = logs_clusters[best_cluster]["PnP_ret"]["cam_from_world"]
                localized.append(qname)
            logs["loc"][qname] = {"db": db_ids, "best_cluster": best_cluster, "log_clusters": logs_clusters,
                                  "covisibility_clustering": covisibility_clustering, "query_time": t}
        else:
            ret, qlog = be.pose_from_cluster(localizer, qname, qcam, db_ids, features, matches, query_time=t)
            if ret["cam_from_world"] is not None:
                poses[qname] = ret["cam_from_world"]
                localized.append(qname)
            else:  # hloc writes the first retrieved image's pose for a query it could not localize
                poses[qname] = _cam_from_world(reference_sfm.images[db_ids[0]])
            qlog["covisibility_clustering"] = covisibility_clustering
            qlog["query_time"] = t
            logs["loc"][qname] = qlog

    results = Path(results)
    write_poses(poses, results, prepend_camera_name=prepend_camera_name)
    logs_path = Path(f"{results}_logs.pkl")
    from presist.persistence.atomic import atomic_write_bytes

    atomic_write_bytes(logs_path, pickle.dumps(logs))
    log(f"localize_sfm [{be.name}, prune@{threshold:g}]: {len(localized)}/{len(qlist)} localized "
        f"-> {results}, {logs_path.name}")
    return HlocLocalization(poses, localized, len(qlist), results, logs_path, be.name, logs)
