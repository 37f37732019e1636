"""Trajectory errors of a SLAM run against ground truth: per-frame errors, ATE, per-day grouping.

The smoother's poses are in the map frame; the map's Sim3 (``gt_from_map``, the one the query
path's errors use: ``reloc.evaluate``) takes them to the ground-truth frame, with no per-trajectory
re-fit (a fit to the truth would hide an offset of the trajectory in the map frame). The absolute
trajectory error (ATE) of a set of frames is the RMSE of their camera-centre errors.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from presist.reloc.evaluate import query_errors

if TYPE_CHECKING:
    from presist.mapping.sim3 import Sim3

DAY = 86400.0


def frame_errors(poses: Sequence[np.ndarray | None], truth: Sequence[np.ndarray | None],
                 sim3: Sim3 | None) -> tuple[np.ndarray, np.ndarray]:
    """(centre error m, rotation error deg) per frame; NaN where a pose, the truth or the Sim3 is missing."""
    t = np.full(len(poses), np.nan)
    r = np.full(len(poses), np.nan)
    for i, (p, g) in enumerate(zip(poses, truth)):
        te, re = query_errors(p, g, sim3)
        if te is not None:
            t[i], r[i] = te, re
    return t, r


def ate(errors: np.ndarray) -> float | None:
    """RMSE of the finite centre errors (None: none)."""
    e = np.asarray(errors, dtype=np.float64)
    e = e[np.isfinite(e)]
    return float(np.sqrt(np.mean(e ** 2))) if e.size else None


def day_of(times: np.ndarray, t_ref: float) -> np.ndarray:
    """Days since ``t_ref`` (the map's start), rounded to the nearest day: a store's morning and
    evening sessions of one calendar day share it."""
    return np.rint((np.asarray(times, dtype=np.float64) - float(t_ref)) / DAY).astype(np.int64)


def ate_by_group(errors: np.ndarray, groups: np.ndarray) -> dict[int, float | None]:
    g = np.asarray(groups)
    return {int(k): ate(np.asarray(errors)[g == k]) for k in np.unique(g)}


def truth_residuals(rows: np.ndarray, uv: np.ndarray, xyz: np.ndarray, cam_from_world_gt: np.ndarray | None,
                    K: np.ndarray, sim3: Sim3 | None) -> np.ndarray:
    """Pixels between each observation (``uv``, pinhole pixels of ``K``) and its landmark's map
    position (``xyz[rows]``, through the map's Sim3) projected with the frame's true pose: how wrong
    an observation is as a constraint, the map's own error included (NaN: no truth, no Sim3, behind)."""
    rows = np.asarray(rows, dtype=np.int64)
    out = np.full(rows.size, np.nan)
    if cam_from_world_gt is None or sim3 is None or rows.size == 0:
        return out
    P = np.asarray(cam_from_world_gt, dtype=np.float64)
    Xc = sim3.apply(np.asarray(xyz, dtype=np.float64)[rows]) @ P[:3, :3].T + P[:3, 3]
    front = Xc[:, 2] > 1e-9
    h = Xc[front] @ np.asarray(K, dtype=np.float64).T
    out[front] = np.linalg.norm(h[:, :2] / h[:, 2:3] - np.asarray(uv, dtype=np.float64)[front], axis=1)
    return out
