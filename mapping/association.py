"""Segment association: every 3D point gets the median prior of the masks its track falls in.

For each track element (image, 2D point) of a 3D point, the keypoint (COLMAP pixel
coordinates) is converted to OpenCV pixels, rounded to the nearest pixel, and the
instance id of that image's mask there names a mask; the mask's prior (q25, q75)
is one contribution. A point's prior is the elementwise median of its contributions;
points with none get the background prior. Everything after gathering the
observations is vectorized over observations/points (no Python loop over points).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mapping.dataset import colmap_to_opencv_px

DAY = 86400.0
YEAR = 365.0 * DAY
# Long-lived structure: a quarter gone after a month, three quarters after a year.
BACKGROUND_Q25 = 30.0 * DAY
BACKGROUND_Q75 = YEAR


@dataclass
class Observations:
    """The map's track elements as flat arrays (one row per observation)."""

    point_ids: np.ndarray  # (N,) int64 COLMAP point3D ids
    xyz: np.ndarray  # (N, 3) float64
    image_names: list[str]  # images the rows of image_idx refer to
    point_idx: np.ndarray  # (M,) int64 row into point_ids
    image_idx: np.ndarray  # (M,) int64 row into image_names
    point2D_idx: np.ndarray  # (M,) int64 keypoint row in that image
    xy: np.ndarray  # (M, 2) float64 COLMAP pixel coordinates

    @property
    def num_points(self) -> int:
        return len(self.point_ids)


@dataclass
class Association:
    q25: np.ndarray  # (N,) float64 seconds
    q75: np.ndarray  # (N,) float64
    votes: np.ndarray  # (N,) int32 contributing observations
    mask_ids: np.ndarray  # (M,) int64 instance id under each observation (0: none)
    contributed: np.ndarray  # (M,) bool the observation's mask had a prior
    missing_prior_obs: int  # observations inside a mask that has no prior
    stats: dict[str, int] = field(default_factory=dict)


def sample_masks(
    image_idx: np.ndarray, xy_colmap: np.ndarray, masks: Sequence[np.ndarray | None]
) -> np.ndarray:
    """Instance id under every observation (0 where the image has no mask or off-image)."""
    image_idx = np.asarray(image_idx, dtype=np.int64)
    xy = colmap_to_opencv_px(xy_colmap)
    px = np.floor(xy + 0.5).astype(np.int64)  # nearest OpenCV pixel
    out = np.zeros(len(image_idx), dtype=np.int64)
    if len(image_idx) == 0:
        return out
    order = np.argsort(image_idx, kind="stable")
    bounds = np.searchsorted(image_idx[order], np.arange(len(masks) + 1))
    for i, m in enumerate(masks):
        if m is None or bounds[i] == bounds[i + 1]:
            continue
        rows = order[bounds[i] : bounds[i + 1]]
        x, y = px[rows, 0], px[rows, 1]
        inside = (x >= 0) & (y >= 0) & (x < m.shape[1]) & (y < m.shape[0])
        ids = np.zeros(len(rows), dtype=np.int64)
        ids[inside] = m[y[inside], x[inside]]
        out[rows] = ids
    return out


def prior_table(
    priors: Mapping[tuple[str, int], tuple[float, float]],
    image_names: Sequence[str],
    max_ids: Sequence[int],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flat lookup: row ``offsets[image] + mask_id`` -> (q25, q75); NaN where no prior."""
    sizes = np.asarray([int(m) + 1 for m in max_ids], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    q25 = np.full(int(offsets[-1]), np.nan)
    q75 = np.full(int(offsets[-1]), np.nan)
    row_of = {n: i for i, n in enumerate(image_names)}
    for (name, mid), (a, b) in priors.items():
        i = row_of.get(name)
        if i is None or mid <= 0 or mid >= sizes[i]:
            continue  # not a map image / not in its mask: cannot be hit
        q25[offsets[i] + mid] = a
        q75[offsets[i] + mid] = b
    return offsets[:-1], q25, q75


def grouped_median(group: np.ndarray, values: np.ndarray, n_groups: int) -> tuple[np.ndarray, np.ndarray]:
    """Median of ``values`` per group id in [0, n_groups) (NaN for empty groups) and counts."""
    group = np.asarray(group, dtype=np.int64)
    values = np.asarray(values, dtype=np.float64)
    counts = np.bincount(group, minlength=n_groups)
    med = np.full(n_groups, np.nan)
    if len(group) == 0:
        return med, counts
    order = np.lexsort((values, group))
    v = values[order]
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    has = counts > 0
    lo = starts[has] + (counts[has] - 1) // 2
    hi = starts[has] + counts[has] // 2
    med[has] = 0.5 * (v[lo] + v[hi])
    return med, counts


def associate(
    obs: Observations,
    masks: Sequence[np.ndarray | None],
    priors: Mapping[tuple[str, int], tuple[float, float]],
    background: tuple[float, float] = (BACKGROUND_Q25, BACKGROUND_Q75),
) -> Association:
    """Median (q25, q75) per point over the masks its observations fall in.

    ``masks[i]`` is the instance-id image of ``obs.image_names[i]`` (None: no mask);
    ``priors`` maps (image, mask_id) -> (q25, q75) seconds.
    """
    if len(masks) != len(obs.image_names):
        raise ValueError(f"associate: {len(masks)} masks for {len(obs.image_names)} images")
    mask_ids = sample_masks(obs.image_idx, obs.xy, masks)
    max_ids = [int(m.max()) if m is not None and m.size else 0 for m in masks]
    offsets, t25, t75 = prior_table(priors, obs.image_names, max_ids)
    hit = mask_ids > 0
    rows = offsets[obs.image_idx[hit]] + mask_ids[hit]
    c25, c75 = t25[rows], t75[rows]
    ok = ~np.isnan(c25) & ~np.isnan(c75)
    contributed = np.zeros(len(mask_ids), dtype=bool)
    contributed[np.flatnonzero(hit)[ok]] = True
    n = obs.num_points
    pidx = obs.point_idx[hit][ok]
    q25, votes = grouped_median(pidx, c25[ok], n)
    q75, _ = grouped_median(pidx, c75[ok], n)
    none = votes == 0
    q25[none] = background[0]
    q75[none] = background[1]
    # Every contribution has q25 < q75, so each order statistic of q75 exceeds that of
    # q25: the elementwise medians stay ordered (0 < q25 < q75) without fixing up.
    return Association(
        q25=q25,
        q75=q75,
        votes=votes.astype(np.int32),
        mask_ids=mask_ids,
        contributed=contributed,
        missing_prior_obs=int(hit.sum() - ok.sum()),
        stats={
            "observations": int(len(mask_ids)),
            "observations_in_masks": int(hit.sum()),
            "observations_contributing": int(ok.sum()),
            "points_with_prior": int((~none).sum()),
            "points_background": int(none.sum()),
        },
    )


# ----------------------------------------------------------------------------- gathering


def observations_from_reconstruction(rec, database: str | Path, image_names: Sequence[str] | None = None) -> Observations:
    """Flat track-element arrays of ``rec``; keypoint coordinates come from the database."""
    import pycolmap

    names = list(image_names) if image_names is not None else sorted(im.name for im in rec.images.values())
    row_of_name = {n: i for i, n in enumerate(names)}
    img_row = {}
    for iid, im in rec.images.items():
        if im.name in row_of_name:
            img_row[iid] = row_of_name[im.name]
    pids = np.fromiter(rec.points3D.keys(), dtype=np.int64, count=rec.num_points3D())
    pids.sort()
    n = len(pids)
    xyz = np.empty((n, 3))
    lens = np.empty(n, dtype=np.int64)
    img_ids: list[int] = []
    p2d: list[int] = []
    for i, pid in enumerate(pids.tolist()):
        p = rec.points3D[pid]
        xyz[i] = p.xyz
        els = p.track.elements
        lens[i] = len(els)
        for el in els:
            img_ids.append(el.image_id)
            p2d.append(el.point2D_idx)
    point_idx = np.repeat(np.arange(n, dtype=np.int64), lens)
    iids = np.asarray(img_ids, dtype=np.int64)
    p2d_idx = np.asarray(p2d, dtype=np.int64)
    lut = np.full(max(img_row, default=0) + 1 if img_row else 1, -1, dtype=np.int64)
    for iid, row in img_row.items():
        lut[iid] = row
    image_idx = lut[np.clip(iids, 0, len(lut) - 1)] if len(iids) else np.zeros(0, np.int64)
    image_idx[(iids >= len(lut))] = -1
    keep = image_idx >= 0
    point_idx, image_idx, p2d_idx, iids = point_idx[keep], image_idx[keep], p2d_idx[keep], iids[keep]
    xy = np.zeros((len(point_idx), 2))
    with pycolmap.Database.open(database) as db:
        for iid in np.unique(iids).tolist():
            rows = np.flatnonzero(iids == iid)
            kp = db.read_keypoints(iid)
            xy[rows] = kp[p2d_idx[rows], :2]
    return Observations(pids, xyz, names, point_idx, image_idx, p2d_idx, xy)


def mean_descriptors(obs: Observations, database: str | Path, image_ids: Mapping[str, int]) -> np.ndarray:
    """Per-point mean of its track's database descriptors, renormalized, as uint8 (N, 128).

    The mean of RootSIFT vectors is rescaled to unit L2 norm before COLMAP's uint8
    quantization (x 512, clip 255), so map and query descriptors share one scale.
    """
    import pycolmap

    from mapping.features import DESCRIPTOR_SCALE

    n = obs.num_points
    acc = np.zeros((n, 128), dtype=np.float32)
    order = np.argsort(obs.image_idx, kind="stable")
    bounds = np.searchsorted(obs.image_idx[order], np.arange(len(obs.image_names) + 1))
    with pycolmap.Database.open(database) as db:
        for i, name in enumerate(obs.image_names):
            if bounds[i] == bounds[i + 1]:
                continue
            rows = order[bounds[i] : bounds[i + 1]]
            d = np.asarray(db.read_descriptors(image_ids[name]).data)
            pts = obs.point_idx[rows]
            vals = d[obs.point2D_idx[rows]].astype(np.float32)
            if len(np.unique(pts)) == len(pts):  # the usual case: one observation per image
                acc[pts] += vals
            else:  # a track that sees one image twice: accumulate every observation
                np.add.at(acc, pts, vals)
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    unit = acc / np.maximum(norm, 1e-12)
    return np.clip(np.rint(unit * DESCRIPTOR_SCALE), 0, 255).astype(np.uint8)
