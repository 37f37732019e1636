"""Persistence-gated landmarks for a SLAM back-end: GTSAM iSAM2 whose landmarks carry persistence filters.

A long-term SLAM back-end keeps every landmark's factors forever, so a product that left keeps
pulling the trajectory wherever the front-end still associates something with its landmark. Here
each landmark (a map point) has the map's persistence filter; every update adds the frame's
odometry and projection factors, and landmarks whose survival has fallen below a threshold lose
their factors (``ISAM2UpdateParams.removeFactorIndices``) until evidence brings them back::

    from presist.reloc.slam import GatedSmoother, Frame, PoseFactor

    sm = GatedSmoother(pmap.xyz, pmap.bank, {"gate": "remove", "threshold": 0.25})
    u = sm.update(Frame(t, rows, uv, K, odometry=PoseFactor(prev_from_cur, 1.4, 0.07)))
    sm.observe(ev.rows, ev.detected, t, ev.p_miss, ev.p_false)  # reloc.evidence.query_evidence on u.cam_from_world

Modules: :mod:`.smoother` (the iSAM2 wrapper), :mod:`.odometry` (a frame's odometry and its
factors), :mod:`.frontend` (observations from the query path), :mod:`.walks` (a dataset's sessions
through the smoother for each gate), :mod:`.trajectory` (ATE against ground truth). Built on the
query path and the evidence loop; neither imports it. ``scripts/slam_store.py`` runs the
measurement (docs/slam.md).
"""
from __future__ import annotations

from .frontend import FrameObservations, observe_frames, undistort_pixels
from .odometry import frame_odometry, motion_factor, prior_factor, session_factors
from .smoother import (
    GATES,
    Frame,
    FrameUpdate,
    GatedSmoother,
    PoseFactor,
    SlamError,
    SmootherConfig,
    cam_from_world,
    pose3,
    relative_pose,
)
from .trajectory import ate, ate_by_group, day_of, frame_errors, truth_residuals
from .walks import VARIANTS, Variant, WalkRun, default_sessions, run_walks, walk_images

__all__ = [
    "GATES",
    "VARIANTS",
    "Frame",
    "FrameObservations",
    "FrameUpdate",
    "GatedSmoother",
    "PoseFactor",
    "SlamError",
    "SmootherConfig",
    "Variant",
    "WalkRun",
    "ate",
    "ate_by_group",
    "cam_from_world",
    "day_of",
    "default_sessions",
    "frame_errors",
    "frame_odometry",
    "motion_factor",
    "observe_frames",
    "pose3",
    "prior_factor",
    "relative_pose",
    "run_walks",
    "session_factors",
    "truth_residuals",
    "undistort_pixels",
    "walk_images",
]
