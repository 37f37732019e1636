"""hloc's localization loop pieces (``hloc.localize_sfm``, v1.5), for when hloc is not installed.

hloc is not on PyPI, so presist never depends on it. These three follow hloc v1.5's
``QueryLocalizer``, ``pose_from_cluster`` and ``do_covisibility_clustering`` step for step, on
presist's h5 reader (:mod:`mapping.hloc_io`): the same correspondences in the same order (query
keypoints read in their stored dtype, +0.5 in it, as hloc does), the same config handling, the
same failure on a pair missing from matches.h5 (``ValueError: ... Could not find pair ...``).
:func:`reloc.hloc.localize_sfm` uses hloc's own functions when hloc is importable and these
otherwise; ``tests/reloc/test_hloc.py`` checks they give hloc's results when it is installed.
"""
from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import pycolmap

logger = logging.getLogger("presist.hloc")


class QueryLocalizer:
    """hloc's ``QueryLocalizer``: pycolmap's LO-RANSAC + refinement on the given 2D–3D entries,
    with ``config["estimation"]`` / ``config["refinement"]`` as pycolmap's options."""

    def __init__(self, reconstruction: pycolmap.Reconstruction, config: dict[str, Any] | None = None):
        self.reconstruction = reconstruction
        self.config = config or {}

    def localize(self, points2D_all: np.ndarray, points2D_idxs: Sequence[int], points3D_id: Sequence[int],
                 query_camera: pycolmap.Camera) -> dict[str, Any] | None:
        import pycolmap

        points2D = points2D_all[points2D_idxs]
        points3D = [self.reconstruction.points3D[j].xyz for j in points3D_id]
        if points2D.shape[0] == 0:
            return None
        return pycolmap.estimate_and_refine_absolute_pose(
            points2D, points3D, query_camera,
            estimation_options=self.config.get("estimation", {}),
            refinement_options=self.config.get("refinement", {}),
        )


def covisibility_clusters(frame_ids: Sequence[int], reconstruction: pycolmap.Reconstruction) -> list[list[int]]:
    """hloc's ``do_covisibility_clustering``: connected components of the retrieved images under
    co-observation of a 3D point, largest first."""
    wanted = set(frame_ids)
    clusters: list[list[int]] = []
    visited: set[int] = set()
    for frame_id in frame_ids:
        if frame_id in visited:
            continue
        clusters.append([])
        queue = {frame_id}
        while queue:
            f = queue.pop()
            if f in visited:
                continue
            visited.add(f)
            clusters[-1].append(f)
            connected = {obs.image_id for p2D in reconstruction.images[f].points2D if p2D.has_point3D()
                         for obs in reconstruction.points3D[p2D.point3D_id].track.elements}
            queue |= (connected & wanted) - visited
    return sorted(clusters, key=len, reverse=True)


def pose_from_cluster(localizer: QueryLocalizer, qname: str, query_camera: pycolmap.Camera, db_ids: Sequence[int],
                      features_path: str | os.PathLike, matches_path: str | os.PathLike,
                      **kwargs: Any) -> tuple[dict[str, Any] | None, dict[str, Any]]:
    """hloc's ``pose_from_cluster``: every distinct (query keypoint, 3D point) reached through a
    matched keypoint of the ``db_ids`` images goes to ``localizer.localize`` (``kwargs`` with it);
    returns (its result with ``"camera"``, hloc's per-query log). ``localizer``: this module's or
    hloc's QueryLocalizer, or a subclass (``reloc.hloc.make_persistence_localizer``)."""
    from presist.mapping.hloc_io import HlocFeatures, HlocMatches, point3D_ids_per_keypoint

    with HlocFeatures(features_path) as f:
        kpq = f.keypoints(qname, dtype=None).copy()
    kpq += 0.5  # COLMAP coordinates, in the stored dtype as hloc adds it

    kp_idx_to_3D: dict[int, list[int]] = {}
    kp_idx_to_3D_to_db: dict[int, dict[int, list[int]]] = {}
    num_matches = 0
    with HlocMatches(matches_path) as mf:
        for i, db_id in enumerate(db_ids):
            image = localizer.reconstruction.images[db_id]
            if image.num_points3D == 0:
                logger.debug(f"No 3D points found for {image.name}.")
                continue
            points3D_ids = point3D_ids_per_keypoint(image)
            matches = mf.matches(qname, image.name)  # a missing pair: "Could not find pair", as hloc
            matches = matches[points3D_ids[matches[:, 1]] != -1]
            num_matches += len(matches)
            for idx, m in matches.tolist():
                id_3D = int(points3D_ids[m])
                kp_idx_to_3D_to_db.setdefault(idx, {}).setdefault(id_3D, []).append(i)
                if id_3D not in kp_idx_to_3D.setdefault(idx, []):  # avoid duplicate observations
                    kp_idx_to_3D[idx].append(id_3D)

    idxs = list(kp_idx_to_3D)
    mkp_idxs = [i for i in idxs for _ in kp_idx_to_3D[i]]
    mp3d_ids = [j for i in idxs for j in kp_idx_to_3D[i]]
    ret = localizer.localize(kpq, mkp_idxs, mp3d_ids, query_camera, **kwargs)
    if ret is not None:
        ret["camera"] = query_camera
    mkp_to_3D_to_db = [(j, kp_idx_to_3D_to_db[i][j]) for i in idxs for j in kp_idx_to_3D[i]]
    log = {
        "db": list(db_ids),
        "PnP_ret": ret,
        "keypoints_query": kpq[mkp_idxs],
        "points3D_ids": mp3d_ids,
        "points3D_xyz": None,  # as hloc: not logged (file size)
        "num_matches": num_matches,
        "keypoint_index_to_db": (mkp_idxs, mkp_to_3D_to_db),
    }
    return ret, log
