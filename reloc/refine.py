"""Pose refinement on RANSAC inliers: OpenCV Levenberg-Marquardt (default) or GTSAM with a Huber loss.

Both work on *normalized* image coordinates (undistorted, ``K = I``), the frame the RANSAC scores in,
and both start from the given hypothesis: a fresh ``solvePnP`` on the inliers can converge to a
different (wrong) minimum, refining the winning hypothesis cannot jump away from it.
"""
from __future__ import annotations

import numpy as np

_I3 = np.eye(3)


def rodrigues_batch(rvecs: np.ndarray) -> np.ndarray:
    """(B, 3) axis-angle vectors -> (B, 3, 3) rotations, same convention as ``cv2.Rodrigues``."""
    rvecs = np.asarray(rvecs, dtype=np.float64).reshape(-1, 3)
    theta = np.linalg.norm(rvecs, axis=1)
    small = theta < 1e-12
    k = rvecs / np.where(small, 1.0, theta)[:, None]
    Kx = np.zeros((len(rvecs), 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2] = -k[:, 2], k[:, 1]
    Kx[:, 1, 0], Kx[:, 1, 2] = k[:, 2], -k[:, 0]
    Kx[:, 2, 0], Kx[:, 2, 1] = -k[:, 1], k[:, 0]
    s = np.sin(theta)[:, None, None]
    c = (1.0 - np.cos(theta))[:, None, None]
    return np.eye(3)[None] + s * Kx + c * (Kx @ Kx)


def rotation_to_rvec(R: np.ndarray) -> np.ndarray:
    import cv2

    rvec, _ = cv2.Rodrigues(np.asarray(R, dtype=np.float64))
    return rvec.reshape(3)


def refine_lm(
    points3d: np.ndarray,
    xn: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    max_iterations: int = 30,
) -> tuple[np.ndarray, np.ndarray]:
    """``cv2.solvePnPRefineLM`` from (R, t) on normalized points; returns the refined (R, t)."""
    import cv2

    if len(points3d) < 3:
        return R, t
    rvec = rotation_to_rvec(R).reshape(3, 1)
    tvec = np.asarray(t, dtype=np.float64).reshape(3, 1).copy()
    # Residuals are in normalized units (~1e-3), so stop on the parameter change, not on an absolute error.
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, max_iterations, 1e-10)
    rvec, tvec = cv2.solvePnPRefineLM(
        np.ascontiguousarray(points3d, dtype=np.float64),
        np.ascontiguousarray(xn, dtype=np.float64),
        _I3,
        None,
        rvec,
        tvec,
        criteria,
    )
    return rodrigues_batch(rvec.reshape(1, 3))[0], tvec.reshape(3)


def refine_gtsam(
    points3d: np.ndarray,
    xn: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    focal_px: float,
    huber_px: float = 2.0,
    sigma_px: float = 1.0,
    max_iterations: int = 50,
) -> tuple[np.ndarray, np.ndarray]:
    """Pose-only Levenberg-Marquardt in GTSAM with a Huber loss on the reprojection error.

    Landmarks are variables pinned by very tight priors (GTSAM has no fixed-landmark projection
    factor in Python, and a per-factor Python ``CustomFactor`` would be slow); eliminating them first
    leaves a pose-only problem. Measurements are normalized coordinates scaled by the focal length
    so that ``sigma_px`` and ``huber_px`` are in pixels.
    """
    import gtsam

    n = len(points3d)
    if n < 3:
        return R, t
    f = float(focal_px)
    cal = gtsam.Cal3_S2(f, f, 0.0, 0.0, 0.0)
    base = gtsam.noiseModel.Isotropic.Sigma(2, sigma_px)
    # Huber's k is in whitened units (multiples of sigma).
    noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber_px / sigma_px), base)
    pin = gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)
    pose_key = gtsam.symbol("x", 0)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    # GTSAM's camera pose is world_from_camera with the same (x right, y down, z forward) axes.
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    values.insert(pose_key, gtsam.Pose3(gtsam.Rot3(R.T), -R.T @ t))
    meas = np.asarray(xn, dtype=np.float64) * f
    pts = np.asarray(points3d, dtype=np.float64)
    for i in range(n):
        lk = gtsam.symbol("l", i)
        graph.add(gtsam.GenericProjectionFactorCal3_S2(meas[i], noise, pose_key, lk, cal))
        graph.add(gtsam.PriorFactorPoint3(lk, pts[i], pin))
        values.insert(lk, pts[i])
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-12)
    try:
        result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    except RuntimeError:
        # Cheirality exceptions (a point pushed behind the camera) leave the hypothesis as it was.
        return R, t
    pose = result.atPose3(pose_key)
    Rw = pose.rotation().matrix()
    R_new = Rw.T
    t_new = -R_new @ np.asarray(pose.translation()).reshape(3)
    return R_new, t_new
