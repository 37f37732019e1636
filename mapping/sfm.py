"""COLMAP reconstruction of a dataset's map images with pycolmap, resumable.

Work dir layout (kept between runs so that a rerun resumes):
```
WORK/
  database.db     COLMAP database: cameras, images, keypoints, descriptors, matches
  work.json       SIFT options and dataset camera -> COLMAP camera ids (checked on resume)
  pairs.txt       the image pairs that were (or are being) matched
  sparse/<k>/     the models from incremental mapping; sparse/done.json once finished
  sparse_odometry/model/  with odometry (seeded / mapper+ba): the model after the rounds of
                  triangulation + pose-prior bundle adjustment; sparse_odometry/done.json
  sparse_known/known/     --poses known (or the auto fallback): points from the dataset's poses
```
Each step detects finished work (features already in the database, pairs already
matched, a finished model for the same images and matches) and skips it.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pycolmap

from presist.mapping.dataset import Camera, Dataset, ImageRecord, opencv_to_colmap_px
from presist.persistence.atomic import atomic_write_text
from presist.persistence.config import DictConfig
from presist.mapping.features import resolve_conf, sift_options

MATCHERS = ("auto", "exhaustive", "sequential", "retrieval", "spatial", "odometry")
POSES = ("auto", "sfm", "known")
ODOMETRY = ("auto", "off")
ODOMETRY_MAPPING = ("seeded", "mapper+ba", "mapper")


class SfMError(RuntimeError):
    pass


@dataclass
class SfMConfig(DictConfig):
    _what: ClassVar[str] = "SfM option"

    matcher: str = "auto"  # auto: exhaustive up to exhaustive_max_images, else sequential (spatial with known poses)
    # sfm: poses from incremental mapping. known: the dataset's map poses are kept fixed and
    # only points are triangulated (for scenes SfM cannot disambiguate, e.g. repeated shelves).
    # auto: sfm; when every map image has a pose and SfM fails, registers too few images or
    # disagrees with the poses after the Sim3, triangulate with the poses instead (and say so).
    poses: str = "auto"
    auto_min_registered: float = 0.9  # fraction of the map images
    # The --poses auto acceptance test (see check_sfm): the failing demo run of issue 13 had a
    # bent model at 4.6 % median / 40 % max centre error and 3.9 / 11.4 deg rotation error;
    # a good SfM model of the synthetic store is at 0.4 % / 3 % and 0.1 / 0.5 deg.
    auto_max_center_error: float = 0.02  # median centre error / extent of the true centres
    auto_max_center_error_max: float = 0.10  # worst camera centre / extent
    auto_max_rotation_error_deg: float = 1.0  # median rotation error
    auto_max_rotation_error_max_deg: float = 5.0  # worst rotation error
    # odometry: DATASET/odometry.jsonl (mapping.odometry). auto: when every map image has an
    # odometry pose, pairs come from it (matcher "odometry") and its centres are COLMAP
    # position priors in bundle adjustment. off: ignore the file.
    odometry: str = "auto"
    # Deterministic: same database + options -> same model. COLMAP's multi-threaded bundle
    # adjustment and registration are not reproducible run to run; one mapping thread is.
    # Feature extraction and matching are per image / per pair (and seeded), so they keep
    # num_threads.
    deterministic: bool = True
    # Exact nearest neighbours in matching (brute force) instead of COLMAP's approximate CPU
    # index, whose randomized build may change matches between runs. Off by default: about 2 s
    # per pair of 8k-feature images on the loaded 2-core dev machine (the default store's 1000
    # pairs: over half an hour), against ~0.2 s with the index.
    exact_matching: bool = False
    spatial_num_images: int = 12  # spatial matcher: nearest cameras looking the same way
    spatial_max_angle_deg: float = 75.0
    # Odometry check of verified pairs: the relative pose of a pair's inliers (essential matrix)
    # must agree with the odometry's (1 deg noise per axis per camera: relative rotations are
    # within 6 deg at 99 %). Copies of a product seen from another pass verify with a wrong
    # relative pose and fold aisles onto each other; such pairs are dropped before mapping. Pairs
    # within sequential_overlap steps of each other in time are not checked: one continuous walk
    # sees the same shelf there, and their essential matrix is often ill-conditioned (a planar
    # shelf face, a short baseline), so its rotation is no test of the matches.
    odometry_max_rotation_deg: float = 6.0
    odometry_max_direction_deg: float = 30.0  # translation direction, for baselines > 4 position sigmas
    # With odometry, registration is relaxed (where the walk turns on the spot, the next image
    # sees few triangulated points and the default 30 inliers / 25 % split the model in two) and
    # every registered image is then checked against its odometry pose after a Sim3 of the model
    # to the odometry: images whose rotation is off by more than odometry_max_rotation_deg or whose
    # centre is off by more than odometry_max_center_sigmas position sigmas are deregistered.
    odometry_abs_pose_min_num_inliers: int = 15
    odometry_abs_pose_min_inlier_ratio: float = 0.1
    odometry_max_reg_trials: int = 10
    odometry_max_center_sigmas: float = 20.0
    # How a map is built with odometry (mapping.odometry_ba; docs/method.md "Mapping with odometry"):
    # seeded: every camera starts at its odometry pose; rounds of triangulation (the matches,
    #   poses fixed, reprojection limits odometry_rounds in pixels: the odometry's 1 deg is ~9 px)
    #   and bundle adjustment with each odometry pose as a prior, rotation included (GTSAM). No
    #   incremental mapping: on the synthetic store it registered a bent model (seed 1, 58 cm
    #   worst centre) or half a wrong one (seed 0) depending on which pairs verified.
    # mapper+ba: COLMAP's incremental mapping (position priors, relaxed registration, the
    #   odometry pose check), then the same rounds starting from its poses (odometry poses for
    #   the images it missed or got wrong).
    # mapper: incremental mapping and the pose check only (COLMAP's priors hold the centres, not
    #   the orientations).
    odometry_mapping: str = "seeded"
    odometry_rounds: tuple[float, ...] = (8.0, 4.0, 4.0)
    odometry_min_tri_angle: float = 1.5
    odometry_ba_iterations: int = 50
    known_max_reproj_error: float = 4.0  # pixels
    known_min_tri_angle: float = 3.0  # degrees; two-view points need parallax to be accurate
    exhaustive_max_images: int = 40
    sequential_overlap: int = 8  # neighbours in (time, name) order, plus i+2^j beyond
    # Bag-of-words neighbours per image, for links across sessions. None: 8 when the map images
    # come from several sessions, else 0: within one walk the sequential pairs (with their 2^j
    # loop hints) suffice, and retrieval mostly links copies of the same product in other
    # aisles, which folded the synthetic store's aisles onto each other (24 % centre error).
    retrieval_num_images: int | None = None
    refine_intrinsics: bool = False  # known intrinsics stay fixed unless asked
    default_focal_length_factor: float = 1.2  # focal = factor * max(w, h) without EXIF
    min_num_matches: int = 15
    max_ratio: float = 0.8
    num_threads: int = -1
    seed: int = 0
    mapping_retries: int = 4  # relaxed-initialization attempts when too few images register
    retry_below_fraction: float = 0.5
    sift: dict[str, Any] = field(default_factory=dict)



    def __post_init__(self) -> None:
        if self.matcher not in MATCHERS:
            raise ValueError(f"matcher {self.matcher!r}: choose one of {', '.join(MATCHERS)}")
        if self.poses not in POSES:
            raise ValueError(f"poses {self.poses!r}: choose one of {', '.join(POSES)}")
        if self.odometry not in ODOMETRY:
            raise ValueError(f"odometry {self.odometry!r}: choose one of {', '.join(ODOMETRY)}")
        if self.odometry_mapping not in ODOMETRY_MAPPING:
            raise ValueError(f"odometry_mapping {self.odometry_mapping!r}: choose one of {', '.join(ODOMETRY_MAPPING)}")
        self.odometry_rounds = tuple(float(v) for v in self.odometry_rounds)
        if not self.odometry_rounds or not all(math.isfinite(v) and v > 0 for v in self.odometry_rounds):
            raise ValueError(f"odometry_rounds {self.odometry_rounds!r}: give one or more reprojection limits > 0 (pixels)")


@dataclass
class SfMResult:
    reconstruction: pycolmap.Reconstruction
    database: Path
    camera_ids: dict[str, int]  # dataset camera id -> COLMAP camera id
    matcher: str
    num_pairs: int
    timings: dict[str, float]
    reused: list[str]
    num_models: int
    notes: list[str] = field(default_factory=list)
    poses: str = "sfm"  # what produced the poses: sfm or known
    sfm_check: dict[str, Any] | None = None  # auto: how the SfM attempt compared with the poses


# ----------------------------------------------------------------------------- helpers


def quiet_colmap(verbose: bool) -> None:
    """COLMAP logs every image at INFO; keep the console for progress bars."""
    if not verbose:
        os.environ.setdefault("GLOG_minloglevel", "2")
        pycolmap.logging.minloglevel = 2
    else:
        pycolmap.logging.minloglevel = 0


def _tqdm(**kw: Any) -> Any:
    from tqdm import tqdm

    return tqdm(disable=None, leave=False, **kw)


def colmap_params(cam: Camera) -> list[float]:
    """Dataset (OpenCV pixel convention) params -> COLMAP params (principal point +0.5)."""
    assert cam.params is not None
    p = list(cam.params)
    if cam.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        p[1], p[2] = opencv_to_colmap_px(np.array(p[1:3])).tolist()
    else:
        p[2], p[3] = opencv_to_colmap_px(np.array(p[2:4])).tolist()
    return p


def _db_images(db: pycolmap.Database) -> dict[str, pycolmap.Image]:
    return {im.name: im for im in db.read_all_images()}


# ----------------------------------------------------------------------------- features


def order_new_images(db_path: Path, names: Sequence[str]) -> int:
    """Give the images just extracted their database ids (and frame ids) in name order.

    COLMAP's extractor writes each image when its thread finishes it, so with several threads
    the ids follow completion order, which changes from run to run; the features are the same,
    but the ids order the mapper's and the triangulator's work, so the model changed with them.
    The ids these images got are handed out again, sorted, to the names sorted. Images already
    in the database before (a resumed or extended work dir) keep theirs. Only images without
    matches are renumbered (a pair id encodes both image ids). Returns how many ids moved."""
    import sqlite3

    names = sorted(set(names))
    if len(names) < 2:
        return 0
    con = sqlite3.connect(db_path)
    try:
        q = ",".join("?" * len(names))
        rows = con.execute(f"SELECT image_id, name FROM images WHERE name IN ({q})", names).fetchall()
        by_name = {n: int(i) for i, n in rows}
        old_ids = [by_name[n] for n in names if n in by_name]
        want = dict(zip(old_ids, sorted(old_ids)))
        moved = {o: w for o, w in want.items() if o != w}
        if not moved:
            return 0
        pair_ids = [int(p) for (p,) in con.execute("SELECT pair_id FROM matches UNION SELECT pair_id FROM two_view_geometries")]
        matched = {p // 2147483647 for p in pair_ids} | {p % 2147483647 for p in pair_ids}
        if matched & set(moved):
            return 0  # matched already: its id is part of pair ids, keep the order it has
        # Frames (COLMAP >= 3.12): one per image, made in the same completion order.
        frame_of = {int(d): int(f) for f, d in con.execute(
            "SELECT frame_id, data_id FROM frame_data WHERE sensor_type = 0")}  # 0: camera
        frame_want = {}
        if all(o in frame_of for o in want):
            fr = [frame_of[o] for o in want]
            frame_want = {frame_of[o]: f for o, f in zip(sorted(want, key=lambda o: want[o]), sorted(fr))}
        shift = 1 << 30  # through ids no row has, so that no primary key collides midway
        with con:
            for table, col in (("images", "image_id"), ("keypoints", "image_id"), ("descriptors", "image_id"),
                               ("pose_priors", "corr_data_id")):
                for o, w in moved.items():
                    con.execute(f"UPDATE {table} SET {col} = ? WHERE {col} = ?", (w + shift, o))
                con.execute(f"UPDATE {table} SET {col} = {col} - ? WHERE {col} >= ?", (shift, shift))
            for o, w in moved.items():
                con.execute("UPDATE frame_data SET data_id = ? WHERE data_id = ? AND sensor_type = 0", (w + shift, o))
            con.execute("UPDATE frame_data SET data_id = data_id - ? WHERE data_id >= ?", (shift, shift))
            fmoved = {o: w for o, w in frame_want.items() if o != w}
            for table in ("frames", "frame_data"):
                for o, w in fmoved.items():
                    con.execute(f"UPDATE {table} SET frame_id = ? WHERE frame_id = ?", (w + shift, o))
                con.execute(f"UPDATE {table} SET frame_id = frame_id - ? WHERE frame_id >= ?", (shift, shift))
    finally:
        con.close()
    return len(moved)


def extract(
    ds: Dataset, images: Sequence[ImageRecord], work: Path, config: SfMConfig, reused: list[str],
    ray: str | None = None,
) -> dict[str, int]:
    """SIFT for every image not yet in the database; returns dataset -> COLMAP camera ids.

    ``ray``: a cluster address (``mapping.ray_extract``: the same database, SIFT as Ray tasks)."""
    db_path = work / "database.db"
    state_path = work / "work.json"
    sift = resolve_conf(config.sift)
    state = json.loads(state_path.read_text()) if state_path.exists() else {}
    if state and state.get("sift") != sift:
        raise SfMError(
            f"{work} holds features extracted with other SIFT options ({state.get('sift')}); "
            f"delete {work} or choose another --work dir"
        )
    camera_ids: dict[str, int] = {k: int(v) for k, v in state.get("camera_ids", {}).items()}
    with pycolmap.Database.open(db_path) as db:
        existing = _db_images(db)
        done = {n for n, im in existing.items() if db.exists_keypoints(im.image_id) and db.exists_descriptors(im.image_id)}
        camera_of = {r.name: r.camera for r in images}
        for name, im in existing.items():  # recover the camera map when work.json was lost
            if name in camera_of:
                camera_ids.setdefault(camera_of[name], int(im.camera_id))
    todo = [im for im in images if im.name not in done]
    if len(todo) < len(images):
        reused.append(f"features of {len(images) - len(todo)}/{len(images)} images already in the database")
    if todo:
        opts = sift_options(sift)
        opts.num_threads = config.num_threads
        groups: dict[str, list[str]] = {}
        for im in todo:
            groups.setdefault(im.camera, []).append(im.name)
        bar = _tqdm(total=len(todo), desc="SIFT", unit="img")
        if ray is not None:
            from presist.mapping.ray_extract import extract_features_ray

            chunks = []
            for cam_id, names in groups.items():
                cam = ds.cameras[cam_id]
                chunk = max(4, math.ceil(len(names) / 20))  # the serial run's chunks: the same cameras
                params = (",".join(repr(float(v)) for v in colmap_params(cam)) if cam.params is not None else "")
                reader_doc = {"camera_model": cam.model, "camera_params": params,
                              "default_focal_length_factor": config.default_focal_length_factor}
                chunks += [(cam_id, names[i : i + chunk], reader_doc) for i in range(0, len(names), chunk)]
            extract_features_ray(ray, db_path, ds.root / "images", chunks, sift, config.num_threads, camera_ids,
                                 on_chunk=lambda names: bar.update(len(names)))
            groups = {}
        for cam_id, names in groups.items():
            cam = ds.cameras[cam_id]
            chunk = max(4, math.ceil(len(names) / 20))  # a few calls so the bar moves
            for i in range(0, len(names), chunk):
                reader = pycolmap.ImageReaderOptions()
                reader.camera_model = cam.model
                reader.default_focal_length_factor = config.default_focal_length_factor
                if cam_id in camera_ids:
                    reader.existing_camera_id = camera_ids[cam_id]
                elif cam.params is not None:
                    reader.camera_params = ",".join(repr(float(v)) for v in colmap_params(cam))
                pycolmap.extract_features(
                    db_path,
                    ds.root / "images",
                    image_names=names[i : i + chunk],
                    camera_mode=pycolmap.CameraMode.SINGLE,
                    reader_options=reader,
                    extraction_options=opts,
                    device=pycolmap.Device.cpu,
                )
                if cam_id not in camera_ids:
                    with pycolmap.Database.open(db_path) as db:
                        got = db.read_image_with_name(names[i]) if db.exists_image(names[i]) else None
                    if got is None:
                        raise SfMError(f"COLMAP did not import {ds.image_path(names[i])}")
                    camera_ids[cam_id] = int(got.camera_id)
                bar.update(len(names[i : i + chunk]))
        bar.close()
        order_new_images(db_path, [im.name for im in todo])
    with pycolmap.Database.open(db_path) as db:
        # Known intrinsics edited in cameras.json since the features were extracted: the
        # features stay valid, the camera is updated (and mapping reruns: its key changes).
        for cam_id in {im.camera for im in images}:
            cam = ds.cameras[cam_id]
            if cam.params is None or cam_id not in camera_ids:
                continue
            dbcam = db.read_camera(camera_ids[cam_id])
            want = colmap_params(cam)
            if len(dbcam.params) != len(want) or np.abs(np.asarray(dbcam.params) - want).max() > 1e-9:
                dbcam.params = want
                dbcam.has_prior_focal_length = True
                db.update_camera(dbcam)
        existing = _db_images(db)
        missing = [im.name for im in images if im.name not in existing or not db.exists_keypoints(existing[im.name].image_id)]
    if missing:
        raise SfMError(f"feature extraction failed for {len(missing)} image(s), first: {ds.image_path(missing[0])}")
    atomic_write_text(state_path, json.dumps({"sift": sift, "camera_ids": camera_ids}, indent=2) + "\n")
    return camera_ids


# ----------------------------------------------------------------------------- pairs


def choose_matcher(config: SfMConfig, n: int, has_odometry: bool = False) -> str:
    if config.matcher != "auto":
        return config.matcher
    if n <= config.exhaustive_max_images:
        return "exhaustive"
    if has_odometry and config.poses != "known":
        return "odometry"
    return "spatial" if config.poses == "known" else "sequential"


def spatial_pairs(images: Sequence[ImageRecord], num_images: int, max_angle_deg: float) -> list[tuple[str, str]]:
    """Each image with its nearest cameras (by centre) whose optical axes differ < max_angle."""
    posed = [im for im in images if im.cam_from_world is not None]
    if len(posed) < 2:
        return []
    P = np.stack([im.cam_from_world for im in posed])
    centers = -np.einsum("nji,nj->ni", P[:, :, :3], P[:, :, 3])
    axes = P[:, 2, :3]
    d = np.linalg.norm(centers[:, None] - centers[None], axis=-1)
    d[axes @ axes.T < np.cos(np.radians(max_angle_deg))] = np.inf
    np.fill_diagonal(d, np.inf)
    out = set()
    for i, row in enumerate(np.argsort(d, axis=1, kind="stable")[:, :num_images]):
        for j in row:
            if np.isfinite(d[i, j]):
                out.add(tuple(sorted((posed[i].name, posed[int(j)].name))))
    return sorted(out)


def sequential_pairs(names: Sequence[str], overlap: int) -> list[tuple[str, str]]:
    """Each image with its ``overlap`` successors, plus successors at 2^j beyond (loop hints)."""
    n = len(names)
    steps = set(range(1, overlap + 1)) | {2**j for j in range(overlap) if 2**j > overlap}
    return [(names[i], names[i + d]) for i in range(n) for d in sorted(steps) if i + d < n]


def exhaustive_pairs(names: Sequence[str]) -> list[tuple[str, str]]:
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]


def _kmeans(x: np.ndarray, k: int, iters: int, rng: np.random.Generator) -> np.ndarray:
    centers = x[rng.choice(len(x), size=k, replace=False)].copy()
    for _ in range(iters):
        # Unit-norm rows: nearest centre = largest dot product.
        assign = np.argmax(x @ centers.T, axis=1)
        sums = np.zeros_like(centers)
        np.add.at(sums, assign, x)
        counts = np.bincount(assign, minlength=k)
        empty = counts == 0
        sums[empty] = x[rng.choice(len(x), size=int(empty.sum()), replace=False)]
        centers = sums / np.linalg.norm(sums, axis=1, keepdims=True).clip(1e-12)
    return centers


def retrieval_pairs(
    descriptors: Mapping[str, np.ndarray], num_images: int, seed: int = 0, num_words: int = 1024
) -> list[tuple[str, str]]:
    """Top-``num_images`` neighbours per image by tf-idf bag of visual words.

    The vocabulary is trained on the map's own descriptors (no downloaded tree), which
    is enough to find the overlapping images of other sessions for a few hundred images.
    """
    names = list(descriptors)
    if len(names) < 2 or num_images <= 0:
        return []
    rng = np.random.default_rng(seed)
    per = max(1, 60000 // len(names))
    sample = []
    for n in names:
        d = descriptors[n]
        if len(d):
            sample.append(d[rng.choice(len(d), size=min(per, len(d)), replace=False)])
    x = np.concatenate(sample).astype(np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True).clip(1e-12)
    k = int(min(num_words, max(8, len(x) // 30)))
    centers = _kmeans(x, k, iters=8, rng=rng)
    hist = np.zeros((len(names), k), np.float32)
    for i, n in enumerate(names):
        d = descriptors[n].astype(np.float32)
        if len(d):
            hist[i] = np.bincount(np.argmax(d @ centers.T, axis=1), minlength=k)
    idf = np.log(len(names) / np.maximum((hist > 0).sum(0), 1))
    h = hist * idf
    h /= np.linalg.norm(h, axis=1, keepdims=True).clip(1e-12)
    sim = h @ h.T
    np.fill_diagonal(sim, -np.inf)
    top = np.argsort(-sim, axis=1, kind="stable")[:, : min(num_images, len(names) - 1)]
    out = set()
    for i, row in enumerate(top):
        for j in row:
            a, b = sorted((names[i], names[int(j)]))
            out.add((a, b))
    return sorted(out)


def retrieval_neighbours(images: Sequence[ImageRecord], config: SfMConfig) -> int:
    """Retrieval neighbours per image: the configured number, else 8 for multi-session maps, else 0."""
    if config.retrieval_num_images is not None:
        return int(config.retrieval_num_images)
    return 8 if len({im.session for im in images}) > 1 else 0


def make_pairs(
    images: Sequence[ImageRecord], matcher: str, config: SfMConfig, db_path: Path,
    odometry: Mapping[str, Any] | None = None,
) -> list[tuple[str, str]]:
    order = [im.name for im in sorted(images, key=lambda r: (r.time, r.name))]
    if matcher == "exhaustive":
        return exhaustive_pairs(order)
    if matcher == "odometry":
        if odometry is None:
            raise SfMError("the odometry matcher needs DATASET/odometry.jsonl (see mapping/odometry.py)")
        # The noisy odometry poses, never the dataset's cam_from_world (ground truth).
        odo_images = [replace(im, cam_from_world=odometry[im.name].cam_from_world) for im in images]
        spatial = spatial_pairs(odo_images, config.spatial_num_images, config.spatial_max_angle_deg)
        # plus the sequential pairs (neighbours in time and the 2^j loop hints): at a turn the view
        # direction changes faster than the spatial angle limit allows, and with spatial pairs
        # alone the model broke in two there. Wrong loop pairs are what check_pairs_with_odometry
        # removes.
        near = {tuple(sorted(p)) for p in sequential_pairs(order, config.sequential_overlap)}
        return sorted(set(spatial) | near)
    if matcher == "spatial":
        missing = [im.name for im in images if im.cam_from_world is None]
        if missing:
            raise SfMError(f"the spatial matcher needs poses; {len(missing)} map image(s) have none, first {missing[0]}")
        return spatial_pairs(images, config.spatial_num_images, config.spatial_max_angle_deg)
    pairs: set[tuple[str, str]] = set()
    if matcher == "sequential":
        pairs |= {tuple(sorted(p)) for p in sequential_pairs(order, config.sequential_overlap)}
    k = retrieval_neighbours(images, config)
    if k > 0 or matcher == "retrieval":
        with pycolmap.Database.open(db_path) as db:
            ims = _db_images(db)
            desc = {n: np.asarray(db.read_descriptors(ims[n].image_id).data) for n in order}
        k = k if k > 0 else 10
        pairs |= set(retrieval_pairs(desc, k, seed=config.seed))
    return sorted(pairs)


# ----------------------------------------------------------------------------- matching


def match(
    pairs: Sequence[tuple[str, str]], work: Path, config: SfMConfig, reused: list[str]
) -> int:
    """Match and verify every pair not yet verified in the database."""
    db_path = work / "database.db"
    with pycolmap.Database.open(db_path) as db:
        ids = {n: im.image_id for n, im in _db_images(db).items()}
        todo = [p for p in pairs if not db.exists_two_view_geometry(ids[p[0]], ids[p[1]])]
    if len(todo) < len(pairs):
        reused.append(f"matches of {len(pairs) - len(todo)}/{len(pairs)} pairs already in the database")
    if not todo:
        return len(pairs)
    mopts = pycolmap.FeatureMatchingOptions()
    mopts.use_gpu = False
    mopts.num_threads = config.num_threads
    mopts.sift.max_ratio = config.max_ratio
    # COLMAP's CPU matcher otherwise searches an approximate index whose build is randomized
    # (and shared by threads): the matches, and so the model, then change from run to run.
    mopts.sift.cpu_brute_force_matcher = config.exact_matching
    vopts = pycolmap.TwoViewGeometryOptions()
    vopts.min_num_inliers = config.min_num_matches
    vopts.ransac.random_seed = config.seed
    pairs_file = work / "pairs.txt"
    bar = _tqdm(total=len(todo), desc="matching", unit="pair")
    block = max(50, math.ceil(len(todo) / 25))
    for i in range(0, len(todo), block):
        chunk = todo[i : i + block]
        atomic_write_text(pairs_file, "".join(f"{a} {b}\n" for a, b in chunk))
        popts = pycolmap.ImportedPairingOptions()
        popts.match_list_path = str(pairs_file)
        popts.block_size = len(chunk)
        pycolmap.match_image_pairs(
            db_path,
            matching_options=mopts,
            pairing_options=popts,
            verification_options=vopts,
            device=pycolmap.Device.cpu,
        )
        bar.update(len(chunk))
    bar.close()
    atomic_write_text(pairs_file, "".join(f"{a} {b}\n" for a, b in pairs))
    return len(pairs)


def _rot_angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def _relative_pose(c1: pycolmap.Camera, p1: np.ndarray, c2: pycolmap.Camera, p2: np.ndarray,
                   seed: int) -> np.ndarray | None:
    """cam2_from_cam1 (3x4, unit baseline) of a verified pair: essential matrix from its inliers
    on normalized coordinates (OpenCV RANSAC), cheirality-checked decomposition."""
    import cv2

    if len(p1) < 8:
        return None
    x1 = np.asarray(c1.cam_from_img(p1), dtype=np.float64)
    x2 = np.asarray(c2.cam_from_img(p2), dtype=np.float64)
    f = float(c1.mean_focal_length())
    cv2.setRNGSeed(seed)
    E, mask = cv2.findEssentialMat(x1, x2, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=2.0 / f)
    if E is None or E.shape != (3, 3):
        return None
    n, R, t, _ = cv2.recoverPose(E, x1, x2, np.eye(3), mask=mask)
    if n < 8:
        return None
    return np.hstack([R, t.reshape(3, 1)])


def check_pairs_with_odometry(
    work: Path, images: Sequence[ImageRecord], odometry: Mapping[str, Any], config: SfMConfig, reused: list[str]
) -> dict[str, Any]:
    """Drop verified pairs whose two-view relative pose disagrees with the odometry's.

    Per verified pair: the relative pose of its inlier matches (``_relative_pose``) against
    cam2_from_cam1 of the odometry poses; a pair
    whose rotation differs by more than odometry_max_rotation_deg, or whose translation direction
    differs by more than odometry_max_direction_deg where the odometry baseline is long enough to
    define one, loses its two-view geometry (the raw matches stay). Idempotent: a rerun finds the
    dropped pairs gone and keeps the rest. Returns counts (recorded in map.json's notes).
    """
    db_path = work / "database.db"
    names = {im.name for im in images}
    step = {im.name: i for i, im in enumerate(sorted(images, key=lambda r: (r.time, r.name)))}
    kept = dropped = unchecked = 0
    reasons: list[str] = []
    with pycolmap.Database.open(db_path) as db:
        dbims = {n: im for n, im in _db_images(db).items() if n in names}
        by_id = {int(im.image_id): n for n, im in dbims.items()}
        cams = {int(c.camera_id): c for c in db.read_all_cameras()}
        kps: dict[int, np.ndarray] = {}
        pair_ids, geoms = db.read_two_view_geometries()
        for pid, g in zip(pair_ids, geoms):
            id1, id2 = pycolmap.pair_id_to_image_pair(int(pid))
            if int(id1) not in by_id or int(id2) not in by_id or len(g.inlier_matches) == 0:
                continue
            n1, n2 = by_id[int(id1)], by_id[int(id2)]
            if abs(step[n1] - step[n2]) <= config.sequential_overlap:
                unchecked += 1
                continue
            for i in (int(id1), int(id2)):
                if i not in kps:
                    kps[i] = np.asarray(db.read_keypoints(i)[:, :2], dtype=np.float64)
            m = np.asarray(g.inlier_matches)
            c1, c2 = cams[int(dbims[n1].camera_id)], cams[int(dbims[n2].camera_id)]
            P = _relative_pose(c1, kps[int(id1)][m[:, 0]], c2, kps[int(id2)][m[:, 1]], config.seed)
            if P is None:
                unchecked += 1  # too few inliers or no essential matrix (e.g. a pure rotation): kept
                continue
            o1, o2 = odometry[n1].cam_from_world, odometry[n2].cam_from_world
            R_odo = o2[:, :3] @ o1[:, :3].T
            t_odo = o2[:, 3] - R_odo @ o1[:, 3]
            why = None
            dr = _rot_angle_deg(P[:, :3] @ R_odo.T)
            sigma = max(odometry[n1].position_sigma_m, odometry[n2].position_sigma_m)
            if dr > config.odometry_max_rotation_deg:
                why = f"rotation {dr:.1f} deg off"
            elif np.linalg.norm(t_odo) > 4 * sigma:  # else the odometry does not define a direction
                cosang = float(P[:, 3] @ t_odo / (np.linalg.norm(P[:, 3]) * np.linalg.norm(t_odo)))
                dt = float(np.degrees(np.arccos(np.clip(cosang, -1, 1))))
                if dt > config.odometry_max_direction_deg:
                    why = f"baseline direction {dt:.0f} deg off"
            if why is None:
                kept += 1
                continue
            dropped += 1
            if len(reasons) < 5:
                reasons.append(f"{n1} - {n2}: {why}")
            db.delete_two_view_geometry(int(id1), int(id2))
    return {"kept": kept, "dropped": dropped, "unchecked": unchecked, "examples": reasons}


# ----------------------------------------------------------------------------- mapping


def _odometry_digest(images: Sequence[ImageRecord], odometry: Mapping[str, Any] | None) -> str | None:
    if odometry is None:
        return None
    h = hashlib.sha256()
    for im in sorted(images, key=lambda r: r.name):
        o = odometry[im.name]
        h.update(im.name.encode() + np.asarray(o.cam_from_world, np.float64).tobytes() + repr(o.position_sigma_m).encode())
    return h.hexdigest()[:16]


def _mapping_key(images: Sequence[ImageRecord], db_path: Path, config: SfMConfig,
                 odometry: Mapping[str, Any] | None = None) -> dict[str, Any]:
    with pycolmap.Database.open(db_path) as db:
        num_verified = int(db.num_verified_image_pairs())
        num_inliers = int(db.num_inlier_matches())
        cameras = {str(int(c.camera_id)): [float(v) for v in c.params] for c in db.read_all_cameras()}
    return {
        "odometry": _odometry_digest(images, odometry),
        "deterministic": config.deterministic,
        "cameras": cameras,
        "images": sorted(im.name for im in images),
        "num_verified_pairs": num_verified,
        "num_inlier_matches": num_inliers,
        "refine_intrinsics": config.refine_intrinsics,
        "min_num_matches": config.min_num_matches,
        "seed": config.seed,
        "mapping_retries": config.mapping_retries,
        "retry_below_fraction": config.retry_below_fraction,
        "relaxed": RELAXED_INIT,
    }


def _auto_key(images: Sequence[ImageRecord], work: Path, config: SfMConfig,
              odometry: Mapping[str, Any] | None = None) -> dict[str, Any]:
    return {**_mapping_key(images, work / "database.db", config, odometry), "poses": "auto",
            "auto_min_registered": config.auto_min_registered, "auto_max_center_error": config.auto_max_center_error,
            "auto_max_center_error_max": config.auto_max_center_error_max,
            "auto_max_rotation_error_deg": config.auto_max_rotation_error_deg,
            "auto_max_rotation_error_max_deg": config.auto_max_rotation_error_max_deg}


def write_pose_priors(db_path: Path, images: Sequence[ImageRecord], odometry: Mapping[str, Any]) -> int:
    """The odometry centres as COLMAP position priors (CARTESIAN, covariance sigma^2 I); replaces old ones."""
    with pycolmap.Database.open(db_path) as db:
        dbims = _db_images(db)
        db.clear_pose_priors()
        for im in images:
            o = odometry[im.name]
            prior = pycolmap.PosePrior(
                corr_data_id=dbims[im.name].data_id,
                position=np.asarray(o.center, dtype=np.float64),
                position_covariance=np.eye(3) * float(o.position_sigma_m) ** 2,
                coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN,
            )
            db.write_pose_prior(prior)
        return int(db.num_pose_priors())


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return doc if isinstance(doc, dict) else None


def _largest(models: Mapping[int, pycolmap.Reconstruction] | Sequence[pycolmap.Reconstruction]) -> tuple[pycolmap.Reconstruction, int]:
    recs = list(models.values()) if isinstance(models, Mapping) else list(models)
    if not recs:
        raise SfMError(
            "incremental mapping produced no model: too few verified matches between the map images "
            "(try --matcher exhaustive, more overlap between images, or more features)"
        )
    best = max(recs, key=lambda r: (r.num_reg_images(), r.num_points3D()))
    return best, len(recs)


# Forward motion (a walk down a street) leaves little parallax per pair: COLMAP's default
# initialization (tri angle >= 16 deg, forward motion <= 0.95) then finds no pair. The
# fallback accepts such pairs and keeps lower-angle points.
RELAXED_INIT = {
    "mapper.init_min_tri_angle": 4.0,
    "mapper.init_max_forward_motion": 0.99,
    "mapper.filter_min_tri_angle": 1.0,
    "triangulation.min_angle": 1.0,
}


def _pipeline_options(
    ds: Dataset, images: Sequence[ImageRecord], camera_ids: Mapping[str, int], config: SfMConfig,
    use_priors: bool = False,
) -> pycolmap.IncrementalPipelineOptions:
    opts = pycolmap.IncrementalPipelineOptions()
    opts.min_num_matches = config.min_num_matches
    opts.num_threads = 1 if config.deterministic else config.num_threads
    opts.mapper.num_threads = opts.num_threads
    # Position priors from odometry: BA keeps camera centres near them (sigma from the
    # covariance), so one wrong loop cannot bend the model; the model comes out in the
    # odometry frame.
    opts.use_prior_position = use_priors
    if use_priors:
        opts.mapper.abs_pose_min_num_inliers = config.odometry_abs_pose_min_num_inliers
        opts.mapper.abs_pose_min_inlier_ratio = config.odometry_abs_pose_min_inlier_ratio
        opts.mapper.max_reg_trials = config.odometry_max_reg_trials
    opts.random_seed = config.seed
    opts.mapper.random_seed = config.seed
    opts.triangulation.random_seed = config.seed
    opts.image_names = [im.name for im in images]
    # COLMAP drops models under 10 images; small maps are legitimate here (we keep the largest).
    opts.min_model_size = min(opts.min_model_size, 3)
    known = {camera_ids[c] for c in {im.camera for im in images} if ds.cameras[c].params is not None}
    unknown = {camera_ids[c] for c in {im.camera for im in images} if ds.cameras[c].params is None}
    if not config.refine_intrinsics and known:
        opts.constant_cameras = set(known)
        if not unknown:
            # All intrinsics are known: keep every intrinsic fixed in BA and registration.
            opts.ba_refine_focal_length = False
            opts.ba_refine_principal_point = False
            opts.ba_refine_extra_params = False
            opts.mapper.abs_pose_refine_focal_length = False
            opts.mapper.abs_pose_refine_extra_params = False
    return opts


def _read_models(dirs: Sequence[Path]) -> list[pycolmap.Reconstruction]:
    out = []
    for d in dirs:
        rec = pycolmap.Reconstruction()
        rec.read(d)
        out.append(rec)
    return out


def _done_record(sparse: Path, key: Mapping[str, Any]) -> tuple[dict[str, Any], list[Path]]:
    """``sparse/done.json`` (``{}`` if absent or unreadable) and its model folders when the record
    is for ``key`` and they all exist (else ``[]``): the resume check of both model builders."""
    done_path = sparse / "done.json"
    try:
        done = json.loads(done_path.read_text()) if done_path.exists() else {}
    except json.JSONDecodeError:
        done = {}
    dirs = [sparse / d for d in done.get("models", [])]
    ok = done.get("key") == key and dirs and all(d.is_dir() for d in dirs)
    return done, dirs if ok else []


def reconstruct(
    ds: Dataset,
    images: Sequence[ImageRecord],
    work: Path,
    camera_ids: Mapping[str, int],
    config: SfMConfig,
    reused: list[str],
    notes: list[str] | None = None,
    odometry: Mapping[str, Any] | None = None,
) -> tuple[pycolmap.Reconstruction, int]:
    """Incremental mapping; retried with a relaxed initialization (and other seeds) while
    fewer than ``config.retry_below_fraction`` of the images register."""
    db_path = work / "database.db"
    sparse = work / "sparse"
    done_path = sparse / "done.json"
    key = {**_mapping_key(images, db_path, config, odometry), "poses": "sfm"}
    done, dirs = _done_record(sparse, key)
    if done.get("key") == key and done.get("failed"):
        reused.append(f"mapping already tried ({sparse})")
        raise SfMError(done["failed"])
    if dirs:
        reused.append(f"model already reconstructed ({sparse})")
        if notes is not None and done.get("attempt") != "default":
            notes.append(f"mapping used the {done.get('attempt')} initialization")
        return _largest(_read_models(dirs))
    if sparse.exists():
        shutil.rmtree(sparse)
    sparse.mkdir(parents=True)
    if odometry is not None:
        write_pose_priors(db_path, images, odometry)

    best: tuple[pycolmap.Reconstruction, int] | None = None
    best_attempt, best_dirs = "", []
    # COLMAP's choice among candidate initial pairs is random; on hard (forward-motion)
    # sequences one seed finds a good pair where another does not, so retry a few.
    attempts = [("default", {}, config.seed)] + [
        (f"relaxed-seed{config.seed + i}", RELAXED_INIT, config.seed + i) for i in range(config.mapping_retries)
    ]
    for attempt, overrides, seed in attempts:
        opts = _pipeline_options(ds, images, camera_ids, config, use_priors=odometry is not None)
        opts.random_seed = opts.mapper.random_seed = opts.triangulation.random_seed = seed
        for dotted, value in overrides.items():
            group, name = dotted.split(".")
            setattr(getattr(opts, group), name, value)
        out = sparse / attempt
        out.mkdir()
        pycolmap.set_random_seed(seed)
        bar = _tqdm(total=len(images), desc=f"mapping ({attempt})", unit="img")
        models = pycolmap.incremental_mapping(
            db_path, ds.root / "images", out, options=opts, next_image_callback=lambda: bar.update(1)
        )
        bar.close()
        if models:
            cand = _largest(models)
            if best is None or cand[0].num_reg_images() > best[0].num_reg_images():
                best, best_attempt = cand, attempt
                best_dirs = [f"{attempt}/{k}" for k in sorted(models)]
            if best[0].num_reg_images() >= config.retry_below_fraction * len(images):
                break
    if best is None:
        try:
            _largest([])  # raises with the explanation
        except SfMError as e:
            # Remembered, so that a rerun (or --poses auto falling back) does not retry it.
            atomic_write_text(done_path, json.dumps({"key": key, "failed": str(e)}) + "\n")
            raise
    assert best is not None
    if best_attempt != "default" and notes is not None:
        notes.append(f"mapping used the {best_attempt} initialization (the default registered too few images)")
    atomic_write_text(done_path, json.dumps({"key": key, "attempt": best_attempt, "models": best_dirs}) + "\n")
    return best


def triangulate_known(
    ds: Dataset,
    images: Sequence[ImageRecord],
    work: Path,
    camera_ids: Mapping[str, int],
    config: SfMConfig,
    reused: list[str],
) -> tuple[pycolmap.Reconstruction, int]:
    """Points triangulated from the dataset's map poses (kept fixed), matches from the database."""
    db_path = work / "database.db"
    sparse = work / "sparse_known"  # beside an SfM model, so auto can resume either
    done_path = sparse / "done.json"
    key = {**_mapping_key(images, db_path, config), "poses": "known"}
    _, dirs = _done_record(sparse, key)
    if dirs:
        reused.append(f"model already triangulated ({sparse})")
        return _largest(_read_models(dirs))
    missing = [im.name for im in images if im.cam_from_world is None]
    if missing:
        raise SfMError(f"--poses known needs cam_from_world for every map image; {len(missing)} have none, "
                       f"first {missing[0]}")
    if sparse.exists():
        shutil.rmtree(sparse)
    (sparse / "known").mkdir(parents=True)
    poses = {im.name: np.asarray(im.cam_from_world, dtype=np.float64) for im in images}
    out = _triangulate_with_poses(ds, images, db_path, camera_ids, config, poses, sparse / "known",
                                  config.known_max_reproj_error, config.known_min_tri_angle)
    out.write(sparse / "known")
    atomic_write_text(done_path, json.dumps({"key": key, "attempt": "known", "models": ["known"]}) + "\n")
    return out, 1


def _triangulate_with_poses(
    ds: Dataset,
    images: Sequence[ImageRecord],
    db_path: Path,
    camera_ids: Mapping[str, int],
    config: SfMConfig,
    poses: Mapping[str, np.ndarray],
    out_dir: Path,
    max_reproj_error: float,
    min_tri_angle: float,
) -> pycolmap.Reconstruction:
    """Points triangulated from the database's matches with ``poses`` (name -> cam_from_world)
    kept fixed; every image of ``images`` gets its pose from ``poses``."""
    rec = pycolmap.Reconstruction()
    with pycolmap.Database.open(db_path) as db:
        cams = {int(c.camera_id): c for c in db.read_all_cameras()}
        dbims = _db_images(db)
        for cid in sorted({int(camera_ids[im.camera]) for im in images}):
            rec.add_camera_with_trivial_rig(cams[cid])
        for im in images:
            d = dbims[im.name]
            kp = db.read_keypoints(d.image_id)[:, :2].astype(np.float64)
            image = pycolmap.Image(name=im.name, keypoints=kp, camera_id=d.camera_id, image_id=d.image_id)
            rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(np.asarray(poses[im.name], dtype=np.float64)))
    opts = _pipeline_options(ds, images, camera_ids, config)
    # With the poses known, a point seen in two images is as well determined as its
    # triangulation angle allows (the angle and reprojection filters still apply).
    opts.triangulation.ignore_two_view_tracks = False
    opts.triangulation.min_angle = opts.mapper.filter_min_tri_angle = min_tri_angle
    opts.mapper.filter_max_reproj_error = max_reproj_error
    opts.triangulation.merge_max_reproj_error = opts.triangulation.complete_max_reproj_error = max_reproj_error
    out_dir.mkdir(parents=True, exist_ok=True)
    return pycolmap.triangulate_points(rec, db_path, ds.root / "images", out_dir,
                                       clear_points=True, options=opts, refine_intrinsics=False)


# ----------------------------------------------------------------------------- entry


def run_sfm(
    ds: Dataset,
    images: Sequence[ImageRecord],
    work: str | os.PathLike,
    config: SfMConfig | Mapping[str, Any] | None = None,
    verbose: bool = False,
    log: Callable[[str], None] = print,
    ray: str | None = None,
) -> SfMResult:
    """Features, matching and incremental mapping of ``images``; resumes from ``work``.

    ``ray``: extract the SIFT on that Ray cluster (``mapping.ray_extract``; the same database)."""
    cfg = SfMConfig.from_any(config)
    quiet_colmap(verbose)
    if len(images) < 2:
        raise SfMError(f"{ds.root}: need at least 2 map images to reconstruct, got {len(images)}")
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    reused: list[str] = []
    timings: dict[str, float] = {}

    t = time.perf_counter()
    camera_ids = extract(ds, images, work, cfg, reused, ray=ray)
    timings["sift_s"] = time.perf_counter() - t

    notes: list[str] = []
    odometry = load_odometry_for(ds, images, cfg, notes)
    t = time.perf_counter()
    matcher = choose_matcher(cfg, len(images), odometry is not None)
    pairs = make_pairs(images, matcher, cfg, work / "database.db", odometry)
    timings["pairs_s"] = time.perf_counter() - t
    t = time.perf_counter()
    num_pairs = match(pairs, work, cfg, reused)
    if odometry is not None:
        chk = check_pairs_with_odometry(work, images, odometry, cfg, reused)
        if chk["dropped"]:
            notes.append(f"odometry check: dropped {chk['dropped']} of {chk['kept'] + chk['dropped']} verified pairs "
                         f"whose relative pose disagrees with the odometry (e.g. {chk['examples'][0]})")
    timings["matching_s"] = time.perf_counter() - t

    t = time.perf_counter()
    has_poses = all(im.cam_from_world is not None for im in images)
    poses, check = cfg.poses, None
    if poses == "auto":
        poses = "sfm"
        auto_path = work / "auto.json"
        prev = _read_json(auto_path) if has_poses else None
        if not has_poses:
            rec, num_models = sfm_with_odometry(ds, images, work, camera_ids, cfg, reused, notes, odometry)
        elif prev is not None and prev.get("key") == _auto_key(images, work, cfg, odometry):
            # The fallback's extra matches changed the database, so the SfM attempt's own
            # cache key no longer matches: reuse the decision instead of mapping again.
            check = prev["check"]
            poses = "known"
            reused.append(f"SfM check already done ({auto_path})")
            notes.append(f"SfM {check['fallback_reason']} in an earlier run: triangulating with the dataset's "
                         "map poses (--poses known)")
        else:
            try:
                rec, num_models = sfm_with_odometry(ds, images, work, camera_ids, cfg, reused, notes, odometry)
                check = compare_with_poses(rec, images)
                why = check_sfm(check, cfg, len(images))
            except SfMError as e:
                why = f"failed ({e})"
                check = {"error": str(e)}
            if why is not None:
                check["fallback_reason"] = why
                notes.append(f"SfM {why}: triangulating with the dataset's map poses instead (--poses known)")
                poses = "known"
                if choose_matcher(cfg, len(images)) != "exhaustive":
                    t_match = time.perf_counter()
                    extra = spatial_pairs(images, cfg.spatial_num_images, cfg.spatial_max_angle_deg)
                    num_pairs = match(sorted(set(pairs) | set(extra)), work, cfg, reused)
                    dt = time.perf_counter() - t_match
                    timings["matching_s"] += dt
                    t += dt  # keep mapping_s for mapping
                atomic_write_text(auto_path, json.dumps({"key": _auto_key(images, work, cfg, odometry), "check": check},
                                                        indent=1, default=float) + "\n")
    if poses == "known":
        rec, num_models = triangulate_known(ds, images, work, camera_ids, cfg, reused)
        if cfg.poses == "known":
            notes.append("poses: the dataset's map poses, kept fixed (points triangulated)")
    elif poses == "sfm" and cfg.poses == "sfm":
        rec, num_models = sfm_with_odometry(ds, images, work, camera_ids, cfg, reused, notes, odometry)
    timings["mapping_s"] = time.perf_counter() - t
    for line in reused:
        log(f"reused: {line}")
    for line in notes:
        log(line)
    return SfMResult(rec, work / "database.db", dict(camera_ids), matcher, num_pairs, timings, reused, num_models,
                     notes, poses, check)


def sfm_with_odometry(
    ds: Dataset,
    images: Sequence[ImageRecord],
    work: Path,
    camera_ids: Mapping[str, int],
    config: SfMConfig,
    reused: list[str],
    notes: list[str],
    odometry: Mapping[str, Any] | None,
) -> tuple[pycolmap.Reconstruction, int]:
    """The SfM model: incremental mapping without odometry; with it, as config.odometry_mapping says."""
    if odometry is None:
        return reconstruct(ds, images, work, camera_ids, config, reused, notes, odometry)
    start, num_models = None, 1
    if config.odometry_mapping != "seeded":
        start, num_models = reconstruct(ds, images, work, camera_ids, config, reused, notes, odometry)
        start = drop_inconsistent_with_odometry(start, odometry, config, notes)
        if config.odometry_mapping == "mapper":
            return start, num_models
    rec = adjust_with_odometry(ds, images, work, camera_ids, config, odometry, reused, notes, start)
    return drop_inconsistent_with_odometry(rec, odometry, config, notes), num_models


def adjust_with_odometry(
    ds: Dataset,
    images: Sequence[ImageRecord],
    work: Path,
    camera_ids: Mapping[str, int],
    config: SfMConfig,
    odometry: Mapping[str, Any],
    reused: list[str],
    notes: list[str],
    start: pycolmap.Reconstruction | None = None,
) -> pycolmap.Reconstruction:
    """Rounds of triangulation and odometry-prior bundle adjustment (see SfMConfig.odometry_mapping),
    from the odometry poses or from ``start``'s; cached in WORK/sparse_odometry."""
    from presist.mapping.odometry_ba import OdometryBAError, bundle_adjust_with_odometry, drop_bad_observations, to_odometry_frame

    db_path = work / "database.db"
    sparse = work / "sparse_odometry"
    done_path = sparse / "done.json"
    registered = [] if start is None else sorted(im.name for im in start.images.values() if im.has_pose)
    key = {**_mapping_key(images, db_path, config, odometry), "poses": f"odometry-{config.odometry_mapping}",
           "start": hashlib.sha256("\n".join(registered).encode()).hexdigest()[:16],
           "rounds": list(config.odometry_rounds), "min_tri_angle": config.odometry_min_tri_angle,
           "ba_iterations": config.odometry_ba_iterations}
    _, dirs = _done_record(sparse, key)
    if dirs:
        reused.append(f"odometry bundle adjustment already done ({sparse})")
        return _largest(_read_models(dirs))[0]
    poses: dict[str, np.ndarray] = {}
    if start is not None and registered:
        try:
            to_odometry_frame(start, odometry)
            poses = {im.name: np.asarray(im.cam_from_world().matrix()) for im in start.images.values() if im.has_pose}
        except OdometryBAError as e:
            notes.append(f"the mapper's model was not used as the start ({e})")
    seeded = [im.name for im in images if im.name not in poses]
    poses.update({n: np.asarray(odometry[n].cam_from_world, dtype=np.float64) for n in seeded})
    if sparse.exists():
        shutil.rmtree(sparse)
    stats = []
    for k, max_err in enumerate(config.odometry_rounds):
        out = _triangulate_with_poses(ds, images, db_path, camera_ids, config, poses, sparse / f"round{k}", max_err,
                                      config.odometry_min_tri_angle)
        try:
            stats.append({"max_reproj_error": max_err, **bundle_adjust_with_odometry(out, odometry, config.odometry_ba_iterations)})
        except OdometryBAError as e:
            raise SfMError(f"odometry bundle adjustment: {e}") from None
        poses = {im.name: np.asarray(im.cam_from_world().matrix()) for im in out.images.values()}
        shutil.rmtree(sparse / f"round{k}", ignore_errors=True)
    dropped = drop_bad_observations(out, config.odometry_rounds[-1])
    (sparse / "model").mkdir(parents=True, exist_ok=True)
    out.write(sparse / "model")
    atomic_write_text(done_path, json.dumps({"key": key, "attempt": "odometry", "models": ["model"],
                                             "seeded": seeded, "rounds": stats, "dropped_observations": dropped},
                                            default=float) + "\n")
    how = ("every camera from its odometry pose" if start is None else
           f"{len(images) - len(seeded)} cameras from the mapper, {len(seeded)} from their odometry pose")
    notes.append(f"odometry bundle adjustment ({len(stats)} rounds of triangulation + pose-prior BA, {how}): "
                 f"{out.num_points3D()} points, {sum(st['seconds'] for st in stats):.0f} s of BA")
    return out


def drop_inconsistent_with_odometry(
    rec: pycolmap.Reconstruction, odometry: Mapping[str, Any], config: SfMConfig, notes: list[str]
) -> pycolmap.Reconstruction:
    """Deregister images whose SfM pose disagrees with their odometry pose (see SfMConfig)."""
    from presist.mapping.odometry_ba import OdometryBAError, fit_to_odometry
    from presist.mapping.sim3 import pose_errors

    try:
        regs, est, odo, sim3 = fit_to_odometry(rec, odometry)
    except OdometryBAError:  # fewer than 3 images, or no Sim3: nothing to check against
        return rec
    dc, dr = pose_errors([sim3.transform_pose(P) for P in est], odo)
    sig = np.array([odometry[im.name].position_sigma_m for im in regs])
    bad = (dr > config.odometry_max_rotation_deg) | (dc > config.odometry_max_center_sigmas * sig)
    for im in (im for im, b in zip(regs, bad) if b):
        rec.deregister_frame(im.frame_id)
    if bad.any():
        worst = regs[int(np.argmax(np.where(bad, dr, -1.0)))].name
        notes.append(f"odometry check: deregistered {int(bad.sum())} image(s) whose SfM pose is off their odometry "
                     f"(> {config.odometry_max_rotation_deg:g} deg or > {config.odometry_max_center_sigmas:g} "
                     f"sigma; worst {worst}, {dr[bad].max():.1f} deg)")
    return rec


def load_odometry_for(ds: Dataset, images: Sequence[ImageRecord], config: SfMConfig,
                      notes: list[str]) -> dict[str, Any] | None:
    """DATASET/odometry.jsonl for the map images when config.odometry is auto and it covers them all."""
    if config.odometry == "off":
        return None
    from presist.mapping.odometry import OdometryError, read_odometry

    try:
        odo = read_odometry(ds.root)
    except OdometryError as e:
        raise SfMError(f"{e} (fix the file, or map with odometry off)") from None
    if odo is None:
        return None
    missing = [im.name for im in images if im.name not in odo]
    if missing:
        notes.append(f"odometry.jsonl lacks {len(missing)} of {len(images)} map images (first {missing[0]}): "
                     "not used (pairs and priors need every image)")
        return None
    sig = sorted({odo[im.name].position_sigma_m for im in images})
    notes.append(f"odometry: {len(images)} map poses from odometry.jsonl (position sigma {sig[0]:g}"
                 f"{'' if len(sig) == 1 else f'-{sig[-1]:g}'} m) as spatial pairs and pose priors")
    return {im.name: odo[im.name] for im in images}


def check_sfm(check: Mapping[str, Any], config: SfMConfig, n_images: int) -> str | None:
    """Why an SfM model fails the --poses auto test against the dataset's poses, or None.

    A model is accepted when it registers >= auto_min_registered of the map images and, after
    the Sim3, its camera centres are within auto_max_center_error (median) and
    auto_max_center_error_max (worst) of the extent of the true centres and its rotations within
    auto_max_rotation_error_deg (median) and auto_max_rotation_error_max_deg (worst). The median
    alone passed a bent model (issue 13: 4.6 % median centre error against a 5 % threshold, while
    its rotations were 3.9 deg off at the median and 11.4 deg at worst); a bend shows in the
    rotations and the worst cameras first, and rotation errors above a degree put the map's
    points (and every pose localized against them) visibly off.
    """
    reasons = []
    if check["registered_fraction"] < config.auto_min_registered:
        reasons.append(f"registered {check['registered']}/{n_images} images (< {100 * config.auto_min_registered:.0f}%)")
    rel = check.get("center_error_median_rel", float("inf"))
    if not math.isfinite(rel):
        return "; ".join(reasons + ["no Sim3 to the dataset's poses could be fitted"])
    limits = (
        ("center_error_median_rel", config.auto_max_center_error, 100.0, "% of the extent", "median camera centre"),
        ("center_error_max_rel", config.auto_max_center_error_max, 100.0, "% of the extent", "worst camera centre"),
        ("rotation_error_median_deg", config.auto_max_rotation_error_deg, 1.0, " deg", "median rotation"),
        ("rotation_error_max_deg", config.auto_max_rotation_error_max_deg, 1.0, " deg", "worst rotation"),
    )
    for key, limit, scale, unit, what in limits:
        v = check.get(key)
        if v is not None and v > limit:
            reasons.append(f"{what} {scale * v:.2f}{unit} off the dataset's poses after the Sim3 "
                           f"(> {scale * limit:g}{unit})")
    return "; ".join(reasons) if reasons else None


def compare_with_poses(rec: pycolmap.Reconstruction, images: Sequence[ImageRecord]) -> dict[str, Any]:
    """How an SfM model agrees with the images' given poses (after a Sim3)."""
    by_name = {im.name: im for im in images}
    est, gt = [], []
    for im in rec.images.values():
        r = by_name.get(im.name)
        if im.has_pose and r is not None and r.cam_from_world is not None:
            est.append(np.asarray(im.cam_from_world().matrix()))
            gt.append(r.cam_from_world)
    all_gt = [r.cam_from_world for r in images if r.cam_from_world is not None]
    return compare_poses(est, gt, all_gt, len(images))


def compare_poses(est: Sequence[np.ndarray], gt: Sequence[np.ndarray], all_gt: Sequence[np.ndarray],
                  n_images: int) -> dict[str, Any]:
    """Registered cam_from_world poses ``est`` against their given poses ``gt`` after a Sim3:
    centre errors (absolute and / extent of all given centres) and rotation errors, median and max."""
    from presist.mapping.sim3 import Sim3Error, fit_sim3_to_poses, pose_errors

    out: dict[str, Any] = {"registered": len(est), "registered_fraction": len(est) / max(1, n_images)}
    G = np.stack(all_gt)
    centers = -np.einsum("nji,nj->ni", G[:, :, :3], G[:, :, 3])
    extent = float(np.linalg.norm(centers.max(0) - centers.min(0)))
    out["gt_extent"] = extent
    try:
        if len(est) < 3:
            raise Sim3Error("fewer than 3 registered images")
        sim3 = fit_sim3_to_poses(np.stack(est), np.stack(gt))
    except Sim3Error:
        out["center_error_median_rel"] = float("inf")
        return out
    dc, dr = pose_errors([sim3.transform_pose(P) for P in est], gt)
    out.update(center_error_median=float(np.median(dc)), center_error_max=float(np.max(dc)),
               rotation_error_median_deg=float(np.median(dr)), rotation_error_max_deg=float(np.max(dr)),
               center_error_median_rel=float(np.median(dc) / extent) if extent > 0 else 0.0,
               center_error_max_rel=float(np.max(dc) / extent) if extent > 0 else 0.0)
    return out


def config_dict(config: SfMConfig) -> dict[str, Any]:
    d = asdict(config)
    d["sift"] = resolve_conf(config.sift)
    return d
