"""Similarity transform from the COLMAP map frame to the ground-truth frame.

A Sim3 fitted to camera centres alone is degenerate for a near-straight trajectory
(rotation about the line is free), so ``fit_sim3_to_poses`` also fits one point ahead
of every camera on its optical axis, at a distance of the order of the scene size
(measured in each frame with the same statistic, so the two distances correspond).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import pycolmap

    from presist.mapping.dataset import Dataset


class Sim3Error(ValueError):
    pass


@dataclass
class Sim3:
    """x_gt = scale * R @ x_map + t (``gt_from_map``)."""

    scale: float
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,)

    def __post_init__(self) -> None:
        self.scale = float(self.scale)
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(3)
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise Sim3Error(f"Sim3 scale must be finite and > 0, got {self.scale}")
        if np.abs(self.R @ self.R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(self.R) < 0:
            raise Sim3Error("Sim3 R is not a rotation matrix")

    @classmethod
    def identity(cls) -> Sim3:
        return cls(1.0, np.eye(3), np.zeros(3))

    def matrix(self) -> np.ndarray:
        """3x4 [sR | t]."""
        return np.hstack([self.scale * self.R, self.t[:, None]])

    def apply(self, points_map: np.ndarray) -> np.ndarray:
        """Points (..., 3) in the map frame -> ground-truth frame."""
        p = np.asarray(points_map, dtype=np.float64)
        return self.scale * p @ self.R.T + self.t

    def inverse(self) -> Sim3:
        """map_from_gt."""
        Ri = self.R.T
        return Sim3(1.0 / self.scale, Ri, -(Ri @ self.t) / self.scale)

    def transform_pose(self, cam_from_map: np.ndarray) -> np.ndarray:
        """cam_from_map 3x4 -> cam_from_gt 3x4 (camera frame rescaled to ground-truth units)."""
        P = np.asarray(cam_from_map, dtype=np.float64)
        Rc, tc = P[:, :3], P[:, 3]
        R = Rc @ self.R.T
        t = self.scale * tc - R @ self.t
        return np.hstack([R, t[:, None]])

    def to_json(self) -> dict[str, Any]:
        return {"scale": self.scale, "R": self.R.tolist(), "t": self.t.tolist()}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Sim3:
        try:
            return cls(d["scale"], np.asarray(d["R"], dtype=np.float64), np.asarray(d["t"], dtype=np.float64))
        except (KeyError, TypeError, ValueError) as e:
            raise Sim3Error(f"bad Sim3 JSON (expected scale, R 3x3, t 3): {e}") from None


def umeyama(src: np.ndarray, tgt: np.ndarray) -> Sim3:
    """Least-squares similarity tgt ~ s R src + t (Umeyama 1991)."""
    src = np.asarray(src, dtype=np.float64)
    tgt = np.asarray(tgt, dtype=np.float64)
    if src.shape != tgt.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise Sim3Error(f"need two (N>=3, 3) point sets of equal shape, got {src.shape} and {tgt.shape}")
    ms, mt = src.mean(0), tgt.mean(0)
    a, b = src - ms, tgt - mt
    var = (a * a).sum() / len(src)
    if var <= 0:
        raise Sim3Error("source points are all identical; no similarity is defined")
    U, D, Vt = np.linalg.svd(b.T @ a / len(src))
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / var)
    return Sim3(s, R, mt - s * R @ ms)


def estimate_sim3(src: np.ndarray, tgt: np.ndarray) -> Sim3:
    """tgt_from_src with pycolmap.estimate_sim3d, falling back to Umeyama when it declines."""
    import pycolmap

    src = np.ascontiguousarray(src, dtype=np.float64)
    tgt = np.ascontiguousarray(tgt, dtype=np.float64)
    est = pycolmap.estimate_sim3d(src, tgt)
    if est is None:
        return umeyama(src, tgt)
    return Sim3(float(est.scale), np.asarray(est.rotation.matrix()), np.asarray(est.translation).reshape(3))


def _centers_and_axes(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera centres and optical axes (world z of the camera) of cam_from_world (N, 3, 4)."""
    R, t = poses[:, :, :3], poses[:, :, 3]
    centers = -np.einsum("nji,nj->ni", R, t)
    axes = R[:, 2, :]  # third row of R = camera z axis in world coordinates
    return centers, axes


def _spread(x: np.ndarray) -> float:
    return float(np.sqrt(((x - x.mean(0)) ** 2).sum(1).mean()))


def fit_sim3_to_poses(cam_from_map: np.ndarray, cam_from_gt: np.ndarray) -> Sim3:
    """gt_from_map from corresponding poses (N, 3, 4): centres plus a point ahead of each camera.

    The look-ahead distance is the spread of the centres in each frame (or 1 unit per
    frame when all centres coincide, where only the rotation about them is defined:
    the scale then stays arbitrary).
    """
    a = np.asarray(cam_from_map, dtype=np.float64).reshape(-1, 3, 4)
    b = np.asarray(cam_from_gt, dtype=np.float64).reshape(-1, 3, 4)
    if len(a) != len(b) or len(a) < 2:
        raise Sim3Error(f"need >= 2 corresponding poses, got {len(a)} and {len(b)}")
    ca, za = _centers_and_axes(a)
    cb, zb = _centers_and_axes(b)
    da, db = _spread(ca), _spread(cb)
    if da <= 1e-12 or db <= 1e-12:
        da = db = 1.0
    src = np.concatenate([ca, ca + da * za])
    tgt = np.concatenate([cb, cb + db * zb])
    return estimate_sim3(src, tgt)


def pose_errors(cam_from_gt_est: np.ndarray, cam_from_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-pose camera-centre error (gt units) and rotation error (degrees)."""
    a = np.asarray(cam_from_gt_est, dtype=np.float64).reshape(-1, 3, 4)
    b = np.asarray(cam_from_gt, dtype=np.float64).reshape(-1, 3, 4)
    ca, _ = _centers_and_axes(a)
    cb, _ = _centers_and_axes(b)
    dR = np.einsum("nij,nkj->nik", a[:, :, :3], b[:, :, :3])
    cos = np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1)
    return np.linalg.norm(ca - cb, axis=1), np.degrees(np.arccos(cos))


def align_to_ground_truth(rec: pycolmap.Reconstruction, ds: Dataset) -> tuple[Sim3 | None, dict[str, Any]]:
    """gt_from_map from the registered map images that have ground-truth poses."""
    est, gt, names = [], [], []
    for im in rec.images.values():
        if not im.has_pose:
            continue
        try:
            r = ds.image(im.name)
        except KeyError:
            continue
        if r.cam_from_world is None:
            continue
        est.append(np.asarray(im.cam_from_world().matrix()))
        gt.append(r.cam_from_world)
        names.append(im.name)
    if len(est) < 3:
        return None, {"aligned": False, "reason": f"{len(est)} registered map image(s) with ground-truth poses (need 3)"}
    est_a, gt_a = np.stack(est), np.stack(gt)
    try:
        sim3 = fit_sim3_to_poses(est_a, gt_a)
    except Sim3Error as e:
        return None, {"aligned": False, "reason": str(e)}
    aligned = np.stack([sim3.transform_pose(P) for P in est_a])
    dc, dr = pose_errors(aligned, gt_a)
    centers = -np.einsum("nji,nj->ni", gt_a[:, :, :3], gt_a[:, :, 3])
    extent = float(np.linalg.norm(centers.max(0) - centers.min(0)))
    return sim3, {
        "aligned": True,
        "num_images": len(est),
        "center_error_median": float(np.median(dc)),
        "center_error_mean": float(np.mean(dc)),
        "center_error_max": float(np.max(dc)),
        "rotation_error_median_deg": float(np.median(dr)),
        "rotation_error_max_deg": float(np.max(dr)),
        "gt_extent": extent,
        "center_error_median_rel": float(np.median(dc) / extent) if extent > 0 else None,
    }
