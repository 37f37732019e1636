"""Odometry of a SLAM run's frames: the dataset's ``odometry.jsonl``, else derived, and its factors.

A frame's odometry pose comes from ``DATASET/odometry.jsonl`` (``mapping.odometry``) when the file
has the image. Frames it lacks (the synthetic store writes odometry for its map walk only, not for
the query sessions) get **derived** odometry: their ground-truth pose perturbed exactly as ``presist
synth`` perturbs the map walk's (``mapping.odometry.noisy_odometry``: drift-free Gaussian noise of
``position_sigma_m`` per axis on the camera centre and ``rotation_sigma_deg`` per axis on the
orientation), from an rng seeded by (seed, session), so a session's odometry does not depend on
which other sessions run. This simulates a sensor from the truth, as the synthetic map walk's
odometry is simulated; the smoother itself never sees the truth.

A session is one trajectory: its first frame gets a ``PriorFactorPose3`` from its odometry pose (the
robot's start in the map frame), every later frame a ``BetweenFactorPose3`` with the motion between
consecutive odometry poses (:func:`session_factors`). Two drift-free poses of sigma (sp, sr) give a
motion whose rotation error is sqrt(2) sr per axis and whose translation, read in the earlier
camera's frame, carries sqrt(2) sp plus the earlier orientation's error times the distance moved
(first order: sqrt(2 sp^2 + (sr d)^2) per axis).
"""
from __future__ import annotations

import math
import zlib
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from presist.mapping.odometry import POSITION_SIGMA_M, ROTATION_SIGMA_DEG, OdometryPose, noisy_odometry, read_odometry

from .smoother import PoseFactor, SlamError, relative_pose

if TYPE_CHECKING:
    from presist.mapping.dataset import Dataset, ImageRecord


def frame_odometry(ds: Dataset, images: Sequence[ImageRecord], seed: int = 0,
                   position_sigma_m: float = POSITION_SIGMA_M,
                   rotation_sigma_deg: float = ROTATION_SIGMA_DEG) -> tuple[dict[str, OdometryPose], dict[str, int]]:
    """Odometry pose per image name, and how many came from the file / were derived."""
    given = read_odometry(ds.root) or {}
    out: dict[str, OdometryPose] = {}
    derive: dict[str, list[ImageRecord]] = {}
    for im in images:
        if im.name in given:
            out[im.name] = given[im.name]
        else:
            derive.setdefault(im.session, []).append(im)
    for session, ims in derive.items():
        missing = [im.name for im in ims if im.cam_from_world is None]
        if missing:
            raise SlamError(f"{ds.root / 'odometry.jsonl'}: no odometry for {len(missing)} frames of session {session!r} "
                            f"(first {missing[0]}) and no cam_from_world in images.jsonl to derive it from; "
                            "add their lines to odometry.jsonl")
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), zlib.crc32(session.encode()), 0x51A]))
        for o in noisy_odometry([im.name for im in ims], [im.cam_from_world for im in ims], rng,
                                position_sigma_m, rotation_sigma_deg):
            out[o.image] = o
    n_derived = sum(len(v) for v in derive.values())
    return out, {"from_file": len(images) - n_derived, "derived": n_derived}


def motion_factor(prev: OdometryPose, cur: OdometryPose) -> PoseFactor:
    """BetweenFactor measurement prev_from_cur from two drift-free odometry poses (module doc)."""
    D = relative_pose(prev.cam_from_world, cur.cam_from_world)
    sr = [o.rotation_sigma_deg for o in (prev, cur)]
    if not all(math.isfinite(s) and s > 0 for s in sr):
        raise SlamError(f"odometry of {cur.image} / {prev.image}: rotation_sigma_deg must be a number > 0 for a "
                        "motion factor (odometry.jsonl)")
    d = float(np.linalg.norm(D[:, 3]))
    pos = math.sqrt(prev.position_sigma_m ** 2 + cur.position_sigma_m ** 2 + (math.radians(sr[0]) * d) ** 2)
    return PoseFactor(D, math.sqrt(sr[0] ** 2 + sr[1] ** 2), pos)


def prior_factor(o: OdometryPose) -> PoseFactor:
    """PriorFactor measurement of a trajectory's first frame: its odometry pose with the stated sigmas."""
    if not (math.isfinite(o.rotation_sigma_deg) and o.rotation_sigma_deg > 0):
        raise SlamError(f"odometry of {o.image}: rotation_sigma_deg must be a number > 0 for a pose prior "
                        "(odometry.jsonl)")
    return PoseFactor(np.asarray(o.cam_from_world, dtype=np.float64), o.rotation_sigma_deg, o.position_sigma_m)


def session_factors(names: Sequence[str], sessions: Sequence[str],
                    odometry: dict[str, OdometryPose]) -> list[tuple[PoseFactor | None, PoseFactor | None]]:
    """(odometry from the previous frame, prior) per frame of ``names`` (in run order): a prior at
    each session's first frame, a motion factor within a session."""
    out: list[tuple[PoseFactor | None, PoseFactor | None]] = []
    for k, (name, session) in enumerate(zip(names, sessions)):
        if k == 0 or sessions[k - 1] != session:
            out.append((None, prior_factor(odometry[name])))
        else:
            out.append((motion_factor(odometry[names[k - 1]], odometry[name]), None))
    return out
