"""Ground truth per map point (synthetic stores): its object and when it left; the existence bank."""
from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from presist.mapping.visibility import map_views

from .model import EvidenceError

if TYPE_CHECKING:
    from presist.mapping.dataset import Dataset
    from presist.mapping.persistent_map import PersistentMap


@dataclass
class PointTruth:
    """Ground truth per map point (synthetic store): its object track and when it left."""

    track: np.ndarray  # (N,) object: track id, "" for points on no tracked object (background)
    removed: np.ndarray  # (N,) float seconds the object left (inf: never / background)

    @property
    def on_track(self) -> np.ndarray:
        return self.track != ""

    def present(self, t: float) -> np.ndarray:
        return self.removed > float(t)


def point_truth(pmap: PersistentMap, ds: Dataset) -> PointTruth:
    """Majority object track under each point's map observations (masks of the map images)."""
    from presist.mapping.association import sample_masks

    if not ds.tracks:
        raise EvidenceError(f"{ds.root}: no tracks.jsonl; ground truth is needed here (use a synthetic store)")
    views = map_views(pmap.reconstruction, pmap.point_ids)
    by_name = {im.name: im for im in pmap.reconstruction.images.values()}
    xy = np.zeros((len(views.point_idx), 2))
    for i, name in enumerate(views.image_names):
        rows = np.flatnonzero(views.image_idx == i)
        pts = by_name[name].points2D
        xy[rows] = np.array([pts[int(j)].xy for j in views.point2D_idx[rows]]).reshape(-1, 2)
    masks = [ds.load_mask(n) for n in views.image_names]
    ids = sample_masks(views.image_idx, xy, masks)
    # Codes in sorted track order, so that ties (broken towards the smaller code) do not depend
    # on the order the reconstruction lists its images in.
    names = [""] + sorted({it.track for n in views.image_names for it in ds.instances(n).values() if it.track})
    code_of = {tr: c for c, tr in enumerate(names)}
    lut = []
    for n in views.image_names:
        inst = ds.instances(n)
        table = np.zeros(max(inst, default=0) + 1, dtype=np.int64)
        for iid, it in inst.items():
            table[iid] = code_of[it.track or ""]
        lut.append(table)
    codes = np.zeros(len(ids), dtype=np.int64)
    for i in range(len(views.image_names)):
        rows = np.flatnonzero(views.image_idx == i)
        t = lut[i]
        codes[rows] = t[np.clip(ids[rows], 0, len(t) - 1)] * (ids[rows] < len(t))
    n = len(pmap.point_ids)
    # Majority vote per point over (point, code) pairs; ties go to the smaller code.
    pairs, counts = np.unique(np.stack([views.point_idx, codes], 1), axis=0, return_counts=True)
    order = np.lexsort((pairs[:, 1], -counts, pairs[:, 0]))
    first = np.ones(order.size, bool)
    first[1:] = pairs[order][1:, 0] != pairs[order][:-1, 0]
    best = pairs[order][first]
    code = np.zeros(n, dtype=np.int64)
    code[best[:, 0]] = best[:, 1]
    removed_of = np.full(len(names), np.inf)
    for c, tr in enumerate(names):
        if not tr or tr not in ds.tracks:
            continue
        t = ds.tracks[tr]
        r = t.extra.get("removed", None) if "removed" in t.extra else t.first_seen_absent
        removed_of[c] = np.inf if r is None else float(r)
    return PointTruth(np.array(names, dtype=object)[code], removed_of[code])


class ExistenceBank:
    """Ground-truth 'bank' for the upper-bound row ``existence``: survival 1 while the point's
    object is in the store, 0 once it has left (labelled ground truth; never a method)."""

    def __init__(self, truth: PointTruth):
        self.truth = truth

    def __len__(self) -> int:
        return len(self.truth.removed)

    def predict_clamped(self, t: float, index: Any = None) -> np.ndarray:
        p = self.truth.present(t).astype(np.float64)
        return p if index is None else p[np.asarray(index)]


def existence_map(pmap: PersistentMap, ds: Dataset) -> PersistentMap:
    """A shallow copy of ``pmap`` whose pruning survival is the ground-truth existence (for the
    query path only: its bank is an ExistenceBank, a ``reloc.pruning.SurvivalModel``, which takes
    no evidence)."""
    m = copy.copy(pmap)
    m.bank = ExistenceBank(point_truth(pmap, ds))  # type: ignore[assignment]
    return m




def front_tracks(ds: Dataset, image: str, uv: np.ndarray, window: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """What the synthetic renderer put in front at each pixel ``uv`` (OpenCV pixels) of ``image``:
    (tracks, inside) with ``tracks`` (n, (2w+1)^2) the track ids of the mask in the window around
    each pixel ("" = floor, walls, ceiling, or outside the image) and ``inside`` whether the pixel
    is in the image. Ground truth for measuring only (the query's mask is never a method input)."""
    mask = ds.load_mask(image)
    if mask is None:
        raise EvidenceError(f"{ds.root}: image {image} has no mask; the occlusion truth needs the synthetic store's masks")
    inst = ds.instances(image)
    lut = np.array([""] * (max(inst, default=0) + 1), dtype=object)
    for iid, it in inst.items():
        lut[iid] = it.track or ""
    h, w = mask.shape
    uv = np.asarray(uv, dtype=np.float64)
    ok = np.isfinite(uv).all(axis=1)
    px = np.where(ok, np.floor(np.nan_to_num(uv[:, 0])), -1).astype(np.int64)
    py = np.where(ok, np.floor(np.nan_to_num(uv[:, 1])), -1).astype(np.int64)
    inside = ok & (px >= 0) & (px < w) & (py >= 0) & (py < h)
    offs = [(dx, dy) for dy in range(-window, window + 1) for dx in range(-window, window + 1)]
    out = np.full((len(uv), len(offs)), "", dtype=object)
    for j, (dx, dy) in enumerate(offs):
        x, y = np.clip(px + dx, 0, w - 1), np.clip(py + dy, 0, h - 1)
        ids = mask[y, x].astype(np.int64)
        out[:, j] = np.where(inside, lut[np.clip(ids, 0, len(lut) - 1)], "")
    return out, inside
