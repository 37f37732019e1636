"""One query's evidence: the search near each projection after the pose and its outcomes."""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from presist.mapping.visibility import MapViews, Visibility, VisibilityConfig, visibility

from .model import RATE_HI, RATE_LO, DetectionModel, EvidenceError

if TYPE_CHECKING:
    from presist.mapping.persistent_map import PersistentMap


@dataclass
class QueryEvidence:
    rows: np.ndarray  # map rows observed (detected first, then missed)
    detected: np.ndarray  # bool per row
    p_miss: np.ndarray
    p_false: float | np.ndarray  # one rate, or one per row (detector "graded")
    outcome: np.ndarray | None = None  # detector "graded": the outcome index per row (DetectionModel.outcomes)
    bin: np.ndarray | None = None  # (angle, scale) bin per row: angle_bin * n_scale_bins + scale_bin
    n_unsupported: int = 0  # expected-visible points the support test left unsearched (a nearer map surface nearby)


def nearer_nearby(uv: np.ndarray, depth: np.ndarray, valid: np.ndarray, rows: np.ndarray, radius_px: float,
                  depth_tol: float) -> np.ndarray:
    """True for each of ``rows`` that has a map point (any ``valid`` one: in the image, in front)
    projecting within ``radius_px`` of it in both image axes (a (2r+1)^2 px window) and nearer than
    (1 - depth_tol) x its depth: a point next to a nearer surface of the map (a shelf edge, a
    cart, a few points of something in front). The nearest depth per pixel is rasterized
    (projections rounded to the pixel) and min-filtered over the window (``cv2.erode`` with a
    rectangle, separable), so the cost depends on the image size only."""
    import cv2

    rows = np.asarray(rows, dtype=np.int64)
    out = np.zeros(rows.size, bool)
    cand = np.flatnonzero(valid & np.isfinite(uv).all(axis=1))
    if rows.size == 0 or cand.size == 0:
        return out
    px = np.rint(uv[cand]).astype(np.int64)
    lo = px.min(axis=0)
    pr = np.rint(uv[rows]).astype(np.int64)
    ok = np.isfinite(uv[rows]).all(axis=1)
    r = int(np.ceil(radius_px))
    shape = (int(max(px[:, 1].max(), pr[ok, 1].max(initial=0)) - lo[1]) + 1 + 2 * r,
             int(max(px[:, 0].max(), pr[ok, 0].max(initial=0)) - lo[0]) + 1 + 2 * r)
    grid = np.full(shape, np.inf, np.float32)
    np.minimum.at(grid, (px[:, 1] - lo[1] + r, px[:, 0] - lo[0] + r), depth[cand].astype(np.float32))
    window = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * r + 1, 2 * r + 1))
    nearest = cv2.erode(grid, window, borderType=cv2.BORDER_CONSTANT, borderValue=np.inf)
    y, x = pr[:, 1] - lo[1] + r, pr[:, 0] - lo[0] + r
    inside = ok & (y >= 0) & (y < shape[0]) & (x >= 0) & (x < shape[1])
    out[inside] = nearest[y[inside], x[inside]] < (1.0 - depth_tol) * depth[rows[inside]]
    return out


def supported(model: DetectionModel, vis: Visibility, rows: np.ndarray) -> np.ndarray:
    """Which searched ``rows`` the view supports (``model.support``): no map point within
    ``radius_px`` of the projection (in both image axes) is nearer by more than ``depth_tol``. A point next to a
    nearer surface is likely hidden by it or by what stands there that the map knows only
    sparsely or not at all (on the synthetic store: 20 % of the misses are on present points
    occluded in the image, and they cluster at such edges; docs/evidence.md), so the search
    after the pose neither counts it as seen nor as missed there. No ``support``: all."""
    sup = model.support
    if not sup or np.asarray(rows).size == 0:
        return np.ones(np.asarray(rows).size, bool)
    return ~nearer_nearby(vis.uv, vis.depth, vis.in_image, rows, sup["radius_px"], sup["depth_tol"])


def window_match(uv: np.ndarray, map_desc: np.ndarray, kp: np.ndarray, qdesc: np.ndarray,
                 radius_px: float, k: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """Per projected point: the smallest descriptor distance (L2 of unit rows) to a query keypoint
    within ``radius_px`` of ``uv`` (inf: no keypoint there), and that keypoint's offset from
    ``uv`` in pixels (inf where there is none).

    ``map_desc`` (n, D) / ``qdesc`` (M, D) unit-L2 float rows; ``uv`` (n, 2), ``kp`` (M, 2) OpenCV
    pixels. The ``k`` spatially nearest keypoints are searched (a cKDTree over the keypoints);
    at SIFT densities of ~1 000 keypoints per VGA image a window of 8 px rarely holds more."""
    n = len(uv)
    out, off = np.full(n, np.inf), np.full(n, np.inf)
    if n == 0 or len(kp) == 0:
        return out, off
    from scipy.spatial import cKDTree

    k = min(int(k), len(kp))
    dd, ii = cKDTree(np.asarray(kp, dtype=np.float64)[:, :2]).query(np.asarray(uv, dtype=np.float64), k=k,
                                                                     distance_upper_bound=float(radius_px))
    dd, ii = dd.reshape(n, k), ii.reshape(n, k)
    near = np.isfinite(dd)  # missing neighbours come back as inf / index len(kp)
    cols = np.unique(ii[near])
    if cols.size == 0:
        return out, off
    # Dot products only against the keypoints that are in some window (one small matrix product).
    dots = np.asarray(map_desc, dtype=np.float32) @ np.asarray(qdesc, dtype=np.float32)[cols].T
    pos = np.searchsorted(cols, np.where(near, ii, cols[0]))
    d = np.sqrt(np.maximum(2.0 - 2.0 * np.take_along_axis(dots, pos, axis=1).astype(np.float64), 0.0))
    d[~near] = np.inf
    j = d.argmin(axis=1)
    return d[np.arange(n), j], dd[np.arange(n), j]


def query_evidence(pmap: PersistentMap, views: MapViews, cam_from_map: np.ndarray, K: np.ndarray, dist: np.ndarray | None,
                   size: tuple[int, int], inlier_rows: np.ndarray, model: DetectionModel,
                   vis_conf: VisibilityConfig | dict[str, Any] | None = None,
                   testable: np.ndarray | None = None, kp: np.ndarray | None = None,
                   qdesc: np.ndarray | None = None, map_desc: np.ndarray | None = None,
                   inlier_kp: np.ndarray | None = None) -> QueryEvidence:
    """Detections and misses (expected visible, not detected) of one localized query.

    ``model.detector == "inlier"``: detection = inlier of the final pose; ``testable`` (bool per
    point): points that could have become inliers at all; a point the query's survival pruning
    dropped had no chance, so it gets no miss (else a pruned point would only ever collect misses
    and sink for good).

    ``"guided"``: also every expected-visible point re-found near its projection (``kp``, ``qdesc``:
    the query's keypoints and unit-L2 descriptors; ``map_desc``: the map's, all rows; see
    :class:`DetectionModel`). The search looks at every map point, pruned or not, so a pruned point
    has its chance too and ``testable`` is not used. ``"graded"``: the same search, every outcome
    with its own likelihoods (:func:`_graded`); a model with offset bins also needs ``inlier_kp``,
    the (n_inliers, 2) pixel positions of the inliers' query keypoints (row order of
    ``inlier_rows``), whose distance to the projection is the inlier's offset."""
    vis = visibility(pmap.xyz, views, cam_from_map, K, dist, size, vis_conf)
    det = np.zeros(len(pmap.xyz), dtype=bool)
    det[np.asarray(inlier_rows, dtype=np.int64)] = True
    if model.detector in ("guided", "graded"):
        if kp is None or qdesc is None or map_desc is None:
            raise EvidenceError(f"the {model.detector} detector needs the query's keypoints and descriptors and the "
                                "map's descriptors (kp, qdesc, map_desc); use detector 'inlier' without them")
        cand = np.flatnonzero(vis.expected & ~det)
        ok = supported(model, vis, cand)
        n_unsup = int((~ok).sum())
        cand = cand[ok]
        if model.detector == "graded":
            rows = np.concatenate([np.flatnonzero(det), cand])
            is_inl = det[rows]
            d, off = search_rows(vis.uv, rows, is_inl, map_desc, kp, qdesc, model.radius_px,
                                 inlier_rows, inlier_kp, with_offset=model.uses_offset)
            ev = _graded(model, vis, rows, is_inl, d, off if model.uses_offset else None)
            ev.n_unsupported = n_unsup
            return ev
        dwin, _ = window_match(vis.uv[cand], map_desc[cand], kp, qdesc, model.radius_px)
        det[cand[dwin <= model.max_distance]] = True
        testable = None
    else:
        n_unsup = 0
    d_rows = np.flatnonzero(det)
    miss = vis.expected & ~det
    if testable is not None:
        miss &= testable
    m_rows = np.flatnonzero(miss)
    if model.detector == "inlier":
        ok = supported(model, vis, m_rows)
        n_unsup, m_rows = int((~ok).sum()), m_rows[ok]
    else:
        m_rows = m_rows[np.isin(m_rows, cand)]  # the unsupported were not searched
    rows = np.concatenate([d_rows, m_rows])
    flags = np.concatenate([np.ones(d_rows.size, bool), np.zeros(m_rows.size, bool)])
    pm = np.clip(model.p_miss_at(vis.angle_deg[rows], vis.scale[rows]), RATE_LO, RATE_HI)
    return QueryEvidence(rows, flags, pm, float(np.clip(model.p_false, RATE_LO, RATE_HI)),
                         bin=_bin_index(model, vis, rows), n_unsupported=n_unsup)


def _bin_index(model: DetectionModel, vis: Visibility, rows: np.ndarray) -> np.ndarray:
    ai, si = model.bins(vis.angle_deg[rows], vis.scale[rows])
    return ai * (len(model.scale_edges) - 1) + si


def inlier_offsets(uv: np.ndarray, inlier_rows: np.ndarray, inlier_kp: np.ndarray | None,
                   rows: np.ndarray | None = None) -> np.ndarray:
    """Reprojection error in pixels of each inlier (``uv``: projections of all map rows under the
    final pose; ``inlier_kp``: the inliers' keypoints, in ``inlier_rows`` order), for ``rows``
    (default: ``inlier_rows``; a row listed twice takes its smallest error)."""
    inlier_rows = np.asarray(inlier_rows, dtype=np.int64)
    if inlier_kp is None:
        raise EvidenceError("this detection model has offset bins: the evidence step needs the inliers' query "
                            "keypoints (inlier_kp) to measure their reprojection errors")
    kp = np.asarray(inlier_kp, dtype=np.float64).reshape(-1, 2)
    if len(kp) != inlier_rows.size:
        raise EvidenceError(f"inlier_kp has {len(kp)} keypoints for {inlier_rows.size} inlier rows")
    err = np.full(len(uv), np.inf)
    e = np.linalg.norm(kp - uv[inlier_rows], axis=1)
    np.minimum.at(err, inlier_rows, np.nan_to_num(e, nan=np.inf))
    return err[inlier_rows if rows is None else np.asarray(rows, dtype=np.int64)]


def search_rows(uv: np.ndarray, rows: np.ndarray, is_inlier: np.ndarray, map_desc: np.ndarray, kp: np.ndarray,
                qdesc: np.ndarray, radius_px: float, inlier_rows: np.ndarray, inlier_kp: np.ndarray | None,
                with_offset: bool) -> tuple[np.ndarray, np.ndarray]:
    """(distance, offset) of the search after the pose for map ``rows`` (``uv``: projections of
    all rows): an inlier has distance 0 and, ``with_offset``, its reprojection error as offset;
    any other row the nearest descriptor in the window and that keypoint's offset
    (:func:`window_match`; inf: no keypoint). The one definition of a graded outcome's inputs,
    for the evidence step and for its calibration."""
    rows, is_inlier = np.asarray(rows, dtype=np.int64), np.asarray(is_inlier, dtype=bool)
    d, off = np.zeros(rows.size), np.full(rows.size, np.inf)
    c = rows[~is_inlier]
    d[~is_inlier], off[~is_inlier] = window_match(uv[c], map_desc[c], kp, qdesc, radius_px)
    if with_offset:
        off[is_inlier] = inlier_offsets(uv, inlier_rows, inlier_kp, rows[is_inlier])
    return d, off


def graded_outcomes(model: DetectionModel, vis: Visibility, rows: np.ndarray, is_inlier: np.ndarray,
                    distance: np.ndarray, offset: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(outcome, bin, L1, L0) of searched ``rows``: the outcome index, the (angle, scale) bin and
    the model's likelihoods L1 = P(outcome | present), L0 = P(outcome | departed)."""
    out = model.outcomes(is_inlier, distance, offset)
    ai, si = model.bins(vis.angle_deg[rows], vis.scale[rows])
    l1 = np.asarray(model.p_outcome["present"], np.float64)[out, ai, si]
    l0 = np.asarray(model.p_outcome["departed"], np.float64)[out, ai, si]
    return out, ai * (len(model.scale_edges) - 1) + si, l1, l0


def _graded(model: DetectionModel, vis: Visibility, rows: np.ndarray, is_inlier: np.ndarray,
            distance: np.ndarray, offset: np.ndarray | None) -> QueryEvidence:
    """Every inlier and every searched point with its outcome's likelihoods L1 = P(outcome | present),
    L0 = P(outcome | departed), written exactly as the filter reads an observation: a detection
    with P_M = 1 - L1, P_F = L0 where L1 >= L0 (the outcome speaks for the point), else a miss
    with P_M = L1, P_F = 1 - L0."""
    out, b, l1, l0 = graded_outcomes(model, vis, rows, is_inlier, distance, offset)
    det = l1 >= l0
    order = np.r_[np.flatnonzero(det), np.flatnonzero(~det)]  # detected first, as the record lists them
    rows, det, l1, l0, out, b = rows[order], det[order], l1[order], l0[order], out[order], b[order]
    pm = np.clip(np.where(det, 1.0 - l1, l1), RATE_LO, RATE_HI)
    pf = np.clip(np.where(det, l0, 1.0 - l0), RATE_LO, RATE_HI)
    return QueryEvidence(rows, det, pm, pf, outcome=out, bin=b)


