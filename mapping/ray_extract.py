"""``presist map ... --ray ADDRESS``: the SIFT of the map images computed as Ray tasks.

Each task runs COLMAP's own extractor (``pycolmap.extract_features``, the serial run's options) on a
chunk of images into a private temporary database and sends back each image's keypoints and
descriptors. The driver then fills the work database the way the serial run does: the same chunks
in the same order, each imported with the serial run's reader options (``pycolmap.import_images``:
the same cameras, images and frames), the features written for each image, and the ids put in name
order (``sfm.order_new_images``), so the database (and the map built from it) is the serial one's.

A task is pure (its own temporary database), so a worker that dies mid-task is simply rerun
(``ray_cluster.RETRIES`` times) and nothing reaches the work database twice. The dataset's
``images/`` folder must be readable from every worker (on a cluster: a shared file system).
"""
from __future__ import annotations

import shutil
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

__all__ = ["extract_chunk", "extract_features_ray"]


def _reader(reader: dict[str, Any]) -> pycolmap.ImageReaderOptions:
    r = pycolmap.ImageReaderOptions()
    r.camera_model = reader["camera_model"]
    r.default_focal_length_factor = reader["default_focal_length_factor"]
    if reader.get("existing_camera_id") is not None:
        r.existing_camera_id = int(reader["existing_camera_id"])
    elif reader.get("camera_params"):
        r.camera_params = reader["camera_params"]
    return r


def extract_chunk(images_dir: str, names: list[str], reader: dict[str, Any], sift: dict[str, Any],
                  num_threads: int) -> dict[str, tuple[np.ndarray, pycolmap.FeatureDescriptors]]:
    """SIFT of ``names`` with COLMAP's extractor into a temporary database: name -> (keypoints,
    descriptors as COLMAP stores them)."""
    from presist.mapping.features import sift_options

    tmp = Path(tempfile.mkdtemp(prefix="presist-sift-"))
    try:
        opts = sift_options(sift)
        opts.num_threads = num_threads
        # A private database has no camera yet: the reader's known parameters (or COLMAP's guess).
        r = dict(reader, existing_camera_id=None)
        pycolmap.extract_features(tmp / "database.db", images_dir, image_names=list(names),
                                  camera_mode=pycolmap.CameraMode.SINGLE, reader_options=_reader(r),
                                  extraction_options=opts, device=pycolmap.Device.cpu)
        out = {}
        with pycolmap.Database.open(tmp / "database.db") as db:
            for im in db.read_all_images():
                d = db.read_descriptors(im.image_id)
                out[im.name] = (np.asarray(db.read_keypoints(im.image_id)),
                                pycolmap.FeatureDescriptors(type=d.type, data=np.asarray(d.data)))
        return out
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def extract_features_ray(address: str, db_path: Path, images_dir: Path,
                         chunks: Sequence[tuple[str, list[str], dict[str, Any]]], sift: dict[str, Any],
                         num_threads: int, camera_ids: dict[str, int],
                         on_chunk: Callable[[list[str]], None] | None = None) -> dict[str, int]:
    """``chunks``: (dataset camera id, names, reader options without the camera id) in the serial
    run's order; ``camera_ids`` (dataset camera -> COLMAP camera, updated and returned) gives each
    chunk of a known camera its ``existing_camera_id``, as the serial run does."""
    import ray

    from presist.mapping.ray_cluster import RETRIES, connect

    connect(address)
    task = ray.remote(num_cpus=1, max_retries=RETRIES)(extract_chunk)
    threads = 1 if num_threads in (-1, 0) else num_threads  # one task per core
    refs = [task.remote(str(images_dir), names, reader, sift, threads) for _, names, reader in chunks]
    for (cam, names, reader), ref in zip(chunks, refs):
        feats = ray.get(ref)
        missing = [n for n in names if n not in feats]
        if missing:
            raise RuntimeError(f"SIFT on Ray: COLMAP did not import {images_dir / missing[0]}")
        pycolmap.import_images(db_path, images_dir, camera_mode=pycolmap.CameraMode.SINGLE, image_names=names,
                               options=_reader({**reader, "existing_camera_id": camera_ids.get(cam)}))
        with pycolmap.Database.open(db_path) as db:
            for n in names:
                im = db.read_image_with_name(n)
                kp, desc = feats[n]
                db.write_keypoints(im.image_id, np.ascontiguousarray(kp, dtype=np.float32))
                db.write_descriptors(im.image_id, desc)
                camera_ids.setdefault(cam, int(im.camera_id))
        if on_chunk is not None:
            on_chunk(names)
    return camera_ids
