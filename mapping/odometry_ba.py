"""Bundle adjustment with odometry pose priors (GTSAM), for SfM models of a robot's walk.

COLMAP's bundle adjustment takes position priors only. Position priors hold the camera
centres, but not their orientations: on the synthetic store a model whose centres were 2 cm
off came out with 1.0 deg median rotation error (store seed 1), a slow drift of pitch and roll
along the walk that bends the shelves by a few centimetres (cameras look horizontally at
shelves, so the images hardly constrain that mode). A robot's odometry (or IMU) also gives an
orientation; this module adds it: a GTSAM factor graph with

* one ``GenericProjectionFactorCal3_S2`` per observation (Huber, sigma 1 px), on undistorted
  coordinates (``Camera.cam_from_img``, so any COLMAP camera model works with intrinsics fixed),
* one ``PriorFactorPose3`` per image from its odometry pose (rotation sigma
  ``rotation_sigma_deg`` and position sigma ``position_sigma_m`` per axis, as the file states),

solved with Levenberg-Marquardt. The model must already be in the odometry frame
(``to_odometry_frame``). Measured effect: docs/map-quality.md.
"""
from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import pycolmap

from presist.mapping.sim3 import Sim3, Sim3Error, fit_sim3_to_poses


class OdometryBAError(RuntimeError):
    pass


def fit_to_odometry(rec: pycolmap.Reconstruction, odometry: Mapping[str, Any]) -> tuple[list[Any], np.ndarray, np.ndarray, Sim3]:
    """The registered images of ``rec`` that have an odometry pose (by name), their poses and
    odometry poses (N, 3, 4), and the Sim3 that fits the former to the latter
    (``mapping.sim3.fit_sim3_to_poses``; odometry_from_model)."""
    regs = sorted((im for im in rec.images.values() if im.has_pose and im.name in odometry), key=lambda i: i.name)
    if len(regs) < 3:
        raise OdometryBAError(f"only {len(regs)} registered images have an odometry pose; need 3 for the Sim3")
    est = np.stack([np.asarray(im.cam_from_world().matrix()) for im in regs])
    odo = np.stack([np.asarray(odometry[im.name].cam_from_world, dtype=np.float64) for im in regs])
    try:
        return regs, est, odo, fit_sim3_to_poses(est, odo)
    except Sim3Error as e:
        raise OdometryBAError(f"no Sim3 from the model to the odometry: {e}") from None


def to_odometry_frame(rec: pycolmap.Reconstruction, odometry: Mapping[str, Any]) -> Sim3:
    """Transform ``rec`` in place by the Sim3 of ``fit_to_odometry``; returns that Sim3."""
    sim3 = fit_to_odometry(rec, odometry)[3]
    rec.transform(pycolmap.Sim3d(sim3.scale, pycolmap.Rotation3d(sim3.R), sim3.t))
    return sim3


def _pose3(cam_from_world: np.ndarray) -> Any:
    import gtsam

    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    return gtsam.Pose3(gtsam.Rot3(R.T), -R.T @ t)  # GTSAM: world_from_cam


def bundle_adjust_with_odometry(
    rec: pycolmap.Reconstruction,
    odometry: Mapping[str, Any],
    max_iterations: int = 50,
    huber_px: float = 1.345,
) -> dict[str, Any]:
    """Refine every registered pose and every point of ``rec`` in place (intrinsics fixed),
    with each image's odometry pose as a prior. Returns timing and error statistics."""
    import gtsam
    from gtsam.symbol_shorthand import L, X

    t0 = time.perf_counter()
    ims = sorted((im for im in rec.images.values() if im.has_pose), key=lambda i: i.image_id)
    missing = [im.name for im in ims if im.name not in odometry]
    if missing:
        raise OdometryBAError(f"{len(missing)} registered images have no odometry pose (first {missing[0]})")
    graph = gtsam.NonlinearFactorGraph()
    init = gtsam.Values()
    pixel = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber_px),
                                           gtsam.noiseModel.Isotropic.Sigma(2, 1.0))
    # Undistorted observations on a pinhole of the camera's mean focal length: the pixel
    # noise model stays in pixels for every COLMAP camera model.
    cal: dict[int, tuple[Any, float]] = {}
    for cid, cam in rec.cameras.items():
        f = float(np.mean([cam.focal_length_x, cam.focal_length_y]))
        cal[cid] = (gtsam.Cal3_S2(f, f, 0.0, 0.0, 0.0), f)
    num_obs = 0
    for im in ims:
        init.insert(X(im.image_id), _pose3(np.asarray(im.cam_from_world().matrix())))
        o = odometry[im.name]
        sig = np.r_[np.full(3, np.radians(o.rotation_sigma_deg)), np.full(3, o.position_sigma_m)]
        if not np.all(np.isfinite(sig)) or np.any(sig <= 0):
            raise OdometryBAError(f"{im.name}: odometry sigmas must be finite and > 0 "
                                  f"(rotation_sigma_deg {o.rotation_sigma_deg}, position_sigma_m {o.position_sigma_m})")
        graph.add(gtsam.PriorFactorPose3(X(im.image_id), _pose3(np.asarray(o.cam_from_world, dtype=np.float64)),
                                         gtsam.noiseModel.Diagonal.Sigmas(sig)))
        # The observed keypoints only, in keypoint order (the same list as filtering every points2D
        # by has_point3D, in half the time: a day-28 long-store model has 8x more keypoints than
        # observations)
        pts = [(p.xy, p.point3D_id) for p in im.get_observation_points2D()]
        if not pts:
            continue
        K, f = cal[im.camera_id]
        xy = f * rec.cameras[im.camera_id].cam_from_img(np.array([p[0] for p in pts], dtype=np.float64))
        for (_, pid), m in zip(pts, xy):
            graph.add(gtsam.GenericProjectionFactorCal3_S2(m, pixel, X(im.image_id), L(pid), K))
        num_obs += len(pts)
    for pid, p in rec.points3D.items():
        init.insert(L(pid), np.asarray(p.xyz, dtype=np.float64))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(int(max_iterations))
    opt = gtsam.LevenbergMarquardtOptimizer(graph, init, params)
    err0 = graph.error(init)
    res = opt.optimize()
    for im in ims:
        T = res.atPose3(X(im.image_id))
        Rw, c = T.rotation().matrix(), np.asarray(T.translation())
        im.frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(Rw.T), -Rw.T @ c)
    for pid in rec.points3D:
        rec.points3D[pid].xyz = res.atPoint3(L(pid))
    return {"images": len(ims), "points": rec.num_points3D(), "observations": num_obs,
            "iterations": int(opt.iterations()), "error_before": float(err0), "error_after": float(graph.error(res)),
            "seconds": time.perf_counter() - t0}


def drop_bad_observations(rec: pycolmap.Reconstruction, max_error_px: float) -> int:
    """Delete observations reprojecting more than ``max_error_px`` off (points left with fewer
    than two observations go with them, as COLMAP does). Returns how many were deleted."""
    bad: list[tuple[int, int]] = []
    for im in rec.images.values():
        if not im.has_pose:
            continue
        idx = im.get_observation_point2D_idxs()  # in keypoint order, as a scan of points2D gives them
        if not idx:
            continue
        P = np.asarray(im.cam_from_world().matrix())
        cam = rec.cameras[im.camera_id]
        X = np.array([rec.points3D[im.points2D[i].point3D_id].xyz for i in idx])
        Xc = X @ P[:, :3].T + P[:, 3]
        xy = np.array([im.points2D[i].xy for i in idx])
        front = Xc[:, 2] > 1e-9
        proj = np.full_like(xy, np.inf)
        if front.any():
            proj[front] = cam.img_from_cam(Xc[front])
        err = np.linalg.norm(proj - xy, axis=1)
        bad.extend((im.image_id, idx[k]) for k in np.flatnonzero(~(err <= max_error_px)))
    for image_id, point2D_idx in bad:
        if rec.image(image_id).points2D[point2D_idx].has_point3D():
            rec.delete_observation(image_id, point2D_idx)
    return len(bad)
