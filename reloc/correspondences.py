"""Pruning for any matcher: survival filtering of 2D–3D correspondences, and localizing from them.

API::

    from presist.reloc.correspondences import filter_correspondences
    res = filter_correspondences(pmap, points2D, point3D_ids, t, threshold=0.25)
    res.keep, res.survival          # (K,) bool, (K,) float; an id not in the map is a MapError

``presist localize MAPDIR DATASET --correspondences FILE`` (or ``--hloc FEATURES MATCHES PAIRS``)
runs the localizer's own pruning, EPnP RANSAC, refinement and evaluation on another matcher's
correspondences and writes the usual ``results.jsonl``. DATASET gives each query's camera, time
and (when present) ground truth; the query images themselves are not read.

Correspondences file, one query per record:

* JSONL: ``{"image": "q/0001.jpg", "time": 93600.0, "points2D": [[x, y], ...],
  "point3D_ids": [17, 4, ...], "pixels": "opencv"}``. ``time`` is optional (default: the
  dataset's time of that image); ``pixels`` is ``"opencv"`` (default: pixel centre at integer
  coordinates, as OpenCV and hloc's features.h5) or ``"colmap"`` (centre at +0.5, as COLMAP and
  the points hloc hands to pycolmap).
* npz (plain arrays, no pickle): ``images`` (Q,) str, ``offsets`` (Q+1,) int64 (query q owns rows
  ``offsets[q]:offsets[q+1]``), ``points2D`` (M, 2) float64, ``point3D_ids`` (M,) int64, optional
  ``times`` (Q,) float64 (NaN: the dataset's) and ``pixels`` (a 0-d str, as above).

:func:`write_correspondences` writes either (by suffix); :func:`export_matches` writes the
localizer's own SIFT matches in this format. This module is on the query path: it gives
:class:`~reloc.localize.QueryResult` s; their results file is ``reloc.results``
(``localize_correspondences_to_file``).
"""
from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from presist.persistence.jsonl import read_jsonl_objects

from .localize import (
    LocalizeConfig,
    LocalizeError,
    Localizer,
    QueryResult,
    query_intrinsics,
    require_queries,
    select_queries,
)

if TYPE_CHECKING:
    from presist.mapping.dataset import Dataset, ImageRecord
    from presist.mapping.persistent_map import PersistentMap

PIXELS = ("opencv", "colmap")


class CorrespondenceError(LocalizeError):
    pass


# ----------------------------------------------------------------------------- the pruning API


@dataclass
class FilteredCorrespondences:
    keep: np.ndarray  # (K,) bool: survival >= threshold
    survival: np.ndarray  # (K,) float64 P(point still there at t)

    @property
    def n_kept(self) -> int:
        return int(self.keep.sum())


def filter_correspondences(
    pmap: PersistentMap, points2D: np.ndarray, point3D_ids: np.ndarray, t: float, threshold: float = 0.25
) -> FilteredCorrespondences:
    """Keep mask and survival of K correspondences (2D point, COLMAP point3D id) at query time ``t``.

    ``points2D`` is only checked against the ids (one row each); pruning depends on the 3D point.
    An id that is not in the map raises :class:`mapping.persistent_map.MapError` naming it.
    """
    ids = np.asarray(point3D_ids).reshape(-1)
    if ids.size and not np.issubdtype(ids.dtype, np.integer):
        raise CorrespondenceError(f"point3D_ids: integer COLMAP ids expected, got dtype {ids.dtype}")
    pts = np.asarray(points2D, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) != len(ids):
        raise CorrespondenceError(f"points2D: expected shape ({len(ids)}, 2) for {len(ids)} point3D ids, "
                                  f"got {pts.shape}")
    if not 0.0 <= threshold <= 1.0:
        raise CorrespondenceError(f"threshold: a survival probability in [0, 1], got {threshold}")
    s = pmap.survival_of(ids.astype(np.int64), float(t))
    return FilteredCorrespondences(s >= threshold, s)


# ----------------------------------------------------------------------------- the file


@dataclass
class QueryCorrespondences:
    image: str
    points2D: np.ndarray  # (K, 2) float64, OpenCV pixels (converted on reading)
    point3D_ids: np.ndarray  # (K,) int64
    time: float | None = None  # None: the dataset's


def _to_opencv(xy: np.ndarray, pixels: str, where: str) -> np.ndarray:
    from presist.mapping.dataset import colmap_to_opencv_px

    if pixels not in PIXELS:
        raise CorrespondenceError(f"{where}: pixels: {pixels!r}, expected one of {PIXELS}")
    return colmap_to_opencv_px(xy) if pixels == "colmap" else np.asarray(xy, dtype=np.float64)


def _check(where: str, pts: np.ndarray, ids: np.ndarray) -> None:
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise CorrespondenceError(f"{where}: points2D: expected a list of [x, y], got shape {pts.shape}")
    if len(pts) != len(ids):
        raise CorrespondenceError(f"{where}: {len(pts)} points2D but {len(ids)} point3D_ids (one each)")
    if not np.isfinite(pts).all():
        raise CorrespondenceError(f"{where}: points2D: not all finite")


def read_correspondences(path: str | os.PathLike) -> dict[str, QueryCorrespondences]:
    """Image name -> correspondences from a JSONL or npz file (see the module docstring)."""
    p = Path(path)
    if not p.is_file():
        raise CorrespondenceError(f"{p}: no such correspondences file")
    out: dict[str, QueryCorrespondences] = {}
    if p.suffix.lower() == ".npz":
        try:
            z = np.load(p, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise CorrespondenceError(f"{p}: not a readable npz without pickles ({e})") from None
        with z:
            need = [k for k in ("images", "offsets", "points2D", "point3D_ids") if k not in z.files]
            if need:
                raise CorrespondenceError(f"{p}: missing arrays {need} (have {sorted(z.files)})")
            images = [str(s) for s in z["images"].reshape(-1)]
            off = z["offsets"].astype(np.int64).reshape(-1)
            pts, ids = z["points2D"].astype(np.float64), z["point3D_ids"]
            times = z["times"].astype(np.float64).reshape(-1) if "times" in z.files else None
            pixels = str(z["pixels"]) if "pixels" in z.files else "opencv"
        if not np.issubdtype(ids.dtype, np.integer):
            raise CorrespondenceError(f"{p}: point3D_ids: integer ids expected, got {ids.dtype}")
        if len(off) != len(images) + 1 or off[0] != 0 or np.any(np.diff(off) < 0) or off[-1] != len(ids):
            raise CorrespondenceError(f"{p}: offsets: need {len(images) + 1} non-decreasing values from 0 to "
                                      f"{len(ids)} (len(point3D_ids))")
        if times is not None and len(times) != len(images):
            raise CorrespondenceError(f"{p}: times has {len(times)} values for {len(images)} images")
        _check(str(p), pts, ids)
        pts = _to_opencv(pts, pixels, str(p))
        for q, name in enumerate(images):
            if name in out:
                raise CorrespondenceError(f"{p}: images[{q}] {name!r} listed twice")
            sl = slice(off[q], off[q + 1])
            t = None if times is None or not np.isfinite(times[q]) else float(times[q])
            out[name] = QueryCorrespondences(name, pts[sl], ids[sl].astype(np.int64), t)
        return out
    problems: list[str] = []
    rows = read_jsonl_objects(p, str(p), problems)
    if problems:
        raise CorrespondenceError("; ".join(problems))
    for i, row in rows:
        where = f"{p}:{i}"
        unknown = sorted(set(row) - {"image", "time", "points2D", "point3D_ids", "pixels"})
        if unknown:
            raise CorrespondenceError(f"{where}: unknown fields {unknown} (image, time, points2D, point3D_ids, pixels)")
        name = row.get("image")
        if not isinstance(name, str) or not name:
            raise CorrespondenceError(f"{where}: image: missing or not a string")
        if name in out:
            raise CorrespondenceError(f"{where}: image {name!r} listed twice")
        ids_raw = row.get("point3D_ids")
        if not isinstance(ids_raw, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in ids_raw):
            raise CorrespondenceError(f"{where}: point3D_ids: a list of integer COLMAP point3D ids expected")
        try:
            pts = np.asarray(row.get("points2D"), dtype=np.float64).reshape(-1, 2) if ids_raw else np.zeros((0, 2))
        except (TypeError, ValueError):
            raise CorrespondenceError(f"{where}: points2D: a list of [x, y] numbers expected") from None
        ids = np.asarray(ids_raw, dtype=np.int64)
        _check(where, pts, ids)
        t = row.get("time")
        if t is not None and (not isinstance(t, (int, float)) or isinstance(t, bool) or not np.isfinite(t)):
            raise CorrespondenceError(f"{where}: time: seconds (a finite number) or absent, got {t!r}")
        out[name] = QueryCorrespondences(name, _to_opencv(pts, row.get("pixels", "opencv"), where), ids,
                                         None if t is None else float(t))
    return out


def write_correspondences(path: str | os.PathLike, queries: Iterable[QueryCorrespondences]) -> Path:
    """Write JSONL or npz (by suffix) atomically, OpenCV pixels."""
    from presist.persistence.atomic import atomic_write_bytes, atomic_write_text

    p = Path(path)
    qs = list(queries)
    if p.suffix.lower() == ".npz":
        import io

        buf = io.BytesIO()
        off = np.concatenate([[0], np.cumsum([len(q.point3D_ids) for q in qs])]).astype(np.int64)
        np.savez(buf, images=np.array([q.image for q in qs], dtype=str), offsets=off,
                 points2D=np.concatenate([q.points2D for q in qs]) if qs else np.zeros((0, 2)),
                 point3D_ids=np.concatenate([q.point3D_ids for q in qs]).astype(np.int64) if qs else np.zeros(0, np.int64),
                 times=np.array([np.nan if q.time is None else q.time for q in qs], dtype=np.float64),
                 pixels=np.array("opencv"))
        atomic_write_bytes(p, buf.getvalue())
    else:
        lines = []
        for q in qs:
            d: dict[str, Any] = {"image": q.image}
            if q.time is not None:
                d["time"] = float(q.time)
            # repr-exact floats: a round trip gives the same RANSAC input
            d.update(points2D=np.asarray(q.points2D, dtype=np.float64).tolist(),
                     point3D_ids=np.asarray(q.point3D_ids, dtype=np.int64).tolist(), pixels="opencv")
            lines.append(json.dumps(d) + "\n")
        atomic_write_text(p, "".join(lines))
    return p


# ----------------------------------------------------------------------------- localizing


class CorrespondenceLocalizer(Localizer):
    """The Localizer's pruning -> RANSAC -> refinement -> evaluation path on given 2D–3D matches."""

    def localize_correspondences(self, ds: Dataset, im: ImageRecord, corr: QueryCorrespondences) -> QueryResult:
        if corr.time is not None and corr.time != im.time:
            im = dataclasses.replace(im, time=float(corr.time))
        rows = self.pmap.rows_of(corr.point3D_ids)  # unknown ids: MapError naming them
        K, dist, size = query_intrinsics(self.pmap, ds, im)
        # The given matches replace descriptor matching (pruned after, as they come).
        return self.localize_features(im, corr.points2D, None, K, dist, size, given_rows=rows)


def correspondence_method(conf: LocalizeConfig) -> LocalizeConfig:
    """Default label '<method>+corr', so a results file can hold both the SIFT and the given-match runs."""
    return conf if conf.name else dataclasses.replace(conf, name=f"{conf.method}+corr")


def correspondence_queries(dataset: Dataset, correspondences: Mapping[str, QueryCorrespondences],
                           images: Iterable[str] | None = None) -> list[ImageRecord]:
    """The queries of a correspondences run in time order: the file's images (any role: a query
    dataset may list them as map images too), or the dataset's query ``images``."""
    if images is not None:
        return select_queries(dataset, images)
    names = list(correspondences)
    known = {im.name: im for im in dataset.images}
    missing = [n for n in names if n not in known]
    if missing:
        raise CorrespondenceError(f"{len(missing)} image(s) of the correspondences are not in "
                                  f"{dataset.root / 'images.jsonl'}, e.g. {missing[:5]} (it gives their "
                                  "camera and time)")
    return sorted((known[n] for n in names), key=lambda im: (im.time, im.name))


def localize_correspondences(
    pmap: PersistentMap,
    dataset: Dataset,
    correspondences: Mapping[str, QueryCorrespondences],
    conf: LocalizeConfig | dict[str, Any] | None = None,
    images: Iterable[str] | None = None,
    skip: set[str] | None = None,
    on_result: Callable[[QueryResult], None] | None = None,
    progress: bool | None = None,
) -> list[QueryResult]:
    """One result per query image of the file (or ``images``); a query without correspondences in
    the file is reported as not localized (0 matches), never dropped."""
    from tqdm import tqdm

    loc = CorrespondenceLocalizer(pmap, conf)
    queries = [im for im in correspondence_queries(dataset, correspondences, images) if not skip or im.name not in skip]
    out = []
    disable = None if progress is None else not progress
    for im in tqdm(queries, desc=f"localize [{loc.conf.method}]", unit="img", disable=disable):
        corr = correspondences.get(im.name) or QueryCorrespondences(im.name, np.zeros((0, 2)), np.zeros(0, np.int64))
        res = loc.localize_correspondences(dataset, im, corr)
        out.append(res)
        if on_result is not None:
            on_result(res)
    return out


def load_input(pmap: PersistentMap, dataset: Dataset, correspondences: str | os.PathLike | None = None,
               hloc: tuple[str, str, str] | None = None,
               images: Iterable[str] | None = None) -> dict[str, QueryCorrespondences]:
    """The correspondences from a file, or built from hloc's features.h5, matches.h5 and pairs file."""
    if (correspondences is None) == (hloc is None):
        raise CorrespondenceError("give --correspondences FILE or --hloc FEATURES_H5 MATCHES_H5 PAIRS (one of them)")
    if correspondences is not None:
        return read_correspondences(correspondences)
    from presist.mapping.hloc_io import correspondences_from_hloc

    feats, matches, pairs = hloc
    names = [im.name for im in require_queries(dataset, images)]
    got = correspondences_from_hloc(pmap.reconstruction, feats, matches, pairs, queries=names)
    return {n: QueryCorrespondences(n, pts, ids) for n, (pts, ids) in got.items()}


def export_matches(
    pmap: PersistentMap,
    dataset: Dataset,
    out: str | os.PathLike,
    conf: LocalizeConfig | dict[str, Any] | None = None,
    images: Iterable[str] | None = None,
    feature_cache: str | os.PathLike | None = None,
) -> Path:
    """The localizer's own SIFT 2D–3D matches (before pruning) of the query images, as a
    correspondences file: fed back with ``--correspondences`` it gives ``presist localize``'s results.
    ``feature_cache``: the query SIFT cache of a localize run (same features, no re-extraction)."""
    from presist.mapping.features import descriptors_to_float
    from presist.mapping.sfm import quiet_colmap

    quiet_colmap(False)  # COLMAP's SIFT logs at INFO, as presist localize keeps them quiet
    loc = Localizer(pmap, conf, feature_cache)
    qs = []
    for im in select_queries(dataset, images):
        kp, desc = loc.features(dataset, im.name)
        m = loc.map_matcher.match_whole(descriptors_to_float(desc))
        qs.append(QueryCorrespondences(im.name, kp[m.query_idx], np.asarray(pmap.point_ids)[m.map_idx], None))
    return write_correspondences(out, qs)
