"""One SIFT configuration shared by the map (COLMAP database) and the query images.

Descriptors everywhere are COLMAP's database format: ``uint8`` (M, 128), RootSIFT
(L1-root normalized, unit L2 norm) scaled by 512 and clipped to 255. Keypoints leave
this module in OpenCV pixel coordinates (pixel centres at integers).
"""
from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import numpy as np
import pycolmap

from presist.mapping.dataset import colmap_to_opencv_px

# max_num_features 8192 / first_octave -1 (upsample once) keeps small synthetic frames
# (~640 px) dense enough to register; max_image_size caps large photos the same way
# for map and query so that both see features at the same scales.
default_conf: dict[str, Any] = {
    "max_num_features": 8192,
    "first_octave": -1,
    "num_octaves": 4,
    "octave_resolution": 3,
    "peak_threshold": 0.02 / 3,
    "edge_threshold": 10.0,
    "max_num_orientations": 2,
    "upright": False,
    "max_image_size": 3200,
    "num_threads": -1,
}

DESCRIPTOR_SCALE = 512.0  # COLMAP: uint8 = min(255, round(512 * float_descriptor))

# Extractor names (map.json "descriptors" "extractor") whose descriptors the query SIFT matches:
# hloc's "sift" conf is DoG + RootSIFT, as this module's.
SIFT_EXTRACTORS = ("sift", "rootsift")


def descriptor_extractor(meta: Mapping[str, Any]) -> str:
    """The extractor of a map's descriptors from its map.json: the recorded ``extractor``; else
    ``sift`` for a map without one whose descriptors are COLMAP's uint8 SIFT (``presist map``,
    ``attach --database``) or that does not describe them (the map format's default: a map built in
    memory), ``none`` without descriptors, ``unknown`` otherwise (e.g. hloc's)."""
    d = meta.get("descriptors")
    if not d:
        return "sift"
    if d.get("extractor"):
        return str(d["extractor"])
    kind = str(d.get("kind", "none"))
    if kind == "none":
        return "none"
    return "sift" if "SIFT" in kind and d.get("dtype", "uint8") == "uint8" else "unknown"

_SIFT_KEYS = (
    "max_num_features",
    "first_octave",
    "num_octaves",
    "octave_resolution",
    "peak_threshold",
    "edge_threshold",
    "max_num_orientations",
    "upright",
)


class FeatureConfigError(ValueError):
    pass


def resolve_conf(conf: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """``default_conf`` updated with ``conf``; unknown keys are an error (typos would be silent)."""
    out = dict(default_conf)
    for key, value in (conf or {}).items():
        if key not in default_conf:
            raise FeatureConfigError(
                f"SIFT option {key!r} is unknown; valid options: {', '.join(default_conf)}"
            )
        out[key] = value
    return out


def sift_options(conf: Mapping[str, Any] | None = None) -> pycolmap.FeatureExtractionOptions:
    """pycolmap FeatureExtractionOptions for ``conf`` (CPU only)."""
    c = resolve_conf(conf)
    opts = pycolmap.FeatureExtractionOptions()
    opts.use_gpu = False
    opts.max_image_size = int(c["max_image_size"])
    opts.num_threads = int(c["num_threads"])
    for key in _SIFT_KEYS:
        setattr(opts.sift, key, type(getattr(opts.sift, key))(c[key]))
    return opts


_extractors: dict[tuple, Any] = {}


def _extractor(conf: dict[str, Any]) -> Any:
    key = tuple(sorted((k, v) for k, v in conf.items() if k != "max_image_size"))
    if key not in _extractors:
        _extractors.clear()  # one config at a time in practice; don't hoard extractors
        _extractors[key] = pycolmap.FeatureExtractor.create(sift_options(conf), pycolmap.Device.cpu)
    return _extractors[key]


def _to_gray_uint8(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 3:
        if img.shape[2] == 4:
            img = img[:, :, :3]
        if img.dtype != np.uint8:
            f = img.astype(np.float64)
            img = np.clip(np.rint(f * 255.0 if f.size and f.max() <= 1.0 else f), 0, 255).astype(np.uint8)
        # COLMAP's own RGB -> grey (not OpenCV's): features then equal the map's exactly.
        rgb = np.ascontiguousarray(img[:, :, ::-1])
        img = np.asarray(pycolmap.Bitmap.from_array(rgb).clone_as_grey().to_array()).reshape(img.shape[:2])
    if img.ndim != 2:
        raise ValueError(f"extract_sift: expected a (H, W) or (H, W, 3) image, got shape {img.shape}")
    if img.dtype != np.uint8:
        f = img.astype(np.float64)
        # Float images are taken as [0, 1] (as pycolmap does), anything larger as [0, 255].
        if f.size and f.max() <= 1.0:
            f = f * 255.0
        img = np.clip(np.rint(f), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(img)


def load_gray(path: str | os.PathLike) -> np.ndarray:
    """An image file as COLMAP's extractor sees it (uint8 grey, COLMAP's decoder and weights)."""
    bitmap = pycolmap.Bitmap.read(str(path), False)
    if bitmap is None:
        raise ValueError(f"{path}: cannot be read as an image")
    return np.ascontiguousarray(np.asarray(bitmap.to_array()).reshape(bitmap.height, bitmap.width))


def extract_sift(
    image: np.ndarray, conf: Mapping[str, Any] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """SIFT on one image with the map's options.

    ``image``: colour BGR (H, W, 3) as OpenCV loads it, or grey (H, W) uint8 / float in
    [0, 1]. Colour is converted to grey the way COLMAP does (``load_gray(path)`` too), so a
    map image gives exactly its database features; OpenCV's own grey differs slightly.
    Returns ``(keypoints (M, 2) float64 OpenCV pixels, descriptors (M, 128) uint8)``.
    Images larger than ``max_image_size`` are downscaled first, exactly as COLMAP's
    extractor does for the map, and keypoints are scaled back to full resolution.
    """
    c = resolve_conf(conf)
    gray = _to_gray_uint8(image)
    h, w = gray.shape
    max_size = int(c["max_image_size"])
    sx = sy = 1.0
    if max_size > 0 and max(h, w) > max_size:
        scale = max_size / max(h, w)
        nw, nh = max(1, round(w * scale)), max(1, round(h * scale))
        bitmap = pycolmap.Bitmap.from_array(gray)
        bitmap.rescale(nw, nh)  # in place; COLMAP's extractor uses the same (bilinear) filter
        gray = np.ascontiguousarray(np.asarray(bitmap.to_array()).reshape(nh, nw))
        sx, sy = w / nw, h / nh
    kps, descs = _extractor(c).extract_from_uint8_array(gray)
    kp = pycolmap.keypoints_to_matrix(kps).astype(np.float64)
    desc = np.asarray(descs.data)
    if desc.dtype != np.uint8:
        desc = np.clip(np.rint(desc * DESCRIPTOR_SCALE), 0, 255).astype(np.uint8)
    if kp.shape[0] == 0:
        return np.zeros((0, 2)), np.zeros((0, 128), np.uint8)
    xy = kp[:, :2] * np.array([sx, sy])  # COLMAP coordinates scale exactly (no half-pixel shift)
    return colmap_to_opencv_px(xy), np.ascontiguousarray(desc.reshape(-1, 128))


def descriptors_to_float(desc: np.ndarray) -> np.ndarray:
    """uint8 database descriptors -> float32 unit-L2 rows (for dot-product matching)."""
    f = np.asarray(desc, dtype=np.float32)
    n = np.linalg.norm(f, axis=1, keepdims=True)
    return f / np.maximum(n, 1e-12)
