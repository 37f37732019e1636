"""Extend a map with a later session's walk: ``presist extend MAPDIR DATASET --session NAME --out NEWMAP``.

The session's map images are registered into the map's existing model, new points are triangulated
from what the map does not hold yet, and what the session saw of the old points goes into their
filters. The old model is never re-optimized (unless ``readjust`` asks for it, step 7): old
images, old points (ids, positions, tracks, priors, descriptors) stay as they are and only gain observations, so every id, log and result that
refers to the map keeps its meaning.

Per session image (in time order), with the map's SIFT options (features cached in NEWMAP.work):

1. **Pose.** With odometry (``DATASET/odometry.jsonl`` covers the session; the odometry-seeded path)
   each camera starts at its odometry pose, taken into the map frame by the Sim3 of the map's own
   images' odometry poses to their model poses (or, when the map's images have none, by the Sim3 of
   the session's registered images). Its features are matched to the map points in its view (ratio
   test among them, then within ``prior_radius_px`` of where the prior pose projects them), and
   COLMAP's absolute-pose LO-RANSAC + refinement (``pycolmap.estimate_and_refine_absolute_pose``)
   gives the pose. Without odometry the features are matched against every map point (the
   registration step of incremental mapping from an existing model, without its global bundle
   adjustment). An image with fewer than ``min_inliers`` inliers keeps its odometry pose (refined
   in step 4) or, without odometry, is not registered.
2. **Old points seen.** Every old point that projects within ``guided_radius_px`` of a keypoint
   whose descriptor is within ``guided_max_distance`` of the point's is observed there (each
   keypoint at most once, the nearest descriptor first).
3. **New points** where the map no longer explains the image: the keypoints farther than
   ``cover_radius_px`` from every old point observed in that image (a changed shelf, a new display,
   a part of the store the map never saw; elsewhere the old points suffice, and adding every
   re-detected feature would grow the map by most of a fresh map per walk) are matched between session images (sequential neighbours and
   the nearest cameras looking the same way): mutual nearest neighbours with the ratio test whose
   epipolar error under the poses is below ``epipolar_px``; matches join into tracks (a track that
   meets an image twice is dropped) and each track is triangulated with COLMAP's robust
   multi-view triangulation (``pycolmap.estimate_triangulation``, ``min_tri_angle_deg``); a point
   is kept with ``min_track_length`` (3) or more views after step 4.
4. **Bundle adjustment** (GTSAM) of the session's poses and new points, the old points fixed (they
   are the map's frame), with each image's odometry pose as a prior when there is odometry; then
   step 2 again at the refined poses, and observations reprojecting beyond ``max_error_px`` dropped.
5. **Evidence.** The old points observed in step 2 are detections; old points the image should
   have seen (``mapping.visibility``: in view, a comparable map view, not occluded) but did not
   observe are misses. ``evidence="calibrated"`` (default): each look has the likelihoods of the
   map's detection model (``persistence.detection_model.DetectionModel``, the query side's:
   P_M by viewing angle and scale, P_F; :func:`walk_rates`), and the
   session's looks at a point fold into one observation at its last look with the model's
   session correlation (``persistence.filter.fold_session_looks``). ``"fixed"``: every look
   independent at ``p_miss`` / ``p_miss_unseen`` / ``p_false``, the multi-session rule of
   ``presist map`` (``visibility.multi_session_bank``).
6. **New points' priors** come from the session's masks by ``presist map``'s association rule
   (``mapping.association``; a priors file for the session's masks, else the background prior);
   their filters start at their first observation with one detection per observation time, their
   descriptors are the mean of their track's, and they get ids above every id the map (and its
   archive) ever used.

7. **Re-adjustment** (``readjust``, off by default): every image and every point of the new model,
   old ones included, bundle-adjusted with each image's odometry pose as a prior
   (:func:`readjust_model`), every point id, track and row kept, and the map's Sim3 re-fitted.

NEWMAP is written atomically through ``PersistentMap.save`` (with the map's archive, if any);
MAPDIR is only read. A rerun after a kill resumes from the cached features and writes the same
NEWMAP. Refused with a clear error: a session already in the map, a session that starts before the
map's newest observation (filters take evidence in time order), an image whose camera the map does
not hold and whose intrinsics the dataset does not give, a map without SIFT descriptors.
"""
from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import numpy as np

from presist.mapping.dataset import Dataset, ImageRecord, as_dataset, colmap_to_opencv_px, opencv_to_colmap_px
from presist.mapping.point_priors import P_MISS_UNSEEN, PriorConfig
from presist.persistence.detection_model import RATE_HI, RATE_LO, DetectionModel, EvidenceError
from presist.persistence.filter import fold_session_looks

if TYPE_CHECKING:
    import pycolmap

    from presist.mapping.archive import PointArchive
    from presist.mapping.sim3 import Sim3
    from presist.persistence.filter import FilterBank


class ExtendError(ValueError):
    pass


class MaintainedMap(Protocol):
    """What extend and compact read of a map (``mapping.persistent_map.PersistentMap``, which imports
    this stage for its ``extend`` / ``compact`` methods, so it is named here by its shape)."""

    root: Path
    reconstruction: pycolmap.Reconstruction
    point_ids: np.ndarray
    xyz: np.ndarray
    q25: np.ndarray
    q75: np.ndarray
    k: np.ndarray
    lam: np.ndarray
    t0: np.ndarray
    votes: np.ndarray
    bank: FilterBank
    descriptors: np.ndarray | None
    sim3: Sim3 | None
    meta: dict[str, Any]
    archive: PointArchive | None

    def __len__(self) -> int: ...
    def rows_of(self, point3D_ids: np.ndarray | list[int]) -> np.ndarray: ...
    def unit_descriptors(self) -> np.ndarray | None: ...
    def camera_for(self, camera_id: str) -> pycolmap.Camera | None: ...
    def camera_ids(self) -> dict[str, int]: ...
    def save(self, root: str | os.PathLike | None = None) -> Path: ...


@dataclass
class ExtendConfig(PriorConfig):
    """How a session is registered and what its evidence weighs (defaults: ``presist map``'s priors
    and filter rates; see the module doc for each step)."""

    _error: ClassVar[type[Exception]] = ExtendError
    _what: ClassVar[str] = "extend option"

    p_miss_unseen: float = P_MISS_UNSEEN  # a session image that should have seen an old point and did not
    odometry: str = "auto"  # auto: use DATASET/odometry.jsonl when it covers the session; off: ignore it
    # Keyframes: register every N-th map image of the session (in time order; 1: all). A daily walk
    # sees each shelf from several frames a few decimetres apart; one or two of them keep the map
    # current, and each image costs its SIFT (the largest share of an extend).
    every: int = 1
    ratio: float = 0.8  # Lowe ratio, 2D-3D and 2D-2D matching
    prior_radius_px: float = 48.0  # with a prior pose: 2D-3D matches within this of the projection
    ransac_max_error_px: float = 6.0  # absolute-pose LO-RANSAC inlier threshold
    min_inliers: int = 15  # fewer: the image is not registered by its features
    guided_radius_px: float = 4.0  # old point observed at a keypoint this close to its projection
    guided_max_distance: float = 0.6  # and this close in (unit-L2) descriptor distance
    # New points only where the map no longer explains the image: a keypoint within this of an old
    # point observed in the same image is not triangulated (0: every unobserved keypoint is).
    cover_radius_px: float = 16.0
    max_error_px: float = 4.0  # observations reprojecting farther are dropped after the adjustment
    pair_neighbours: int = 3  # new points: each image with its next N in time
    spatial_neighbours: int = 3  # and its N nearest cameras looking within spatial_max_angle_deg
    spatial_max_angle_deg: float = 60.0
    epipolar_px: float = 2.0
    min_tri_angle_deg: float = 1.5
    # A new point needs this many session images: one matched in two views only is kept by no
    # third, and most such points are wrong (repeated products along the shelf match along the
    # epipolar line of a walk parallel to it; on the long store 17 % of query matches to such
    # points were RANSAC inliers against 87 % for >= 10 views). ORB-SLAM culls a new map point
    # that fewer than three keyframes observe, for the same reason.
    min_track_length: int = 3
    # How the session's looks at the old points enter their filters. "calibrated": each look
    # (a detection or a miss of the guided search) with the likelihoods of the map's detection
    # model (map.json detection_model, else the built-in calibration of presist calibrate: P_M by
    # viewing angle and scale, P_F of finding a departed point's descriptor near its projection),
    # and a session's looks at one point folded as correlated (the model's session_rho), like a
    # query session in the evidence log (reloc.evidence.fold). "fixed": every look independent
    # with p_miss / p_miss_unseen / p_false (P_F 0.05: about a quarter of the measured rate).
    evidence: str = "calibrated"
    ba_iterations: int = 10
    # Step 7 (off by default): after the session, bundle-adjust the WHOLE model -- every image and
    # every point, old ones included -- with each image's odometry pose as a prior (rotation
    # included; mapping.odometry_ba, GTSAM), every point id kept, and re-fit the map's Sim3. The
    # old model is otherwise never re-optimized, so a day-0 map whose geometry is off stays off.
    # It needs DATASET/odometry.jsonl for every image of the map, all in one frame.
    readjust: bool = False
    readjust_iterations: int = 20
    seed: int = 0
    visibility: dict[str, Any] = field(default_factory=dict)  # mapping.visibility.VisibilityConfig overrides

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_rates("p_miss_unseen")
        if self.evidence not in ("calibrated", "fixed"):
            raise ExtendError(f"evidence: choose calibrated or fixed, got {self.evidence!r}")
        if int(self.min_track_length) != self.min_track_length or self.min_track_length < 2:
            raise ExtendError(f"min_track_length: a whole number >= 2 (views of a new point), got {self.min_track_length}")
        if self.odometry not in ("auto", "off"):
            raise ExtendError(f"odometry: choose auto or off, got {self.odometry!r}")
        if not 0 < self.ratio <= 1:
            raise ExtendError(f"ratio: must be in (0, 1], got {self.ratio}")
        for name in ("prior_radius_px", "ransac_max_error_px", "guided_radius_px", "guided_max_distance",
                     "max_error_px", "epipolar_px"):
            if not getattr(self, name) > 0:
                raise ExtendError(f"{name}: must be > 0, got {getattr(self, name)}")
        if int(self.every) != self.every or self.every < 1:
            raise ExtendError(f"every: a whole number >= 1 (every N-th image), got {self.every}")
        if self.min_inliers < 4:
            raise ExtendError(f"min_inliers: need at least 4 (a pose), got {self.min_inliers}")
        if int(self.readjust_iterations) != self.readjust_iterations or self.readjust_iterations < 1:
            raise ExtendError(f"readjust_iterations: a whole number >= 1, got {self.readjust_iterations}")


@dataclass
class SessionImage:
    """One session image during registration."""

    record: ImageRecord
    camera: pycolmap.Camera  # COLMAP convention
    camera_key: str  # dataset camera id
    kp: np.ndarray  # (M, 2) OpenCV pixels
    desc: np.ndarray  # (M, 128) uint8
    unit: np.ndarray  # (M, 128) float32 unit-L2
    prior: np.ndarray | None = None  # cam_from_map from odometry
    pose: np.ndarray | None = None  # cam_from_map (3x4)
    how: str = "failed"  # features | odometry | failed
    inliers: int = 0
    old_kp: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # keypoints on old points
    old_rows: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # their map rows


def walk_rates(pmap: MaintainedMap) -> tuple[DetectionModel, float, float, str]:
    """(the map's detection model, P_F, the session correlation, where the model came from) for a
    walk's looks at old points (the guided search of step 2: a keypoint with a close descriptor near
    the projection, the query side's search after the pose, so the same calibration): the map's
    ``map.json`` ``detection_model`` over the built-in calibration (``DetectionModel.of_map``);
    P_M comes from ``DetectionModel.p_miss_at`` by viewing angle and scale to the nearest map view.
    The rates are clipped as the evidence log clips them; a model without a measured correlation
    folds a session's looks as one observation (rho 1), as the log's session fold does."""
    try:
        model = DetectionModel.of_map(pmap)
    except EvidenceError as e:
        raise ExtendError(f"{e} (write it with presist calibrate)") from None
    source = "map.json detection_model" if isinstance(pmap.meta.get("detection_model"), dict) else "built-in calibration"
    rho = 1.0 if model.session_rho is None else float(np.clip(float(model.session_rho), 0.0, 1.0))
    return model, float(np.clip(float(model.p_false), RATE_LO, RATE_HI)), rho, source


# ----------------------------------------------------------------------------- checks


def session_images(ds: Dataset, session: str) -> list[ImageRecord]:
    """The session's map images in time order; errors name the dataset and the fix."""
    ims = [im for im in ds.images if im.session == session]
    if not ims:
        have = ds.sessions
        raise ExtendError(f"{ds.root / 'images.jsonl'}: no images in session {session!r} "
                          f"(sessions: {', '.join(have[:10])}{', ...' if len(have) > 10 else ''})")
    maps = sorted((im for im in ims if im.role == "map"), key=lambda r: (r.time, r.name))
    if not maps:
        raise ExtendError(f"{ds.root / 'images.jsonl'}: session {session!r} has no images with role 'map' "
                          f"({len(ims)} with role {ims[0].role!r}); extend registers a session's map images")
    return maps


def newest_observation(pmap: MaintainedMap) -> float:
    """The latest time the map holds evidence of: its filters' last observations and its map time."""
    last = float(np.max(np.asarray(pmap.bank.last_time), initial=-np.inf))
    return max(last, float(pmap.meta.get("map_time", -np.inf)))


def check_session(pmap: MaintainedMap, ds: Dataset, session: str, images: Sequence[ImageRecord]) -> None:
    """Refuse what would corrupt the map: a session already in it, one older than its newest
    observation, an image whose camera is unknown, a map without SIFT descriptors."""
    where = pmap.root
    in_map = set(pmap.meta.get("sessions") or [])
    names = {im.name for im in pmap.reconstruction.images.values()}
    dup = [im.name for im in images if im.name in names]
    if session in in_map or dup:
        raise ExtendError(f"{where}: session {session!r} is already in the map ({len(dup)} of its images are "
                          "registered); extend it with a session it does not hold")
    newest = newest_observation(pmap)
    t_first = float(images[0].time)
    if t_first < newest:
        raise ExtendError(
            f"{ds.root / 'images.jsonl'}: session {session!r} starts at t={t_first:g} s, before the map's newest "
            f"observation (t={newest:g} s): the filters take evidence in time order; extend a map with its "
            "sessions in time order (an older session goes into a map built with presist map --session)")
    for im in images:
        if pmap.camera_for(im.camera) is not None:
            continue
        cam = ds.cameras.get(im.camera)
        if cam is None or cam.params is None:
            why = "is not in cameras.json" if cam is None else "has unknown intrinsics (params null) in cameras.json"
            raise ExtendError(
                f"{ds.root / 'images.jsonl'}: image {im.name!r} has camera {im.camera!r}, which the map does not "
                f"hold ({', '.join(pmap.camera_ids()) or 'no dataset cameras'}) and {why}: extend cannot calibrate "
                "a camera; give its intrinsics in cameras.json (or map the session with presist map)")
    if pmap.descriptors is None:
        raise ExtendError(f"{where}: the map has no descriptors (attached without --database / --hloc-features): "
                          "extend registers images by matching their SIFT features to the map's points")
    kind = str((pmap.meta.get("descriptors") or {}).get("kind", ""))
    if pmap.descriptors.shape[1] != 128 or "hloc" in kind:
        raise ExtendError(f"{where}: the map's descriptors are {kind or pmap.descriptors.shape[1]} "
                          "(not SIFT): extend matches SIFT features; attach the model with --database")


# ----------------------------------------------------------------------------- features


def _camera(pmap: MaintainedMap, ds: Dataset, camera_key: str) -> pycolmap.Camera:
    import pycolmap

    from presist.mapping.sfm import colmap_params

    cam = pmap.camera_for(camera_key)
    if cam is not None:
        return cam
    c = ds.cameras[camera_key]
    return pycolmap.Camera(model=c.model, width=c.width, height=c.height, params=colmap_params(c))


def session_features(ds: Dataset, images: Sequence[ImageRecord], work: Path, sift: Mapping[str, Any] | None,
                     log: Callable[[str], None] = print) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """SIFT of every session image with the map's options, cached in ``work/features`` (a rerun
    reuses them; each file written atomically)."""
    from tqdm import tqdm

    from presist.mapping.features import extract_sift, load_gray, resolve_conf
    from presist.persistence.atomic import atomic_open, atomic_write_text

    conf = resolve_conf(sift)
    d = work / "features"
    d.mkdir(parents=True, exist_ok=True)
    stamp = d / "sift.json"
    want = json.dumps(conf, sort_keys=True)
    if stamp.exists() and stamp.read_text().strip() != want:
        raise ExtendError(f"{d}: holds features of other SIFT options; delete {work} or choose another work dir")
    atomic_write_text(stamp, want + "\n")
    out = {}
    todo = [im for im in images if not (d / f"{im.name}.npz").exists()]
    if len(todo) < len(images):
        log(f"extend: features of {len(images) - len(todo)}/{len(images)} images already in {d}")
    for im in tqdm(images, desc="extend SIFT", unit="img", disable=None, leave=False):
        p = d / f"{im.name}.npz"
        if not p.exists():
            kp, desc = extract_sift(load_gray(ds.image_path(im.name)), conf)
            p.parent.mkdir(parents=True, exist_ok=True)
            with atomic_open(p, "wb") as f:
                np.savez(f, kp=kp, desc=desc)
        with np.load(p) as z:
            out[im.name] = (z["kp"].astype(np.float64), z["desc"].astype(np.uint8))
    return out


# ----------------------------------------------------------------------------- geometry helpers


def project(cam: pycolmap.Camera, P: np.ndarray, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(uv OpenCV pixels, depth) of points under cam_from_map ``P`` (NaN uv behind the camera)."""
    Xc = xyz @ P[:, :3].T + P[:, 3]
    z = Xc[:, 2]
    uv = np.full((len(xyz), 2), np.nan)
    front = z > 1e-6
    if front.any():
        uv[front] = colmap_to_opencv_px(np.asarray(cam.img_from_cam(Xc[front]), dtype=np.float64).reshape(-1, 2))
    return uv, z


def in_view(cam: pycolmap.Camera, uv: np.ndarray, z: np.ndarray, margin: float = 0.0) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return ((z > 0.05) & (uv[:, 0] >= -0.5 + margin) & (uv[:, 1] >= -0.5 + margin)
                & (uv[:, 0] <= cam.width - 0.5 - margin) & (uv[:, 1] <= cam.height - 0.5 - margin))


def _top2(sim: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(best index, best similarity, second best similarity) along ``axis`` of a similarity matrix
    (two max passes; the matrix is restored)."""
    s = sim if axis == 1 else sim.T
    i1 = np.argmax(s, axis=1)
    rows = np.arange(s.shape[0])
    s1 = s[rows, i1].copy()
    s[rows, i1] = -np.inf
    s2 = np.max(s, axis=1)
    s[rows, i1] = s1
    return i1, s1, s2


def _ratio_ok(s1: np.ndarray, s2: np.ndarray, ratio: float) -> np.ndarray:
    """Lowe's test on unit-L2 rows: distance to the nearest < ratio x distance to the second."""
    d1 = np.sqrt(np.maximum(2.0 - 2.0 * s1, 0.0))
    d2 = np.sqrt(np.maximum(2.0 - 2.0 * s2, 0.0))
    return d1 < ratio * d2


def ratio_matches(q: np.ndarray, c: np.ndarray, ratio: float, chunk: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    """(query rows, candidate rows) of nearest neighbours passing the ratio test (unit-L2 rows)."""
    if len(q) == 0 or len(c) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    qi, ci = [], []
    for s in range(0, len(q), chunk):
        i1, s1, s2 = _top2(q[s:s + chunk] @ c.T, 1)
        ok = _ratio_ok(s1, s2, ratio)
        qi.append(np.flatnonzero(ok) + s)
        ci.append(i1[ok])
    return np.concatenate(qi).astype(np.int64), np.concatenate(ci).astype(np.int64)


def mutual_ratio_matches(a: np.ndarray, b: np.ndarray, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """(rows of a, rows of b) that are each other's nearest neighbour and pass the ratio test both ways."""
    if len(a) < 2 or len(b) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    sim = a @ b.T
    ia, sa1, sa2 = _top2(sim, 1)
    ib, sb1, sb2 = _top2(sim, 0)
    rows = np.arange(len(a))
    ok = _ratio_ok(sa1, sa2, ratio) & (ib[ia] == rows) & _ratio_ok(sb1, sb2, ratio)[ia]
    return rows[ok].astype(np.int64), ia[ok].astype(np.int64)


def _rigid(P: np.ndarray) -> pycolmap.Rigid3d:
    import pycolmap

    return pycolmap.Rigid3d(np.asarray(P, dtype=np.float64))


def register(si: SessionImage, xyz: np.ndarray, map_unit: np.ndarray, cfg: ExtendConfig) -> None:
    """Step 1 of the module doc for one image (sets ``si.pose``, ``si.how``, ``si.inliers``)."""
    import pycolmap

    cand = np.arange(len(xyz))
    if si.prior is not None:
        uv0, z0 = project(si.camera, si.prior, xyz)
        cand = np.flatnonzero(in_view(si.camera, uv0, z0, -cfg.prior_radius_px) & (z0 < 50.0))
    qi, ci = ratio_matches(si.unit, map_unit[cand], cfg.ratio)
    rows = cand[ci]
    if si.prior is not None and len(qi):
        near = np.linalg.norm(si.kp[qi] - uv0[rows], axis=1) <= cfg.prior_radius_px
        qi, rows = qi[near], rows[near]
    if len(qi) >= cfg.min_inliers:
        est = pycolmap.AbsolutePoseEstimationOptions()
        est.ransac.max_error = float(cfg.ransac_max_error_px)
        est.ransac.random_seed = int(cfg.seed)
        res = pycolmap.estimate_and_refine_absolute_pose(opencv_to_colmap_px(si.kp[qi]), xyz[rows], si.camera, est)
        if res is not None and int(res["num_inliers"]) >= cfg.min_inliers:
            si.pose = np.asarray(res["cam_from_world"].matrix(), dtype=np.float64)
            si.how, si.inliers = "features", int(res["num_inliers"])
            return
    if si.prior is not None:
        si.pose, si.how = si.prior.copy(), "odometry"


def observe_old(si: SessionImage, xyz: np.ndarray, map_unit: np.ndarray, cfg: ExtendConfig) -> None:
    """Step 2: the old points observed in ``si`` at its pose (``si.old_kp`` / ``si.old_rows``)."""
    from scipy.spatial import cKDTree

    si.old_kp, si.old_rows = np.zeros(0, np.int64), np.zeros(0, np.int64)
    if si.pose is None or len(si.kp) == 0:
        return
    uv, z = project(si.camera, si.pose, xyz)
    rows = np.flatnonzero(in_view(si.camera, uv, z))
    if rows.size == 0:
        return
    k = min(8, len(si.kp))
    dist, idx = cKDTree(si.kp).query(uv[rows], k=k, distance_upper_bound=cfg.guided_radius_px)
    dist, idx = dist.reshape(len(rows), k), idx.reshape(len(rows), k)
    pr, kk = np.nonzero(np.isfinite(dist))
    if pr.size == 0:
        return
    r, q = rows[pr], idx[pr, kk]
    d = np.sqrt(np.maximum(2.0 - 2.0 * np.einsum("ij,ij->i", map_unit[r], si.unit[q]), 0.0))
    ok = d <= cfg.guided_max_distance
    r, q, d = r[ok], q[ok], d[ok]
    # One-to-one: each point takes its closest keypoint, then each keypoint its closest point (a
    # point whose keypoint went to a closer one is not observed here).
    order = np.lexsort((q, r, d))
    r, q = r[order], q[order]
    _, first = np.unique(r, return_index=True)
    first.sort()
    r, q = r[first], q[first]
    _, first = np.unique(q, return_index=True)  # keeps the first (closest) of each keypoint
    si.old_kp, si.old_rows = q[first].astype(np.int64), r[first].astype(np.int64)


def session_pairs(imgs: Sequence[SessionImage], cfg: ExtendConfig) -> list[tuple[int, int]]:
    """Sequential neighbours and the nearest cameras looking the same way (indices into ``imgs``)."""
    posed = [i for i, s in enumerate(imgs) if s.pose is not None]
    pairs: set[tuple[int, int]] = set()
    for a, i in enumerate(posed):
        for j in posed[a + 1: a + 1 + cfg.pair_neighbours]:
            pairs.add((i, j))
    if len(posed) > 1 and cfg.spatial_neighbours > 0:
        P = np.stack([imgs[i].pose for i in posed])
        c = -np.einsum("nji,nj->ni", P[:, :, :3], P[:, :, 3])
        ax = P[:, 2, :3]
        d = np.linalg.norm(c[:, None] - c[None], axis=-1)
        d[ax @ ax.T < math.cos(math.radians(cfg.spatial_max_angle_deg))] = np.inf
        np.fill_diagonal(d, np.inf)
        for a, row in enumerate(np.argsort(d, axis=1, kind="stable")[:, :cfg.spatial_neighbours]):
            for b in row:
                if np.isfinite(d[a, b]):
                    pairs.add(tuple(sorted((posed[a], posed[int(b)]))))  # type: ignore[arg-type]
    return sorted(pairs)


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def match_pair(a: SessionImage, b: SessionImage, free_a: np.ndarray, free_b: np.ndarray,
               cfg: ExtendConfig) -> tuple[np.ndarray, np.ndarray]:
    """Keypoint indices (in a, in b) of epipolar-consistent mutual ratio-test matches among free keypoints."""
    if len(free_a) < 2 or len(free_b) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    ia, jb = mutual_ratio_matches(a.unit[free_a], b.unit[free_b], cfg.ratio)
    if ia.size == 0:
        return ia, jb
    qa, qb = free_a[ia], free_b[jb]
    Pa, Pb = a.pose, b.pose
    R = Pb[:, :3] @ Pa[:, :3].T
    t = Pb[:, 3] - R @ Pa[:, 3]
    E = _skew(t / max(np.linalg.norm(t), 1e-12)) @ R
    xa = np.asarray(a.camera.cam_from_img(opencv_to_colmap_px(a.kp[qa])), dtype=np.float64).reshape(-1, 2)
    xb = np.asarray(b.camera.cam_from_img(opencv_to_colmap_px(b.kp[qb])), dtype=np.float64).reshape(-1, 2)
    ha, hb = np.c_[xa, np.ones(len(xa))], np.c_[xb, np.ones(len(xb))]
    Ea, Etb = ha @ E.T, hb @ E
    num = np.einsum("ij,ij->i", hb, Ea) ** 2
    den = Ea[:, 0] ** 2 + Ea[:, 1] ** 2 + Etb[:, 0] ** 2 + Etb[:, 1] ** 2
    f = 0.5 * (float(a.camera.mean_focal_length()) + float(b.camera.mean_focal_length()))
    ok = np.sqrt(num / np.maximum(den, 1e-30)) * f <= cfg.epipolar_px
    return qa[ok], qb[ok]


def triangulate_tracks(imgs: Sequence[SessionImage], cfg: ExtendConfig) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Step 3: (xyz, image indices, keypoint indices) of every new point."""
    import pycolmap
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    offsets = np.concatenate([[0], np.cumsum([len(s.kp) for s in imgs])]).astype(np.int64)
    from scipy.spatial import cKDTree

    free = []
    for s in imgs:
        f = np.ones(len(s.kp), dtype=bool)
        f[s.old_kp] = False
        if cfg.cover_radius_px > 0 and len(s.old_kp):
            d, _ = cKDTree(s.kp[s.old_kp]).query(s.kp, k=1, distance_upper_bound=cfg.cover_radius_px)
            f &= ~np.isfinite(d)
        free.append(np.flatnonzero(f))
    ea, eb = [], []
    for i, j in session_pairs(imgs, cfg):
        qa, qb = match_pair(imgs[i], imgs[j], free[i], free[j], cfg)
        ea.append(offsets[i] + qa)
        eb.append(offsets[j] + qb)
    if not ea or sum(len(e) for e in ea) == 0:
        return []
    a, b = np.concatenate(ea), np.concatenate(eb)
    n = int(offsets[-1])
    g = coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n))
    _, comp = connected_components(g, directed=False)
    nodes = np.unique(np.concatenate([a, b]))
    img_of = np.searchsorted(offsets, nodes, side="right") - 1
    cn = comp[nodes]
    order = np.lexsort((img_of, cn))
    nodes, img_of, cn = nodes[order], img_of[order], cn[order]
    starts = np.flatnonzero(np.r_[True, cn[1:] != cn[:-1]])
    ends = np.r_[starts[1:], len(cn)]
    opts = pycolmap.EstimateTriangulationOptions()
    opts.min_tri_angle = math.radians(cfg.min_tri_angle_deg)
    f = float(np.mean([s.camera.mean_focal_length() for s in imgs]))
    opts.ransac.max_error = float(cfg.max_error_px / f)  # angular residual (radians)
    opts.ransac.random_seed = int(cfg.seed)
    rigs = [_rigid(s.pose) if s.pose is not None else None for s in imgs]
    out = []
    for s0, e0 in zip(starts.tolist(), ends.tolist()):
        ii = img_of[s0:e0]
        if len(ii) < 2 or np.any(ii[1:] == ii[:-1]):
            continue  # a track that meets one image twice joins two things: drop it
        kk = nodes[s0:e0] - offsets[ii]
        pts = np.stack([opencv_to_colmap_px(imgs[int(i)].kp[int(k)]) for i, k in zip(ii, kk)])
        res = pycolmap.estimate_triangulation(pts, [rigs[int(i)] for i in ii], [imgs[int(i)].camera for i in ii], opts)
        if res is None:
            continue
        inl = np.asarray(res["inliers"], dtype=bool)
        if inl.sum() < 2:
            continue
        out.append((np.asarray(res["xyz"], dtype=np.float64).reshape(3), ii[inl].astype(np.int64), kk[inl].astype(np.int64)))
    return out


def _pose3(P: np.ndarray) -> Any:
    import gtsam

    R, t = P[:, :3], P[:, 3]
    return gtsam.Pose3(gtsam.Rot3(R.T), -R.T @ t)


def adjust_session(imgs: Sequence[SessionImage], xyz_old: np.ndarray,
                   points: list[tuple[np.ndarray, np.ndarray, np.ndarray]], odometry_sigmas: dict[int, np.ndarray],
                   cfg: ExtendConfig) -> tuple[list[np.ndarray], dict[str, Any]]:
    """Step 4: GTSAM Levenberg-Marquardt over the session's poses and new points; old points fixed.
    ``odometry_sigmas``: image index -> (rot rad x3, pos map units x3) for images with an odometry
    prior (their ``prior`` pose). Returns the new points' positions (poses are set in place)."""
    import gtsam
    from gtsam.symbol_shorthand import L, O, X

    t0 = time.perf_counter()
    graph = gtsam.NonlinearFactorGraph()
    init = gtsam.Values()
    pixel = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(1.345),
                                           gtsam.noiseModel.Isotropic.Sigma(2, 1.0))
    posed = [i for i, s in enumerate(imgs) if s.pose is not None]
    cal = {}
    for i in posed:
        s = imgs[i]
        f = float(s.camera.mean_focal_length())
        cal[i] = (gtsam.Cal3_S2(f, f, 0.0, 0.0, 0.0), f)
        init.insert(X(i), _pose3(s.pose))
        if i in odometry_sigmas:
            graph.add(gtsam.PriorFactorPose3(X(i), _pose3(s.prior), gtsam.noiseModel.Diagonal.Sigmas(odometry_sigmas[i])))
    used_old: set[int] = set()
    n_obs = 0
    for i in posed:
        s = imgs[i]
        K, f = cal[i]
        if len(s.old_kp):
            xy = f * np.asarray(s.camera.cam_from_img(opencv_to_colmap_px(s.kp[s.old_kp])), dtype=np.float64).reshape(-1, 2)
            for m, r in zip(xy, s.old_rows.tolist()):
                graph.add(gtsam.GenericProjectionFactorCal3_S2(m, pixel, X(i), O(r), K))
                used_old.add(r)
            n_obs += len(s.old_kp)
    for r in sorted(used_old):
        init.insert(O(r), xyz_old[r])
        graph.add(gtsam.NonlinearEqualityPoint3(O(r), xyz_old[r]))
    for j, (X3, ii, kk) in enumerate(points):
        init.insert(L(j), X3)
        for i, k in zip(ii.tolist(), kk.tolist()):
            K, f = cal[i]
            m = f * np.asarray(imgs[i].camera.cam_from_img(opencv_to_colmap_px(imgs[i].kp[k][None])), dtype=np.float64).reshape(2)
            graph.add(gtsam.GenericProjectionFactorCal3_S2(m, pixel, X(i), L(j), K))
        n_obs += len(ii)
    # Images seen by neither old points nor odometry would be free: a weak prior at their pose.
    for i in posed:
        if i not in odometry_sigmas and not len(imgs[i].old_kp):
            graph.add(gtsam.PriorFactorPose3(X(i), _pose3(imgs[i].pose), gtsam.noiseModel.Diagonal.Sigmas(
                np.r_[np.full(3, math.radians(5.0)), np.full(3, 0.5)])))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(int(cfg.ba_iterations))
    opt = gtsam.LevenbergMarquardtOptimizer(graph, init, params)
    err0 = graph.error(init)
    res = opt.optimize()
    for i in posed:
        T = res.atPose3(X(i))
        Rw, c = T.rotation().matrix(), np.asarray(T.translation())
        imgs[i].pose = np.hstack([Rw.T, (-Rw.T @ c)[:, None]])
    xyz_new = [np.asarray(res.atPoint3(L(j)), dtype=np.float64) for j in range(len(points))]
    return xyz_new, {"images": len(posed), "points": len(points), "observations": n_obs,
                     "iterations": int(opt.iterations()), "error_before": float(err0),
                     "error_after": float(graph.error(res)), "seconds": time.perf_counter() - t0}


def _reprojection_ok(s: SessionImage, X3: np.ndarray, k: int, max_px: float) -> bool:
    uv, z = project(s.camera, s.pose, X3[None])
    return bool(z[0] > 0.05 and np.linalg.norm(uv[0] - s.kp[k]) <= max_px)


def _tri_angle_deg(X3: np.ndarray, centers: np.ndarray) -> float:
    d = centers - X3
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    c = np.clip(d @ d.T, -1.0, 1.0)
    return float(np.degrees(np.arccos(c.min())))


# ----------------------------------------------------------------------------- odometry


def odometry_priors(pmap: MaintainedMap, ds: Dataset, images: Sequence[ImageRecord], cfg: ExtendConfig,
                    notes: list[str]) -> tuple[dict[str, Any] | None, Sim3 | None]:
    """(session odometry by name, map_from_odometry Sim3 from the map's own images) or Nones."""
    if cfg.odometry == "off":
        return None, None
    from presist.mapping.odometry import OdometryError, read_odometry
    from presist.mapping.sim3 import Sim3Error, fit_sim3_to_poses

    try:
        odo = read_odometry(ds.root)
    except OdometryError as e:
        raise ExtendError(f"{e} (fix the file, or extend with odometry off)") from None
    if odo is None:
        return None, None
    missing = [im.name for im in images if im.name not in odo]
    if missing:
        notes.append(f"odometry.jsonl lacks {len(missing)} of the session's {len(images)} images (first "
                     f"{missing[0]}): registering by features alone")
        return None, None
    session = {im.name: odo[im.name] for im in images}
    est, gt = [], []
    for im in pmap.reconstruction.images.values():
        if im.has_pose and im.name in odo:
            est.append(np.asarray(odo[im.name].cam_from_world, dtype=np.float64))
            gt.append(np.asarray(im.cam_from_world().matrix()))
    if len(est) < 3:
        return session, None
    try:
        return session, fit_sim3_to_poses(np.stack(est), np.stack(gt))
    except Sim3Error as e:
        notes.append(f"no Sim3 from the map's images' odometry to the model ({e}); fitting it on the session")
        return session, None


def _fit_session_sim3(imgs: Sequence[SessionImage], odo: Mapping[str, Any]) -> Sim3 | None:
    from presist.mapping.sim3 import Sim3Error, fit_sim3_to_poses

    reg = [s for s in imgs if s.how == "features"]
    if len(reg) < 3:
        return None
    try:
        return fit_sim3_to_poses(np.stack([np.asarray(odo[s.record.name].cam_from_world) for s in reg]),
                                 np.stack([s.pose for s in reg]))
    except Sim3Error:
        return None


# ----------------------------------------------------------------------------- the stage


def extend_map(pmap: MaintainedMap, dataset: Dataset | str | os.PathLike, session: str, out: str | os.PathLike,
               priors: str | os.PathLike | None = None, config: ExtendConfig | Mapping[str, Any] | None = None,
               work: str | os.PathLike | None = None, log: Callable[[str], None] = print) -> MaintainedMap:
    """NEWMAP ``out``: ``pmap`` with ``session``'s map images registered into it (module doc); ``pmap``
    and its folder are not changed. Returns the new map (saved)."""
    import pycolmap

    from presist.mapping.association import Observations, associate
    from presist.mapping.point_priors import init_filter_bank, read_prior_map
    from presist.mapping.visibility import VisibilityConfig, map_views, visibility
    from presist.persistence.filter import FilterBank
    from presist.persistence.weibull import weibull_from_quantiles

    cfg = ExtendConfig.from_any(config)
    t_total = time.perf_counter()
    cpu_total = time.process_time()
    timings: dict[str, float] = {}
    ds = as_dataset(dataset)
    out = Path(out)
    if pmap.root is not None and out.resolve() == Path(pmap.root).resolve():
        raise ExtendError(f"--out {out}: must be a new folder; MAPDIR stays as it is")
    work = Path(work) if work is not None else out.parent / f"{out.name}.work"
    all_images = session_images(ds, session)
    check_session(pmap, ds, session, all_images)
    images = all_images[::int(cfg.every)]
    notes: list[str] = []
    if len(images) < len(all_images):
        notes.append(f"keyframes: every {cfg.every}th of the session's {len(all_images)} map images ({len(images)})")
    prior_table: dict[tuple[str, int], Any] = {}
    prior_info: dict[str, Any] = {"path": None, "lines": 0, "sources": {}}
    if priors is not None:
        prior_table, prior_info = read_prior_map(priors, ds)

    t = time.perf_counter()
    feats = session_features(ds, images, work, pmap.meta.get("sift"), log)
    timings["sift_s"] = time.perf_counter() - t

    t = time.perf_counter()
    from presist.mapping.features import descriptors_to_float

    map_unit = pmap.unit_descriptors()
    assert map_unit is not None  # check_session
    xyz = np.asarray(pmap.xyz, dtype=np.float64)
    odo, map_from_odo = odometry_priors(pmap, ds, images, cfg, notes)
    imgs = []
    for im in images:
        kp, desc = feats[im.name]
        imgs.append(SessionImage(im, _camera(pmap, ds, im.camera), im.camera, kp, desc, descriptors_to_float(desc)))
    if odo is not None and map_from_odo is not None:
        for s in imgs:
            s.prior = map_from_odo.transform_pose(odo[s.record.name].cam_from_world)
    for s in imgs:
        register(s, xyz, map_unit, cfg)
    sim3_odo = map_from_odo
    if odo is not None:
        fitted = _fit_session_sim3(imgs, odo)
        if fitted is not None:
            sim3_odo = fitted  # the session's own odometry frame, however it relates to the map's images
        if sim3_odo is None:
            notes.append("odometry: fewer than 3 images registered by features and no odometry of the map's "
                         "images: the odometry poses cannot be placed in the map")
        else:
            for s in imgs:
                s.prior = sim3_odo.transform_pose(odo[s.record.name].cam_from_world)
                if s.pose is None:
                    s.pose, s.how = s.prior.copy(), "odometry"
    n_feat = sum(s.how == "features" for s in imgs)
    if n_feat == 0:
        raise ExtendError(f"no image of session {session!r} could be registered into {pmap.root} (fewer than "
                          f"{cfg.min_inliers} 2D-3D inliers each): the session does not overlap the map")
    timings["register_s"] = time.perf_counter() - t

    t = time.perf_counter()
    for s in imgs:
        observe_old(s, xyz, map_unit, cfg)
    tracks = triangulate_tracks(imgs, cfg)
    timings["triangulate_s"] = time.perf_counter() - t

    t = time.perf_counter()
    sig: dict[int, np.ndarray] = {}
    if odo is not None and sim3_odo is not None:
        for i, s in enumerate(imgs):
            o = odo[s.record.name]
            sig[i] = np.r_[np.full(3, math.radians(o.rotation_sigma_deg)), np.full(3, o.position_sigma_m * sim3_odo.scale)]
    new_xyz, ba = adjust_session(imgs, xyz, tracks, sig, cfg) if any(s.pose is not None for s in imgs) else ([], {})
    for s in imgs:
        observe_old(s, xyz, map_unit, cfg)  # at the adjusted poses
    timings["adjust_s"] = time.perf_counter() - t

    # New points: drop elements now on old points, reprojecting too far; keep >= 2 at an angle.
    t = time.perf_counter()
    claimed = [set(s.old_kp.tolist()) for s in imgs]
    centers = {i: -s.pose[:, :3].T @ s.pose[:, 3] for i, s in enumerate(imgs) if s.pose is not None}
    kept: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    for X3, (_, ii, kk) in zip(new_xyz, tracks):
        ok = np.array([int(k) not in claimed[int(i)] and _reprojection_ok(imgs[int(i)], X3, int(k), cfg.max_error_px)
                       for i, k in zip(ii, kk)], dtype=bool)
        ii, kk = ii[ok], kk[ok]
        if len(ii) >= cfg.min_track_length and _tri_angle_deg(X3, np.stack([centers[int(i)] for i in ii])) >= cfg.min_tri_angle_deg:
            kept.append((X3, ii, kk))

    # ------------------------------------------------------------ the new model
    rec = pycolmap.Reconstruction(pmap.reconstruction)
    next_image = max(rec.images.keys(), default=0) + 1
    cam_ids = dict(pmap.camera_ids())
    image_id: dict[int, int] = {}
    for i, s in enumerate(imgs):
        if s.pose is None:
            continue
        if s.camera_key not in cam_ids:  # a camera the map did not hold (intrinsics from cameras.json)
            c = s.camera
            cid = max(rec.cameras.keys(), default=0) + 1
            rec.add_camera_with_trivial_rig(pycolmap.Camera(model=c.model, width=c.width, height=c.height,
                                                            params=np.asarray(c.params), camera_id=cid))
            cam_ids[s.camera_key] = cid
        image = pycolmap.Image(name=s.record.name, keypoints=opencv_to_colmap_px(s.kp),
                               camera_id=cam_ids[s.camera_key], image_id=next_image)
        rec.add_image_with_trivial_frame(image, _rigid(s.pose))
        image_id[i] = next_image
        next_image += 1
    det_rows, det_t = [], []
    for i, s in enumerate(imgs):
        if i not in image_id:
            continue
        for k, r in zip(s.old_kp.tolist(), s.old_rows.tolist()):
            rec.add_observation(int(pmap.point_ids[r]), pycolmap.TrackElement(image_id[i], int(k)))
        det_rows.append(s.old_rows)
        det_t.append(np.full(len(s.old_rows), float(s.record.time)))
    archived = pmap.archive.point_ids if pmap.archive is not None else np.zeros(0, np.int64)
    next_pid = int(max([int(pmap.meta.get("next_point_id", 0)), int(np.max(pmap.point_ids, initial=0)) + 1,
                        int(np.max(archived, initial=0)) + 1]))
    new_ids = np.arange(next_pid, next_pid + len(kept), dtype=np.int64)
    rgb = {i: None for i in image_id}
    for pid, (X3, ii, kk) in zip(new_ids.tolist(), kept):
        i0, k0 = int(ii[0]), int(kk[0])
        if rgb[i0] is None:
            rgb[i0] = ds.load_image(imgs[i0].record.name)
        u, v = np.clip(np.rint(imgs[i0].kp[k0]).astype(int), 0, [rgb[i0].shape[1] - 1, rgb[i0].shape[0] - 1])
        color = rgb[i0][v, u, ::-1].astype(np.uint8)
        track = pycolmap.Track([pycolmap.TrackElement(image_id[int(i)], int(k)) for i, k in zip(ii, kk)])
        rec.add_point3D_with_id(pid, pycolmap.Point3D(xyz=X3, color=color, track=track))
    timings["model_s"] = time.perf_counter() - t

    # ------------------------------------------------------------ evidence on the old points
    t = time.perf_counter()
    vconf = VisibilityConfig.from_dict(cfg.visibility)
    views = map_views(pmap.reconstruction, pmap.point_ids)
    miss_rows, miss_t = [], []
    det_geo: tuple[list[np.ndarray], list[np.ndarray]] = ([], [])  # (angle, scale) of each look, for the
    miss_geo: tuple[list[np.ndarray], list[np.ndarray]] = ([], [])  # detector's p_miss bins
    for i, s in enumerate(imgs):
        if i not in image_id:
            continue
        K, dist = _opencv_intrinsics(s.camera)
        vis = visibility(xyz, views, s.pose, K, dist, (int(s.camera.width), int(s.camera.height)), vconf)
        seen = np.zeros(len(xyz), dtype=bool)
        seen[s.old_rows] = True
        rows = np.flatnonzero(vis.expected & ~seen)
        miss_rows.append(rows)
        miss_t.append(np.full(rows.size, float(s.record.time)))
        det_geo[0].append(vis.angle_deg[s.old_rows])
        det_geo[1].append(vis.scale[s.old_rows])
        miss_geo[0].append(vis.angle_deg[rows])
        miss_geo[1].append(vis.scale[rows])
    bank = pmap.bank.copy()
    d_rows = np.concatenate(det_rows or [np.zeros(0, np.int64)])
    d_t = np.concatenate(det_t or [np.zeros(0)])
    m_rows = np.concatenate(miss_rows or [np.zeros(0, np.int64)])
    m_t = np.concatenate(miss_t or [np.zeros(0)])
    all_rows = np.concatenate([d_rows, m_rows]).astype(np.int64)
    all_t = np.concatenate([d_t, m_t])
    all_det = np.r_[np.ones(d_rows.size, bool), np.zeros(m_rows.size, bool)]
    evidence_info: dict[str, Any] = {"evidence": cfg.evidence}
    if cfg.evidence == "calibrated":
        det_a, det_s = np.concatenate(det_geo[0] or [np.zeros(0)]), np.concatenate(det_geo[1] or [np.zeros(0)])
        mis_a, mis_s = np.concatenate(miss_geo[0] or [np.zeros(0)]), np.concatenate(miss_geo[1] or [np.zeros(0)])
        model, p_false, rho, source = walk_rates(pmap)
        pm = np.clip(model.p_miss_at(np.r_[det_a, mis_a], np.r_[det_s, mis_s]), RATE_LO, RATE_HI)
        rows_u, t_u, pm_u, pf_u = fold_session_looks(all_rows, all_det, all_t, pm, p_false, rho)
        if rows_u.size:
            bank.update(rows_u, True, t_u, pm_u, pf_u)
        evidence_info.update(detector=source, p_false=p_false, session_rho=rho, points=int(rows_u.size))
    else:
        all_pm = np.r_[np.full(d_rows.size, cfg.p_miss), np.full(m_rows.size, cfg.p_miss_unseen)]
        order = np.lexsort((~all_det, all_t))  # time order, detections before misses at one time
        if order.size:
            bank.update(all_rows[order], all_det[order], all_t[order], all_pm[order], cfg.p_false)
    timings["evidence_s"] = time.perf_counter() - t

    # ------------------------------------------------------------ the new points' priors and filters
    t = time.perf_counter()
    names = [s.record.name for s in imgs]
    n_new = len(kept)
    lens = np.array([len(ii) for _, ii, _ in kept], dtype=np.int64)
    point_idx = np.repeat(np.arange(n_new, dtype=np.int64), lens)
    image_idx = np.concatenate([ii for _, ii, _ in kept] or [np.zeros(0, np.int64)]).astype(np.int64)
    kp_idx = np.concatenate([kk for _, _, kk in kept] or [np.zeros(0, np.int64)]).astype(np.int64)
    xy = np.zeros((len(point_idx), 2))
    for i in np.unique(image_idx).tolist():
        rows = np.flatnonzero(image_idx == i)
        xy[rows] = opencv_to_colmap_px(imgs[i].kp[kp_idx[rows]])
    new_pts = np.stack([X3 for X3, _, _ in kept]) if kept else np.zeros((0, 3))
    obs = Observations(new_ids, new_pts, names, point_idx, image_idx, kp_idx, xy)
    masks = [ds.load_mask(n) for n in names]
    assoc = associate(obs, masks, prior_table, (cfg.background_q25, cfg.background_q75))
    k, lam = weibull_from_quantiles(assoc.q25, assoc.q75) if n_new else (np.zeros(0), np.zeros(0))
    obs_time = np.array([s.record.time for s in imgs], dtype=np.float64)[image_idx]
    new_bank = init_filter_bank(np.asarray(k, dtype=np.float64), np.asarray(lam, dtype=np.float64), point_idx,
                                obs_time, cfg.p_miss, cfg.p_false) if n_new else None
    acc = np.zeros((n_new, 128), dtype=np.float32)
    for i in np.unique(image_idx).tolist():
        rows = np.flatnonzero(image_idx == i)
        np.add.at(acc, point_idx[rows], imgs[i].desc[kp_idx[rows]].astype(np.float32))
    from presist.mapping.features import DESCRIPTOR_SCALE

    unit = acc / np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-12)
    new_desc = np.clip(np.rint(unit * DESCRIPTOR_SCALE), 0, 255).astype(np.uint8)
    timings["priors_s"] = time.perf_counter() - t

    # ------------------------------------------------------------ NEWMAP
    full_bank = FilterBank.concat([bank, new_bank]) if new_bank is not None else bank
    n_reg = {h: sum(s.how == h for s in imgs) for h in ("features", "odometry", "failed")}
    align = session_alignment(imgs, pmap.sim3)
    all_ids = np.concatenate([pmap.point_ids, new_ids])
    all_xyz = np.concatenate([xyz, new_pts])
    sim3_new, readjusted = pmap.sim3, None
    if cfg.readjust:
        t = time.perf_counter()
        c0 = time.process_time()
        rec, all_xyz, sim3_new, readjusted = readjust_model(rec, all_ids, ds, pmap.sim3, cfg)
        readjusted.update(seconds=time.perf_counter() - t, cpu_s=time.process_time() - c0)
        timings["readjust_s"] = time.perf_counter() - t
    info = {
        "session": session, "dataset": str(ds.root.resolve()), "images": len(imgs), "session_images": len(all_images),
        "registered_by_features": n_reg["features"], "registered_by_odometry": n_reg["odometry"],
        "not_registered": n_reg["failed"], "inliers_median": float(np.median([s.inliers for s in imgs])),
        "old_points_detected": int(len(np.unique(d_rows))), "detections": int(d_rows.size),
        "misses": int(m_rows.size), "new_points": n_new,
        "new_points_with_prior": int(assoc.stats.get("points_with_prior", 0)) if n_new else 0,
        "odometry": None if odo is None else ("map images" if sim3_odo is map_from_odo else "session"),
        "priors": prior_info, "evidence": evidence_info, "bundle_adjustment": ba, "alignment": align,
        "readjust": readjusted, "notes": notes,
        "time_start": float(images[0].time), "time_end": float(images[-1].time),
        "config": asdict(cfg), "work": str(work.resolve()), "timings": timings,
    }
    meta = dict(pmap.meta)
    meta["sessions"] = [*(meta.get("sessions") or _sessions_of(pmap, ds)), session]
    meta["extensions"] = [*meta.get("extensions", []), info]
    meta["map_time"] = max(float(meta.get("map_time", -np.inf)), float(all_images[-1].time))
    meta["next_point_id"] = int(next_pid + n_new)
    cams = dict(meta.get("cameras", {}))
    cams.update(cam_ids)
    meta["cameras"] = cams
    counts = dict(meta.get("counts", {}))
    counts.update(points=len(pmap) + n_new, registered_images=int(rec.num_reg_images()))
    meta["counts"] = counts
    desc = np.concatenate([pmap.descriptors, new_desc]) if pmap.descriptors is not None else None
    if readjusted is not None and readjusted.get("alignment_after"):
        meta["alignment"] = readjusted["alignment_after"]  # the whole model's, against the re-fitted Sim3
    newmap = replace(
        pmap, root=out, reconstruction=rec, sim3=sim3_new,
        point_ids=all_ids, xyz=all_xyz,
        q25=np.concatenate([pmap.q25, assoc.q25]), q75=np.concatenate([pmap.q75, assoc.q75]),
        k=full_bank.k, lam=full_bank.lam, t0=full_bank.t0,
        votes=np.concatenate([pmap.votes, assoc.votes]).astype(np.int32), bank=full_bank, descriptors=desc,
        meta=meta)
    timings["total_s"] = time.perf_counter() - t_total
    timings["cpu_s"] = time.process_time() - cpu_total
    newmap.save(out)
    log(f"extend: {session}: {n_reg['features']} images registered by features, {n_reg['odometry']} by odometry, "
        f"{n_reg['failed']} not; {info['old_points_detected']} old points seen, {int(m_rows.size)} misses, "
        f"{n_new} new points -> {out}")
    return newmap


def readjust_model(rec: pycolmap.Reconstruction, point_ids: np.ndarray, ds: Dataset, sim3: Sim3 | None,
                   cfg: ExtendConfig) -> tuple[pycolmap.Reconstruction, np.ndarray, Sim3 | None, dict[str, Any]]:
    """Step 7 (``cfg.readjust``): every image and every point of ``rec`` bundle-adjusted with each
    image's odometry pose as a prior (``mapping.odometry_ba.bundle_adjust_with_odometry``, in the
    odometry frame, then back in the map's by the same Sim3), no point or observation deleted, so
    every point id, track and row stays. Returns (the adjusted model, the points' xyz in the rows of
    ``point_ids``, the map's Sim3 re-fitted to the dataset's poses as ``presist map`` fits it (a
    measurement frame: ground truth in a synthetic store, never an input of the adjustment), what
    was done). A map without odometry for all its images is left as it is, with the reason."""
    import pycolmap

    from presist.mapping.sim3 import align_to_ground_truth
    from presist.mapping.odometry import OdometryError, read_odometry
    from presist.mapping.odometry_ba import OdometryBAError, bundle_adjust_with_odometry, to_odometry_frame

    info: dict[str, Any] = {"done": False}
    xyz_of = lambda r: np.stack([np.asarray(r.points3D[int(p)].xyz, dtype=np.float64) for p in point_ids.tolist()]) \
        if len(point_ids) else np.zeros((0, 3))  # noqa: E731
    try:
        odo = read_odometry(ds.root)
    except OdometryError as e:
        raise ExtendError(f"readjust: {e}") from None
    regs = [im.name for im in rec.images.values() if im.has_pose]
    missing = [n for n in regs if odo is None or n not in odo]
    if missing:
        info["reason"] = (f"{len(missing)} of the map's {len(regs)} images have no odometry pose (first {missing[0]}): "
                          "the model is not re-adjusted")
        return rec, xyz_of(rec), sim3, info
    before = align_to_ground_truth(rec, ds)[1] if sim3 is not None else None
    adj = pycolmap.Reconstruction(rec)
    try:
        odo_from_map = to_odometry_frame(adj, odo)
        stats = bundle_adjust_with_odometry(adj, odo, int(cfg.readjust_iterations))
    except (OdometryBAError, RuntimeError) as e:  # GTSAM raises RuntimeError on an indeterminate system
        info["reason"] = f"the adjustment failed ({e}): the model is not re-adjusted"
        return rec, xyz_of(rec), sim3, info
    inv = odo_from_map.inverse()
    adj.transform(pycolmap.Sim3d(inv.scale, pycolmap.Rotation3d(inv.R), inv.t))  # back in the map's frame
    new_sim3, after = (align_to_ground_truth(adj, ds) if sim3 is not None else (None, None))
    xyz_new = xyz_of(adj)
    moved = np.linalg.norm(xyz_new - xyz_of(rec), axis=1) if len(point_ids) else np.zeros(0)
    info.update(done=True, images=len(regs), **{k: stats[k] for k in ("points", "observations", "iterations",
                                                                       "error_before", "error_after")},
                point_shift_median=float(np.median(moved)) if moved.size else 0.0,
                alignment_before=before, alignment_after=after)
    return adj, xyz_new, (new_sim3 if new_sim3 is not None else sim3), info


def _opencv_intrinsics(cam: pycolmap.Camera) -> tuple[np.ndarray, np.ndarray]:
    from presist.mapping.dataset import CAMERA_MODELS, Camera

    model = cam.model.name
    params = [float(v) for v in np.asarray(cam.params)]
    if model not in CAMERA_MODELS:
        from presist.mapping.visibility import colmap_camera_intrinsics

        K, dist, _ = colmap_camera_intrinsics(cam)
        return K, dist
    for i in ((1, 2) if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL") else (2, 3)):
        params[i] -= 0.5
    c = Camera("c", model, int(cam.width), int(cam.height), params)
    return c.K(), c.dist_coeffs()


def _sessions_of(pmap: MaintainedMap, ds: Dataset) -> list[str]:
    """The sessions of a map made before map.json listed them: its images' sessions in the dataset."""
    by_name = {im.name: im.session for im in ds.images}
    return list(dict.fromkeys(by_name[im.name] for im in pmap.reconstruction.images.values() if im.name in by_name))


def session_alignment(imgs: Sequence[SessionImage], sim3: Sim3 | None) -> dict[str, Any] | None:
    """How the session's registered poses agree with the dataset's poses through the map's Sim3
    (ground truth in synthetic stores: a measurement, never an input)."""
    if sim3 is None:
        return None
    from presist.mapping.sim3 import pose_errors

    pairs = [(s.pose, s.record.cam_from_world) for s in imgs if s.pose is not None and s.record.cam_from_world is not None]
    if not pairs:
        return None
    dc, dr = pose_errors([sim3.transform_pose(P) for P, _ in pairs], [G for _, G in pairs])
    return {"images": len(pairs), "center_error_median": float(np.median(dc)), "center_error_max": float(np.max(dc)),
            "rotation_error_median_deg": float(np.median(dr)), "rotation_error_max_deg": float(np.max(dr))}
