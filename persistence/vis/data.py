"""Plain-array inputs of PreSIST-Vis: an image, its instance-id image, mask ids, optional targets.

Nothing here knows the dataset format (``mapping.priors_vis`` reads datasets and priors files and
hands over arrays). Each image is prepared once at the model's resolution: the pixels resized,
each mask turned into soft patch-grid weights (the fraction of each patch cell's pixels in the
original image that the mask covers), and the targets encoded.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from presist.persistence.vis.model import VisError, encode_targets

__all__ = ["VisImage", "mask_boxes", "patch_weights", "prepare_image", "split_by_image"]


@dataclass
class VisImage:
    """One image at model resolution with all the masks to predict (and, for training, targets)."""

    name: str
    image: np.ndarray  # (3, H, W) uint8
    weights: np.ndarray  # (M, gh, gw) float32, each mask's soft patch weights (sum > 0)
    mask_ids: np.ndarray  # (M,) int64
    labels: np.ndarray | None = None  # (H, W) int32 instance ids at model resolution (masked_only)
    z: np.ndarray | None = None  # (M, 2) float32 raw targets (log q25, log(q75/q25 - 1))
    confidence: np.ndarray | None = None  # (M,) float32 teacher confidence, NaN where unknown
    # (M, 4) float32 bounding boxes (x0, y0, x1, y1) as fractions of the image's width / height
    # (pixel edges, from the full-resolution mask): where the context crop of each mask is taken.
    boxes: np.ndarray | None = None
    # (M,) float32 log q25 that decides each mask's balance bin in training (None: its own target's).
    # Why another one: with remaining-life labels an object's label depends on its unseen age, and
    # weighing a mask by how rare its own label is upweights the shelf items that happen to have
    # little life left, which pulls the whole context's prediction down; binned by its context's
    # lifetime (oracle-context), every context is balanced and within one the fit stays a median.
    balance_key: np.ndarray | None = None

    @property
    def n_masks(self) -> int:
        return int(len(self.mask_ids))


def patch_weights(label_map: np.ndarray, mask_ids: np.ndarray, grid: tuple[int, int], where: str = "image") -> np.ndarray:
    """(M, gh, gw) fraction of each patch cell covered by each mask, from the full-resolution ids.

    Exact area fractions (one bincount over the labelled pixels), so a mask smaller than a patch
    still gets a positive weight in the cell it lies in. A mask with no pixels is an error.
    """
    label_map = np.asarray(label_map)
    if label_map.ndim != 2:
        raise VisError(f"{where}: the instance mask must be a 2-D id image, got shape {label_map.shape}")
    h, w = label_map.shape
    gh, gw = grid
    ids = np.asarray(mask_ids, dtype=np.int64).reshape(-1)
    if len(ids) == 0:
        raise VisError(f"{where}: no mask ids given (an image needs at least one mask to predict)")
    cy = (np.arange(h) * gh) // h
    cx = (np.arange(w) * gw) // w
    cell = (cy[:, None] * gw + cx[None, :]).reshape(-1)
    cell_px = np.bincount(cell, minlength=gh * gw).astype(np.float64)
    flat = label_map.reshape(-1).astype(np.int64)
    order = np.argsort(ids, kind="stable")
    sorted_ids = ids[order]
    pos = np.searchsorted(sorted_ids, flat)
    pos = np.clip(pos, 0, len(ids) - 1)
    hit = sorted_ids[pos] == flat
    row = order[pos[hit]]
    counts = np.bincount(row * (gh * gw) + cell[hit], minlength=len(ids) * gh * gw).astype(np.float64)
    counts = counts.reshape(len(ids), gh * gw)
    area = counts.sum(axis=1)
    if np.any(area == 0):
        bad = ids[area == 0]
        raise VisError(
            f"{where}: mask id(s) {bad.tolist()} cover no pixels (zero area); drop them from the masks' "
            "json / priors, or fix the mask image"
        )
    return (counts / cell_px[None]).reshape(len(ids), gh, gw).astype(np.float32)


def mask_boxes(label_map: np.ndarray, mask_ids: np.ndarray) -> np.ndarray:
    """(M, 4) float32 (x0, y0, x1, y1) of each mask's pixels as fractions of the width / height,
    outer pixel edges (a one-pixel mask at column c spans c/W .. (c+1)/W). Ids without pixels get
    the empty box (0, 0, 0, 0) (``patch_weights`` reports them as an error)."""
    label_map = np.asarray(label_map)
    h, w = label_map.shape
    ids = np.asarray(mask_ids, dtype=np.int64).reshape(-1)
    flat = label_map.reshape(-1).astype(np.int64)
    order = np.argsort(ids, kind="stable")
    sorted_ids = ids[order]
    pos = np.clip(np.searchsorted(sorted_ids, flat), 0, max(len(ids) - 1, 0))
    hit = sorted_ids[pos] == flat if len(ids) else np.zeros(len(flat), dtype=bool)
    row = order[pos[hit]]
    pix = np.flatnonzero(hit)
    ys, xs = pix // w, pix % w
    lo = np.full((len(ids), 2), np.iinfo(np.int64).max)
    hi = np.full((len(ids), 2), -1)
    np.minimum.at(lo, row, np.stack([xs, ys], axis=1))
    np.maximum.at(hi, row, np.stack([xs, ys], axis=1) + 1)
    box = np.concatenate([lo, hi], axis=1).astype(np.float64) / np.array([w, h, w, h], dtype=np.float64)
    box[hi[:, 0] < 0] = 0.0
    return box.astype(np.float32)


def prepare_image(
    name: str,
    image: np.ndarray,
    label_map: np.ndarray,
    mask_ids: np.ndarray,
    image_size: tuple[int, int],
    patch: tuple[int, int],
    q25: np.ndarray | None = None,
    q75: np.ndarray | None = None,
    confidence: np.ndarray | None = None,
    keep_labels: bool = False,
) -> VisImage:
    """One RGB image (H, W, 3) uint8 + its instance ids (H, W) -> a VisImage at ``image_size``."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise VisError(f"{name}: expected an RGB uint8 image (H, W, 3), got {image.dtype} {image.shape}")
    if label_map.shape != image.shape[:2]:
        raise VisError(f"{name}: mask size {label_map.shape[::-1]} differs from the image's {image.shape[1::-1]}")
    h, w = image_size
    grid = (h // patch[0], w // patch[1])
    ids = np.asarray(mask_ids, dtype=np.int64).reshape(-1)
    weights = patch_weights(label_map, ids, grid, where=name)
    # INTER_AREA: the downscale averages pixels instead of aliasing fine texture.
    resized = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
    labels = None
    if keep_labels:
        labels = cv2.resize(label_map.astype(np.int32), (w, h), interpolation=cv2.INTER_NEAREST)
    z = None
    if q25 is not None:
        if q75 is None or len(q25) != len(ids) or len(q75) != len(ids):
            raise VisError(f"{name}: need one q25 and one q75 per mask ({len(ids)} masks)")
        try:
            z = encode_targets(q25, q75).astype(np.float32)
        except VisError as e:
            raise VisError(f"{name}: {e}") from None
    conf = None
    if confidence is not None:
        conf = np.asarray(confidence, dtype=np.float32).reshape(-1)
    return VisImage(name, np.ascontiguousarray(resized.transpose(2, 0, 1)), weights, ids, labels, z, conf,
                    mask_boxes(label_map, ids))


def split_by_image(names: list[str], val_fraction: float, seed: int) -> np.ndarray:
    """Boolean (N,) True = validation, whole images (never masks of one image on both sides)."""
    n = len(names)
    if not 0.0 <= val_fraction < 1.0:
        raise VisError(f"val_fraction must be in [0, 1), got {val_fraction}")
    n_val = int(round(n * val_fraction))
    if val_fraction > 0 and n >= 2:
        n_val = min(max(n_val, 1), n - 1)
    rng = np.random.default_rng(seed)
    is_val = np.zeros(n, dtype=bool)
    is_val[rng.permutation(n)[:n_val]] = True
    return is_val
