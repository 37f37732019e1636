"""Segment association on hand-built observations (no SfM): pixel rounding, medians, background."""
from __future__ import annotations

import numpy as np
import pytest

from mapping.association import (
    BACKGROUND_Q25,
    BACKGROUND_Q75,
    Observations,
    associate,
    grouped_median,
    sample_masks,
)


def _obs(point_idx, image_idx, xy, names, n_points=None) -> Observations:
    point_idx = np.asarray(point_idx, dtype=np.int64)
    n = int(point_idx.max()) + 1 if n_points is None else n_points
    return Observations(
        point_ids=np.arange(100, 100 + n, dtype=np.int64),
        xyz=np.zeros((n, 3)),
        image_names=list(names),
        point_idx=point_idx,
        image_idx=np.asarray(image_idx, dtype=np.int64),
        point2D_idx=np.arange(len(point_idx), dtype=np.int64),
        xy=np.asarray(xy, dtype=np.float64).reshape(-1, 2),
    )


def test_sample_masks_rounds_colmap_coordinates_to_opencv_pixels():
    m = np.zeros((5, 6), np.uint16)
    m[2, 3] = 7  # OpenCV pixel (x=3, y=2)
    m[2, 4] = 8
    xy = np.array([
        [3.5, 2.5],    # COLMAP centre of pixel (3, 2)
        [3.01, 2.01],  # OpenCV (2.51, 1.51) -> rounds to (3, 2)
        [3.99, 2.99],  # OpenCV (3.49, 2.49) -> (3, 2)
        [4.0, 2.5],    # OpenCV (3.5, 2.0) -> rounds half up to (4, 2)
        [2.99, 2.5],   # OpenCV (2.49, 2.0) -> (2, 2)
        [-1.0, 2.5],   # off the image
        [6.6, 2.5],    # off the image (x = 6 after rounding)
    ])
    ids = sample_masks(np.zeros(len(xy), np.int64), xy, [m])
    assert ids.tolist() == [7, 7, 7, 8, 0, 0, 0]
    # An image without a mask contributes id 0.
    assert sample_masks(np.zeros(2, np.int64), xy[:2], [None]).tolist() == [0, 0]


def test_grouped_median_matches_numpy():
    rng = np.random.default_rng(0)
    g = rng.integers(0, 50, 1000)
    v = rng.exponential(size=1000)
    med, cnt = grouped_median(g, v, 60)
    for k in range(60):
        sel = v[g == k]
        assert cnt[k] == len(sel)
        if len(sel):
            assert med[k] == pytest.approx(np.median(sel))
        else:
            assert np.isnan(med[k])


def test_associate_median_votes_background_and_missing_priors():
    # Two 4x4 images; image a has mask ids 1 (left half) and 2 (right half), image b id 1 everywhere.
    ma = np.zeros((4, 4), np.uint16)
    ma[:, :2] = 1
    ma[:, 2:] = 2
    mb = np.ones((4, 4), np.uint16)
    priors = {("a", 1): (100.0, 1000.0), ("a", 2): (300.0, 900.0), ("b", 1): (200.0, 5000.0)}
    left, right = [1.5, 1.5], [3.5, 1.5]  # COLMAP coordinates inside (1,1) / (3,1)
    obs = _obs(
        point_idx=[0, 0, 1, 1, 1, 2, 3, 3],
        image_idx=[0, 1, 0, 0, 1, 2, 0, 2],
        xy=[left, left, left, right, left, left, right, right],
        names=["a", "b", "c"],
        n_points=5,  # point 4 has no observation at all
    )
    res = associate(obs, [ma, mb, None], priors)
    # point 0: a/1 and b/1 -> medians of (100, 200) and (1000, 5000)
    assert (res.q25[0], res.q75[0]) == (150.0, 3000.0)
    # point 1: a/1, a/2, b/1 -> elementwise medians
    assert (res.q25[1], res.q75[1]) == (200.0, 1000.0)
    # point 2: only image c (no mask) -> background; point 3: one vote (c has no mask)
    assert (res.q25[2], res.q75[2]) == (BACKGROUND_Q25, BACKGROUND_Q75)
    assert (res.q25[3], res.q75[3]) == (300.0, 900.0)
    assert (res.q25[4], res.q75[4]) == (BACKGROUND_Q25, BACKGROUND_Q75)
    assert res.votes.tolist() == [2, 3, 0, 1, 0]
    assert res.missing_prior_obs == 0
    # Without a prior line for a/2, its observations do not vote and are counted.
    res2 = associate(obs, [ma, mb, None], {k: v for k, v in priors.items() if k != ("a", 2)},
                     background=(10.0, 20.0))
    assert res2.missing_prior_obs == 2
    assert res2.votes.tolist() == [2, 2, 0, 0, 0]
    assert (res2.q25[3], res2.q75[3]) == (10.0, 20.0)
    assert (res2.q25[1], res2.q75[1]) == (150.0, 3000.0)


def test_associate_many_points_matches_a_loop():
    rng = np.random.default_rng(5)
    n_img, n_pts, h, w = 6, 3000, 40, 50
    masks = [rng.integers(0, 4, (h, w)).astype(np.uint16) for _ in range(n_img)]
    masks[2] = None
    names = [f"i{i}" for i in range(n_img)]
    priors = {(n, k): (float(10 * i + k), float(100 * i + 10 * k + 50)) for i, n in enumerate(names) for k in (1, 2, 3)}
    del priors[("i1", 3)]
    pidx = np.repeat(np.arange(n_pts), 4)
    iidx = rng.integers(0, n_img, len(pidx))
    xy = np.stack([rng.uniform(0.0, w, len(pidx)), rng.uniform(0.0, h, len(pidx))], axis=1)
    res = associate(_obs(pidx, iidx, xy, names), masks, priors)
    px = np.floor(xy - 0.5 + 0.5).astype(int)
    for p in range(0, n_pts, 97):
        vals = []
        for j in np.flatnonzero(pidx == p):
            m = masks[iidx[j]]
            if m is None:
                continue
            x, y = px[j]
            if 0 <= x < w and 0 <= y < h and m[y, x] and (names[iidx[j]], int(m[y, x])) in priors:
                vals.append(priors[(names[iidx[j]], int(m[y, x]))])
        assert res.votes[p] == len(vals)
        if vals:
            a = np.array(vals)
            assert res.q25[p] == pytest.approx(np.median(a[:, 0]))
            assert res.q75[p] == pytest.approx(np.median(a[:, 1]))
        else:
            assert res.q25[p] == BACKGROUND_Q25


def test_elementwise_medians_stay_ordered():
    """Each contribution has q25 < q75, so the two medians never cross."""
    rng = np.random.default_rng(9)
    n = 400
    m = np.ones((2, 2), np.uint16)
    names = [f"i{k}" for k in range(n)]
    a = rng.exponential(1000.0, n) + 1.0
    priors = {(nm, 1): (float(a[k]), float(a[k] * (1.0 + rng.exponential(0.01)))) for k, nm in enumerate(names)}
    pidx = rng.integers(0, 50, n)
    res = associate(_obs(pidx, np.arange(n), [[0.5, 0.5]] * n, names, n_points=50), [m] * n, priors)
    assert (res.q25 < res.q75).all()
