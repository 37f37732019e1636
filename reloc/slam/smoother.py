"""iSAM2 with persistence-gated landmarks: :class:`GatedSmoother`.

One ``gtsam.ISAM2`` holds camera poses ``x<i>`` (GTSAM's world_from_camera, OpenCV axes) and
landmarks ``l<row>`` (rows of the map's per-point arrays). Each :meth:`GatedSmoother.update` adds one
frame: its odometry (a ``BetweenFactorPose3`` from the previous frame and / or a
``PriorFactorPose3``), one ``GenericProjectionFactorCal3_S2`` per observed landmark (Huber on a
pixel sigma), and, for a landmark entering the graph, a ``PriorFactorPoint3`` at its map position
(the summary of the sessions that built the map). Every landmark carries a persistence filter: the
smoother reads its survival ``S(t)`` at the frame's time from a survival model (a
``persistence.filter.FilterBank``, or anything with ``predict_clamped(t, index)``, e.g. the
ground-truth ``reloc.evidence.ExistenceBank``) and, with ``gate="remove"``:

* removes every factor of an active landmark whose survival has fallen below ``threshold``
  (``ISAM2UpdateParams.removeFactorIndices`` with the indices ``ISAM2Result.getNewFactorsIndices()``
  returned at insertion; iSAM2 then drops the landmark variable, which no factor uses any more);
* adds no factor for an observation of a gated-out landmark;
* re-adds a landmark observed again once its survival is back above the threshold (the evidence
  loop's detections raise it), with fresh factors: a new variable at its map position, its prior
  and the new observations only.

``gate="scale"`` keeps landmarks and scales their projection noise instead: a factor that holds with
probability ``S`` gets the information ``S / sigma^2`` (sigma / sqrt(S)); weights snap to the nearest
power of 1 / ``weight_step`` so a landmark's projection factors are only removed and re-added (all of its stored
observations, with the new sigma) when its level changes; below ``min_weight`` it is removed as with
the gate. ``gate="freeze"`` removes nothing: a landmark below the threshold keeps the factors it has
(they were right when they were made) and takes no new observation until its survival is back
above the threshold. ``gate="none"`` keeps every factor forever (what a SLAM back-end does today).

:meth:`GatedSmoother.observe` folds a frame's detections and misses into the filters (the evidence
loop's detector, ``reloc.evidence.query_evidence``, run on the smoother's pose). Nothing reads
ground truth here; the ground-truth gate is just another survival model.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from presist.persistence.config import DictConfig

if TYPE_CHECKING:
    import gtsam

    from presist.reloc.pruning import SurvivalModel

GATES = ("remove", "scale", "freeze", "none")


class SlamError(ValueError):
    pass


@dataclass
class SmootherConfig(DictConfig):
    """The back-end's options (pixels for image noise, metres and degrees for the rest)."""

    _error: ClassVar[type[Exception]] = SlamError
    _what: ClassVar[str] = "smoother option"

    # remove | scale | freeze | none (see the module doc). "scale" ships: for the same survival it gave
    # a lower ATE than "remove" in 13 of the 16 measured comparisons, and lost less where it lost
    # (docs/slam.md, "Removal or noise scaling"); "remove" bounds the graph's growth.
    gate: str = "scale"
    threshold: float = 0.25  # remove / freeze: a landmark takes observations while S(t) >= threshold (the query path's 0.25)
    min_weight: float = 0.05  # scale: below this survival the landmark is removed
    weight_step: float = 2.0  # scale: weights are the powers of 1/weight_step nearest to S
    pixel_sigma: float = 1.0  # projection noise (SIFT keypoints, pixels)
    huber_px: float = 1.345  # Huber threshold on the reprojection error (pixels, at weight 1)
    # A landmark's prior at its map position: the map session's information about it in one factor.
    # 2 cm is the order of the synthetic store's map error (map.json sfm_check: median camera-centre
    # error 1.9 cm).
    landmark_sigma_m: float = 0.02
    relinearize_threshold: float = 0.01
    relinearize_skip: int = 1
    extra_updates: int = 0  # further isam.update() calls per frame (relinearization steps)

    def __post_init__(self) -> None:
        if self.gate not in GATES:
            raise SlamError(f"gate: expected one of {GATES}, got {self.gate!r}")
        if not 0.0 <= self.threshold <= 1.0:
            raise SlamError(f"threshold: a survival probability in [0, 1], got {self.threshold}")
        if not 0.0 < self.min_weight <= 1.0:
            raise SlamError(f"min_weight: must be in (0, 1], got {self.min_weight}")
        if not self.weight_step > 1.0:
            raise SlamError(f"weight_step: must be > 1, got {self.weight_step}")
        for name in ("pixel_sigma", "huber_px", "landmark_sigma_m", "relinearize_threshold"):
            if not getattr(self, name) > 0:
                raise SlamError(f"{name}: must be > 0, got {getattr(self, name)}")
        if int(self.relinearize_skip) < 1 or int(self.extra_updates) < 0:
            raise SlamError(f"relinearize_skip must be >= 1 and extra_updates >= 0, got "
                            f"{self.relinearize_skip}, {self.extra_updates}")


@dataclass
class PoseFactor:
    """A pose measurement with per-axis sigmas (rotation in degrees, position in metres).

    As a prior, ``pose`` is the frame's cam_from_world (3x4); as odometry, ``pose`` is the motion
    prev_from_cur = cam_prev_from_world @ world_from_cam_cur (3x4), sigmas in the previous camera's
    frame."""

    pose: np.ndarray
    rotation_sigma_deg: float | np.ndarray
    position_sigma_m: float | np.ndarray

    def sigmas(self) -> np.ndarray:
        s = np.r_[np.radians(np.broadcast_to(self.rotation_sigma_deg, 3)), np.broadcast_to(self.position_sigma_m, 3)]
        if not (np.all(np.isfinite(s)) and np.all(s > 0)):
            raise SlamError(f"pose factor sigmas must be finite and > 0, got rotation {self.rotation_sigma_deg} deg, "
                            f"position {self.position_sigma_m} m")
        return s.astype(np.float64)


@dataclass
class Frame:
    """One frame for :meth:`GatedSmoother.update`.

    ``rows``: landmark rows observed; ``uv``: their measurements, (n, 2) undistorted OpenCV pixels of
    the pinhole ``K``. ``odometry``: motion from the previous frame given to the smoother (None: a new
    trajectory starts here and needs ``prior``). ``init_cam_from_world``: the initial estimate (e.g.
    the front-end's PnP pose); None: the previous estimate moved by the odometry, else the prior."""

    time: float
    rows: np.ndarray
    uv: np.ndarray
    K: np.ndarray
    odometry: PoseFactor | None = None
    prior: PoseFactor | None = None
    init_cam_from_world: np.ndarray | None = None


@dataclass
class FrameUpdate:
    """What one update did, and the frame's pose right after it (the online estimate)."""

    index: int
    cam_from_world: np.ndarray  # (3, 4)
    n_observations: int  # given
    n_factors: int  # projection factors added for this frame's observations
    n_gated: int  # observations dropped: their landmark is gated out
    n_new: int  # landmarks entering the graph for the first time
    n_readded: int  # landmarks re-added after a removal
    n_removed: int  # landmarks whose factors were removed in this update
    n_reweighted: int  # landmarks whose projection factors were re-added with a new sigma (scale)
    n_active: int  # landmarks in the graph after the update
    time_s: float  # gate bookkeeping + factor building + iSAM2 update(s) + the pose estimate


def pose3(cam_from_world: np.ndarray) -> gtsam.Pose3:
    """cam_from_world (3x4, OpenCV axes) -> GTSAM's world_from_camera Pose3."""
    import gtsam

    P = np.asarray(cam_from_world, dtype=np.float64)
    R, t = P[:3, :3], P[:3, 3]
    return gtsam.Pose3(gtsam.Rot3(R.T), -R.T @ t)


def cam_from_world(p: gtsam.Pose3) -> np.ndarray:
    """GTSAM's world_from_camera Pose3 -> cam_from_world (3x4)."""
    Rw = p.rotation().matrix()
    return np.hstack([Rw.T, (-Rw.T @ np.asarray(p.translation()))[:, None]])


def relative_pose(cam_prev_from_world: np.ndarray, cam_cur_from_world: np.ndarray) -> np.ndarray:
    """prev_from_cur (3x4): the motion between two cam_from_world poses, as odometry reports it."""
    A = np.vstack([np.asarray(cam_prev_from_world, np.float64)[:3], [0, 0, 0, 1]])
    B = np.vstack([np.asarray(cam_cur_from_world, np.float64)[:3], [0, 0, 0, 1]])
    return (A @ np.linalg.inv(B))[:3]


@dataclass
class _Landmarks:
    """Per-landmark bookkeeping (rows of the map), flat arrays plus lists of factor slots."""

    n: int
    active: np.ndarray = field(init=False)  # bool: has factors in the graph
    ever: np.ndarray = field(init=False)  # bool: has entered the graph once
    level: np.ndarray = field(init=False)  # scale: current weight level j (weight = step^-j)
    prior_slot: np.ndarray = field(init=False)  # iSAM2 slot of its prior factor (-1: none)
    proj_slots: dict[int, list[int]] = field(default_factory=dict)
    # scale: (frame index, uv, K key) of every observation since it (re-)entered, to re-add with a new sigma
    obs: dict[int, list[tuple[int, np.ndarray, tuple[float, ...]]]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.active = np.zeros(self.n, dtype=bool)
        self.ever = np.zeros(self.n, dtype=bool)
        self.level = np.zeros(self.n, dtype=np.int64)
        self.prior_slot = np.full(self.n, -1, dtype=np.int64)


class GatedSmoother:
    """iSAM2 whose landmarks carry persistence filters (see the module doc).

    ``landmarks``: (N, 3) map positions, rows as in the survival model. ``survival``: a FilterBank
    (prior + the evidence :meth:`observe` folds in; copied, the caller's is not changed unless
    ``copy=False``) or any model with ``predict_clamped(t, index)``; None only with ``gate="none"``.
    """

    def __init__(self, landmarks: np.ndarray, survival: SurvivalModel | None = None,
                 conf: SmootherConfig | dict[str, Any] | None = None, copy: bool = True):
        import gtsam

        self.conf = SmootherConfig.from_dict(conf)
        xyz = np.asarray(landmarks, dtype=np.float64)
        if xyz.ndim != 2 or xyz.shape[1] != 3 or not np.all(np.isfinite(xyz)):
            raise SlamError(f"landmarks: expected a finite (N, 3) array of map positions, got shape {xyz.shape}")
        self.xyz = xyz
        if survival is None and self.conf.gate != "none":
            raise SlamError(f"gate {self.conf.gate!r} needs a survival model (a FilterBank or ExistenceBank); "
                            "use gate='none' to keep every landmark")
        if survival is not None and len(survival) != len(xyz):
            raise SlamError(f"survival model has {len(survival)} filters for {len(xyz)} landmarks")
        if copy and survival is not None and hasattr(survival, "copy"):
            survival = survival.copy()  # type: ignore[union-attr]
        self.survival = survival
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(float(self.conf.relinearize_threshold))
        params.relinearizeSkip = int(self.conf.relinearize_skip)
        self.isam = gtsam.ISAM2(params)
        self.lm = _Landmarks(len(xyz))
        self.n_frames = 0
        self._pose_slots: list[list[int]] = []
        self._cal: dict[tuple[float, ...], gtsam.Cal3_S2] = {}
        self._noise: dict[int, Any] = {}
        self._last_pose: np.ndarray | None = None
        self._lm_prior = gtsam.noiseModel.Isotropic.Sigma(3, float(self.conf.landmark_sigma_m))

    # ------------------------------------------------------------------ keys and noise
    @staticmethod
    def pose_key(i: int) -> int:
        import gtsam

        return gtsam.symbol("x", int(i))

    @staticmethod
    def landmark_key(row: int) -> int:
        import gtsam

        return gtsam.symbol("l", int(row))

    def _calibration(self, K: np.ndarray) -> tuple[tuple[float, ...], gtsam.Cal3_S2]:
        import gtsam

        K = np.asarray(K, dtype=np.float64)
        key = (float(K[0, 0]), float(K[1, 1]), float(K[0, 1]), float(K[0, 2]), float(K[1, 2]))
        if key not in self._cal:
            self._cal[key] = gtsam.Cal3_S2(*key)
        return key, self._cal[key]

    def _pixel_noise(self, level: int) -> Any:
        """Huber on sigma * step^(level/2): the information scaled by step^-level."""
        import gtsam

        if level not in self._noise:
            sigma = self.conf.pixel_sigma * self.conf.weight_step ** (level / 2.0)
            base = gtsam.noiseModel.Isotropic.Sigma(2, sigma)
            # Huber's k is in whitened units: the same k at every weight.
            self._noise[level] = gtsam.noiseModel.Robust.Create(
                gtsam.noiseModel.mEstimator.Huber.Create(self.conf.huber_px / self.conf.pixel_sigma), base)
        return self._noise[level]

    def _levels(self, s: np.ndarray) -> np.ndarray:
        """scale: the weight level j whose weight step^-j is nearest to S in log scale (within a factor
        sqrt(step); S near 1 is level 0, full weight)."""
        j = np.rint(-np.log(np.clip(s, 1e-300, 1.0)) / math.log(self.conf.weight_step))
        return np.maximum(j, 0).astype(np.int64)

    # ------------------------------------------------------------------ survival
    def survival_at(self, t: float, rows: np.ndarray) -> np.ndarray:
        """S(t) of landmark ``rows`` (1 with gate 'none')."""
        rows = np.asarray(rows, dtype=np.int64)
        if self.survival is None or self.conf.gate == "none" or rows.size == 0:
            return np.ones(rows.size)
        return np.asarray(self.survival.predict_clamped(float(t), rows), dtype=np.float64)

    def observe(self, rows: np.ndarray, detected: np.ndarray, t: float, p_miss: Any, p_false: Any) -> None:
        """Fold detections / misses at time ``t`` into the landmarks' filters (FilterBank.update);
        the next :meth:`update` gates with them."""
        if self.survival is None or not hasattr(self.survival, "update"):
            raise SlamError("observe: this smoother's survival model takes no evidence (give it a FilterBank)")
        self.survival.update(np.asarray(rows, dtype=np.int64), detected, t, p_miss, p_false)  # type: ignore[union-attr]

    # ------------------------------------------------------------------ the update
    def update(self, frame: Frame) -> FrameUpdate:
        """Add one frame (see the module doc); returns its online pose estimate and counts."""
        import gtsam

        t_start = time.perf_counter()
        conf, lm = self.conf, self.lm
        i = self.n_frames
        rows = np.asarray(frame.rows, dtype=np.int64).reshape(-1)
        uv = np.asarray(frame.uv, dtype=np.float64).reshape(-1, 2)
        if rows.size != len(uv):
            raise SlamError(f"frame {i}: {rows.size} landmark rows for {len(uv)} measurements")
        if rows.size and (rows.min() < 0 or rows.max() >= lm.n):
            raise SlamError(f"frame {i}: landmark rows must be in 0..{lm.n - 1}")
        if frame.odometry is None and frame.prior is None:
            raise SlamError(f"frame {i}: needs odometry from the previous frame or a pose prior")
        if frame.odometry is not None and i == 0:
            raise SlamError("frame 0: odometry needs a previous frame; give the first frame a prior")
        # One observation per landmark and frame (the first wins): a landmark seen twice by one
        # camera is a matching error, and two factors would double its weight.
        rows, first = np.unique(rows, return_index=True)
        uv = uv[first]

        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        owners: list[tuple[str, int]] = []  # who owns each new factor, in insertion order
        xk = self.pose_key(i)
        if frame.init_cam_from_world is not None:
            init = np.asarray(frame.init_cam_from_world, dtype=np.float64)[:3]
        elif frame.odometry is not None and self._last_pose is not None:
            A = np.vstack([self._last_pose, [0, 0, 0, 1]])
            D = np.vstack([np.asarray(frame.odometry.pose, np.float64)[:3], [0, 0, 0, 1]])
            init = (np.linalg.inv(D) @ A)[:3]  # cam_cur_from_world = cur_from_prev @ prev_from_world
        else:
            init = np.asarray(frame.prior.pose, dtype=np.float64)[:3]  # type: ignore[union-attr]
        values.insert(xk, pose3(init))
        if frame.prior is not None:
            graph.add(gtsam.PriorFactorPose3(xk, pose3(frame.prior.pose),
                                             gtsam.noiseModel.Diagonal.Sigmas(frame.prior.sigmas())))
            owners.append(("pose", i))
        if frame.odometry is not None:
            D = np.asarray(frame.odometry.pose, dtype=np.float64)
            # prev_from_cur as a Pose3 between world_from_prev and world_from_cur
            between = gtsam.Pose3(gtsam.Rot3(D[:3, :3]), D[:3, 3])
            graph.add(gtsam.BetweenFactorPose3(self.pose_key(i - 1), xk, between,
                                               gtsam.noiseModel.Diagonal.Sigmas(frame.odometry.sigmas())))
            owners.append(("pose", i))

        # The gate: survival of every landmark in the graph or observed now.
        remove: list[int] = []
        n_removed = n_reweighted = 0
        touched = np.union1d(np.flatnonzero(lm.active), rows)
        s = self.survival_at(frame.time, touched)
        keep_level = np.zeros(touched.size, dtype=np.int64)
        if conf.gate in ("remove", "freeze"):
            alive = s >= conf.threshold
        elif conf.gate == "scale":
            alive = s >= conf.min_weight
            keep_level = self._levels(s)
        else:
            alive = np.ones(touched.size, dtype=bool)
        if conf.gate != "freeze":
            for r in touched[~alive & lm.active[touched]].tolist():
                remove.extend(self._drop(r))
                n_removed += 1
        key_of_K, cal = self._calibration(frame.K)
        if conf.gate == "scale":
            # Landmarks whose weight level changed: their projection factors again, with the new sigma.
            live = alive & lm.active[touched]
            changed = touched[live][keep_level[live] != lm.level[touched[live]]]
            new_level = dict(zip(touched[live].tolist(), keep_level[live].tolist()))
            for r in changed.tolist():
                remove.extend(lm.proj_slots.pop(r, []))
                lm.level[r] = new_level[r]
                noise = self._pixel_noise(int(lm.level[r]))
                lk = self.landmark_key(r)
                for fi, m, kkey in lm.obs.get(r, []):
                    graph.add(gtsam.GenericProjectionFactorCal3_S2(m, noise, self.pose_key(fi), lk, self._cal[kkey]))
                    owners.append(("proj", r))
                n_reweighted += 1

        level_of = dict(zip(touched.tolist(), keep_level.tolist()))
        alive_of = dict(zip(touched.tolist(), alive.tolist()))
        n_new = n_readded = n_factors = n_gated = 0
        for r, m in zip(rows.tolist(), uv):
            if not alive_of[r]:
                n_gated += 1
                continue
            lk = self.landmark_key(r)
            if not lm.active[r]:
                if lm.ever[r]:
                    n_readded += 1
                else:
                    n_new += 1
                lm.ever[r] = True
                lm.active[r] = True
                lm.level[r] = level_of[r] if conf.gate == "scale" else 0
                values.insert(lk, self.xyz[r])
                graph.add(gtsam.PriorFactorPoint3(lk, self.xyz[r], self._lm_prior))
                owners.append(("prior", r))
            graph.add(gtsam.GenericProjectionFactorCal3_S2(m, self._pixel_noise(int(lm.level[r])), xk, lk, cal))
            owners.append(("proj", r))
            if conf.gate == "scale":
                lm.obs.setdefault(r, []).append((i, m.copy(), key_of_K))
            n_factors += 1

        up = gtsam.ISAM2UpdateParams()
        if remove:
            up.removeFactorIndices = remove
        try:
            result = self.isam.update(graph, values, up)
        except RuntimeError as e:
            # gtsam's indeterminate-system / cheirality errors; iSAM2's state is not usable after one.
            raise SlamError(f"frame {i} (t={frame.time:g} s): iSAM2 update failed ({str(e).strip().splitlines()[0]}); "
                            "give it geometrically verified observations (e.g. PnP RANSAC inliers) and a pose "
                            "prior or odometry for every frame") from None
        slots = list(result.getNewFactorsIndices())
        if len(slots) != len(owners):
            raise SlamError(f"iSAM2 returned {len(slots)} factor indices for {len(owners)} new factors")
        self._pose_slots.append([])
        for (kind, who), slot in zip(owners, slots):
            if kind == "pose":
                self._pose_slots[who].append(int(slot))
            elif kind == "prior":
                lm.prior_slot[who] = int(slot)
            else:
                lm.proj_slots.setdefault(who, []).append(int(slot))
        for _ in range(int(conf.extra_updates)):
            self.isam.update()
        pose = cam_from_world(self.isam.calculateEstimatePose3(xk))
        self._last_pose = pose
        self.n_frames += 1
        return FrameUpdate(i, pose, int(len(uv)), n_factors, n_gated, n_new, n_readded, n_removed, n_reweighted,
                           int(lm.active.sum()), time.perf_counter() - t_start)

    def _drop(self, r: int) -> list[int]:
        """Forget landmark ``r``'s factors (prior + projections); returns their iSAM2 slots."""
        lm = self.lm
        slots = lm.proj_slots.pop(r, [])
        if lm.prior_slot[r] >= 0:
            slots.append(int(lm.prior_slot[r]))
        lm.prior_slot[r] = -1
        lm.active[r] = False
        lm.obs.pop(r, None)
        return slots

    # ------------------------------------------------------------------ reading the estimate
    def poses(self) -> np.ndarray:
        """(F, 3, 4) cam_from_world of every frame: the current (smoothed) estimate."""
        est = self.isam.calculateEstimate()
        return np.stack([cam_from_world(est.atPose3(self.pose_key(i))) for i in range(self.n_frames)]) \
            if self.n_frames else np.zeros((0, 3, 4))

    def landmark(self, row: int) -> np.ndarray | None:
        """Current estimate of landmark ``row`` (None: not in the graph)."""
        if not self.lm.active[int(row)]:
            return None
        return np.asarray(self.isam.calculateEstimatePoint3(self.landmark_key(int(row))))

    @property
    def active_rows(self) -> np.ndarray:
        return np.flatnonzero(self.lm.active)

    def factor_graph(self) -> gtsam.NonlinearFactorGraph:
        """The factors now in the smoother (removed ones left out), e.g. for a batch solve."""
        import gtsam

        out = gtsam.NonlinearFactorGraph()
        fg = self.isam.getFactorsUnsafe()
        for k in range(fg.size()):
            if fg.exists(k):
                out.add(fg.at(k))
        return out

    def estimate(self) -> gtsam.Values:
        return self.isam.calculateEstimate()
