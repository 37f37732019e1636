"""The SLAM run's front-end: each frame's landmark observations from the query path.

Per frame (in time order) the query path (``reloc.localize.Localizer``, with survival pruning
**off**: gating is the back-end's job here) extracts SIFT with the map's settings, matches it to the
map's points (the landmarks: each is a SIFT track of the map walk, its descriptor the track's mean)
and runs EPnP RANSAC; the frame's observations are the RANSAC inliers (geometrically verified
associations, as a SLAM tracking thread hands to its back-end), their keypoints undistorted to the
pinhole ``K``. The PnP pose is the frame's initial estimate in the smoother. Keypoints and
descriptors are kept for the evidence loop's search after the pose.
"""
from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from presist.mapping.dataset import Dataset, ImageRecord
    from presist.mapping.persistent_map import PersistentMap


@dataclass
class FrameObservations:
    """One frame as the front-end saw it."""

    image: ImageRecord
    keypoints: np.ndarray  # (M, 2) OpenCV pixels, all of the frame's keypoints
    descriptors: np.ndarray | None  # (M, D) unit-L2 float32
    rows: np.ndarray  # (n,) map rows (landmarks) of the PnP inliers
    inlier_keypoints: np.ndarray  # (n, 2) their keypoints, OpenCV pixels (distorted, as detected)
    uv: np.ndarray  # (n, 2) the same undistorted to the pinhole K (the smoother's measurements)
    K: np.ndarray
    dist: np.ndarray | None
    size: tuple[int, int]
    cam_from_map: np.ndarray | None  # the PnP pose (None: not localized)
    n_matches: int
    time_s: float  # features + matching + RANSAC

    @property
    def localized(self) -> bool:
        return self.cam_from_map is not None


def undistort_pixels(uv: np.ndarray, K: np.ndarray, dist: np.ndarray | None) -> np.ndarray:
    """OpenCV pixels of a distorted camera -> pixels of the pinhole with the same K."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if dist is None or not np.any(np.asarray(dist) != 0) or uv.size == 0:
        return uv.copy()
    import cv2

    return cv2.undistortPoints(uv.reshape(-1, 1, 2), np.asarray(K, np.float64), np.asarray(dist, np.float64),
                               P=np.asarray(K, np.float64)).reshape(-1, 2)


def observe_frames(pmap: PersistentMap, ds: Dataset, images: Sequence[ImageRecord],
                   localize: dict[str, Any] | None = None, feature_cache: str | os.PathLike | None = None,
                   progress: Callable[[int, int, FrameObservations], None] | None = None) -> list[FrameObservations]:
    """Front-end observations of ``images`` (run order); ``localize``: LocalizeConfig overrides
    (pruning stays off)."""
    from presist.reloc.localize import LocalizeConfig, Localizer, query_intrinsics

    conf = LocalizeConfig.from_dict({**(localize or {}), "prune": {"enabled": False}})
    loc = Localizer(pmap, conf, feature_cache=feature_cache)
    out: list[FrameObservations] = []
    for k, im in enumerate(images):
        t0 = time.perf_counter()
        res = loc.localize_one(ds, im)
        K, dist, size = query_intrinsics(pmap, ds, im)
        kp_in = res.inlier_keypoints if res.success else np.zeros((0, 2))
        rows = res.inlier_rows if res.success else np.zeros(0, dtype=np.int64)
        fo = FrameObservations(im, np.asarray(res.keypoints, dtype=np.float64)[:, :2], res.descriptors,
                               np.asarray(rows, dtype=np.int64), kp_in, undistort_pixels(kp_in, K, dist), K, dist, size,
                               res.cam_from_map if res.success else None, res.n_matches, time.perf_counter() - t0)
        out.append(fo)
        if progress is not None:
            progress(k, len(images), fo)
    return out
